"""The training comparison, reduced (4 training and 2 test objects, few scenes): real Blender
renders, real training, evaluation and the report; and training on those rendered scenes raises
Acc15."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
torch = pytest.importorskip("torch")
pytest.importorskip("numba")

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.render]


SMALL = ["--train-objects", "1000,1002,1005,1100", "--val-objects", "1300,1301",
         "--test-objects", "1008,1009"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    cmd = [sys.executable, "scripts/training_comparison.py", "--out", str(out), *SMALL,
           "--train-queries", "40", "--val-queries", "20", "--test-queries", "8", "--epochs", "2"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc.stdout


def test_demo_writes_a_complete_report(demo):
    out, stdout = demo
    report = out / "report"
    assert f"report: {report / 'report.md'}" in stdout
    m = json.loads((report / "metrics.json").read_text())
    assert m["template_objects"] == [1008, 1009] and m["templates"] == 2 * 301
    assert set(m["recognition"]["per_object"]) == {"1008", "1009"}
    assert 0.0 <= m["acc15"] <= 1.0 and m["sets"]["queries_test"]["counts"]["evaluated"] == 16
    assert m["sets"]["queries_test"]["searched_objects"] == [1008, 1009]
    md = (report / "report.md").read_text()
    assert "Local vs global features" in md and "global (base-global)" in md
    for fig in ("figures/qualitative_queries_test.png", "figures/comparison.png",
                "figures/per_object_acc15_queries_test.png"):
        assert (report / fig).is_file() and f"]({fig})" in md
    from PIL import Image

    with Image.open(report / "figures/qualitative_queries_test.png") as im:
        assert im.width > 400 and np.asarray(im).std() > 20  # real pictures, not blank
    summary = (out / "summary.md").read_text()
    assert "| local (base) (Sim* (M, O)) |" in summary and "untrained" in summary
    stages = json.loads((out / "comparison_log.json").read_text())["stages"]
    assert [s["stage"] for s in stages][:3] == ["templates of the train objects",
                                                "templates of the val objects",
                                                "templates of the test objects"]
    # a second run resumes: every stage is skipped
    again = subprocess.run([sys.executable, "scripts/training_comparison.py", "--out", str(out),
                            *SMALL], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and again.stdout.count("done already") == len(stages)


def test_demo_keeps_training_validation_and_test_apart(demo):
    """Training pairs only of training objects, every choice on the validation objects, the
    test objects evaluated once with the chosen checkpoints; disjoint photo pools."""
    from template_bank import load_bank

    out, _ = demo
    chosen = json.loads((out / "selection.json").read_text())
    assert set(chosen) == {"local", "global", "untrained"}
    for name in ("local", "global"):
        assert [t["lr"] for t in chosen[name]["tried"]] == [1e-3, 1e-2]
        best = max(t["val_acc15"] for t in chosen[name]["tried"])
        assert chosen[name]["val_acc15"] == best
        cfg = json.loads((Path(chosen[name]["checkpoint"]) / "config.json").read_text())
        assert cfg["pair_objects"] == [1000, 1002, 1005, 1100]
        assert cfg["val_objects"] == [1300, 1301]
        assert not any("test" in Path(p).name for p in [*cfg["banks"], *cfg["queries"],
                                                         *cfg["val_templates"],
                                                         *cfg["val_queries"]])
    m = json.loads((out / "report" / "metrics.json").read_text())
    assert m["checkpoint"] == chosen["local"]["checkpoint"] and m["trained_objects"] == [
        1000, 1002, 1005, 1100]
    assert not m["sets"]["queries_test"]["warnings"]
    pools = {}
    for name in ("train", "val", "test"):
        with load_bank(out / f"queries_{name}.h5") as b:
            pools[name] = set(b.config["backgrounds"]["photos"])
            assert b.config["queries"]["photo_pool"] == name
            assert {d.split(":")[1] for d in b.config["distractors"]}.isdisjoint(
                {"lblock", "dumbbell"})
    assert not (pools["train"] & pools["val"] or pools["train"] & pools["test"]
                or pools["val"] & pools["test"])


def test_training_raises_acc15_on_unseen_validation_objects(demo, tmp_path):
    """The demo's rendered training scenes against the untrained network, measured on objects
    never trained on (the validation objects 1300, 1301: 40 occluded scenes): a short
    fixed-seed run. Measured: 0.075 untrained, 0.25-0.35 over the last epochs."""
    from matcher.training.cli import main

    out, _ = demo
    run = tmp_path / "run"
    assert main(["--templates", str(out / "templates_train.h5"), "--val-templates",
                 str(out / "templates_val.h5"), "--queries", str(out / "queries_train.h5"),
                 "--val-queries", str(out / "queries_val.h5"), "--out", str(run), "model=base",
                 "epochs=15", "batch_size=32", "warmup_iters=20", "lr=1e-3", "augment=true",
                 "seed=0", "progress=false", "tensorboard=false"]) == 0
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    vals = [x for x in lines if "acc15" in x]
    assert {x["val_queries"] for x in vals} == {40}
    losses = [x["loss"] for x in lines if x["kind"] == "epoch"]
    assert losses[-1] < losses[0] - 0.5, losses
    acc = [x["acc15"] for x in vals]
    # 40 queries: one standard error is about 0.07 at 0.3; the margin is about 1.5 of them
    assert np.mean(acc[-3:]) >= acc[0] + 0.10, acc
