"""Command line of the renderer: ``python scripts/render.py ARGS`` or
``blender --background --python scripts/render.py -- ARGS``.

Exit codes: 0 success; 1 runtime failure (Blender error; ``OUT.partial`` is kept for
``--resume``); 2 bad arguments or bad input, including options that do not apply and an ``--out``
that another writer holds (nothing is left behind; every object is checked before the bank is
opened, but a refusal met while rendering, e.g. an empty template, after rows were committed
keeps ``OUT.partial`` for ``--resume`` and the message says so); 130 interrupted (Ctrl-C /
SIGINT; 143 for SIGTERM): ``OUT.partial`` is kept for ``--resume`` when it has committed rows,
else removed.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

from posekit.geometry.sphere import HEMISPHERES
from template_bank.exceptions import DiskFullError
from template_bank.inputs import unwritable

from . import interrupt
from .command import argcheck
from .errors import EXIT_OK, EXIT_RUNTIME, InputError, TemplateRenderError

PRESET_CHOICES = ("lm", "lm-train", "tless", "tless-dense", "custom")
EPILOG = """\
examples:
  python scripts/render.py --models builtin:suzanne --preset lm --size 64 --out out/demo_bank.h5
  python scripts/render.py --models ../shared/data/bop_mini/lm/models --obj-ids 5,6 \\
      --preset lm --size 224 --out out/lm_bank.h5
  blender --background --python scripts/render.py -- --models builtin:torus --out torus.h5
  python scripts/render.py ... --num-shards 4 --shard-index 0 --out shard0.h5  (then
      python -m template_bank merge bank.h5 shard0.h5 shard1.h5 ...)
  python -m blender_templates.launch --jobs 2 -- --models ... --out bank.h5
  python scripts/render.py --mode queries --models training:all --num-queries 50 \\
      --size 224 --out out/train_queries.h5     (randomized occluded query scenes)
  python scripts/render.py --models training:all --preset lm --out out/train_bank.h5

presets (icosphere level / hemisphere / in-plane steps; 400 mm):
  lm 3/upper/1 (301)  lm-train 4/upper/1 (1241)  tless 3/upper+mirror/36 (602x36)
  tless-dense 4/full/36 (2562x36)   custom: --level --hemisphere --inplane-steps --distance-mm

exit codes: 0 ok, 1 runtime failure (OUT.partial kept: rerun with --resume), 2 bad arguments
or bad input (nothing written; met while rendering after rows were committed: OUT.partial
kept), 130 interrupted (OUT.partial kept if it has rows, else removed)
"""


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("empty list")
    return values


def _float_list(n: int):
    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.replace("x", ",").split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {text!r}") from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {text!r}")
        return values
    return parse


def _key_value(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        return key.strip(), value  # a bare string, e.g. engine=workbench


def _add_objects_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("objects")
    g.add_argument("--models", required=True, metavar="PATH",
                   help="BOP models folder (obj_XXXXXX.ply + models_info.json), one mesh file "
                        "(.ply .obj .stl .glb .gltf), or builtin:suzanne / builtin:torus")
    g.add_argument("--obj-ids", type=_int_list, metavar="5,6",
                   help="objects to render (default: all in the folder; the id of a single file "
                        "or built-in, default from obj_XXXXXX or 1)")
    g.add_argument("--units", choices=("auto", "mm", "cm", "m"), default="auto",
                   help="unit of the mesh files; auto infers it from the size, checked against "
                        "models_info.json's diameter when present (default: auto)")
    g.add_argument("--recenter", action="store_true",
                   help="move the bounding-box centre of each mesh to the origin (changes the "
                        "object frame; BOP models are already centred, so off by default)")


def _add_viewpoints_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("viewpoints")
    g.add_argument("--preset", choices=PRESET_CHOICES,
                   help="viewpoint set (default: lm = 301 upper-hemisphere views)")
    g.add_argument("--level", type=int, help="custom: icosphere subdivision level (3 = 642 "
                                             "vertices, 4 = 2562)")
    g.add_argument("--hemisphere", choices=HEMISPHERES,
                   help="custom: which views of the sphere")
    g.add_argument("--inplane-steps", type=int, help="custom: in-plane rotations per view "
                                                     "(k * 360 / steps deg)")
    g.add_argument("--distance-mm", type=float, help="custom: camera distance (default 400)")


def _add_images_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("images")
    g.add_argument("--size", type=int, help="template side in px (default 224; 64 "
                                                         "for the Base network)")
    g.add_argument("--box-side-mm", type=float,
                   help="side of the virtual square around the object that spans the crop "
                        "(default 200); a larger object is rendered clipped, as its query "
                        "crops are")
    g.add_argument("--full-frame", action="store_true",
                   help="render whole camera images (default 640x480 LINEMOD K) instead of "
                        "crops; with --mode queries, --out is a BOP dataset folder "
                        "(blender_templates/queries/frames.py) for matcher.prepare --dataset bop")
    g.add_argument("--K", type=_float_list(4), metavar="FX,FY,CX,CY",
                   help="intrinsics (px) of --full-frame renders")
    g.add_argument("--frame-size", type=_float_list(2), metavar="WxH",
                   help="image size of --full-frame renders (default 640x480)")
    g.add_argument("--inplane", choices=("rotate", "render"),
                   help="in-plane variants: rotate one render exactly (default) or render each")


def _add_engine_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("engine")
    g.add_argument("--engine", choices=("cycles", "workbench"),
                   help="Cycles path tracing (default) or Workbench (fast preview, needs EGL)")
    g.add_argument("--samples", type=int, help="Cycles samples per pixel (default: automatic, "
                                               "see config.py)")
    g.add_argument("--denoise", choices=("auto", "on", "off"),
                   help="OpenImageDenoise (default auto: when available, for >= 128 px)")
    g.add_argument("--threads", type=int, help="CPU threads (default: all)")
    g.add_argument("--seed", type=int, help="Cycles sampling seed (default 0)")
    g.add_argument("--config", type=Path, metavar="FILE.json",
                   help="JSON object of config keys (as --set; a 'queries' object holds "
                        "--set-query keys); flags and --set override it")
    g.add_argument("--set", type=_key_value, action="append", default=[], metavar="KEY=VALUE",
                   help="override any key of blender_templates.config.DEFAULT_CONFIG (JSON "
                        "value), e.g. --set world_grey=0.1; repeatable")


def _add_queries_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("query scenes (--mode queries; blender_templates/queries.py)")
    g.add_argument("--mode", choices=("templates", "queries"), default="templates",
                   help="templates (default): a template bank; queries: randomized occluded "
                        "query scenes with ground truth (a query set)")
    g.add_argument("--num-queries", type=int, default=10,
                   help="queries (scenes) per object (default 10)")
    g.add_argument("--crop", choices=("virtual", "bbox"),
                   help="query crop: virtual (LINEMOD virtual box, default) or bbox (T-LESS "
                        "bounding box of the full mask)")
    g.add_argument("--backgrounds", metavar="auto|photos|hdri|mixed|none|DIR",
                   help="auto (default: photos shipped in pip packages, else Blender's HDRIs), "
                        "photos, hdri, mixed, none (black), or a folder of images")
    g.add_argument("--min-visib", type=float, help="re-sample scenes whose target is less "
                                                   "visible (default 0.3)")
    g.add_argument("--scene-seed", type=int, help="seed of the scene randomization (default 0)")
    g.add_argument("--no-augment", action="store_true", help="no Pillow augmentations")
    g.add_argument("--test-set", action="store_true",
                   help="a synthetic test set: test objects (LM / O-LM / T-LESS models) allowed, "
                        "the file is marked purpose=test and matcher.train refuses it")
    g.add_argument("--set-query", type=_key_value, action="append", default=[],
                   metavar="KEY=VALUE",
                   help="override a key of blender_templates.queries.QUERY_DEFAULTS")


def _add_output_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output and jobs")
    g.add_argument("--out", required=True, type=Path, help="output bank (.h5), written "
                                                           "atomically via OUT.partial")
    g.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    g.add_argument("--resume", action="store_true",
                   help="continue an interrupted render (OUT.partial) with the same arguments")
    g.add_argument("--num-shards", type=int, default=1, help="split the templates into K "
                                                             "contiguous shards (default 1)")
    g.add_argument("--shard-index", type=int, default=0, help="which shard to render (0-based)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="scripts/render.py", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Render a template bank (HDF5, template_bank format) of one or more objects "
                    "with Blender.", epilog=EPILOG)
    _add_objects_args(p)
    _add_viewpoints_args(p)
    _add_images_args(p)
    _add_engine_args(p)
    _add_queries_args(p)
    _add_output_args(p)
    return p


def _overrides(args, from_file: dict) -> dict:
    over = dict(from_file)
    for key, value in (("size_px", args.size), ("engine", args.engine),
                       ("inplane", args.inplane), ("samples", args.samples),
                       ("denoise", args.denoise), ("threads", args.threads), ("seed", args.seed),
                       ("box_side_mm", args.box_side_mm)):
        if value is not None:
            over[key] = value
    if args.full_frame:
        over["full_frame"] = True
        if args.K is not None:
            fx, fy, cx, cy = args.K
            over["full_frame_K"] = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
        if args.frame_size is not None:
            over["full_frame_size"] = [int(v) for v in args.frame_size]
    elif args.K is not None or args.frame_size is not None:
        raise InputError("--K and --frame-size go with --full-frame")
    over.update(dict(args.set))
    return over


def _viewpoints(args):
    from posekit.geometry.sphere import ViewpointSpec, get_preset

    custom = {"level": args.level, "hemisphere": args.hemisphere,
              "inplane_steps": args.inplane_steps, "distance_mm": args.distance_mm}
    given = [k for k, v in custom.items() if v is not None]
    if args.preset != "custom":
        if given:
            raise InputError(f"--{given[0].replace('_', '-')} goes with --preset custom, not "
                             f"--preset {args.preset}")
        return get_preset(args.preset)
    if args.level is None or args.hemisphere is None:
        raise InputError("--preset custom needs --level and --hemisphere (and optionally "
                         "--inplane-steps, --distance-mm)")
    try:
        return ViewpointSpec(args.level, args.hemisphere, args.inplane_steps or 1,
                             args.distance_mm if args.distance_mm is not None else 400.0)
    except ValueError as err:
        raise InputError(f"--preset custom: {err}") from err


def _query_overrides(args, from_file: dict | None = None) -> dict:
    over = dict(from_file or {})
    for key, value in (("crop", args.crop), ("backgrounds", args.backgrounds),
                       ("min_visib", args.min_visib), ("seed", args.scene_seed)):
        if value is not None:
            over[key] = value
    if args.no_augment:
        over["augment"] = False
    if args.test_set:
        over["purpose"] = "test"
    over.update(dict(args.set_query))
    return over


def _configs(args) -> tuple[dict, dict | None]:
    """(render config, query config or None) from --config, the flags and --set."""
    from .config import make_config

    from_file = argcheck.load_config_file(args.config) if args.config else {}
    file_queries = from_file.pop("queries", None)
    if file_queries is not None and (args.mode != "queries" or not isinstance(file_queries,
                                                                            dict)):
        raise InputError(f"--config {args.config}: 'queries' is an object of query-scene "
                         f"settings and applies to --mode queries only")
    try:
        cfg = make_config(_overrides(args, from_file))
    except ValueError as err:
        where = f"--config {args.config} / " if args.config else ""
        raise InputError(f"{where}{err}") from err
    argcheck.refuse_inapplicable_config(args, cfg)
    if args.mode == "queries":
        from .queries.job import make_query_config

        return cfg, make_query_config(_query_overrides(args, file_queries))
    if _query_overrides(args) or args.num_queries != 10:
        raise InputError("--num-queries, --crop, --backgrounds, --min-visib, --scene-seed, "
                         "--no-augment, --test-set and --set-query go with --mode queries")
    return cfg, None


def _check_out(args) -> Path:
    out = args.out
    if args.resume and args.overwrite:
        raise InputError("--resume and --overwrite contradict each other")
    if out.exists() and out.is_dir():
        raise InputError(f"--out {out} is a folder; give a file name such as {out}/bank.h5")
    if out.exists() and not (args.overwrite or args.resume):
        raise InputError(f"--out {out} exists; pass --overwrite to replace it (or --resume)")
    if not out.parent.is_dir():
        try:  # a fresh checkout has no out/ folder: create it, as mkdir -p would
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"--out {out}: cannot create the output folder {out.parent} "
                             f"({err.strerror or err})") from err
    if (folder := unwritable(out)) is not None:  # was a traceback from the lock file
        raise InputError(f"--out {out}: the folder {folder} is not writable")
    argcheck.refuse_live_writer(out)  # before the warning below, which would be wrong then
    if Path(f"{out}.partial").exists() and not args.resume:
        print(f"warning: {out}.partial (an interrupted render) exists and will be replaced; "
              f"pass --resume to continue it instead", file=sys.stderr)
    return out


def make_job(args):
    """(Job, config) from parsed arguments; raises InputError for bad values (QueryJob and
    (config, query config) with --mode queries)."""
    from .objects.sources import discover
    from .templates.job import Job

    argcheck.refuse_inapplicable(args)
    argcheck.apply_defaults(args)
    cfg, qcfg = _configs(args)
    viewpoints = _viewpoints(args) if args.mode == "templates" else None
    frames = args.mode == "queries" and cfg["full_frame"]
    out = args.out if frames else _check_out(args)  # a BOP folder: qframes.check_frames_out
    sources = discover(args.models, args.obj_ids, args.units)
    if frames:
        argcheck.refuse_inputs_inside(out, sources, args)
    else:
        argcheck.refuse_out_is_input(out, sources, args)
    named = args.models.startswith(("builtin:", "training:"))
    models = args.models if named else str(Path(args.models).resolve())
    if args.mode == "queries":
        from .objects.training import refuse_test_objects
        from .queries.job import QueryJob, plan

        if qcfg["purpose"] == "training":
            refuse_test_objects(sources, "query scenes (training data); a synthetic test set "
                                         "takes --test-set")
        plan(len(sources), args.num_queries, args.num_shards, args.shard_index)
        return QueryJob(sources, out, args.num_queries, models, args.recenter, args.num_shards,
                        args.shard_index, args.resume, args.overwrite, not args.quiet), \
            (cfg, qcfg)
    try:
        from .templates.plan import shard_groups

        shard_groups(1, viewpoints.views(), args.num_shards, args.shard_index)
    except ValueError as err:
        raise InputError(str(err)) from err
    return Job(sources, viewpoints, out, args.preset, models, args.recenter, args.num_shards,
               args.shard_index, args.resume, args.overwrite, not args.quiet), cfg


def _interrupted(out: Path) -> int:
    print(f"interrupted: {interrupt.after_interrupt(out)}", file=sys.stderr)
    return interrupt.exit_code()  # 130 (Ctrl-C), 143 (SIGTERM)


def _failed(out: Path, err: Exception) -> int:
    """Exit code and message of a failed job (bad input: 2, anything else: 1)."""
    if interrupt.requested():  # e.g. Blender turned the Ctrl-C into an operator error
        return _interrupted(out)
    if isinstance(err, TemplateRenderError):
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    if isinstance(err, DiskFullError):  # one line; the partial is kept only if resumable
        print(f"error: {err} ({interrupt.after_interrupt(out)})", file=sys.stderr)
        return EXIT_RUNTIME
    traceback.print_exc()
    kept = Path(f"{out}.partial").exists()  # said only when true
    print(f"error: {type(err).__name__}: {err}" + (f"\n({out}.partial kept; rerun with --resume "
          f"to continue)" if kept else ""), file=sys.stderr)
    return EXIT_RUNTIME


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (without the program name), render, print the summary; exit code."""
    args = build_parser().parse_args(argv)
    with interrupt.handling():
        return _run(args)


def _run(args) -> int:
    try:
        job, cfg = make_job(args)
        if args.mode == "queries" and cfg[0]["full_frame"]:
            from .queries.frames import run_frame_job

            result = run_frame_job(job, *cfg)
        elif args.mode == "queries":
            from .queries.job import run_query_job

            result = run_query_job(job, *cfg)
        else:
            from .templates.job import run_job

            result = run_job(job, cfg)
    except KeyboardInterrupt:
        return _interrupted(args.out)
    except Exception as err:  # noqa: BLE001 - report and keep OUT.partial
        return _failed(args.out, err)
    engine = result.engine
    detail = (f"{engine.get('samples')} spp, denoiser {engine.get('denoiser')}"
              if engine.get("engine") == "cycles" else engine.get("engine"))
    print(f"done ({engine.get('engine')}, Blender {engine.get('blender')}, {detail}): "
          f"{result.line()}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
