"""Training throughput (pairs/s) and peak memory of each backbone at its input size.

One training step = forward of B queries + B templates, masked Sim + InfoNCE (or cosine for
global models), backward, Adam step: the loop of ``matcher.train`` without data loading
(synthetic tensors). Each backbone runs in its own subprocess so that its peak memory (CPU: the
process's max RSS; CUDA: ``torch.cuda.max_memory_allocated``) is its own. Reports medians.

    python benchmarks/train.py                       # base@64, resnet18@224, fp32 and bf16
    python benchmarks/train.py --models resnet50 --batch 16 --steps 5
    python benchmarks/train.py --json out.json
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

BATCH = {"base": 128, "base-global": 128, "resnet18": 16, "resnet50": 16}


def one(name: str, device: str, batch: int, steps: int, threads: int, amp: bool) -> dict:
    import torch

    from matcher.nets.models import build_model
    from matcher.search.similarity import grid_mask, sim
    from matcher.training.losses import info_nce

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = build_model(name).to(device)
    size = model.input_size
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=5e-4)
    q = torch.rand(batch, 3, size, size, device=device)
    t = torch.rand(batch, 3, size, size, device=device)
    mask = (torch.rand(batch, size, size, device=device) > 0.3).float()
    times = []
    for i in range(steps + 2):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(device, dtype=torch.bfloat16, enabled=amp):
            f = model(torch.cat([q, t]))
        f = f.float()
        fq, ft = f[:batch], f[batch:]
        if model.is_global:
            s = torch.nn.functional.normalize(fq, dim=1) @ torch.nn.functional.normalize(ft,
                                                                                       dim=1).T
        else:
            s = sim(fq, ft, grid_mask(mask, tuple(ft.shape[-2:])))
        loss = info_nce(s)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= 2:  # warm-up steps excluded
            times.append(time.perf_counter() - t0)
    times.sort()
    med = times[len(times) // 2]
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"model": name, "device": device, "input": size, "batch": batch,
            "threads": torch.get_num_threads(), "step_s_median": med,
            "pairs_per_s": batch / med, "peak_mib": peak, "steps": steps, "bf16": amp}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=["base", "resnet18"])
    p.add_argument("--devices", nargs="+", default=None, help="default: cpu (+ cuda)")
    p.add_argument("--batch", type=int, default=None, help="default: 128 Base, 16 ResNets")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--amp", choices=("off", "bf16", "both"), default="both",
                   help="float32, bf16 autocast (the trainer's amp=true), or both in one run")
    p.add_argument("--bf16", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", help="write the results here")
    p.add_argument("--one", nargs=2, metavar=("MODEL", "DEVICE"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        name, device = args.one
        batch = args.batch or BATCH.get(name.replace("-global", ""), 16)
        print(json.dumps(one(name, device, batch, args.steps, args.threads, args.bf16)))
        return 0
    import torch

    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    results = []
    modes = {"off": [False], "bf16": [True], "both": [False, True]}[args.amp]
    for device in devices:
        for name, amp in [(n, a) for n in args.models for a in modes]:
            cmd = [sys.executable, __file__, "--one", name, device, "--steps", str(args.steps),
                   "--threads", str(args.threads)] + (["--bf16"] if amp else [])
            if args.batch:
                cmd += ["--batch", str(args.batch)]
            r = subprocess.run(cmd, capture_output=True, text=True, check=True)
            res = json.loads(r.stdout.strip().splitlines()[-1])
            results.append(res)
            print(f"{res['model']:>16} {device:>4} {'bf16' if amp else 'fp32'} "
                  f"{res['input']:>3}px batch {res['batch']:>3}: "
                  f"{res['pairs_per_s']:8.1f} pairs/s (median step {res['step_s_median']:.3f} s,"
                  f" {res['threads']} threads), peak {res['peak_mib']:.0f} MiB", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
