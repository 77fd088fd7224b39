"""The one image augmentation of the project: Pillow's filters as in the paper (T-LESS training:
blur, contrast, brightness, colour, sharpness) plus Gaussian noise and, on request, JPEG
compression (``jpeg_quality``: [low, high] or [] for none); seeded by the caller's RNG.

Used by the renderer on every query crop it writes (``blender_templates.queries``: its
``augment_params`` override ``DEFAULTS``) and by training on the queries of its pairs
(``matcher.training.pairs``: ``augment_p``, ``noise_std``). Pillow is imported inside the
functions, so the rest of ``posekit`` stays numpy-only."""

from __future__ import annotations

import numpy as np

# jpeg_quality [] (off) keeps the draws of the images made before it existed unchanged
DEFAULTS = {"p": 0.8, "blur_max_px": 1.2, "enhance": 0.35, "noise_max": 6.0, "jpeg_quality": []}


def augment(rgb: np.ndarray, rng: np.random.Generator, params: dict | None = None) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (H, W, 3). Each operation applies with probability ``p``:
    Gaussian blur (radius U(0, blur_max_px)), ImageEnhance contrast / brightness / colour /
    sharpness with factors U(1 - enhance, 1 + enhance), additive Gaussian noise with
    sigma U(0, noise_max) grey levels. The same RNG state gives the same image."""
    from PIL import Image, ImageEnhance, ImageFilter

    p = {**DEFAULTS, **(params or {})}
    draws = rng.random(6)
    factors = rng.uniform(1 - p["enhance"], 1 + p["enhance"], 4)
    radius = rng.uniform(0, p["blur_max_px"])
    sigma = rng.uniform(0, p["noise_max"])
    noise_seed = int(rng.integers(2**31))
    im = Image.fromarray(rgb)
    if draws[0] < p["p"] and radius > 0.05:
        im = im.filter(ImageFilter.GaussianBlur(radius))
    for draw, factor, enhancer in zip(draws[1:5], factors, (
            ImageEnhance.Contrast, ImageEnhance.Brightness, ImageEnhance.Color,
            ImageEnhance.Sharpness), strict=True):
        if draw < p["p"]:
            im = enhancer(im).enhance(float(factor))
    out = np.asarray(im, dtype=np.float32)
    if draws[5] < p["p"] and sigma > 0:
        out = out + np.random.default_rng(noise_seed).normal(0, sigma, out.shape)
    out = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if p["jpeg_quality"]:  # drawn after the others, so the other draws do not move
        low, high = (int(q) for q in p["jpeg_quality"])
        if rng.random() < p["p"]:
            out = jpeg(out, int(rng.integers(low, high + 1)))
    return out


def jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """The image through a JPEG encode / decode at ``quality`` (1-95, Pillow's scale)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
