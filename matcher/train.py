"""``python -m matcher.train``: the command line of :mod:`matcher.training.loop`."""

from matcher.training.loop import main

if __name__ == "__main__":
    raise SystemExit(main())
