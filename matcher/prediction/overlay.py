"""Overlay images of ``matcher.predict``: the estimate drawn over the photo, crops beside it.

Left: the photo with, per detection, its box and the model's projected contour at the top
estimate (the silhouette of the mesh, ``matcher.data.raster``), or the object's axes (x red,
y green, z blue, half the diameter long) when no PLY mesh is at hand. Right: per detection the
query crop and the retrieved template side by side. Images are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from matcher.data.raster import render_silhouette
from matcher.detection.overlay import COLOURS, draw_box
from posekit.bop.io import BopFormatError, PlyError, read_ply

UNIT_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
TILE = 128  # px, side of a crop / template tile


@dataclass
class Mesh:
    vertices_mm: np.ndarray  # (N, 3), in the frame of the bank's poses
    faces: np.ndarray  # (M, 3)


def find_mesh(obj_id: int, units: str, models_dir, bank_config: dict) -> Mesh | None:
    """``obj_XXXXXX.ply`` of ``models_dir`` (else of the folder the bank was rendered from, or
    the PLY file itself when the bank was rendered from one file),
    converted from ``units`` (the bank's ``ObjectInfo.mesh_units``) to mm and recentred as the
    renderer did (``recenter``: bounding-box centre at the origin);
    None when there is none (the overlay then draws axes)."""
    folders = [models_dir] if models_dir else []
    folders.append(bank_config.get("models"))
    scale = UNIT_MM.get(str(units))
    for folder in folders:
        if not folder or scale is None:
            continue
        path = Path(str(folder))
        if path.is_dir():  # a BOP models folder; else a single mesh file (one-object bank)
            path = path / f"obj_{obj_id:06d}.ply"
        if path.is_file() and path.suffix.lower() == ".ply":
            try:
                mesh = read_ply(path)
            except (PlyError, BopFormatError, OSError):
                continue
            v = mesh.vertices_mm * scale
            if bank_config.get("recenter"):
                v = v - (v.min(axis=0) + v.max(axis=0)) / 2.0
            return Mesh(v, mesh.faces)
    return None


def _draw_contour(img, mesh: Mesh, K, R, t, colour) -> None:
    sil = render_silhouette(mesh.vertices_mm, mesh.faces, K, R, t, img.shape[:2])
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, colour, 2, lineType=cv2.LINE_AA)


def _draw_axes(img, K, R, t, length_mm: float) -> None:
    pts = np.array([[0, 0, 0], [length_mm, 0, 0], [0, length_mm, 0], [0, 0, length_mm]], float)
    cam = pts @ np.asarray(R).T + np.asarray(t)
    if (cam[:, 2] <= 0).any():
        return
    uv = cam[:, :2] / cam[:, 2:] @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    o = tuple(int(round(v)) for v in uv[0])
    for p, c in zip(uv[1:], ((255, 0, 0), (0, 255, 0), (0, 0, 255)), strict=True):
        cv2.line(img, o, tuple(int(round(v)) for v in p), c, 2, lineType=cv2.LINE_AA)


def _tile(img: np.ndarray) -> np.ndarray:
    return cv2.resize(np.ascontiguousarray(img), (TILE, TILE), interpolation=cv2.INTER_AREA)


def overlay_image(rgb: np.ndarray, K: np.ndarray, items: list[dict]) -> np.ndarray:
    """``items``: per detection ``box`` (x, y, w, h), ``label`` (str), ``crop`` and ``template``
    (uint8 RGB), and for the top estimate ``R_m2c``, ``t_m2c`` (mm), ``mesh`` (or None),
    ``diameter_mm``. Returns the composed (H', W', 3) uint8 RGB image."""
    img = np.ascontiguousarray(rgb.copy())
    for i, it in enumerate(items):
        colour = COLOURS[i % len(COLOURS)]
        if it.get("mesh") is not None:
            _draw_contour(img, it["mesh"], K, it["R_m2c"], it["t_m2c"], colour)
        else:
            _draw_axes(img, K, it["R_m2c"], it["t_m2c"], it.get("diameter_mm", 100.0) / 2)
        draw_box(img, it["box"], it["label"], colour)
    tiles = [np.concatenate([_tile(it["crop"]), _tile(it["template"])], axis=1) for it in items]
    side = np.concatenate(tiles, axis=0) if tiles else np.zeros((0, 2 * TILE, 3), np.uint8)
    height = max(img.shape[0], side.shape[0])
    canvas = np.zeros((height, img.shape[1] + 2 * TILE, 3), np.uint8)
    canvas[:img.shape[0], :img.shape[1]] = img
    canvas[:side.shape[0], img.shape[1]:] = side
    return canvas
