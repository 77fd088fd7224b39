"""matcher.index and matcher.eval end to end on tiny banks: files, numbers, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")
pytest.importorskip("PIL")

import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from template_bank import Bank  # noqa: E402


def _run_dir(path, name="base", seed=0):
    torch.manual_seed(seed)
    model = build_model(name, input_size=32, feature_dim=8)
    ckpt.save(path, model, {"banks": {}, "step": 0, "epoch": 0})
    return str(path)


def _copy(bank, tmp_path, name="t.h5") -> Path:
    """A private copy of the shared bank: evaluation writes /features into it."""
    local = tmp_path / name
    local.write_bytes(Path(bank).read_bytes())
    return local


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    bank = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    other = trainbanks.write(d / "q_other.h5", (7,), 32, level=1, queries=True, seed=4)
    return d, str(bank), str(q), str(other), _run_dir(d / "run")


def test_index_writes_fresh_features_and_detects_stale(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    assert index_main(["--checkpoint", run, "--bank", str(local), "--batch", "7"]) == 0
    with Bank(local) as b:
        fs = b.features
        assert fs.complete and fs.shape == (len(b), 8, 9, 9) and fs.dtype == "float16"
        assert fs.checkpoint_sha256 == ckpt.sha256_file(Path(run) / "model.safetensors")
        maps = fs.maps()
    model = ckpt.load_model(run)
    with Bank(local) as b, torch.no_grad():
        img = torch.from_numpy(b.read("rgb", 3)).permute(2, 0, 1).float()[None] / 255
        np.testing.assert_allclose(maps[3], model(img)[0].numpy(), atol=2e-3, rtol=2e-3)
    other_run = _run_dir(tmp_path / "run2", seed=1)
    out = tmp_path / "ev"
    args = ["--checkpoint", other_run, "--bank", str(local), "--queries", q, "--out", str(out),
            "--no-progress", "--figures", "0"]
    assert eval_main(args) == 2  # stale features: refused, no report
    assert not out.exists()
    assert eval_main(args + ["--reindex"]) == 0
    with Bank(local) as b:
        assert b.features.checkpoint_sha256 == ckpt.sha256_file(
            Path(other_run) / "model.safetensors")


def test_eval_report_files_and_numbers(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "report"
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                      str(out), "--ablations", "--no-progress", "--figures", "4"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("acc15", "mean_pose_error_deg", "recognition"):
        assert key in m
    assert set(m["recognition"]["per_object"]) == {"1", "2"}
    variants = m["sets"]["q"]["variants"]
    assert list(variants)[:4] == ["Sim* (M, O)", "no O (Sim)", "no M", "no M, no O"]
    assert "delta=0.4" in variants
    # the numbers agree with predictions.csv
    lines = (out / "predictions.csv").read_text().splitlines()
    with Bank(q) as qb:
        assert len(lines) == 1 + len(qb)
    acc = np.mean([x.split(",")[7] == "True" for x in lines[1:]])
    assert acc == pytest.approx(m["acc15"])
    for name in ("metrics.csv", "table2.md", "report.md", "figures/qualitative_q.png",
                 "figures/per_object_acc15_q.png"):
        assert (out / name).is_file(), name
    assert "| base, Sim* (M, O) |" in (out / "table2.md").read_text()
    md = (out / "report.md").read_text()
    assert md.splitlines()[2] == "![qualitative results, q](figures/qualitative_q.png)"
    assert f"**q: Acc15 {100 * m['acc15']:.1f} +- {100 * m['acc15_se']:.1f} %" in md


def test_eval_known_object_restricts_search(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "r"
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                      str(out), "--known-object", "--no-progress", "--figures", "0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["recognition"]["overall"] == 1.0


def test_eval_store_option_agrees_and_is_recorded(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    acc = {}
    for store in ("fp32", "int8"):
        out = tmp_path / store
        assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                          str(out), "--store", store, "--no-progress", "--figures", "0"]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["search_store"] == store
        acc[store] = [x.split(",")[4] for x in (out / "predictions.csv").read_text().splitlines()]
    # int8 cells with the best 2 re-scored from the bank's float16 features: fp32's templates
    assert acc["fp32"] == acc["int8"]


def test_eval_coarse_to_fine_scores_fewer_templates_and_agrees(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    pred = {}
    for name, extra in (("full", []), ("c2f", ["--coarse-to-fine"])):
        out = tmp_path / name
        assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                          str(out), "--no-progress", "--figures", "0", *extra]) == 0
        m = json.loads((out / "metrics.json").read_text())
        pred[name] = [x.split(",")[4] for x in (out / "predictions.csv").read_text().splitlines()]
        plan = m["search_plan"]
    assert plan.startswith("coarse-to-fine (") and "keep 64" in plan
    coarse = int(plan.split("(")[1].split()[0])
    assert 0 < coarse < m["templates"]  # a real subset is scored first
    # every coarse candidate is refined on this small bank: the exhaustive top-1, query by query
    assert pred["c2f"] == pred["full"]


def test_eval_bad_input(setup, tmp_path, capsys):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    base = ["--checkpoint", run, "--bank", str(local), "--no-progress", "--out"]
    assert eval_main(base + [str(tmp_path / "a"), "--queries", other]) == 2
    assert "no object in common" in capsys.readouterr().err
    assert eval_main(base + [str(tmp_path / "b"), "--queries", q, "--protocol", "bop"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert eval_main(base + [str(tmp_path / "c"), "--queries", str(local)]) == 2
    assert "needs a query set" in capsys.readouterr().err
    assert eval_main(base + [str(tmp_path / "d"), "--queries", str(tmp_path / "none.h5")]) == 2
    assert "none.h5" in capsys.readouterr().err
    assert not any((tmp_path / x).exists() for x in "abcd")


def test_compare_local_and_global_reports(setup, tmp_path):
    from matcher.evaluation.cli import compare_main

    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    glob_run = tmp_path / "g"
    torch.manual_seed(0)
    ckpt.save(glob_run, build_model("base-global", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    g_bank = _copy(bank, tmp_path, "tg.h5")
    common = ["--queries", q, "--no-progress", "--figures", "2"]
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--out",
                      str(tmp_path / "L"), "--ablations", *common]) == 0
    assert eval_main(["--checkpoint", str(glob_run), "--bank", str(g_bank), "--out",
                      str(tmp_path / "G"), "--label", "global", *common]) == 0
    g = json.loads((tmp_path / "G" / "metrics.json").read_text())
    assert g["model"]["name"] == "base-global" and 0 <= g["acc15"] <= 1
    md = tmp_path / "L" / "report.md"
    assert compare_main([str(tmp_path / "L" / "metrics.json"), str(tmp_path / "G" /
                                                                  "metrics.json"),
                         "--append-to", str(md)]) == 0
    text = (tmp_path / "L" / "comparison.md").read_text()
    assert "| global | cosine (global) |" in text and "| base | no M, no O |" in text
    assert "Local vs global" in md.read_text()
    assert (tmp_path / "L" / "figures" / "comparison.png").is_file()
    assert compare_main([str(tmp_path / "nope.json")]) == 2


def _octahedron_ply(path, r_mm=40.0):
    v = [(r_mm, 0, 0), (-r_mm, 0, 0), (0, r_mm, 0), (0, -r_mm, 0), (0, 0, r_mm), (0, 0, -r_mm)]
    f = [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)]
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x",
             "property float y", "property float z", f"element face {len(f)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(map(str, p)) for p in v] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def test_eval_vsd_with_predicted_translation(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    models = tmp_path / "models"
    models.mkdir()
    for obj in (1, 2):
        _octahedron_ply(models / f"obj_{obj:06d}.ply")
    out = tmp_path / "v"
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                      str(out), "--known-object", "--vsd", "--no-progress", "--figures", "0"]) == 2
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                      str(out), "--known-object", "--vsd", "--models", str(models),
                      "--no-progress", "--figures", "0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    s = m["sets"]["q"]["variants"]["Sim* (M, O)"]
    assert 0.0 <= s["vsd_recall"] <= 1.0
    lines = (out / "predictions.csv").read_text().splitlines()[1:]
    vsd = np.array([float(x.split(",")[8]) for x in lines])
    assert ((vsd >= 0) & (vsd <= 1)).all()
    assert s["vsd_recall"] == pytest.approx((vsd < 0.3).mean())


def test_pose_estimator_api_matches_eval(setup, tmp_path):
    from matcher.engine.estimator import PoseEstimator
    from matcher.engine.pose import bbox_of_mask

    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "r"
    assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                      str(out), "--no-progress", "--figures", "0"]) == 0
    pred = (out / "predictions.csv").read_text().splitlines()[1:4]
    est = PoseEstimator(run, [local])
    with Bank(q) as qb:
        for line in pred:
            cols = line.split(",")
            row = qb.row(int(cols[1]))
            hyps = est.estimate(row["rgb"], row["K"], bbox_of_mask(row["mask"]), k=3)
            assert len(hyps) == 3 and hyps[0].score >= hyps[1].score >= hyps[2].score
            assert hyps[0].template == int(cols[4]) and hyps[0].obj_id == int(cols[3])
            t_csv = np.array([float(v) for v in cols[9].split()])
            np.testing.assert_allclose(hyps[0].t_m2c, t_csv, atol=0.06)
            only = est.estimate(row["rgb"], obj_id=2)
            assert only[0].obj_id == 2 and only[0].t_m2c is None
    with pytest.raises(ValueError, match="RGB"):
        est.estimate(np.zeros((8, 8)))


def test_test_group_is_the_query_set_objects_or_the_banks(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    q1 = trainbanks.write(tmp_path / "q1.h5", (1,), 32, level=1, queries=True, seed=9,
                          noise=0.6)
    preds = {}
    for group in ("queries", "banks"):
        out = tmp_path / group
        assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", str(q1),
                          "--out", str(out), "--group", group, "--no-progress",
                          "--figures", "0"]) == 0
        lines = (out / "predictions.csv").read_text().splitlines()[1:]
        preds[group] = {int(x.split(",")[3]) for x in lines}
        assert f"({group})" in json.loads((out / "metrics.json").read_text())["protocol"]
    assert preds["queries"] == {1}  # searched only object 1's templates
    assert preds["banks"] == {1, 2}  # the untrained network confuses the objects


def test_ground_truth_template_matches_the_inplane_variant():
    from types import SimpleNamespace

    from matcher.evaluation.evaluator import Evaluation
    from posekit.geometry.poses import look_at, rot_z

    R0, _ = look_at(np.array([0.0, 0.0, 1.0]))
    R1, _ = look_at(np.array([0.0, np.sin(0.3), np.cos(0.3)]))
    Rs = np.stack([rot_z(-a) @ R for R in (R0, R1) for a in (0.0, 90.0, 180.0)])
    dirs = np.array([[0, 0, 1.0]] * 3 + [[0, np.sin(0.3), np.cos(0.3)]] * 3)
    table = SimpleNamespace(obj=np.ones(6, np.int64), R_m2c=Rs, view_dir=dirs,
                            inplane_deg=np.array([0, 90, 180] * 2, float))
    ev = SimpleNamespace(templates=table)
    assert Evaluation.gt_template(ev, dirs[4], 1, rot_z(-95.0) @ R1) == 4
    assert Evaluation.gt_template(ev, dirs[4], 1) == 3  # by view: the first of that view
    table.inplane_deg = np.zeros(6)  # no in-plane variants: by viewing direction only
    assert Evaluation.gt_template(ev, dirs[0], 1, rot_z(-95.0) @ R1) == 0


def _with_delta(run, tmp_path, delta) -> str:
    """A copy of ``run`` whose config records Sim*'s delta (as scripts/export_frozen.py does)."""
    import shutil

    dst = tmp_path / f"run_delta{delta}"
    shutil.copytree(run, dst)
    cfg = json.loads((dst / "config.json").read_text())
    (dst / "config.json").write_text(json.dumps({**cfg, "search": {"delta": delta}}))
    (dst / "checkpoint.json").unlink()  # the manifest's config hash no longer holds
    return str(dst)


def test_the_checkpoints_delta_is_the_default_and_delta_overrides_it(setup, tmp_path, capsys):
    from matcher.engine.estimator import PoseEstimator

    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    run9 = _with_delta(run, tmp_path, 0.9)

    def acc(*args):
        out = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        assert eval_main(["--bank", str(local), "--queries", q, "--out", str(out),
                          "--no-progress", "--figures", "0", "--reindex", *args]) == 0
        return json.loads((out / "metrics.json").read_text())

    plain, high = acc("--checkpoint", run), acc("--checkpoint", run9)
    same = acc("--checkpoint", run9, "--delta", "0.2")
    assert same["acc15"] == plain["acc15"]
    assert high["acc15"] != plain["acc15"]  # at 0.9 most random cells count as occluded
    # --ablations honours the base delta: its first variant is Sim* at the checkpoint's 0.9
    abl = acc("--checkpoint", run9, "--ablations", "--deltas", "0.2")
    assert abl["sets"]["q"]["variants"]["Sim* (M, O)"]["acc15"] == high["acc15"]
    assert abl["sets"]["q"]["variants"]["delta=0.2"]["acc15"] == plain["acc15"]
    assert PoseEstimator(run9, [local]).delta == 0.9
    assert PoseEstimator(run9, [local], delta=0.1).delta == 0.1
    for bad in (["--delta", "7"], ["--ablations", "--deltas", "0,1.5"]):
        out = tmp_path / "bad"
        assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                          str(out), "--no-progress", *bad]) == 2
        assert "[0, 1)" in capsys.readouterr().err and not out.exists()
    with pytest.raises(ValueError, match="delta 2"):
        PoseEstimator(run, [local], delta=2)


def test_ablations_at_a_given_delta_report_it_in_their_rows(setup, tmp_path):
    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)

    def report(name, *extra):
        out = tmp_path / name
        assert eval_main(["--checkpoint", run, "--bank", str(local), "--queries", q, "--out",
                          str(out), "--no-progress", "--figures", "0", "--delta", "0.35",
                          *extra]) == 0
        return json.loads((out / "metrics.json").read_text()), out

    m, out = report("abl", "--ablations", "--deltas", "0,0.35,0.4")
    v = m["sets"]["q"]["variants"]
    assert v["Sim* (M, O)"]["scoring"] == {"delta": 0.35, "use_mask": True,
                                           "use_occlusion": True}
    assert v["no O (Sim)"]["scoring"] == {"delta": 0.35, "use_mask": True,
                                          "use_occlusion": False}
    assert v["no M"]["scoring"] == {"delta": 0.35, "use_mask": False, "use_occlusion": True}
    assert v["no M, no O"]["scoring"]["delta"] == 0.35
    assert [k for k in v if k.startswith("delta=")] == ["delta=0", "delta=0.4"]
    assert v["delta=0.4"]["scoring"]["delta"] == 0.4
    assert "default variant: Sim*, delta = 0.35" in (out / "report.md").read_text()
    plain, plain_out = report("plain")  # the ablation run's first row is the plain run
    assert v["Sim* (M, O)"]["acc15"] == plain["sets"]["q"]["variants"]["Sim* (M, O)"]["acc15"]
    assert (out / "predictions.csv").read_text() == (plain_out / "predictions.csv").read_text()


def test_estimator_scoring_sets_the_scores(setup, tmp_path):
    from matcher.engine.estimator import PoseEstimator
    from matcher.search.scoring import Scoring

    d, bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    ck = ckpt.Checkpoint.resolve(run)
    low, high = PoseEstimator(ck, [local], delta=0.0), PoseEstimator(ck, [local],
                                                                      scoring=Scoring(0.95))
    assert low.model is high.model  # one checkpoint, one model
    assert (low.delta, high.delta) == (0.0, 0.95)
    with Bank(q) as qb:
        crop = qb.read("rgb", 0)
    a, b = low.estimate(crop, k=5), high.estimate(crop, k=5)  # untrained: cosines near 0.95
    # fewer cells count at the higher threshold: every k-th best score is lower or equal
    assert all(x.score >= y.score - 1e-6 for x, y in zip(a, b, strict=True))
    assert [x.score for x in a] != [y.score for y in b]
    feats = high.features(crop)
    want = high._engine.index.scores(feats, scoring=Scoring(0.95)).max()
    assert b[0].score == pytest.approx(float(want), abs=1e-6)
    with pytest.raises(ValueError, match="not both"):
        PoseEstimator(ck, [local], scoring=Scoring(0.1), delta=0.1)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=f"delta {bad}"):
            PoseEstimator(ck, [local], delta=bad)
