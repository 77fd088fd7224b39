"""``python -m matcher.train``: the command line of a training run (``matcher.training.loop``).

Flags, ``key=value`` config overrides anywhere on the line (also after a multi-file option
such as ``--queries``), and the exit codes (``template_bank.command``): 0 done, 2 bad input
(before the loop; the file, argument or config key named), 1 the run failed (a non-finite
loss, a full disk), 130 interrupted (the last checkpoint is kept: ``--resume`` continues).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from matcher import guard
from matcher.nets.checkpoint import CheckpointError
from matcher.nets.image_input import DataError
from matcher.training import loop
from matcher.training.config import ConfigError, describe
from template_bank import BankError
from template_bank.command import run_command


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m matcher.train", description=loop.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=describe())
    p.add_argument("--templates", nargs="+", required=True, metavar="BANK.h5",
                   help="template bank(s) (kind templates)")
    p.add_argument("--queries", nargs="+", required=True, metavar="QUERIES.h5",
                   help="query set(s) (kind queries) or template banks (self-pairs)")
    p.add_argument("--val-queries", nargs="+", default=[], metavar="QUERIES.h5",
                   help="held-out query set(s) for validation (default: the unseen objects of "
                        "--dataset/--split, or val_fraction of the queries)")
    p.add_argument("--val-templates", nargs="+", default=[], metavar="BANK.h5",
                   help="template bank(s) of the validation objects: searched by validation "
                        "only, never paired for training (their objects must not be in "
                        "--templates)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory")
    p.add_argument("--config", metavar="FILE.json", help="JSON config (keys as below)")
    p.add_argument("--dataset", help="dataset definition (datasets/<name>.json), e.g. lm")
    p.add_argument("--split", help="split of --dataset: seen objects train, unseen validate")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true",
                   help="start again over the run in --out (its checkpoint and metrics go)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    argv = list(sys.argv[1:] if argv is None else argv)
    # key=value tokens may appear anywhere (also after a multi-file option such as --queries).
    pairs = [a for a in argv if re.match(r"^[A-Za-z_][A-Za-z0-9_]*=", a)]
    args = p.parse_args([a for a in argv if a not in pairs])
    args.overrides = args.overrides + pairs
    return args


def main(argv=None) -> int:
    args = parse_args(argv)

    def interrupted():
        return (f"{args.out} keeps its last checkpoint; --resume continues from it"
                if (Path(args.out) / "state.pt").is_file() else "no checkpoint was written")

    return run_command("matcher.train", lambda: loop.run(args), on_interrupt=interrupted,
                       bad_input=(ConfigError, DataError, CheckpointError, BankError,
                                  guard.OutputError), failed=(loop.TrainingError,))


if __name__ == "__main__":
    sys.exit(main())
