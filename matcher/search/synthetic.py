"""Synthetic feature banks with a template bank's structure, for search tests and benchmarks.

Real banks are views on a sphere x in-plane rotations of each view's render, and neighbouring
templates have similar features: that is what a coarse-to-fine search relies on, so random
maps (no neighbours) cannot test it. Here a view's map is a smooth function of its direction
(a softmax blend of ``anchors`` random, spatially smoothed maps; nearby directions blend alike),
its mask an ellipse that also varies smoothly with the direction, and each in-plane variant is
the view's map and mask rotated about the grid centre (bilinear, as the reference code rotates
the rendered image). Maps are returned as float16 (a 92,232-template bank is 2.3 GB).

Queries are poses between the templates (a random direction and angle, not on the grid), with
feature noise and a random fraction of occluded cells replaced by noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ViewBank:
    maps: np.ndarray  # (V * K, C, h, w) float16, row = view * K + inplane
    masks: np.ndarray  # (V * K, h, w) uint8
    dirs: np.ndarray  # (V, 3) unit view directions
    view: np.ndarray  # (N,) int64 view of each row
    inplane: np.ndarray  # (N,) int64 in-plane step of each row (angle = step * 360 / K)
    n_inplane: int


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly evenly spaced unit vectors (mean neighbour spacing ~ 3.6 / sqrt(n) rad)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _smooth(x: np.ndarray, passes: int = 3) -> np.ndarray:
    """Box-blur the last two axes (wrapping): spatially correlated fields, like CNN features."""
    for _ in range(passes):
        x = (x + np.roll(x, 1, -1) + np.roll(x, -1, -1)) / 3
        x = (x + np.roll(x, 1, -2) + np.roll(x, -1, -2)) / 3
    return x


def rotate(x: np.ndarray, angle: float) -> np.ndarray:
    """Rotate ``(..., h, w)`` maps about the grid centre by ``angle`` rad (bilinear; zero
    outside)."""
    h, w = x.shape[-2:]
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    c, s = np.cos(angle), np.sin(angle)
    sy = cy + c * (yy - cy) - s * (xx - cx)  # inverse map: output cell -> source position
    sx = cx + s * (yy - cy) + c * (xx - cx)
    y0, x0 = np.floor(sy).astype(int), np.floor(sx).astype(int)
    fy, fx = sy - y0, sx - x0
    out = np.zeros(x.shape, np.float32)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            yi, xi = y0 + dy, x0 + dx
            ok = (yi >= 0) & (yi < h) & (xi >= 0) & (xi < w)
            out += np.where(ok, wy * wx, 0) * x[..., np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)]
    return out


class ViewField:
    """Maps and masks as smooth functions of the view direction (module docstring)."""

    def __init__(self, rng: np.random.Generator, channels: int = 16, grid: int = 28,
                 anchors: int = 200, sharpness: float = 20.0):
        self.anchor_dirs = fibonacci_sphere(anchors)[rng.permutation(anchors)]
        self.fields = _smooth(rng.standard_normal((anchors, channels, grid, grid)))
        self.fields /= self.fields.std()
        self.shape = rng.uniform([0.2, 0.6], [0.6, 1.6], (anchors, 2))  # area fraction, aspect
        self.sharpness, self.grid = sharpness, grid

    def _weights(self, dirs: np.ndarray) -> np.ndarray:
        logits = self.sharpness * dirs @ self.anchor_dirs.T
        w = np.exp(logits - logits.max(1, keepdims=True))
        return w / w.sum(1, keepdims=True)

    def base(self, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unrotated maps ``(n, C, g, g)`` float32 and masks ``(n, g, g)`` float32 of n views."""
        w = self._weights(dirs)
        maps = np.einsum("na,achw->nchw", w, self.fields).astype(np.float32)
        area, aspect = (w @ self.shape).T
        g = self.grid
        yy, xx = np.mgrid[:g, :g] - (g - 1) / 2
        ry = np.sqrt(area * g * g / np.pi * aspect)[:, None, None]
        rx = (area * g * g / np.pi)[:, None, None] / ry
        return maps, ((yy / ry) ** 2 + (xx / rx) ** 2 <= 1).astype(np.float32)

    def render(self, dirs: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Maps ``(n, C, g, g)`` float32 and masks ``(n, g, g)`` uint8 of n (direction, angle)."""
        maps, masks = self.base(dirs)
        for i, a in enumerate(angles):
            maps[i], masks[i] = rotate(maps[i], a), rotate(masks[i], a)
        return maps, (masks > 0.5).astype(np.uint8)


def view_bank(field: ViewField, views: int, n_inplane: int, block: int = 64) -> ViewBank:
    """Every view of a Fibonacci sphere x ``n_inplane`` in-plane steps, row = view * K + step."""
    dirs = fibonacci_sphere(views)
    n, g, c = views * n_inplane, field.grid, field.fields.shape[1]
    maps = np.empty((views, n_inplane, c, g, g), np.float16)
    masks = np.empty((views, n_inplane, g, g), np.uint8)
    for s in range(0, views, block):
        f, m = field.base(dirs[s:s + block])
        for k in range(n_inplane):  # the in-plane variants: rotations of the view's map
            a = k * 2 * np.pi / n_inplane
            maps[s:s + block, k], masks[s:s + block, k] = rotate(f, a), rotate(m, a) > 0.5
    view, inplane = np.divmod(np.arange(n), n_inplane)
    return ViewBank(maps.reshape(n, c, g, g), masks.reshape(n, g, g), dirs, view, inplane,
                    n_inplane)


def queries(field: ViewField, rng: np.random.Generator, n: int, noise: float = 0.5,
            occluded: float = 0.3) -> np.ndarray:
    """n query maps ``(n, C, g, g)`` float32 at random poses (not on the template grid)."""
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    maps, _ = field.render(d, rng.uniform(0, 2 * np.pi, n))
    maps += noise * rng.standard_normal(maps.shape).astype(np.float32)
    hidden = rng.random((n, 1, *maps.shape[2:])) < occluded
    return np.where(hidden, rng.standard_normal(maps.shape).astype(np.float32), maps)
