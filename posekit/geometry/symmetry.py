"""Object symmetries in BOP's ``models_info.json`` form: the one check of their values, for every
reader (render, prepare, validate, banks). numpy only."""

from __future__ import annotations

import numpy as np

SYMMETRY_KEYS = ("symmetries_continuous", "symmetries_discrete")
ROTATION_TOL = 1e-2  # BOP stores its discrete symmetries with a few digits (as the poses)


def _vector3(value) -> np.ndarray | None:
    try:
        v = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return None
    return v if v.shape == (3,) and np.isfinite(v).all() else None


def _continuous_problem(i: int, entry) -> str | None:
    """A zero axis is no rotation axis: the pose error then came out NaN for every query."""
    if not isinstance(entry, dict) or "axis" not in entry:
        return f"symmetries_continuous[{i}]: expected {{'axis': [x, y, z], 'offset': [...]}}"
    axis = _vector3(entry["axis"])
    if axis is None or not np.linalg.norm(axis) > 1e-6:
        return (f"symmetries_continuous[{i}]: axis {entry['axis']} is not a finite, non-zero "
                f"3-vector")
    if "offset" in entry and _vector3(entry["offset"]) is None:
        return f"symmetries_continuous[{i}]: offset {entry['offset']} is not a finite 3-vector"
    return None


def _discrete_problem(i: int, flat) -> str | None:
    try:
        T = np.asarray(flat, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        return f"symmetries_discrete[{i}]: expected 16 numbers (a row-major 4x4 transform)"
    R = T[:3, :3]
    if not np.isfinite(T).all() or np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL or \
            np.linalg.det(R) < 0:
        return f"symmetries_discrete[{i}]: the 3x3 part is not a rotation"
    return None


def symmetry_problem(symmetry) -> str | None:
    """What is wrong with a BOP-form symmetry (``models_info`` entry or ``/objects/symmetry``),
    None when it is usable. One check for every reader: render, prepare, validate, banks."""
    if not isinstance(symmetry, dict):
        return f"symmetry must be a JSON object, got {type(symmetry).__name__}"
    for key, check in (("symmetries_continuous", _continuous_problem),
                       ("symmetries_discrete", _discrete_problem)):
        entries = symmetry.get(key) or []
        if not isinstance(entries, list):
            return f"{key} must be a list"
        for i, entry in enumerate(entries):
            if problem := check(i, entry):
                return problem
    return None
