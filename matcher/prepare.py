"""``python -m matcher.prepare``: the command line of :mod:`matcher.data.prepare`."""

from matcher.data.prepare import main

if __name__ == "__main__":
    raise SystemExit(main())
