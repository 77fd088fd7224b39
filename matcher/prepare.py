"""``python -m matcher.prepare``: the command line of :mod:`matcher.data.cli`."""

from matcher.data.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
