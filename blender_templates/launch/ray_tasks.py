"""Render shards as Ray tasks (optional; ``pip install ray``), then merge them.

    python -m blender_templates.launch.ray_tasks --jobs 8 [--address auto] -- --models ... \\
        --out bank.h5

Same arguments and shard files as :mod:`blender_templates.launch.local`; each shard runs
``scripts/render.py --resume`` in a subprocess of a Ray task that reserves ``--threads`` CPUs
(default: cores of this machine / jobs). A shard that fails at run time (exit status 1: a
crash, a killed worker, a lost node) raises, so Ray retries it up to ``--retries`` times, and
the retry resumes from the rows the failed attempt committed; bad input (exit status 2) is not
retried. The shard files must be on storage every node can reach (the ``--out`` folder).
Without Ray installed, this module exits with a message.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from .local import ROOT, out_path, shard_command, shard_paths, split_args


def _merge(out, shards, overwrite: bool, keep: bool) -> int:
    from template_bank import BankError, merge_banks

    try:
        merged = merge_banks(out, shards, overwrite=overwrite)
    except BankError as err:
        print(f"error: merge failed: {err}", file=sys.stderr)
        return 1
    if not keep:
        for shard in shards:
            shard.unlink(missing_ok=True)
    print(f"done: {merged} from {len(shards)} shards")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        import ray
    except ImportError:
        print("error: ray is not installed; pip install ray (or use python -m "
              "blender_templates.launch on one machine)", file=sys.stderr)
        return 1
    mine, render_args = split_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m blender_templates.launch.ray_tasks",
                                description=__doc__)
    p.add_argument("--jobs", type=int, default=2, help="number of shards (Ray tasks)")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--threads", type=int, help="CPUs per task (default: cores / jobs)")
    p.add_argument("--retries", type=int, default=2,
                   help="Ray retries of a shard that failed at run time (resumed each time)")
    p.add_argument("--keep-shards", action="store_true")
    args = p.parse_args(mine)
    if not render_args:
        p.error("give the render arguments after --")
    out = out_path(render_args)
    shards = shard_paths(out, args.jobs)
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.jobs)
    resume = [] if "--resume" in render_args else ["--resume"]
    commands = [shard_command(render_args + resume, s, i, args.jobs, threads, None)
                for i, s in enumerate(shards)]
    ray.init(address=args.address, ignore_reinit_error=True, log_to_driver=False)

    @ray.remote(num_cpus=threads, max_retries=args.retries, retry_exceptions=True)
    def run(command: list[str]) -> int:
        code = subprocess.run(command, cwd=str(ROOT)).returncode
        if code == 1:  # a run-time failure: raise so that Ray retries (the retry resumes)
            raise RuntimeError(f"shard command failed with exit status 1: {command}")
        return code

    start = time.perf_counter()
    try:
        codes = ray.get([run.remote(c) for c in commands])
    except ray.exceptions.RayTaskError as err:
        print(f"error: a shard still failed after {args.retries} retries: {err}",
              file=sys.stderr)
        return 1
    finally:
        if args.address is None:
            ray.shutdown()  # the local Ray this call started
    if any(codes):
        print(f"error: shards {[i for i, c in enumerate(codes) if c]} failed; rerun with "
              f"--resume after --", file=sys.stderr)
        return 1
    print(f"rendered {len(shards)} shards in {time.perf_counter() - start:.1f} s")
    return _merge(out, shards, "--overwrite" in render_args or "--resume" in render_args,
                  args.keep_shards)


if __name__ == "__main__":
    raise SystemExit(main())
