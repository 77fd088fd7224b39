"""The first steps of a training run: resolve the config, start the processes, build the data.

Each step is one function :func:`matcher.training.loop.run` calls in order; each raises
``ConfigError`` / ``DataError`` / ``CheckpointError`` (exit 2) before any training step runs.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from matcher.data.template_table import TemplateTable
from matcher.evaluation.seen_checks import purpose_of
from matcher.nets import checkpoint as ckpt
from matcher.nets.image_input import DataError, check_size
from matcher.nets.models import MODEL_DEFAULTS, MODELS
from matcher.training.config import ConfigError, resolve
from matcher.training.config import check as check_config
from matcher.training.pairs import pair_queries, template_table
from matcher.training.run_dir import check_resume_banks
from template_bank import Bank, BankError


# ------------------------------------------------------------------ config
def resolve_config(args, out: Path) -> dict:
    """Defaults <- ``--config`` <- (resume: the run's own config) <- key=value, checked."""
    config_file = args.config
    if args.resume:
        if not (out / "state.pt").is_file():
            raise ckpt.CheckpointError(f"--resume: {out} has no state.pt (nothing to resume)")
        ckpt.model_config(out)  # a checkpoint of matcher.train at all, before its files' steps
        if note := ckpt.verify(out):  # weights and state of one save, or refused
            print(f"warning: {note}", file=sys.stderr)
        check_resume_banks(args, ckpt.read_config(out))
        config_file = str(out / "config.json")
    cfg = resolve(config_file, args.overrides)
    check_config(cfg)
    for key in ("dataset", "split"):
        if getattr(args, key):
            cfg[key] = getattr(args, key)
    if cfg["model"] not in MODELS:
        raise ConfigError(f"model={cfg['model']!r} unknown; known: {sorted(MODELS)}")
    if bool(cfg["dataset"]) != bool(cfg["split"]):
        raise ConfigError("--dataset and --split go together")
    if cfg["loss"] not in ("infonce", "triplet") or cfg["score"] not in ("sim", "sim_star"):
        raise ConfigError(f"loss must be infonce|triplet and score sim|sim_star, got "
                          f"{cfg['loss']!r}, {cfg['score']!r}")
    if cfg["loss"] == "triplet" and not cfg["model"].endswith("-global"):
        raise ConfigError("loss=triplet is the global baseline's loss: use a *-global model")
    if cfg["loss"] == "triplet" and cfg["hard_negatives"]:
        raise ConfigError("hard_negatives are InfoNCE negatives: loss=triplet has none")
    return cfg


# ------------------------------------------------------------------ processes and device
@dataclass
class Processes:
    """This process's place in a (possibly distributed) run and its device."""

    distributed: bool
    rank: int
    world: int
    device: torch.device
    want_cuda: bool

    @property
    def master(self) -> bool:
        return self.rank == 0


def start_processes(cfg: dict) -> Processes:
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    want_cuda = cfg["device"] == "cuda" or (cfg["device"] == "auto" and torch.cuda.is_available())
    if cfg["device"] == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device=cuda but no CUDA device is available")
    if distributed:
        dist.init_process_group("nccl" if want_cuda else "gloo")
    rank = dist.get_rank() if distributed else 0
    world = dist.get_world_size() if distributed else 1
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(f"cuda:{local}" if want_cuda else "cpu")
    if want_cuda:
        torch.cuda.set_device(device)
    return Processes(distributed, rank, world, device, want_cuda)


# ------------------------------------------------------------------ data and pairs
@dataclass
class TrainingData:
    """The template table, the training pairs and the validation set of a run."""

    index: TemplateTable
    qbanks: list[Bank]
    pairs: np.ndarray  # (P, 3): query bank, query row, template id
    counts: dict
    input_size: int
    train_objs: list[int]
    pair_objs: list[int]
    val: dict
    val_t_objs: list[int]
    do_val: bool


def open_banks(paths) -> list[Bank]:
    banks = []
    for p in paths:
        try:
            banks.append(Bank(p))
        except (OSError, BankError) as err:
            raise DataError(f"cannot read bank {p}: {err}") from err
    return banks


def _objects_of(banks) -> list[int]:
    return sorted({int(o) for b in banks for o in np.unique(b.read("obj_id"))})


def _open_inputs(args):
    tbanks = open_banks(args.templates)
    qbanks = open_banks(args.queries)
    for b in qbanks:  # test sets (matcher.prepare, render --test-set) are never trained on
        if purpose_of(b) == "test":
            raise DataError(f"{b.path} is a test set (made by {b.producer or '?'}): it can "
                            f"be evaluated, not trained on")
    vbanks = open_banks(args.val_queries)
    for b in vbanks:
        if purpose_of(b) == "test":
            print(f"warning: --val-queries {b.path} is a test set: choices made on it (epochs, "
                  f"checkpoint) are choices made on test data", file=sys.stderr)
    vtbanks = open_banks(args.val_templates)
    return tbanks, qbanks, vbanks, vtbanks


def _split_objects(cfg, index: TemplateTable, t_objs, held) -> tuple[list[int], list[int]]:
    """(training objects, validation objects): the dataset's split, else the banks'."""
    train_objs = sorted(set(index.obj.tolist()))
    val_objs: list[int] = list(held)
    if cfg["dataset"]:
        from posekit.datasets import load_dataset_def

        ddef = load_dataset_def(cfg["dataset"])
        val_objs = [o for o in ddef.unseen(cfg["split"]) if o in set(train_objs)]
        train_objs = [o for o in ddef.seen(cfg["split"]) if o in set(train_objs)]
    else:
        train_objs = [o for o in train_objs if o in set(t_objs)]
    if not train_objs:
        raise DataError(f"no training objects: the template banks hold objects "
                        f"{sorted(set(index.obj.tolist()))}, none of them seen objects of "
                        f"{cfg['dataset']}/{cfg['split']}")
    return train_objs, val_objs


def _collect_pairs(args, cfg, qbanks, index, train_objs, val_objs, vbanks):
    """(pairs, counts, validation rows split off the queries)."""
    tpaths = [str(Path(p).resolve()) for p in args.templates]
    pairs, counts = [], {"queries": 0, "no_object": 0, "no_positive": 0, "pairs": 0}
    val_rows = []
    rng = np.random.default_rng(cfg["seed"])
    for qi, qb in enumerate(qbanks):
        q_obj = qb.read("obj_id").astype(np.int64)
        rows = np.flatnonzero(np.isin(q_obj, train_objs))
        if cfg["val_fraction"] and not val_objs and not vbanks:
            rows = rng.permutation(rows)
            k = int(round(len(rows) * cfg["val_fraction"]))
            val_rows.append((qb, np.sort(rows[:k])))
            rows = np.sort(rows[k:])
        if val_objs:
            val_rows.append((qb, np.flatnonzero(np.isin(q_obj, val_objs))))
        self_bank = None
        if qb.kind == "templates":
            rp = str(Path(qb.path).resolve())
            self_bank = tpaths.index(rp) if rp in tpaths else None
        kept, pos, c = pair_queries(qb, index, rows, cfg["max_positive_deg"], self_bank)
        pairs.append(np.stack([np.full(len(kept), qi), kept, pos], 1))
        # queries whose object has no template in any bank never reach pair_queries: count them
        c["no_object"] += int((~np.isin(q_obj, index.obj)).sum())
        counts = {k: counts[k] + c[k] for k in counts}
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 3), np.int64)
    if len(pairs) < 2:
        raise DataError(f"no usable training pairs ({counts['queries']} queries of the "
                        f"training objects {train_objs}, {counts['no_positive']} without a "
                        f"template within {cfg['max_positive_deg']} deg; "
                        f"{counts['no_object']} queries of the files have no template of their "
                        f"object in the banks)")
    return pairs, counts, val_rows


def build_data(args, cfg: dict) -> TrainingData:
    """Open the banks, check sizes, choose the objects, pair the queries, set validation apart."""
    tbanks, qbanks, vbanks, vtbanks = _open_inputs(args)
    t_objs, held = _objects_of(tbanks), _objects_of(vtbanks)
    if set(t_objs) & set(held):
        raise DataError(f"objects {sorted(set(t_objs) & set(held))} are in both --templates "
                        f"and --val-templates: validation objects must be apart from training")
    index = template_table(tbanks + vtbanks)  # validation templates last: ids of tbanks keep
    input_size = int(cfg["input_size"] or MODEL_DEFAULTS[cfg["model"]]["input_size"])
    for b in tbanks + qbanks + vbanks + vtbanks:
        check_size(b, input_size, cfg["resize"])
    train_objs, val_objs = _split_objects(cfg, index, t_objs, held)
    pairs, counts, val_rows = _collect_pairs(args, cfg, qbanks, index, train_objs, val_objs,
                                             vbanks)
    pair_objs = sorted({int(o) for o in index.obj[pairs[:, 2]]})
    for vb in vbanks:
        val_rows.append((vb, np.flatnonzero(np.isin(vb.read("obj_id"), val_objs or
                                                    sorted(set(index.obj.tolist()))))))
    val_rows = [(b, r[:cfg["max_val_queries"]]) for b, r in val_rows if len(r)]
    val_t_objs = val_objs or sorted({int(o) for b, r in val_rows
                                     for o in b.read("obj_id")[r]})
    val = {"queries": val_rows, "templates": index.select(val_t_objs)}
    do_val = bool(val_rows) and len(val["templates"]) > 0 and cfg["val_every_epochs"] > 0
    return TrainingData(index, qbanks, pairs, counts, input_size, train_objs, pair_objs, val,
                        val_t_objs, do_val)


# ------------------------------------------------------------------ optimiser groups
def param_groups(model: torch.nn.Module, lr: float, backbone_scale: float) -> list[dict]:
    """Adam parameter groups: the head (and every non-trunk weight) at ``lr``; trunk weights
    that learn (``lite0-ft16``'s stride-16 blocks) at ``lr * backbone_scale``: pretrained
    weights move less than a new head (the paper's ResNet50 is fine-tuned at 1e-4)."""
    trunk = {id(p) for p in getattr(model, "trunk", torch.nn.Module()).parameters()}
    learn = [p for p in model.parameters() if p.requires_grad]
    head = [p for p in learn if id(p) not in trunk]
    tuned = [p for p in learn if id(p) in trunk]
    groups = [{"params": head, "lr": lr}]
    if tuned:
        groups.append({"params": tuned, "lr": lr * backbone_scale})
    return groups
