"""Parsed arguments -> what a job needs: the render and query configs (``--config``, the
flags, ``--set`` / ``--set-query``), the viewpoint set, a checked ``--out``."""

from __future__ import annotations

import sys
from pathlib import Path

from posekit.config_merge import layer_config, read_config_file
from template_bank.inputs import unwritable
from template_bank.partial import partial_path

from ..errors import InputError
from . import argcheck


def render_flags(args) -> dict:
    """The render config keys that flags gave (between ``--config`` and ``--set``)."""
    over = {}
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
    return over


def viewpoints(args):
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


def _query_flags(args) -> dict:
    over = {}
    for key, value in (("crop", args.crop), ("backgrounds", args.backgrounds),
                       ("min_visib", args.min_visib), ("seed", args.scene_seed)):
        if value is not None:
            over[key] = value
    if args.no_augment:
        over["augment"] = False
    if args.test_set:
        over["purpose"] = "test"
    return over


def configs(args) -> tuple[dict, dict | None]:
    """(render config, query config or None): defaults <- --config <- the flags <- --set
    (--set-query), layered by ``posekit.config_merge.layer_config``."""
    from ..config import DEFAULT_CONFIG, make_config

    from_file = read_config_file(args.config, InputError, "render settings "
                                 "(blender_templates/config.py)") if args.config else {}
    file_queries = from_file.pop("queries", None)
    if file_queries is not None and (args.mode != "queries" or not isinstance(file_queries,
                                                                            dict)):
        raise InputError(f"--config {args.config}: 'queries' is an object of query-scene "
                         f"settings and applies to --mode queries only")
    source = f"--config {args.config}" if args.config else None
    cfg = layer_config(DEFAULT_CONFIG, from_file, args.set, flags=render_flags(args),
                       error=InputError, file_source=source, pairs_source="--set")
    try:
        cfg = make_config(cfg)  # its value checks (choices, ranges)
    except ValueError as err:
        raise InputError(f"{source + ' / ' if source else ''}{err}") from err
    argcheck.refuse_inapplicable_config(args, cfg)
    if args.mode == "queries":
        from ..queries.config import QUERY_DEFAULTS, make_query_config

        return cfg, make_query_config(layer_config(
            QUERY_DEFAULTS, file_queries, args.set_query, flags=_query_flags(args),
            what="query config", error=InputError, file_source=source,
            pairs_source="--set-query"))
    if _query_flags(args) or args.set_query or args.num_queries != 10:
        raise InputError("--num-queries, --crop, --backgrounds, --min-visib, --scene-seed, "
                         "--no-augment, --test-set and --set-query go with --mode queries")
    return cfg, None


def check_out(args) -> Path:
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
    if partial_path(out).exists() and not args.resume:
        print(f"warning: {out}.partial (an interrupted render) exists and will be replaced; "
              f"pass --resume to continue it instead", file=sys.stderr)
    return out
