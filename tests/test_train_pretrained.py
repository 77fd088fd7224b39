"""scripts/train_pretrained.py's plan: every stage already done (their outputs exist), the
script walks all of them and logs the commands it would run: the data of ``--data wbmix``, the
validation set of ``--val-bank``, one run per local variant and learning rate, no global run
with ``--global-lrs ''``."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _done(out: Path, runs: list[str]) -> None:
    for name in ("templates_train", "queries_train", "queries_train_wb"):
        (out / f"{name}.h5").write_bytes(b"")
    for run in runs:
        (out / run / "best").mkdir(parents=True)
        (out / run / "model.safetensors").write_bytes(b"")
        (out / run / "best" / "config.json").write_text(json.dumps(
            {"train": {"lr": 1e-3}, "epoch": 3, "val_acc15": 0.5 if "res" in run else 0.4}))


def test_the_plan_of_a_wbmix_run_chosen_on_another_validation_set(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    _done(out, ["run_lite0_lr1e-3", "run_lite0-res_lr1e-3", "run_raw", "run_untrained"])
    val = tmp_path / "val_t.h5", tmp_path / "val_a.h5", tmp_path / "val_b.h5"
    proc = subprocess.run(
        [sys.executable, "scripts/train_pretrained.py", "--out", str(out), "--data", "wbmix",
         "--local", "lite0,lite0-res", "--lrs", "1e-3", "--global-lrs", "", "--val-bank",
         str(val[0]), "--val-query-banks", f"{val[1]},{val[2]}"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stages = json.loads((out / "pipeline_log.json").read_text())["stages"]
    titles = [s["stage"] for s in stages]
    assert all(s.get("skipped") for s in stages)
    assert not any("validation objects" in t for t in titles)  # --val-bank: none rendered
    assert any("queries_train_wb" in t for t in titles)
    train = [s["command"] for s in stages if s["stage"].startswith("train ")]
    assert len(train) == 2 and not any("lite0-global" in c for c in train)
    for cmd in train:
        assert f"--val-templates {val[0]} " in cmd
        assert f"--val-queries {val[1]} {val[2]} " in cmd
        assert "queries_train_wb.h5" in cmd
    assert "feature_dim=136" in train[1] and "trunk_cache_res" in train[1]
    chosen = json.loads((out / "selection.json").read_text())["local"]
    assert chosen["run"].endswith("run_lite0-res_lr1e-3") and chosen["val_acc15"] == 0.5


def test_val_bank_needs_its_queries(tmp_path):
    proc = subprocess.run([sys.executable, "scripts/train_pretrained.py", "--out", str(tmp_path),
                           "--val-bank", "x.h5"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and "--val-query-banks" in proc.stderr
