"""Score any file in BOP's results format with BOP's average recalls (6D localisation).

    python -m matcher.bop_score results.csv --root /data/bop/lmo [--split test] \\
        [--targets ROOT/test_targets_bop19.json] [--vsd] [--out scores.json]

Results: BOP's CSV (``scene_id,im_id,obj_id,score,R,t,time``; ``matcher.predict`` writes it,
so do the BOP challenge's methods). Ground truth: ``ROOT/SPLIT/SCENE/scene_gt.json``,
``scene_gt_info.json`` (``visib_fract``), ``scene_camera.json``; models: ``ROOT/models`` (or
``--models``: ``models_info.json`` with diameters and symmetries, ``obj_XXXXXX.ply``).

Targets: the instances a BOP target list names (``inst_count`` per image and object), else
every ground-truth instance whose ``visib_fract`` is at least ``--visib-gt-min`` (default 0.1,
as BOP'19). Matching, as bop_toolkit's ``pose_matching`` in localisation mode: per image and
object, the ``inst_count`` best-scoring estimates in score order, each matched to the unmatched
target with the smallest error below the threshold, separately for every threshold; the recall
of a threshold is the matched targets over all targets. Errors and thresholds:
``matcher.evaluation.bop_metrics`` (MSSD, MSPD at 640 px width; with ``--vsd`` the VSD of
``matcher.evaluation.vsd`` at delta 15 mm and tau 0.05-0.5 of the diameter, which needs the
frames' ``depth/``). Output: AR_MSSD, AR_MSPD (AR_VSD and AR with ``--vsd``), the number of
targets and of estimates, per object and overall, printed and written to ``--out`` as JSON.
"""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np

from matcher.evaluation.bop_metrics import (
    MSPD_THRESHOLDS_PX,
    MSSD_TAUS,
    REFERENCE_WIDTH_PX,
    VSD_DELTA_MM,
    VSD_TAUS,
    VSD_THRESHOLDS,
    bop_symmetries,
    mspd,
    mssd,
)
from matcher.evaluation.vsd import pose_vsd_taus


class ScoreError(ValueError):
    """Bad input; the message names the file or the argument."""


def _targets(args, scenes) -> dict:
    """(scene, im, obj) -> number of target instances."""
    from matcher.data.bop import read_test_targets

    if args.targets is not None:
        return {(t["scene_id"], t["im_id"], t["obj_id"]): t["inst_count"]
                for t in read_test_targets(args.targets)}
    out: dict = defaultdict(int)
    for sid, scene in scenes.items():
        info = scene.gt_info
        for im_id, insts in scene.gt.items():
            for k, g in enumerate(insts):
                v = 1.0 if info is None else float(info[im_id][k].get("visib_fract", 1.0))
                if v >= args.visib_gt_min:
                    out[(sid, im_id, g.obj_id)] += 1
    return dict(out)


class _Errors:
    """Errors of an estimate against each ground-truth instance of its object in its image."""

    def __init__(self, args, models: dict, scenes: dict):
        self.args, self.models, self.scenes = args, models, scenes
        self.syms = {o: bop_symmetries(info) for o, (_, _, info) in models.items()}
        self._frames: dict = {}

    def frame(self, sid: int, im: int):
        if (sid, im) not in self._frames:
            from matcher.data.bop import read_depth_mm
            from matcher.data.images import read_hw

            scene = self.scenes[sid]
            cam = scene.frame_camera(im)
            h, w = read_hw(scene.rgb_path(im), ScoreError)
            depth = None
            if self.args.vsd:
                path = scene.depth_path(im)
                if path is None:
                    raise ScoreError(f"--vsd: {scene.dir / 'depth'} has no image {im:06d}")
                depth = read_depth_mm(path, cam.depth_scale_mm)
            self._frames[(sid, im)] = (cam.K, (h, w), depth)
        return self._frames[(sid, im)]

    def of(self, est, gts: list) -> np.ndarray:
        """(G, 2 or 2 + len(VSD_TAUS)) normalised errors: MSSD / diameter, MSPD at 640 px,
        VSD per tau."""
        pts, faces, info = self.models[est.obj_id]
        K, hw, depth = self.frame(est.scene_id, est.im_id)
        d = float(info["diameter"])
        rows = []
        for g in gts:
            e = [mssd(est.R_m2c, est.t_m2c, g.R_m2c, g.t_m2c, pts, self.syms[est.obj_id]) / d,
                 mspd(est.R_m2c, est.t_m2c, g.R_m2c, g.t_m2c, K, pts, self.syms[est.obj_id])
                 * REFERENCE_WIDTH_PX / hw[1]]
            if depth is not None:
                e += list(pose_vsd_taus(pts, faces, K, est.R_m2c, est.t_m2c, g.R_m2c,
                                        g.t_m2c, depth, hw, np.asarray(VSD_TAUS) * d,
                                        VSD_DELTA_MM))
            rows.append(e)
        return np.asarray(rows, np.float64).reshape(len(gts), -1)


def _match(errors: list[np.ndarray], column: int, threshold: float, n_gt: int) -> int:
    """Targets matched at one threshold: estimates in score order, each to the unmatched
    target of least error below ``threshold``."""
    taken = np.zeros(n_gt, bool)
    for e in errors:
        cand = np.where(~taken & (e[:, column] < threshold), e[:, column], np.inf)
        if np.isfinite(cand).any():
            taken[int(np.argmin(cand))] = True
    return int(taken.sum())


def score(args) -> dict:
    from matcher.data.bop import BopScene, list_scene_ids
    from matcher.evaluation.refined import load_models
    from matcher.prediction.results import load_results_csv

    split = args.root / args.split
    if not split.is_dir():
        raise ScoreError(f"--root {args.root}: no split folder {split}")
    results = load_results_csv(args.results)
    scenes = {sid: BopScene(split, sid) for sid in list_scene_ids(split)}
    targets = _targets(args, scenes)
    models_dir = args.models or args.root / "models"
    models = load_models(models_dir, sorted({k[2] for k in targets}))
    errs = _Errors(args, models, scenes)
    by_key: dict = defaultdict(list)
    for r in results:
        by_key[(r.scene_id, r.im_id, r.obj_id)].append(r)
    cols = [(0, MSSD_TAUS, "AR_MSSD"), (1, MSPD_THRESHOLDS_PX, "AR_MSPD")]
    if args.vsd:
        cols.append((None, VSD_THRESHOLDS, "AR_VSD"))
    hits: dict = defaultdict(lambda: defaultdict(list))  # obj -> metric -> matched per th
    n_targets: dict = defaultdict(int)
    for (sid, im, obj), count in sorted(targets.items()):
        if sid not in scenes:
            raise ScoreError(f"{args.targets or split}: scene {sid} is not in {split}")
        gts = [g for g in scenes[sid].gt[im] if g.obj_id == obj]
        n_targets[obj] += count
        ests = sorted(by_key.get((sid, im, obj), []), key=lambda r: -r.score)[:count]
        e = [errs.of(r, gts) for r in ests]
        for col, ths, name in cols:
            cs = [col] if col is not None else list(range(2, 2 + len(VSD_TAUS)))
            hits[obj][name].append([[min(_match(e, c, th, len(gts)), count) for th in ths]
                                    for c in cs])
    return _summary(hits, n_targets, len(results), [c[2] for c in cols])


def _summary(hits, n_targets, n_results: int, names: list[str]) -> dict:
    def ar(objs) -> dict:
        n = sum(n_targets[o] for o in objs)
        out = {}
        for name in names:  # (images, columns, thresholds) matched, summed over images
            m = sum(np.asarray(hits[o][name]).sum(axis=0) for o in objs if hits[o][name])
            out[name] = float(np.mean(m) / n) if n else float("nan")
        if "AR_VSD" in out:
            out["AR"] = float(np.mean([out["AR_VSD"], out["AR_MSSD"], out["AR_MSPD"]]))
        return {**out, "targets": int(n)}

    objs = sorted(n_targets)
    return {"overall": ar(objs), "per_object": {str(o): ar([o]) for o in objs},
            "estimates": n_results}


def run(args) -> dict:
    """The scores of the parsed ``matcher.bop_score`` arguments, printed and, with ``--out``,
    written as JSON; bad input raises ``ScoreError`` (or the readers' errors)."""
    if not 0 <= args.visib_gt_min <= 1:
        raise ScoreError(f"--visib-gt-min must be in [0, 1], got {args.visib_gt_min}")
    if not args.results.is_file():
        raise ScoreError(f"{args.results}: results file not found")
    s = score(args)
    o = s["overall"]
    print(f"{args.results}: {o['targets']} targets, {s['estimates']} estimates: " + ", ".join(
        f"{k} {o[k]:.3f}" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD") if k in o))
    if args.out:
        args.out.write_text(json.dumps(s, indent=1) + "\n")
    return s
