"""A full disk and a read-only --out folder (small tmpfs mounts; skipped where mounting is not
allowed, run in CI as root): one line naming the file or folder (and the free space), exit 1
for a full disk, 2 for an unwritable folder, no stray temporary file, the inputs unchanged."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import tmpfs

torch = pytest.importorskip("torch")
pytest.importorskip("tqdm")

import trainbanks  # noqa: E402
from test_merge import shard  # noqa: E402
from test_prepare_bop import make_bop  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402

FAST = ["input_size=32", "batch_size=16", "warmup_iters=2", "progress=false", "log_every=1",
        "tensorboard=false", "epochs=1", "max_steps=1"]


def _stray(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.suffix in (".partial", ".tmp", ".lock"))


def _one_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("warning")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def full(tmp_path):
    """A 4 MB tmpfs with 100 KB left."""
    with tmpfs.mounted(tmp_path / "disk", "4m") as disk:
        tmpfs.filler(disk, 100 * 1024)
        yield disk


@pytest.fixture
def readonly(tmp_path):
    with tmpfs.mounted(tmp_path / "ro", "1m", readonly=True) as ro:
        yield ro


def test_merge_on_a_full_disk(tmp_path, full, capsys):
    from template_bank.cli import main

    a, b = shard(tmp_path, "a.h5", slice(0, 5)), shard(tmp_path, "b.h5", slice(5, 10))
    out = full / "m.h5"
    assert main(["merge", str(out), str(a), str(b)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert f"{out}.partial: disk full" in line and "MB are free in" in line
    assert not out.exists() and _stray(full) == []


def test_prepare_on_a_full_disk(tmp_path, full, capsys):
    from matcher.data.cli import main

    root = make_bop(tmp_path / "bop")
    out = full / "q.h5"
    assert main(["--dataset", "bop", "--root", str(root), "--size", "64", "--out", str(out),
                 "--quiet"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert f"{out}.partial: disk full" in line and "MB are free" in line
    assert not out.exists() and _stray(full) == []


def test_train_on_a_full_disk(tmp_path, full, capsys):
    from matcher.training.cli import main

    t = trainbanks.write(tmp_path / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(tmp_path / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    out = full / "run"
    code = main(["--templates", str(t), "--queries", str(q), "--out", str(out), *FAST,
                 "val_every_epochs=0", "keep_best=false"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "disk full" in err.splitlines()[-1] and "Traceback" not in err
    assert _stray(full) == []


@pytest.mark.parametrize("tool", ["index", "eval"])
def test_features_into_a_bank_on_a_full_disk(tmp_path, capsys, tool):
    from matcher.evaluation.cli import main as eval_main
    from matcher.search.cli import main as index_main

    torch.manual_seed(0)
    ckpt.save(tmp_path / "run", build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    src = trainbanks.write(tmp_path / "t.h5", (1, 2), 32, level=2)
    q = trainbanks.write(tmp_path / "q.h5", (1,), 32, level=1, queries=True, seed=3)
    with tmpfs.mounted(tmp_path / "disk", "4m") as disk:
        bank = Path(shutil.copy(src, disk / "t.h5"))
        tmpfs.filler(disk, 100 * 1024)
        argv = ["--checkpoint", str(tmp_path / "run"), "--bank", str(bank)]
        code = (index_main(argv) if tool == "index" else eval_main(
            [*argv, "--queries", str(q), "--out", str(tmp_path / "ev"), "--no-progress"]))
        err = capsys.readouterr().err
        assert code == 1 and f"{bank}: disk full" in err.splitlines()[-1], err
        assert "Traceback" not in err and _stray(disk) == []
        from template_bank import validate_bank

        assert validate_bank(bank) == []  # the bank itself is still whole
    assert not (tmp_path / "ev").exists() and not (tmp_path / "ev.partial").exists()


def test_train_to_a_read_only_folder_names_it(tmp_path, readonly, capsys):
    from matcher.training.cli import main

    t = trainbanks.write(tmp_path / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(tmp_path / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    out = readonly / "run"
    assert main(["--templates", str(t), "--queries", str(q), "--out", str(out), *FAST]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--out {out}: the folder {readonly} is not writable" in line


def test_merge_to_a_read_only_folder_names_it(tmp_path, readonly, capsys):
    from template_bank.cli import main

    a, b = shard(tmp_path, "a.h5", slice(0, 5)), shard(tmp_path, "b.h5", slice(5, 10))
    assert main(["merge", str(readonly / "m.h5"), str(a), str(b)]) == 1
    assert f"output folder {readonly} is not writable" in _one_line(capsys.readouterr().err)
