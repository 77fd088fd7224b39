"""The argument parser of ``scripts/render.py`` (``blender_templates.cli``): every flag, its
help and the examples of ``--help``."""

from __future__ import annotations

import argparse
from pathlib import Path

from posekit.config_merge import parse_pair
from posekit.geometry.sphere import HEMISPHERES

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
    """``--set`` / ``--set-query KEY=VALUE``: a JSON value, else a bare string (engine=workbench);
    split here so that a pair without ``=`` is a usage error (exit 2) naming the pair."""
    return parse_pair(text, argparse.ArgumentTypeError)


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
    g = p.add_argument_group("query scenes (--mode queries; blender_templates/queries/)")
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
                   help="override a key of blender_templates.queries.config.QUERY_DEFAULTS")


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
