"""Random draws of a query scene (numpy only): the crop camera, occluders and clutter, lights.

Split from ``queries.py`` (which renders and writes the scenes) so that the sampling, the part
the tests check numerically, reads on its own. Frames and units: object-to-camera ``R_m2c`` /
``t_m2c`` in mm, ``K`` in pixels of the ``size`` x ``size`` crop, angles in degrees; see the
module docstring of ``queries.py`` for what a scene is.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.crops import bbox_crop, virtual_box_crop
from posekit.geometry.poses import apply_inplane, look_at, project, transform

from ..config import LINEMOD_K


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def inplane_of(K_src, R_src, t_src, size: int) -> float:
    """In-plane angle (deg, [0, 360)) of a pose relative to its up-aligned virtual crop."""
    up = virtual_box_crop(K_src, R_src, t_src, size, align_up=True)
    keep = virtual_box_crop(K_src, R_src, t_src, size, align_up=False)
    M = keep.R_m2c @ up.R_m2c.T
    return float(np.rad2deg(-np.arctan2(M[1, 0], M[0, 0])) % 360.0)


def sample_camera(rng: np.random.Generator, q: dict, size: int, vertices_mm: np.ndarray):
    """(R_m2c, t_m2c, K, inplane_deg) of the query crop camera (see module docstring)."""
    return sample_scene_camera(rng, q, size, vertices_mm)[:4]


def sample_scene_camera(rng: np.random.Generator, q: dict, size: int, vertices_mm: np.ndarray,
                        K_src: np.ndarray | None = None):
    """(R_m2c, t_m2c, K, inplane_deg, R_src, t_src): the crop camera as :func:`sample_camera`,
    and the source camera's pose (``K_src``, default LINEMOD's) that the crop is cut from, the
    camera of a full-frame scene. Both share one centre, so a placement made in one is seen by
    the other."""
    if q["hemisphere"] == "upper":
        z = rng.uniform(0.0, 1.0)
    else:
        z = rng.uniform(-1.0, 1.0)
    phi = rng.uniform(0, 2 * np.pi)
    view_dir = np.array([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z])
    dist = rng.uniform(*q["distance_mm"])
    R0, t0 = look_at(view_dir, dist)
    roll = rng.uniform(-q["inplane_max_deg"], q["inplane_max_deg"])
    off = _rot(0, rng.uniform(-q["offcentre_deg"], q["offcentre_deg"])) @ \
        _rot(1, rng.uniform(-q["offcentre_deg"], q["offcentre_deg"]))
    K_src = np.asarray(LINEMOD_K if K_src is None else K_src, dtype=np.float64)
    shift = rng.uniform(-q["jitter_shift"], q["jitter_shift"], 2)
    scale = rng.uniform(1 - q["jitter_scale"], 1 + q["jitter_scale"])
    if q["crop"] == "virtual":
        A = off @ _rot(2, rng.uniform(0, 360))  # any source roll: align_up removes it
        R_src, t_src = A @ R0, A @ t0
        vc = virtual_box_crop(K_src, R_src, t_src, size, q["box_side_mm"], align_up=True)
        R, t = apply_inplane(vc.R_m2c, vc.t_m2c, roll)
        K = vc.K_crop.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[:2, 2] += shift * size
        return R, t, K, float(roll % 360.0), R_src, t_src
    A = off @ _rot(2, -roll)
    R, t = A @ R0, A @ t0
    uv = project(K_src, transform(R, t, vertices_mm))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    wh = hi - lo + 1.0
    centre = (lo + hi) / 2.0 + shift * wh.max()
    wh = wh * scale
    bbox = np.r_[centre - (wh - 1) / 2.0, wh]
    bc = bbox_crop(K_src, bbox, size, q["bbox_scale"])
    return R, t, bc.K_crop, inplane_of(K_src, R, t, size), R, t


def _random_quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def sample_distractors(rng, q: dict, R, t, K, size: int, target_radius_mm: float,
                       pool_radii: list[float], eligible: list[int] | None = None
                       ) -> list[dict]:
    """Placements {pool, location_mm (object / world frame), quat, radius_mm}; ``eligible``:
    the pool entries that may be drawn (default all)."""
    n_occ = 0 if rng.random() < q["p_no_occluder"] else int(rng.integers(q["occluders"][0],
                                                                         q["occluders"][1] + 1))
    n_clut = int(rng.integers(q["clutter"][0], q["clutter"][1] + 1))
    pool = rng.permutation(len(pool_radii))[:n_occ + n_clut] if eligible is None else \
        np.asarray(eligible, np.int64)[rng.permutation(len(eligible))][:n_occ + n_clut]
    d = float(t[2])
    centre = project(K, t[None])[0]
    fx = K[0, 0]
    Kinv = np.linalg.inv(K)
    out = []
    for k, index in enumerate(pool.tolist()):
        radius = rng.uniform(*q["occluder_radius_mm"])
        if k < n_occ:
            z_hi = d - target_radius_mm - radius
            z_lo = max(0.4 * d, radius + 60.0)
            z = rng.uniform(z_lo, max(z_hi, z_lo + 1.0))
            reach = fx * target_radius_mm / d + fx * radius / z
            offset = rng.uniform(*q["occluder_overlap"]) * reach
            a = rng.uniform(0, 2 * np.pi)
            uv = centre + offset * np.array([np.cos(a), np.sin(a)])
        else:
            z = rng.uniform(d + target_radius_mm + radius, d + target_radius_mm + radius + 400)
            uv = rng.uniform(-0.1 * size, 1.1 * size, 2)
        X = z * (Kinv @ np.r_[uv, 1.0])
        world = R.T @ (X - t)
        out.append({"pool": int(index), "location_mm": world.tolist(),
                    "quat": _random_quat(rng).tolist(), "radius_mm": float(radius)})
    return out


def sample_lights(rng, q: dict, R, t) -> list[dict]:
    import colorsys

    cam_dir = -R.T @ t
    cam_dir = cam_dir / np.linalg.norm(cam_dir)
    out = []
    for _ in range(int(rng.integers(q["lights"][0], q["lights"][1] + 1))):
        direction = cam_dir + rng.normal(size=3) * 0.9
        direction /= np.linalg.norm(direction)
        dist = rng.uniform(*q["light_distance_mm"])
        colour = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0, q["light_saturation_max"]),
                                     1.0)
        out.append({"location_mm": (direction * dist).tolist(),
                    "energy_w": float(rng.uniform(*q["light_energy_w"]) * (dist / 2000.0) ** 2),
                    "colour": list(colour), "radius_mm": float(rng.uniform(20, 200))})
    return out
