"""BOP file writers in numpy, paired with the readers of :mod:`posekit.bop.io` and
``matcher.data.bop``: ``models_info.json``, PLY models, and a scene folder's
``scene_camera.json`` / ``scene_gt.json`` / ``scene_gt_info.json`` with its images.

Format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md): a
scene folder ``SPLIT/SCENE_ID:06d/`` holds ``rgb/IM_ID:06d.png``, ``depth/IM_ID:06d.png``
(uint16, depth in mm = value * ``depth_scale``), ``mask/IM_ID:06d_INST:06d.png`` and
``mask_visib/...`` (0 / 255), and three JSON files keyed by image id. Rotations are row-major
3x3 ``cam_R_m2c``, translations ``cam_t_m2c`` in mm, ``cam_K`` row-major 3x3 in px.

Every file is written to a temporary name and renamed, so an interrupted writer leaves either
the old file or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def _atomic_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_json(path: Path, value) -> None:
    """``value`` as JSON (dict keys in order, one entry per line at the top level)."""
    if isinstance(value, dict):
        body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in value.items())
        text = "{\n" + body + "\n}\n" if value else "{}\n"
    else:
        text = json.dumps(value) + "\n"
    _atomic_bytes(path, text.encode())


def png_bytes(image: np.ndarray) -> bytes:
    """A PNG of uint8 (H, W) grey / (H, W, 3) RGB or uint16 (H, W) grey (big-endian samples,
    as PNG stores them), filter 0, zlib level 6; numpy and the standard library only."""
    import struct
    import zlib

    a = np.asarray(image)
    if a.dtype == np.uint16 and a.ndim == 2:
        depth, colour, rows = 16, 0, a.astype(">u2")
    elif a.dtype == np.uint8 and a.ndim in (2, 3) and (a.ndim == 2 or a.shape[2] == 3):
        depth, colour, rows = 8, (0 if a.ndim == 2 else 2), a
    else:
        raise ValueError(f"png: expected uint8 (H, W) / (H, W, 3) or uint16 (H, W), got "
                         f"{a.dtype} {a.shape}")
    h, w = a.shape[:2]
    raw = np.ascontiguousarray(rows).reshape(h, -1).view(np.uint8)
    data = np.concatenate([np.zeros((h, 1), np.uint8), raw], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(
            ">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) +
            chunk(b"IDAT", zlib.compress(data, 6)) + chunk(b"IEND", b""))


def write_png(path: Path, image: np.ndarray) -> None:
    """:func:`png_bytes` of ``image``, written atomically."""
    _atomic_bytes(path, png_bytes(image))


def write_ply(path: Path, vertices_mm: np.ndarray, faces: np.ndarray | None = None) -> None:
    """A binary little-endian PLY: float32 ``x y z`` (mm) and optional triangles (F, 3)."""
    v = np.ascontiguousarray(vertices_mm, dtype="<f4").reshape(-1, 3)
    f = None if faces is None or len(faces) == 0 else np.asarray(faces).reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z"]
    if f is not None:
        head += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    body = (("\n".join(head) + "\nend_header\n").encode() + v.tobytes())
    if f is not None:
        rows = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rows["n"], rows["i"] = 3, f
        body += rows.tobytes()
    _atomic_bytes(path, body)


def models_info_entry(vertices_mm: np.ndarray, diameter_mm: float, symmetry: dict) -> dict:
    """One ``models_info.json`` entry: diameter, bounding box (``min_*``, ``size_*``) in mm and
    BOP's symmetry keys as given."""
    v = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    entry = {"diameter": float(diameter_mm)}
    for axis, a, s in zip("xyz", lo, hi - lo, strict=True):
        entry[f"min_{axis}"], entry[f"size_{axis}"] = float(a), float(s)
    entry.update(symmetry)
    return entry


def camera_entry(K: np.ndarray, depth_scale: float) -> dict:
    return {"cam_K": np.asarray(K, dtype=np.float64).reshape(9).tolist(),
            "depth_scale": float(depth_scale)}


def gt_entry(obj_id: int, R_m2c: np.ndarray, t_m2c: np.ndarray) -> dict:
    return {"cam_R_m2c": np.asarray(R_m2c, dtype=np.float64).reshape(9).tolist(),
            "cam_t_m2c": np.asarray(t_m2c, dtype=np.float64).reshape(3).tolist(),
            "obj_id": int(obj_id)}


def _box(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1)]


def gt_info_entry(mask: np.ndarray, mask_visib: np.ndarray, depth_valid: np.ndarray) -> dict:
    """``scene_gt_info`` of one instance from its full and visible masks (BOP: ``bbox_obj`` is
    the box of the full mask inside the image, ``px_count_valid`` the full mask's pixels with a
    depth value)."""
    m, mv = np.asarray(mask) > 0, np.asarray(mask_visib) > 0
    n = int(m.sum())
    return {"bbox_obj": _box(m), "bbox_visib": _box(mv), "px_count_all": n,
            "px_count_valid": int((m & (np.asarray(depth_valid) > 0)).sum()),
            "px_count_visib": int(mv.sum()),
            "visib_fract": float(mv.sum()) / n if n else 0.0}
