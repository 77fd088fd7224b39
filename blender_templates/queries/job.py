"""Query-scene mode (``scripts/render.py --mode queries``): randomized, occluded, realistic
query crops with ground truth, written as a ``template_bank`` query set (kind "queries").

Each scene (one query): the target at a random viewpoint (upper hemisphere by default) and
distance, seen by a source camera (LINEMOD K) with random roll and off-centre position; the
query crop is the LINEMOD virtual-box crop of that pose
(``posekit.geometry.crops.virtual_box_crop``, up-aligned), turned by a random in-plane angle
and jittered (principal point shift and scale), or the T-LESS bounding-box crop (``bbox_crop`` of
the projected mesh's box, jittered) with
``crop="bbox"``. The renderer's camera *is* the crop camera (K = the crop's K, pose = the crop
frame pose), which is exactly what the real photo cropped with H would show.

Distractors (procedural shapes, random size, colour, checker texture) are placed between the
camera and the target so that they overlap it (occluders), and behind / around it (clutter);
1-4 random point lights (position, colour, energy); world colour from the background; material
perturbation of the target (hue / saturation / value / roughness); a real photo composited
behind the render (linear light), or a Blender HDRI as world light and background; Pillow
augmentations of the final crop.

Visibility is measured: render 1 is the target alone (full / amodal mask = alpha >= 0.5, its
z-depth), render 2 the full scene (RGB, z-depth). A pixel of the full mask is occluded when the
full scene's depth there is nearer than the target's by more than ``occlusion_eps_mm``;
``mask_visib = mask & ~occluded``, ``visib_fract = |mask_visib| / |mask|``. Scenes whose target
is too small (``min_mask_frac`` of the crop) or too occluded (``visib_fract < min_visib``) are
re-sampled (new random draw), at most ``max_tries`` times, then the job fails with a message.
The stored ``depth`` is the full scene's (render 2; occluders and clutter included, 0 on the
background), as a depth camera would see it, so that VSD's visibility test sees the occluders;
the config says so (``queries.depth = "scene"``; older files stored the target alone).

Held-out content: distractor shapes (``distractor_kinds``) and background photos
(``photo_pool``) of training scenes exclude those of the test scenes (``qconfig.py``).

Determinism: the scene of (obj_id, query index q) is drawn from ``default_rng([seed, obj_id,
q])``; its scene id is ``scene_id_offset + global index`` (object-major; automatic offset
``100000 * seed``), so shards (contiguous
chunks of the global list) merge into the single-run set, and ``--resume`` skips rows already
written (row key (obj_id, scene_id, im_id = 0, inst_id = 0)).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posekit.geometry.pose_error import view_dir_from_pose
from posekit.geometry.poses import project, transform
from template_bank import BankError, BankWriter
from template_bank.schema import CROP_TRUNCATED, DEFAULT_DEPTH_SCALE_MM

from .. import __version__
from ..errors import InputError
from ..objects.mesh_source import MeshSource
from ..objects.training import refuse_test_objects
from ..photos import Backgrounds
from ..progress import Progress
from ..scene.outputs import NO_HIT_M, finalize, srgb_uint8
from ..templates.job import JobResult
from .config import QUERY_DEFAULTS as QUERY_DEFAULTS  # re-exported (cli, tests)
from .config import distractor_pool, photo_pool_of
from .config import make_query_config as make_query_config
from .sample import inplane_of as inplane_of  # re-exported (tests)
from .sample import sample_distractors, sample_lights, sample_scene_camera

_Backgrounds = Backgrounds  # the old name (tests, benchmarks/queries.py)
PRODUCER = f"blender_templates {__version__} (queries)"
SCENES_PER_SEED = 100_000  # automatic scene ids: seed * this + global query index
MAX_DEPTH_MM = 65535 * DEFAULT_DEPTH_SCALE_MM  # the largest depth a bank's uint16 holds


@dataclass
class QueryJob:
    sources: list[MeshSource]
    out: Path
    num_queries: int
    models: str = ""
    recenter: bool = False
    num_shards: int = 1
    shard_index: int = 0
    resume: bool = False
    overwrite: bool = False
    progress: bool = True


@dataclass
class QueryResult(JobResult):
    resampled: int = 0
    visib: list = field(default_factory=list)

    def line(self) -> str:
        return (f"{self.out}: {self.rows} queries ({self.rendered} rendered now, "
                f"{self.resampled} scenes re-sampled) in {self.seconds:.1f} s, "
                f"{self.rate:.2f} queries/s, {self.size_bytes / 2**20:.1f} MiB")


# ---------------------------------------------------------------------- plan (numpy only)
def plan(num_objects: int, num_queries: int, num_shards: int = 1,
         shard_index: int = 0) -> list[tuple[int, int, int]]:
    """(object index, query index q, global index g) of one shard: contiguous chunks of the
    object-major global list."""
    if num_queries < 1:
        raise InputError(f"--num-queries must be >= 1, got {num_queries}")
    if not (num_shards >= 1 and 0 <= shard_index < num_shards):
        raise InputError(f"--shard-index must be in [0, {num_shards - 1}], got {shard_index}")
    total = num_objects * num_queries
    return [(g // num_queries, g % num_queries, g) for g in range(total)
            if (g * num_shards) // total == shard_index]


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


# ---------------------------------------------------------------------- rendering
def srgb_to_linear(rgb_uint8: np.ndarray) -> np.ndarray:
    x = rgb_uint8.astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def render_scene(qs, bgs: Backgrounds, loaded, q: dict, cfg: dict, size: int,
                 rng: np.random.Generator, frame: tuple | None = None
                 ) -> tuple[dict | None, str]:
    """One attempt at a scene: (row dict, "") or (None, reason to re-sample).

    ``frame = (K_src, width, height)`` renders the scene whole by its source camera instead of
    the ``size`` crop camera (``qframes``: full-frame scenes); the draws are the same, so the
    scene of a seed is the same in both."""
    from ..objects.geometry import diameter
    from .augment import augment

    # background and augmentation draw from their own streams: the geometry of a scene does
    # not depend on which backgrounds are installed
    bg_rng = np.random.default_rng(rng.integers(2**63))
    aug_rng = np.random.default_rng(rng.integers(2**63))
    R, t, K, inplane_deg, R_src, t_src = sample_scene_camera(
        rng, q, size, loaded.vertices_mm, None if frame is None else frame[0])
    # the rendered camera: the crop's, or the source's for a full frame
    R_cam, t_cam, K_cam, (w, h) = (R, t, K, (size, size)) if frame is None else \
        (R_src, t_src, np.asarray(frame[0], np.float64), frame[1:])
    uv = project(K_cam, transform(R_cam, t_cam, loaded.vertices_mm))
    inside = ((uv >= -0.5) & (uv <= np.array([w, h]) - 0.5)).all(axis=1).mean()
    if inside < 0.5:
        return None, "target mostly outside the image"
    radius = float(np.linalg.norm(loaded.vertices_mm, axis=1).max())
    radius = min(radius, diameter(loaded.vertices_mm) / 2.0 * 1.2)
    qs.r.set_intrinsics(K_cam, w, h)
    placements = sample_distractors(rng, q, R, t, K, size, radius,
                                    [d.radius_mm for d in qs.pool],
                                    qs.eligible(loaded.source.obj_id))
    qs.set_distractors(placements, rng)
    qs.set_lights(sample_lights(rng, q, R, t))
    kind, background, bg_name = bgs.draw(bg_rng, max(w, h))
    if kind == "photo":
        background = background[:h, :w]
    mean = (srgb_to_linear(background).reshape(-1, 3).mean(0) if kind == "photo"
            else np.full(3, 0.3))
    qs.set_world(mean, rng.uniform(*q["ambient"]), background if kind == "hdri" else None,
                 bg_rng.uniform(0, 360))
    qs.perturb_target({"hue": rng.uniform(-q["material_hue"], q["material_hue"]),
                       "saturation": 1 + rng.uniform(-1, 1) * q["material_saturation"],
                       "value": 1 + rng.uniform(-1, 1) * q["material_value"],
                       "roughness": rng.uniform(-1, 1) * q["material_roughness"]})
    ch_t = qs.render_target(R_cam, t_cam, q["mask_samples"])
    from ..scene.render import _channel

    rgba_t = np.stack([_channel(ch_t, "Combined", c) for c in "RGBA"], axis=-1)
    target = finalize(rgba_t, _channel(ch_t, "Depth", "Z"), cfg["mask_alpha"])
    mask = target["mask"]
    # min_mask_frac is of the crop: in a full frame, of the crop's area in source pixels
    crop_area = size * size if frame is None else \
        (K_cam[0, 0] * q["box_side_mm"] / float(np.linalg.norm(t_cam))) ** 2
    if mask.sum() < q["min_mask_frac"] * crop_area:
        return None, f"target too small ({int(mask.sum())} px)"
    ch = qs.render_full(R_cam, t_cam, transparent=kind != "hdri")
    rgba = np.stack([_channel(ch, "Combined", c) for c in "RGBA"], axis=-1)
    depth = _channel(ch, "Depth", "Z")
    visib, fract = measure_visibility(mask, target["depth_mm"], depth, q["occlusion_eps_mm"])
    if fract < q["min_visib"] or not visib.any():
        return None, f"target too occluded (visib_fract {fract:.2f} < {q['min_visib']})"
    linear = rgba[..., :3]
    if kind == "photo":
        linear = linear + (1.0 - np.clip(rgba[..., 3:], 0, 1)) * srgb_to_linear(background)
    rgb = srgb_uint8(linear)
    if q["augment"]:
        rgb = augment(rgb, aug_rng, q["augment_params"])
    row = {"rgb": rgb, "mask": mask, "mask_visib": visib,
           "depth_mm": scene_depth_mm(depth, visib, target["depth_mm"]),
           "R_m2c": R_cam, "t_m2c": t_cam, "K": K_cam, "view_dir": view_dir_from_pose(R, t),
           "inplane_deg": np.float32(inplane_deg), "visib_fract": np.float32(fract),
           "crop_flags": np.uint8(CROP_TRUNCATED if touches_border(mask) else 0)}
    if q["store_index_pass"]:
        name = "Object Index" if any("Object Index" in k for k in ch) else "IndexOB"
        row["_index"] = np.rint(_channel(ch, name, "X")).astype(np.int32)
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


def query_bank_config(job: QueryJob, cfg: dict, q: dict, engine: dict,
                      backgrounds: dict | None = None) -> dict:
    return {"mode": "queries", "render": cfg, "queries": q, "engine": engine,
            "backgrounds": backgrounds or {},
            "models": job.models, "obj_ids": [s.obj_id for s in job.sources],
            "distractors": ([f"mesh:{s.obj_id}" for s in job.sources] if q["distractor_meshes"]
                            else [f"proc:{kind}:{seed}" for kind, seed in distractor_pool(q)]),
            "num_queries": job.num_queries, "recenter": job.recenter,
            "shard": {"num_shards": job.num_shards, "shard_index": job.shard_index}}


def resolve_query_config(job: QueryJob, q: dict) -> dict:
    """The query config of ``job``, checked, with scene ids and the photo pool resolved."""
    if q["purpose"] not in ("training", "test"):
        raise InputError(f"query config purpose must be 'training' or 'test', not "
                         f"{q['purpose']!r}")
    if q["purpose"] == "training":
        refuse_test_objects(job.sources, "query scenes (training data); a synthetic test "
                                         "set takes --test-set")
    q = dict(q)
    if q["scene_id_offset"] < 0:
        if len(job.sources) * job.num_queries > SCENES_PER_SEED:
            raise InputError(f"more than {SCENES_PER_SEED} queries: pass an explicit "
                             f"--set-query scene_id_offset=N (scene ids must stay unique)")
        q["scene_id_offset"] = SCENES_PER_SEED * int(q["seed"])
    q["photo_pool"] = photo_pool_of(q)  # recorded resolved; "auto" would hide the pool
    needs_pil = q["augment"] or q["backgrounds"] not in ("hdri", "none")
    if needs_pil and importlib.util.find_spec("PIL") is None:
        raise InputError(f"this Python ({sys.executable}) has no Pillow, needed for photo "
                         f"backgrounds and augmentations: pip install Pillow (Debian's Blender: "
                         f"apt-get install python3-pil), or pass --backgrounds hdri "
                         f"--no-augment")
    return q


def run_query_job(job: QueryJob, cfg: dict, q: dict) -> QueryResult:
    """Render the query set of ``job``; returns the summary (see module docstring)."""
    from ..scene.render import Renderer
    from .scene import QueryScene

    q = resolve_query_config(job, q)
    start = time.perf_counter()
    size = int(cfg["size_px"])
    todo_all = plan(len(job.sources), job.num_queries, job.num_shards, job.shard_index)
    bgs = Backgrounds(q)
    renderer = Renderer(cfg, size, size)
    try:
        writer = BankWriter(job.out, "queries", (size, size),
                            config=query_bank_config(job, cfg, q, renderer.engine_info,
                                                     bgs.record()),
                            producer=PRODUCER, versions={"blender": renderer.engine_info[
                                "blender"]}, mode="resume" if job.resume else "create",
                            overwrite=job.overwrite, optional_fields=("depth", "inplane_deg"))
    except BankError as err:
        raise InputError(str(err)) from err
    had_rows = writer.num_rows > 0
    done = writer.existing("obj_id", "scene_id")
    done_keys = set(zip(done["obj_id"].tolist(), done["scene_id"].tolist(), strict=True))
    result = QueryResult(job.out, len(todo_all), 0, 0.0, 0, renderer.engine_info)
    try:
        qs = QueryScene(renderer, distractor_pool(q), q["lights"][1],
                        job.sources if q["distractor_meshes"] else None)
        obj_ids = [s.obj_id for s in job.sources]
        todo = [x for x in todo_all
                if (obj_ids[x[0]], q["scene_id_offset"] + x[2]) not in done_keys]
        progress = Progress(len(todo_all), len(todo_all) - len(todo), enabled=job.progress)
        batch = []
        for obj_index in sorted({x[0] for x in todo}):
            source = job.sources[obj_index]
            loaded = renderer.set_object(source, job.recenter)
            qs.prepare_target()
            writer.add_object(loaded.info)
            for _, qi, g in [x for x in todo if x[0] == obj_index]:
                row, resampled = make_scene(qs, bgs, loaded, q, cfg, size,
                                            [int(q["seed"]), int(source.obj_id), int(qi)])
                result.resampled += resampled
                result.visib.append(float(row["visib_fract"]))
                row = {k: v for k, v in row.items() if not k.startswith("_")}
                row.update(obj_id=np.int32(source.obj_id),
                           scene_id=np.int32(q["scene_id_offset"] + g), im_id=np.int32(0),
                           inst_id=np.int32(0))
                batch.append(row)
                result.rendered += 1
                progress.update(1)
                if len(batch) >= int(cfg["batch_rows"]):
                    writer.append({k: np.stack([r[k] for r in batch]) for k in batch[0]})
                    batch = []
            if batch:
                writer.append({k: np.stack([r[k] for r in batch]) for k in batch[0]})
                batch = []
        progress.close()
        out = writer.close()
    except InputError:
        writer.abort()
        if not had_rows:
            writer.partial.unlink(missing_ok=True)
        raise
    except BaseException:
        writer.abort()
        raise
    finally:
        renderer.close()
    result.seconds = time.perf_counter() - start
    result.size_bytes = os.path.getsize(out)
    result.out = out
    if result.resampled:
        print(f"note: {result.resampled} scenes were re-sampled (target too small or too "
              f"occluded)", file=sys.stderr)
    return result
