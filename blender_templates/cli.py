"""Command line of the renderer: ``python scripts/render.py ARGS`` or
``blender --background --python scripts/render.py -- ARGS``.

Exit codes: 0 success; 1 runtime failure (Blender error; ``OUT.partial`` is kept for
``--resume``); 2 bad arguments or bad input, including options that do not apply and an ``--out``
that another writer holds (nothing is left behind; every object is checked before the bank is
opened, but a refusal met while rendering, e.g. an empty template, after rows were committed
keeps ``OUT.partial`` for ``--resume`` and the message says so); 130 interrupted (Ctrl-C /
SIGINT; 143 for SIGTERM): ``OUT.partial`` is kept for ``--resume`` when it has committed rows,
else removed. The codes and the runner are the project's one (``template_bank.command``).
"""


import sys
import traceback
from pathlib import Path

from template_bank import interrupt
from template_bank.command import EXIT_FAILED, EXIT_OK, run_command
from template_bank.exceptions import DiskFullError
from template_bank.partial import partial_path, settle

from .command import argcheck, options
from .command.parser import build_parser
from .errors import InputError, TemplateRenderError


def make_job(args):
    """(Job, config) from parsed arguments; raises InputError for bad values (QueryJob and
    (config, query config) with --mode queries)."""
    from .objects.sources import discover
    from .templates.job import Job

    argcheck.refuse_inapplicable(args)
    argcheck.apply_defaults(args)
    cfg, qcfg = options.configs(args)
    viewpoints = options.viewpoints(args) if args.mode == "templates" else None
    frames = args.mode == "queries" and cfg["full_frame"]
    out = args.out if frames else options.check_out(args)  # a BOP folder: frames.check_frames_out
    sources = discover(args.models, args.obj_ids, args.units)
    if frames:
        argcheck.refuse_inputs_inside(out, sources, args)
    else:
        argcheck.refuse_out_is_input(out, sources, args)
    run = _run_options(args)
    if args.mode == "queries":
        from .objects.training import refuse_test_objects
        from .queries.job import QueryJob, plan

        if qcfg["purpose"] == "training":
            refuse_test_objects(sources, "query scenes (training data); a synthetic test set "
                                         "takes --test-set")
        plan(len(sources), args.num_queries, args.num_shards, args.shard_index)
        return QueryJob(sources, out, args.num_queries, **run), (cfg, qcfg)
    try:
        from .templates.plan import shard_groups

        shard_groups(1, viewpoints.views(), args.num_shards, args.shard_index)
    except ValueError as err:
        raise InputError(str(err)) from err
    return Job(sources, viewpoints, out, args.preset, **run), cfg


def _run_options(args) -> dict:
    """The ``jobs.JobOptions`` of the parsed arguments (``--models`` resolved when it names
    files, so that the stored config does not depend on the working directory)."""
    named = args.models.startswith(("builtin:", "training:"))
    return {"models": args.models if named else str(Path(args.models).resolve()),
            "recenter": args.recenter, "num_shards": args.num_shards,
            "shard_index": args.shard_index, "resume": args.resume,
            "overwrite": args.overwrite, "progress": not args.quiet}


def _failed(out: Path, err: Exception) -> int:
    """Exit code and message of a failed job (bad input: 2, anything else: 1)."""
    if interrupt.requested():  # e.g. Blender turned the Ctrl-C into an operator error: the
        raise KeyboardInterrupt from err  # runner settles OUT.partial and exits 130 / 143
    if isinstance(err, TemplateRenderError):
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    if isinstance(err, DiskFullError):  # one line; the partial is kept only if resumable
        print(f"error: {err} ({settle(out)})", file=sys.stderr)
        return EXIT_FAILED
    traceback.print_exc()
    kept = partial_path(out).exists()  # said only when true
    print(f"error: {type(err).__name__}: {err}" + (f"\n({out}.partial kept; rerun with --resume "
          f"to continue)" if kept else ""), file=sys.stderr)
    return EXIT_FAILED


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (without the program name), render, print the summary; exit code."""
    args = build_parser().parse_args(argv)  # a bad command line exits 2 here
    return run_command("render", lambda: _run(args), on_interrupt=lambda: settle(args.out))


def _run(args) -> int:
    """The job; its own errors become their exit codes here (the renderer's messages, the
    traceback of an unforeseen one), an interrupt goes on to the runner."""
    try:
        job, cfg = make_job(args)
        if args.mode == "queries" and cfg[0]["full_frame"]:
            from .queries.frames import run_frame_job

            result = run_frame_job(job, *cfg)
        elif args.mode == "queries":
            from .queries.job import run_query_job

            result = run_query_job(job, *cfg)
        else:
            from .templates.job import run_job

            result = run_job(job, cfg)
    except Exception as err:  # noqa: BLE001 - report and keep OUT.partial
        return _failed(args.out, err)
    engine = result.engine
    detail = (f"{engine.get('samples')} spp, denoiser {engine.get('denoiser')}"
              if engine.get("engine") == "cycles" else engine.get("engine"))
    print(f"done ({engine.get('engine')}, Blender {engine.get('blender')}, {detail}): "
          f"{result.line()}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
