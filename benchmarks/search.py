"""Search speed, memory and agreement on synthetic feature banks (28 x 28 x 16 cells, C=16).

Banks (``matcher.search.synthetic``: maps smooth in the view direction, in-plane variants are
rotations of the view's map, elliptical masks): 1,204 = 1,204 views (LINEMOD: 4 objects x 301,
no in-plane), 21,672 = 602 views x 36 in-plane (T-LESS), 92,232 = 2,562 views x 36
(``tless-dense``); any other size n is n views. For each size and cell store (bf16, int8):

* ``single``: one query per call (``SearchIndex.topk``, k = 1), ms per query;
* ``batched``: 64 queries per call, ms per query;
* ``int8+rerank``: the int8 store whose best 2 templates are re-scored in float32 from the
  bank's maps (``SearchIndex.set_rerank``, what ``matcher.eval --store int8`` does);
* ``torch-cuda`` (default where CUDA is present) and ``torch-cpu``: the torch search
  (``SearchIndex(backend="torch")``: float16 on CUDA, float32 on the CPU); its read floor is
  one max over its cells on the device, and ``peak_gpu_MB`` its CUDA memory;
* ``read floor``: one vectorised, threaded pass over the bytes a search reads (cell values, and
  the int8 per-cell scales; the faster of a numba OR-reduction and torch's max): no
  single-query search can be faster on this machine. ``x floor`` is the median of the ratios
  of single-query and floor passes timed alternately (both sides see the same machine);
* ``store``: bytes of the template store; ``peak RSS`` of the process so far;
* ``top-1 = fp32``: top-1 of the store against float32 Sim* (Eq. 6; the kernel on an fp32
  store, checked against the torch reference at the smaller sizes), 64 queries;
* ``coarse-to-fine`` (``SearchIndex.topk(plan=...)``): ms per single query and recall of the
  store's exhaustive top-1 over ``--recall-queries`` queries, for the plans of ``plans_for``;
* ``reference``: the query repeated over the fp32 bank, like the reference code (sizes up to
  ``--reference-max`` only: it needs two fp32 copies of the bank).

Queries are at random poses between the templates, noise 0.5, 30 % of cells occluded. Medians of
``--repeats`` runs. Writes ``--out``/search.json, table.md and cost_vs_bank.png (log-log).

    python benchmarks/search.py --out out/search_bench
    python benchmarks/search.py --sizes 1204,21672,92232 --out out/search_bench
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch
from numba import njit, prange
from search_report import figure, table  # benchmarks/: the script's own folder is on sys.path

from matcher.search import kernels, synthetic
from matcher.search.coarse_fine import view_inplane_plan
from matcher.search.search_index import SearchIndex
from matcher.search.similarity import sim_star

LAYOUT = {1204: (1204, 1), 21672: (602, 36), 92232: (2562, 36)}  # templates -> views, in-plane
TORCH_STORES = {"torch-cpu": "cpu", "torch-cuda": "cuda"}  # SearchIndex(backend="torch") rows


def median_ms(f, repeats: int) -> float:
    f()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000)


def paired_ms(f, g, repeats: int) -> tuple[float, float, float]:
    """Medians (ms) of ``f`` and ``g`` timed alternately, and the median of their per-pair
    ratio: the machine's state (its memory bandwidth varies by +-20 % between minutes on a
    shared host) is then the same for both sides of each ratio."""
    f(), g()
    a, b = [], []
    for _ in range(repeats):
        for fn, out in ((f, a), (g, b)):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    a, b = np.array(a) * 1000, np.array(b) * 1000
    return float(np.median(a)), float(np.median(b)), float(np.median(a / b))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def reference_search(bank: torch.Tensor, masks: torch.Tensor, q: torch.Tensor, delta=0.2):
    """Per query, as the reference: repeat the query over the bank, fp32, no chunking."""
    rep = q[None].expand_as(bank).contiguous()  # N x C x H x W copy
    cos = torch.nn.functional.cosine_similarity(rep, bank, dim=1)
    kept = torch.where(cos > delta, cos, torch.zeros_like(cos)) * masks
    return kept.flatten(1).sum(1) / masks.flatten(1).sum(1).clamp(min=1)


@njit(parallel=True, cache=True)
def _or_reduce(words):
    # one pass over 64-bit words, threads over blocks (numba's pool, as the search kernel's)
    blocks = (words.shape[0] + 65535) // 65536
    part = np.zeros(blocks, np.uint64)
    for b in prange(blocks):
        acc = np.uint64(0)
        for i in range(b * 65536, min(words.shape[0], (b + 1) * 65536)):
            acc |= words[i]
        part[b] = acc
    return part


def read_floor(store: kernels.CellStore, repeats: int):
    """One pass over the bytes a search reads (cell values, int8 scales), all threads, as a
    function: the faster (over ``repeats`` runs) of a numba OR-reduction over 64-bit words and
    torch's max over 16-bit words (on the idle machine torch read 395 MB in 16.5 ms, numba in
    28.5 ms; on the busy one torch's pool took 8 ms for 22 MB, numba 1.2 ms)."""
    parts = [x.view(np.uint8)[:x.nbytes // 8 * 8].view(np.uint64)
             for x in (store.vals, store.scale)]
    words = [torch.from_numpy(x.view(np.int16)) for x in (store.vals, store.scale)]
    numba_pass = lambda: [_or_reduce(p) for p in parts]  # noqa: E731
    torch_pass = lambda: [w.max() for w in words]  # noqa: E731
    return min((numba_pass, torch_pass), key=lambda f: median_ms(f, repeats))


def torch_floor(index: SearchIndex):
    """The read floor of a torch-backend index: one max over its cells and masks on their
    device (synchronised), the bytes its search reads."""
    sync = torch.cuda.synchronize if index.device.type == "cuda" else (lambda: None)
    return lambda: (index._cells.amax(), index._tmask.amax(), sync())


def fp32_top1(maps: np.ndarray, masks: np.ndarray, qs: np.ndarray, block: int = 16384):
    """Top-1 of float32 Sim* (the kernel on an fp32 store, block by block over the float16
    maps; it equals the torch reference to float32 rounding: tests/test_search_store.py)."""
    best = np.full(len(qs), -np.inf, np.float32), np.zeros(len(qs), np.int64)
    for s in range(0, len(maps), block):
        hits = SearchIndex(maps[s:s + block], masks[s:s + block], store="fp32").topk(qs)
        v, i = hits.scores[:, 0], hits.rows[:, 0] + s
        better = v > best[0]
        best = np.where(better, v, best[0]), np.where(better, i, best[1])
    return best[1]


def torch_top1(maps: np.ndarray, masks: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """Top-1 of the float32 torch reference (matcher.search.similarity.sim_star)."""
    s = sim_star(torch.from_numpy(qs), torch.from_numpy(maps.astype(np.float32)),
                 torch.from_numpy(masks).float())
    return s.argmax(1).numpy()


def plans_for(bank: synthetic.ViewBank) -> dict:
    """Coarse-to-fine plans (keep 64): every 3rd in-plane step (1/3 of the rows first); the
    views covering the sphere at 2 x the view spacing (about 1/5 of them) with every 3rd step,
    or alone without in-plane variants."""
    spacing = 3.6 / np.sqrt(len(bank.dirs)) * 180 / np.pi  # Fibonacci sphere's mean spacing
    k = bank.n_inplane
    mk = lambda **kw: view_inplane_plan(bank.dirs, bank.view, bank.inplane, k, **kw)  # noqa
    if k == 1:
        return {"views@2x": mk(inplane_step=1, view_spacing_deg=2 * spacing)}
    return {"inplane/3": mk(inplane_step=3),
            "views@2x,inplane/3": mk(inplane_step=3, view_spacing_deg=2 * spacing)}  # keep 64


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


def bench_store(index: SearchIndex, qs, rq, exact, plans, args) -> dict:
    search = index.topk  # top-1: what a search returns (+ the re-rank where it is set)
    n_single = args.single
    floor = (read_floor(index._store, args.repeats) if index.backend == "numba"
             else torch_floor(index))
    # single queries and the floor timed alternately: the ratio of each pair, then the median
    single, ms_floor, ratio = paired_ms(
        lambda: [search(qs[i:i + 1]) for i in range(n_single)], floor, args.repeats)
    res = {"store_MB": index.nbytes / 1e6, "ms_read_floor": ms_floor,
           "ms_single": single / n_single,
           "ms_batched": median_ms(lambda: search(qs), args.repeats) / len(qs)}
    res["single_over_floor"] = ratio / n_single
    res["top1_agree_fp32"] = float((index.topk(qs).rows[:, 0] == exact).mean())
    full = index.topk(rq).rows[:, 0]
    res["coarse_to_fine"] = {}
    for name, plan in plans.items():
        hits = index.topk(rq, plan=plan).rows[:, 0]
        ms = median_ms(lambda p=plan: [index.topk(qs[i:i + 1], plan=p) for i in range(n_single)],
                       args.repeats) / n_single
        res["coarse_to_fine"][name] = {
            "coarse_rows": len(plan.coarse), "keep": plan.keep, "ms_single": ms,
            "recall_top1": float((hits == full).mean()), "speedup": res["ms_single"] / ms}
    return res


def bench_size(n: int, args, rng) -> dict:
    views, k = LAYOUT.get(n, (n, 1))
    field = synthetic.ViewField(rng)
    t0 = time.perf_counter()
    bank = synthetic.view_bank(field, views, k)
    qs = synthetic.queries(field, rng, 64)
    rq = synthetic.queries(field, rng, args.recall_queries)
    res = {"templates": n, "views": views, "inplane": k, "mask_fraction": float(bank.masks.mean()),
           "s_generate": time.perf_counter() - t0, "stores": {}}
    exact = fp32_top1(bank.maps, bank.masks, qs)
    if n <= args.reference_max // 8:  # the torch reference too, where it is fast enough
        res["fp32_kernel_eq_torch"] = float((torch_top1(bank.maps, bank.masks, qs) == exact)
                                            .mean())
    plans = plans_for(bank)
    for kind in args.stores.split(","):
        if kind in TORCH_STORES:  # the torch search (float16 on CUDA, float32 on the CPU)
            index = SearchIndex(bank.maps, bank.masks, backend="torch",
                                device=TORCH_STORES[kind])
        else:
            index = SearchIndex(bank.maps, bank.masks, store=kind.removesuffix("+rerank"))
            res["mean_stored_cells"] = index._store.stored_cells / n
        if kind.endswith("+rerank"):  # what matcher.eval --store int8 searches
            index.set_rerank(lambda r: (bank.maps[r], bank.masks[r]), 2)
        res["stores"][kind] = bench_store(index, qs, rq, exact, plans, args)
        del index
        res["stores"][kind]["peak_rss_MB"] = peak_rss_mb()
        if kind == "torch-cuda":
            res["stores"][kind]["peak_gpu_MB"] = torch.cuda.max_memory_allocated() / 1e6
    if n <= args.reference_max:
        bank_t = torch.from_numpy(bank.maps.astype(np.float32))
        tm = torch.from_numpy(bank.masks).float()
        q0 = torch.from_numpy(qs[0])
        res["ms_reference"] = median_ms(lambda: reference_search(bank_t, tm, q0),
                                        max(1, args.repeats // 2))
        res["reference_MB"] = 2 * bank_t.numel() * 4 / 1e6  # the bank + the per-query copy
    return res


def eval_sets(checkpoint: str, banks: list[str], query_files: list[str], args) -> dict:
    """Real features: each store (and the int8 store coarse-to-fine) against the fp32 torch
    search on evaluation query sets (all-objects protocol, Sim*): top-1 agreement and Acc15."""
    from matcher.engine.engine import feature_reader
    from matcher.evaluation.evaluator import Evaluation, Variant, open_query_bank
    from matcher.evaluation.metrics import query_errors
    from matcher.search.coarse_fine import plan_from_poses
    from template_bank import Bank, FeatureSet

    ev = Evaluation(checkpoint, banks, progress=False)
    feats = [FeatureSet.from_bank(Bank(b)) for b in banks]
    maps = np.concatenate([f.maps() for f in feats])
    masks = np.concatenate([f.masks() for f in feats])
    t = ev.templates
    indexes = {"fp32": SearchIndex(maps, masks, t.obj, backend="torch", dtype=torch.float32)}
    for kind in args.stores.split(","):
        indexes[kind] = SearchIndex(maps, masks, t.obj, store=kind.removesuffix("+rerank"))
        if kind.endswith("+rerank"):  # what matcher.eval --store int8 searches
            indexes[kind].set_rerank(feature_reader(feats), 2)
    plan = plan_from_poses(t.obj, t.view_dir, t.inplane_deg, inplane_step=3, view_factor=2)
    out = {"templates": len(t.obj), "coarse_rows": len(plan.coarse), "sets": {}}
    for path in query_files:
        qb = open_query_bank(path)
        rows, _ = ev.select_queries(qb)
        q = ev.query_features(qb, rows)
        res, top = {}, {}
        for name, index in indexes.items():
            ev.index = index
            ms = []
            for _ in range(args.repeats):  # all queries in one call; median of repeats
                t0 = time.perf_counter()
                r = ev.run(qb, rows, q, Variant(), with_translation=False)
                ms.append(1000 * (time.perf_counter() - t0) / len(rows))
            top[name] = r["pred_template"]
            res[name] = {"acc15": float(np.mean(r["acc15"])), "hits": int(np.sum(r["acc15"])),
                         "ms_per_query": float(np.median(ms))}
        group = ev.group_rows(qb.read("obj_id").astype(np.int64)[rows], "queries")
        c2f = indexes["int8" if "int8" in indexes else "bf16"].topk(q, 1, rows=group, plan=plan)
        for name in indexes:
            res[name]["top1_eq_fp32"] = float((top[name] == top["fp32"]).mean())
        res["c2f_recall_of_exhaustive"] = float((c2f.rows[:, 0] == top[
            "int8" if "int8" in indexes else "bf16"]).mean())
        b = c2f.rows[:, 0]
        e = query_errors(t.obj[b], t.view_dir[b], qb.read("obj_id").astype(np.int64)[rows],
                         qb.read("view_dir")[rows], t.symmetry)
        res["c2f_acc15_hits"] = int(e["acc15"].sum())
        out["sets"][Path(path).name] = {"queries": len(rows), **res}
        print(f"{Path(path).name} ({len(rows)} queries, {len(t.obj)} templates): " + ", ".join(
            f"{n} Acc15 {v['acc15']:.1%} ({v['hits']}), top-1 = fp32 {v['top1_eq_fp32']:.1%}, "
            f"{v['ms_per_query']:.1f} ms/query"
            for n, v in res.items() if isinstance(v, dict))
            + f"; coarse-to-fine ({len(plan.coarse)} coarse) recall "
              f"{res['c2f_recall_of_exhaustive']:.1%}, Acc15 hits {res['c2f_acc15_hits']}",
            flush=True)
    return out


def _sizes(text: str) -> list[int]:
    """--sizes 1204,21672: positive whole numbers (``abc`` was a traceback after the set-up)."""
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got "
                                         f"{text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive bank sizes, got {text!r}")
    return sizes


def _check_eval_files(ap: argparse.ArgumentParser, args) -> None:
    """--eval CHECKPOINT BANK... --queries FILE...: every file exists, before any work."""
    if not args.eval:
        return
    if len(args.eval) < 2 or not args.queries:
        ap.error("--eval needs CHECKPOINT TEMPLATE_BANK... and --queries QUERY_SET...")
    checkpoint, *files = args.eval
    if not checkpoint.startswith("pretrained") and not Path(checkpoint).is_dir():
        ap.error(f"--eval {checkpoint}: no such checkpoint folder")
    for path in (*files, *args.queries):
        if not Path(path).is_file():
            flag = "--queries" if path in args.queries else "--eval"
            ap.error(f"{flag} {path}: no such file")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=_sizes, default="1204,21672",
                    help="bank sizes, comma-separated whole numbers (default 1204,21672)")
    ap.add_argument("--stores", default=None,
                    help="cell stores (default bf16,int8,int8+rerank, and torch-cuda where "
                         "CUDA is present); int8+rerank: int8 whose best 2 are re-scored in "
                         "fp32 from the bank's features (SearchIndex.set_rerank); torch-cpu, "
                         "torch-cuda: the torch search on that device")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--single", type=int, default=8, help="queries timed one at a time")
    ap.add_argument("--recall-queries", type=int, default=200)
    ap.add_argument("--reference-max", type=int, default=21672)
    ap.add_argument("--features", default="", help="networks whose feature-creation rate is "
                    "measured, e.g. resnet18,resnet50,base (default: none)")
    ap.add_argument("--eval", nargs="+", metavar="FILE", help="real features instead: "
                    "CHECKPOINT TEMPLATE_BANK... --queries QUERY_SET...")
    ap.add_argument("--queries", nargs="+", default=[])
    ap.add_argument("--out", help="folder for search.json, table.md, cost_vs_bank.png")
    args = ap.parse_args(argv)
    cuda = torch.cuda.is_available()
    if args.stores is not None and not [k for k in args.stores.split(",") if k.strip()]:
        ap.error(f"--stores {args.stores!r}: no store named (e.g. --stores bf16,int8)")
    args.stores = args.stores or "bf16,int8,int8+rerank" + (",torch-cuda" if cuda else "")
    args.stores = ",".join(k.strip() for k in args.stores.split(",") if k.strip())
    _check_eval_files(ap, args)
    for kind in args.stores.split(","):
        if kind.removesuffix("+rerank") not in (*kernels.KINDS, *TORCH_STORES):
            ap.error(f"--stores: unknown store {kind!r} (bf16, int8, fp32, int8+rerank, "
                     f"torch-cpu, torch-cuda)")
        if kind == "torch-cuda" and not cuda:
            ap.error("--stores torch-cuda: no CUDA device here (torch.cuda.is_available())")
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, numba kernel: "
          f"{kernels.HAVE_NUMBA}, {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}")
    if args.eval:
        res = eval_sets(args.eval[0], args.eval[1:], args.queries, args)
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            (Path(args.out) / "eval_stores.json").write_text(json.dumps(res, indent=2))
        return 0
    results = []
    for n in args.sizes:
        r = bench_size(n, args, rng)
        results.append(r)
        print(table([r]).splitlines()[-1], flush=True)
        if "ms_reference" in r:
            print(f"  reference-style fp32: {r['ms_reference']:.0f} ms/query, "
                  f"{r['reference_MB']:.0f} MB; mask {r['mask_fraction']:.0%}, "
                  f"{r.get('mean_stored_cells', float('nan')):.0f} stored cells")
    print(table(results))
    rates = {name: feature_rate(name) for name in filter(None, args.features.split(","))}
    for name, rate in rates.items():
        print(f"feature creation {name}: {rate:.1f} templates/s -> 21,672 in "
              f"{21672 / rate / 60:.1f} min, 92,232 in {92232 / rate / 60:.1f} min")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "search.json").write_text(json.dumps({"sizes": results, "features": rates},
                                                    indent=2))
        (out / "table.md").write_text(table(results))
        figure(results, out / "cost_vs_bank.png")
        print(f"wrote {out}/search.json, table.md, cost_vs_bank.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
