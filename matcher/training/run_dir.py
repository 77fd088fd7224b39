"""What a training run writes (``matcher.training.loop``): metrics.jsonl, TensorBoard, the
checkpoint after every epoch (and mid-epoch saves) and ``DIR/best``, the checkpoint of the best
validation Acc15 (the one chosen on the validation objects)."""

from __future__ import annotations

import errno
import functools
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from matcher import guard
from matcher.nets import checkpoint as ckpt
from template_bank.h5util import check_space

if TYPE_CHECKING:
    from matcher.training.loop import Learner
    from matcher.training.setup import Processes, TrainingData


# option -> the key of config.json that records its banks' checksums, {path: sha256}
BANK_OPTIONS = {"templates": "banks", "queries": "queries", "val_templates": "val_templates",
                "val_queries": "val_queries"}


@functools.lru_cache(maxsize=64)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    return ckpt.sha256_file(path)


def bank_sha256(path: str) -> str:
    """sha256 of a bank, computed once per run (the resume check and every save use it)."""
    st = Path(path).stat()
    return _sha256(str(path), st.st_size, st.st_mtime_ns)


def bank_record(args) -> dict:
    """{config key: {path: sha256}} of the run's banks, as every checkpoint records them."""
    return {key: {p: bank_sha256(p) for p in getattr(args, opt)}
            for opt, key in BANK_OPTIONS.items()}


def check_resume_banks(args, record: dict) -> None:
    """``--resume`` with other banks would train on them and config.json would forget the
    first ones' objects: refused, naming both (compared by content, so a moved bank is fine)."""
    given = bank_record(args)
    for opt, key in BANK_OPTIONS.items():
        if key not in record:  # a run saved before the checksums were recorded
            continue
        if sorted(record[key].values()) != sorted(given[key].values()):
            flag = "--" + opt.replace("_", "-")
            raise ckpt.CheckpointError(
                f"--resume: {flag} {' '.join(given[key]) or '(none)'} are not the banks the "
                f"run in {args.out} was trained on ({' '.join(record[key]) or 'none'}, by "
                f"sha256); resume with those, or start a new run in another --out")


def save_checked(out: Path, model, record: dict, state: dict | None = None) -> None:
    """``ckpt.save`` that a full disk stops with one line (DiskFullError, exit 1), leaving no
    ``*.tmp`` file; the previous checkpoint stays whole (its files are replaced by renames).
    Weights, and the state's Adam moments (two more copies), are checked for room first."""
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    out.mkdir(parents=True, exist_ok=True)
    try:
        check_space(out / "model.safetensors", weights * (3 if state is not None else 1))
        ckpt.save(out, model, record, state)
    except (OSError, RuntimeError) as err:  # torch.save reports ENOSPC as a RuntimeError
        for tmp in out.glob("*.tmp"):
            tmp.unlink(missing_ok=True)
        if not (isinstance(err, OSError) and err.errno != errno.ENOSPC):
            check_space(out / "model.safetensors", weights * 3)  # disk full: say so, by name
        raise


def log_line(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _best_so_far(out: Path) -> float:
    """Validation Acc15 of DIR/best (a resumed run keeps choosing against it)."""
    try:
        return float(ckpt.read_config(out / "best").get("val_acc15", -1.0))
    except (ckpt.CheckpointError, OSError, ValueError):
        return -1.0


class RunDir:
    """What a run writes: metrics.jsonl, TensorBoard, the checkpoint and DIR/best."""

    def __init__(self, args, cfg: dict, procs: Processes, out: Path):
        self.out, self.cfg, self.master = out, cfg, procs.master
        self.metrics = out / "metrics.jsonl"
        self.writer = None
        self.record: dict = {}
        self.best = _best_so_far(out) if args.resume else -1.0

    def start(self, args, data: TrainingData, procs: Processes, batch: int) -> None:
        """Clear an overwritten run, log the data summary, record what every save carries."""
        cfg, out = self.cfg, self.out
        val_objects = data.val_t_objs if data.do_val else []
        if self.master:
            out.mkdir(parents=True, exist_ok=True)
            if args.overwrite:  # checked at the start; the inputs are good, the old run goes
                guard.clear_run(out)
            if not args.resume and self.metrics.exists():
                self.metrics.unlink()
            self.log({"kind": "data", **data.counts, "train_objects": data.train_objs,
                      "pair_objects": data.pair_objs, "val_objects": val_objects,
                      "world": procs.world, "batch_per_process": batch})
            if data.counts["no_positive"]:
                print(f"warning: {data.counts['no_positive']} queries have no template within "
                      f"{cfg['max_positive_deg']} deg: dropped", file=sys.stderr)
            if cfg["tensorboard"]:
                try:
                    from torch.utils.tensorboard import SummaryWriter
                    self.writer = SummaryWriter(str(out / "tb"))
                except ImportError:
                    self.writer = None
        # the objects that formed training pairs: matcher.eval warns when it evaluates one
        self.record = {"train": cfg, "world": procs.world, "pair_objects": data.pair_objs,
                       "val_objects": val_objects}
        if self.master:  # checksums of the training banks, recorded with every checkpoint
            self.record.update(bank_record(args))

    def log(self, rec: dict) -> None:
        log_line(self.metrics, rec)

    def save_best(self, rec: dict, learner: Learner) -> None:
        """The checkpoint chosen on the validation objects: DIR/best."""
        if self.master and self.cfg["keep_best"] and rec.get("acc15", -1.0) > self.best:
            self.best = rec["acc15"]
            save_checked(self.out / "best", learner.model,
                         {**self.record, "step": learner.step, "epoch": rec["epoch"],
                          "val_acc15": self.best})

    def save_checkpoint(self, learner: Learner, epoch: int, batch_in_epoch: int = 0) -> None:
        if self.master:
            step = learner.step
            save_checked(self.out, learner.model,
                         {**self.record, "step": step, "epoch": epoch, "batch": batch_in_epoch},
                      {"optimizer": learner.opt.state_dict(),
                       "scheduler": learner.sched.state_dict(), "step": step, "epoch": epoch,
                          "batch": batch_in_epoch, "torch_rng": torch.get_rng_state()})

    def close(self) -> None:
        if self.writer:
            self.writer.close()
