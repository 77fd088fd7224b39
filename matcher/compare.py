"""``python -m matcher.compare``: the command line of :mod:`matcher.evaluation.compare`."""

from matcher.evaluation.compare import main

if __name__ == "__main__":
    raise SystemExit(main())
