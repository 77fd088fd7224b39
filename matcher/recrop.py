"""``python -m matcher.recrop``: the command line of :mod:`matcher.data.cli`."""

from matcher.data.cli import recrop_main as main

if __name__ == "__main__":
    raise SystemExit(main())
