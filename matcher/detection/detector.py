"""Objects in a whole photo: LINE-2D proposals, verified by the pose search's own Sim*.

    from matcher.detection.detector import Detector
    det = Detector(estimator, ["bank.h5"])              # estimator: a PoseEstimator over the
    found = det.detect(rgb, K)                          # banks' box crops (matcher.predict's)
    found[0].obj_id, found[0].bbox, found[0].score      # best first
    cands = det.candidates(rgb, K)                      # every verified proposal, and
    det.select(cands)                                   # the same as det.detect(rgb, K)

Input: ``rgb`` (H, W, 3) uint8 RGB, ``K`` (3, 3) px. Output: ``Detection2D`` list, best first,
boxes ``(x, y, w, h)`` px in BOP convention, ``score`` in [0, 1].

The method (no training; the bank is all it needs):

1. **Proposals** (``matcher.detection.line2d``): LINE-2D templates made from the bank's renders
   at the scales the distance range implies, matched over the photo; the best
   ``proposals`` boxes per object after non-maximum suppression.
2. **Verification**: each proposal box is cropped as ``matcher.predict`` crops a detection
   (the square of its longer side, ``posekit.geometry.crops.bbox_crop``), its features are
   computed by the pose network and searched among the object's box-cropped templates; the
   best template's Sim* is the evidence that the box holds the object.
3. **Score**: ``score = sim_star * (similarity / 100) ** line2d_power``, then non-maximum
   suppression across each object's verified boxes, at most ``max_per_object`` per object and
   none under ``score_threshold``.

Deviation: the paper takes ground-truth crops and has no detector; CNOS-style detectors need
SAM and DINOv2 on a GPU. This one reuses what a template bank holds. The configuration
(``DEFAULTS``, merged with overrides by ``posekit.config_merge``; unknown keys refused) was
chosen on the out-of-family validation frames (docs/detection.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from matcher.detection.boxes import nms
from matcher.detection.line2d import Line2DTemplates, Proposal, gradient_magnitude
from posekit.config_merge import merge_config
from posekit.geometry.crops import bbox_crop

DEFAULTS = {
    # -- LINE-2D proposals (matcher.detection.line2d)
    "view_level": 1,  # views on icosphere levels <= 1 (level 1: 30 deg apart)
    "inplane_step_deg": 15.0,  # each view turned in the image plane every 15 deg
    "distance_mm": [300.0, 1500.0],  # object distances the photos may show (sets the scales)
    "scale_step": 1.2,  # ratio between neighbouring template scales
    "line2d_threshold": 75.0,  # LINE-2D similarity [0, 100] a proposal needs
    "line2d_T": [5, 8],  # px, LINE-2D's spreading per pyramid level (OpenCV's default LINE)
    "line2d_features": 63,  # gradient features per template (OpenCV's default)
    "pool": 300,  # per object: the best LINE-2D boxes after NMS, re-ranked by edge agreement
    "edge_weight": 0.2,  # rank = similarity / 100 + edge_weight * edge agreement ([-1, 1])
    "proposals": 40,  # per object: the best of the pool, each verified by the pose search
    # -- verification and output
    "line2d_power": 1.0,  # weight of LINE-2D's similarity in the score
    "nms_iou": 0.5,  # boxes overlapping more are the same detection
    "score_threshold": 0.4,  # detections under it are dropped
    "max_per_object": 5,  # detections kept per object and image
}


MARGIN_K = 10  # a true object matches some views far better than the others; clutter, all alike


@dataclass(frozen=True)
class Detection2D:
    """One detection: object, box ``(x, y, w, h)`` px, score in [0, 1] and its two parts."""

    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float
    line2d: float  # LINE-2D similarity of the proposal, [0, 100]
    sim_star: float  # Sim* of the best template of the box crop, [0, 1]
    template: int  # that template's row in the estimator's search table
    edges: float = 0.0  # edge agreement of the proposal with its template, [-1, 1]
    margin: float = 0.0  # Sim* of the best template minus that of the MARGIN_K-th best


@dataclass
class DetectorTiming:
    """Seconds spent per stage of the last image."""

    line2d_s: float = 0.0
    verify_s: float = 0.0


class Detector:
    def __init__(self, estimator, banks, *, box_scale: float = 1.0, config: dict | None = None,
                 cache_dir=None):
        """``estimator``: a ``matcher.engine.estimator.PoseEstimator`` over the box-cropped
        banks (``matcher.data.bbox_banks``); ``banks``: the source banks (their renders make the
        LINE-2D templates, cached beside them or in ``cache_dir``). ``config`` overrides
        ``DEFAULTS``."""
        self.cache_dir = cache_dir
        self.cfg = merge_config(DEFAULTS, config or {}, "detector config")
        self.est = estimator
        self.banks = [str(b) for b in banks]
        self.box_scale = float(box_scale)
        self.size = estimator.model.input_size
        self._line2d: dict[tuple[str, int, float], Line2DTemplates] = {}
        self.timing = DetectorTiming()

    def line2d(self, bank: str, obj_id: int, f_photo: float) -> Line2DTemplates:
        """The LINE-2D templates of one object of one bank at one focal length (built once,
        cached beside the bank or in ``cache_dir``)."""
        key = (bank, int(obj_id), round(float(f_photo), 3))
        if key not in self._line2d:
            self._line2d[key] = Line2DTemplates(bank, obj_id, f_photo, self.cfg, self.cache_dir)
        return self._line2d[key]

    def _bank_of(self, obj_id: int) -> str:
        from template_bank import Bank

        for path in self.banks:
            with Bank(path) as bank:
                if obj_id in bank.object_ids:
                    return path
        raise ValueError(f"object {obj_id} is not in the banks {self.banks}")

    def proposals(self, rgb: np.ndarray, K: np.ndarray, obj_id: int) -> list[Proposal]:
        """LINE-2D's best boxes of ``obj_id``, at most ``proposals`` after NMS."""
        f_photo = float(np.sqrt(K[0, 0] * K[1, 1]))
        tpl = self.line2d(self._bank_of(obj_id), obj_id, f_photo)
        arrays = tpl.matches(pad_to(rgb, 16), self.cfg["line2d_threshold"])
        if not len(arrays[1]):
            return []
        keep = nms(arrays[0], arrays[1], self.cfg["nms_iou"], self.cfg["pool"])
        pool = tpl.proposals(arrays, keep)
        edges = tpl.edge_agreement(gradient_magnitude(tpl.cv2, rgb), pool)
        rank = np.array([p.similarity for p in pool]) / 100.0 + self.cfg["edge_weight"] * edges
        best = np.argsort(-rank, kind="stable")[:self.cfg["proposals"]]
        return [replace(pool[i], edges=float(edges[i])) for i in best]

    def _crops(self, rgb: np.ndarray, K: np.ndarray, boxes) -> np.ndarray:
        """The box crops ``matcher.predict`` makes (``bbox_crop``: a scale and a shift, so an
        affine warp; black outside the photo), (N, S, S, 3) uint8."""
        import cv2

        out = np.empty((len(boxes), self.size, self.size, 3), np.uint8)
        for i, box in enumerate(boxes):
            H = bbox_crop(K, np.asarray(box, np.float64), self.size, self.box_scale).H
            out[i] = cv2.warpAffine(rgb, H[:2], (self.size, self.size), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out

    def verify(self, rgb: np.ndarray, K: np.ndarray, props: list[Proposal]
               ) -> list[Detection2D]:
        """Each proposal scored by the Sim* of its box crop against its object's templates."""
        if not props:
            return []
        feats = self.est.features_many(self._crops(rgb, K, [p.box for p in props]))
        out = []
        for p, f in zip(props, feats, strict=True):
            hyps = self.est.search(f, k=MARGIN_K, obj_id=p.obj_id)
            hyp = hyps[0]
            score = hyp.score * (p.similarity / 100.0) ** self.cfg["line2d_power"]
            out.append(Detection2D(p.obj_id, tuple(p.box), float(score), p.similarity,
                                   float(hyp.score), int(hyp.template), p.edges,
                                   float(hyp.score - hyps[-1].score)))
        return out

    def candidates(self, rgb: np.ndarray, K: np.ndarray, obj_ids=None) -> list[Detection2D]:
        """Every verified proposal of ``obj_ids`` (default: every object of the banks), before
        the threshold and the suppression, in proposal order per object."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        K = np.asarray(K, np.float64)
        obj_ids = self.est.obj_ids if obj_ids is None else [int(o) for o in obj_ids]
        t0 = time.perf_counter()
        props = {o: self.proposals(rgb, K, o) for o in obj_ids}
        t1 = time.perf_counter()
        out = [d for o in obj_ids for d in self.verify(rgb, K, props[o])]
        self.timing = DetectorTiming(t1 - t0, time.perf_counter() - t1)
        return out

    def select(self, candidates: list[Detection2D]) -> list[Detection2D]:
        """The detections among ``candidates`` under this detector's config (``select``)."""
        return select(candidates, self.cfg)

    def detect(self, rgb: np.ndarray, K: np.ndarray, obj_ids=None) -> list[Detection2D]:
        """Detections of ``obj_ids`` (default: every object of the banks), best first."""
        return self.select(self.candidates(rgb, K, obj_ids))


def select(candidates: list[Detection2D], cfg: dict) -> list[Detection2D]:
    """The detections among ``candidates``: scores of at least ``cfg["score_threshold"]``,
    suppressed per object at ``cfg["nms_iou"]``, at most ``cfg["max_per_object"]`` each, best
    first."""
    found = []
    for o in sorted({d.obj_id for d in candidates}):
        dets = [d for d in candidates if d.obj_id == o and d.score >= cfg["score_threshold"]]
        if dets:
            keep = nms(np.array([d.bbox for d in dets]), np.array([d.score for d in dets]),
                       cfg["nms_iou"], cfg["max_per_object"])
            found += [dets[i] for i in keep]
    return sorted(found, key=lambda d: -d.score)


def pad_to(rgb: np.ndarray, multiple: int) -> np.ndarray:
    """``rgb`` padded with black at the right and bottom to a multiple of ``multiple`` px
    (LINE-2D's response maps need sides divisible by its pyramid's T; boxes are unchanged)."""
    h, w = rgb.shape[:2]
    H, W = -(-h // multiple) * multiple, -(-w // multiple) * multiple
    if (H, W) == (h, w):
        return rgb
    out = np.zeros((H, W, 3), rgb.dtype)
    out[:h, :w] = rgb
    return out
