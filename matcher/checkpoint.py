"""Checkpoints: weights as safetensors, the resolved config as JSON, training state for resume.

A run directory holds

* ``model.safetensors`` -- the network's weights (metadata: model name, schema version);
* ``config.json`` -- ``{"model": <architecture config: name, input_size, feature_dim, grid>,
  "train": <resolved training config>, "schema_version", "banks": {path: sha256}, "step",
  "epoch"}``; ``load_model(DIR)`` rebuilds the network from it (no pickled module);
* ``state.pt`` -- optimizer, scheduler, step, epoch and RNG state, plain tensors and numbers:
  loadable with ``torch.load(weights_only=True)``; ``--resume`` continues from it.

Files are written to ``*.tmp`` and renamed, so an interrupt never leaves a half-written
checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from template_bank import SCHEMA_VERSION

from .models import build_model


class CheckpointError(ValueError):
    pass


def sha256_file(path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save(out: str | os.PathLike, model: torch.nn.Module, record: dict,
         state: dict | None = None) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"model": model.config["name"], "schema_version": SCHEMA_VERSION}
    _atomic(out / "model.safetensors", lambda p: save_file(tensors, str(p), metadata=meta))
    record = {**record, "model": model.config, "schema_version": SCHEMA_VERSION}
    _atomic(out / "config.json",
            lambda p: p.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n"))
    if state is not None:
        _atomic(out / "state.pt", lambda p: torch.save(state, p))


def read_config(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{run_dir}: no config.json (not a training run directory)")
    return json.loads(path.read_text())


def load_model(run_dir: str | os.PathLike, expect: str | None = None,
               map_location: str = "cpu") -> torch.nn.Module:
    """Rebuild the network of a run directory from its config and weights (eval mode).

    ``expect``: the architecture name the caller needs; another one is refused.
    """
    record = read_config(run_dir)
    version = str(record.get("schema_version", "?"))
    if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
        raise CheckpointError(f"{run_dir}: checkpoint written for template_bank schema "
                              f"{version}, this code reads {SCHEMA_VERSION}")
    cfg = dict(record["model"])
    name = cfg.pop("name")
    if expect is not None and name != expect:
        raise CheckpointError(f"{run_dir}: checkpoint is a {name!r} network, expected "
                              f"{expect!r}")
    model = build_model(name, **cfg)
    weights = load_file(str(Path(run_dir) / "model.safetensors"), device=map_location)
    try:
        model.load_state_dict(weights)
    except RuntimeError as err:
        raise CheckpointError(f"{run_dir}: weights do not fit a {name!r} network with "
                              f"{cfg}: {str(err).splitlines()[0]}") from err
    return model.eval()


def load_state(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / "state.pt"
    if not path.is_file():
        raise CheckpointError(f"{run_dir}: no state.pt to resume from")
    return torch.load(path, map_location="cpu", weights_only=True)
