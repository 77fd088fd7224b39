"""Input checks of ``matcher.eval`` run before any compute, each naming file, dataset and row.

The pose checks are the bank validator's own (``template_bank.validate.pose_problems``; the
validator also reads every image): run on the pose columns only, they cost milliseconds even on
T-LESS banks and run on every evaluation. They catch what would otherwise surface as a lower
Acc15 or a "mean pose error nan" after the whole run: NaN / inf poses, cameras or viewing
directions, rotations that are not rotations, objects behind the camera, viewing directions that
the pose does not give.
"""

from __future__ import annotations

import numpy as np

from matcher.search.scoring import Scoring, check_delta
from template_bank.validate import POSE_COLUMNS, pose_problems


class InputError(ValueError):
    """A bad input file or argument (exit 2)."""


def check_geometry(bank) -> None:
    """The validator's pose checks (``template_bank.validate.pose_problems``: finite poses,
    rotations, z > 0, pinhole K, view_dir given by the pose), on the pose columns only."""
    cols = {name: np.asarray(bank.read(name), np.float64) for name in POSE_COLUMNS}
    diameter = {o.obj_id: o.diameter_mm for o in bank.objects}
    diameters = np.array([diameter.get(int(i), np.nan) for i in bank.read("obj_id")])
    rows = np.arange(len(bank))
    for problem in pose_problems(cols, rows, diameters, bank.kind, bank.image_size):
        raise InputError(f"{bank.path}: /{bank.kind}/{problem}")


def parse_scoring(delta: float | None, deltas: str, ablations: bool
                  ) -> tuple[Scoring | None, list[float]]:
    """``--delta`` as a Scoring (None when not given: the checkpoint's applies) and the
    ``--deltas`` sweep of ``--ablations``, each value checked and named when refused."""
    try:
        sweep = [float(x) for x in deltas.split(",") if x.strip()]
    except ValueError as err:
        raise InputError(f"--deltas {deltas!r}: {err}") from None
    try:
        # checked apart from Scoring's own check, to name the argument
        given = None if delta is None else Scoring(check_delta(delta, "--delta"))
        for d in sweep if ablations else []:
            check_delta(d, "--deltas value")
    except ValueError as err:
        raise InputError(str(err)) from None
    return given, sweep


def parse_objects(text: str | None) -> list[int] | None:
    """``--objects 1,2,5``; anything but integers is refused, naming the token."""
    if not text:
        return None
    out = []
    for token in text.split(","):
        try:
            out.append(int(token))
        except ValueError:
            raise InputError(f"--objects: {token.strip()!r} is not an object id") from None
    return out


def bank_objects(banks) -> set[int]:
    return {int(o) for b in banks for o in np.unique(b.read("obj_id"))}


def check_objects(objects, have: set[int], bank_paths) -> None:
    """Every id of ``--objects`` must have templates in the banks."""
    missing = sorted(set(objects or ()) - have)
    if missing:
        raise InputError(f"--objects: {missing} not in the template banks "
                         f"{[str(p) for p in bank_paths]} (their objects: {sorted(have)})")


def check_query_set(qbank, have: set[int], objects) -> None:
    """A query set must be one and share an object with the banks (and ``--objects``)."""
    if qbank.kind != "queries":
        raise InputError(f"{qbank.path}: holds {qbank.kind}; --queries needs a query set")
    q_obj = {int(o) for o in np.unique(qbank.read("obj_id"))}
    want = have if objects is None else have & set(objects)
    if not q_obj & want:
        raise InputError(f"{qbank.path}: no object in common with the template banks (queries: "
                         f"{sorted(q_obj)}, templates: {sorted(have)}"
                         + (f", requested {sorted(objects)}" if objects else "") + ")")


def open_banks(paths, what: str) -> list:
    """Open and geometry-check every bank of an option (``--bank`` / ``--queries``)."""
    from template_bank import Bank, BankError

    banks = []
    for p in paths:
        try:
            bank = Bank(p)
        except (OSError, BankError) as err:
            raise InputError(f"{what} {p}: cannot read it: {err}") from err
        check_geometry(bank)
        banks.append(bank)
    return banks


def check_meshes(models_dir, objects) -> None:
    """--vsd: the mesh of every evaluated object, before the search runs."""
    from pathlib import Path

    from matcher.data.bop import model_path

    if not Path(models_dir).is_dir():
        raise InputError(f"--models {models_dir}: not a folder")
    for obj in sorted(objects):
        if not model_path(models_dir, obj).is_file():
            raise InputError(f"--models {models_dir}: no mesh {model_path(models_dir, obj)} "
                             f"for object {obj}")
