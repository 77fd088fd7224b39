"""``python -m matcher.detect``: the command line of :mod:`matcher.detection.cli`."""

from matcher.detection.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
