"""Numbers given on a command line: comma-separated lists and intrinsics, checked.

Every problem raises the caller's error class (``error``) naming the argument.
"""

from __future__ import annotations

import math

import numpy as np


def numbers(text: str, n: int, what: str, error: type[Exception] = ValueError) -> list[float]:
    """``n`` finite comma-separated numbers (spaces ignored)."""
    try:
        values = [float(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise error(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise error(f"{what}: expected {n} finite comma-separated numbers, got {text!r}")
    return values


def parse_K(text: str, error: type[Exception] = ValueError) -> np.ndarray:
    """``--K fx,fy,cx,cy`` (px) -> (3, 3) float64 intrinsics."""
    fx, fy, cx, cy = numbers(text, 4, "--K fx,fy,cx,cy", error)
    if fx <= 0 or fy <= 0:
        raise error(f"--K: focal lengths must be > 0, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
