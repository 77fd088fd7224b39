"""``python -m matcher.recrop``: the command line of :mod:`matcher.data.recrop`."""

from matcher.data.recrop import main

if __name__ == "__main__":
    raise SystemExit(main())
