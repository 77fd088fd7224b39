"""Search speed and memory on synthetic feature banks (28 x 28 x 16 cells, as ResNet50 at 224).

For banks of 1,204 (LINEMOD: 4 objects x 301) and 21,672 (T-LESS: 602 x 36) templates:
* ``ms/query single``: one query at a time (``SearchIndex.scores`` with a batch of 1);
* ``ms/query batched``: 64 queries per call;
* ``reference``: a straightforward per-query search like the reference code: the query repeated
  over the bank (an N x C x H x W copy), float32 cosine per cell, threshold, masked mean;
* ``read floor``: the time to read the stored cells once from memory (a vectorised, threaded
  max over every stored 16-bit word): no single-query search can be faster on this machine;
* memory of the template store; top-1 agreement of the bf16 store with float32 (torch backend);
* feature creation: templates/s of the networks on this machine and the time it implies.

Masks are ellipses covering 20-60 % of the grid (object silhouettes are compact blobs); queries
are noisy copies of random templates with a random 30 % of cells occluded (noise). Medians of
``--repeats`` runs.

    python benchmarks/search.py                 # both bank sizes
    python benchmarks/search.py --sizes 1204 --json out.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from matcher.search import kernels
from matcher.search.search_index import SearchIndex

C, H, W = 16, 28, 28


def synthetic_bank(n: int, rng: np.random.Generator):
    yy, xx = np.mgrid[:H, :W]
    cy, cx = rng.uniform(10, 18, (2, n, 1, 1))
    area = rng.uniform(0.2, 0.6, (n, 1, 1)) * H * W
    aspect = rng.uniform(0.6, 1.6, (n, 1, 1))
    ry = np.sqrt(area / np.pi * aspect)
    rx = area / np.pi / ry
    masks = (((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1).astype(np.uint8)
    maps = rng.standard_normal((n, C, H, W), dtype=np.float32)
    return maps, masks


def queries_from(maps, rng, q: int):
    src = rng.integers(0, len(maps), q)
    out = maps[src] + 0.5 * rng.standard_normal((q, C, H, W), dtype=np.float32)
    occluded = rng.random((q, 1, H, W)) < 0.3
    return np.where(occluded, rng.standard_normal(out.shape, dtype=np.float32), out), src


def median_ms(f, repeats: int) -> float:
    f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000)


def reference_search(bank: torch.Tensor, masks: torch.Tensor, q: torch.Tensor, delta=0.2):
    """Per query, as the reference: repeat the query over the bank, fp32, no chunking."""
    rep = q[None].expand_as(bank).contiguous()  # N x C x H x W copy
    cos = torch.nn.functional.cosine_similarity(rep, bank, dim=1)
    kept = torch.where(cos > delta, cos, torch.zeros_like(cos)) * masks
    return kept.flatten(1).sum(1) / masks.flatten(1).sum(1).clamp(min=1)


def read_floor_ms(store: kernels.CellStore, repeats: int) -> float:
    """One pass over the bytes a search reads (cell values, and the int8 store's per-cell
    scales) as 16-bit words (a max-reduction: vectorised, all threads)."""
    parts = [torch.from_numpy(x.view(np.int16)) for x in (store.vals, store.scale)]
    return median_ms(lambda: [p.max() for p in parts], repeats)


def feature_rate(name: str, n_img: int = 32, batch: int = 16) -> float:
    from matcher.nets.models import build_model

    model = build_model(name).eval()
    x = torch.rand(batch, 3, model.input_size, model.input_size)
    with torch.no_grad():
        model(x)
        t0 = time.perf_counter()
        for _ in range(max(1, n_img // batch)):
            model(x)
    return max(1, n_img // batch) * batch / (time.perf_counter() - t0)


def bench_size(n: int, repeats: int, n_single: int, rng) -> dict:
    maps, masks = synthetic_bank(n, rng)
    qs, src = queries_from(maps, rng, 64)
    res = {"templates": n, "mask_fraction": float(masks.mean())}
    index = SearchIndex(maps, masks, batch=64)
    res["store_MB"] = index.nbytes / 1e6
    single = index.scores  # one call per query below
    res["ms_single"] = median_ms(lambda: [single(qs[i:i + 1]) for i in range(n_single)],
                                 repeats) / n_single
    res["ms_batched"] = median_ms(lambda: single(qs), repeats) / len(qs)
    exact = SearchIndex(maps, masks, backend="torch")
    top_bf16 = index.topk(qs).rows[:, 0]
    top_fp32 = exact.topk(qs).rows[:, 0]
    res["top1_agree_bf16_vs_fp32"] = float((top_bf16 == top_fp32).mean())
    res["top1_is_source"] = float((top_bf16 == src).mean())
    bank = torch.from_numpy(maps)
    tm = torch.from_numpy(masks).float()
    qt = torch.from_numpy(qs)
    res["ms_reference"] = median_ms(lambda: reference_search(bank, tm, qt[0]), max(1, repeats // 2))
    res["reference_MB"] = 2 * bank.numel() * 4 / 1e6  # the bank + the per-query copy, fp32
    if index.backend == "numba":
        res["ms_read_floor"] = read_floor_ms(index._store, repeats)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1204,21672")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--single", type=int, default=8, help="queries timed one at a time")
    ap.add_argument("--features", default="resnet18,resnet50,base",
                    help="networks whose feature-creation rate is measured ('' to skip)")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, numba kernel: "
          f"{kernels.HAVE_NUMBA}")
    results = {"sizes": [], "features": {}}
    for n in (int(s) for s in args.sizes.split(",")):
        r = bench_size(n, args.repeats, args.single, rng)
        results["sizes"].append(r)
        floor = r.get("ms_read_floor", float("nan"))
        print(f"{n:6d} templates (mask {r['mask_fraction']:.0%}): single {r['ms_single']:.1f} ms"
              f"/query, batched {r['ms_batched']:.2f} ms/query, read floor {floor:.1f} ms, "
              f"store {r['store_MB']:.0f} MB | reference {r['ms_reference']:.0f} ms/query, "
              f"{r['reference_MB']:.0f} MB | top-1 bf16 = fp32: "
              f"{r['top1_agree_bf16_vs_fp32']:.0%}")
    for name in filter(None, args.features.split(",")):
        rate = feature_rate(name)
        results["features"][name] = rate
        print(f"feature creation {name}: {rate:.1f} templates/s -> 1,204 in "
              f"{1204 / rate / 60:.1f} min, 21,672 in {21672 / rate / 60:.1f} min")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
