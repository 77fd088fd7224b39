"""A checkpoint is resolved once per command (``Checkpoint``: folder, config, sha256, input
size, the model loaded once) and every bank's image size is checked once, at the entry."""

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import bopgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets import image_input  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.prediction.cli import main as predict_main  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckptonce")
    torch.manual_seed(0)
    ckpt.save(d / "run", build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    photo = d / "photo.png"
    bopgen.write_png(photo, np.zeros((40, 40, 3), np.uint8))
    return {"run": d / "run", "photo": photo,
            "t": trainbanks.write(d / "t.h5", (1, 2), 32, level=1),
            "q": trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)}


def _local(src, tmp_path) -> Path:
    local = tmp_path / "t.h5"
    local.write_bytes(Path(src).read_bytes())
    return local


def test_checkpoint_holds_what_a_command_needs_and_loads_once(setup):
    run = setup["run"]
    ck = ckpt.Checkpoint.resolve(str(run))
    assert ck.path == run and ck.spec == str(run) and ck.input_size == 32
    assert ck.config == json.loads((run / "config.json").read_text())
    assert ck.sha256 == ckpt.sha256_file(run / "model.safetensors") and ck.name == "base"
    assert ckpt.Checkpoint.resolve(ck) is ck
    model = ck.load()
    assert ck.load() is model and model.checkpoint_sha256 == ck.sha256 and not model.training
    with pytest.raises(ckpt.CheckpointError, match="is a 'base' network, expected 'lite0'"):
        ck.load(expect="lite0")
    assert ckpt.load_model(run) is not model  # the function: a fresh model every call


def test_unknown_shipped_name_lists_the_shipped_ones():
    with pytest.raises(ckpt.CheckpointError, match="no shipped checkpoint 'nope'") as err:
        ckpt.Checkpoint.resolve("pretrained:nope")
    for name in ckpt.shipped_checkpoints():
        assert name in str(err.value)


def test_missing_weights_are_refused_at_resolve(setup, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes((setup["run"] / "config.json").read_bytes())
    with pytest.raises(ckpt.CheckpointError, match=r"model\.safetensors: missing"):
        ckpt.Checkpoint.resolve(run)


@pytest.fixture
def counted(monkeypatch):
    """Counts of config.json reads, weight hashes and size checks per bank file."""
    counts = {"config": 0, "sha256": 0, "size": Counter()}
    read, sha, size = ckpt._read_record, ckpt.sha256_file, image_input.check_size

    def read_counted(*a, **kw):
        counts["config"] += 1
        return read(*a, **kw)

    def sha_counted(*a, **kw):
        counts["sha256"] += 1
        return sha(*a, **kw)

    def size_counted(bank, *a, **kw):
        counts["size"][Path(bank.path).name] += 1
        return size(bank, *a, **kw)

    monkeypatch.setattr(ckpt, "_read_record", read_counted)
    monkeypatch.setattr(ckpt, "sha256_file", sha_counted)
    for name, mod in list(sys.modules.items()):  # every module that imported the rule
        if name.startswith("matcher.") and getattr(mod, "check_size", None) is size:
            monkeypatch.setattr(mod, "check_size", size_counted)
    return counts


def test_eval_resolves_once_and_checks_each_size_once(setup, tmp_path, counted):
    local = _local(setup["t"], tmp_path)
    assert eval_main(["--checkpoint", str(setup["run"]), "--bank", str(local), "--queries",
                      str(setup["q"]), "--out", str(tmp_path / "ev"), "--no-progress",
                      "--figures", "0", "--ablations"]) == 0
    assert (counted["config"], counted["sha256"]) == (1, 1)
    assert counted["size"] == {"t.h5": 1, "q.h5": 1}


def test_index_resolves_once_and_checks_each_size_once(setup, tmp_path, counted):
    local = _local(setup["t"], tmp_path)
    assert index_main(["--checkpoint", str(setup["run"]), "--bank", str(local)]) == 0
    assert (counted["config"], counted["sha256"]) == (1, 1)
    assert counted["size"] == {"t.h5": 1}


def test_predict_resolves_once_and_checks_each_size_once(setup, tmp_path, counted):
    local = _local(setup["t"], tmp_path)
    assert predict_main(["--checkpoint", str(setup["run"]), "--bank", str(local), "--image",
                         str(setup["photo"]), "--K", "100,100,20,20", "--box", "5,5,20,20",
                         "--out", str(tmp_path / "pred"), "--quiet", "--no-overlays",
                         "--cache-dir", str(tmp_path / "cache")]) == 0
    assert (counted["config"], counted["sha256"]) == (1, 1)
    assert counted["size"] == {"t.bbox32s1.h5": 1}  # the box-cropped bank the search reads
