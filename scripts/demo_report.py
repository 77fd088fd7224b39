"""The report of ``scripts/demo.py``: ``OUT/report.md`` and the self-contained ``OUT/report.html``
(``matcher.evaluation.page``), the pictures and the headline table on the first screen."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np

from matcher.evaluation.page import Page

MAIN = "Sim* (M, O)"  # the paper's method among matcher.eval's ablation variants


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _se_pct(p: float, n: int) -> str:
    return f"{100 * p:.1f} +- {100 * np.sqrt(p * (1 - p) / max(n, 1)):.1f} %"


def _variants(rep: Path) -> dict:
    m = json.loads((rep / "metrics.json").read_text())
    return next(iter(m["sets"].values()))["variants"]


def _training(run: Path) -> list[dict]:
    """The validation records of a run's metrics.jsonl: epoch 0 is the untrained network."""
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if "acc15" in r and r.get("kind") in ("val", "epoch")]


def _chosen(val: list[dict]) -> dict:
    """The validation record of the run's ``DIR/best``: the highest Acc15, the first of equals
    (``RunDir.save_best`` replaces it only on a strictly higher one)."""
    return max(val, key=lambda r: r["acc15"])


def _photo_figures(photos: list[dict]) -> list[tuple[Path, str]]:
    seen, figs = set(), []
    for r in photos:
        path = Path(r["overlay"])
        if r["pose"] == "refined" and path not in seen and path.is_file():
            seen.add(path)
            figs.append((path, f"{r['split']} scene {r['scene_id']} image {r['im_id']}: refined "
                               f"pose of the shipped model drawn on the photo, from its box"))
    return figs


def headline(photos, reports: dict, val: list[dict], n_val: int) -> list[list[str]]:
    rows = []
    if photos:
        for pose in ("coarse", "refined"):
            got = [r for r in photos if r["pose"] == pose]
            ok = sum(r["view_err_deg"] < 15 for r in got)
            rows.append([f"real photographs from their boxes, {pose} pose", f"{ok} / {len(got)} "
                         f"within 15 deg; median MSPD "
                         f"{np.median([r['mspd_px'] for r in got]):.1f} px", str(len(got))])
    for name, label in (("shipped", "shipped model"), ("frozen", "its frozen trunk (no head)")):
        v = _variants(reports[name])[MAIN]
        rows.append([f"unseen objects, occluded scenes: {label}, Acc15",
                     f"{_pct(v['acc15'])} +- {100 * v['acc15_se']:.1f} (recognition "
                     f"{_pct(v['recognition']['overall'])})", str(v["queries"])])
    if val:
        best = _chosen(val)
        rows.append([f"short training run: validation Acc15, untrained -> chosen on "
                     f"validation (epoch {best['epoch']} of {val[-1]['epoch']})",
                     f"{_se_pct(val[0]['acc15'], n_val)} -> {_se_pct(best['acc15'], n_val)}",
                     str(n_val)])
    return rows


def _photo_table(page: Page, photos: list[dict], args) -> None:
    page.heading("Real photographs (BOP sample), from their 2D boxes")
    page.text("The LINEMOD cat frames and the Occlusion-LINEMOD frame with the can and the cat. "
              "The box is the ground truth's visible box (what a detector gives, no pose); the "
              f"template bank holds 71 views x {args.inplane_steps} in-plane angles per object, "
              "rendered from the CAD models. View error: the paper's (Acc15: under 15 deg); "
              "MSPD: BOP's, px at 640 px width (its thresholds are 5-50 px).")
    page.table(["frame", "object", "pose", "view error", "rotation error", "translation error",
                "MSPD", "Acc15"],
               [[f"{r['split']} {r['scene_id']}/{r['im_id']}", str(r["obj_id"]), r["pose"],
                 f"{r['view_err_deg']:.1f} deg", f"{r['rot_err_deg']:.1f} deg",
                 f"{r['t_err_mm']:.0f} mm (depth {r['depth_gt_mm']:.0f} mm)",
                 f"{r['mspd_px']:.1f} px", "yes" if r["view_err_deg"] < 15 else "no"]
                for r in photos])


def _unseen_table(page: Page, reports: dict) -> None:
    page.heading("Objects never seen in training, in occluded scenes")
    page.text("The L-block, dumbbell and bunny of the project's object set: no training pair, "
              "no choice was made on them. 71 upper-hemisphere templates each (about 15 deg "
              "apart), search over the three objects (recognition is part of the task). "
              "Ablations of the masked similarity: M, the template mask; O, Sim*'s occlusion "
              "threshold delta. +- one binomial standard error.")
    shipped, frozen = _variants(reports["shipped"]), _variants(reports["frozen"])
    page.table(["variant", "shipped Acc15", "shipped recognition", "frozen trunk Acc15",
                "frozen trunk recognition", "queries"],
               [[k, f"{_pct(v['acc15'])} +- {100 * v['acc15_se']:.1f}",
                 _pct(v["recognition"]["overall"]),
                 f"{_pct(frozen[k]['acc15'])} +- {100 * frozen[k]['acc15_se']:.1f}"
                 if k in frozen else "-",
                 _pct(frozen[k]["recognition"]["overall"]) if k in frozen else "-",
                 str(v["queries"])] for k, v in shipped.items()])
    figs = sorted((reports["shipped"] / "figures").glob("qualitative_*.png"))
    if figs:
        page.images([(figs[0], "shipped model: queries (left) and their retrieved templates")])
    page.text(f"Full reports: [shipped]({reports['shipped'].name}/report.md), "
              f"[frozen trunk]({reports['frozen'].name}/report.md) (in `unseen/`).")


def _training_table(page: Page, run: Path, val: list[dict], args) -> None:
    page.heading("A short training run")
    cfg = json.loads((run / "config.json").read_text())
    page.text(f"`python -m matcher.train` of the Base network at 64 px from random weights on "
              f"the training objects {args.train_objects}, validated every epoch on the "
              f"validation objects {cfg.get('val_objects')} (never trained on). Minutes of CPU: "
              f"it shows the design runs end to end; the model a user wants is the shipped one. "
              f"Checkpoint chosen on validation: `{run.name}/best`.")
    best = _chosen(val)
    shown = [r for r in val if r["epoch"] % 5 == 0 or r is best or r is val[-1]]
    page.table(["epoch", "validation Acc15", "training loss", ""],
               [[str(r["epoch"]), _pct(r["acc15"]),
                 f"{r['loss']:.3f}" if "loss" in r else "- (untrained)",
                 "chosen (`best`)" if r is best else ""] for r in shown])
    page.text("The chosen epoch is the best of all the validations, so its figure is "
              "optimistic by the spread of those (one standard error is shown in the table "
              "above); the test objects of the sections above were never used here.")


def write_report(out: Path, photos, reports: dict, run: Path, log: list, seconds: float,
                 args) -> tuple[Path, Path]:
    page = Page("template-pose: poses of objects from their CAD models alone")
    val = _training(run)
    n_val = int(val[0]["val_queries"]) if val else 0
    page.text("Each photo: the shipped model's pose drawn over the object (outline), beside the "
              "crop of its box and the nearest template; nothing of these objects was trained "
              "on, only their CAD models were rendered.")
    if photos:
        page.images(_photo_figures(photos))
    page.table(["what", "measured", "instances / queries"], headline(photos, reports, val, n_val))
    page.text(f"The whole job: {seconds / 60:.1f} min of stages on this machine "
              f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores). "
              f"Every figure has the stage command below that produced it.")
    if photos:
        _photo_table(page, photos, args)
    else:
        page.text("Real photographs: skipped (no BOP sample; `--bop DIR`).")
    _unseen_table(page, reports)
    _training_table(page, run, val, args)
    page.heading("Stages")
    page.table(["stage", "seconds", "command"],
               [[s["stage"], f"{s['seconds']:.0f}" + (" (an earlier run)" if s.get("skipped")
                                                      else ""),
                 f"`{s['command'].replace(str(out), 'OUT')}`"] for s in log])
    return page.write(out / "report")
