"""Images as network inputs: HWC uint8 -> CHW float tensors, and the size rule.

One rule for an image whose size differs from the network's input size, for training, indexing
and evaluation alike (:func:`check_size`): an error unless resizing was asked for.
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
    if image.shape[-1] == size and image.shape[-2] == size:
        return image
    kw = {"align_corners": False, "antialias": True} if mode == "bilinear" else {}
    return F.interpolate(image[None], size=(size, size), mode=mode, **kw)[0]


def check_size(bank: Bank, size: int, resize: bool) -> None:
    if tuple(bank.image_size) != (size, size) and not resize:
        raise DataError(f"{bank.path}: images are {bank.image_size[0]}x{bank.image_size[1]} but "
                        f"the model takes {size}x{size}; crop the bank at the model's size "
                        f"(as the paper), set input_size={bank.image_size[0]}, or set "
                        f"resize=true")
