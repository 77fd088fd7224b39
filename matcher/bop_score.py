"""``python -m matcher.bop_score``: the command line of :mod:`matcher.evaluation.cli`."""

from matcher.evaluation.cli import bop_score_main as main

if __name__ == "__main__":
    raise SystemExit(main())
