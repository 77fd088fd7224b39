"""Images as network inputs: HWC uint8 -> CHW float tensors, and the size rule.

One rule for an image whose size differs from the network's input size, for training, indexing
and evaluation alike (:func:`check_size`): an error naming the file, its size and the model's
input size, unless resizing was asked for (training: config ``resize=true``; ``matcher.index``
and ``matcher.eval``: ``--resize``; ``PoseEstimator(..., resize=True)``). Each of these checks a
bank once, at its entry, with the input size of the resolved checkpoint; what it calls then
resizes by the rule, stated once, in :func:`fit`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from template_bank import Bank


class DataError(ValueError):
    """Bank images that the model cannot take as they are."""


def to_tensor(rgb: np.ndarray) -> torch.Tensor:
    arr = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)


def fit(image: torch.Tensor, size: int, mode: str = "bilinear") -> torch.Tensor:
    """``image`` (C, H, W) at ``size x size``: the one resize rule of the project.

    RGB: ``mode="bilinear"`` (``align_corners=False``, antialiased when shrinking); masks:
    ``mode="nearest"``. An image already at ``size`` is returned as it is. Callers resize only
    when the user asked for it (:func:`check_size`).
    """
    if image.shape[-1] == size and image.shape[-2] == size:
        return image
    kw = {"align_corners": False, "antialias": True} if mode == "bilinear" else {}
    return F.interpolate(image[None], size=(size, size), mode=mode, **kw)[0]


def size_message(what, hw, size: int, how: str) -> str:
    return (f"{what}: images are {hw[0]}x{hw[1]} but the model takes {size}x{size}; crop at "
            f"the model's size (as the paper), or {how} (bilinear RGB, nearest masks)")


def check_size(bank: Bank, size: int, resize: bool, how: str | None = None) -> None:
    """Refuse ``bank`` (templates or queries) when its images are not ``size x size`` and
    ``resize`` is false; ``how`` says how to ask for resizing in the caller's interface
    (default: the training config's keys)."""
    hw = tuple(bank.image_size)
    if hw != (size, size) and not resize:
        how = how or f"set input_size={hw[0]}, or resize=true to resize"
        raise DataError(size_message(bank.path, hw, size, how))
