"""``python -m matcher.index``: the command line of :mod:`matcher.search.cli`."""

from matcher.search.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
