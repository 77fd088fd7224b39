"""Report files of an evaluation: metrics.json, CSVs, Markdown tables and figures.

``write_report(results, out_dir)`` writes, into ``out_dir``:

* ``metrics.json`` -- everything: for each query set and variant the summary of
  ``matcher.evaluation.metrics.summarize`` (``acc15``, ``mean_pose_error_deg``, ``recognition``
  overall and per object, ...) and the variant's ``scoring`` (``delta``, ``use_mask``,
  ``use_occlusion``: ``matcher.search.scoring.Scoring``; null for global descriptors); the
  top-level ``acc15`` / ``mean_pose_error_deg`` / ``recognition`` are those of the first query
  set with the default variant (Sim*);
* ``metrics.csv`` -- one line per (query set, variant, object or "all");
* ``predictions.csv`` -- one line per query of the default variant (retrieved template, score,
  errors, predicted translation);
* ``table2.md`` -- laid out like the paper's Table 2: one row per variant, one column per query
  set, Acc15 in %;
* ``report.md`` -- the run, the tables, the per-object numbers and the figures;
* ``figures/qualitative_<set>.png`` and ``figures/per_object_acc15_<set>.png``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from matcher.evaluation.metrics import binomial_se


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def one_decimal(x) -> str:
    """A value of the tables and the console line (degrees, mm): one decimal, "-" when
    missing."""
    return "-" if x is None else f"{x:.1f}"


def _pm(p, n: int) -> str:
    """A rate in % with its binomial standard error: ``25.0 +- 4.0``."""
    if p is None:
        return "-"
    return f"{100 * p:.1f} +- {100 * binomial_se(p, n):.1f}"


def table2(results: dict) -> str:
    sets = list(results["sets"])
    variants = list(results["sets"][sets[0]]["variants"])
    head = "| method | " + " | ".join(sets) + " |"
    lines = [head, "|" + "---|" * (len(sets) + 1)]
    for v in variants:
        cells = [_pm(x.get("acc15"), x.get("queries", 0)) for x in
                 (results["sets"][s]["variants"].get(v, {}) for s in sets)]
        lines.append(f"| {results['method']}, {v} | " + " | ".join(cells) + " |")
    return ("Acc15 (%, +- one binomial standard error): pose error < 15 deg and correct "
            f"object ({results['protocol']}).\n\n" + "\n".join(lines) + "\n")


def _per_object_table(summary: dict, names: dict) -> str:
    lines = ["| object | queries | Acc15 (%) | recognition (%) | mean pose error (deg) | "
             "median (deg) |" + (" VSD recall (%) |" if "vsd_recall" in summary else ""),
             "|---|---|---|---|---|---|" + ("---|" if "vsd_recall" in summary else "")]
    pm = _pm
    rows = list(summary["per_object"].items()) + [("all", summary)]
    for obj, s in rows:
        label = "**all**" if obj == "all" else f"{obj} {names.get(int(obj), '')}".strip()
        rec = s["recognition"] if obj != "all" else s["recognition"]["overall"]
        n = s["queries"]
        line = (f"| {label} | {n} | {pm(s['acc15'], n)} | {pm(rec, n)} | "
                f"{one_decimal(s['mean_pose_error_deg'])} | "
                f"{one_decimal(s['median_pose_error_deg'])} |")
        if "vsd_recall" in summary:
            line += f" {pm(s.get('vsd_recall'), n)} |"
        lines.append(line)
    return "\n".join(lines) + "\n"


POSE_KEYS = ("median_rotation_error_deg", "median_translation_error_mm", "AR_VSD", "AR_MSSD",
             "AR_MSPD", "AR")


def pose_table(entry: dict) -> str:
    """The variants that report pose errors (the default one, ``refined``): Acc15, the
    median rotation / translation errors and BOP's average recalls (``--models``)."""
    rows = [(v, s) for v, s in entry["variants"].items() if "median_rotation_error_deg" in s]
    if not rows:
        return ""
    lines = ["| variant | Acc15 (%) | median rotation error (deg) | median translation error "
             "(mm) | AR_VSD | AR_MSSD | AR_MSPD | AR |", "|---|---|---|---|---|---|---|---|"]
    for v, s in rows:
        ar = [f"{s[k]:.3f}" if k in s else "-" for k in POSE_KEYS[2:]]
        lines.append(f"| {v} | {_pm(s['acc15'], s['queries'])} | "
                     f"{one_decimal(s['median_rotation_error_deg'])} | "
                     f"{one_decimal(s['median_translation_error_mm'])} | " + " | ".join(ar) + " |")
    return "\n".join(lines) + "\n"


def _csv_rows(results: dict):
    for qs, entry in results["sets"].items():
        for v, s in entry["variants"].items():
            items = [("all", s)] + list(s["per_object"].items())
            for obj, x in items:
                rec = x["recognition"]["overall"] if obj == "all" else x.get("recognition")
                yield {"query_set": qs, "variant": v, "object": obj, "queries": x["queries"],
                       "failures": x.get("failures"), "acc15": x.get("acc15"),
                       "acc15_se": x.get("acc15_se"), "recognition": rec,
                       "mean_pose_error_deg": x.get("mean_pose_error_deg"),
                       "median_pose_error_deg": x.get("median_pose_error_deg"),
                       "vsd_recall": x.get("vsd_recall"),
                       **{k: (x.get(k) if obj == "all" else None) for k in POSE_KEYS}}


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _counts_line(entry: dict) -> str:
    c = entry["counts"]
    line = f"{c['evaluated']} queries evaluated (of {c['queries_in_file']} in the file)"
    if c.get("no_templates"):
        line += (f"; {c['no_templates']} of objects without templates "
                 f"{c.get('objects_without_templates')} count as misses")
    if "searched_objects" in entry:
        line += f"; searched over the templates of objects {entry['searched_objects']}"
    return line + "."


def predictions_rows(qs: str, pred: dict) -> list[dict]:
    rows = []
    for i in range(len(pred["row"])):
        t = pred.get("pred_t_m2c", np.full((len(pred["row"]), 3), np.nan))[i]
        rows.append({"query_set": qs, "query_row": int(pred["row"][i]),
                     "obj_id": int(pred["obj_id"][i]), "pred_obj_id": int(pred["pred_obj"][i]),
                     "pred_template": int(pred["pred_template"][i]),
                     "score": round(float(pred["score"][i]), 5),
                     "pose_error_deg": round(float(pred["pose_error_deg"][i]), 3),
                     "acc15": bool(pred["acc15"][i]),
                     "vsd_error": (round(float(pred["vsd_error"][i]), 4)
                                   if "vsd_error" in pred else ""),
                     "pred_t_m2c_mm": " ".join(f"{v:.1f}" for v in t)})
    return rows


def _scoring_name(summary: dict) -> str:
    """``Sim*, delta = 0.2`` for the scoring a variant recorded (``metrics.json`` ``scoring``)."""
    sc = summary.get("scoring")
    if sc is None:  # global descriptors: one cosine per pair
        return "cosine"
    name = "Sim*" if sc["use_occlusion"] else "Sim"
    name += "" if sc["use_mask"] else " without M"
    return name + (f", delta = {sc['delta']:g}" if sc["use_occlusion"] else "")


def write_report(results: dict, out: Path, predictions: dict, figures: dict) -> None:
    """``results``: JSON-ready dict (see module doc); ``predictions``: set -> default-variant
    per-query arrays; ``figures``: set -> {"qualitative": path, "bars": path} (relative)."""
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(results["sets"].values()))["variants"]
    main = next(iter(first.values()))
    results = {**results, "acc15": main["acc15"], "acc15_se": main.get("acc15_se"),
               "queries": main["queries"],
               "mean_pose_error_deg": main["mean_pose_error_deg"],
               "recognition": main["recognition"]}
    (out / "metrics.json").write_text(json.dumps(results, indent=1) + "\n")
    _write_csv(out / "metrics.csv", list(_csv_rows(results)))
    _write_csv(out / "predictions.csv",
               [r for qs, p in predictions.items() for r in predictions_rows(qs, p)])
    t2 = table2(results)
    (out / "table2.md").write_text(t2)
    names = {int(k): v for k, v in results.get("object_names", {}).items()}
    first_set = next(iter(results["sets"]))
    first_fig = figures.get(first_set, {}).get("qualitative")
    arch = results["model"]
    md = [f"# Evaluation: {results['method']}", ""]
    if first_fig:  # the report opens with pictures: query | GT | retrieved | similarity
        md += [f"![qualitative results, {first_set}]({first_fig})", ""]
    md += [f"**{first_set}: Acc15 {_pct(main['acc15'])} +- {_pct(main.get('acc15_se'))} %, "
           f"recognition {_pct(main['recognition']['overall'])} +- "
           f"{_pct(main.get('recognition_se'))} %, mean pose error "
           f"{one_decimal(main['mean_pose_error_deg'])} deg** ({main['queries']} queries; "
           f"{next(iter(first))}; +- one binomial standard error).", "",
           f"- checkpoint: `{results['checkpoint']}` (sha256 {results['checkpoint_sha256'][:12]}, "
           f"model `{arch.get('name')}`, input {arch.get('input_size')} px, C = "
           f"{arch.get('feature_dim')})",
           f"- template banks: {', '.join(f'`{b}`' for b in results['banks'])} "
           f"({results['templates']} templates, objects {results['template_objects']})",
           f"- protocol: {results['protocol']}", ""]
    for qs, entry in results["sets"].items():
        fig = figures.get(qs, {})
        main_s = next(iter(entry["variants"].values()))
        md += [f"## Query set `{qs}`", "", _counts_line(entry), ""]
        md += [f"> warning: {w}" for w in entry.get("warnings", [])]
        md += [""] if entry.get("warnings") else []
        if fig.get("qualitative") and qs != first_set:
            md += [f"![qualitative results]({fig['qualitative']})", ""]
        if fig.get("qualitative"):
            md += ["Qualitative grid (above for the first query set): query, ground-truth "
                   "template (nearest view of the right object), retrieved template (green "
                   "frame: Acc15 correct), per-cell similarity of the retrieved template "
                   "(darkened: outside its mask).", ""]
        if pose := pose_table(entry):
            md += ["### Pose accuracy (rotation, translation, BOP's average recalls)", "",
                   pose, ""]
        md += [f"### Per object (default variant: {_scoring_name(main_s)})", "",
               _per_object_table(main_s, names), ""]
        if fig.get("bars"):
            md += [f"![per-object Acc15]({fig['bars']})", ""]
    md += ["## Table 2 layout", "", t2, ""]
    (out / "report.md").write_text("\n".join(md))
