"""Evaluate a checkpoint: retrieval over template banks, the paper's metrics, a report folder
(``evaluate(args)``: the run of ``python -m matcher.eval``, whose flags are in
``matcher.evaluation.cli``).

    python -m matcher.eval --checkpoint runs/base --bank bank.h5 --queries q.h5 --out eval/
    python -m matcher.eval --checkpoint runs/base --bank lm_bank.h5 \\
        --queries unseen_lm.h5 unseen_lmo.h5 --ablations --out eval/   # Table-2 columns + rows
    python -m matcher.eval ... --known-object --vsd --models /data/bop/tless/models_cad  # T-LESS

Template features come from the banks' ``/features`` group (``python -m matcher.index``);
missing ones are computed and stored first; features of another checkpoint are an error unless
``--reindex``. The report (``metrics.json``, ``metrics.csv``, ``predictions.csv``, ``table2.md``,
``report.md``, ``figures/``; see ``matcher/evaluation/report.py``) is written to ``OUT.partial`` and
renamed to ``--out`` when complete, so a failed or interrupted run never leaves a report that
looks finished. Every report holds ``eval_report.json`` (the files eval wrote): an existing
``--out`` is replaced only with ``--overwrite`` and only when it is such a report holding
nothing else; any other non-empty folder or a file is refused (``matcher/guard.py``). All
arguments and input files (geometry of every bank, ``--objects``, each query set's objects,
``--vsd`` meshes) are checked before any compute. Banks (templates or queries) whose image size
differs from the model's input size are refused unless ``--resize`` (the rule:
``matcher.nets.image_input.fit``). The checkpoint is resolved once
(``matcher.nets.checkpoint.Checkpoint``) and the scoring is fixed before any compute
(``matcher.search.scoring.Scoring``: Sim* at ``--delta``, else at the checkpoint's delta);
``--ablations`` derives its rows from it (without O, without M, both at that delta, then the
``--deltas`` sweep) and each row's scoring is recorded in ``metrics.json``.

Exit codes: 0 done, 2 bad input (the message names the file or argument), 1 a failed run,
130 interrupted (``OUT.partial`` removed).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from matcher import guard
from matcher.engine.engine import default_scoring
from matcher.evaluation import input_checks as inputs
from matcher.evaluation.evaluator import (
    EvalError,
    Evaluation,
    Variant,
    ablation_variants,
    label_of,
)
from matcher.evaluation.metrics import summarize
from matcher.evaluation.refined import (
    bop_errors,
    load_models,
    pose_errors,
    pose_summary,
    refine_predictions,
)
from matcher.evaluation.report import one_decimal
from matcher.evaluation.seen_checks import set_warnings, trained_objects
from matcher.nets.checkpoint import Checkpoint
from matcher.nets.image_input import check_size
from matcher.refine import Refiner
from matcher.refine import make_config as make_refine_config
from matcher.search.feature_store import RESIZE_HOW
from matcher.search.query_rotation import parse_rotations
from matcher.search.scoring import Scoring

PROTOCOLS = {"all-objects": "search over the templates of every object of the test group",
             "known-object": "search over the templates of the query's object only"}


def _variants(args, is_global: bool, base: Scoring, sweep: list[float]) -> list[Variant]:
    """The rows of the report: ``base`` (the run's Scoring), and with ``--ablations`` its
    ablations and the ``sweep`` of ``--deltas`` (both from the preflight)."""
    if is_global:  # one cosine per pair: the mask / occlusion switches do not apply
        return [Variant("cosine (global)")]
    return ablation_variants(base, sweep) if args.ablations else [Variant(scoring=base)]


def vsd_errors(ev: Evaluation, qbank, pred: dict, models_dir: Path) -> np.ndarray:
    from matcher.data.bop import model_path
    from matcher.evaluation.vsd import pose_vsd
    from posekit.bop.io import read_ply

    meshes, out = {}, np.full(len(pred["row"]), np.nan)
    has_depth = "depth" in qbank.fields
    # VSD's visibility test needs the scene's depth (occluders included). Synthetic query sets
    # rendered before blender_templates stored the scene depth (config queries.depth =
    # "scene") hold the target alone: occluded pixels would count as visible.
    cfg = qbank.config if isinstance(qbank.config, dict) else {}
    if has_depth and cfg.get("mode") == "queries" and \
            (cfg.get("queries") or {}).get("depth") != "scene":
        raise EvalError(f"--vsd: {qbank.path} is a synthetic query set whose depth is the target "
                        f"rendered alone (no queries.depth = 'scene' in its config): VSD would "
                        f"ignore the occluders; re-render it with scripts/render.py --mode "
                        f"queries")
    for i, r in enumerate(pred["row"]):
        obj = int(pred["obj_id"][i])
        if obj not in meshes:
            path = model_path(models_dir, obj)
            if not path.is_file():
                raise EvalError(f"--vsd: no mesh {path} for object {obj}")
            meshes[obj] = read_ply(path)
        if not np.isfinite(pred["pred_t_m2c"][i]).all():
            continue
        m = meshes[obj]
        row = qbank.row(int(r))
        depth = qbank.read("depth_mm", int(r)) if has_depth else np.zeros(row["mask"].shape)
        out[i] = pose_vsd(m.vertices_mm, m.faces, row["K"], pred["pred_R_m2c"][i],
                          pred["pred_t_m2c"][i], row["R_m2c"], row["t_m2c"], depth,
                          row["mask"].shape)
    return out


def _figures(ev: Evaluation, qbank, feats, pred, out: Path, label: str, n: int) -> dict:
    from matcher.evaluation.figures import bar_chart, qualitative_grid

    t = ev.templates
    figs = {}
    if n > 0 and len(pred["row"]):
        pick = np.unique(np.linspace(0, len(pred["row"]) - 1, min(n, len(pred["row"]))).round()
                         .astype(int))
        rows, have = [], set(t.obj.tolist())
        for i in pick:
            r, b = int(pred["row"][i]), int(pred["pred_template"][i])
            if b < 0 or int(pred["obj_id"][i]) not in have:  # no prediction / no GT template
                continue
            gt = ev.gt_template(qbank.read("view_dir", r), int(pred["obj_id"][i]),
                                qbank.read("R_m2c", r))
            f = feats[i] if feats.ndim == 4 else feats[i, pred["rotation_index"][i]]
            heat = (np.full((1, 1), np.nan) if ev.model.is_global
                    else ev.index.cell_similarity(f, b))
            rows.append({"query": qbank.read("rgb", r), "gt_template": t.image(gt),
                         "pred_template": t.image(b), "heat": heat,
                         "caption": f"obj {pred['obj_id'][i]} -> {pred['pred_obj'][i]}  err "
                                    f"{pred['pose_error_deg'][i]:.1f} deg  score "
                                    f"{pred['score'][i]:.2f}",
                         "correct": bool(pred["acc15"][i])})
        name = f"figures/qualitative_{label}.png"
        if rows:
            qualitative_grid(rows, out / name,
                             title=f"{label}: query | GT | retrieved | similarity")
            figs["qualitative"] = name
    s = summarize({k: pred[k] for k in ("obj_ok", "pose_error_deg", "acc15")}, pred["obj_id"])
    values = {f"obj {o} {t.names.get(int(o), '')}".strip(): 100 * v["acc15"]
              for o, v in s["per_object"].items()}
    name = f"figures/per_object_acc15_{label}.png"
    bar_chart(values, out / name, title=f"Acc15 per object ({label})")
    figs["bars"] = name
    return figs


def _refine_config(args) -> dict | None:
    """The refinement config of ``--set-refine`` (checked before any compute)."""
    if args.set_refine and not args.refine:
        raise inputs.InputError("--set-refine goes with --refine")
    if not args.refine:
        return None
    over = {}
    for item in args.set_refine:
        key, sep, value = item.partition("=")
        if not sep:
            raise inputs.InputError(f"--set-refine {item!r}: expected KEY=VALUE")
        try:
            over[key] = json.loads(value)
        except ValueError:
            over[key] = value
    try:
        return make_refine_config(over)
    except ValueError as err:
        raise inputs.InputError(f"--set-refine: {err}") from None


def _pose_scores(ev, qbank, rows, pred: dict, models) -> dict:
    """Rotation / translation errors of ``pred`` (added to it) and their medians; with
    ``models``, MSSD / MSPD per query and the average recalls."""
    pred.update(pose_errors(pred, qbank, rows, ev.templates.symmetry))
    if models is not None:
        pred.update(bop_errors(pred, qbank, rows, models))
    return pose_summary(pred, qbank, rows, models)


def _print_line(label: str, name: str, s: dict) -> None:
    ar = "".join(f", {k} {s[k]:.3f}" for k in ("AR_MSSD", "AR_MSPD", "AR") if k in s)
    extra = f", {s['refine_fallbacks']} fallbacks" if "refine_fallbacks" in s else ""
    print(f"{label} [{name}]: Acc15 {100 * s['acc15']:.1f} +- {100 * s['acc15_se']:.1f} %, "
          f"recognition {100 * s['recognition']['overall']:.1f} %, mean pose error "
          f"{one_decimal(s['mean_pose_error_deg'])} deg, median rotation error "
          f"{one_decimal(s.get('median_rotation_error_deg'))} deg, median translation error "
          f"{one_decimal(s.get('median_translation_error_mm'))} mm{ar} ({s['queries']} queries, "
          f"{s['failures']} without a prediction{extra})")


def _check_run_args(args) -> tuple[str, Path, tuple]:
    """The protocol, the report folder and the query rotations: the arguments refused before
    the preflight opens any file."""
    protocol = "known-object" if args.known_object else args.protocol
    if protocol not in PROTOCOLS:
        raise EvalError(f"--protocol {protocol!r} does not exist; choose one of "
                        f"{sorted(PROTOCOLS)}")
    if args.vsd and not args.models:
        raise EvalError("--vsd needs --models DIR (the object meshes)")
    out = Path(args.out)
    try:
        rotations = parse_rotations(args.query_rotations)
    except ValueError as err:
        raise EvalError(str(err)) from None
    return protocol, out, rotations


def _results_header(args, ck: Checkpoint, ev: Evaluation, protocol: str, objects,
                    rotations) -> dict:
    """What ``metrics.json`` records of the run itself; the query sets fill ``sets``."""
    return {"method": args.label or ev.model.config["name"], "model": ev.model.config,
            "checkpoint": str(args.checkpoint), "checkpoint_sha256": ev.sha,
            "trained_on": ck.config.get("banks", {}), "banks": [str(b) for b in args.bank],
            "templates": len(ev.index), "protocol": f"{protocol}: {PROTOCOLS[protocol]}"
            + ("" if protocol == "known-object" else
               f" ({'--objects' if objects else args.group})"),
            "template_objects": sorted(set(ev.templates.obj.tolist())),
            "object_names": {str(k): v for k, v in ev.templates.names.items()},
            "search_backend": ev.index.backend, "search_store": ev.index.store,
            "search_plan": "exhaustive" if ev.plan is None else
            f"coarse-to-fine ({len(ev.plan.coarse)} coarse rows, keep {ev.plan.keep})",
            "query_rotations_deg": list(rotations),
            "sets": {},
            "trained_objects": trained_objects(ck.config)}


def _pose_models(args, ev: Evaluation, qbanks):
    """The ``--models`` meshes of the objects both templates and query sets hold (None
    without ``--models``); diameters and symmetries come from the banks' objects tables."""
    wanted = sorted(set(ev.templates.obj.tolist()) & inputs.bank_objects(qbanks))
    t = ev.templates
    return load_models(args.models, wanted, {o: {"diameter": t.diameter_mm[o],
                                                 **t.symmetry.get(o, {})} for o in wanted}
                       ) if args.models else None


@dataclass(frozen=True)
class _Run:
    """What every query set of one run shares."""

    args: object
    ev: Evaluation
    known: bool  # the known-object protocol
    objects: object  # --objects, parsed (None: the group of each set)
    base: Scoring
    sweep: list[float]
    refiner: Refiner | None
    models: dict | None
    tmp: Path  # the OUT.partial folder the figures go to


def _run_variant(run: _Run, qbank, rows, feats, variant: Variant,
                 first: bool) -> tuple[dict, dict]:
    """Predictions and summary of one variant; the first one (the run's scoring) also gets
    translations, VSD (inside its timing) and the pose errors."""
    ev = run.ev
    ts = time.perf_counter()
    pred = ev.run(qbank, rows, feats, variant, run.known, with_translation=first,
                  group=run.args.group)
    if first and run.args.vsd:
        pred["vsd_error"] = vsd_errors(ev, qbank, pred, Path(run.args.models))
    s = summarize(pred, pred["obj_id"])
    s["scoring"] = None if ev.model.is_global else variant.scoring.as_dict()
    s["search_ms_per_query"] = 1000 * (time.perf_counter() - ts) / max(len(rows), 1)
    if first:
        s.update(_pose_scores(ev, qbank, rows, pred, run.models))
    return pred, s


def _add_refined(run: _Run, qbank, rows, feats, pred: dict, variant: Variant, label: str,
                 entry: dict, predictions: dict) -> None:
    """The variant 'refined': ``pred`` (the run's scoring) refined by ``run.refiner``."""
    ref = refine_predictions(run.ev, run.refiner, qbank, rows, feats, pred, variant,
                             run.args.group, run.known)
    rs = summarize(ref, ref["obj_id"])
    rs.update(_pose_scores(run.ev, qbank, rows, ref, run.models))
    entry["variants"]["refined"] = rs
    predictions[f"{label}_refined"] = ref
    _print_line(label, "refined", rs)


def _evaluate_set(run: _Run, qbank, label: str, trained, predictions: dict,
                  figures: dict) -> dict:
    """One query set's entry of ``metrics.json``; its predictions (the run's scoring, and
    refined) go to ``predictions``, its figures to ``figures``."""
    ev, args = run.ev, run.args
    rows, counts = ev.select_queries(qbank, run.objects)
    q_obj = qbank.read("obj_id").astype(np.int64)[rows]
    searched = ev.searched_objects(q_obj, run.known, args.group)
    feats = ev.query_features(qbank, rows)
    entry = {"file": str(qbank.path), "counts": counts, "searched_objects": searched,
             "warnings": set_warnings(label, q_obj, searched, run.known, trained),
             "variants": {}}
    for k, variant in enumerate(_variants(args, ev.model.is_global, run.base, run.sweep)):
        pred, s = _run_variant(run, qbank, rows, feats, variant, k == 0)
        entry["variants"][variant.name] = s
        if k == 0:
            predictions[label] = pred
            figures[label] = _figures(ev, qbank, feats, pred, run.tmp, label, args.figures)
        _print_line(label, variant.name, s)
        if k == 0 and run.refiner is not None:
            _add_refined(run, qbank, rows, feats, pred, variant, label, entry, predictions)
    return entry


def evaluate(args) -> Path:
    from matcher.evaluation.report import write_report

    protocol, out, rotations = _check_run_args(args)
    ck, (base, sweep), objects, qbanks = _preflight(args, out)  # every input, first
    refine_cfg = _refine_config(args)
    t0 = time.perf_counter()
    ev = Evaluation(ck, args.bank, device=args.device, reindex=args.reindex,
                    progress=not args.no_progress, batch=args.batch, objects=objects,
                    unmasked=args.ablations, store=args.store,
                    coarse_to_fine=args.coarse_to_fine, query_rotations=rotations)
    tmp = guard.start_report(out)
    results = _results_header(args, ck, ev, protocol, objects, rotations)
    predictions, figures = {}, {}
    refiner = Refiner(ev.model, ev.templates, refine_cfg) if args.refine else None
    if refiner is not None:
        results["refine"] = refiner.cfg
    run = _Run(args, ev, protocol == "known-object", objects, base, sweep, refiner,
               _pose_models(args, ev, qbanks), tmp)
    for qbank in qbanks:
        label = label_of(qbank.path)
        results["sets"][label] = _evaluate_set(run, qbank, label, results["trained_objects"],
                                               predictions, figures)
    results["seconds"] = time.perf_counter() - t0
    write_report(results, tmp, predictions, figures)
    return guard.finish_report(tmp, out, args.overwrite)


def _preflight(args, out: Path):
    """Refuse bad arguments and input files before the features and the search are computed:
    the output folder, the checkpoint (resolved here, once), --delta / --deltas, every bank's
    geometry and image size (the one size check), --objects, each query set's objects, the
    --vsd meshes. Returns the ``Checkpoint``, the run's ``Scoring`` (``--delta``, else the
    checkpoint's), the ``--deltas`` sweep, the objects and the open query sets."""
    guard.check_report_out(out, args.overwrite)
    ck = Checkpoint.resolve(args.checkpoint)  # a bad checkpoint or config: refused now
    size = ck.input_size
    if args.batch is not None and args.batch < 1:
        raise inputs.InputError(f"--batch {args.batch}: must be >= 1")
    given, sweep = inputs.parse_scoring(args.delta, args.deltas, args.ablations)
    base = default_scoring(ck) if given is None else given
    objects = inputs.parse_objects(args.objects)
    tbanks = inputs.open_banks(args.bank, "--bank")
    have = inputs.bank_objects(tbanks)
    try:
        for b in tbanks:
            check_size(b, size, args.resize, RESIZE_HOW)
    finally:
        for b in tbanks:
            b.close()  # the features may be (re)written into these files next
    inputs.check_objects(objects, have, args.bank)
    qbanks = inputs.open_banks(args.queries, "--queries")
    for qb in qbanks:
        inputs.check_query_set(qb, have, objects)
        check_size(qb, size, args.resize, RESIZE_HOW)
    if args.vsd or args.models:
        want = have if objects is None else have & set(objects)
        inputs.check_meshes(args.models, inputs.bank_objects(qbanks) & want)
    return ck, (base, sweep), objects, qbanks
