"""6D pose of an object in a photo from its 2D box: crop, features, search, pose.

    from matcher.prediction.predictor import Predictor
    p = Predictor("pretrained", ["bank.h5"])              # bbox-cropped + indexed once, cached
    pred = p.predict(rgb, K, (x, y, w, h), obj_id=6, k=5)  # best first
    pred.estimates[0].R_m2c, pred.estimates[0].t_m2c, pred.timing

Input: ``rgb`` (H, W, 3) uint8 RGB photo; ``K`` (3, 3) its intrinsics in px; the box ``(x, y,
w, h)`` px in BOP convention (``posekit.geometry.crops``), e.g. a detector's. Output: estimates of
``R_m2c`` (3, 3) and ``t_m2c`` (3,) mm, object to the photo's camera (OpenCV frame).

The method (paper Sec. 3, with the T-LESS crop of Sec. 4.4 for both sides): the query is the
square of side ``max(w, h) * box_scale`` around the box, resized to the model's input; the
templates are cropped by the same rule (``matcher.data.bbox_banks``); the best templates by
Sim* give the rotation, the projective distance between the template's and the detection's box
the translation (``matcher.engine.pose``, supplementary Eqs. 8-10). Box crops do not rotate
the camera, so for an object off the optical axis the template's rotation is corrected by the
rotation that turns the template's viewing ray onto the detection's
(``posekit.geometry.crops.ray_rotation``): ``R_m2c = R_ray(t).T @ R_ray(t_tpl) @ R_tpl``. The paper
evaluates with ground-truth crops and does not need this; without it the viewing direction is
off by the ray's angle (a few degrees near the image border). Templates need the in-plane
rotations the photos can show (render with ``--inplane-steps``): a box crop keeps the object's
in-plane angle. ``box_scale`` 1.0 (the square of the box's longer side) was chosen on the
shipped model's validation objects: Acc15 89.1 % at 1.0, 87.3 % at 1.2, 80.9 % at 1.4 (110
box-cropped synthetic scenes, docs/prediction.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from matcher.data.bbox_banks import bbox_bank
from matcher.data.crop_warp import CropSampler
from matcher.engine.estimator import PoseEstimator
from matcher.engine.pose import edge_box, projective_translation
from matcher.nets.checkpoint import Checkpoint
from matcher.refine import Refiner
from matcher.search.scoring import Scoring
from posekit.geometry.crops import bbox_crop, ray_rotation


@dataclass
class Estimate:
    """One pose hypothesis in the photo's camera."""

    obj_id: int
    score: float  # Sim* of the template (higher is better)
    R_m2c: np.ndarray  # (3, 3) object -> camera rotation
    t_m2c: np.ndarray  # (3,) mm
    template: int  # row of the search table (banks concatenated in order)
    bank: str  # the (box-cropped) bank file of the template
    bank_row: int
    inplane_deg: float
    refined: bool = False  # True: the pose is the PnP refinement of this template's
    inliers: int = 0  # PnP inliers of a refined pose


@dataclass
class Prediction:
    """Estimates of one detection, best first, with the query crop and the time split (s)."""

    estimates: list[Estimate]
    crop_rgb: np.ndarray  # (S, S, 3) uint8, the network's input
    timing: dict = field(default_factory=dict)  # crop_s, network_s, search_s, pose_s


def pose_from_template(R_tpl: np.ndarray, t_tpl: np.ndarray, K_tpl: np.ndarray, box_tpl,
                       K: np.ndarray, box) -> tuple[np.ndarray, np.ndarray]:
    """``(R_m2c, t_m2c)`` in the photo's camera from a retrieved template (module docstring).

    ``R_tpl`` (3, 3), ``t_tpl`` (3,) mm, ``K_tpl`` (3, 3) px: the template's pose and intrinsics;
    ``box_tpl`` its mask box in pixel-edge coordinates (``bbox_of_mask``); ``K`` the photo's
    intrinsics and ``box`` the detection (BOP convention, pixels x .. x + w - 1)."""
    t_q = projective_translation(t_tpl, K_tpl, box_tpl, K, edge_box(box))
    R = ray_rotation(t_q).T @ ray_rotation(t_tpl) @ np.asarray(R_tpl, np.float64)
    return R, t_q


class Predictor:
    def __init__(self, checkpoint, banks, *, box_scale: float = 1.0, cache_dir=None,
                 device: str = "cpu", progress: bool = True, precision: str = "float32",
                 scoring: Scoring | None = None, delta: float | None = None,
                 resize: bool = False, refine: bool | dict = True):
        """Box-crops (cached) and indexes (stored in the cached bank, in ``precision``: see
        ``matcher.nets.inference``) each of ``banks``. ``checkpoint``: a run directory,
        ``pretrained[:NAME]`` or a resolved ``matcher.nets.checkpoint.Checkpoint``.
        ``scoring`` or ``delta``: how templates are scored (default: the checkpoint's Sim*, see
        ``PoseEstimator``); ``resize``: enlarge banks smaller than the model's input (refused
        otherwise: ``matcher.data.bbox_banks``). ``refine``: the best estimate is refined
        by PnP (``matcher.refine``; a dict overrides its ``DEFAULTS``); False: the coarse poses
        of the templates alone."""
        ck = Checkpoint.resolve(checkpoint)
        self.size = ck.input_size
        self.box_scale = float(box_scale)
        if not self.box_scale > 0:
            raise ValueError(f"box_scale must be > 0, got {box_scale}")
        self.banks = [bbox_bank(b, self.size, self.box_scale, cache_dir, progress, resize)
                      for b in banks]
        self.est = PoseEstimator(ck, self.banks, device=device, progress=progress,
                                 precision=precision, scoring=scoring, delta=delta)
        self.refiner = None if refine is False else Refiner(
            self.est.model, self.est.templates, None if refine is True else refine)
        self._warm_up()

    def _warm_up(self) -> None:
        """One search on a blank crop: loads the compiled search kernel and the network's
        kernels (about 2 s on 2 cores), so that the times of real images are steady-state."""
        blank = np.zeros((self.size, self.size, 3), np.uint8)
        self.est.search(self.est.features(blank), k=1)

    @property
    def obj_ids(self) -> list[int]:
        return self.est.obj_ids

    def crop(self, rgb: np.ndarray, K: np.ndarray, box) -> np.ndarray:
        """The query crop (S, S, 3) uint8: the square around ``box``, resized to S."""
        c = bbox_crop(K, np.asarray(box, np.float64), self.size, self.box_scale)
        return CropSampler(c.H, self.size, rgb.shape[:2]).bilinear(rgb)

    def _estimate(self, hyp, K: np.ndarray, box) -> Estimate:
        t = self.est.templates
        row = hyp.template
        R, t_q = pose_from_template(hyp.R_m2c, t.t_m2c[row], t.K[row],
                                    self.est.template_box(row), K, box)
        return Estimate(hyp.obj_id, hyp.score, R, t_q, row, str(t.banks[t.bank[row]].path),
                        int(t.row[row]), float(t.inplane_deg[row]))

    def predict(self, rgb: np.ndarray, K: np.ndarray, box, *, obj_id: int | None = None,
                k: int = 1) -> Prediction:
        """Top-``k`` poses of the object in ``box`` (within ``obj_id``'s templates if given)."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        K = np.asarray(K, np.float64)
        t0 = time.perf_counter()
        crop = self.crop(rgb, K, box)
        t1 = time.perf_counter()
        feats = self.est.features(crop)
        t2 = time.perf_counter()
        top_k = k if self.refiner is None else max(k, self.refiner.cfg["top_k"])
        hyps = self.est.search(feats, k=top_k, obj_id=obj_id)
        t3 = time.perf_counter()
        estimates = [self._estimate(h, K, box) for h in hyps]
        t4 = time.perf_counter()
        timing = {"crop_s": t1 - t0, "network_s": t2 - t1, "search_s": t3 - t2,
                  "pose_s": t4 - t3}
        if self.refiner is not None and estimates:
            estimates = self._refined(estimates, crop, K, box)
            timing["refine_s"] = time.perf_counter() - t4
        return Prediction(estimates[:k], crop, timing)

    def _refined(self, estimates: list[Estimate], crop: np.ndarray, K: np.ndarray, box
                 ) -> list[Estimate]:
        """The estimates with the refined pose first (the retrieved template the winner
        started from moved to the front). A box crop keeps the photo camera's axes, so the
        crop's camera is the photo's with the crop's intrinsics and a photo pose is a crop
        pose."""
        K_crop = bbox_crop(K, np.asarray(box, np.float64), self.size, self.box_scale).K_crop
        res = self.refiner.refine(crop, K_crop, [(e.template, e.R_m2c, e.t_m2c)
                                                for e in estimates])
        if res.fallback:
            estimates[0].refined = False
            return estimates
        win = estimates[res.hypothesis]  # the retrieved template it started from
        best = replace(win, R_m2c=res.R_m2c, t_m2c=res.t_m2c, refined=True,
                       inliers=res.inliers)
        return [best] + [e for e in estimates if e is not win]
