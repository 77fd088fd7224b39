"""Query augmentations of the paper (supplementary): Pillow blur, contrast, brightness, colour,
sharpness, plus additive Gaussian noise. Deterministic for a given ``numpy`` Generator."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageEnhance, ImageFilter


def augment_rgb(rgb: np.ndarray, rng: np.random.Generator, p: float = 0.5,
                noise_std: float = 0.02) -> np.ndarray:
    """uint8 (H, W, 3) -> float32 (H, W, 3) in [0, 1], augmented."""
    img = Image.fromarray(rgb)
    if rng.random() < p:
        img = img.filter(ImageFilter.GaussianBlur(radius=float(rng.uniform(0.0, 1.5))))
    for enhance in (ImageEnhance.Contrast, ImageEnhance.Brightness, ImageEnhance.Color,
                    ImageEnhance.Sharpness):
        if rng.random() < p:
            img = enhance(img).enhance(float(rng.uniform(0.5, 1.5)))
    out = np.asarray(img, dtype=np.float32) / 255.0
    if noise_std > 0:
        out = out + rng.normal(0.0, noise_std, out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0)
