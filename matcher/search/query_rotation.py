"""Query in-plane rotations at search time: tolerance to a crop's roll (a deviation, see below).

Local features are compared cell by cell (Sim*, Eq. 6), so a query whose crop is rolled against
the templates' (a camera roll the crop did not remove, or one between two in-plane steps of the
bank) compares misaligned cells. The paper's LINEMOD crops are up-aligned by the ground-truth
pose, so its 301 templates carry no in-plane angle; a crop from a box, or a jittered one, is not.
With ``--query-rotations=-5,0,5`` the query is also searched rotated by each angle about the
crop centre, and the rotation whose best template scores highest wins. It costs one network
pass and one search per angle; the bank is unchanged. Measured on the shipped model's 11
validation objects (220 occluded scenes rolled by up to +-15 deg, 301 templates per object,
no in-plane): Acc15 75.9 % with the query alone, 80.5 % with -5, 0, 5, 80.0 % with -10..10 in
steps of 5 (the choice of angles was made there).

Conventions: images ``(B, 3, H, W)`` float RGB in [0, 1]; ``rotate_images(x, a)`` turns the
content counter-clockwise by ``a`` degrees as displayed, about the image centre, which is the
bank's in-plane convention (``posekit.geometry.poses.apply_inplane``: the pose seen in that image
is ``Rz(-a) @ R_m2c``). A template matched to the rotated query so gives the original query's
pose as :func:`unrotate` of it. Pixels from outside the crop are black (0), as templates' are.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from posekit.geometry.poses import apply_inplane

if TYPE_CHECKING:  # torch is imported where images are turned (the config check needs none)
    import torch

MAX_ABS_DEG = 45.0  # beyond this a rotation is an in-plane template, not a tolerance


def check_rotations(angles, name: str = "--query-rotations") -> tuple[float, ...]:
    """The angles as floats; ValueError naming ``name`` for an empty list, a non-number, a
    repeat or an angle beyond +-MAX_ABS_DEG (bank in-plane steps cover larger ones)."""
    if not isinstance(angles, list | tuple) or not angles or not all(
            isinstance(a, int | float) and not isinstance(a, bool) for a in angles):
        raise ValueError(f"{name} {angles!r}: a list of angles in degrees, e.g. -5,0,5")
    out = tuple(float(a) for a in angles)
    if not all(math.isfinite(a) and abs(a) <= MAX_ABS_DEG for a in out):
        raise ValueError(f"{name} {angles!r}: angles must be finite and within "
                         f"+-{MAX_ABS_DEG:g} deg (bank in-plane steps cover larger ones)")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} {angles!r}: an angle is repeated")
    return out


def parse_rotations(text: str | None) -> tuple[float, ...]:
    """``"-5,0,5"`` -> (-5.0, 0.0, 5.0); None or "" -> (0.0,); else :func:`check_rotations`."""
    if text is None or not str(text).strip():
        return (0.0,)
    try:
        angles = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ValueError(f"--query-rotations {text!r}: comma-separated degrees, e.g. -5,0,5"
                         ) from None
    return check_rotations(angles)


def rotate_images(images: torch.Tensor, deg: float) -> torch.Tensor:
    """``(B, C, H, W)`` -> the same, content turned counter-clockwise by ``deg`` (as displayed)
    about the image centre; bilinear, zeros outside. ``deg == 0`` returns ``images`` itself."""
    import torch
    import torch.nn.functional as F

    if deg == 0:
        return images
    b, _, h, w = images.shape
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    # output pixel p (y down, about the centre) samples the input at Rot(+a)^-1 p; in
    # normalised coordinates x scales by w and y by h, hence the aspect factors
    theta = torch.tensor([[c, -s * h / w, 0.0], [s * w / h, c, 0.0]], dtype=images.dtype,
                         device=images.device).expand(b, 2, 3)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros",
                         align_corners=False)


def best_rotation(scores: np.ndarray) -> np.ndarray:
    """``(N, V)`` best-template score of each query under each rotation -> ``(N,)`` index of
    the winning rotation (ties: the first; NaN, a rotation without a prediction, never wins
    over a number)."""
    s = np.where(np.isnan(scores), -np.inf, scores)
    return s.argmax(axis=1)


def unrotate(R_m2c: np.ndarray, t_m2c: np.ndarray, deg: np.ndarray | float):
    """Pose in the original crop of a pose estimated in the crop rotated by ``deg``
    (``apply_inplane`` by ``-deg``); ``(..., 3, 3)``, ``(..., 3)`` mm, float64."""
    return apply_inplane(R_m2c, t_m2c, -np.asarray(deg, dtype=np.float64))
