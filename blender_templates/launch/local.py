"""Render a bank as parallel shards on this machine, then merge them into one bank.

    python -m blender_templates.launch --jobs 2 -- --models PATH --preset lm --out bank.h5

Everything after ``--`` is passed to ``scripts/render.py`` (without ``--num-shards`` /
``--shard-index``, which the launcher adds). Shard ``i`` of ``K`` is written to
``bank.shard001-of-004.h5`` beside ``--out``; when all shards are complete they are joined with
``template_bank.merge_banks`` into ``--out`` and removed (``--keep-shards`` keeps them). A
failed or interrupted launch keeps the shards and their ``.partial`` files: rerun the same
command with ``--resume`` (after ``--``) to continue. Each shard gets ``--threads`` =
cores / jobs unless the render arguments set it.

On a cluster, run one shard per task and merge at the end, e.g. a SLURM job array
(``render.sbatch``)::

    #!/bin/bash
    #SBATCH --array=0-15 --cpus-per-task=4 --requeue
    python scripts/render.py --models models/ --preset tless \\
        --out shards/s$SLURM_ARRAY_TASK_ID.h5 --num-shards 16 \\
        --shard-index $SLURM_ARRAY_TASK_ID --threads 4 --resume --quiet

and a merge that runs only if every task succeeded::

    jid=$(sbatch --parsable render.sbatch)
    sbatch --dependency=afterok:$jid --kill-on-invalid-dep=yes \\
        --wrap 'python -m template_bank merge bank.h5 $(ls shards/s*.h5 | sort -V)'

(``--resume`` makes a requeued task continue where it stopped, taking over its earlier run's
``OUT.lock``; ``merge`` refuses a set with a missing shard or shards of different settings, so a
failed task cannot be skipped silently.) With Ray installed
(``pip install ray``), :mod:`blender_templates.launch.ray_tasks` does the same on a Ray cluster.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "render.py"


def split_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """(launcher args, render args) split at the first ``--``."""
    if "--" not in argv:
        return argv, []
    i = argv.index("--")
    return argv[:i], argv[i + 1:]


def out_path(render_args: list[str]) -> Path:
    """The ``--out`` of the render arguments (``--out X`` or ``--out=X``)."""
    for i, arg in enumerate(render_args):
        if arg == "--out" and i + 1 < len(render_args):
            return Path(render_args[i + 1])
        if arg.startswith("--out="):
            return Path(arg.split("=", 1)[1])
    raise SystemExit("error: the render arguments (after --) need --out BANK.h5")


def shard_paths(out: Path, num_shards: int) -> list[Path]:
    return [out.with_name(f"{out.stem}.shard{i:03d}-of-{num_shards:03d}{out.suffix}")
            for i in range(num_shards)]


def shard_command(render_args: list[str], shard: Path, index: int, num_shards: int,
                  threads: int, blender: str | None) -> list[str]:
    """The command that renders one shard (``blender`` = path of a Blender binary, or None)."""
    args, skip = [], False
    for arg in render_args:
        if skip:
            skip = False
            continue
        if arg == "--out":
            skip = True
            continue
        if arg.startswith("--out="):
            continue
        args.append(arg)
    args += ["--out", str(shard), "--num-shards", str(num_shards), "--shard-index", str(index),
             "--quiet"]
    if "--threads" not in render_args and not any(a.startswith("--threads=")
                                                  for a in render_args):
        args += ["--threads", str(threads)]
    if blender:
        return [blender, "--background", "--factory-startup", "--python", str(SCRIPT), "--",
                *args]
    return [sys.executable, str(SCRIPT), *args]


def _run_all(commands: list[list[str]], jobs: int) -> list[int]:
    """Run commands with at most ``jobs`` at a time; returns their exit codes in order."""
    pending = list(enumerate(commands))
    running: dict[int, subprocess.Popen] = {}
    codes = [0] * len(commands)
    while pending or running:
        while pending and len(running) < jobs:
            i, cmd = pending.pop(0)
            running[i] = subprocess.Popen(cmd)
        time.sleep(0.2)
        for i, proc in list(running.items()):
            if proc.poll() is not None:
                codes[i] = proc.returncode
                print(f"shard {i}: {'done' if proc.returncode == 0 else 'FAILED'} "
                      f"(exit {proc.returncode})", file=sys.stderr, flush=True)
                del running[i]
    return codes


def main(argv: list[str] | None = None) -> int:
    mine, render_args = split_args(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m blender_templates.launch",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--jobs", type=int, default=2, help="shards rendered at the same time")
    p.add_argument("--num-shards", type=int, help="number of shards (default: --jobs)")
    p.add_argument("--blender", help="run shards with this Blender binary instead of bpy")
    p.add_argument("--keep-shards", action="store_true", help="keep shard files after merging")
    args = p.parse_args(mine)
    if not render_args:
        p.error("give the render arguments after --, e.g. -- --models PATH --out bank.h5")
    if any(a.startswith(("--num-shards", "--shard-index")) for a in render_args):
        p.error("--num-shards / --shard-index are set by the launcher; put --num-shards before --")
    if args.jobs < 1 or (args.num_shards is not None and args.num_shards < 1):
        p.error("--jobs and --num-shards must be >= 1")
    out = out_path(render_args)
    num_shards = args.num_shards or args.jobs
    shards = shard_paths(out, num_shards)
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    commands = [shard_command(render_args, s, i, num_shards, threads, args.blender)
                for i, s in enumerate(shards)]
    start = time.perf_counter()
    codes = _run_all(commands, args.jobs)
    if any(codes):
        bad = [i for i, c in enumerate(codes) if c]
        print(f"error: shard(s) {bad} failed; shards kept; rerun with --resume after -- to "
              f"continue", file=sys.stderr)
        return max(codes)
    from template_bank import BankError, merge_banks

    try:
        merged = merge_banks(out, shards, overwrite="--overwrite" in render_args
                             or "--resume" in render_args)
    except BankError as err:
        print(f"error: merge failed: {err}", file=sys.stderr)
        return 1
    if not args.keep_shards:
        for shard in shards:
            shard.unlink(missing_ok=True)
    from template_bank import Bank

    with Bank(merged) as bank:
        n = len(bank)
    seconds = time.perf_counter() - start
    print(f"done: {merged}: {n} templates from {num_shards} shards ({args.jobs} jobs) in "
          f"{seconds:.1f} s, {n / seconds:.2f} templates/s, "
          f"{merged.stat().st_size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
