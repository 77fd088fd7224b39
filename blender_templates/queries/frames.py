"""Full-frame query scenes (``scripts/render.py --mode queries --full-frame --out DIR``): the
scenes of :mod:`queries` seen by their *source* camera (``--K``, ``--frame-size``; default the
LINEMOD camera, 640 x 480) and written as a BOP dataset folder, so that they reach the matcher
the way a user's photos do: ``python -m matcher.prepare --dataset bop --root DIR``.

A scene is drawn exactly as a crop scene (target pose, occluders, clutter, lights, background,
material, augmentations: ``compose.render_scene`` and ``sample``), then rendered whole by the
camera that the crop would be cut from (:func:`sample.sample_scene_camera`; both cameras share
one centre, so the occluders placed in the crop still cover the target). The augmentations act
on the whole frame, as a camera's blur, noise and JPEG do; ``prepare`` then resamples the crop
from it. A crop scene renders the crop camera directly instead (sharp at 224 px whatever the
distance), which is the difference these frames exist to measure.

Layout (``posekit.bop.write``; BOP's format):
- ``DIR/models/models_info.json`` (diameter, bounding box, symmetries, mm) and
  ``DIR/models/obj_OBJID:06d.ply`` (the rendered mesh's vertices and triangles, mm);
- ``DIR/test/OBJID:06d/``: one scene per object, image id = query index, one annotated
  instance (the target; inst 0). ``rgb/`` PNG, ``depth/`` uint16 (``depth_scale`` 0.1 mm,
  the full scene's depth as a depth camera sees it), ``mask/``, ``mask_visib/`` and the three
  JSON files; ``DIR/render_config.json`` records the configs.
Distractors are not annotated: with ``distractor_meshes`` the other objects of the job appear
as unlabelled clutter, so these folders score pose estimation, not detection.

Resume: a frame counts as done when ``scene_gt.json`` lists it (its images are written first,
each atomically), so ``--resume`` re-renders at most the frame that was interrupted. The scene
of (object, query q) is drawn from the same seed key as the crop scene of that (object, q).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from posekit.bop.io import read_json
from posekit.bop.write import (
    camera_entry,
    gt_entry,
    gt_info_entry,
    models_info_entry,
    write_json,
    write_ply,
    write_png,
)
from template_bank.schema import DEFAULT_DEPTH_SCALE_MM

from ..errors import InputError
from ..progress import Progress
from .compose import make_scene
from .config import distractor_pool
from .job import (
    QueryJob,
    QueryResult,
    plan,
    query_bank_config,
    resolve_query_config,
)

SPLIT = "test"


def check_frames_out(out: Path, resume: bool, overwrite: bool) -> Path:
    """The output folder: new, or (``--resume``) one this mode wrote, or (``--overwrite``)
    emptied of what this mode writes. Anything else in it is refused, never deleted."""
    if resume and overwrite:
        raise InputError("--resume and --overwrite contradict each other")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: --full-frame queries write a BOP folder; {out} is a "
                         f"file")
    ours = {"models", SPLIT, "render_config.json"}
    if out.is_dir() and any(out.iterdir()):
        other = sorted(p.name for p in out.iterdir() if p.name not in ours)
        if other:
            raise InputError(f"--out {out} holds other files ({', '.join(other[:5])}); give a "
                             f"new or empty folder")
        if not (resume or overwrite):
            raise InputError(f"--out {out} exists; pass --overwrite to replace it (or "
                             f"--resume)")
        if overwrite:
            for name in ours:
                target = out / name
                shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
    try:
        (out / "models").mkdir(parents=True, exist_ok=True)
        (out / SPLIT).mkdir(exist_ok=True)
    except OSError as err:
        raise InputError(f"--out {out}: cannot create it ({err.strerror or err})") from err
    if not os.access(out, os.W_OK):
        raise InputError(f"--out {out}: the folder is not writable")
    return out


class _SceneFiles:
    """The JSON files of one scene folder, kept in memory and rewritten after every frame."""

    def __init__(self, folder: Path):
        self.dir = folder
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        self.data = {}
        for name in ("scene_camera", "scene_gt", "scene_gt_info"):
            path = folder / f"{name}.json"
            self.data[name] = ({int(k): v for k, v in read_json(path).items()}
                               if path.is_file() else {})

    def done(self) -> set[int]:
        return set(self.data["scene_gt"]) & set(self.data["scene_camera"]) & \
            set(self.data["scene_gt_info"])

    def add(self, im_id: int, frame: dict, obj_id: int) -> None:
        name = f"{im_id:06d}"
        write_png(self.dir / "rgb" / f"{name}.png", frame["rgb"])
        depth = np.rint(frame["depth_mm"] / DEFAULT_DEPTH_SCALE_MM).astype(np.uint16)
        write_png(self.dir / "depth" / f"{name}.png", depth)
        write_png(self.dir / "mask" / f"{name}_000000.png", frame["mask"] * 255)
        write_png(self.dir / "mask_visib" / f"{name}_000000.png", frame["mask_visib"] * 255)
        self.data["scene_camera"][im_id] = camera_entry(frame["K"], DEFAULT_DEPTH_SCALE_MM)
        self.data["scene_gt_info"][im_id] = [gt_info_entry(frame["mask"], frame["mask_visib"],
                                                           depth > 0)]
        self.data["scene_gt"][im_id] = [gt_entry(obj_id, frame["R_m2c"], frame["t_m2c"])]
        for key in ("scene_camera", "scene_gt_info", "scene_gt"):  # scene_gt last: "done"
            write_json(self.dir / f"{key}.json", dict(sorted(self.data[key].items())))


def _faces(obj) -> np.ndarray | None:
    mesh = getattr(obj, "data", None)
    if mesh is None or not hasattr(mesh, "loop_triangles"):
        return None
    mesh.calc_loop_triangles()
    return np.array([tri.vertices[:] for tri in mesh.loop_triangles], dtype=np.int64)


def _write_model(out: Path, loaded, info_all: dict) -> None:
    obj_id = int(loaded.source.obj_id)
    faces = _faces(loaded.obj)
    if faces is not None and (faces.size == 0 or faces.max() >= len(loaded.vertices_mm)):
        faces = None  # the Blender mesh's vertices are not those of vertices_mm: points only
    write_ply(out / "models" / f"obj_{obj_id:06d}.ply", loaded.vertices_mm, faces)
    info_all[obj_id] = models_info_entry(loaded.vertices_mm, loaded.info.diameter_mm,
                                         loaded.info.symmetry)
    write_json(out / "models" / "models_info.json", dict(sorted(info_all.items())))


def run_frame_job(job: QueryJob, cfg: dict, q: dict) -> QueryResult:
    """Render the full-frame scenes of ``job`` into the BOP folder ``job.out``."""
    from ..scene.render import Renderer
    from .backgrounds import Backgrounds
    from .scene import QueryScene

    if job.num_shards != 1:
        raise InputError("--full-frame queries are one job (--num-shards 1): the scenes share "
                         "their JSON files")
    q = resolve_query_config(job, q)
    out = check_frames_out(job.out, job.resume, job.overwrite)
    start = time.perf_counter()
    todo_all = plan(len(job.sources), job.num_queries)
    bgs = Backgrounds(q)
    width, height = (int(v) for v in cfg["full_frame_size"])
    renderer = Renderer(cfg, width, height)
    config = query_bank_config(job, cfg, q, renderer.engine_info, bgs.record())
    write_json(out / "render_config.json", {"queries_full_frame": json.loads(
        json.dumps(config, default=str))})
    info_path = out / "models" / "models_info.json"
    info_all = ({int(k): v for k, v in read_json(info_path).items()}
                if info_path.is_file() else {})
    result = QueryResult(out, len(todo_all), 0, 0.0, 0, renderer.engine_info)
    try:
        qs = QueryScene(renderer, distractor_pool(q), q["lights"][1],
                        job.sources if q["distractor_meshes"] else None)
        scenes = {i: _SceneFiles(out / SPLIT / f"{s.obj_id:06d}")
                  for i, s in enumerate(job.sources)}
        todo = [x for x in todo_all if x[1] not in scenes[x[0]].done()]
        progress = Progress(len(todo_all), len(todo_all) - len(todo), enabled=job.progress)
        for obj_index in sorted({x[0] for x in todo}):
            source = job.sources[obj_index]
            loaded = renderer.set_object(source, job.recenter)
            qs.prepare_target()
            _write_model(out, loaded, info_all)
            for _, qi, _ in [x for x in todo if x[0] == obj_index]:
                frame, resampled = make_scene(qs, bgs, loaded, q, cfg, int(cfg["size_px"]),
                                              [int(q["seed"]), int(source.obj_id), int(qi)],
                                              (cfg["full_frame_K"], width, height))
                scenes[obj_index].add(int(qi), frame, int(source.obj_id))
                result.resampled += resampled
                result.visib.append(float(frame["visib_fract"]))
                result.rendered += 1
                progress.update(1)
        progress.close()
    finally:
        renderer.close()
    result.rows = len(todo_all)
    result.seconds = time.perf_counter() - start
    result.size_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return result
