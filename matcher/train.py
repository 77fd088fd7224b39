"""``python -m matcher.train``: the command line of :mod:`matcher.training.cli`."""

from matcher.training.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
