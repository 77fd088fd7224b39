"""Input checks of ``matcher.eval`` run before any compute, each naming file, dataset and row.

The bank validator (``python -m template_bank validate``) checks the same geometry and much more,
but reads every image; these checks read only the pose columns, so they cost milliseconds even on
T-LESS banks and can run on every evaluation. They catch what would otherwise surface as a lower
Acc15 or a "mean pose error nan" after the whole run: NaN / inf poses, cameras or viewing
directions, rotations that are not rotations, viewing directions that are not unit vectors.
"""

from __future__ import annotations

import numpy as np

from template_bank.validate import ROT_ATOL, VIEW_DIR_ATOL


class InputError(ValueError):
    """A bad input file or argument (exit 2)."""


def _first_bad(path, kind: str, name: str, bad: np.ndarray, what: str) -> None:
    if bad.any():
        raise InputError(f"{path}: /{kind}/{name}[{int(np.flatnonzero(bad)[0])}] {what} "
                         f"({int(bad.sum())} bad row(s))")


def check_geometry(bank) -> None:
    """Finite R_m2c / t_m2c / K / view_dir, R_m2c a rotation, view_dir of unit norm."""
    cols = {name: np.asarray(bank.read(name), np.float64)
            for name in ("R_m2c", "t_m2c", "K", "view_dir")}
    for name, a in cols.items():
        _first_bad(bank.path, bank.kind, name, ~np.isfinite(a.reshape(len(a), -1)).all(1),
                   "contains NaN or inf")
    R = cols["R_m2c"]
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R) if len(R) else np.ones(0)
    _first_bad(bank.path, bank.kind, "R_m2c", (ortho > ROT_ATOL) | (np.abs(det - 1) > ROT_ATOL),
               "is not a rotation (R R^T != I or det != 1)")
    norm = np.linalg.norm(cols["view_dir"], axis=1)
    _first_bad(bank.path, bank.kind, "view_dir", np.abs(norm - 1) > VIEW_DIR_ATOL,
               "is not a unit vector")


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
