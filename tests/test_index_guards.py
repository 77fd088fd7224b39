"""matcher.index: swapping checkpoints does not grow the bank and says whose features went, keeps
the bank's mode and writes through a symlink, refuses a read-only bank; a run killed with
SIGKILL mid-way and rerun gives bit-identical features."""

import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from template_bank import Bank, validate_bank  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _run_dir(path, seed):
    torch.manual_seed(seed)
    ckpt.save(path, build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    return str(path)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("indexguard")
    bank = trainbanks.write(d / "t.h5", (1, 2), 32, level=3)  # 602 templates
    return str(bank), _run_dir(d / "a", 0), _run_dir(d / "b", 1)


def _copy(src, tmp_path, name) -> Path:
    local = tmp_path / name
    local.write_bytes(Path(src).read_bytes())
    return local


def _maps(path):
    with Bank(path) as b:
        return b.features.maps(), b.features.masks(), b.features.checkpoint_sha256


def test_swapping_checkpoints_reclaims_the_space_and_names_the_replaced(setup, tmp_path,
                                                                        capsys):
    bank, a, b = setup
    local = _copy(bank, tmp_path, "t.h5")
    sha_a = ckpt.sha256_file(Path(a) / "model.safetensors")
    sizes = []
    for run in (a, b, a, b):
        assert index_main(["--checkpoint", run, "--bank", str(local)]) == 0
        sizes.append(local.stat().st_size)
    assert f"replacing the features of checkpoint {sha_a[:12]}" in capsys.readouterr().err
    # The same features take the same space again: nothing of the replaced ones is left (the
    # in-place delete left +1.6 % per swap on this bank, 14.8 -> 50.8 MB on a larger one).
    for before, after in ((sizes[0], sizes[2]), (sizes[1], sizes[3])):
        assert abs(after - before) < 0.002 * before, sizes
    assert validate_bank(local) == []  # the copy is a whole bank: templates, attributes, all
    with Bank(local) as got, Bank(bank) as orig:
        assert np.array_equal(got.read("rgb"), orig.read("rgb"))
    assert _maps(local)[2] == ckpt.sha256_file(Path(b) / "model.safetensors")


# The child signals itself once ``after`` rows are committed: the parent watching the progress
# bar raced the index (on an idle machine it finished all 602 rows before the signal came).
_SELF_SIGNAL = """
import os, signal, sys
from template_bank.features import FeatureWriter
from matcher.search.cli import main
sig, after = getattr(signal, sys.argv[1]), int(sys.argv[2])
write = FeatureWriter.write
def write_then_signal(self, start, maps, masks):
    write(self, start, maps, masks)
    if self.rows_committed >= after:
        os.kill(os.getpid(), sig)
FeatureWriter.write = write_then_signal
raise SystemExit(main(sys.argv[3:]))
"""


def _index_signalled(sig: str, after: int, run, bank, batch: int):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", _SELF_SIGNAL, sig, str(after), "--checkpoint",
                           run, "--bank", str(bank), "--batch", str(batch)], cwd=ROOT, env=env,
                          capture_output=True, timeout=300)


def test_killed_mid_way_and_rerun_gives_bit_identical_features(setup, tmp_path, capsys):
    bank, a, _ = setup
    whole, killed = _copy(bank, tmp_path, "whole.h5"), _copy(bank, tmp_path, "killed.h5")
    assert index_main(["--checkpoint", a, "--bank", str(whole), "--batch", "4"]) == 0
    proc = _index_signalled("SIGKILL", 40, a, killed, 4)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-400:]
    with Bank(killed) as kb:
        done = int(kb.h5()["features"].attrs["rows_committed"])
        assert done == 40 and not kb.features.complete
    capsys.readouterr()
    assert index_main(["--checkpoint", a, "--bank", str(killed), "--batch", "4"]) == 0
    assert f"at row {done}" in capsys.readouterr().err  # resumed, not recomputed
    for x, y in zip(_maps(whole), _maps(killed), strict=True):
        assert np.array_equal(x, y)


def test_sigint_exits_130_keeping_the_committed_rows(setup, tmp_path):
    bank, a, _ = setup
    local = _copy(bank, tmp_path, "t.h5")
    proc = _index_signalled("SIGINT", 20, a, local, 1)
    text = proc.stderr
    assert proc.returncode == 130, text[-400:]
    lines = [x for x in text.decode().splitlines() if x.startswith("matcher.index")]
    assert lines == ["matcher.index: interrupted: the rows written so far are kept; rerun to "
                     "resume"] and b"Traceback" not in text
    assert not Path(f"{local}.lock").exists()  # the writer lock was given back
    with Bank(local) as b:
        # the signal lands right after row 20's commit, at most one more row (batch 1) follows
        assert 20 <= int(b.h5()["features"].attrs["rows_committed"]) <= 21


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("indexmode")
    bank = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    return str(bank), str(q)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_replaced_features_keep_the_mode_and_go_through_a_symlink(setup, small, tmp_path):
    _, a, b = setup
    target = _copy(small[0], tmp_path, "shared.h5")
    target.chmod(0o640)
    link = tmp_path / "link.h5"
    link.symlink_to(target)
    for run in (a, b):  # the second replaces the first's features
        assert index_main(["--checkpoint", run, "--bank", str(link)]) == 0
    assert link.is_symlink() and link.resolve() == target  # still a link, to the same file
    assert _mode(target) == 0o640  # was reset to the umask's 0644
    assert _maps(target)[2] == ckpt.sha256_file(Path(b) / "model.safetensors")
    assert validate_bank(target) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.h5", "shared.h5"]


def test_read_only_bank_is_refused_naming_it(setup, small, tmp_path, capsys):
    _, a, b = setup
    local = _copy(small[0], tmp_path, "t.h5")
    assert index_main(["--checkpoint", a, "--bank", str(local)]) == 0
    capsys.readouterr()
    local.chmod(0o444)
    before = local.read_bytes()
    refusal = f"{local}: read-only: chmod u+w it or index a copy"
    assert index_main(["--checkpoint", b, "--bank", str(local)]) == 2
    err = capsys.readouterr().err
    assert refusal in err and err.count("\n") == 1, err  # before "replacing the features"
    out = tmp_path / "ev"
    assert eval_main(["--checkpoint", b, "--bank", str(local), "--queries", small[1], "--out",
                      str(out), "--no-progress", "--figures", "0", "--reindex"]) == 2
    assert refusal in capsys.readouterr().err
    assert local.read_bytes() == before and _mode(local) == 0o444
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.h5"]  # no copy, lock or report
    assert eval_main(["--checkpoint", a, "--bank", str(local), "--queries", small[1], "--out",
                      str(out), "--no-progress", "--figures", "0"]) == 0  # its features: read
