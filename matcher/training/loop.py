"""Train the feature network with InfoNCE on (query, nearest template) pairs (paper Sec. 3.2).

Single process (CPU, or CUDA when present)::

    python -m matcher.train --templates bank.h5 --queries queries.h5 --out runs/base \\
        --dataset lm --split split1 model=base epochs=20

Several processes (DDP; gloo on CPU, NCCL on CUDA), one batch of ``batch_size`` pairs each::

    torchrun --nproc_per_node 2 -m matcher.train --templates bank.h5 --queries q.h5 --out runs/x

Resume after an interrupt (same DIR; key=value may extend the run, e.g. ``epochs=40``)::

    python -m matcher.train --templates bank.h5 --queries q.h5 --out runs/base --resume

Writes DIR/model.safetensors, DIR/config.json (resolved config + architecture + bank
checksums), DIR/state.pt (optimizer, scheduler, step, RNG; ``torch.load(weights_only=True)``)
DIR/checkpoint.json (step + sha256 of those three, written last: ``--resume`` refuses files of
different saves) and DIR/metrics.jsonl (one JSON object per log step, validation and data
summary). A DIR holding a run is refused unless ``--resume`` or ``--overwrite``. The command
line is ``matcher.training.cli``; its exit codes: 0 done, 2 bad input (file / argument / config
key named), 1 failed run, 130 interrupted.

The loop below reads top to bottom: config -> data -> model -> optimiser -> (resume) ->
epochs of (steps, validation Acc15, checkpoint). Deviations from the paper, documented: the
InfoNCE negatives are the other pairs of the same process's batch (under DDP each process keeps
its own in-batch negatives; BatchNorm statistics are per process, no SyncBN), plus with
``hard_negatives`` the neighbouring views of each positive (``training.hard_negatives``); the
triplet baseline's negative of a pair is the template of the next pair in the batch. Checkpoints are
taken at the end of every epoch, every ``checkpoint_every`` steps and when ``max_steps`` stops
a run; a resumed run continues with the same data order and augmentations (seeded by seed,
epoch and pair), so an interrupted + resumed run equals an uninterrupted one. Interrupting
between checkpoints loses the steps since the last one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from matcher import guard
from matcher.nets import checkpoint as ckpt
from matcher.nets.efficientnet_lite import TrunkCache
from matcher.nets.image_input import DataError
from matcher.nets.models import MODEL_DEFAULTS, build_model
from matcher.training.config import DEFAULTS, ConfigError
from matcher.training.hard_negatives import neighbour_views
from matcher.training.losses import info_nce, triplet_pairwise
from matcher.training.pairs import PairDataset
from matcher.training.run_dir import RunDir
from matcher.training.sampler import ObjectBatchSampler, ResumableSampler, negatives_to_ignore
from matcher.training.setup import (
    Processes,
    TrainingData,
    build_data,
    param_groups,
    resolve_config,
    start_processes,
)
from matcher.training.validation import pair_scores, validate
from template_bank import interrupt


class TrainingError(RuntimeError):
    pass


# ------------------------------------------------------------------ helpers
def lr_lambda(cfg):
    warm, step_every, gamma = cfg["warmup_iters"], cfg["lr_step_iters"], cfg["lr_gamma"]

    def f(step):
        w = min(1.0, (step + 1) / warm) if warm else 1.0
        return w * (gamma ** (step // step_every) if step_every else 1.0)
    return f



# ------------------------------------------------------------------ loader
def make_loader(data: TrainingData, cfg: dict, procs: Processes):
    """(dataset, sampler, loader, batch per process) of the training pairs."""
    torch.manual_seed(cfg["seed"])
    hard = (neighbour_views(data.index, data.pairs[:, 2], cfg["hard_negatives"],
                            cfg["hard_negative_min_deg"]) if cfg["hard_negatives"] else None)
    dataset = PairDataset(data.qbanks, data.pairs, data.index, data.input_size, cfg["augment"],
                          cfg["seed"], cfg["augment_p"], cfg["noise_std"],
                          cfg["augment_versions"], cfg["align_inplane"], hard)
    batch = min(cfg["batch_size"], len(dataset) // procs.world)
    if batch < 2:
        raise DataError(f"{len(dataset)} pairs over {procs.world} processes: fewer than 2 per "
                        f"batch")
    common = {"num_workers": cfg["workers"], "persistent_workers": cfg["workers"] > 0}
    if cfg["batch_objects"]:  # groups of pairs of one object per batch (training.sampler)
        try:
            sampler = ObjectBatchSampler(data.index.obj[data.pairs[:, 2]], batch,
                                         cfg["batch_objects"], cfg["seed"], procs.world,
                                         procs.rank)
        except ValueError as err:
            raise ConfigError(str(err)) from err
        if not len(sampler):
            raise DataError(f"{len(dataset)} pairs over {procs.world} processes: no batch")
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, **common)
        return dataset, sampler, loader, batch
    sampler = ResumableSampler(dataset, num_replicas=procs.world, rank=procs.rank, shuffle=True,
                               seed=cfg["seed"])
    sampler.batch = batch
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, sampler=sampler,
                                         drop_last=True, **common)
    return dataset, sampler, loader, batch


# ------------------------------------------------------------------ model and optimiser
@dataclass
class Learner:
    """The network (``net``: the DDP wrapper when distributed), its optimiser and position."""

    model: torch.nn.Module
    net: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    step: int = 0
    epoch0: int = 0
    batch0: int = 0  # batches of epoch0 already done (a mid-epoch save)


def _resume(learner: Learner, cfg: dict, out: Path, lr: float) -> None:
    state = ckpt.load_state(out)
    name = ckpt.model_config(out)["name"]
    if name != cfg["model"]:
        raise ckpt.CheckpointError(f"--resume: {out} holds a {name!r} network, the config "
                                   f"asks for {cfg['model']!r}")
    opt, sched = learner.opt, learner.sched
    # the resolved config's base lr of each group (param_groups), before the saved ones
    base_lrs = [g["initial_lr"] for g in opt.param_groups]
    learner.model.load_state_dict(ckpt.load_model(out).state_dict())
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    learner.step, learner.epoch0 = int(state["step"]), int(state["epoch"])
    learner.batch0 = int(state.get("batch", 0))
    # The resolved config's lr / schedule apply (a key=value override may change them).
    sched.base_lrs = base_lrs
    for g, base in zip(opt.param_groups, base_lrs, strict=True):
        g["initial_lr"] = base
        g["lr"] = base * lr_lambda(cfg)(sched.last_epoch)
    torch.set_rng_state(state["torch_rng"])


def build_learner(args, cfg: dict, procs: Processes, out: Path) -> Learner:
    """Build the network and Adam + schedule; load the run's state on ``--resume``."""
    model_cfg = {"input_size": cfg["input_size"], "feature_dim": cfg["feature_dim"],
                 "grid": cfg["grid"]}
    model = build_model(cfg["model"], **model_cfg).to(procs.device)
    if cfg["freeze_backbone"] and hasattr(model, "freeze_backbone"):
        model.freeze_backbone()  # ImageNet trunk fixed (matcher.nets.efficientnet_lite)
    if (cfg["trunk_cache_gb"] or cfg["trunk_cache_file"]) and not getattr(model, "frozen", False):
        raise ConfigError(f"trunk_cache_gb / trunk_cache_file: model={cfg['model']} has no "
                          f"frozen trunk to cache (lite0* models with freeze_backbone=true)")
    if cfg["trunk_cache_file"] and not cfg["trunk_cache_gb"]:
        raise ConfigError("trunk_cache_file needs trunk_cache_gb > 0 (the cache's size)")
    if cfg["trunk_cache_gb"]:
        model.trunk_cache = TrunkCache(int(cfg["trunk_cache_gb"] * 2**30))
        if cfg["trunk_cache_file"]:
            model.trunk_cache.load(cfg["trunk_cache_file"], model.trunk_digest())
    trained = [p for p in model.parameters() if p.requires_grad]
    if not trained and cfg["epochs"] > 0:
        raise ConfigError(f"model={cfg['model']}: nothing to train (no parameter learns); "
                          f"evaluate it with epochs=0")
    lr = cfg["lr"] or MODEL_DEFAULTS[cfg["model"]]["lr"]
    groups = (param_groups(model, lr, cfg["backbone_lr_scale"]) if trained
              else [{"params": list(model.parameters()), "lr": lr}])  # epochs=0: unused
    opt = torch.optim.Adam(groups, lr=lr, weight_decay=cfg["weight_decay"])
    learner = Learner(model, model, opt, torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg)))
    if args.resume:
        _resume(learner, cfg, out, lr)
    if procs.distributed:
        learner.net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[procs.device.index] if procs.want_cuda else None)
    return learner


def save_trunk_cache(model, cfg: dict, procs: Processes) -> None:
    """Keep the frozen trunk's cached outputs in ``trunk_cache_file`` (rank 0)."""
    cache = getattr(model, "trunk_cache", None)
    if procs.master and cache is not None and cfg["trunk_cache_file"]:
        cache.save(cfg["trunk_cache_file"], model.trunk_digest())


# ------------------------------------------------------------------ the epoch loop
def _train_step(learner: Learner, cfg: dict, device, batch, index, epoch: int, out: Path):
    """One optimiser step on a batch of (query, template, mask, template id); the loss."""
    q, t, tmask, tids = batch[:4]
    cols = tids
    if len(batch) > 4:  # hard negatives: (B, k, ...) appended after the pairs' templates
        himg, hmask, hids = batch[4:]
        t, tmask = torch.cat([t, himg.flatten(0, 1)]), torch.cat([tmask, hmask.flatten(0, 1)])
        cols = torch.cat([tids, hids.flatten()])
    q, t, tmask = q.to(device), t.to(device), tmask.to(device)
    # bf16 autocast (cfg "amp"): about 2x faster convolutions on CPUs with AVX512-BF16
    # and on CUDA; weights, optimiser and the similarity / loss stay float32.
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(cfg["amp"])):
        feats = learner.net(torch.cat([q, t]))
    feats = feats.float()
    fq, ft = feats[:len(q)], feats[len(q):]
    if cfg["loss"] == "triplet":
        loss = triplet_pairwise(fq, ft[:len(q)], ft[:len(q)].roll(1, 0), cfg["triplet_margin"])
    else:
        ignore = negatives_to_ignore(tids, index.obj, index.view_dir, cfg["negative_min_deg"],
                                     cols)
        loss = info_nce(pair_scores(learner.model, fq, ft, tmask, cfg), cfg["tau"],
                        cfg["exclude_positive"], None if ignore is None else ignore.to(device))
    if not torch.isfinite(loss):
        raise TrainingError(f"loss is {loss.item()} at step {learner.step} (epoch {epoch + 1}): "
                            f"stopped; {out} keeps the last good checkpoint (lower lr?)")
    learner.opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg["grad_clip"]:
        torch.nn.utils.clip_grad_norm_(learner.model.parameters(), cfg["grad_clip"])
    learner.opt.step()
    learner.sched.step()
    learner.step += 1
    return loss.item()


def _one_epoch(learner, cfg, procs, loader, index, run_dir, epoch, done_batches):
    """Train over the epoch's batches; (batches done, pairs seen, losses, t0, stopped)."""
    from tqdm import tqdm

    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg['epochs']}",
               disable=not (procs.master and cfg["progress"]), leave=False)
    t0, seen, losses = time.perf_counter(), 0, []
    for pairs in bar:
        # a Ctrl-C that a weakref callback swallowed (h5py, torch) was recorded: stop here
        interrupt.check()
        losses.append(_train_step(learner, cfg, procs.device, pairs, index, epoch, run_dir.out))
        seen += len(pairs[0]) * procs.world
        done_batches += 1
        step = learner.step
        rate = seen / max(time.perf_counter() - t0, 1e-9)
        bar.set_postfix(loss=f"{losses[-1]:.4f}", pairs_s=f"{rate:.0f}")
        if procs.master and step % cfg["log_every"] == 0:
            rec = {"kind": "train", "step": step, "epoch": epoch + 1,
                   "loss": float(np.mean(losses[-cfg["log_every"]:])),
                   "lr": learner.sched.get_last_lr()[0], "pairs_per_s": rate}
            run_dir.log(rec)
            if run_dir.writer:
                run_dir.writer.add_scalar("loss", rec["loss"], step)
        if cfg["max_steps"] is not None and step >= cfg["max_steps"]:
            return done_batches, seen, losses, t0, True
        if cfg["checkpoint_every"] and step % cfg["checkpoint_every"] == 0:
            run_dir.save_checkpoint(learner, epoch, done_batches)
    return done_batches, seen, losses, t0, False


def train_epochs(learner, cfg, procs, data, sampler, loader, batch, run_dir) -> None:
    """Epochs of (steps, validation Acc15, checkpoint) until ``epochs`` or ``max_steps``."""
    dataset = loader.dataset
    done = cfg["max_steps"] is not None and learner.step >= cfg["max_steps"]
    epoch, batch0 = learner.epoch0, learner.batch0
    while epoch < cfg["epochs"] and not done:
        sampler.set_epoch(epoch)
        dataset.set_epoch(epoch)
        sampler.skip_batches = batch0  # resumed mid-epoch: the same order, minus what was done
        done_batches, seen, losses, t0, done = _one_epoch(learner, cfg, procs, loader,
                                                          data.index, run_dir, epoch, batch0)
        batch0 = 0
        if done_batches < len(loader):  # stopped mid-epoch (max_steps): resumable from here
            run_dir.save_checkpoint(learner, epoch, done_batches)
            break
        epoch += 1
        if procs.master:
            rec = {"kind": "epoch", "epoch": epoch, "step": learner.step,
                   "loss": float(np.mean(losses)) if losses else math.nan,
                   "pairs_per_s": seen / max(time.perf_counter() - t0, 1e-9)}
            if data.do_val and (epoch % cfg["val_every_epochs"] == 0 or done
                                or epoch == cfg["epochs"]):
                rec.update(validate(learner.model, data.index, data.val, cfg, procs.device))
                if run_dir.writer:
                    run_dir.writer.add_scalar("acc15", rec["acc15"], learner.step)
            run_dir.log(rec)
            run_dir.save_best(rec, learner)
        run_dir.save_checkpoint(learner, epoch)
        save_trunk_cache(learner.model, cfg, procs)
        if procs.distributed:
            dist.barrier()


# ------------------------------------------------------------------ the run
def run(args) -> int:
    """A training run, in its steps: config, processes, data and pairs, model (or resume),
    run directory, the epoch loop (with validation and checkpoints)."""
    out = Path(args.out)
    guard.check_run_out(out, args.resume, args.overwrite)  # a trained model is never replaced
    cfg = resolve_config(args, out)
    procs = start_processes(cfg)
    data = build_data(args, cfg)
    _, sampler, loader, batch = make_loader(data, cfg, procs)
    learner = build_learner(args, cfg, procs, out)
    run_dir = RunDir(args, cfg, procs, out)
    run_dir.start(args, data, procs, batch)
    if procs.master and data.do_val and not args.resume:
        rec = {"kind": "val", "epoch": 0, "step": 0,
               **validate(learner.model, data.index, data.val, cfg, procs.device)}
        run_dir.log(rec)
        run_dir.save_best(rec, learner)
        save_trunk_cache(learner.model, cfg, procs)
    train_epochs(learner, cfg, procs, data, sampler, loader, batch, run_dir)
    run_dir.close()
    if procs.distributed:
        dist.destroy_process_group()
    return 0


__all__ = ["DEFAULTS", "TrainingError", "run"]
