"""Scoring rules of the detector replayed on recorded candidates (no network, seconds).

    python benchmarks/detection.py ... --candidates --set proposals=100 --out OUT
    python benchmarks/detection_rules.py OUT/detection.json --proposals 40,100

``benchmarks/detection.py --candidates`` keeps every verified proposal of every image with the
parts of its score (LINE-2D similarity, Sim*, edge agreement, Sim* margin, and the view and
in-plane gaps between the LINE-2D template and the verified one). Here each named rule of
``RULES`` re-scores them; the first ``N`` proposals of each object stand for a detector that
verifies ``N`` (the proposals are recorded in rank order). Per rule and ``N``: the top-1 and
any-kept recall at IoU 0.5 and the mean AP50 against whole-object and visible boxes, after
the detector's own selection (threshold 0 here, NMS 0.5, at most 5 per object), as
``detection_scoring`` scores a run.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from detection_scoring import score

from matcher.detection.boxes import nms

COLUMNS = ("obj_id", "bbox", "line2d", "sim", "edges", "margin", "view_gap", "inplane_gap")


def _view_ok(c) -> float:
    return 1.0 if c["view_gap"] <= 45.0 else 0.0


RULES = {
    "sim": lambda c: c["sim"],
    "sim x line2d (default)": lambda c: c["sim"] * c["line2d"] / 100,
    "sim x line2d x edges": lambda c: c["sim"] * c["line2d"] / 100 * (1 + c["edges"]) / 2,
    "sim x line2d + margin": lambda c: c["sim"] * c["line2d"] / 100 + c["margin"],
    "sim x line2d, view gap <= 45 deg first": lambda c: c["sim"] * c["line2d"] / 100
    + _view_ok(c),
    "sim x line2d - view gap / 180": lambda c: c["sim"] * c["line2d"] / 100
    - c["view_gap"] / 180,
    "sim x line2d x cos(view gap / 2)": lambda c: c["sim"] * c["line2d"] / 100
    * np.cos(np.radians(c["view_gap"]) / 2),
    "sim x line2d x cos(in-plane gap / 2)": lambda c: c["sim"] * c["line2d"] / 100
    * np.cos(np.radians(c["inplane_gap"]) / 2),
    "sim x line2d x (in-plane gap <= 45 deg)": lambda c: c["sim"] * c["line2d"] / 100
    * (0.5 + 0.5 * (c["inplane_gap"] <= 45.0)),
    "sim x line2d x cos(in-plane gap / 2) x cos(view gap / 2)": lambda c: c["sim"]
    * c["line2d"] / 100 * np.cos(np.radians(c["inplane_gap"]) / 2)
    * np.cos(np.radians(c["view_gap"]) / 2),
}


def _select(cands: list[dict], max_per_object: int = 5) -> list[dict]:
    out = []
    for o in sorted({c["obj_id"] for c in cands}):
        mine = [c for c in cands if c["obj_id"] == o]
        keep = nms(np.array([c["bbox"] for c in mine]), np.array([c["score"] for c in mine]),
                   0.5, max_per_object)
        out += [mine[i] for i in keep]
    return sorted(out, key=lambda c: -c["score"])


def replay(res: dict, rule, n: int, min_visib: float) -> dict:
    rows = []
    for r in res["images"]:
        cands = [dict(zip(COLUMNS, c, strict=True)) for c in r["candidates"]]
        seen: dict[int, int] = {}
        kept = []
        for c in cands:  # the first n of each object, in proposal order
            seen[c["obj_id"]] = seen.get(c["obj_id"], 0) + 1
            if seen[c["obj_id"]] <= n:
                kept.append({**c, "score": float(rule(c))})
        rows.append({"gts": r["gts"], "detections": _select(kept)})
    return {box: score(rows, min_visib, box)["total"] for box in ("bbox_obj", "bbox_visib")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("detection_json")
    ap.add_argument("--proposals", default="40,100", help="N,N,...: proposals verified")
    ap.add_argument("--rules", default="", help="names of RULES, comma-separated (default all)")
    args = ap.parse_args(argv)
    res = json.loads(open(args.detection_json).read())
    if not res["images"] or "candidates" not in res["images"][0]:
        raise SystemExit(f"{args.detection_json}: no candidates (run detection.py --candidates)")
    names = [s for s in args.rules.split(",") if s] or list(RULES)
    print("| rule | verified | top-1 (whole) | any (whole) | AP50 (whole) | top-1 (visible) |")
    print("|---|---|---|---|---|---|")
    for name in names:
        for n in (int(v) for v in args.proposals.split(",")):
            t = replay(res, RULES[name], n, res["min_visib"])
            o, v = t["bbox_obj"], t["bbox_visib"]
            print(f"| {name} | {n} | {100 * o['recall_top1']:.1f} % | {100 * o['recall_any']:.1f}"
                  f" % | {o['mean_ap50']:.3f} | {100 * v['recall_top1']:.1f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
