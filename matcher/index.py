"""``python -m matcher.index``: the command line of :mod:`matcher.search.feature_store`."""

from matcher.search.feature_store import main

if __name__ == "__main__":
    raise SystemExit(main())
