"""Pose of an object in one image crop: the programmatic entry point for applications.

    from matcher.engine.estimator import PoseEstimator
    est = PoseEstimator("runs/base", ["bank.h5"])          # features from the banks (or computed)
    hyps = est.estimate(crop_rgb, K_crop, box_xywh, k=5)    # best first
    hyps[0].obj_id, hyps[0].R_m2c, hyps[0].t_m2c, hyps[0].score
    best = est.refine(crop_rgb, K_crop, hyps)                # PnP refinement (matcher.refine)

Input: ``crop_rgb`` uint8 (H, W, 3) RGB (or float in [0, 1]), the query crop made with the same
geometry as the templates (``posekit.geometry.crops``: virtual box or box crop); ``K_crop`` (3, 3)
its intrinsics in px; ``box_xywh`` the object's box in the crop in px (integer pixel centres;
e.g. from a detector's mask via ``matcher.engine.pose.bbox_of_mask``). Output: ``Hypothesis``
list, ``R_m2c`` (3, 3) and ``t_m2c`` (3,) mm in the crop camera (OpenCV), object to camera;
``t_m2c`` by projective distance (supplementary Eqs. 8-10). Banks and crops whose image size
differs from the model's input size are refused (``ValueError``) unless ``resize=True`` (the
rule: ``matcher.nets.image_input.fit``). ``query_rotations=(-5, 0, 5)``: the crop is also searched
turned in-plane by these angles (``matcher.search.query_rotation``; for banks without in-plane
templates and rolled crops); each hypothesis records its ``query_rotation_deg`` and its
``R_m2c`` is already turned back into the crop's frame. The score: ``scoring=Scoring(...)``
(``matcher.search.scoring``) or ``delta=`` (Sim* at that threshold); default the checkpoint's.
``checkpoint``: a run directory, ``pretrained[:NAME]`` or a resolved
``matcher.nets.checkpoint.Checkpoint`` (its model is shared, not loaded again).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from matcher.engine.engine import Engine
from matcher.engine.pose import bbox_of_mask, projective_translation
from matcher.nets.checkpoint import Checkpoint
from matcher.nets.image_input import check_size, fit, size_message, to_tensor
from matcher.search.query_rotation import rotate_images, unrotate
from matcher.search.scoring import Scoring, check_delta
from template_bank import Bank

RESIZE_HOW = "pass resize=True to resize"


@dataclass
class Hypothesis:
    obj_id: int
    template: int  # row of the search index (banks concatenated in the order given)
    score: float
    R_m2c: np.ndarray  # (3, 3)
    t_m2c: np.ndarray | None  # (3,) mm, None without a box
    view_dir: np.ndarray  # (3,) unit, object frame
    query_rotation_deg: float = 0.0  # the query rotation the template was matched under
    refined: bool = False  # True: R_m2c / t_m2c are the PnP refinement (PoseEstimator.refine)


class PoseEstimator:
    def __init__(self, checkpoint, banks, *, device: str = "cpu", objects=None,
                 resize: bool = False, progress: bool = False, precision: str = "float32",
                 query_rotations=(0.0,), scoring: Scoring | None = None,
                 delta: float | None = None):
        """``progress``: a tqdm bar while a bank's missing features are computed, in
        ``precision`` (``matcher.nets.inference``; banks that have them are used as they are).
        ``scoring``: how templates are scored (``matcher.search.scoring.Scoring``), or
        ``delta``: Sim* at that occlusion threshold; default the checkpoint's Sim*."""
        if scoring is not None and delta is not None:
            raise ValueError("give scoring or delta, not both (Scoring holds the delta)")
        if delta is not None:
            scoring = Scoring(check_delta(delta, "delta"))
        if scoring is not None and not isinstance(scoring, Scoring):
            raise TypeError(f"scoring must be a matcher.search.scoring.Scoring, not {scoring!r}")
        ck = Checkpoint.resolve(checkpoint)
        banks = [str(b) for b in banks]
        for path in banks:  # the one size check of the banks, before any feature is computed
            with Bank(path) as bank:
                check_size(bank, ck.input_size, resize, RESIZE_HOW)
        self._engine = Engine(ck, banks, device=device, progress=progress, objects=objects,
                              precision=precision, query_rotations=query_rotations)
        self.scoring = self._engine.scoring if scoring is None else scoring
        self.resize = resize
        self._box_cache: dict[int, np.ndarray] = {}
        self._refiner = None
        self._forward = None  # the traced network of features_many, made at its first call
        self._obj_ids = sorted(int(o) for o in np.unique(self._engine.templates.obj))

    def features(self, crop_rgb: np.ndarray) -> np.ndarray:
        """Float32 features ``(V, C, h, w)`` of the crop, one per query rotation (V = 1
        without ``query_rotations``)."""
        model = self._engine.model
        if crop_rgb.ndim != 3 or crop_rgb.shape[2] != 3:
            raise ValueError(f"crop_rgb must be (H, W, 3) RGB, got {crop_rgb.shape}")
        size = model.input_size
        if crop_rgb.shape[:2] != (size, size) and not self.resize:
            raise ValueError(size_message("crop_rgb", crop_rgb.shape[:2], size, RESIZE_HOW))
        with torch.no_grad():
            x = fit(to_tensor(crop_rgb), size)[None].to(self._engine.device)
            x = torch.cat([rotate_images(x, a) for a in self._engine.rotations])
            return model(x).float().cpu().numpy()

    def features_many(self, crops: np.ndarray) -> np.ndarray:
        """Float32 features ``(N, V, C, h, w)`` of crops ``(N, S, S, 3)`` uint8 RGB at the
        model's input size: the network traced and frozen as ``matcher.index`` runs it
        (``matcher.nets.inference``; the same features within 1e-5 relative, 1.5x faster on the
        CPU), in its batches (2 at 224 px on the CPU)."""
        from matcher.nets.inference import forward_batch, inference_forward

        crops = np.asarray(crops)
        engine = self._engine
        size = engine.model.input_size
        if crops.ndim != 4 or crops.shape[1:] != (size, size, 3):
            raise ValueError(f"crops must be (N, {size}, {size}, 3) RGB, got {crops.shape}")
        if self._forward is None:
            self._forward = inference_forward(engine.model, "float32", engine.device)
        batch, v, out = forward_batch(size, engine.device), len(engine.rotations), []
        for i in range(0, len(crops), batch):
            x = torch.stack([to_tensor(c) for c in crops[i:i + batch]]).to(engine.device)
            x = torch.cat([rotate_images(x, a) for a in engine.rotations])
            f = self._forward(x).float().cpu().numpy()
            out.append(f.reshape(v, -1, *f.shape[1:]).swapaxes(0, 1))
        return np.concatenate(out) if out else np.zeros((0, v), np.float32)

    def template_box(self, row: int) -> np.ndarray:
        """Pixel-edge box (x, y, w, h) of template ``row``'s mask (``bbox_of_mask``), cached."""
        if row not in self._box_cache:
            self._box_cache[row] = bbox_of_mask(self._engine.templates.image(row, "mask"))
        return self._box_cache[row]

    def estimate(self, crop_rgb: np.ndarray, K_crop: np.ndarray | None = None,
                 box_xywh=None, k: int = 1, obj_id: int | None = None) -> list[Hypothesis]:
        """Top-``k`` pose hypotheses; ``obj_id`` restricts the search to one object."""
        return self.search(self.features(crop_rgb), K_crop, box_xywh, k, obj_id)

    @property
    def delta(self) -> float:
        """Sim*'s occlusion threshold of the search (``scoring.delta``)."""
        return self.scoring.delta

    @property
    def model(self):
        """The network (``matcher.nets.feature_net.FeatureNet``)."""
        return self._engine.model

    def refine(self, crop_rgb: np.ndarray, K_crop: np.ndarray, hyps: list[Hypothesis],
               config: dict | None = None) -> Hypothesis:
        """The best of ``hyps`` (with translations: pass ``box_xywh`` to :meth:`estimate`)
        refined by PnP on local-feature matches (``matcher.refine``); the first hypothesis
        unchanged when PnP supports none (``refined`` False)."""
        from dataclasses import replace

        from matcher.refine import Refiner

        if self._refiner is None or config is not None:
            self._refiner = Refiner(self.model, self.templates, config)
        res = self._refiner.refine(crop_rgb, K_crop, [(h.template, h.R_m2c, h.t_m2c)
                                                     for h in hyps])
        if res.fallback:
            return hyps[0]
        win = hyps[res.hypothesis]
        return replace(win, R_m2c=res.R_m2c, t_m2c=res.t_m2c, refined=True)

    @property
    def obj_ids(self) -> list[int]:
        """The objects of the banks, sorted."""
        return list(self._obj_ids)

    @property
    def templates(self):
        """The banks' rows (``matcher.data.template_table.TemplateTable``), in search order."""
        return self._engine.templates

    def search(self, feats: np.ndarray, K_crop: np.ndarray | None = None, box_xywh=None,
               k: int = 1, obj_id: int | None = None) -> list[Hypothesis]:
        """:meth:`estimate` from the crop's features (``features(crop_rgb)``, (1, ...))."""
        engine = self._engine
        if obj_id is not None and obj_id not in self._obj_ids:
            raise ValueError(f"object {obj_id} is not in the banks (objects {self.obj_ids})")
        if len(feats) != len(engine.rotations):
            raise ValueError(f"features of {len(feats)} crops given, expected one per query "
                             f"rotation ({len(engine.rotations)}): pass features(crop_rgb)")
        rows = engine.index.rows_of([obj_id]) if obj_id is not None else engine.search_rows
        hits = engine.index.topk(feats, k, rows=rows, scoring=self.scoring)
        # the best k (template, rotation) pairs over all rotations, a template once
        order = np.argsort(-hits.scores, axis=None, kind="stable")
        best: dict[int, tuple[float, float]] = {}
        for flat in order:
            v, j = np.unravel_index(flat, hits.scores.shape)
            row = int(hits.rows[v, j])
            if row not in best and len(best) < k:
                best[row] = (float(hits.scores[v, j]), engine.rotations[v])
        t = engine.templates
        out = []
        for row, (score, rot) in best.items():
            trans = None
            if box_xywh is not None and K_crop is not None:
                trans = projective_translation(t.t_m2c[row], t.K[row], self.template_box(row),
                                               K_crop, box_xywh)
            R = unrotate(t.R_m2c[row], t.t_m2c[row], rot)[0]
            out.append(Hypothesis(int(t.obj[row]), int(row), score, R, trans,
                                  t.view_dir[row].copy(), rot))
        return out
