"""A render job: objects x viewpoints -> one validated template bank (or one shard of it).

One Blender session per job: the scene is built once, each object is imported once, the camera
moves between templates, and rows are streamed to :class:`template_bank.BankWriter` in batches
of ``batch_rows`` (memory stays flat). ``resume=True`` continues ``OUT.partial`` (or appends
nothing to a finished ``OUT``), skipping the templates already committed.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from template_bank import BankError, BankWriter
from template_bank.crops import template_K
from template_bank.pose_error import view_dir_from_pose
from template_bank.poses import apply_inplane
from template_bank.sphere import TemplateViews, ViewpointSpec

from . import __version__, inplane, interrupt
from .errors import InputError
from .geometry import check_fit
from .mesh_source import MeshSource
from .outputs import finalize
from .plan import Group, existing_keys, remaining, shard_groups
from .progress import Progress

PRODUCER = f"blender_templates {__version__}"


@dataclass
class Job:
    """What to render. ``sources`` from :func:`sources.discover`; ``viewpoints`` a
    ``ViewpointSpec`` (``preset`` is its name or "custom")."""

    sources: list[MeshSource]
    viewpoints: ViewpointSpec
    out: Path
    preset: str = "custom"
    models: str = ""
    recenter: bool = False
    num_shards: int = 1
    shard_index: int = 0
    resume: bool = False
    overwrite: bool = False
    progress: bool = True


@dataclass
class JobResult:
    """Summary of a finished job (what the command line prints)."""

    out: Path
    rows: int
    rendered: int
    seconds: float
    size_bytes: int
    engine: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.rendered / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        return (f"{self.out}: {self.rows} templates ({self.rendered} rendered now) in "
                f"{self.seconds:.1f} s, {self.rate:.2f} templates/s, "
                f"{self.size_bytes / 2**20:.1f} MiB")


def image_camera(cfg: dict, distance_mm: float) -> tuple[np.ndarray, int, int]:
    """(K, width, height) of the stored templates: the crop camera, or the full frame."""
    if cfg["full_frame"]:
        width, height = (int(v) for v in cfg["full_frame_size"])
        return np.asarray(cfg["full_frame_K"], dtype=np.float64), width, height
    size = int(cfg["size_px"])
    return template_K(size, distance_mm, cfg["box_side_mm"]), size, size


def bank_config(job: Job, cfg: dict, engine: dict) -> dict:
    """What is stored in /meta/config (and must match on --resume)."""
    vp = job.viewpoints
    return {"render": cfg, "engine": engine, "models": job.models,
            "obj_ids": [s.obj_id for s in job.sources], "units": job.sources[0].units,
            "recenter": job.recenter,
            "viewpoints": {"preset": job.preset, "level": vp.level, "hemisphere": vp.hemisphere,
                           "inplane_steps": vp.inplane_steps, "distance_mm": vp.distance_mm},
            "shard": {"num_shards": job.num_shards, "shard_index": job.shard_index}}


def _check_object_fits(loaded, views: TemplateViews, rows: np.ndarray, K, width, height,
                       cfg: dict) -> list[str]:
    """Refuse objects that leave the image; returns warnings for slightly clipped ones."""
    label = loaded.source.label
    fit = check_fit(loaded.vertices_mm, views.R_m2c[rows], views.t_m2c[rows], K, width, height)
    if fit.behind.any():
        i = int(np.argmax(fit.behind))
        raise InputError(f"{label}: the camera at {views.t_m2c[rows[i]][2]:.0f} mm is inside "
                         f"or behind the object (view_id {views.view_id[rows[i]]}); wrong "
                         f"--units, or use a larger --distance-mm")
    if fit.origin_off.any():
        i = int(np.argmax(fit.origin_off))
        raise InputError(f"{label}: the object origin is not on the object (it projects outside "
                         f"the object in view_id {views.view_id[rows[i]]}); templates look at the "
                         f"origin, so pass --recenter to move it to the bounding-box centre")
    worst = int(np.argmax(fit.outside_fraction))
    if fit.outside_fraction[worst] > cfg["max_outside_fraction"]:
        raise InputError(f"{label}: the object falls outside the {width}x{height} image: "
                         f"{fit.outside_fraction[worst]:.0%} of its vertices project outside "
                         f"in view_id {views.view_id[rows[worst]]} (limit "
                         f"{cfg['max_outside_fraction']:.0%}); check --units, or use a larger "
                         f"box_side_mm / --distance-mm, or --recenter")
    clipped = fit.overflow_px > 0
    if clipped.any():
        return [f"{label}: reaches beyond the image border in {int(clipped.sum())} of "
                f"{len(rows)} templates (by up to {fit.overflow_px.max():.1f} px); those "
                f"templates are clipped, as in the reference protocol"]
    return []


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
    def __init__(self, writer: BankWriter, size: int):
        self.writer, self.size, self.rows = writer, size, []

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if len(self.rows) >= self.size:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.writer.append({k: np.stack([r[k] for r in self.rows]) for k in self.rows[0]})
            self.rows = []


def _open_writer(job: Job, config: dict, height: int, width: int, blender: str) -> BankWriter:
    try:
        return BankWriter(job.out, "templates", (height, width), config=config,
                          producer=PRODUCER, versions={"blender": blender},
                          mode="resume" if job.resume else "create", overwrite=job.overwrite)
    except BankError as err:
        raise InputError(str(err)) from err


def run_job(job: Job, cfg: dict) -> JobResult:
    """Render ``job`` with config ``cfg``; returns the summary. See module docstring."""
    from .render import Renderer

    start = time.perf_counter()
    views = job.viewpoints.views()
    K, width, height = image_camera(cfg, job.viewpoints.distance_mm)
    use_canvas = cfg["inplane"] == "rotate" and job.viewpoints.inplane_steps > 1
    canvas = inplane.canvas_for(K, width, height) if use_canvas else None
    renderer = Renderer(cfg, width, height)
    writer = _open_writer(job, bank_config(job, cfg, renderer.engine_info), height, width,
                          renderer.engine_info["blender"])
    had_rows = writer.num_rows > 0
    warnings: list[str] = []
    try:
        groups = shard_groups(len(job.sources), views, job.num_shards, job.shard_index)
        obj_ids = [s.obj_id for s in job.sources]
        done = existing_keys(writer.existing("obj_id", "level", "view_id", "inplane_deg"))
        todo, skipped = remaining(groups, obj_ids, views, done)
        total = sum(len(g.rows) for g in groups)
        rendered = _render_all(job, cfg, renderer, writer, views, todo, (K, width, height),
                               canvas, Progress(total, skipped, enabled=job.progress), warnings)
        interrupt.check()
        out = writer.close()
    except InputError:
        writer.abort()
        if not had_rows:
            writer.partial.unlink(missing_ok=True)
        raise
    except ValueError as err:  # resume plan mismatch
        writer.abort()
        raise InputError(f"{job.out}: {err}") from err
    except BaseException:
        writer.abort()  # OUT.partial stays for --resume
        raise
    finally:
        renderer.close()
    return JobResult(out, total, rendered, time.perf_counter() - start, os.path.getsize(out),
                     renderer.engine_info, warnings)


def _render_all(job, cfg, renderer, writer, views, todo, camera, canvas, progress,
                warnings) -> int:
    K, width, height = camera
    batch = _Batch(writer, int(cfg["batch_rows"]))
    rendered = 0
    for obj_index in sorted({g.obj_index for g in todo}):
        groups = [g for g in todo if g.obj_index == obj_index]
        loaded = renderer.set_object(job.sources[obj_index], job.recenter)
        writer.add_object(loaded.info)
        rows = np.concatenate([g.rows for g in groups])
        warnings += _check_object_fits(loaded, views, rows, K, width, height, cfg)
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
                        f"object is not visible in the image (outside the crop?)")
                batch.add(_row(out, views, row, loaded.info.obj_id, K))
            rendered += len(outs)
            progress.update(len(outs))
        batch.flush()
    progress.close()
    for message in warnings:
        print(f"warning: {message}", file=sys.stderr)
    return rendered
