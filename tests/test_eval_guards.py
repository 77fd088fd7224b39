"""matcher.eval refuses, before any compute, what would lose data or give silently wrong numbers:
an --out it did not write, bad bank geometry, unknown --objects, a query set without objects in
common; it cleans up after SIGINT."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from template_bank import Bank  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("evalguard")
    bank = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    other = trainbanks.write(d / "q_other.h5", (7,), 32, level=1, queries=True, seed=4)
    torch.manual_seed(0)
    ckpt.save(d / "run", build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    return str(bank), str(q), str(other), str(d / "run")


def _copy(src, tmp_path, name="t.h5") -> Path:
    local = tmp_path / name
    local.write_bytes(Path(src).read_bytes())
    return local


def _args(run, bank, q, out, *extra):
    return ["--checkpoint", run, "--bank", str(bank), "--queries", *map(str, q), "--out",
            str(out), "--no-progress", "--figures", "0", *extra]


def _no_features(bank) -> bool:
    with Bank(bank) as b:  # eval computes missing features first: none means no compute ran
        return b.features is None


def test_out_that_is_not_an_eval_report_is_never_deleted(setup, tmp_path, capsys):
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    foreign = tmp_path / "demo"
    foreign.mkdir()
    (foreign / "banks.h5").write_text("keep me")
    for extra in ([], ["--overwrite"]):
        assert eval_main(_args(run, local, [q], foreign, *extra)) == 2
        err = capsys.readouterr().err
        assert str(foreign) in err and "not a report of matcher.eval" in err
    assert (foreign / "banks.h5").read_text() == "keep me"
    afile = tmp_path / "report.txt"
    afile.write_text("a file")
    assert eval_main(_args(run, local, [q], afile)) == 2
    assert "is a file" in capsys.readouterr().err and afile.read_text() == "a file"
    assert _no_features(local)  # refused before the features were computed


def test_previous_report_replaced_only_with_overwrite_and_only_its_files(setup, tmp_path,
                                                                        capsys):
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "ev"
    assert eval_main(_args(run, local, [q], out)) == 0
    marker = json.loads((out / "eval_report.json").read_text())
    assert marker["complete"] and "metrics.json" in marker["files"]
    before = (out / "metrics.json").read_text()
    assert eval_main(_args(run, local, [q], out)) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert (out / "metrics.json").read_text() == before
    assert eval_main(_args(run, local, [q], out, "--overwrite")) == 0
    assert (out / "metrics.json").is_file() and not (tmp_path / "ev.partial").exists()
    from matcher.evaluation.cli import compare_main

    # matcher.compare's files are derived (recorded in the marker): --overwrite replaces them
    assert compare_main([str(out / "metrics.json"), "--append-to", str(out / "report.md")]) == 0
    assert (out / "comparison.md").is_file()
    assert eval_main(_args(run, local, [q], out, "--overwrite")) == 0
    assert not (out / "comparison.md").exists()
    (out / "notes.md").write_text("mine")  # added by a person: eval must not delete it
    assert eval_main(_args(run, local, [q], out, "--overwrite")) == 2
    assert "notes.md was not written by matcher.eval" in capsys.readouterr().err
    assert (out / "notes.md").read_text() == "mine" and (out / "metrics.json").is_file()


def _broken(row, how):
    if how == "scale":
        return row * 1.5
    if how == "other":
        return np.roll(row, 1)  # still a unit vector
    if how == "behind":
        return row * np.array([1, 1, -1])
    return np.full(row.shape, how)


@pytest.mark.parametrize("which,name,row,value", [
    ("bank", "view_dir", 3, np.nan),
    ("queries", "view_dir", 4, "scale"),
    ("bank", "R_m2c", 2, np.nan),
    ("queries", "R_m2c", 5, "scale"),
    # what only the validator used to check (a bank it called INVALID scored 96.9 %): a unit
    # view_dir that the pose does not give, an object behind the camera
    ("bank", "view_dir", 1, "other"),
    ("queries", "t_m2c", 2, "behind"),
    ("queries", "K", 3, 0.0),  # was "Singular matrix" after the search
])
def test_bad_geometry_refused_naming_file_dataset_row(setup, tmp_path, capsys, which, name,
                                                      row, value):
    bank, q, _, run = setup
    local, lq = _copy(bank, tmp_path), _copy(q, tmp_path, "q.h5")
    target = local if which == "bank" else lq
    with h5py.File(target, "r+") as f:
        kind = "templates" if which == "bank" else "queries"
        d = f[kind][name]
        d[row] = _broken(d[row], value)
    out = tmp_path / "ev"
    assert eval_main(_args(run, local, [lq], out)) == 2
    err = capsys.readouterr().err
    assert f"{target}: /{kind}/{name}[{row}]" in err, err
    assert not out.exists() and _no_features(local)


def test_unknown_objects_and_second_query_set_refused_before_compute(setup, tmp_path, capsys):
    bank, q, other, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "ev"
    assert eval_main(_args(run, local, [q], out, "--objects", "1,5555")) == 2
    err = capsys.readouterr().err
    assert "--objects: [5555] not in the template banks" in err and "[1, 2]" in err
    assert eval_main(_args(run, local, [q], out, "--objects", "1,x")) == 2
    assert "'x' is not an object id" in capsys.readouterr().err
    assert eval_main(_args(run, local, [q], out, "--ablations", "--deltas", "0.1,x")) == 2
    assert "--deltas '0.1,x'" in capsys.readouterr().err
    assert eval_main(_args(run, local, [q, other], out)) == 2  # fails before the first set runs
    err = capsys.readouterr().err
    assert f"{other}: no object in common" in err
    assert not out.exists() and _no_features(local)


def test_sigint_exits_130_and_removes_the_partial_report(setup, tmp_path):
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    # several seconds of work after OUT.partial appears (602 queries x 6 files x 8 variants),
    # so the signal lands inside that window even on a loaded machine
    big = trainbanks.write(tmp_path / "qbig.h5", (1, 2), 32, level=3, queries=True, seed=5)
    sets = [big] + [tmp_path / f"qbig{i}.h5" for i in range(1, 6)]
    for copy in sets[1:]:
        copy.write_bytes(big.read_bytes())
    out = tmp_path / "ev"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "matcher.eval", *_args(run, local, sets, out, "--ablations")]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    partial = tmp_path / "ev.partial"
    deadline = time.monotonic() + 120
    while not partial.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.001)
    assert proc.poll() is None, "eval finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("matcher.eval: interrupted")
    assert "Traceback" not in err
    assert not partial.exists() and not out.exists()


def test_interrupt_inside_start_report_leaves_no_partial(tmp_path, monkeypatch):
    """Ctrl-C between start_report's mkdir and its marker write: drop_partial still cleans."""
    from matcher import guard

    out = tmp_path / "ev"

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Path, "write_text", interrupted)
        with pytest.raises(KeyboardInterrupt):
            guard.start_report(out)
    assert guard.partial_dir(out).is_dir()
    guard.drop_partial(out)
    assert not guard.partial_dir(out).exists()
    foreign = guard.partial_dir(out)
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    guard.drop_partial(out)  # another tool's folder stays
    assert (foreign / "notes.txt").exists()


def test_an_unforeseen_error_leaves_no_partial_report(tmp_path):
    """A traceback (a bug) still removes the tool's own OUT.partial; nothing half-written."""
    from matcher import guard

    out = tmp_path / "ev"

    def work():
        guard.start_report(out)
        raise IndexError("a bug")

    with pytest.raises(IndexError):
        guard.run_report_cli("matcher.eval", out, work, bad_input=(ValueError,))
    assert not guard.partial_dir(out).exists() and not out.exists()


def test_second_eval_to_the_same_out_is_refused_and_keeps_the_first_partial(setup, tmp_path,
                                                                           capsys):
    from matcher import guard
    from template_bank.lock import WriterLock, lock_path

    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "ev"
    first = WriterLock(out, "matcher.eval: writing the report").acquire()  # a live first run
    try:
        partial = guard.start_report(out)
        (partial / "metrics.json").write_text("being written")
        assert eval_main(_args(run, local, [q], out, "--overwrite")) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: is being written by pid {os.getpid()}" in err, err
        assert (partial / "metrics.json").read_text() == "being written"
        assert _no_features(local)  # refused before any compute
    finally:
        first.release()
    guard.drop_partial(out)
    assert eval_main(_args(run, local, [q], out)) == 0 and not lock_path(out).exists()


def test_out_that_is_a_symlink_is_refused_before_compute(setup, tmp_path, capsys):
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    report = tmp_path / "report"
    report.mkdir()
    (report / "keep.md").write_text("mine")
    link = tmp_path / "ev"
    link.symlink_to(report)
    for extra in ([], ["--overwrite"]):
        assert eval_main(_args(run, local, [q], link, *extra)) == 2
        assert f"--out {link}: is a symbolic link (to {report})" in capsys.readouterr().err
    assert link.is_symlink() and (report / "keep.md").read_text() == "mine"
    assert _no_features(local)


def test_missing_out_folders_are_created_and_removed_again_on_refusal(setup, tmp_path, capsys):
    bank, q, _, run = setup
    out = tmp_path / "a" / "b" / "ev"
    assert eval_main(_args(run, tmp_path / "absent.h5", [q], out)) == 2
    assert "absent.h5" in capsys.readouterr().err and not (tmp_path / "a").exists()


@pytest.mark.parametrize("tool", ["eval", "index", "predict"])
@pytest.mark.parametrize("device", ["cuda", "cuda:1", "tpu"])
def test_unusable_device_is_a_usage_error_naming_it(setup, tmp_path, capsys, monkeypatch,
                                                    tool, device):
    from matcher.prediction.cli import main as predict_main
    from matcher.search.cli import main as index_main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on a CPU machine
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    before = local.read_bytes()
    argv = {"eval": _args(run, local, [q], tmp_path / "ev"),
            "index": ["--checkpoint", run, "--bank", str(local)],
            "predict": ["--checkpoint", run, "--bank", str(local), "--image", "x.png", "--K",
                        "1,1,1,1", "--box", "0,0,1,1", "--out", str(tmp_path / "ev")]}[tool]
    main = {"eval": eval_main, "index": index_main, "predict": predict_main}[tool]
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--device", device])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"--device: {device}" in err.replace("'", ""), err
    assert "Traceback" not in err and local.read_bytes() == before
    assert not (tmp_path / "ev").exists() and not (tmp_path / "ev.partial").exists()


@pytest.mark.parametrize("delta", ["7", "-0.1", "1", "nan"])
def test_delta_out_of_range_is_refused_before_compute(setup, tmp_path, capsys, delta):
    bank, q, _, run = setup
    local = _copy(bank, tmp_path)
    out = tmp_path / "ev"
    assert eval_main(_args(run, local, [q], out, "--delta", delta)) == 2
    err = capsys.readouterr().err
    assert f"--delta {float(delta)}: Sim*'s occlusion threshold is a cosine in [0, 1)" in err
    assert not out.exists() and not (tmp_path / "ev.partial").exists() and _no_features(local)
