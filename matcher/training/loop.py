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
summary). A DIR holding a run is refused unless ``--resume`` or ``--overwrite``. Exit codes: 0
done, 2 bad input (file / argument / config key named), 1 failed run, 130 interrupted.

The loop below reads top to bottom: config -> data -> model -> optimiser -> (resume) ->
epochs of (steps, validation Acc15, checkpoint). Deviations from the paper, documented: the
InfoNCE negatives are the other pairs of the same process's batch (under DDP each process keeps
its own in-batch negatives; BatchNorm statistics are per process, no SyncBN); the triplet
baseline's negative of a pair is the template of the next pair in the batch. Checkpoints are
taken at the end of every epoch, every ``checkpoint_every`` steps and when ``max_steps`` stops
a run; a resumed run continues with the same data order and augmentations (seeded by seed,
epoch and pair), so an interrupted + resumed run equals an uninterrupted one. Interrupting
between checkpoints loses the steps since the last one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

from matcher import guard
from matcher.evaluation.seen_checks import purpose_of
from matcher.nets import checkpoint as ckpt
from matcher.nets.image_input import DataError, check_size, fit, to_tensor
from matcher.nets.models import MODEL_DEFAULTS, MODELS, build_model
from matcher.search.similarity import grid_mask, sim, sim_star
from matcher.training.config import DEFAULTS, ConfigError, describe, resolve
from matcher.training.config import check as check_config
from matcher.training.losses import info_nce, triplet_pairwise
from matcher.training.pairs import PairDataset, TemplateDataset, TemplateIndex, pair_queries
from template_bank import Bank, BankError
from template_bank.pose_error import view_error_sym_deg


class TrainingError(RuntimeError):
    pass


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m matcher.train", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=describe())
    p.add_argument("--templates", nargs="+", required=True, metavar="BANK.h5",
                   help="template bank(s) (kind templates)")
    p.add_argument("--queries", nargs="+", required=True, metavar="QUERIES.h5",
                   help="query set(s) (kind queries) or template banks (self-pairs)")
    p.add_argument("--val-queries", nargs="+", default=[], metavar="QUERIES.h5",
                   help="held-out query set(s) for validation (default: the unseen objects of "
                        "--dataset/--split, or val_fraction of the queries)")
    p.add_argument("--val-templates", nargs="+", default=[], metavar="BANK.h5",
                   help="template bank(s) of the validation objects: searched by validation "
                        "only, never paired for training (their objects must not be in "
                        "--templates)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory")
    p.add_argument("--config", metavar="FILE.json", help="JSON config (keys as below)")
    p.add_argument("--dataset", help="dataset definition (datasets/<name>.json), e.g. lm")
    p.add_argument("--split", help="split of --dataset: seen objects train, unseen validate")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true",
                   help="start again over the run in --out (its checkpoint and metrics go)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    argv = list(sys.argv[1:] if argv is None else argv)
    # key=value tokens may appear anywhere (also after a multi-file option such as --queries).
    pairs = [a for a in argv if re.match(r"^[A-Za-z_][A-Za-z0-9_]*=", a)]
    args = p.parse_args([a for a in argv if a not in pairs])
    args.overrides = args.overrides + pairs
    return args


# ------------------------------------------------------------------ helpers
class ResumableSampler(torch.utils.data.DistributedSampler):
    """DistributedSampler (deterministic order per epoch and seed) that can skip the samples
    of the batches already done when a run resumes mid-epoch."""

    skip = 0

    def __iter__(self):
        order = list(super().__iter__())
        skip, self.skip = self.skip, 0
        return iter(order[skip:])


def log_line(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def pair_scores(model, feats_q, feats_t, masks, cfg) -> torch.Tensor:
    """(B, B) scores: masked local similarity (Sim / Sim*) or cosine of global descriptors."""
    if model.is_global:
        return F.normalize(feats_q, dim=1) @ F.normalize(feats_t, dim=1).T
    grid = grid_mask(masks, tuple(feats_t.shape[-2:]))
    if cfg["score"] == "sim_star":
        return sim_star(feats_q, feats_t, grid)
    return sim(feats_q, feats_t, grid)


def lr_lambda(cfg):
    warm, step_every, gamma = cfg["warmup_iters"], cfg["lr_step_iters"], cfg["lr_gamma"]

    def f(step):
        w = min(1.0, (step + 1) / warm) if warm else 1.0
        return w * (gamma ** (step // step_every) if step_every else 1.0)
    return f


@torch.no_grad()
def validate(model, index, val, cfg, device, batch=64) -> dict:
    """Acc15: top-1 template over all templates of the validation objects; correct when the
    object is right and the (symmetry-aware) view angle is below 15 deg."""
    model.eval()
    size = model.input_size
    tids = val["templates"]
    t_feats, t_masks = [], []
    loader = torch.utils.data.DataLoader(TemplateDataset(index, tids, size), batch_size=batch)
    for img, mask in loader:
        t_feats.append(model(img.to(device)))
        t_masks.append(mask.to(device))
    tf = torch.cat(t_feats)
    tm = torch.cat(t_masks)
    correct, n = 0, 0
    for qb, rows in val["queries"]:
        obj = qb.read("obj_id").astype(np.int64)
        dirs = qb.read("view_dir")
        for start in range(0, len(rows), batch):
            r = rows[start:start + batch]
            imgs = torch.stack([fit(to_tensor(qb.read("rgb", int(i))), size) for i in r])
            qf = model(imgs.to(device))
            scores = pair_scores(model, qf, tf, tm, cfg)
            best = tids[scores.argmax(1).cpu().numpy()]
            for i, t in zip(r, best, strict=True):
                ok = index.obj[t] == obj[i]
                if ok:
                    err = view_error_sym_deg(index.dirs[t], dirs[i], index.symmetry.get(obj[i]))
                    ok = float(err) < 15.0
                correct += int(ok)
                n += 1
    model.train()
    return {"acc15": correct / max(n, 1), "val_queries": n, "val_templates": int(len(tids))}


def _objects_of(banks) -> list[int]:
    return sorted({int(o) for b in banks for o in np.unique(b.read("obj_id"))})


def _best_so_far(out: Path) -> float:
    """Validation Acc15 of DIR/best (a resumed run keeps choosing against it)."""
    try:
        return float(ckpt.read_config(out / "best").get("val_acc15", -1.0))
    except (ckpt.CheckpointError, OSError, ValueError):
        return -1.0


def open_banks(paths) -> list[Bank]:
    banks = []
    for p in paths:
        try:
            banks.append(Bank(p))
        except (OSError, BankError) as err:
            raise DataError(f"cannot read bank {p}: {err}") from err
    return banks


# ------------------------------------------------------------------ the run
def run(args) -> int:
    out = Path(args.out)
    guard.check_run_out(out, args.resume, args.overwrite)  # a trained model is never replaced
    # ---- config: defaults <- --config <- (resume: the run's own config) <- key=value
    config_file = args.config
    if args.resume:
        if not (out / "state.pt").is_file():
            raise ckpt.CheckpointError(f"--resume: {out} has no state.pt (nothing to resume)")
        if note := ckpt.verify(out):  # weights and state of one save, or refused
            print(f"warning: {note}", file=sys.stderr)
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

    # ---- processes and device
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
    amp = bool(cfg["amp"])
    master = rank == 0

    # ---- data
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
    t_objs, held = _objects_of(tbanks), _objects_of(vtbanks)
    if set(t_objs) & set(held):
        raise DataError(f"objects {sorted(set(t_objs) & set(held))} are in both --templates "
                        f"and --val-templates: validation objects must be apart from training")
    index = TemplateIndex.build(tbanks + vtbanks)  # validation templates last: ids of tbanks keep
    model_cfg = {"input_size": cfg["input_size"], "feature_dim": cfg["feature_dim"],
                 "grid": cfg["grid"]}
    input_size = int(cfg["input_size"] or MODEL_DEFAULTS[cfg["model"]]["input_size"])
    for b in tbanks + qbanks + vbanks + vtbanks:
        check_size(b, input_size, cfg["resize"])
    train_objs = sorted(set(index.obj.tolist()))
    val_objs: list[int] = list(held)
    if cfg["dataset"]:
        from template_bank.dataset_defs import load_dataset_def

        ddef = load_dataset_def(cfg["dataset"])
        val_objs = [o for o in ddef.unseen(cfg["split"]) if o in set(train_objs)]
        train_objs = [o for o in ddef.seen(cfg["split"]) if o in set(train_objs)]
    else:
        train_objs = [o for o in train_objs if o in set(t_objs)]
    if not train_objs:
        raise DataError(f"no training objects: the template banks hold objects "
                        f"{sorted(set(index.obj.tolist()))}, none of them seen objects of "
                        f"{cfg['dataset']}/{cfg['split']}")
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
        counts = {k: counts[k] + c[k] for k in counts}
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 3), np.int64)
    pair_objs = sorted({int(o) for o in index.obj[pairs[:, 2]]})
    if len(pairs) < 2:
        raise DataError(f"no usable training pairs ({counts['queries']} queries of the "
                        f"training objects {train_objs}, {counts['no_object']} without "
                        f"templates of their object, {counts['no_positive']} without a "
                        f"template within {cfg['max_positive_deg']} deg)")
    for vb in vbanks:
        val_rows.append((vb, np.flatnonzero(np.isin(vb.read("obj_id"), val_objs or
                                                    sorted(set(index.obj.tolist()))))))
    val_rows = [(b, r[:cfg["max_val_queries"]]) for b, r in val_rows if len(r)]
    val_t_objs = val_objs or sorted({int(o) for b, r in val_rows
                                     for o in b.read("obj_id")[r]})
    val = {"queries": val_rows, "templates": index.select(val_t_objs)}
    do_val = bool(val_rows) and len(val["templates"]) > 0 and cfg["val_every_epochs"] > 0

    torch.manual_seed(cfg["seed"])
    dataset = PairDataset(qbanks, pairs, index, input_size, cfg["augment"], cfg["seed"],
                          cfg["augment_p"], cfg["noise_std"])
    sampler = ResumableSampler(dataset, num_replicas=world, rank=rank, shuffle=True,
                               seed=cfg["seed"])
    batch = min(cfg["batch_size"], len(dataset) // world)
    if batch < 2:
        raise DataError(f"{len(dataset)} pairs over {world} processes: fewer than 2 per batch")
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch, sampler=sampler,
                                         num_workers=cfg["workers"], drop_last=True,
                                         persistent_workers=cfg["workers"] > 0)

    # ---- model and optimiser
    model = build_model(cfg["model"], **model_cfg).to(device)
    lr = cfg["lr"] or MODEL_DEFAULTS[cfg["model"]]["lr"]
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=cfg["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    step, epoch0, batch0 = 0, 0, 0
    if args.resume:
        state = ckpt.load_state(out)
        record = ckpt.read_config(out)
        if record["model"]["name"] != cfg["model"]:
            raise ckpt.CheckpointError(f"--resume: {out} holds a {record['model']['name']!r} "
                                       f"network, the config asks for {cfg['model']!r}")
        model.load_state_dict(ckpt.load_model(out).state_dict())
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, epoch0 = int(state["step"]), int(state["epoch"])
        batch0 = int(state.get("batch", 0))  # batches of epoch0 already done (mid-epoch save)
        # The resolved config's lr / schedule apply (a key=value override may change them).
        sched.base_lrs = [lr for _ in opt.param_groups]
        for g in opt.param_groups:
            g["initial_lr"] = lr
            g["lr"] = lr * lr_lambda(cfg)(sched.last_epoch)
        torch.set_rng_state(state["torch_rng"])
    net = model
    if distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if want_cuda else None)

    metrics = out / "metrics.jsonl"
    writer = None
    if master:
        out.mkdir(parents=True, exist_ok=True)
        if args.overwrite:  # checked at the start; the inputs are good, the old run goes now
            guard.clear_run(out)
        if not args.resume and metrics.exists():
            metrics.unlink()
        log_line(metrics, {"kind": "data", **counts, "train_objects": train_objs,
                           "pair_objects": pair_objs,
                           "val_objects": val_t_objs if do_val else [], "world": world,
                           "batch_per_process": batch})
        if counts["no_positive"]:
            print(f"warning: {counts['no_positive']} queries have no template within "
                  f"{cfg['max_positive_deg']} deg: dropped", file=sys.stderr)
        if cfg["tensorboard"]:
            try:
                from torch.utils.tensorboard import SummaryWriter
                writer = SummaryWriter(str(out / "tb"))
            except ImportError:
                writer = None
    # the objects that formed training pairs: matcher.eval warns when it evaluates one of them
    record = {"train": cfg, "world": world,
              "pair_objects": pair_objs,
              "val_objects": val_t_objs if do_val else []}
    if master:  # checksums of the training banks, recorded with every checkpoint
        record["banks"] = {p: ckpt.sha256_file(p) for p in args.templates}
        record["queries"] = {p: ckpt.sha256_file(p) for p in args.queries}
        record["val_templates"] = {p: ckpt.sha256_file(p) for p in args.val_templates}
        record["val_queries"] = {p: ckpt.sha256_file(p) for p in args.val_queries}
    best = _best_so_far(out) if args.resume else -1.0

    def save_best(rec):  # the checkpoint chosen on the validation objects: DIR/best
        nonlocal best
        if master and cfg["keep_best"] and rec.get("acc15", -1.0) > best:
            best = rec["acc15"]
            ckpt.save(out / "best", model, {**record, "step": step, "epoch": rec["epoch"],
                                            "val_acc15": best})

    def save_checkpoint(epoch, batch_in_epoch=0):
        if master:
            ckpt.save(out, model, {**record, "step": step, "epoch": epoch,
                                   "batch": batch_in_epoch},
                      {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                       "step": step, "epoch": epoch, "batch": batch_in_epoch,
                       "torch_rng": torch.get_rng_state()})

    if master and do_val and not args.resume:
        rec = {"kind": "val", "epoch": 0, "step": 0, **validate(model, index, val, cfg, device)}
        log_line(metrics, rec)
        save_best(rec)

    # ---- epochs
    from tqdm import tqdm

    done = cfg["max_steps"] is not None and step >= cfg["max_steps"]
    epoch = epoch0
    while epoch < cfg["epochs"] and not done:
        sampler.set_epoch(epoch)
        dataset.set_epoch(epoch)
        sampler.skip = batch0 * batch  # resumed mid-epoch: the same order, minus what was done
        done_batches, batch0 = batch0, 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg['epochs']}",
                   disable=not (master and cfg["progress"]), leave=False)
        t0, seen, losses = time.perf_counter(), 0, []
        for q, t, tmask, _ in bar:
            q, t, tmask = q.to(device), t.to(device), tmask.to(device)
            # bf16 autocast (cfg "amp"): about 2x faster convolutions on CPUs with AVX512-BF16
            # and on CUDA; weights, optimiser and the similarity / loss stay float32.
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                feats = net(torch.cat([q, t]))
            feats = feats.float()
            fq, ft = feats[:len(q)], feats[len(q):]
            if cfg["loss"] == "triplet":
                loss = triplet_pairwise(fq, ft, ft.roll(1, 0), cfg["triplet_margin"])
            else:
                loss = info_nce(pair_scores(model, fq, ft, tmask, cfg), cfg["tau"],
                                cfg["exclude_positive"])
            if not torch.isfinite(loss):
                raise TrainingError(f"loss is {loss.item()} at step {step} (epoch {epoch + 1}): "
                                    f"stopped; {out} keeps the last good checkpoint (lower lr?)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg["grad_clip"]:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg["grad_clip"])
            opt.step()
            sched.step()
            step += 1
            seen += len(q) * world
            losses.append(loss.item())
            done_batches += 1
            rate = seen / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix(loss=f"{losses[-1]:.4f}", pairs_s=f"{rate:.0f}")
            if master and step % cfg["log_every"] == 0:
                rec = {"kind": "train", "step": step, "epoch": epoch + 1,
                       "loss": float(np.mean(losses[-cfg["log_every"]:])),
                       "lr": sched.get_last_lr()[0], "pairs_per_s": rate}
                log_line(metrics, rec)
                if writer:
                    writer.add_scalar("loss", rec["loss"], step)
            if cfg["max_steps"] is not None and step >= cfg["max_steps"]:
                done = True
                break
            if cfg["checkpoint_every"] and step % cfg["checkpoint_every"] == 0:
                save_checkpoint(epoch, done_batches)
        if done_batches < len(loader):  # stopped mid-epoch (max_steps): resumable from here
            save_checkpoint(epoch, done_batches)
            break
        epoch += 1
        if master:
            rec = {"kind": "epoch", "epoch": epoch, "step": step,
                   "loss": float(np.mean(losses)) if losses else math.nan,
                   "pairs_per_s": seen / max(time.perf_counter() - t0, 1e-9)}
            if do_val and (epoch % cfg["val_every_epochs"] == 0 or done
                           or epoch == cfg["epochs"]):
                rec.update(validate(model, index, val, cfg, device))
                if writer:
                    writer.add_scalar("acc15", rec["acc15"], step)
            log_line(metrics, rec)
            save_best(rec)
        save_checkpoint(epoch)
        if distributed:
            dist.barrier()
    if writer:
        writer.close()
    if distributed:
        dist.destroy_process_group()
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)

    def interrupted():
        return (f"{args.out} keeps its last checkpoint; --resume continues from it"
                if (Path(args.out) / "state.pt").is_file() else "no checkpoint was written")

    # 2: bad input (before the loop); 1: the run failed (loss not finite); 130: interrupted.
    return guard.run_cli("matcher.train", lambda: run(args), on_interrupt=interrupted,
                         bad_input=(ConfigError, DataError, ckpt.CheckpointError, BankError,
                                    guard.OutputError), failed=(TrainingError,))


__all__ = ["DEFAULTS", "main", "run"]

if __name__ == "__main__":
    sys.exit(main())
