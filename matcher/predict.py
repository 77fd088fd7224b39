"""``python -m matcher.predict``: the command line of :mod:`matcher.prediction.cli`."""

from matcher.prediction.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
