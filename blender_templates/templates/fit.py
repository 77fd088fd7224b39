"""Which objects the template camera can render, and which it renders clipped (no bpy).

Templates are rendered through the crop camera, in which the virtual box of the LINEMOD protocol
(a square of ``box_side_mm`` at the object origin) spans the image. A query crop of a real photo
with the same box is ``cv2.warpPerspective`` of the photo by the crop homography: whatever lies
outside the square is cut off. An object larger than the box (LINEMOD iron 278 mm and lamp 283 mm
at the 200 mm box) is therefore rendered clipped, exactly like its query crops; the bank records
it (``/meta/config`` ``clipped``, :func:`clip_record`) and the job prints one warning per object.

Refused (:class:`InputError`, exit 2), each with its own message naming the object: a diameter
out of all proportion to the box (wrong units: ``min_diameter_boxes`` / ``max_diameter_boxes``),
the camera inside or behind the object, an object origin off the object, and nearly all of the
object outside the image in every view (``max_outside_fraction``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posekit.geometry.sphere import TemplateViews

from ..errors import InputError
from ..objects.geometry import FitReport, check_fit


@dataclass(frozen=True)
class Camera:
    """The stored templates' camera: K (3, 3) px, image size px, camera distance mm."""

    K: np.ndarray
    width: int
    height: int
    distance_mm: float
    full_frame: bool = False

    @property
    def box_side_mm(self) -> float:
        """Side (mm) of the square at ``distance_mm`` that the image spans: the virtual box of
        the crop camera (``box_side_mm``); of a full frame, its shorter side at that depth."""
        K = np.asarray(self.K, dtype=np.float64)
        return min(self.width / K[0, 0], self.height / K[1, 1]) * self.distance_mm

    def box_name(self) -> str:
        if self.full_frame:
            return (f"{self.box_side_mm:.0f} mm square that the {self.width}x{self.height} "
                    f"image shows at {self.distance_mm:g} mm")
        return f"{self.box_side_mm:.0f} mm virtual box"


def check_object(label: str, vertices_mm: np.ndarray, diameter_mm: float,
                 views: TemplateViews, camera: Camera, cfg: dict) -> dict | None:
    """Refuse the mistakes above; returns the object's clipping record (None: no template
    is clipped). ``vertices_mm`` (V, 3) in the object frame; every row of ``views`` is checked,
    so the record is the same in every shard and on ``--resume``."""
    _check_size(label, diameter_mm, camera, cfg)
    fit = check_fit(vertices_mm, views.R_m2c, views.t_m2c, camera.K, camera.width,
                    camera.height)
    _check_placement(label, fit, views)
    _check_outside(label, fit, views, camera, cfg)
    return clip_record(fit)


def _check_size(label: str, diameter_mm: float, camera: Camera, cfg: dict) -> None:
    side = camera.box_side_mm
    ratio = diameter_mm / side
    px = ratio * min(camera.width, camera.height)  # projected diameter at the origin's depth
    if ratio < cfg["min_diameter_boxes"]:
        raise InputError(
            f"{label}: wrong units? the object is {diameter_mm:.3g} mm across, {ratio:.2g} "
            f"times the {camera.box_name()} (limit {cfg['min_diameter_boxes']:g}; {px:.1f} px "
            f"in the {camera.width}x{camera.height} image): a mesh in metres or cm read as mm; "
            f"pass the right --units (for a really small object, a smaller box_side_mm)")
    if ratio > cfg["max_diameter_boxes"]:
        raise InputError(
            f"{label}: wrong units? the object is {diameter_mm:.4g} mm across, {ratio:.1f} "
            f"times the {camera.box_name()} (limit {cfg['max_diameter_boxes']:g}), so a "
            f"template would show a small piece of it: a mesh in mm read as cm or m; pass the "
            f"right --units (for a really large object, a larger box_side_mm)")


def _check_placement(label: str, fit: FitReport, views: TemplateViews) -> None:
    if fit.behind.any():
        i = int(np.argmax(fit.behind))
        raise InputError(f"{label}: the camera at {views.t_m2c[i][2]:.0f} mm is inside "
                         f"or behind the object (view_id {views.view_id[i]}); wrong "
                         f"--units, or use a larger --distance-mm")
    if fit.origin_off.any():
        i = int(np.argmax(fit.origin_off))
        raise InputError(f"{label}: the object origin is not on the object (it projects outside "
                         f"the object in view_id {views.view_id[i]}); templates look at the "
                         f"origin, so pass --recenter to move it to the bounding-box centre")


def _check_outside(label: str, fit: FitReport, views: TemplateViews, camera: Camera,
                   cfg: dict) -> None:
    best = int(np.argmin(fit.outside_fraction))
    if fit.outside_fraction[best] > cfg["max_outside_fraction"]:
        raise InputError(
            f"{label}: nearly all of the object is outside the {camera.width}x{camera.height} "
            f"image in every view: even in its best one (view_id {views.view_id[best]}) "
            f"{fit.outside_fraction[best]:.0%} of its vertices project outside the "
            f"{camera.box_name()} (limit {cfg['max_outside_fraction']:.0%}); check --units and "
            f"the object origin (--recenter), or use a larger box_side_mm")


def clip_record(fit: FitReport) -> dict | None:
    """What ``config["clipped"][str(obj_id)]`` holds: how many of the templates (and which
    fraction) show the object reaching beyond the image border, the worst fraction of its
    vertices outside one template, and the farthest reach beyond the border (px). Rounded, so
    that it compares equal on ``--resume`` and between shards. None when nothing is clipped."""
    clipped = fit.overflow_px > 0
    if not clipped.any():
        return None
    return {"templates": len(clipped), "templates_clipped": int(clipped.sum()),
            "clipped_fraction": round(float(clipped.mean()), 4),
            "worst_outside_fraction": round(float(fit.outside_fraction.max()), 4),
            "max_overflow_px": round(float(fit.overflow_px.max()), 2)}


def clip_warning(label: str, record: dict, camera: Camera) -> str:
    """The one warning line of a clipped object."""
    return (f"{label}: overflows the {camera.box_name()}: {record['templates_clipped']} of "
            f"{record['templates']} templates are clipped at the image border (by up to "
            f"{record['max_overflow_px']:.1f} px, at most {record['worst_outside_fraction']:.0%} "
            f"of its vertices outside), as the query crops of the same box are; recorded in "
            f"the bank config 'clipped'")
