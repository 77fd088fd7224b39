"""Training configuration: one commented default dict, merged with a JSON file then key=value.

Unknown keys are rejected, with the closest known names (a typo never silently trains with a
default): the layering is ``posekit.config_merge.layer_config``, the renderer's as well;
values are checked by :func:`check` (ranges and types, naming the key). Values given as
``key=value`` are parsed as JSON when they parse (``lr=1e-3``, ``grid=[12,12]``,
``augment=true``), else kept as strings (``model=resnet18``).
"""

from __future__ import annotations

from pathlib import Path

from matcher.search.query_rotation import check_rotations
from posekit.config_merge import layer_config, read_config_file

DEFAULTS: dict = {
    # ---- model (matcher.nets.models registry)
    "model": "base",            # base | base-global | resnet50[-global] | resnet18[-global] |
    #                             lite0 | lite0-s8 | lite0-ft16 | lite0-ctx | lite0-global (ImageNet
    #                             EfficientNet-Lite0)
    "freeze_backbone": True,    # lite0*: the ImageNet trunk stays fixed, only the head learns
    #                             (lite0-ft16: the stride-8 part stays fixed)
    "backbone_lr_scale": 0.1,   # trunk weights that learn (lite0-ft16) use lr x this
    "trunk_cache_gb": 0.0,      # frozen trunk: memoise its outputs by image content, up to this
    #                             many GiB (exact; pair with augment_versions); 0: off
    "trunk_cache_file": None,   # also keep that cache in this safetensors file (shared by the
    #                             runs of one trunk: each distinct image is computed once)
    "feature_dim": None,        # C (local) or D (global); None: the model's default (16)
    "input_size": None,         # square input side; None: model default (64 Base, 224 ResNets)
    "grid": None,               # [h, w] feature grid; None: the network's natural grid
    "resize": False,            # resize bank images to input_size (else: size mismatch = error)
    # ---- data
    "dataset": None,            # datasets/<name>.json: train on seen objects, validate on unseen
    "split": None,              # split of that dataset, e.g. split1
    "max_positive_deg": 5.0,    # positive template accepted only within this view angle
    "align_inplane": False,     # turn the positive template by the query's residual in-plane
    #                             angle (query minus template, deg) so that their cells align
    #                             (banks without in-plane templates; rolled query crops)
    "augment": False,           # query augmentations (posekit.augment: Pillow blur, contrast,
    "augment_p": 0.5,           #   brightness, colour, sharpness, each with probability
    "noise_std": 0.02,          #   augment_p) + Gaussian noise, std in [0, noise_std] (0-1 units)
    "augment_versions": 0,      # > 0: epoch e re-uses the augmentations of epoch e % N (so a
    #                             trunk cache holds N versions per query); 0: new every epoch
    "workers": 0,               # DataLoader worker processes (each opens its own Bank handles)
    "val_fraction": 0.0,        # without a dataset split: hold out this fraction of query rows
    "max_val_queries": 2000,    # cap on validation queries (evaluated in order)
    # ---- optimisation (paper: Adam, 1e-2 Base / 1e-4 ResNet, wd 5e-4, 1000-iteration warm-up)
    "batch_size": 128,          # pairs per process (in-batch negatives come from the same batch)
    "batch_objects": 0,         # > 0: each batch holds about this many objects, their pairs in
    #                             groups (negatives are mostly other views of the query's
    #                             object: training.sampler); 0: random batches (paper)
    "negative_min_deg": None,   # a same-object template within this view angle of a query's
    #                             positive is no negative for it; None: only the identical one
    "hard_negatives": 0,        # > 0: per pair, this many templates of its positive's object
    #                             (same in-plane angle) at the views nearest to the positive's
    #                             beyond hard_negative_min_deg: extra negatives of every query of
    #                             the batch (a deviation: the paper has in-batch negatives only)
    "hard_negative_min_deg": 12.0,  # a hard negative's view is at least this far from the
    #                             positive's (deg; level-2 neighbours are about 15 deg apart)
    "epochs": 20,
    "max_steps": None,          # stop after this many optimiser steps (None: epochs only)
    "lr": None,                 # None: the model's default
    "weight_decay": 5e-4,
    "warmup_iters": 1000,       # linear warm-up from 0
    "lr_step_iters": 10000,     # step schedule: lr *= lr_gamma every lr_step_iters
    "lr_gamma": 0.5,
    "loss": "infonce",          # infonce (local/global) | triplet (global baselines, W&L 2015)
    "tau": 0.1,                 # InfoNCE temperature
    "exclude_positive": True,   # True: paper Eq. 3; False: cross-entropy variant (reference code)
    "score": "sim",             # local score in the loss: sim (Eq. 4) | sim_star (Eq. 6)
    "triplet_margin": 0.01,
    "seed": 0,
    "grad_clip": None,          # max gradient norm, None: no clipping
    # ---- bookkeeping
    "checkpoint_every": 0,      # also checkpoint every N steps (0: at the end of each epoch)
    "log_every": 10,            # steps between metrics.jsonl lines
    "val_every_epochs": 1,      # validation (Acc15) every N epochs (0: never)
    "val_query_rotations": [0.0],  # validation searches each query under these in-plane
    #                             rotations, best score wins (matcher.eval --query-rotations)
    "keep_best": True,          # DIR/best: the checkpoint of the best validation Acc15 so far
    #                             (epoch 0 = untrained included): the one chosen on validation
    "device": "auto",           # auto (CUDA when present) | cpu | cuda
    "amp": False,               # bf16 autocast of the network's forward (2x on AVX512-BF16 CPUs)
    "progress": True,           # tqdm progress bar (rank 0)
    "tensorboard": True,        # write DIR/tb when tensorboard is importable
}


class ConfigError(ValueError):
    pass


def resolve(config_file: str | None = None, pairs: list[str] = ()) -> dict:
    """Defaults <- JSON file <- ``key=value`` pairs (``posekit.config_merge.layer_config``,
    values left to :func:`check`)."""
    from_file = {}
    if config_file:
        from_file = read_config_file(config_file, ConfigError,
                                     "training settings (matcher/training/config.py)")
        from_file = from_file.get("train", from_file)  # a run's config.json: {"train": ...}
        if not isinstance(from_file, dict):
            raise ConfigError(f"--config {config_file}: 'train' is not a JSON object")
    return layer_config(DEFAULTS, from_file, pairs, error=ConfigError, typed=False,
                        file_source=f"--config {config_file}", pairs_source="command line",
                        form="key=value")


def describe() -> str:
    """The defaults with their comments, for ``--help``."""
    src = Path(__file__).read_text().split("DEFAULTS: dict = {", 1)[1].split("\n}", 1)[0]
    return "config keys (defaults):" + src


# Range of every numeric key: (kind, lowest, lowest allowed?, highest or None, None allowed?).
# A wrong value fails here, naming the key, instead of deep in the loop (batch_size=0 divides
# by zero, a negative lr trains away from the optimum without a word).
_RANGES = {
    "batch_size": (int, 2, True, None, False), "epochs": (int, 0, True, None, False),
    "max_steps": (int, 1, True, None, True), "lr": (float, 0, False, None, True),
    "weight_decay": (float, 0, True, None, False), "warmup_iters": (int, 0, True, None, False),
    "lr_step_iters": (int, 0, True, None, False), "lr_gamma": (float, 0, False, None, False),
    "tau": (float, 0, False, None, False), "triplet_margin": (float, 0, True, None, False),
    "grad_clip": (float, 0, False, None, True), "max_positive_deg": (float, 0, False, 180, False),
    "augment_p": (float, 0, True, 1, False), "noise_std": (float, 0, True, None, False),
    "workers": (int, 0, True, None, False), "val_fraction": (float, 0, True, 1, False),
    "max_val_queries": (int, 1, True, None, False), "checkpoint_every": (int, 0, True, None, False),
    "log_every": (int, 1, True, None, False), "val_every_epochs": (int, 0, True, None, False),
    "seed": (int, 0, True, None, False), "feature_dim": (int, 1, True, None, True),
    "input_size": (int, 8, True, None, True),
    "trunk_cache_gb": (float, 0, True, None, False),
    "augment_versions": (int, 0, True, None, False),
    "batch_objects": (int, 0, True, None, False),
    "backbone_lr_scale": (float, 0, False, None, False),
    "negative_min_deg": (float, 0, True, 180, True),
    "hard_negatives": (int, 0, True, None, False),
    "hard_negative_min_deg": (float, 0, True, 180, False),
}


def check(cfg: dict) -> None:
    """Refuse out-of-range or mistyped values, naming the key (exit 2 in matcher.train)."""
    for key, (kind, low, closed, high, nullable) in _RANGES.items():
        value = cfg[key]
        if value is None and nullable:
            continue
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or (kind is int and not isinstance(value, int)):
            what = "an integer" if kind is int else "a number"
            raise ConfigError(f"{key}={value!r}: expected {what}"
                              f"{' or null' if nullable else ''}")
        if value < low or (value == low and not closed) or (high is not None and value > high):
            span = f"{'>=' if closed else '>'} {low}" + (f" and <= {high}" if high else "")
            raise ConfigError(f"{key}={value!r}: must be {span}")
    try:
        check_rotations(cfg["val_query_rotations"], "val_query_rotations")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    for key in ("freeze_backbone", "resize", "augment", "exclude_positive", "amp", "progress",
                "tensorboard", "align_inplane"):
        if not isinstance(cfg[key], bool):
            raise ConfigError(f"{key}={cfg[key]!r}: expected true or false")
