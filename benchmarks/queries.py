"""Query-scene benchmark: scenes (query crops) per second and peak memory, per size.

    python benchmarks/queries.py [--sizes 224,64] [--scenes 20] [--backgrounds auto]

For every size a fresh worker process builds the query scene (renderer, distractor pool,
backgrounds), loads one training object, makes one warm-up scene, then times ``--scenes``
scenes (target-only render + full-scene render + compositing + augmentation, re-sampled scenes
included; no HDF5) and reports queries/s, s/query, re-sampled scenes and peak resident memory
(``resource.getrusage``). Target on the 2-core development machine: >= 2 queries/s at 224 px.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {224: 2.0}


def worker(size: int, scenes: int, backgrounds: str, obj_id: int) -> dict:
    from blender_templates.config import make_config
    from blender_templates.objects.sources import discover
    from blender_templates.queries.backgrounds import Backgrounds
    from blender_templates.queries.compose import make_scene
    from blender_templates.queries.config import make_query_config
    from blender_templates.queries.scene import QueryScene
    from blender_templates.scene.render import Renderer

    cfg = make_config({"size_px": size})
    q = make_query_config({"backgrounds": backgrounds})
    r = Renderer(cfg, size, size)
    qs = QueryScene(r, q["pool_size"], q["lights"][1])
    loaded = r.set_object(discover("training:all", [obj_id])[0])
    qs.prepare_target()
    bgs = Backgrounds(q)
    make_scene(qs, bgs, loaded, q, cfg, size, [99, obj_id, 0])  # warm-up
    start, resampled = time.perf_counter(), 0
    for i in range(scenes):
        _, n = make_scene(qs, bgs, loaded, q, cfg, size, [1, obj_id, i])
        resampled += n
    seconds = time.perf_counter() - start
    return {"size": size, "scenes": scenes, "seconds": seconds, "queries_per_s": scenes / seconds,
            "s_per_query": seconds / scenes, "resampled": resampled,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "engine": r.engine_info, "backgrounds": backgrounds, "obj_id": obj_id}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="224,64")
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--backgrounds", default="auto")
    p.add_argument("--obj-id", type=int, default=1007)
    p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.scenes, a.backgrounds, a.obj_id)))
        return 0
    rows = []
    for size in (int(s) for s in a.sizes.split(",")):
        proc = subprocess.run([sys.executable, __file__, "--worker", str(size), "--scenes",
                               str(a.scenes), "--backgrounds", a.backgrounds, "--obj-id",
                               str(a.obj_id)], capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return 1
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"{'size':>5} {'queries/s':>10} {'s/query':>8} {'resampled':>9} {'peak MiB':>9}  engine")
    ok = True
    for r in rows:
        e = r["engine"]
        target = TARGETS.get(r["size"])
        verdict = "ok" if target is None or r["queries_per_s"] >= target else "MISSED"
        flag = "" if target is None else f" (target >= {target:.1f}: {verdict})"
        ok &= target is None or r["queries_per_s"] >= target
        print(f"{r['size']:>5} {r['queries_per_s']:>10.2f} {r['s_per_query']:>8.3f} "
              f"{r['resampled']:>9} {r['peak_rss_mib']:>9.0f}  {e['engine']} {e['blender']} "
              f"{e.get('samples')} spp {e.get('denoiser')}{flag}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
