"""LINE-2D proposals from a template bank: where in a whole photo an object may be.

LINE-2D (Hinterstoisser et al., "Gradient Response Maps for Real-Time Detection of Texture-Less
Objects", TPAMI 2012) matches quantised colour-gradient orientations along a template's
silhouette and inner edges; OpenCV implements it (``cv2.linemod.getDefaultLINE``: two pyramid
levels, T = 5 and 8 px, 63 features per template) in its contrib build,
``opencv-contrib-python-headless``. Here its templates are made from a bank's own renders
(``template_bank``, SCHEMA.md), so a detector needs nothing the pose search does not:

* **views**: the bank's rows with in-plane angle 0 whose icosphere vertex is on level
  ``view_level`` or coarser (vertices keep their index across levels, so level L is
  ``view_id < 10 * 4**L + 2``); banks without in-plane templates work as well;
* **in-plane angles**: each view turned in the image plane every ``inplane_step_deg`` here
  (LINE-2D is not rotation invariant; the pose search afterwards uses the bank's own angles);
* **scales**: the object's apparent size in the photo follows from the photo's focal length,
  the template's and the distance range ``distance_mm`` the user expects:
  ``s = (f_photo / f_tpl) * (z_tpl / z)``, geometric steps of ``scale_step`` from ``z_max`` to
  ``z_min``.

Layout at the entry: ``rgb`` (H, W, 3) uint8 RGB; boxes ``(x, y, w, h)`` px, BOP convention;
LINE-2D similarities in [0, 100] (the percentage of a template's features whose orientation the
photo shows nearby). The templates of one (bank, object, config, focal length) are built once and
cached beside the bank (``cache_folder``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from template_bank import Bank

CONTRIB = "opencv-contrib-python-headless==4.10.0.84"
EDGE_POINTS = 256  # mask pixels per template whose gradient magnitude is kept


def linemod():
    """OpenCV's ``cv2.linemod``, or an ImportError naming the package that has it."""
    try:
        import cv2
    except ImportError as err:
        raise ImportError(f"detection needs OpenCV's contrib build: pip install {CONTRIB}"
                          ) from err
    if not hasattr(cv2, "linemod"):
        raise ImportError(f"detection needs cv2.linemod, which OpenCV {cv2.__version__} here "
                          f"lacks (the plain build): pip uninstall opencv-python-headless; "
                          f"pip install {CONTRIB}")
    return cv2


@dataclass(frozen=True)
class Proposal:
    """One LINE-2D match: object, box (x, y, w, h) px, similarity in [0, 100], template."""

    obj_id: int
    box: tuple[float, float, float, float]
    similarity: float
    bank_row: int  # the bank row (view) the template was made from
    inplane_deg: float  # the turn applied here (counter-clockwise as displayed)
    scale: float
    template_id: int = -1  # the LINE-2D template (Line2DTemplates.meta)
    origin: tuple[int, int] = (0, 0)  # px, where the match put the template's feature box
    edges: float = 0.0  # edge agreement with the template, [-1, 1] (Line2DTemplates)


def scales_for(f_photo: float, f_tpl: float, z_tpl_mm: float, distance_mm, step: float
               ) -> list[float]:
    """Template scales covering objects at ``distance_mm = (z_min, z_max)`` in a photo of focal
    length ``f_photo`` px, for templates rendered at ``z_tpl_mm`` with focal ``f_tpl`` px."""
    z_min, z_max = (float(v) for v in distance_mm)
    if not 0 < z_min <= z_max:
        raise ValueError(f"distance_mm must be 0 < min <= max, got {list(distance_mm)}")
    if not step > 1.0:
        raise ValueError(f"scale_step must be > 1, got {step}")
    lo = f_photo / f_tpl * z_tpl_mm / z_max
    hi = f_photo / f_tpl * z_tpl_mm / z_min
    n = max(1, math.ceil(math.log(hi / lo) / math.log(step) - 1e-9) + 1)
    return list(np.geomspace(lo, hi, n)) if n > 1 else [math.sqrt(lo * hi)]


def view_rows(bank: Bank, obj_id: int, view_level: int) -> np.ndarray:
    """Bank rows of ``obj_id`` with in-plane angle 0 on icosphere level <= ``view_level``
    (all its in-plane-0 rows for views not on an icosphere)."""
    rows = bank.rows_of(obj_id)
    index = np.arange(rows.start, rows.stop)
    inplane = bank.read("inplane_deg", rows)
    flat = np.abs((inplane + 180.0) % 360.0 - 180.0) < 1e-3
    view_id = bank.read("view_id", rows)
    level = bank.read("level", rows)
    on_level = (level < 0) | (view_id < 10 * 4 ** view_level + 2)
    chosen = index[flat & on_level]
    if chosen.size == 0:
        raise ValueError(f"{bank.path}: object {obj_id} has no template with in-plane angle 0 "
                         f"at icosphere level <= {view_level}")
    return chosen


def _turn(cv2, rgb: np.ndarray, mask: np.ndarray, angle_deg: float, scale: float):
    """The template turned counter-clockwise by ``angle_deg`` about its centre and scaled, on a
    canvas large enough to keep every corner."""
    h, w = mask.shape
    side = int(math.ceil(math.hypot(h, w) * scale)) + 8
    M = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), angle_deg, scale)
    M[:, 2] += (side - 1) / 2.0 - np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    img = cv2.warpAffine(rgb, M, (side, side), flags=interp, borderValue=0)
    m = cv2.warpAffine(mask.astype(np.float32), M, (side, side), flags=cv2.INTER_LINEAR)
    return img, (m > 0.5).astype(np.uint8) * 255


# the configuration keys that change the templates (and so name their cache)
TEMPLATE_KEYS = ("view_level", "inplane_step_deg", "distance_mm", "scale_step", "line2d_T",
                 "line2d_features")


def cache_folder(bank_path, obj_id: int, f_photo: float, cfg: dict, cache_dir=None) -> Path:
    """Where the templates of one (bank version, object, focal length, config) are kept:
    ``CACHE/<bank stem>.line2d/<key>/`` (``CACHE``: ``cache_dir``, default the bank's folder;
    the key hashes the bank's path, size and modification time and the template settings)."""
    from matcher.data.recrop import source_stamp

    src = Path(bank_path)
    what = {"bank": source_stamp(src), "obj_id": int(obj_id), "f_photo": round(f_photo, 3),
            **{k: cfg[k] for k in TEMPLATE_KEYS}, "format": 3}
    key = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
    return (Path(cache_dir) if cache_dir else src.parent) / f"{src.stem}.line2d" / key


class Line2DTemplates:
    """LINE-2D templates of one object of one bank, for photos of one focal length; built
    once (about 3 ms per template) and kept in ``cache_folder`` (read back in ~0.05 s)."""

    def __init__(self, bank_path, obj_id: int, f_photo: float, cfg: dict, cache_dir=None):
        self.cv2 = linemod()
        self.cfg = cfg
        self.obj_id = int(obj_id)
        lm = self.cv2.linemod
        self.detector = lm.Detector([lm.ColorGradient_create(10.0, cfg["line2d_features"], 55.0)],
                                    list(cfg["line2d_T"]))
        self.meta: dict[int, tuple] = {}
        self._boxes: np.ndarray | None = None  # (templates, 4) object boxes by template id
        folder = cache_folder(bank_path, obj_id, f_photo, cfg, cache_dir)
        if (folder / "meta.npz").is_file():
            self._load(folder)
            return
        with Bank(bank_path) as bank:
            self._add_object(bank, f_photo)
        self._save(folder)

    def _add_object(self, bank: Bank, f_photo: float) -> None:
        cfg, obj_id = self.cfg, self.obj_id
        rows = view_rows(bank, obj_id, cfg["view_level"])
        K = bank.read("K", rows)
        z = bank.read("t_m2c", rows)[:, 2]
        rgb, mask = bank.read("rgb", rows), bank.read("mask", rows)
        angles = np.arange(0.0, 360.0 - 1e-6, cfg["inplane_step_deg"])
        for i, row in enumerate(rows):
            for s in scales_for(f_photo, K[i, 0, 0], z[i], cfg["distance_mm"], cfg["scale_step"]):
                for a in angles:
                    self._add(int(row), float(a), float(s), rgb[i], mask[i])
        if not self.meta:
            raise ValueError(f"{bank.path}: object {obj_id}: no LINE-2D template has enough "
                             f"edge features (objects under ~20 px at every scale?)")

    def _add(self, row, angle, scale, rgb, mask) -> None:
        img, m = _turn(self.cv2, rgb, mask, angle, scale)
        tid, feat_box = self.detector.addTemplate([np.ascontiguousarray(img[:, :, ::-1])],
                                                  str(self.obj_id), m)
        if tid < 0:  # too few gradient features (a tiny or flat view)
            return
        ys, xs = np.nonzero(m)
        # the object's box relative to the features' box, which is what a match locates
        box = (xs.min() - feat_box[0], ys.min() - feat_box[1],
               xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        pick = np.linspace(0, len(xs) - 1, EDGE_POINTS).astype(np.int64)
        points = np.stack([xs[pick] - feat_box[0], ys[pick] - feat_box[1]], 1).astype(np.int32)
        edges = gradient_magnitude(self.cv2, img)[ys[pick], xs[pick]]
        self.meta[tid] = (row, angle, scale, box, points, edges)

    def _save(self, folder: Path) -> None:
        """Written to a temporary folder, then renamed: a reader never sees half a cache."""
        tmp = folder.with_name(folder.name + f".partial{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.detector.writeClasses(str(tmp / "class_%s.yml.gz"))
        ids = sorted(self.meta)
        cols = list(zip(*(self.meta[t] for t in ids), strict=True))
        np.savez(tmp / "meta.npz", template_id=np.array(ids), row=np.array(cols[0]),
                 angle=np.array(cols[1]), scale=np.array(cols[2]), box=np.array(cols[3]),
                 points=np.stack(cols[4]), edges=np.stack(cols[5]))
        try:
            tmp.rename(folder)
        except OSError:  # another process wrote it first: theirs is the same
            shutil.rmtree(tmp, ignore_errors=True)

    def _load(self, folder: Path) -> None:
        self.detector.readClasses([str(self.obj_id)], str(folder / "class_%s.yml.gz"))
        with np.load(folder / "meta.npz") as npz:
            z = {k: npz[k] for k in npz.files}  # each npz[k] reads its whole array again
        for k, tid in enumerate(z["template_id"]):
            self.meta[int(tid)] = (int(z["row"][k]), float(z["angle"][k]), float(z["scale"][k]),
                                   tuple(z["box"][k]), z["points"][k], z["edges"][k])

    def __len__(self) -> int:
        return len(self.meta)

    def matches(self, rgb: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray, np.ndarray]:
        """Every match above ``threshold`` as arrays, best first: boxes (N, 4) px, similarities
        (N,) in [0, 100], template ids (N,), origins (N, 2) px (where the match put the
        template's feature box). Arrays, because a cluttered photo gives 10^4-10^5 matches."""
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        found, _ = self.detector.match([bgr], float(threshold), [str(self.obj_id)])
        if not found:
            return np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
        raw = np.array([(m.x, m.y, m.similarity, m.template_id) for m in found], np.float64)
        tid = raw[:, 3].astype(np.int64)
        if self._boxes is None or len(self._boxes) != max(self.meta) + 1:
            self._boxes = np.zeros((max(self.meta) + 1, 4))
            for t, m in self.meta.items():
                self._boxes[t] = m[3]
        boxes = self._boxes[tid].copy()
        boxes[:, :2] += raw[:, :2]
        return boxes, raw[:, 2], tid, raw[:, :2].astype(np.int64)

    def proposals(self, arrays, index) -> list[Proposal]:
        """The matches ``index`` of :meth:`matches`'s ``arrays`` as :class:`Proposal`."""
        boxes, sim, tid, origin = arrays
        out = []
        for i in index:
            row, angle, scale = self.meta[int(tid[i])][:3]
            out.append(Proposal(self.obj_id, tuple(float(v) for v in boxes[i]), float(sim[i]),
                                row, angle, scale, int(tid[i]),
                                (int(origin[i, 0]), int(origin[i, 1]))))
        return out

    def match(self, rgb: np.ndarray, threshold: float) -> list[Proposal]:
        """Every match above ``threshold`` (similarity in [0, 100]), best first."""
        arrays = self.matches(rgb, threshold)
        return self.proposals(arrays, range(len(arrays[1])))

    def edge_agreement(self, grad: np.ndarray, props: list[Proposal]) -> np.ndarray:
        """Per proposal, the correlation in [-1, 1] of the gradient magnitudes of the template
        and of the photo (``grad``: ``gradient_magnitude``) at the template's mask pixels."""
        h, w = grad.shape
        out = np.zeros(len(props))
        for i, p in enumerate(props):
            points, edges = self.meta[p.template_id][4:6]
            u = np.clip(points[:, 0] + p.origin[0], 0, w - 1)
            v = np.clip(points[:, 1] + p.origin[1], 0, h - 1)
            a, b = edges - edges.mean(), grad[v, u] - grad[v, u].mean()
            out[i] = float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-6))
        return out


def gradient_magnitude(cv2, rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 Sobel gradient magnitude of the image's grey levels (0-255 scale)."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
