"""Synthetic but geometrically consistent rows for bank tests (no renderer needed).

Poses come from the real viewpoint sampler; K is the 0.2 m virtual-box crop camera; the "object"
is a disc of radius ``size/4`` around the projected origin, at the origin's depth.
"""

from __future__ import annotations

import numpy as np

from posekit.geometry.sphere import ViewpointSpec
from template_bank import ObjectInfo


def crop_K(size: int, distance_mm: float = 400.0, side_mm: float = 200.0) -> np.ndarray:
    f = size * distance_mm / side_mm
    c = (size - 1) / 2
    return np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])


def objects(obj_ids=(1, 2)) -> list[ObjectInfo]:
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    return [ObjectInfo(i, f"obj{i}", 100.0 + i, sym if i % 2 == 0 else {}, f"{i:064x}", "mm")
            for i in obj_ids]


def template_rows(obj_ids=(1, 2), views_per_obj: int = 5, size: int = 32, seed: int = 0,
                  inplane_steps: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    views = ViewpointSpec(1, "upper", inplane_steps).views()
    take = np.arange(views_per_obj * inplane_steps) % len(views)
    n = len(take) * len(obj_ids)
    yy, xx = np.mgrid[:size, :size]
    disc = ((xx - (size - 1) / 2) ** 2 + (yy - (size - 1) / 2) ** 2 <= (size / 4) ** 2)
    mask = np.repeat(disc[None].astype(np.uint8), n, axis=0)
    t = np.tile(views.t_m2c[take], (len(obj_ids), 1))
    return {
        "rgb": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) * mask[..., None],
        "mask": mask,
        "depth_mm": mask * t[:, 2, None, None].astype(np.float32),
        "R_m2c": np.tile(views.R_m2c[take], (len(obj_ids), 1, 1)),
        "t_m2c": t,
        "K": np.repeat(crop_K(size)[None], n, axis=0),
        "obj_id": np.repeat(np.asarray(obj_ids, np.int32), len(take)),
        "view_dir": np.tile(views.view_dir[take], (len(obj_ids), 1)),
        "inplane_deg": np.tile(views.inplane_deg[take], len(obj_ids)).astype(np.float32),
        "view_id": np.tile(views.view_id[take], len(obj_ids)),
        "level": np.tile(views.level[take], len(obj_ids)),
    }


def query_rows(obj_ids=(1, 2), per_obj: int = 4, size: int = 32, seed: int = 0):
    rows = template_rows(obj_ids, per_obj, size, seed)
    n = len(rows["obj_id"])
    visib = rows["mask"].copy()
    visib[:, : size // 2] = 0  # the upper half is occluded
    fract = visib.reshape(n, -1).sum(1) / rows["mask"].reshape(n, -1).sum(1)
    for name in ("view_id", "level", "inplane_deg", "depth_mm"):
        del rows[name]
    rows.update(mask_visib=visib, visib_fract=fract.astype(np.float32),
                scene_id=np.full(n, 7, np.int32), im_id=np.arange(n, dtype=np.int32),
                inst_id=np.zeros(n, np.int32), crop_flags=np.zeros(n, np.uint8))
    return rows


def subset(rows: dict, index) -> dict:
    return {k: v[index] for k, v in rows.items()}
