"""Helpers of the renderer tests (no tests here): small meshes, subprocess runs, metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render.py"
SHARED = ROOT.parent / "shared"
LM_MODELS = SHARED / "data" / "bop_mini" / "lm" / "models"
LM_FRAMES = SHARED / "data" / "bop_mini" / "lm" / "test" / "000006"


def has_bpy() -> bool:
    try:
        import bpy  # noqa: F401
    except ImportError:
        return False
    return True


needs_bpy = pytest.mark.skipif(not has_bpy(), reason="bpy (pip install 'bpy>=5.0,<5.1') "
                                                     "is not importable")


def needs_shared():
    if not LM_MODELS.is_dir():
        pytest.skip(f"{SHARED} not present (reference data of the project's team)")


def write_ply(path: Path, vertices, faces, colours=None, comments=()) -> Path:
    """ASCII PLY with optional uchar vertex colours (N, 3) and header comments."""
    vertices = np.asarray(vertices, dtype=np.float64)
    lines = ["ply", "format ascii 1.0", *[f"comment {c}" for c in comments],
             f"element vertex {len(vertices)}", "property float x", "property float y",
             "property float z"]
    if colours is not None:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines += [f"element face {len(faces)}", "property list uchar int vertex_indices",
              "end_header"]
    for i, v in enumerate(vertices):
        row = " ".join("nan" if not np.isfinite(c) else f"{c:.6f}" for c in v)
        if colours is not None:
            row += " " + " ".join(str(int(c)) for c in colours[i])
        lines.append(row)
    lines += [f"{len(f)} " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def box_mesh(size_mm=(60.0, 40.0, 30.0)):
    """Vertices (8, 3) and triangles (12, 3) of a box centred on the origin."""
    sx, sy, sz = (s / 2 for s in size_mm)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, faces


def write_box(path: Path, size_mm=(60.0, 40.0, 30.0), coloured=True, **kwargs) -> Path:
    v, f = box_mesh(size_mm)
    colours = (np.abs(v) / np.abs(v).max() * 200 + 40).astype(int) if coloured else None
    return write_ply(path, v, f, colours, **kwargs)


def run_render(args: list[str], timeout: float = 240, **kwargs) -> subprocess.CompletedProcess:
    """``python scripts/render.py ARGS`` in a subprocess (text output captured)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, **kwargs)


def validate(path: Path) -> subprocess.CompletedProcess:
    """``python -m template_bank validate PATH``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "template_bank", "validate", str(path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def read_png_bpy(path: Path) -> np.ndarray:
    """(H, W, 4) float32 pixels of an 8-bit PNG, row 0 = top, read with bpy (no PIL here)."""
    import bpy

    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = image.size
        buf = np.empty(w * h * image.channels, np.float32)
        image.pixels.foreach_get(buf)
        return buf.reshape(h, w, image.channels)[::-1]
    finally:
        bpy.data.images.remove(image)


def scene_gt(frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R_m2c, t_m2c mm) of a LINEMOD cat frame from scene_gt.json / scene_camera.json."""
    gt = json.loads((LM_FRAMES / "scene_gt.json").read_text())[str(frame)][0]
    cam = json.loads((LM_FRAMES / "scene_camera.json").read_text())[str(frame)]
    K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
    return K, np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(
        gt["cam_t_m2c"], np.float64)
