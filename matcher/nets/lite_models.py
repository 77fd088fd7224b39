"""The EfficientNet-Lite feature networks (``lite0*``, ``lite2*`` of ``matcher.nets.models``;
trunk, variants and freezing rules: ``matcher.nets.efficientnet_lite``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from matcher.nets.efficientnet_lite import LiteMixin, LiteTrunk
from matcher.nets.feature_net import FeatureNet
from matcher.nets.pointwise import PointwiseMLP


class Lite0Local(LiteMixin, FeatureNet):
    """EfficientNet-Lite0 local features (see ``matcher.nets.efficientnet_lite``)."""

    name = "lite0"
    s16 = True   # concatenate the upsampled stride-16 features
    raw = False  # no head: the frozen stride-8 features themselves
    context = False  # head with 3x3 convolutions (lite0-ctx) instead of the 1x1 head
    variant = "lite0"  # the EfficientNet-Lite trunk (efficientnet_lite.VARIANTS)
    last_s16: int | None = None  # an earlier cut of the stride-16 blocks (None: the stage's end)
    unit_parts = False  # raw models: each depth's features at unit norm per cell

    def __init__(self, config, imagenet: bool = True):
        super().__init__(config)
        self.trunk = LiteTrunk(s16=self.s16, imagenet=imagenet, variant=self.variant,
                               last_s16=self.last_s16)
        # The blocks end in a linear projection (signed features): no ReLU before the head.
        ch, dim = sum(self.trunk.channels), int(config["feature_dim"])
        if self.raw:
            self.head = nn.Identity()
        elif self.context:  # each cell sees its 5x5 neighbourhood (40 px at 224)
            self.head = nn.Sequential(nn.Conv2d(ch, 128, 3, padding=1), nn.ReLU(),
                                      nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(),
                                      nn.Conv2d(128, dim, 1))
        else:
            self.head = PointwiseMLP(ch, 256, dim)
        if self.raw:
            self.freeze_backbone()

    def natural_grid(self):
        s = (self.input_size + 7) // 8  # TF "same" padding: ceil(size / 8)
        return (s, s)

    def features(self, x):
        maps = self.trunk_features(x)
        if len(maps) == 2:
            maps[1] = F.interpolate(maps[1], size=maps[0].shape[2:], mode="bilinear",
                                    align_corners=False)
        if self.unit_parts:  # Sim*'s cosine becomes the mean of the parts' cosines
            maps = [F.normalize(m, dim=1) for m in maps]
        return self.head(torch.cat(maps, 1) if len(maps) == 2 else maps[0])


class Lite0Residual(Lite0Local):
    """The frozen two-depth features kept beside a learned head, so training cannot lose what
    the trunk knows: per cell, ``[a n(s8), b n(b7), c n(head(s8, b7))]`` with ``n`` the unit
    norm and ``(a, b, c)`` the square roots of learned weights summing to one, so Sim*'s cosine
    is the weighted mean of the three parts' cosines. ``feature_dim`` = 120 + the head's C.
    The head's share starts at ``HEAD_SHARE_0`` (a small one: close to lite0-raw7n at step 0,
    yet with a gradient), the raw parts share the rest equally."""

    name = "lite0-res"
    last_s16 = 7
    HEAD_SHARE_0 = 0.1

    def __init__(self, config, imagenet: bool = True):
        super().__init__(config, imagenet)
        raw = sum(self.trunk.channels)
        if int(config["feature_dim"]) <= raw:
            raise ValueError(f"{self.name}: feature_dim is {raw} (the raw parts) + the head's "
                             f"channels, got {config['feature_dim']}")
        self.head = PointwiseMLP(raw, 256, int(config["feature_dim"]) - raw)
        h = self.HEAD_SHARE_0
        self.mix_logits = nn.Parameter(torch.log(torch.tensor([(1 - h) / 2, (1 - h) / 2, h])))

    def mix(self) -> torch.Tensor:
        """The parts' weights (s8, b7, head), summing to one."""
        return torch.softmax(self.mix_logits, 0)

    def features(self, x):
        s8, b7 = self.trunk_features(x)
        b7 = F.interpolate(b7, size=s8.shape[2:], mode="bilinear", align_corners=False)
        parts = [s8, b7, self.head(torch.cat([s8, b7], 1))]
        w = self.mix().sqrt().to(s8.dtype)
        return torch.cat([w[i] * F.normalize(p, dim=1) for i, p in enumerate(parts)], 1)


class Lite0Mix(Lite0Local):
    """A trained ``lite0`` head's features beside the frozen trunk's own, mixed by fixed
    weights chosen on validation objects: per cell ``[a n(head), b n(s8), c n(b7)]`` with
    ``(a^2, b^2, c^2)`` = ``mix`` (summing to one), so Sim*'s cosine is the ``mix``-weighted
    mean of the head's cosine and the raw stride-8 / block-7 cosines. The weights file is the
    ``lite0`` checkpoint's (same names); nothing is trained. C = 16 + 40 + 80 (a part with
    weight 0 is dropped, so C shrinks with it)."""

    name = "lite0-mix"
    TAP = 7  # end of stage 4 (80 channels, stride 16)
    PARTS = (16, 40, 80)  # head, s8, b7 channels

    def __init__(self, config, imagenet: bool = True):
        super().__init__(config, imagenet)
        mix = [float(w) for w in config.get("mix") or ()]
        if len(mix) != 3 or min(mix) < 0 or not abs(sum(mix) - 1) < 1e-6 or mix[0] <= 0:
            raise ValueError(f"{self.name}: mix is 3 weights >= 0 (head, s8, block 7) summing "
                             f"to 1, the head's > 0; got {config.get('mix')}")
        self.mix = mix
        self.head = PointwiseMLP(sum(self.trunk.channels), 256, self.PARTS[0])  # lite0's head
        want = sum(c for c, w in zip(self.PARTS, mix, strict=True) if w > 0)
        if int(config["feature_dim"]) != want:
            raise ValueError(f"{self.name}: feature_dim is {want} for mix {mix}, got "
                             f"{config['feature_dim']}")

    def features(self, x):
        with torch.no_grad():  # inference only: the parts are fixed
            s8 = self.trunk.prefix(x)
            b7, s16 = self.trunk.suffix(s8, tap=self.TAP)
        size = s8.shape[2:]
        up = [F.interpolate(m, size=size, mode="bilinear", align_corners=False)
              for m in (s16, b7)]
        parts = [self.head(torch.cat([s8, up[0]], 1)), s8, up[1]]
        return torch.cat([w ** 0.5 * F.normalize(p, dim=1)
                          for w, p in zip(self.mix, parts, strict=True) if w > 0], 1)


class Lite0Global(Lite0Local):
    name = "lite0-global"
    is_global = True

    def __init__(self, config, imagenet: bool = True):
        super().__init__(config, imagenet)
        ch = sum(self.trunk.channels)
        # BatchNorm1d centres the pooled ImageNet features: pooled over whole crops they share a
        # large common mean, and without it the head did not learn (loss stayed at log(B - 1),
        # validation Acc15 1 %, measured in scripts/train_pretrained.py).
        self.head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.BatchNorm1d(ch),
                                  nn.Linear(ch, 256), nn.ReLU(),
                                  nn.Linear(256, int(config["feature_dim"])))
