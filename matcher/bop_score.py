"""``python -m matcher.bop_score``: the command line of :mod:`matcher.evaluation.bop_score`."""

from matcher.evaluation.bop_score import main

if __name__ == "__main__":
    raise SystemExit(main())
