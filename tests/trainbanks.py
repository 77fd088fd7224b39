"""Tiny learnable banks for training tests: a textured sphere per object (view-dependent
appearance, exact poses from bankgen), queries = the same views on random clutter with colour
changes (the nuisance a trained network learns to ignore)."""

from __future__ import annotations

import bankgen
import numpy as np

from template_bank import save_bank


def _texture(points: np.ndarray, obj: int) -> np.ndarray:
    rng = np.random.default_rng(100 + obj)
    w = rng.normal(0, 3.0, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, 3)
    return 0.5 + 0.5 * np.sin(points @ w.T + phase)


def render_rows(obj_ids, size: int, level: int = 2, queries: bool = False, seed: int = 0,
                noise: float = 0.08):
    from posekit.geometry.sphere import ViewpointSpec

    n_views = len(ViewpointSpec(level, "upper", 1).views())
    rows = bankgen.template_rows(obj_ids, n_views, size, seed)
    if level != 1:  # bankgen samples level 1; recompute geometry for the requested level
        views = ViewpointSpec(level, "upper", 1).views()
        k = len(obj_ids)
        rows["R_m2c"] = np.tile(views.R_m2c, (k, 1, 1))
        rows["t_m2c"] = np.tile(views.t_m2c, (k, 1))
        rows["view_dir"] = np.tile(views.view_dir, (k, 1))
        rows["view_id"] = np.tile(views.view_id, k)
        rows["level"] = np.tile(views.level, k)
        rows["inplane_deg"] = np.tile(views.inplane_deg, k).astype(np.float32)
        rows["depth_mm"] = rows["mask"] * rows["t_m2c"][:, 2, None, None].astype(np.float32)
    rng = np.random.default_rng(seed + 1)
    c, rad = (size - 1) / 2, size / 4
    yy, xx = np.mgrid[:size, :size]
    a, b = (xx - c) / rad, (yy - c) / rad
    inside = a ** 2 + b ** 2 <= 1
    z = np.sqrt(np.clip(1 - a ** 2 - b ** 2, 0, 1))
    rgb = np.zeros((len(rows["obj_id"]), size, size, 3))
    for i, (R, obj) in enumerate(zip(rows["R_m2c"], rows["obj_id"], strict=True)):
        p = a[..., None] * R[0] + b[..., None] * R[1] - z[..., None] * R[2]
        img = _texture(p, int(obj)) * inside[..., None]
        if queries:
            img = img * rng.uniform(0.6, 1.2, 3)  # colour / brightness change
            clutter = rng.uniform(0, 1, (size // 4, size // 4, 3)).repeat(4, 0).repeat(4, 1)
            img = np.where(inside[..., None], img, clutter)
            img = img + rng.normal(0, noise, img.shape)
        rgb[i] = img
    rows["rgb"] = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
    rows["mask"] = rows["mask"] & inside.astype(np.uint8)
    if queries:
        n = len(rows["obj_id"])
        for name in ("view_id", "level", "inplane_deg", "depth_mm"):
            del rows[name]
        rows.update(mask_visib=rows["mask"].copy(), visib_fract=np.ones(n, np.float32),
                    scene_id=np.full(n, 7, np.int32), im_id=np.arange(n, dtype=np.int32),
                    inst_id=np.zeros(n, np.int32), crop_flags=np.zeros(n, np.uint8))
    return rows


def write(path, obj_ids=(1, 2), size: int = 32, level: int = 2, queries: bool = False,
          seed: int = 0, noise: float = 0.08):
    rows = render_rows(obj_ids, size, level, queries, seed, noise)
    kind = "queries" if queries else "templates"
    return save_bank(path, kind, bankgen.objects(obj_ids), rows, config={"test": kind},
                     producer="trainbanks 1.0", overwrite=True)


def same_outputs(run_a, run_b, size: int, atol: float = 1e-5) -> bool:
    """Whether the checkpoints of two run folders give the same features (within ``atol``) on
    two random ``size`` x ``size`` images: a resumed run against one that went through."""
    import torch

    from matcher.nets import checkpoint as ckpt

    x = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        return torch.allclose(ckpt.load_model(run_a).eval()(x), ckpt.load_model(run_b).eval()(x),
                              atol=atol)
