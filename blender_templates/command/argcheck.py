"""Checks of the render command line that need no Blender (nothing silently wrong).

An option that does not apply used to be ignored without a word (``--full-frame --box-side-mm
150`` rendered the 640x480 frame; ``--mode queries --preset tless`` rendered query scenes that
have no presets). Such combinations are refused here with the flags named (exit 2). Also: the
refusal of an ``--out`` that is one of the inputs, and the early refusal of an ``--out`` that
a live writer holds (before Blender starts, instead of a misleading "will be replaced"
warning).
"""

from __future__ import annotations

from pathlib import Path

from template_bank.inputs import refuse_input_out
from template_bank.lock import LockedError, WriterLock

from ..errors import InputError
from ..queries.config import BACKGROUNDS

# Options whose parser default is None, so that "given" can be told from "left at default".
TEMPLATE_ONLY = ("preset", "level", "hemisphere", "inplane_steps", "distance_mm", "inplane")
DEFAULTS = {"preset": "lm"}  # size, inplane and engine: DEFAULT_CONFIG's, via make_config


def _flags(dests) -> str:
    return ", ".join("--" + d.replace("_", "-") for d in dests)


def _given(args, dests) -> list[str]:
    return [d for d in dests if getattr(args, d, None) is not None]


def refuse_inapplicable(args) -> None:
    """InputError naming every given option that the other options make meaningless."""
    if args.mode == "queries" and (given := _given(args, TEMPLATE_ONLY)):
        raise InputError(f"{_flags(given)} {'does' if len(given) == 1 else 'do'} not apply to "
                         f"--mode queries (query scenes draw their own viewpoints and in-plane "
                         f"angles; see --set-query); drop {'it' if len(given) == 1 else 'them'}")
    named = args.models.startswith(("builtin:", "training:"))
    if named and args.units != "auto":
        raise InputError(f"--units {args.units} does not apply to --models {args.models} "
                         f"(built-in and training objects know their size); drop it")


def refuse_inapplicable_config(args, cfg: dict) -> None:
    """The same for flags that the resolved config (flags, --config, --set) makes moot."""
    if cfg["full_frame"] and (given := _given(args, ("box_side_mm", "size"))):
        raise InputError(f"{_flags(given)} {'does' if len(given) == 1 else 'do'} not apply "
                         f"with --full-frame (they size the crop camera; a full frame takes --K "
                         f"and --frame-size)")
    if cfg["engine"] == "workbench" and (given := _given(args, ("samples", "denoise", "seed"))):
        raise InputError(f"{_flags(given)} {'applies' if len(given) == 1 else 'apply'} to "
                         f"--engine cycles, not workbench (see --set workbench_aa=...)")


def apply_defaults(args) -> None:
    """Fill the options left at None (see TEMPLATE_ONLY) with their documented defaults."""
    for dest, value in DEFAULTS.items():
        if getattr(args, dest) is None:
            setattr(args, dest, value)


def render_inputs(sources, args) -> list[tuple[str, object]]:
    """Every file render reads: the meshes, their models_info.json, --config, --backgrounds."""
    inputs: list[tuple[str, object]] = [("--config", args.config)]
    backgrounds = getattr(args, "backgrounds", None)
    if backgrounds and backgrounds not in BACKGROUNDS:  # else a folder of images
        inputs.append(("--backgrounds", backgrounds))
    for source in sources:
        if source.path is not None:
            inputs += [(source.label, source.path),
                       (f"models_info.json of obj {source.obj_id}",
                        source.path.parent / "models_info.json")]
    return inputs


def refuse_out_is_input(out: Path, sources, args) -> None:
    """``--overwrite --out models/obj_000001.ply`` (or ``--out`` the --config file) would
    replace the input with the bank."""
    refuse_input_out(out, render_inputs(sources, args), InputError)


def refuse_inputs_inside(folder: Path, sources, args) -> None:
    """A folder output (``--full-frame`` queries): no input may lie inside it, since
    ``--overwrite`` empties it."""
    root = Path(folder).resolve()
    for label, path in render_inputs(sources, args):
        if path is not None and Path(path).exists() and root in Path(path).resolve().parents:
            raise InputError(f"--out {folder} holds an input ({label}: {path}); write to "
                             f"another folder (nothing was changed)")


def refuse_live_writer(out: Path) -> None:
    """Refuse now, before Blender starts, when another writer holds ``--out`` (the writer takes
    the lock for real later; a stale lock is taken over here, with its message)."""
    try:
        WriterLock(out, "render: checking --out").acquire().release()
    except LockedError as err:
        raise InputError(f"--out {err}") from err
