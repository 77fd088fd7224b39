"""The command lines of ``matcher.evaluation``: their flags, and each run framed by the one
runner (``template_bank.command.run_command``: 0 done, 1 failed, 2 bad input, 130
interrupted).

* ``python -m matcher.eval`` (:func:`main`) -- ``matcher.evaluation.evaluate``: a checkpoint
  over template banks and query sets, a report folder;
* ``python -m matcher.compare`` (:func:`compare_main`) -- ``matcher.evaluation.compare``: one
  table of Acc15 over reports;
* ``python -m matcher.bop_score`` (:func:`bop_score_main`) -- ``matcher.evaluation.bop_score``:
  BOP's average recalls of a results file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from matcher import guard
from matcher.evaluation import bop_score, compare, evaluate
from matcher.evaluation import input_checks as inputs
from matcher.evaluation.evaluate import PROTOCOLS
from matcher.evaluation.evaluator import EvalError
from matcher.nets.checkpoint import CheckpointError
from matcher.search.scoring import DEFAULT_DELTA
from posekit.bop.io import BopFormatError, PlyError
from template_bank import BankError
from template_bank.command import run_command


# ------------------------------------------------------------------ matcher.eval
def _add_io_args(ap: argparse.ArgumentParser) -> None:
    """The checkpoint, the banks, the query sets and the report folder."""
    ap.add_argument("--checkpoint", required=True,
                    help="training run directory, or pretrained[:NAME] (a shipped model)")
    ap.add_argument("--bank", required=True, nargs="+", help="template bank(s) (.h5)")
    ap.add_argument("--queries", required=True, nargs="+", help="query set(s) (.h5)")
    ap.add_argument("--out", required=True, help="report folder, new or empty (a previous "
                                                 "report: see --overwrite)")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace a previous report of matcher.eval in --out (never a folder "
                         "holding files eval did not write)")


def _add_protocol_args(ap: argparse.ArgumentParser) -> None:
    """The test group and protocol, the scoring and its ablations, the size of the figures."""
    ap.add_argument("--objects", help="comma-separated object ids: the test group (queries "
                                      "of and search over these objects; default: all objects "
                                      "of the banks)")
    ap.add_argument("--protocol", default="all-objects", help=f"one of {sorted(PROTOCOLS)}")
    ap.add_argument("--known-object", action="store_true", help="= --protocol known-object")
    ap.add_argument("--group", default="queries", choices=["queries", "banks"],
                    help="all-objects test group: the objects of each query set (default; a "
                         "protocol test set holds its whole group) or every object of the banks")
    ap.add_argument("--ablations", action="store_true",
                    help="also without M, without O, both, and a delta sweep")
    ap.add_argument("--deltas", default="0,0.1,0.3,0.4", help="delta sweep of --ablations")
    ap.add_argument("--delta", type=float, default=None,
                    help="occlusion threshold of Sim*, a cosine in [0, 1) (default: the one "
                         f"the checkpoint records, else {DEFAULT_DELTA})")
    ap.add_argument("--figures", type=int, default=8, help="rows of the qualitative grid")


def _add_metric_args(ap: argparse.ArgumentParser) -> None:
    """The extra metrics: VSD, BOP's pose errors, refinement."""
    ap.add_argument("--vsd", action="store_true", help="VSD error per query (T-LESS metric; "
                                                       "needs --models)")
    ap.add_argument("--models", help="BOP models folder (obj_XXXXXX.ply + models_info.json): "
                                     "--vsd, and BOP's MSSD / MSPD and average recalls (AR) "
                                     "of every pose")
    ap.add_argument("--refine", action="store_true",
                    help="also refine each query's pose by PnP on local-feature matches "
                         "(matcher.refine) and report it as the variant 'refined'")
    ap.add_argument("--set-refine", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of matcher.refine.DEFAULTS (JSON value), e.g. "
                         "--set-refine top_k=3")


def _add_run_args(ap: argparse.ArgumentParser) -> None:
    """How the run computes: label, device, batch, search store and plan, input sizes."""
    ap.add_argument("--label", help="name of the method in the tables (default: model name)")
    ap.add_argument("--reindex", action="store_true",
                    help="recompute features made by another checkpoint")
    ap.add_argument("--device", type=guard.device_arg,
                    default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, help="query crops per forward (default: "
                                               "matcher.nets.inference.forward_batch)")
    ap.add_argument("--store", default="bf16", choices=["bf16", "int8", "fp32"],
                    help="template cells of the CPU search (matcher.search.SearchIndex): bf16 "
                         "(default), int8 (40 %% less memory; its best 2 re-scored exactly "
                         "from the bank's float16 features), fp32")
    ap.add_argument("--coarse-to-fine", action="store_true",
                    help="search coarse-to-fine (coarse views at twice the view spacing, every "
                         "3rd in-plane step, the best 64 refined: matcher.search.coarse_fine) "
                         "instead of scoring every template; for large banks")
    ap.add_argument("--query-rotations", metavar="DEG,...",
                    help="also search each query rotated by these in-plane angles and keep the "
                         "best-scoring one (matcher.search.query_rotation), e.g. "
                         "--query-rotations=-5,0,5 (with '=': the value starts with '-') for "
                         "banks without in-plane templates; default: the query as it is")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--resize", action="store_true", help="resize bank and query images that are "
                    "not at the model's input size (bilinear RGB, nearest masks); else refused")


def parse_args(argv=None):
    doc = evaluate.__doc__
    ap = argparse.ArgumentParser(prog="python -m matcher.eval", description=doc.split(
        "\n\n")[0], epilog=doc.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    # the groups in this order: the order of --help
    _add_io_args(ap)
    _add_protocol_args(ap)
    _add_metric_args(ap)
    _add_run_args(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    done = {}

    def work():
        done["out"] = evaluate.evaluate(args)

    rc = guard.run_report_cli("matcher.eval", Path(args.out), work, bad_input=(
        EvalError, BankError, CheckpointError, guard.OutputError, inputs.InputError, OSError,
        ValueError))
    if rc == 0:
        print(f"report: {done['out'] / 'report.md'}")
    return rc


# ------------------------------------------------------------------ matcher.compare
def compare_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m matcher.compare",
                                 description=compare.__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="metrics.json files of matcher.eval")
    ap.add_argument("--out", help="comparison.md path (default: beside the first report)")
    ap.add_argument("--append-to", help="a report.md to which the comparison is appended")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an existing --out (and its figures/comparison.png)")
    args = ap.parse_args(argv)
    return run_command("matcher.compare", lambda: print(compare.compare(args)),
                       bad_input=(ValueError,))


# ------------------------------------------------------------------ matcher.bop_score
def bop_score_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m matcher.bop_score",
                                 description=bop_score.__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="BOP results CSV")
    ap.add_argument("--root", type=Path, required=True, help="BOP dataset folder")
    ap.add_argument("--split", default="test", help="split folder inside ROOT (default test)")
    ap.add_argument("--models", type=Path, help="models folder (default ROOT/models)")
    ap.add_argument("--targets", type=Path, help="BOP target list (default: every instance "
                                                 "with visib_fract >= --visib-gt-min)")
    ap.add_argument("--visib-gt-min", type=float, default=0.1)
    ap.add_argument("--vsd", action="store_true", help="also AR_VSD (needs depth/) and AR")
    ap.add_argument("--out", type=Path, help="write the scores as JSON here")
    return ap


def bop_score_main(argv=None) -> int:
    args = bop_score_parser().parse_args(argv)

    def work():
        bop_score.run(args)  # prints the scores; the dict is for callers in Python

    return run_command("matcher.bop_score", work,
                       bad_input=(bop_score.ScoreError, BopFormatError, PlyError, ValueError,
                                  OSError))
