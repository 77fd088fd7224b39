"""Feature networks of the paper, as a registry of named builders (Sec. 3, supplementary).

``build_model(name, **cfg)`` builds one of ``MODELS``; a checkpoint records the name and the
config (``model.config``), never a pickled module, so ``build_model(**config)`` rebuilds it.

Input layout of every model: float32 ``(B, 3, H, W)``, RGB in [0, 1]; the ImageNet mean / std
normalisation happens inside the model (``Normalize`` below), so callers never normalise.

Outputs: local models give feature maps ``(B, C, h, w)`` (C = ``feature_dim``, the grid
``(h, w)`` = ``model.grid``); global models (``*-global``) give descriptors ``(B, D)``,
D = ``feature_dim``.

* ``base`` (64 -> 25x25x16): conv 8x8/2 (3->16), ReLU, conv 5x5 (16->7), ReLU, 1x1 7->256,
  ReLU, 1x1 256->C (the paper's Base network).
* ``base-global`` (64 -> D): Wohlhart & Lepetit's network: conv 8x8/2, ReLU, max-pool 2,
  conv 5x5, ReLU, max-pool 2, FC 256, ReLU, FC D.
* ``resnet50`` (224 -> 28x28x16): torchvision ResNet50, no max-pool, layer4 stride 1
  (stride 8), no avg-pool / FC; head ReLU, 1x1 2048->256, ReLU, 1x1 256->C.
* ``resnet18`` (224 -> 28x28x16): the CPU-friendly backbone: ResNet18 stopped after layer2
  (conv1 /2, max-pool /2, layer2 /2: stride 8, 128 channels; layer3-4 dropped); head ReLU,
  1x1 128->256, ReLU, 1x1 256->C.
* ``resnet50-global``, ``resnet18-global`` (224 -> D): the trunk, ReLU, global average pool,
  FC 256, ReLU, FC D.

Deviation: the paper initialises ResNet50 from MoCo v2; no pretrained weights can be downloaded
here, so ResNets start from random weights (``weights=None``).

The 1x1 head (``1x1 -> 256, ReLU, 1x1 -> C``) of the local models is ``PointwiseMLP``: the
same layers, computed cache-blocked on CPU (3.4x faster training of that head; see
``matcher/nets/pointwise.py``).

``grid`` (optional): a feature grid different from the network's natural one; the output is then
area-resized to it (``adaptive_avg_pool2d``). Template masks are mapped to the grid with
``matcher.search.similarity.grid_mask`` (one rule for training and search).
"""

from __future__ import annotations

import torch
from torch import nn

from matcher.nets.efficientnet_lite import LiteMixin
from matcher.nets.feature_net import FeatureNet
from matcher.nets.lite_models import Lite0Global, Lite0Local, Lite0Mix, Lite0Residual
from matcher.nets.pointwise import PointwiseMLP


def _conv_out(size: int, k: int, s: int = 1, p: int = 0) -> int:
    return (size + 2 * p - k) // s + 1


def _head(in_ch: int, c: int) -> nn.Sequential:
    return nn.Sequential(nn.ReLU(inplace=False), PointwiseMLP(in_ch, 256, c))


class Base(FeatureNet):
    name = "base"
    memory_format = torch.contiguous_format

    def __init__(self, config):
        super().__init__(config)
        c = int(config["feature_dim"])
        self.body = nn.Sequential(nn.Conv2d(3, 16, 8, stride=2), nn.ReLU(), nn.Conv2d(16, 7, 5),
                                  nn.ReLU(), PointwiseMLP(7, 256, c))

    def natural_grid(self):
        s = _conv_out(_conv_out(self.input_size, 8, 2), 5)
        return (s, s)

    def features(self, x):
        return self.body(x)


class BaseGlobal(FeatureNet):
    name = "base-global"
    is_global = True

    def __init__(self, config):
        super().__init__(config)
        d = int(config["feature_dim"])
        self.body = nn.Sequential(nn.Conv2d(3, 16, 8, stride=2), nn.ReLU(), nn.MaxPool2d(2),
                                  nn.Conv2d(16, 7, 5), nn.ReLU(), nn.MaxPool2d(2),
                                  nn.AdaptiveAvgPool2d(5), nn.Flatten(),
                                  nn.Linear(7 * 25, 256), nn.ReLU(), nn.Linear(256, d))

    def features(self, x):
        return self.body(x)


def _resnet_trunk(arch: str) -> tuple[nn.Module, int]:
    import torchvision

    if arch == "resnet50":
        net = torchvision.models.resnet50(weights=None)
        # layer4 stride 1 (no dilation, as the reference): conv2 of the first block and its
        # downsample shortcut.
        net.layer4[0].conv2.stride = (1, 1)
        net.layer4[0].downsample[0].stride = (1, 1)
        # No max-pool: conv1 /2, layer2 /2, layer3 /2 -> stride 8.
        trunk = nn.Sequential(net.conv1, net.bn1, net.relu, net.layer1, net.layer2,
                              net.layer3, net.layer4)
        return trunk, 2048
    if arch == "resnet18":
        net = torchvision.models.resnet18(weights=None)
        # conv1 /2, max-pool /2, layer2 /2 -> stride 8; layer3-4 dropped (CPU-friendly).
        trunk = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2)
        return trunk, 128
    raise ValueError(arch)


class ResNetLocal(FeatureNet):
    arch = "resnet50"

    def __init__(self, config):
        super().__init__(config)
        self.trunk, ch = _resnet_trunk(self.arch)
        self.head = _head(ch, int(config["feature_dim"]))

    def natural_grid(self):
        s = _conv_out(self.input_size, 7, 2, 3)
        if self.arch == "resnet18":
            s = _conv_out(s, 3, 2, 1)
            s = _conv_out(s, 3, 2, 1)  # layer2
        else:
            s = _conv_out(s, 3, 2, 1)  # layer2
            s = _conv_out(s, 3, 2, 1)  # layer3
        return (s, s)

    def features(self, x):
        return self.head(self.trunk(x))


class ResNetGlobal(ResNetLocal):
    is_global = True

    def __init__(self, config):
        super().__init__(config)
        ch = self.head[1].fc1.in_channels
        self.head = nn.Sequential(nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                                  nn.Linear(ch, 256), nn.ReLU(),
                                  nn.Linear(256, int(config["feature_dim"])))


def _subclass(parent, name, arch, **attrs):
    return type(f"{parent.__name__}_{arch}", (parent,), {"name": name, "arch": arch, **attrs})


MODELS: dict[str, type] = {
    "base": Base,
    "base-global": BaseGlobal,
    "resnet50": _subclass(ResNetLocal, "resnet50", "resnet50"),
    "resnet50-global": _subclass(ResNetGlobal, "resnet50-global", "resnet50"),
    "resnet18": _subclass(ResNetLocal, "resnet18", "resnet18"),
    "resnet18-global": _subclass(ResNetGlobal, "resnet18-global", "resnet18"),
    "lite0": Lite0Local,
    "lite0-s8": _subclass(Lite0Local, "lite0-s8", "lite0", s16=False),
    "lite0-raw": _subclass(Lite0Local, "lite0-raw", "lite0", s16=False, raw=True),
    "lite0-raw7": _subclass(Lite0Local, "lite0-raw7", "lite0", raw=True, last_s16=7),
    "lite0-raw7n": _subclass(Lite0Local, "lite0-raw7n", "lite0", raw=True, last_s16=7,
                             unit_parts=True),
    "lite0-res": Lite0Residual,
    "lite0-mix": Lite0Mix,
    "lite0-ft16": _subclass(Lite0Local, "lite0-ft16", "lite0", tune_s16=True),
    "lite0-ctx": _subclass(Lite0Local, "lite0-ctx", "lite0-ctx", context=True),
    "lite0-global": Lite0Global,
    "lite2": _subclass(Lite0Local, "lite2", "lite2", variant="lite2"),
    "lite2-raw": _subclass(Lite0Local, "lite2-raw", "lite2", s16=False, raw=True,
                           variant="lite2"),
}

# name -> defaults (input size, C, learning rate of the paper).
MODEL_DEFAULTS: dict[str, dict] = {
    "base": {"input_size": 64, "feature_dim": 16, "lr": 1e-2},
    "base-global": {"input_size": 64, "feature_dim": 16, "lr": 1e-2},
    "resnet50": {"input_size": 224, "feature_dim": 16, "lr": 1e-4},
    "resnet50-global": {"input_size": 224, "feature_dim": 16, "lr": 1e-4},
    "resnet18": {"input_size": 224, "feature_dim": 16, "lr": 1e-4},
    "resnet18-global": {"input_size": 224, "feature_dim": 16, "lr": 1e-4},
    "lite0": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite0-s8": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite0-raw": {"input_size": 224, "feature_dim": 40, "lr": 1e-3},
    "lite0-raw7": {"input_size": 224, "feature_dim": 120, "lr": 1e-3},
    "lite0-raw7n": {"input_size": 224, "feature_dim": 120, "lr": 1e-3},
    "lite0-res": {"input_size": 224, "feature_dim": 136, "lr": 1e-3},
    "lite0-mix": {"input_size": 224, "feature_dim": 136, "lr": 1e-3},
    "lite0-ft16": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite0-ctx": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite0-global": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite2": {"input_size": 224, "feature_dim": 16, "lr": 1e-3},
    "lite2-raw": {"input_size": 224, "feature_dim": 48, "lr": 1e-3},
}


def model_config(name: str, **cfg) -> dict:
    """The resolved architecture config: ``{"name", "input_size", "feature_dim", "grid", ...}``."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; known: {sorted(MODELS)}")
    defaults = MODEL_DEFAULTS[name]
    out = {"name": name,
           "input_size": int(cfg.get("input_size") or defaults["input_size"]),
           "feature_dim": int(cfg.get("feature_dim") or defaults["feature_dim"]),
           "grid": list(cfg["grid"]) if cfg.get("grid") else None}
    if name == "lite0-mix":  # the parts' weights (lite_models.Lite0Mix)
        out["mix"] = [float(w) for w in cfg.get("mix") or (1 / 3, 1 / 3, 1 / 3)]
    unknown = set(cfg) - set(out)
    if unknown:
        raise ValueError(f"model {name!r}: unknown options {sorted(unknown)}; known: "
                         f"{sorted(set(out) - {'name'})}")
    if out["input_size"] < 16:
        raise ValueError(f"model {name!r}: input_size {out['input_size']} is too small (>= 16)")
    if out["feature_dim"] < 1:
        raise ValueError(f"model {name!r}: feature_dim must be >= 1")
    raw_dim = MODEL_DEFAULTS[name]["feature_dim"] if getattr(MODELS[name], "raw",
                                                             False) else None
    if raw_dim and out["feature_dim"] != raw_dim:
        raise ValueError(f"model {name!r}: feature_dim is the trunk's {raw_dim} channels (no "
                         f"head), got {out['feature_dim']}")
    return out


def build_model(name: str, imagenet: bool = True, **cfg) -> FeatureNet:
    """Build the named network from its config (see ``model_config``): random weights, or for
    the ``lite0*`` models the ImageNet trunk (``imagenet=False``: random, e.g. when a
    checkpoint's weights replace them next, so the weights package is not needed)."""
    config = model_config(name, **cfg)
    cls = MODELS[name]
    model = cls(config, imagenet) if issubclass(cls, LiteMixin) else cls(config)
    model = model.to(memory_format=model.memory_format)
    model.config = config
    return model
