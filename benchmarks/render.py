"""Renderer benchmark: throughput, peak memory and noise (PSNR) per engine and resolution.

    python benchmarks/render.py                      # built-in monkey, cycles + workbench, 64 + 224
    python benchmarks/render.py --models ../shared/data/bop_mini/lm/models --obj-id 6 --lm-bank

For every (engine, size) a fresh worker process renders ``--views`` fixed viewpoints of the
``lm`` preset (RGB + mask + depth, i.e. render, EXR read-back and conversion; no HDF5) after one
warm-up render, and reports templates/s, s/template, peak resident memory
(``resource.getrusage``) and, for Cycles, the PSNR of the sRGB image inside the reference mask
against a 1024-sample reference of the first ``--psnr-views`` views (no adaptive sampling, no
denoiser, another seed; cached in ``--cache``). ``--lm-bank`` also times a whole ``lm`` bank
(301 templates, 224 px) through the job pipeline including HDF5 writing and validation, and
``--inplane-bank`` a bank of 6 views x 36 in-plane angles made by rotation (``--inplane
rotate``). Targets on the 2-core development machine: >= 4 templates/s at 224 px, >= 25 at
64 px, PSNR >= 35 dB, lm bank < 120 s.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {64: 25.0, 224: 4.0}
PSNR_TARGET = 35.0


def _views(n: int) -> list[int]:
    from posekit.geometry.sphere import get_preset

    total = len(get_preset("lm"))
    return np.linspace(0, total - 1, n).astype(int).tolist()


def _renderer(spec: dict):
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.scene.render import Renderer
    from posekit.geometry.crops import template_K

    size = spec["size"]
    renderer = Renderer(make_config({"engine": spec["engine"], "size_px": size,
                                     **spec["overrides"]}), size, size)
    renderer.set_object(discover(spec["models"], spec["obj_ids"])[0])
    renderer.set_intrinsics(template_K(size), size, size)
    return renderer


def worker_render(spec: dict) -> dict:
    """Render spec["views"] (after a warm-up) and return timings, memory and images."""
    from blender_templates.scene.outputs import finalize
    from posekit.geometry.sphere import get_preset

    views = get_preset("lm").views()
    renderer = _renderer(spec)
    renderer.render(views.R_m2c[0], views.t_m2c[0])  # warm-up: BVH, kernels
    start = time.perf_counter()
    rgb, mask = [], []
    for i in spec["views"]:
        raw = renderer.render(views.R_m2c[i], views.t_m2c[i])
        out = finalize(raw.rgba, raw.depth_m)
        rgb.append(out["rgb"])
        mask.append(out["mask"])
    seconds = time.perf_counter() - start
    renderer.close()
    np.savez(spec["images"], rgb=np.stack(rgb), mask=np.stack(mask))
    return {"seconds": seconds, "n": len(spec["views"]), "engine_info": renderer.engine_info,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def worker_bank(spec: dict) -> dict:
    """Time a whole bank through the job pipeline (HDF5 writing and validation included)."""
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.templates.job import Job, run_job
    from posekit.geometry.sphere import ViewpointSpec

    vp = ViewpointSpec(**spec["viewpoints"])
    job = Job(discover(spec["models"], spec["obj_ids"]), vp, Path(spec["out"]),
              overwrite=True, progress=False)
    result = run_job(job, make_config({"size_px": spec["size"], **spec["overrides"]}))
    return {"seconds": result.seconds, "n": result.rendered, "engine_info": result.engine,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "size_mib": result.size_bytes / 2**20}


BLENDER: str | None = None  # --blender: run the workers inside this Blender binary


def _run_worker(kind: str, spec: dict) -> dict:
    worker = ["--worker", kind, json.dumps(spec)]
    if BLENDER:
        cmd = [BLENDER, "--background", "--factory-startup", "--python", __file__, "--", *worker]
        # Debian's Blender takes the first python3.11 on PATH (docs/rendering.md)
        env = {**os.environ, "PATH": f"/usr/bin:{os.environ.get('PATH', '')}"}
    else:
        cmd, env = [sys.executable, __file__, *worker], None
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"worker failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def psnr_in_mask(rgb: np.ndarray, ref_rgb: np.ndarray, ref_mask: np.ndarray) -> np.ndarray:
    """(N,) PSNR in dB of uint8 sRGB images over the pixels of the reference masks."""
    out = []
    for a, b, m in zip(rgb, ref_rgb, ref_mask.astype(bool), strict=True):
        mse = ((a.astype(np.float64) - b.astype(np.float64))[m] ** 2).mean()
        out.append(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))
    return np.array(out)


def _reference(args, size: int, cache: Path) -> dict:
    spec = {"engine": "cycles", "size": size, "models": args.models, "obj_ids": args.obj_ids,
            "views": _views(args.views)[:args.psnr_views],
            "overrides": {**args.overrides, "samples": args.reference_samples,
                          "denoise": "off", "seed": 12345, "adaptive_threshold": 0.0}}
    # The runtime is part of the key: Blender 3.4 and 5.0 renders differ (Principled BSDF v2).
    key = hashlib.sha256(json.dumps({**spec, "runtime": BLENDER or "bpy"},
                                    sort_keys=True).encode()).hexdigest()[:16]
    path = cache / f"reference_{size}_{key}.npz"
    if not path.exists():
        print(f"rendering the {args.reference_samples}-sample reference at {size} px "
              f"({len(spec['views'])} views, cached in {path}) ...", flush=True)
        _run_worker("render", {**spec, "images": str(path)})
    return dict(np.load(path))


def _row(label: str, result: dict, size: int | None, psnr: np.ndarray | None) -> str:
    rate = result["n"] / result["seconds"]
    target = TARGETS.get(size)
    ok = "" if target is None else (" ok" if rate >= target else f" (target {target:g})")
    quality = "" if psnr is None else (f"  PSNR {psnr.mean():5.1f} dB (min {psnr.min():4.1f})"
                                       f"{' ok' if psnr.min() >= PSNR_TARGET else ' (<35)'}")
    return (f"{label:<42} {rate:7.2f} templates/s{ok:<14} {result['seconds'] / result['n']:7.4f} "
            f"s/template  peak {result['peak_rss_mib']:6.0f} MiB{quality}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="builtin:suzanne", help="mesh source (see render.py)")
    p.add_argument("--obj-id", type=int, help="object id in a BOP folder")
    p.add_argument("--engines", default="cycles,workbench")
    p.add_argument("--sizes", default="64,224")
    p.add_argument("--views", type=int, default=24, help="timed views per configuration")
    p.add_argument("--psnr-views", type=int, default=8, help="views compared with the reference")
    p.add_argument("--reference-samples", type=int, default=1024)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every run (JSON value)")
    p.add_argument("--lm-bank", action="store_true", help="also time a full lm bank at 224 px")
    p.add_argument("--inplane-bank", action="store_true",
                   help="also time 6 views x 36 in-plane (rotate) at 224 px")
    p.add_argument("--cache", type=Path, default=ROOT / "out" / "bench_cache")
    p.add_argument("--blender", help="run the renders in this Blender binary (e.g. "
                                     "/usr/bin/blender) instead of bpy")
    p.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = p.parse_args(argv)
    if args.worker:
        kind, spec = args.worker[0], json.loads(args.worker[1])
        result = (worker_render if kind == "render" else worker_bank)(spec)
        print("RESULT " + json.dumps(result), flush=True)
        if "--python" in sys.argv:  # inside the Blender binary: leave with the status
            os._exit(0)
        return 0
    global BLENDER
    BLENDER = args.blender
    args.obj_ids = [args.obj_id] if args.obj_id is not None else None
    args.overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    args.cache.mkdir(parents=True, exist_ok=True)
    if BLENDER:
        version = subprocess.run([BLENDER, "--version"], capture_output=True, text=True,
                                 env={**os.environ, "PATH": "/usr/bin"}).stdout.split("\n")[0]
    else:
        import bpy

        version = f"bpy {bpy.app.version_string}"
    print(f"model {args.models}{'' if args.obj_id is None else f' obj {args.obj_id}'}, "
          f"{args.views} lm views; {version}")
    with tempfile.TemporaryDirectory() as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            ref = None
            for engine in args.engines.split(","):
                spec = {"engine": engine, "size": size, "models": args.models,
                        "obj_ids": args.obj_ids, "views": _views(args.views),
                        "overrides": args.overrides, "images": f"{tmp}/{engine}{size}.npz"}
                result = _run_worker("render", spec)
                psnr = None
                if engine == "cycles":
                    ref = ref or _reference(args, size, args.cache)
                    imgs = np.load(spec["images"])
                    k = len(ref["rgb"])
                    psnr = psnr_in_mask(imgs["rgb"][:k], ref["rgb"], ref["mask"])
                info = result["engine_info"]
                detail = (f"{info.get('samples')} spp, {info.get('denoiser')}"
                          if engine == "cycles" else
                          f"AA {args.overrides.get('workbench_aa', '8')}")
                print(_row(f"{engine} {size}x{size} ({detail})", result, size, psnr), flush=True)
        banks = []
        if args.lm_bank:
            banks.append(("lm bank, 301 x 224 px, HDF5", {"level": 3, "hemisphere": "upper",
                                                          "inplane_steps": 1}))
        if args.inplane_bank:
            banks.append(("6 views x 36 in-plane (rotate), 224 px", {"level": 0,
                          "hemisphere": "upper", "inplane_steps": 36}))
        for label, vp in banks:
            result = _run_worker("bank", {"models": args.models, "obj_ids": args.obj_ids,
                                          "size": 224, "viewpoints": vp,
                                          "overrides": args.overrides,
                                          "out": f"{tmp}/bank.h5"})
            print(_row(label, result, None, None)
                  + f"  total {result['seconds']:.1f} s, {result['size_mib']:.1f} MiB"
                  + ("" if vp["inplane_steps"] > 1 else
                     f"{' ok' if result['seconds'] < 120 else ' (target 120 s)'}"), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
