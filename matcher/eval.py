"""``python -m matcher.eval``: the command line of :mod:`matcher.evaluation.eval_cli`."""

from matcher.evaluation.eval_cli import main

if __name__ == "__main__":
    raise SystemExit(main())
