"""BOP results files: ``results.csv`` (write and read, paired) and ``poses.json``.

BOP's results format (bop_toolkit ``docs/bop_challenge_*`` / ``inout.save_bop_results``): a
header line ``scene_id,im_id,obj_id,score,R,t,time`` and one line per estimate; ``R`` the 9
numbers of ``R_m2c`` row-major and ``t`` the 3 numbers of ``t_m2c`` in mm, each space-separated;
``time`` the seconds spent on the whole image (the same on every line of an image; -1 unknown).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class ResultRow:
    """One line of a BOP results file."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R_m2c: np.ndarray  # (3, 3)
    t_m2c: np.ndarray  # (3,) mm
    time_s: float = -1.0


def _nums(a) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.asarray(a, np.float64).ravel())


def save_results_csv(path, rows: list[ResultRow]) -> None:
    lines = [HEADER] + [f"{r.scene_id},{r.im_id},{r.obj_id},{r.score:.6f},{_nums(r.R_m2c)},"
                        f"{_nums(r.t_m2c)},{r.time_s:.6f}" for r in rows]
    Path(path).write_text("\n".join(lines) + "\n")


def load_results_csv(path) -> list[ResultRow]:
    """Read a BOP results file; ``ValueError`` naming the file and line on a malformed one."""
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip() != HEADER:
        raise ValueError(f"{path}: the first line must be {HEADER!r}")
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            if len(parts) != 7:
                raise ValueError(f"{len(parts)} fields, expected 7")
            R = np.array(parts[4].split(), np.float64)
            t = np.array(parts[5].split(), np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"R has {R.size} numbers (9), t {t.size} (3)")
            rows.append(ResultRow(int(parts[0]), int(parts[1]), int(parts[2]), float(parts[3]),
                                  R.reshape(3, 3), t, float(parts[6])))
        except ValueError as err:
            raise ValueError(f"{path}: line {n}: {err}") from None
    return rows


def save_poses_json(path, records: list[dict]) -> None:
    """The estimates with their detections and templates (``matcher.predict`` docstring)."""
    def plain(v):
        return v.tolist() if isinstance(v, np.ndarray) else v

    out = [{k: plain(v) for k, v in r.items()} for r in records]
    Path(path).write_text(json.dumps(out, indent=1) + "\n")
