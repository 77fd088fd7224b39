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
(``photo_pool``) of training scenes exclude those of the test scenes (``config.py``).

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

from template_bank import BankError, BankWriter

from .. import __version__
from ..errors import InputError
from ..jobs import JobOptions, JobResult
from ..objects.mesh_source import MeshSource
from ..objects.training import refuse_test_objects
from ..progress import Progress
from .backgrounds import Backgrounds
from .compose import make_scene
from .config import distractor_pool, photo_pool_of

PRODUCER = f"blender_templates {__version__} (queries)"
SCENES_PER_SEED = 100_000  # automatic scene ids: seed * this + global query index


@dataclass
class QueryJob(JobOptions):
    sources: list[MeshSource]
    out: Path
    num_queries: int


@dataclass
class QueryResult(JobResult):
    resampled: int = 0
    visib: list = field(default_factory=list)

    def line(self) -> str:
        return (f"{self.out}: {self.rows} queries ({self.rendered} rendered now, "
                f"{self.resampled} scenes re-sampled) in {self.seconds:.1f} s, "
                f"{self.rate:.2f} queries/s, {self.size_bytes / 2**20:.1f} MiB")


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


def _open_writer(job: QueryJob, cfg: dict, q: dict, engine: dict, bgs: Backgrounds
                 ) -> BankWriter:
    size = int(cfg["size_px"])
    try:
        return BankWriter(job.out, "queries", (size, size),
                          config=query_bank_config(job, cfg, q, engine, bgs.record()),
                          producer=PRODUCER, versions={"blender": engine["blender"]},
                          mode="resume" if job.resume else "create", overwrite=job.overwrite,
                          optional_fields=("depth", "inplane_deg"))
    except BankError as err:
        raise InputError(str(err)) from err


def _remaining(job: QueryJob, q: dict, writer: BankWriter, todo_all: list) -> list:
    """The planned scenes whose row (obj_id, scene_id) the bank lacks (``--resume``)."""
    done = writer.existing("obj_id", "scene_id")
    done_keys = set(zip(done["obj_id"].tolist(), done["scene_id"].tolist(), strict=True))
    obj_ids = [s.obj_id for s in job.sources]
    return [x for x in todo_all if (obj_ids[x[0]], q["scene_id_offset"] + x[2]) not in done_keys]


def _render_all(job: QueryJob, cfg: dict, q: dict, renderer, writer: BankWriter, bgs, todo,
                result: QueryResult, progress: Progress) -> None:
    """Render the scenes ``todo``, object after object, appending rows in batches."""
    from .scene import QueryScene

    size = int(cfg["size_px"])
    qs = QueryScene(renderer, distractor_pool(q), q["lights"][1],
                    job.sources if q["distractor_meshes"] else None)
    for obj_index in sorted({x[0] for x in todo}):
        source = job.sources[obj_index]
        loaded = renderer.set_object(source, job.recenter)
        qs.prepare_target()
        writer.add_object(loaded.info)
        batch = []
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
    progress.close()


def _write(job: QueryJob, cfg: dict, q: dict, renderer, writer: BankWriter, bgs,
           todo_all: list) -> QueryResult:
    """Render the scenes the bank lacks and close it. An input refusal met here (a scene
    that cannot be made) removes OUT.partial when it holds no committed row and keeps it for
    --resume when it does."""
    result = QueryResult(job.out, len(todo_all), 0, 0.0, 0, renderer.engine_info)
    try:
        todo = _remaining(job, q, writer, todo_all)
        progress = Progress(len(todo_all), len(todo_all) - len(todo), enabled=job.progress)
        _render_all(job, cfg, q, renderer, writer, bgs, todo, result, progress)
        result.out = writer.close()
    except InputError:
        writer.abort(discard_empty=True)  # removed only when it holds no committed row
        raise
    except BaseException:
        writer.abort()  # OUT.partial stays for --resume
        raise
    return result


def run_query_job(job: QueryJob, cfg: dict, q: dict) -> QueryResult:
    """Render the query set of ``job``; returns the summary (see module docstring)."""
    from ..scene.render import Renderer

    q = resolve_query_config(job, q)
    start = time.perf_counter()
    size = int(cfg["size_px"])
    todo_all = plan(len(job.sources), job.num_queries, job.num_shards, job.shard_index)
    bgs = Backgrounds(q)
    renderer = Renderer(cfg, size, size)
    try:
        writer = _open_writer(job, cfg, q, renderer.engine_info, bgs)
        result = _write(job, cfg, q, renderer, writer, bgs, todo_all)
    finally:
        renderer.close()
    result.seconds = time.perf_counter() - start
    result.size_bytes = os.path.getsize(result.out)
    if result.resampled:
        print(f"note: {result.resampled} scenes were re-sampled (target too small or too "
              f"occluded)", file=sys.stderr)
    return result
