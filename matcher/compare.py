"""``python -m matcher.compare``: the command line of :mod:`matcher.evaluation.cli`."""

from matcher.evaluation.cli import compare_main as main

if __name__ == "__main__":
    raise SystemExit(main())
