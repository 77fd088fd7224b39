"""Checkpoints: weights as safetensors, the resolved config as JSON, training state for resume.

A run directory holds

* ``model.safetensors`` -- the network's weights (metadata: model name, schema version);
* ``config.json`` -- ``{"model": <architecture config: name, input_size, feature_dim, grid>,
  "train": <resolved training config>, "schema_version", "banks": {path: sha256}, "step",
  "epoch"}``; ``load_model(DIR)`` rebuilds the network from it (no pickled module);
* ``state.pt`` -- optimizer, scheduler, step, epoch and RNG state, plain tensors and numbers:
  loadable with ``torch.load(weights_only=True)``; ``--resume`` continues from it.

``--checkpoint pretrained`` (or ``pretrained:<name>``) names a checkpoint shipped inside the
package, ``matcher/pretrained/<name>/`` (``DEFAULT_PRETRAINED`` for plain ``pretrained``; each
with its ``MODEL_CARD.md``); ``resolve_checkpoint`` maps the name to that folder, and every
reader below calls it, so each command that takes a checkpoint takes the name. Commands resolve
their checkpoint once, as a :class:`Checkpoint` (folder, config, sha256, input size, the model
loaded once), and pass that object down.

Files are written to ``*.tmp`` and renamed, so an interrupt never leaves a half-written file;
``checkpoint.json`` (step, epoch, batch and the sha256 of the three files) is written and
renamed last, so a kill between two renames (weights of step N, state of step N - k) is detected:
``verify`` (called by ``--resume``) refuses such a run, naming the files. A run without the
manifest (written before it existed) still resumes, with a warning, unless the steps its files
record disagree. ``load_model`` checks the weights against the manifest where there is one (a
file corrupted or replaced after its save is refused; the shipped checkpoints have none).
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from matcher.nets.models import build_model
from template_bank import SCHEMA_VERSION
from template_bank.h5util import sha256_file


class CheckpointError(ValueError):
    pass


PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"
DEFAULT_PRETRAINED = "lite0-occlusion"


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints shipped in ``matcher/pretrained``."""
    if not PRETRAINED_DIR.is_dir():
        return []
    return sorted(p.name for p in PRETRAINED_DIR.iterdir()
                  if (p / "model.safetensors").is_file() and (p / "config.json").is_file())


def resolve_checkpoint(spec: str | os.PathLike) -> Path:
    """A run directory, or the folder of ``pretrained`` / ``pretrained:<name>``."""
    text = str(spec)
    if text != "pretrained" and not text.startswith("pretrained:"):
        return Path(spec)
    name = text.split(":", 1)[1] if ":" in text else DEFAULT_PRETRAINED
    folder = PRETRAINED_DIR / name
    if name not in shipped_checkpoints():
        raise CheckpointError(f"--checkpoint {text}: no shipped checkpoint {name!r} in "
                              f"{PRETRAINED_DIR} (shipped: {shipped_checkpoints() or 'none'})")
    return folder


MANIFEST = "checkpoint.json"
# what a checkpoint folder holds (a shipped one also its model card)
RUN_FILES = ("model.safetensors", "config.json", "state.pt", MANIFEST, "MODEL_CARD.md")


def _atomic(path: Path, write) -> str:
    """Write through ``*.tmp`` + rename; returns the sha256 of what was written."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    sha = sha256_file(tmp)
    os.replace(tmp, path)
    return sha


@contextlib.contextmanager
def _sigint_after():
    """Hold a SIGINT until the block is done: Ctrl-C during a save would otherwise leave files
    of two steps, which ``verify`` refuses (the run could not resume)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *a: caught.append(a))
    try:
        yield
    finally:  # None: a handler not set from Python; restore Python's default then
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
    if caught:
        raise KeyboardInterrupt


def save(out: str | os.PathLike, model: torch.nn.Module, record: dict,
         state: dict | None = None) -> None:
    with _sigint_after():
        _save(Path(out), model, record, state)


def _save(out: Path, model: torch.nn.Module, record: dict, state: dict | None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    where = {k: record.get(k, 0) for k in ("step", "epoch", "batch")}
    meta = {"model": model.config["name"], "schema_version": SCHEMA_VERSION,
            **{k: str(v) for k, v in where.items()}}
    files = {"model.safetensors": _atomic(out / "model.safetensors",
                                          lambda p: save_file(tensors, str(p), metadata=meta))}
    record = {**record, "model": model.config, "schema_version": SCHEMA_VERSION}
    files["config.json"] = _atomic(
        out / "config.json",
        lambda p: p.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n"))
    if state is not None:
        files["state.pt"] = _atomic(out / "state.pt", lambda p: torch.save(state, p))
    # Last: the manifest names the one step the files above belong to.
    _atomic(out / MANIFEST, lambda p: p.write_text(json.dumps(
        {**where, "sha256": files}, indent=1, sort_keys=True) + "\n"))


WHERE = ("step", "epoch", "batch")  # a save's position, recorded by each of its files


def _where(record: dict) -> tuple | None:
    """(step, epoch, batch) a file says it belongs to; None where it does not say."""
    return tuple(int(record.get(k, 0)) for k in WHERE) if "step" in record else None


def _weights_meta(run_dir: Path) -> dict:
    path = run_dir / "model.safetensors"
    try:
        with safe_open(str(path), "pt") as f:
            return f.metadata() or {}
    except SafetensorError as err:  # a header that does not parse: one line, naming the file
        raise CheckpointError(f"{path}: corrupted weights file ({err})") from err


_READERS = {"model.safetensors": _weights_meta, "config.json": lambda d: read_config(d),
            "state.pt": lambda d: load_state(d)}


def _steps_of(run_dir: Path, names) -> dict:
    """name -> (step, epoch, batch) that each of the files ``names`` records."""
    return {n: _where(_READERS[n](run_dir)) for n in names if n in _READERS}


def _told(steps: dict) -> str:
    """``model.safetensors (step 2), state.pt (step 1)``; epoch and batch too where the steps
    alone do not tell the files apart."""
    known = {s for s in steps.values() if s}
    full = len({s[0] for s in known}) < len(known)

    def one(s):
        return "?" if not s else f"{s[0]}, epoch {s[1]}, batch {s[2]}" if full else str(s[0])
    return ", ".join(f"{n} (step {one(s)})" for n, s in steps.items())


def read_manifest(run_dir: str | os.PathLike) -> dict | None:
    """The run's ``checkpoint.json``; None when it has none (a run saved before manifests, or a
    shipped checkpoint)."""
    path = Path(run_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except ValueError as err:
        raise CheckpointError(f"{path}: unreadable ({err})") from err
    if not isinstance(manifest, dict) or not isinstance(manifest.get("sha256", {}), dict):
        raise CheckpointError(f"{path}: unreadable (not a checkpoint manifest)")
    return manifest


def verify(run_dir: str | os.PathLike) -> str | None:
    """Check that the checkpoint files of ``run_dir`` come from one save; raise
    ``CheckpointError`` naming the files that do not. Returns a warning or None."""
    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    if manifest is None:
        return _verify_unlisted(run_dir)
    listed = manifest.get("sha256", {})
    changed = [name for name, sha in listed.items()
               if not (run_dir / name).is_file() or sha256_file(run_dir / name) != sha]
    if not changed:
        return None
    try:  # a file that does not parse raises here, naming itself: the most precise message
        steps = _steps_of(run_dir, listed)
    except OSError:
        steps = {}
    agreed = set(steps.values()) if steps and None not in steps.values() else set()
    if len(agreed) == 1 and agreed != {_where(manifest)}:
        # Killed after the files were renamed, before the manifest was: the files agree.
        return (f"{run_dir}: {MANIFEST} is older than {', '.join(changed)}, which all belong "
                f"to step {agreed.pop()[0]}: using them")
    if len(agreed) == 1:  # the step the manifest names, other bytes: changed after the save
        raise CheckpointError(f"{run_dir}: {', '.join(changed)} "
                              f"{'does' if len(changed) == 1 else 'do'} not match {MANIFEST} "
                              f"(corrupted or replaced); restore the run from a copy or start "
                              f"again")
    raise CheckpointError(f"{run_dir}: checkpoint files come from different saves: "
                          f"{_told(steps) or ', '.join(changed)}; {MANIFEST} names step "
                          f"{manifest.get('step')} and does not match {', '.join(changed)} "
                          f"(interrupted while saving); resume from a copy of an intact run or "
                          f"start again")


def _verify_unlisted(run_dir: Path) -> str:
    """A run without a manifest: only the steps its files record tell whether they belong
    together (a file that records none is taken on trust)."""
    steps = _steps_of(run_dir, [n for n in _READERS if (run_dir / n).is_file()])
    if len({s for s in steps.values() if s is not None}) > 1:
        raise CheckpointError(f"{run_dir}: checkpoint files come from different saves: "
                              f"{_told(steps)} (no {MANIFEST}: a run saved before checkpoints "
                              f"had one); resume from a copy of an intact run or start again")
    return (f"{run_dir}: no {MANIFEST} (a run saved before checkpoints had a manifest): "
            f"cannot check that model.safetensors and state.pt are of the same save beyond "
            f"the steps they record")


def read_config(run_dir: str | os.PathLike) -> dict:
    return _read_record(resolve_checkpoint(run_dir), run_dir)


def _read_record(folder: Path, label) -> dict:
    """``folder/config.json`` as a dict; errors name ``label`` (what the user gave) or the file."""
    path = folder / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{label}: no config.json (not a training run directory)")
    try:
        record = json.loads(path.read_text())
    except ValueError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(record, dict):
        raise CheckpointError(f"{path}: not a JSON object (not a checkpoint of matcher.train)")
    return record


def model_config(run_dir: str | os.PathLike) -> dict:
    """The architecture entry of a run's ``config.json`` (name, input_size, ...): every reader
    of a checkpoint's architecture goes through here (or :class:`Checkpoint`), so a config
    without it is one line."""
    folder = resolve_checkpoint(run_dir)
    return _model_entry(_read_record(folder, run_dir), folder / "config.json")


def _model_entry(record: dict, path: Path) -> dict:
    cfg = record.get("model")
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{path}: no 'model' entry (not a checkpoint of matcher.train)")
    missing = [k for k in ("name", "input_size") if k not in cfg]
    if missing:
        raise CheckpointError(f"{path}: the 'model' entry has no {', '.join(map(repr, missing))}"
                              f" (not a checkpoint of matcher.train)")
    return cfg


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A checkpoint resolved once, at a command's entry, and passed down from there.

    ``Checkpoint.resolve(spec)`` (a run directory or ``pretrained[:NAME]``; a ``Checkpoint`` is
    returned as it is) finds the folder, reads and checks ``config.json`` (schema version, the
    'model' entry) and hashes ``model.safetensors`` (checked against the run's manifest), so a
    bad checkpoint is refused before any bank is read. ``load()`` builds the network once per
    device and keeps it: every user of one command shares the same model."""

    spec: str  # as the user gave it
    path: Path  # the folder
    config: dict  # the whole config.json (read-only by convention)
    sha256: str  # of model.safetensors: what template features are keyed by
    _models: dict = field(default_factory=dict, repr=False)

    @classmethod
    def resolve(cls, spec: str | os.PathLike | Checkpoint) -> Checkpoint:
        if isinstance(spec, Checkpoint):
            return spec
        folder = resolve_checkpoint(spec)
        record = _read_record(folder, spec)
        version = str(record.get("schema_version", "?"))
        if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
            raise CheckpointError(f"{folder}: checkpoint written for template_bank schema "
                                  f"{version}, this code reads {SCHEMA_VERSION}")
        _model_entry(record, folder / "config.json")
        weights = folder / "model.safetensors"
        if not weights.is_file():
            raise CheckpointError(f"{weights}: missing (not a training run directory)")
        sha = sha256_file(weights)
        _check_weights(folder, sha)
        return cls(str(spec), folder, record, sha)

    @property
    def model_config(self) -> dict:
        """The architecture entry (name, input_size, feature_dim, ...)."""
        return dict(self.config["model"])

    @property
    def name(self) -> str:
        return str(self.config["model"]["name"])

    @property
    def input_size(self) -> int:
        """Side in px of the images the network takes."""
        return int(self.config["model"]["input_size"])

    def load(self, device: str | torch.device = "cpu", expect: str | None = None
             ) -> torch.nn.Module:
        """The network (eval mode) on ``device``, built on the first call and kept.
        ``expect``: the architecture name the caller needs; another one is refused."""
        if expect is not None and self.name != expect:
            raise CheckpointError(f"{self.path}: checkpoint is a {self.name!r} network, "
                                  f"expected {expect!r}")
        key = str(device)
        if key not in self._models:
            self._models[key] = self._build(device)
        return self._models[key]

    def _build(self, device) -> torch.nn.Module:
        cfg = self.model_config
        name = cfg.pop("name")
        model = build_model(name, imagenet=False, **cfg)  # the file's weights replace them
        path = self.path / "model.safetensors"
        try:
            weights = load_file(str(path), device=str(device))
        except SafetensorError as err:  # truncated or corrupted file: one line, no traceback
            raise CheckpointError(f"{path}: corrupted weights file ({err})") from err
        try:
            model.load_state_dict(weights)
        except RuntimeError as err:
            raise CheckpointError(f"{self.path}: weights do not fit a {name!r} network with "
                                  f"{cfg}: {str(err).splitlines()[0]}") from err
        model.checkpoint_sha256 = self.sha256  # callers need not hash again
        return model.to(device).eval()


def load_model(run_dir: str | os.PathLike, expect: str | None = None,
               map_location: str = "cpu") -> torch.nn.Module:
    """Rebuild the network of a run directory from its config and weights (eval mode), a new
    model at every call (commands resolve a :class:`Checkpoint` once and share its model).

    ``expect``: the architecture name the caller needs; another one is refused.
    """
    return Checkpoint.resolve(run_dir).load(map_location, expect)


def _check_weights(run_dir: Path, sha: str) -> None:
    """Weights whose bytes changed after their save (a header intact over corrupted data loads
    without a word) are refused; only the manifest knows their sha256."""
    manifest = read_manifest(run_dir)
    recorded = (manifest or {}).get("sha256", {}).get("model.safetensors")
    if recorded is None or recorded == sha:
        return
    if note := verify(run_dir):  # raises, unless a whole save is newer than the manifest
        print(f"warning: {note}", file=sys.stderr)


def load_state(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / "state.pt"
    if not path.is_file():
        raise CheckpointError(f"{run_dir}: no state.pt to resume from")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, ValueError, OSError, pickle.UnpicklingError) as err:
        raise CheckpointError(f"{path}: corrupted training state "
                              f"({str(err).splitlines()[0] if str(err) else type(err).__name__})"
                              ) from err
