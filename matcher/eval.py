"""``python -m matcher.eval``: the command line of :mod:`matcher.evaluation.cli`."""

from matcher.evaluation.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
