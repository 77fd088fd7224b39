"""Pose refinement beyond the nearest template: 2D-3D correspondences from local features, then
robust PnP and a featuremetric alignment (after FoundPose's idea; no training, no rendering at
run time).

    from matcher.refine import Refiner
    ref = Refiner(model, templates)                     # a FeatureNet and a TemplateTable
    out = ref.refine(crop_rgb, K_crop, [(row, R0, t0), ...])   # the search's best templates
    out.R_m2c, out.t_m2c, out.row, out.inliers, out.fallback

For each hypothesis (a template row with a coarse pose of the query crop):
1. The template's mask cells (``level``'s grid: stride 4 of the trunk, 56 x 56 at 224 px) with
   a depth are lifted to 3D in the object frame with the bank's depth, the template's ``K``
   and its pose (``X_m = R_t^T (d K_t^-1 (u, v, 1) - t_t)``, mm).
2. Guided matching, ``radii_px`` rounds: each 3D point is projected into the query with the
   current pose; its match is the query cell of highest cosine similarity within that radius
   (query px), kept when no other point claims that cell with a higher similarity.
3. The first round rejects outliers by a robust fit from the guess (``pnp="robust"``,
   ``matcher.robust_pnp``: graduated Cauchy IRLS; or ``"ransac"``: ``cv2.solvePnPRansac``), later
   rounds keep the matches within ``reproj_px`` of the current pose; ``cv2.solvePnPRefineLM``
   on those inliers gives the next pose. At most ``match_points`` template points are matched.
Each supported hypothesis's ``reseed`` rounds re-run steps 2-3 from the template nearest its
pose, and the one with the most inliers after them wins. Then the featuremetric stage
(``matcher.featuremetric``, ``featuremetric`` steps, ``fm_rounds`` rounds) aligns the points
and features of the ``fm_templates`` templates nearest the pose with the query's map by
Levenberg-Marquardt, depth included (``fm_depth``). With ``fm_select="cost"`` every distinct
supported hypothesis goes through it and the least cost wins instead. With fewer than
``min_inliers`` in every hypothesis, or a refined rotation further than ``max_change_deg`` from
its coarse one, the first coarse pose is returned and ``fallback`` is set.

Features (``level``; ``"auto"``: s4 with an EfficientNet-Lite trunk, else head): ``"s4"``,
the trunk's stride-4 map (EfficientNet-Lite block 2, 24
channels; ImageNet weights, frozen in every shipped model), sharper than the search's stride-8
cells; ``"s8"`` the trunk's stride-8 map; ``"head"`` the model's own output (any network).
Inputs: ``crop_rgb`` uint8 (H, W, 3) RGB at the model's input size, ``K_crop`` (3, 3) px;
poses ``R_m2c`` (3, 3), ``t_m2c`` (3,) mm, object to crop camera (OpenCV).
Deviation from FoundPose: no rendering of the refined pose; templates stand in for renders, so
the templates nearest to the pose give the 3D points of PnP and of the featuremetric stage.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from matcher.guided_match import guided_matches
from matcher.robust_pnp import project, robust_pnp
from posekit.config_merge import merge_config
from posekit.geometry.pose_error import geodesic_deg

DEFAULTS: dict = {
    "top_k": 5,  # templates refined per query: the search's best k (each a hypothesis)
    "level": "auto",  # features matched: "s4" / "s8" (trunk strides), "head" (the model's
    # output), "auto": s4 for an EfficientNet-Lite trunk (every shipped model), else head
    "radii_px": [16.0, 8.0],  # guided matching rounds: search radius around each projection
    "reproj_px": 4.0,  # inlier threshold of PnP, query px
    "iterations": 200,  # RANSAC iterations (first round, under "ransac"). 100 tie on the
    # validation scenes (AR 0.492 against 0.490 with the featuremetric stage) but flip 17 + 17
    # of their queries across Acc15's threshold: a coin toss per query; on the
    # LINEMOD-protocol scenes they cost 3-4 points of Acc15
    "pnp": "robust",  # first round's outlier rejection: "robust" (matcher.robust_pnp:
    # graduated Cauchy IRLS from the guess at 4, 2, 1 x reproj_px; deterministic), or "ransac"
    # (cv2.solvePnPRansac). On the validation scenes robust gave Acc15 54.8 % and AR 0.534
    # against RANSAC's 53.7 % and 0.490, at 0.8x its time
    "pnp_steps": 4,  # under "robust": Gauss-Newton steps (at most) per scale (8: AR 0.536)
    "match_points": 800,  # template points matched at most (evenly spread over the cells; 0:
    # every cell, 1,400-1,700 at 224 px; on the validation scenes 800 gave AR 0.533 against
    # 0.534, at 0.7x the time)
    "ransac_solver": "iterative",  # minimal solver of RANSAC: "iterative" (from the guess),
    # "epnp", "ap3p" (faster, worse on the validation scenes: 48.1 % Acc15)
    "min_inliers": 12,  # fewer in every hypothesis: the coarse pose is kept (a fallback)
    "max_change_deg": 45.0,  # a refined rotation further from its coarse one is rejected
    "cache_templates": 256,  # template feature maps kept in memory (least recently used out)
    "subpixel": False,  # True: each match's position refined by a parabola through the
    # similarities of its cell's 4 neighbours (no gain on the validation scenes: 48.9 % Acc15
    # with, 49.6 % without)
    "reseed": 1,  # rounds re-run from the template nearest the refined viewing direction
    # (its 3D points match the query better), starting at the refined pose
    "depth": "box",  # t_z of the refined pose: "pnp", or "box" (the coarse projective t_z,
    # the direction of t from PnP: PnP's depth is the least constrained of its six numbers;
    # chosen on the out-of-family validation scenes: AR_MSSD 0.456 against 0.428)
    "featuremetric": 15,  # Levenberg-Marquardt steps (at most) of the featuremetric stage
    # after PnP (matcher.featuremetric; 0: none); on the validation scenes 8 / 30 steps gave
    # AR 0.480 / 0.481 against 0.497 (with fm_select "cost")
    "fm_depth": True,  # True: that stage moves the depth too (the box's depth is PnP's
    # start; on the validation scenes AR 0.489 against 0.461, median translation error 8.0
    # against 10.4 mm)
    "fm_robust": 0.5,  # its Cauchy scale of the dissimilarity 1 - cos
    "fm_rounds": 2,  # rounds of that stage, each on the templates nearest its start (on the
    # validation scenes 2 gave AR 0.492 against 0.483, median rotation error 7.6 against 8.5
    # deg, for about 45 ms more per query)
    "fm_templates": 3,  # templates nearest the refined pose whose points it aligns
    "fm_points": 600,  # points it aligns at most (evenly spread over those templates' cells)
    "fm_min_cells": 16,  # maps with fewer cells a side skip that stage (a 32 px input's
    # head map has 4: bilinear alignment on it moves a right pose away)
    "fm_select": "inliers",  # the hypothesis kept: "inliers" (the most after the reseed
    # round, each counted against the template nearest its own pose; validation Acc15 59.3 %,
    # AR 0.549), "pnp_inliers" (the most before it: 56.3 %, 0.533), or "cost" (each
    # distinct supported one through the featuremetric stage, the least cost kept: 55.6 %)
    "fm_merge_deg": 3.0,  # under "cost": hypotheses PnP brought within this rotation of one
    # with more inliers (same object) are not aligned again
}
DEPTHS = ("pnp", "box")
SELECTS = ("inliers", "pnp_inliers", "cost")
PNPS = ("robust", "ransac", "both")
_SOLVERS = {"iterative": 0, "epnp": 1, "ap3p": 5}  # cv2.SOLVEPNP_ITERATIVE / EPNP / AP3P
LEVELS = ("auto", "s4", "s8", "head")


def _reprojection(X: np.ndarray, uv: np.ndarray, K: np.ndarray, R, t) -> np.ndarray:
    """(M,) px distances between ``uv`` and the projections of ``X`` (mm) under (R, t)."""
    Xc, _, p = project(X, K, np.asarray(R), np.asarray(t).reshape(3))
    return np.where(Xc[:, 2] > 1e-6, np.linalg.norm(p - uv, axis=1), np.inf)  # behind: inf


@dataclass
class Refined:
    R_m2c: np.ndarray  # (3, 3)
    t_m2c: np.ndarray  # (3,) mm
    row: int  # template row whose 3D points gave the pose (after the reseed round: the
    # template nearest the refined pose; the first hypothesis's on fallback)
    inliers: int  # PnP inliers of the winner (0 on fallback)
    fallback: bool  # True: no hypothesis was supported, the coarse pose is returned
    hypothesis: int = 0  # index (in the hypotheses given) of the one the winner started from


def make_config(overrides: dict | None = None) -> dict:
    cfg = merge_config(DEFAULTS, overrides, "refine config")
    if cfg["level"] not in LEVELS:
        raise ValueError(f"refine config level must be one of {LEVELS}, not {cfg['level']!r}")
    if cfg["pnp"] not in PNPS:
        raise ValueError(f"refine config pnp must be one of {PNPS}, not {cfg['pnp']!r}")
    if cfg["ransac_solver"] not in _SOLVERS:
        raise ValueError(f"refine config ransac_solver must be one of {sorted(_SOLVERS)}, not "
                         f"{cfg['ransac_solver']!r}")
    if cfg["featuremetric"] < 0 or cfg["fm_rounds"] < 1 or cfg["fm_templates"] < 1:
        raise ValueError(f"refine config: featuremetric >= 0, fm_rounds >= 1 and fm_templates "
                         f">= 1 are required, got {cfg}")
    if cfg["fm_select"] not in SELECTS or (cfg["fm_select"] == "cost" and
                                           cfg["featuremetric"] <= 0):
        raise ValueError(f"refine config fm_select must be one of {SELECTS} ('cost' with "
                         f"featuremetric > 0), not {cfg['fm_select']!r}")
    if cfg["depth"] not in DEPTHS:
        raise ValueError(f"refine config depth must be one of {DEPTHS}, not {cfg['depth']!r}")
    if cfg["top_k"] < 1 or cfg["min_inliers"] < 4 or cfg["reproj_px"] <= 0 or \
            not cfg["radii_px"] or min(cfg["radii_px"]) <= 0:
        raise ValueError(f"refine config: top_k >= 1, min_inliers >= 4, reproj_px > 0 and "
                         f"radii_px positive are required, got {cfg}")
    return cfg


class Refiner:
    def __init__(self, model, templates, config: dict | None = None):
        """``model``: the search's ``FeatureNet`` (its trunk gives the ``s4`` / ``s8`` maps);
        ``templates``: ``matcher.data.template_table.TemplateTable`` with ``depth`` and
        ``mask`` in its banks."""
        self.cfg = make_config(config)
        self.model = model
        self.templates = templates
        lite = hasattr(getattr(model, "trunk", None), "blocks")
        if self.cfg["level"] == "auto":
            self.cfg["level"] = "s4" if lite else "head"
        if self.cfg["level"] != "head" and not lite:
            raise ValueError(f"refine level {self.cfg['level']!r} needs an EfficientNet-Lite "
                             f"trunk; {getattr(model, 'name', model)} has none: use level "
                             f"'head'")
        self._cache: OrderedDict[int, tuple] = OrderedDict()

    # ------------------------------------------------------------------ features
    @torch.no_grad()
    def feature_map(self, rgb: np.ndarray) -> np.ndarray:
        """(C, h, w) float32 unit-norm features of one crop at ``level``."""
        from matcher.nets.image_input import to_tensor

        m = self.model
        x = to_tensor(rgb)[None]
        if self.cfg["level"] == "head":
            f = m(x)
        else:
            trunk = m.trunk
            z = trunk.stem(m.normalize(x))
            last = 2 if self.cfg["level"] == "s4" else trunk.last_s8
            for block in trunk.blocks[:last + 1]:
                z = block(z)
            f = z
        f = torch.nn.functional.normalize(f.float()[0], dim=0)
        return f.numpy()

    def _template(self, row: int) -> tuple:
        """(unit features (P, C) of the lifted cells, their 3D points (P, 3) mm, stride)."""
        if row in self._cache:
            self._cache.move_to_end(row)
            return self._cache[row]
        t = self.templates
        fmap = self.feature_map(t.image(row, "rgb"))
        C, h, w = fmap.shape
        size = t.image(row, "mask").shape[0]
        stride = size // h
        mask = t.image(row, "mask").astype(np.float32)[:h * stride, :w * stride]
        inside = mask.reshape(h, stride, w, stride).mean(axis=(1, 3)) > 0.5
        depth = t.image(row, "depth_mm").astype(np.float64)
        ci, cj = np.nonzero(inside)
        u, v = (cj + 0.5) * stride - 0.5, (ci + 0.5) * stride - 0.5  # cell centres, px
        d = depth[np.rint(v).astype(int).clip(0, size - 1),
                  np.rint(u).astype(int).clip(0, size - 1)]
        ok = d > 0
        X_c = d[ok, None] * (np.linalg.solve(t.K[row], np.stack([u[ok], v[ok],
                                                                 np.ones(ok.sum())]))).T
        X_m = (X_c - t.t_m2c[row]) @ t.R_m2c[row]  # R^T (X - t), row vectors
        entry = (fmap[:, ci[ok], cj[ok]].T.copy(), X_m, stride)
        self._cache[row] = entry
        if len(self._cache) > self.cfg["cache_templates"]:
            self._cache.popitem(last=False)
        return entry

    # ------------------------------------------------------------------ matching
    def _pnp(self, X, uv, K, R, t, ransac: bool):
        """(R, t, inliers) from the matches, or None. ``ransac``: outliers rejected from the
        guess (R, t) (``pnp``: the robust fit, RANSAC, or both with the more inliers kept),
        then Levenberg-Marquardt on the inliers; else (a pose already supported by a previous
        round) LM alone on the matches within ``reproj_px`` of the guess's projection."""
        if len(X) < self.cfg["min_inliers"]:
            return None
        K = np.asarray(K, np.float64)
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
        if not ransac:
            return self._lm(X, uv, K, R, t)
        out = []
        if self.cfg["pnp"] in ("robust", "both"):
            s = float(self.cfg["reproj_px"])
            out.append(self._lm(X, uv, K, *robust_pnp(X, uv, K, R, t, (4 * s, 2 * s, s),
                                                      self.cfg["pnp_steps"])))
        if self.cfg["pnp"] in ("ransac", "both"):
            out.append(self._ransac(X, uv, K, R, t))
        out = [o for o in out if o is not None]
        return max(out, key=lambda o: o[2]) if out else None  # the first of the most inliers

    def _ransac(self, X, uv, K, R, t):
        """``cv2.solvePnPRansac`` from the guess, then ``_lm`` from its pose; or None."""
        import cv2

        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, uv, K, None, cv2.Rodrigues(R)[0], t.reshape(3, 1).copy(),
            useExtrinsicGuess=True, iterationsCount=int(self.cfg["iterations"]),
            reprojectionError=float(self.cfg["reproj_px"]),
            flags=_SOLVERS[self.cfg["ransac_solver"]])
        if not ok or inl is None:
            return None
        return self._lm(X, uv, K, cv2.Rodrigues(rvec)[0], tvec[:, 0], inl[:, 0])

    def _lm(self, X, uv, K, R, t, inl=None):
        """(R, t, inliers): ``cv2.solvePnPRefineLM`` from (R, t) on the inliers ``inl``
        (default: the matches within ``reproj_px`` of its projection), the inliers counted
        anew after it; None with too few."""
        import cv2

        if inl is None:
            inl = np.flatnonzero(_reprojection(X, uv, K, R, t) < self.cfg["reproj_px"])
        if len(inl) < self.cfg["min_inliers"]:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, cv2.Rodrigues(R)[0],
                                          np.asarray(t, np.float64).reshape(3, 1).copy())
        R1, t1 = cv2.Rodrigues(rvec)[0], tvec[:, 0]
        return R1, t1, int((_reprojection(X, uv, K, R1, t1) < self.cfg["reproj_px"]).sum())

    def nearest_template(self, row: int, R: np.ndarray, t: np.ndarray) -> int:
        """The template of ``row``'s object nearest the pose: by rotation (in-plane included)
        when the object has in-plane variants, else by viewing direction (features are not
        invariant to the in-plane angle; a bank without variants has one per view)."""
        return self.nearest_templates(row, R, t, 1)[0]

    def nearest_templates(self, row: int, R: np.ndarray, t: np.ndarray, n: int) -> list[int]:
        """The ``n`` templates of ``row``'s object nearest the pose, nearest first."""
        from posekit.geometry.pose_error import view_dir_from_pose

        tt = self.templates
        rows = np.flatnonzero(tt.obj == tt.obj[row])
        if len(np.unique(tt.inplane_deg[rows])) > 1:  # max trace(R_t^T R): least geodesic
            score = np.einsum("nij,ij->n", tt.R_m2c[rows], R)
        else:
            score = tt.view_dir[rows] @ view_dir_from_pose(R, t)
        return [int(r) for r in rows[np.argsort(-score, kind="stable")[:max(1, int(n))]]]

    def featuremetric(self, qmap, K, row: int, R, t) -> tuple[np.ndarray, np.ndarray, float]:
        """The pose (R, t) moved by the featuremetric stage (``matcher.featuremetric``) on the
        points of the ``fm_templates`` templates nearest it, and its final cost."""
        from matcher.featuremetric import align

        if min(qmap.shape[1:]) < self.cfg["fm_min_cells"]:  # too coarse a map to align on
            return np.asarray(R, np.float64), np.asarray(t, np.float64), 0.0
        parts = [self._template(r) for r in
                 self.nearest_templates(row, R, t, self.cfg["fm_templates"])]
        feats = np.concatenate([p[0] for p in parts])
        X_m = np.concatenate([p[1] for p in parts])
        R1, t1, _, cost = align(qmap, K, R, t, feats, X_m, parts[0][2], {
            "iterations": self.cfg["featuremetric"], "depth": self.cfg["fm_depth"],
            "max_points": self.cfg["fm_points"],
            "robust": self.cfg["fm_robust"]})
        return R1, t1, cost

    def refine_one(self, qmap, K, row: int, R0, t0, check_change: bool = True,
                   ransac: bool = True):
        """(R, t, inliers) of one hypothesis, or None when PnP does not support it: outliers
        rejected in the first round (``pnp``; unless ``ransac`` is False: a pose already
        refined), LM after."""
        feats_t, X_m, stride = self._template(int(row))
        if 0 < self.cfg["match_points"] < len(X_m):  # evenly spread over the cells
            keep = np.linspace(0, len(X_m) - 1, int(self.cfg["match_points"])).round()
            feats_t, X_m = feats_t[keep.astype(int)], X_m[keep.astype(int)]
        R, t = np.asarray(R0, np.float64), np.asarray(t0, np.float64).reshape(3)
        result = None
        for i, radius in enumerate(self.cfg["radii_px"]):
            X, uv = guided_matches(feats_t, X_m, qmap, stride, np.asarray(K, np.float64), R, t,
                                   float(radius), self.cfg["subpixel"])
            result = self._pnp(X, uv, K, R, t, ransac and i == 0)
            if result is None:
                return None
            R, t = result[0], result[1]
        if check_change and float(geodesic_deg(R, R0)) > self.cfg["max_change_deg"]:
            return None
        return result

    def refine(self, crop_rgb: np.ndarray, K_crop: np.ndarray, hypotheses,
               query_map: np.ndarray | None = None) -> Refined:
        """The refined pose of a query crop from ``hypotheses`` [(template row, R0 (3, 3),
        t0 (3,) mm), ...] (best first; the first ``top_k`` are used)."""
        hypotheses = list(hypotheses)[:self.cfg["top_k"]]
        if not hypotheses:
            raise ValueError("refine: no hypothesis given")
        qmap = self.feature_map(crop_rgb) if query_map is None else query_map
        cands = []  # (row, R, t, inliers, hypothesis index) of the supported hypotheses
        for index, (row, R0, t0) in enumerate(hypotheses):
            if t0 is None or not np.all(np.isfinite(t0)):
                continue
            out = self.refine_one(qmap, K_crop, row, R0, t0)
            if out is not None:
                t_ref = out[1]
                if self.cfg["depth"] == "box":  # keep PnP's direction, the box's depth
                    t_ref = t_ref * (float(np.asarray(t0).reshape(3)[2]) / t_ref[2])
                cands.append((int(row), out[0], t_ref, out[2], index))
        if not cands:
            row, R0, t0 = hypotheses[0]
            t0 = np.full(3, np.nan) if t0 is None else np.asarray(t0, np.float64)
            return Refined(np.asarray(R0, np.float64), t0, int(row), 0, True)
        select = self.cfg["fm_select"]
        if select == "pnp_inliers":  # the first of the most inliers of the first rounds
            cands = [max(cands, key=lambda c: c[3])]
        elif select == "cost":
            cands = self._distinct(cands)
        done = [self._reseed(qmap, K_crop, *c[:4]) + (c[4],) for c in cands]
        if select == "inliers":  # the first of the most inliers after the reseed round,
            # each counted against the template nearest its own pose
            done = [max(done, key=lambda d: d[3])]
        done = [self._align(qmap, K_crop, *d) for d in done]
        best = min(done, key=lambda d: d[4])  # the least featuremetric cost (one if inliers)
        return Refined(best[1], best[2], best[0], best[3], False, best[5])

    def _distinct(self, cands: list) -> list:
        """The candidates, most inliers first, less those whose object and rotation (within
        ``fm_merge_deg``) repeat one with more inliers: PnP often brings neighbouring templates
        to one pose, and the featuremetric stage would repeat its work."""
        kept = []
        for c in sorted(cands, key=lambda c: -c[3]):
            if all(self.templates.obj[c[0]] != self.templates.obj[k[0]] or
                   float(geodesic_deg(c[1], k[1])) > self.cfg["fm_merge_deg"] for k in kept):
                kept.append(c)
        return kept

    def _reseed(self, qmap, K, row: int, R, t, inliers: int) -> tuple:
        """(row, R, t, inliers) of a supported hypothesis after the reseed rounds: PnP again
        from the template nearest its pose, kept when it has no fewer inliers."""
        best = (row, R, t, inliers)
        for _ in range(int(self.cfg["reseed"])):
            row = self.nearest_template(best[0], best[1], best[2])
            if row == best[0]:
                break
            out = self.refine_one(qmap, K, row, best[1], best[2], check_change=False,
                                  ransac=False)
            if out is None or out[2] < best[3]:
                break
            best = (row, out[0], out[1] if self.cfg["depth"] == "pnp" else
                    out[1] * (best[2][2] / out[1][2]), out[2])
        return best

    def _align(self, qmap, K, row: int, R, t, inliers: int, index: int) -> tuple:
        """(row, R, t, inliers, featuremetric cost, index) after the featuremetric stage
        (cost 0.0 without it)."""
        if self.cfg["featuremetric"] <= 0:
            return (row, R, t, inliers, 0.0, index)
        cost = 0.0
        for _ in range(int(self.cfg["fm_rounds"])):  # the nearest templates anew each round
            R, t, cost = self.featuremetric(qmap, K, row, R, t)
        return (row, R, t, inliers, cost, index)
