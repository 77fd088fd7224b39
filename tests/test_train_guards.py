"""matcher.train and checkpoints: a trained run is never silently replaced, bad config values are
refused naming the key, a checkpoint whose files come from different saves is refused on
resume, corrupted weights are one line, SIGINT exits 130 keeping the checkpoint."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from matcher.training.cli import main  # noqa: E402

torch.set_num_threads(2)
ROOT = Path(__file__).resolve().parents[1]
FAST = ["input_size=32", "batch_size=16", "warmup_iters=2", "progress=false", "log_every=1",
        "tensorboard=false"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("trainguard")
    t = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    return d, str(t), str(q)


@pytest.fixture(scope="module")
def trained(tiny):
    """A run of one epoch with two mid-epoch checkpoints' worth of steps."""
    d, t, q = tiny
    out = d / "run"
    assert main(["--templates", t, "--queries", q, "--out", str(out), *FAST, "epochs=1"]) == 0
    return out


def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def test_existing_run_refused_without_resume_or_overwrite(tmp_path, tiny, trained, capsys):
    _, t, q = tiny
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST, "epochs=1", "seed=5"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: holds a training run" in err and "--overwrite" in err
    assert _snapshot(out) == before  # nothing replaced
    assert main(args + ["--resume", "--overwrite"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0
    assert (out / "model.safetensors").read_bytes() != before["model.safetensors"]
    assert (out / "notes.txt").read_text() == "mine"  # only the run's own files were replaced
    assert [json.loads(x)["kind"] for x in (out / "metrics.jsonl").read_text().splitlines()
            ].count("data") == 1


def test_a_lone_metrics_log_is_never_replaced_silently(tmp_path, tiny, capsys):
    _, t, q = tiny
    out = tmp_path / "run"
    out.mkdir()
    mine = out / "metrics.jsonl"
    mine.write_text('{"loss": 1.0}\n')  # a person's own log of that name
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST, "epochs=1"]
    for extra in ([], ["--overwrite"]):
        assert main(args + extra) == 2
        err = capsys.readouterr().err
        assert f"{mine}, which matcher.train did not write" in err and err.count("\n") == 1
        assert _snapshot(out) == {"metrics.jsonl": b'{"loss": 1.0}\n'}
    mine.write_text('{"kind": "data", "pairs": 3}\n')  # train's, of a run without checkpoint
    assert main(args) == 2
    assert "pass --overwrite to replace it" in capsys.readouterr().err
    assert mine.read_text() == '{"kind": "data", "pairs": 3}\n'
    assert main(args + ["--overwrite"]) == 0 and (out / "model.safetensors").is_file()


@pytest.mark.parametrize("option", ["--templates", "--queries"])
def test_resume_with_other_banks_is_refused_naming_both(tmp_path, tiny, trained, capsys,
                                                        option):
    d, t, q = tiny
    out = tmp_path / "run"
    shutil.copytree(trained, out)
    other = trainbanks.write(tmp_path / "other.h5", (3,), 32, level=1,
                             queries=option == "--queries", seed=9)
    given = {"--templates": [t], "--queries": [q]}
    given[option] = [str(other)]
    before = _snapshot(out)
    args = ["--templates", *given["--templates"], "--queries", *given["--queries"], "--out",
            str(out), *FAST, "epochs=2", "--resume"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--resume: {option} {other} are not the banks the run in {out} was trained on" \
        in err and (t if option == "--templates" else q) in err, err
    assert _snapshot(out) == before
    moved = tmp_path / "moved.h5"  # the same bank under another name resumes
    shutil.copy(t, moved)
    assert main(["--templates", str(moved), "--queries", q, "--out", str(out), *FAST,
                 "epochs=2", "--resume"]) == 0


@pytest.mark.parametrize("pair", ["batch_size=0", "epochs=-1", "lr=-0.001", "tau=0",
                                  "augment=yes", "workers=1.5"])
def test_bad_config_values_refused_naming_the_key(tmp_path, tiny, capsys, pair):
    _, t, q = tiny
    out = tmp_path / "o"
    assert main(["--templates", t, "--queries", q, "--out", str(out), *FAST, pair]) == 2
    assert f"matcher.train: error: {pair.split('=')[0]}=" in capsys.readouterr().err
    assert not out.exists()


def test_resume_refuses_weights_and_state_of_different_steps(tmp_path, tiny, capsys):
    _, t, q = tiny
    out = tmp_path / "o"
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST]
    assert main(args + ["epochs=1", "max_steps=1"]) == 0
    old_state = (out / "state.pt").read_bytes()
    assert main(args + ["epochs=1", "max_steps=2", "--resume"]) == 0
    (out / "state.pt").write_bytes(old_state)  # a kill between the renames of step 2's files
    before = _snapshot(out)
    assert main(args + ["epochs=1", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "come from different saves" in err and "state.pt (step 1)" in err
    assert "model.safetensors (step 2)" in err
    assert _snapshot(out) == before


def test_manifest_older_than_consistent_files_resumes_and_no_manifest_warns(tmp_path, tiny,
                                                                           capsys):
    _, t, q = tiny
    out = tmp_path / "o"
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST]
    assert main(args + ["epochs=10", "max_steps=1"]) == 0
    old_manifest = (out / ckpt.MANIFEST).read_bytes()
    assert main(args + ["epochs=10", "max_steps=2", "--resume"]) == 0
    (out / ckpt.MANIFEST).write_bytes(old_manifest)  # killed before the manifest's rename
    assert main(args + ["epochs=10", "max_steps=3", "--resume"]) == 0
    assert "which all belong to step 2" in capsys.readouterr().err
    (out / ckpt.MANIFEST).unlink()  # a run saved before manifests existed
    assert main(args + ["epochs=10", "max_steps=4", "--resume"]) == 0
    assert f"no {ckpt.MANIFEST}" in capsys.readouterr().err
    assert ckpt.read_config(out)["step"] == 4


def test_corrupted_weights_one_line_exit_2(tmp_path, tiny, trained, capsys):
    _, t, q = tiny
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    weights = run / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])  # truncated
    local = tmp_path / "t.h5"
    local.write_bytes(Path(t).read_bytes())
    assert index_main(["--checkpoint", str(run), "--bank", str(local)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{weights}: corrupted weights file" in err
    assert eval_main(["--checkpoint", str(run), "--bank", str(local), "--queries", q, "--out",
                      str(tmp_path / "ev"), "--no-progress"]) == 2
    assert f"{weights}: corrupted weights file" in capsys.readouterr().err
    assert main(["--templates", t, "--queries", q, "--out", str(run), *FAST, "--resume"]) == 2
    assert "model.safetensors" in capsys.readouterr().err


def test_sigint_exits_130_and_keeps_the_checkpoint(tmp_path, tiny):
    _, t, q = tiny
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "matcher.train", "--templates", t, "--queries", q, "--out",
           str(out), *FAST, "epochs=1000", "checkpoint_every=1", "val_every_epochs=0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / ckpt.MANIFEST).exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "--resume continues" in err.strip().splitlines()[-1]
    assert ckpt.verify(out) is None  # the kept checkpoint is whole and resumable
    assert ckpt.load_state(out)["step"] >= 1


def test_sigint_during_a_save_is_held_until_the_checkpoint_is_whole(tmp_path):
    from matcher.nets.models import build_model

    class InterruptedWhileSaving(type(build_model("base", input_size=32, feature_dim=8))):
        def state_dict(self, *a, **k):  # Ctrl-C arrives in the middle of ckpt.save
            os.kill(os.getpid(), signal.SIGINT)
            return super().state_dict(*a, **k)

    model = build_model("base", input_size=32, feature_dim=8)
    model.__class__ = InterruptedWhileSaving
    with pytest.raises(KeyboardInterrupt):
        ckpt.save(tmp_path, model, {"step": 3, "epoch": 1}, {"step": 3, "epoch": 1})
    assert ckpt.verify(tmp_path) is None  # all files and the manifest of step 3
    assert json.loads((tmp_path / ckpt.MANIFEST).read_text())["step"] == 3
