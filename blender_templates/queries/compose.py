"""One query scene (``queries.job``, ``queries.frames``): the random draws placed in the
Blender scene, the two renders (target alone, full scene), the measured visibility, the
background composited in linear light, the augmentations; re-sampled until valid."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posekit.geometry.pose_error import view_dir_from_pose
from posekit.geometry.poses import project, transform
from template_bank.schema import CROP_TRUNCATED, DEFAULT_DEPTH_SCALE_MM

from ..errors import InputError
from ..objects.geometry import diameter
from ..scene.exr import channel, rgba_depth
from ..scene.outputs import NO_HIT_M, finalize, srgb_uint8
from .backgrounds import Backgrounds
from .sample import sample_distractors, sample_lights, sample_scene_camera

MAX_DEPTH_MM = 65535 * DEFAULT_DEPTH_SCALE_MM  # the largest depth a bank's uint16 holds


def measure_visibility(mask: np.ndarray, target_depth_mm: np.ndarray,
                       scene_depth_m: np.ndarray, eps_mm: float) -> tuple[np.ndarray, float]:
    """(mask_visib uint8, visib_fract) from the target-only and the full-scene depth passes."""
    hit = (scene_depth_m > 0) & (scene_depth_m < NO_HIT_M)
    scene_mm = np.where(hit, scene_depth_m * 1000.0, np.inf)
    occluded = (mask > 0) & (scene_mm < target_depth_mm - eps_mm)
    visib = ((mask > 0) & ~occluded).astype(np.uint8)
    n = int(mask.sum())
    return visib, (float(visib.sum()) / n if n else 0.0)


def scene_depth_mm(scene_depth_m: np.ndarray, visib: np.ndarray,
                   target_depth_mm: np.ndarray) -> np.ndarray:
    """The stored query depth: the full scene's z-depth in mm (target, occluders, clutter: what
    a depth camera sees), 0 where no surface was hit (photo / HDRI background) or beyond the
    uint16 range of the bank; on the visible target pixels the target's own (hole-filled)
    depth, so that depth and mask_visib agree exactly."""
    hit = (scene_depth_m > 0) & (scene_depth_m < NO_HIT_M)
    depth = np.where(hit, scene_depth_m * 1000.0, 0.0)
    depth = np.where(visib > 0, target_depth_mm, depth)
    return np.where(depth <= MAX_DEPTH_MM, depth, 0.0).astype(np.float32)


def touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def srgb_to_linear(rgb_uint8: np.ndarray) -> np.ndarray:
    x = rgb_uint8.astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


@dataclass
class Shot:
    """The cameras of one scene: the crop camera (R, t, K, its in-plane angle) and the one
    rendered (the crop's, or the source camera for a full frame) with its image size."""

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    inplane_deg: float
    R_cam: np.ndarray
    t_cam: np.ndarray
    K_cam: np.ndarray
    width: int
    height: int
    full_frame: bool = False


def _shot(rng, q: dict, size: int, vertices_mm, frame: tuple | None) -> Shot:
    R, t, K, inplane_deg, R_src, t_src = sample_scene_camera(
        rng, q, size, vertices_mm, None if frame is None else frame[0])
    if frame is None:
        return Shot(R, t, K, inplane_deg, R, t, K, size, size)
    return Shot(R, t, K, inplane_deg, R_src, t_src, np.asarray(frame[0], np.float64),
                *frame[1:], full_frame=True)


def _stage(qs, bgs: Backgrounds, loaded, q: dict, shot: Shot, size: int, rng, bg_rng):
    """Distractors, lights, world, background and target material of the scene, in the order
    of the draws (the seed's scene depends on it); returns the background draw."""
    radius = float(np.linalg.norm(loaded.vertices_mm, axis=1).max())
    radius = min(radius, diameter(loaded.vertices_mm) / 2.0 * 1.2)
    qs.r.set_intrinsics(shot.K_cam, shot.width, shot.height)
    placements = sample_distractors(rng, q, shot.R, shot.t, shot.K, size, radius,
                                    [d.radius_mm for d in qs.pool],
                                    qs.eligible(loaded.source.obj_id))
    qs.set_distractors(placements, rng)
    qs.set_lights(sample_lights(rng, q, shot.R, shot.t))
    kind, background, bg_name = bgs.draw(bg_rng, max(shot.width, shot.height))
    if kind == "photo":
        background = background[:shot.height, :shot.width]
    mean = (srgb_to_linear(background).reshape(-1, 3).mean(0) if kind == "photo"
            else np.full(3, 0.3))
    qs.set_world(mean, rng.uniform(*q["ambient"]), background if kind == "hdri" else None,
                 bg_rng.uniform(0, 360))
    qs.perturb_target({"hue": rng.uniform(-q["material_hue"], q["material_hue"]),
                       "saturation": 1 + rng.uniform(-1, 1) * q["material_saturation"],
                       "value": 1 + rng.uniform(-1, 1) * q["material_value"],
                       "roughness": rng.uniform(-1, 1) * q["material_roughness"]})
    return kind, background, bg_name


def _target(qs, q: dict, cfg: dict, shot: Shot, size: int) -> tuple[dict | None, str]:
    """Render 1, the target alone: (its finalized mask and depth, "") or (None, reason)."""
    rgba, depth = rgba_depth(qs.render_target(shot.R_cam, shot.t_cam, q["mask_samples"]))
    target = finalize(rgba, depth, cfg["mask_alpha"])
    # min_mask_frac is of the crop: in a full frame, of the crop's area in source pixels
    crop_area = size * size if not shot.full_frame else \
        (shot.K_cam[0, 0] * q["box_side_mm"] / float(np.linalg.norm(shot.t_cam))) ** 2
    if target["mask"].sum() < q["min_mask_frac"] * crop_area:
        return None, f"target too small ({int(target['mask'].sum())} px)"
    return target, ""


def _row(shot: Shot, target: dict, rgb, depth, visib, fract: float) -> dict:
    mask = target["mask"]
    return {"rgb": rgb, "mask": mask, "mask_visib": visib,
            "depth_mm": scene_depth_mm(depth, visib, target["depth_mm"]),
            "R_m2c": shot.R_cam, "t_m2c": shot.t_cam, "K": shot.K_cam,
            "view_dir": view_dir_from_pose(shot.R, shot.t),
            "inplane_deg": np.float32(shot.inplane_deg), "visib_fract": np.float32(fract),
            "crop_flags": np.uint8(CROP_TRUNCATED if touches_border(mask) else 0)}


def render_scene(qs, bgs: Backgrounds, loaded, q: dict, cfg: dict, size: int,
                 rng: np.random.Generator, frame: tuple | None = None
                 ) -> tuple[dict | None, str]:
    """One attempt at a scene: (row dict, "") or (None, reason to re-sample).

    ``frame = (K_src, width, height)`` renders the scene whole by its source camera instead of
    the ``size`` crop camera (``frames``: full-frame scenes); the draws are the same, so the
    scene of a seed is the same in both."""
    from posekit.augment import augment

    # background and augmentation draw from their own streams: the geometry of a scene does
    # not depend on which backgrounds are installed
    bg_rng = np.random.default_rng(rng.integers(2**63))
    aug_rng = np.random.default_rng(rng.integers(2**63))
    shot = _shot(rng, q, size, loaded.vertices_mm, frame)
    uv = project(shot.K_cam, transform(shot.R_cam, shot.t_cam, loaded.vertices_mm))
    inside = ((uv >= -0.5) & (uv <= np.array([shot.width, shot.height]) - 0.5)).all(axis=1)
    if inside.mean() < 0.5:
        return None, "target mostly outside the image"
    kind, background, bg_name = _stage(qs, bgs, loaded, q, shot, size, rng, bg_rng)
    target, reason = _target(qs, q, cfg, shot, size)
    if target is None:
        return None, reason
    ch = qs.render_full(shot.R_cam, shot.t_cam, transparent=kind != "hdri")
    rgba, depth = rgba_depth(ch)
    visib, fract = measure_visibility(target["mask"], target["depth_mm"], depth,
                                      q["occlusion_eps_mm"])
    if fract < q["min_visib"] or not visib.any():
        return None, f"target too occluded (visib_fract {fract:.2f} < {q['min_visib']})"
    linear = rgba[..., :3]
    if kind == "photo":
        linear = linear + (1.0 - np.clip(rgba[..., 3:], 0, 1)) * srgb_to_linear(background)
    rgb = srgb_uint8(linear)
    if q["augment"]:
        rgb = augment(rgb, aug_rng, q["augment_params"])
    row = _row(shot, target, rgb, depth, visib, fract)
    if q["store_index_pass"]:
        name = "Object Index" if any("Object Index" in k for k in ch) else "IndexOB"
        row["_index"] = np.rint(channel(ch, name, "X")).astype(np.int32)
        row["_background"] = bg_name
        row["_target_depth_mm"] = target["depth_mm"]
    return row, ""


def make_scene(qs, bgs, loaded, q, cfg, size, seed_key, frame: tuple | None = None
               ) -> tuple[dict, int]:
    """Draw attempts from ``default_rng(seed_key)`` until one is valid; (row, tries - 1)."""
    rng = np.random.default_rng(seed_key)
    reasons = []
    for _ in range(int(q["max_tries"])):
        row, reason = render_scene(qs, bgs, loaded, q, cfg, size, rng, frame)
        if row is not None:
            return row, len(reasons)
        reasons.append(reason)
    common = max(set(reasons), key=reasons.count)
    raise InputError(f"{loaded.source.label}: could not make a valid query scene after "
                     f"{q['max_tries']} tries (most often: {common}); lower min_visib / "
                     f"min_mask_frac or fewer occluders (--set-query KEY=VALUE)")
