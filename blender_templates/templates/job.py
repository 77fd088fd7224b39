"""A render job: objects x viewpoints -> one validated template bank (or one shard of it).

One Blender session per job: the scene is built once; before the bank is opened, every object
is imported and checked in every view (:func:`check_objects`, :mod:`fit`: refusals of real
mistakes, the clipping record of objects larger than the virtual box), the first one to render
staying in the scene; then the camera moves between templates and rows are streamed to
:class:`template_bank.BankWriter` in batches of ``batch_rows`` (memory stays flat), each object
imported once more (but the first). ``resume=True`` continues ``OUT.partial`` (or appends
nothing to a finished ``OUT``), skipping the templates already committed.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posekit.geometry.crops import template_K
from posekit.geometry.pose_error import view_dir_from_pose
from posekit.geometry.poses import apply_inplane
from posekit.geometry.sphere import TemplateViews, ViewpointSpec
from template_bank import BankError, BankWriter, interrupt

from .. import __version__
from ..errors import InputError
from ..jobs import JobOptions, JobResult
from ..objects.mesh_source import MeshSource
from ..progress import Progress
from ..scene import inplane
from ..scene.outputs import finalize
from . import fit
from .fit import Camera
from .plan import Group, existing_keys, remaining, shard_groups

PRODUCER = f"blender_templates {__version__}"


@dataclass
class Job(JobOptions):
    """What to render. ``sources`` from :func:`sources.discover`; ``viewpoints`` a
    ``ViewpointSpec`` (``preset`` is its name or "custom")."""

    sources: list[MeshSource]
    viewpoints: ViewpointSpec
    out: Path
    preset: str = "custom"


def image_camera(cfg: dict, distance_mm: float) -> Camera:
    """The camera of the stored templates: the crop camera, or the full frame."""
    if cfg["full_frame"]:
        width, height = (int(v) for v in cfg["full_frame_size"])
        return Camera(np.asarray(cfg["full_frame_K"], dtype=np.float64), width, height,
                      distance_mm, full_frame=True)
    size = int(cfg["size_px"])
    return Camera(template_K(size, distance_mm, cfg["box_side_mm"]), size, size, distance_mm)


def bank_config(job: Job, cfg: dict, engine: dict, clipped: dict | None = None) -> dict:
    """What is stored in /meta/config (and must match on --resume). ``clipped``: obj_id (str)
    -> :func:`fit.clip_record` of the objects that overflow the image; it depends on the meshes,
    viewpoints and camera only, so a resume or another shard of the same job computes the same."""
    vp = job.viewpoints
    return {"render": cfg, "engine": engine, "models": job.models, "clipped": clipped or {},
            "obj_ids": [s.obj_id for s in job.sources], "units": job.sources[0].units,
            "recenter": job.recenter,
            "viewpoints": {"preset": job.preset, "level": vp.level, "hemisphere": vp.hemisphere,
                           "inplane_steps": vp.inplane_steps, "distance_mm": vp.distance_mm},
            "shard": {"num_shards": job.num_shards, "shard_index": job.shard_index}}


def check_objects(job: Job, renderer, views: TemplateViews, camera: Camera,
                  cfg: dict, first: int = 0) -> tuple[dict, list[str]]:
    """Load every object of the job once and check it in every view (:mod:`fit`) before the
    bank is opened, so a refusal writes nothing; returns (clipping records by obj_id as str,
    warnings). All objects, not only this shard's: every shard stores the same config. Object
    ``first`` is loaded last, so the render starts with it in the scene (no second import)."""
    records = {}
    for index in [i for i in range(len(job.sources)) if i != first] + [first]:
        interrupt.check()
        loaded = renderer.set_object(job.sources[index], job.recenter)
        records[index] = fit.check_object(loaded.source.label, loaded.vertices_mm,
                                          loaded.info.diameter_mm, views, camera, cfg)
    clipped = {i: r for i, r in sorted(records.items()) if r is not None}
    return ({str(job.sources[i].obj_id): r for i, r in clipped.items()},
            [fit.clip_warning(job.sources[i].label, r, camera) for i, r in clipped.items()])


def _row(out: dict, views: TemplateViews, row: int, obj_id: int, K: np.ndarray) -> dict:
    R, t = views.R_m2c[row], views.t_m2c[row]
    return {**out, "R_m2c": R, "t_m2c": t, "K": K, "obj_id": np.int32(obj_id),
            "view_dir": view_dir_from_pose(R, t),
            "inplane_deg": np.float32(views.inplane_deg[row]),
            "view_id": np.int32(views.view_id[row]), "level": np.int8(views.level[row])}


def _render_group(renderer, group: Group, views: TemplateViews, K, width, height, cfg: dict,
                  canvas) -> list[dict]:
    """Bank arrays (rgb, mask, depth_mm) of each row of ``group``, in order."""
    outs = []
    if canvas is None:
        for row in group.rows.tolist():
            raw = renderer.render(views.R_m2c[row], views.t_m2c[row],
                                  float(views.inplane_deg[row]))
            outs.append(finalize(raw.rgba, raw.depth_m, cfg["mask_alpha"]))
        return outs
    first = int(group.rows[0])
    R_base, t_base = apply_inplane(views.R_m2c[first], views.t_m2c[first],
                                   -float(views.inplane_deg[first]))
    raw = renderer.render(R_base, t_base)
    for row in group.rows.tolist():
        theta = float(views.inplane_deg[row])
        if theta == 0.0:
            rgba, depth = inplane.crop_center(raw.rgba, raw.depth_m, canvas, width, height)
        else:
            rgba, depth = inplane.rotate(raw.rgba, raw.depth_m, theta, canvas, K, width, height)
        outs.append(finalize(rgba, depth, cfg["mask_alpha"]))
    return outs


class _Batch:
    """Rows of one object (``info``, declared to the writer with its first committed batch, so
    that a refused object leaves no declaration behind) written ``size`` at a time."""

    def __init__(self, writer: BankWriter, size: int):
        self.writer, self.size, self.rows, self.info = writer, size, [], None

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if len(self.rows) >= self.size:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.writer.add_object(self.info)
            self.writer.append({k: np.stack([r[k] for r in self.rows]) for k in self.rows[0]})
            self.rows = []


def _open_writer(job: Job, config: dict, camera: Camera, blender: str) -> BankWriter:
    try:
        return BankWriter(job.out, "templates", (camera.height, camera.width), config=config,
                          producer=PRODUCER, versions={"blender": blender},
                          mode="resume" if job.resume else "create", overwrite=job.overwrite)
    except BankError as err:
        raise InputError(str(err)) from err


def run_job(job: Job, cfg: dict) -> JobResult:
    """Render ``job`` with config ``cfg``; returns the summary. See module docstring."""
    from ..scene.render import Renderer

    start = time.perf_counter()
    views = job.viewpoints.views()
    camera = image_camera(cfg, job.viewpoints.distance_mm)
    try:
        groups = shard_groups(len(job.sources), views, job.num_shards, job.shard_index)
    except ValueError as err:
        raise InputError(str(err)) from err
    renderer = Renderer(cfg, camera.width, camera.height)
    try:
        first = groups[0].obj_index if groups else 0
        clipped, warnings = check_objects(job, renderer, views, camera, cfg, first)
        writer = _open_writer(job, bank_config(job, cfg, renderer.engine_info, clipped), camera,
                              renderer.engine_info["blender"])
        out, total, rendered = _write(job, cfg, renderer, writer, views, groups, camera,
                                      warnings)
    finally:
        renderer.close()
    return JobResult(out, total, rendered, time.perf_counter() - start, os.path.getsize(out),
                     renderer.engine_info, warnings)


def _write(job, cfg, renderer, writer, views, groups, camera, warnings) -> tuple[Path, int, int]:
    """Render the rows the bank lacks and close it: (OUT, rows of the shard, rows rendered).

    An input refusal met here (e.g. an empty template) removes OUT.partial when it holds no
    committed row (nothing written), and keeps it for --resume, saying so, when it does."""
    try:
        obj_ids = [s.obj_id for s in job.sources]
        done = existing_keys(writer.existing("obj_id", "level", "view_id", "inplane_deg"))
        todo, skipped = remaining(groups, obj_ids, views, done)
        total = sum(len(g.rows) for g in groups)
        rendered = _render_all(job, cfg, renderer, writer, views, todo, camera,
                               Progress(total, skipped, enabled=job.progress), warnings)
        interrupt.check()
        return writer.close(), total, rendered
    except InputError as err:
        rows = writer.num_rows
        writer.abort(discard_empty=True)
        if rows == 0:
            raise
        raise InputError(f"{err} ({writer.partial} is kept with the {rows} templates committed "
                         f"before this: fix the cause and rerun with --resume to continue)"
                         ) from err
    except ValueError as err:  # resume plan mismatch
        writer.abort()
        raise InputError(f"{job.out}: {err}") from err
    except BaseException:
        writer.abort()  # OUT.partial stays for --resume
        raise


def _object(renderer, source, recenter: bool):
    """``source`` in the scene: the object :func:`check_objects` left loaded, or a fresh import."""
    loaded = renderer.loaded
    if loaded is None or loaded.source is not source:
        loaded = renderer.set_object(source, recenter)
    return loaded


def _render_all(job, cfg, renderer, writer, views, todo, camera: Camera, progress,
                warnings) -> int:
    K, width, height = camera.K, camera.width, camera.height
    use_canvas = cfg["inplane"] == "rotate" and job.viewpoints.inplane_steps > 1
    canvas = inplane.canvas_for(K, width, height) if use_canvas else None
    batch = _Batch(writer, int(cfg["batch_rows"]))
    rendered = 0
    for obj_index in sorted({g.obj_index for g in todo}):
        groups = [g for g in todo if g.obj_index == obj_index]
        loaded = _object(renderer, job.sources[obj_index], job.recenter)
        batch.info = loaded.info
        if canvas is not None:
            renderer.set_intrinsics(canvas.K, canvas.width, canvas.height)
        else:
            renderer.set_intrinsics(K, width, height)
        for group in groups:
            interrupt.check()  # a Ctrl-C swallowed by a callback still stops the job here
            outs = _render_group(renderer, group, views, K, width, height, cfg, canvas)
            for row, out in zip(group.rows.tolist(), outs, strict=True):
                if not out["mask"].any():
                    raise InputError(
                        f"{loaded.source.label}: empty template (view_id "
                        f"{views.view_id[row]}, in-plane {views.inplane_deg[row]:g} deg): the "
                        f"object covers no pixel of the image (outside it, or thinner than a "
                        f"pixel)")
                batch.add(_row(out, views, row, loaded.info.obj_id, K))
            rendered += len(outs)
            progress.update(len(outs))
        batch.flush()
    progress.close()
    for message in warnings:
        print(f"warning: {message}", file=sys.stderr)
    return rendered
