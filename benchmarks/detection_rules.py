"""Scoring rules of the detector replayed on recorded candidates (no network, seconds).

    python benchmarks/detection.py ... --candidates --set proposals=100 --out OUT
    python benchmarks/detection_rules.py OUT/detection.json --proposals 40,100

``benchmarks/detection.py --candidates`` keeps every verified proposal of every image with the
parts of its score (LINE-2D similarity, Sim*, edge agreement, Sim* margin). Here each named rule of
``RULES`` re-scores them; the first ``N`` proposals of each object stand for a detector that
verifies ``N`` (the proposals are recorded in rank order). Per rule and ``N``: the top-1 and
any-kept recall at IoU 0.5 and the mean AP50 against whole-object and visible boxes, after
the detector's own selection (``matcher.detection.detector.select`` with its defaults, but no
threshold), as ``detection_scoring`` scores a run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from detection_scoring import score

from matcher.detection.detector import DEFAULTS, Detection2D, select

SELECTION = {**DEFAULTS, "score_threshold": float("-inf")}  # every rule's scores kept

COLUMNS = ("obj_id", "bbox", "line2d", "sim", "edges", "margin")

RULES = {
    "sim": lambda c: c["sim"],
    "sim x line2d (default)": lambda c: c["sim"] * c["line2d"] / 100,
    "sim x line2d x edges": lambda c: c["sim"] * c["line2d"] / 100 * (1 + c["edges"]) / 2,
    "sim x line2d + margin": lambda c: c["sim"] * c["line2d"] / 100 + c["margin"],
}
INLIER_RULES = {  # recordings of detection.py --inliers N (the last column; -1 past the N)
    "inliers": lambda c: c["inliers"],
    "sim x line2d x (inliers / 800) ^ 0.5":
        lambda c: c["sim"] * c["line2d"] / 100 * (max(c["inliers"], 0) / 800) ** 0.5,
    "sim x line2d + 0.3 inliers / 100":
        lambda c: c["sim"] * c["line2d"] / 100 + 0.3 * max(c["inliers"], 0) / 100,
}


def replay(res: dict, rule, n: int, min_visib: float) -> dict:
    rows = []
    for r in res["images"]:
        # (recordings may carry more columns after these)
        cands = [dict(zip(COLUMNS, c[:len(COLUMNS)], strict=True), inliers=c[-1])
                 for c in r["candidates"]]
        seen: dict[int, int] = {}
        dets = []
        for c in cands:  # the first n of each object, in proposal order
            seen[c["obj_id"]] = seen.get(c["obj_id"], 0) + 1
            if seen[c["obj_id"]] <= n:
                dets.append(Detection2D(c["obj_id"], tuple(c["bbox"]), float(rule(c)),
                                        c["line2d"], c["sim"], -1))
        rows.append({"gts": r["gts"], "detections": [
            {"obj_id": d.obj_id, "bbox": list(d.bbox), "score": d.score}
            for d in select(dets, SELECTION)]})
    return {box: score(rows, min_visib, box)["total"] for box in ("bbox_obj", "bbox_visib")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("detection_json")
    ap.add_argument("--proposals", default="40,100", help="N,N,...: proposals verified")
    ap.add_argument("--rules", default="", help="names of RULES, comma-separated (default all)")
    ap.add_argument("--inliers", action="store_true", help="the recording has the refinement's "
                    "inliers (detection.py --inliers N): also replay INLIER_RULES")
    args = ap.parse_args(argv)
    rules = {**RULES, **INLIER_RULES} if args.inliers else RULES
    try:
        res = json.loads(Path(args.detection_json).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SystemExit(f"{args.detection_json}: not a detection.json ({err})") from err
    if not res["images"] or "candidates" not in res["images"][0]:
        raise SystemExit(f"{args.detection_json}: no candidates (run detection.py --candidates)")
    names = [s for s in args.rules.split(",") if s] or list(rules)
    unknown = [s for s in names if s not in rules]
    if unknown:
        raise SystemExit(f"--rules: unknown {unknown}; known: {list(rules)}")
    print("| rule | verified | top-1 (whole) | any (whole) | AP50 (whole) | top-1 (visible) |")
    print("|---|---|---|---|---|---|")
    for name in names:
        for n in (int(v) for v in args.proposals.split(",")):
            t = replay(res, rules[name], n, res["min_visib"])
            o, v = t["bbox_obj"], t["bbox_visib"]
            print(f"| {name} | {n} | {100 * o['recall_top1']:.1f} % | {100 * o['recall_any']:.1f}"
                  f" % | {o['mean_ap50']:.3f} | {100 * v['recall_top1']:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
