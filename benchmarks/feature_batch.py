"""Template features per second by batch size: the network as ``matcher.index`` runs it
(``matcher.nets.inference.inference_forward``: traced and frozen on the CPU), on random 224 px
images, medians of ``--repeats`` passes over ``--images`` images per batch size.

    python benchmarks/feature_batch.py [--checkpoint pretrained] [--batches 1,2,4,8,16,64] \\
        [--images 64] [--repeats 3] [--out out/feature_batch.json]

Why: on a CPU, large batches are slower per image (the activations of one layer outgrow the
cache); ``forward_batch`` picks the default of ``matcher.index``, ``matcher.eval`` and
``matcher.predict`` from this measurement.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from matcher.nets.checkpoint import load_model
from matcher.nets.inference import forward_batch, inference_forward


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="pretrained")
    ap.add_argument("--batches", default="1,2,4,8,16,64")
    ap.add_argument("--images", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="out/feature_batch.json")
    args = ap.parse_args(argv)
    model = load_model(args.checkpoint).eval()
    size = model.input_size
    forward = inference_forward(model, "float32", "cpu")
    x = torch.rand(args.images, 3, size, size)
    rates = {}
    with torch.inference_mode():
        forward(x[:4])  # warm-up: tracing, allocator
        for bs in map(int, args.batches.split(",")):
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                for s in range(0, args.images, bs):
                    forward(x[s:s + bs])
                times.append(time.perf_counter() - t0)
            rates[bs] = args.images / float(np.median(times))
            print(f"batch {bs:3d}: {rates[bs]:6.1f} templates/s", flush=True)
    best = max(rates, key=rates.get)
    chosen = forward_batch(size, "cpu")
    print(f"fastest: batch {best}; the default at {size} px: {chosen} "
          f"({rates.get(chosen, float('nan')):.1f} templates/s; threads "
          f"{torch.get_num_threads()})")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"checkpoint": args.checkpoint, "size": size,
                                          "threads": torch.get_num_threads(),
                                          "templates_per_s": rates, "default": chosen},
                                         indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
