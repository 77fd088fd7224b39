"""The frame every feature network shares (``FeatureNet``): ImageNet normalisation inside,
the input layout checked, an optional area-resize of local maps to a configured grid.

Input layout of every model: float32 ``(B, 3, H, W)``, RGB in [0, 1]; local models give
``(B, C, h, w)`` maps, global ones ``(B, D)`` descriptors (see ``matcher.nets.models``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Normalize(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, x):
        return (x - self.mean) / self.std


class FeatureNet(nn.Module):
    """Common frame: normalise, trunk, head; checks the input layout."""

    name = "?"
    is_global = False
    # channels_last: about 2x faster ResNet convolutions on CPU (oneDNN) and on CUDA; the tiny
    # Base network is faster in the default layout (357 vs 330 pairs/s measured on 2 cores).
    memory_format = torch.channels_last

    def __init__(self, config: dict):
        super().__init__()
        self.config = dict(config)
        self.input_size = int(config["input_size"])
        self.normalize = Normalize()

    def natural_grid(self) -> tuple[int, int]:
        raise NotImplementedError

    @property
    def grid(self) -> tuple[int, int]:
        g = self.config.get("grid")
        return tuple(g) if g else self.natural_grid()

    def check_input(self, x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"{self.name}: expected float (B, 3, H, W) RGB in [0, 1], got shape "
                             f"{tuple(x.shape)}")
        if not x.is_floating_point():
            raise TypeError(f"{self.name}: expected a float tensor in [0, 1], got {x.dtype} "
                            f"(divide uint8 images by 255)")
        if tuple(x.shape[2:]) != (self.input_size, self.input_size):
            raise ValueError(f"{self.name}: built for {self.input_size}x{self.input_size} inputs, "
                             f"got {x.shape[2]}x{x.shape[3]} (set input_size or resize)")

    def features(self, x):
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        x = self.normalize(x).contiguous(memory_format=self.memory_format)
        out = self.features(x)
        if not self.is_global and self.config.get("grid"):
            out = F.adaptive_avg_pool2d(out, self.grid)
        return out
