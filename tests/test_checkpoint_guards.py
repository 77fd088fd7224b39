"""Checkpoints as the commands read them: weights corrupted under an intact header are refused
wherever they are loaded (the manifest's sha256), a run without a manifest whose files record
different steps is refused on resume, a config.json without its 'model' entry is one line."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import bopgen  # noqa: E402
import trainbanks  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.prediction.cli import main as predict_main  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from matcher.training.cli import main as train_main  # noqa: E402
from template_bank import Bank  # noqa: E402

MISMATCH = "model.safetensors does not match checkpoint.json (corrupted or replaced)"


@pytest.fixture(scope="module")
def banks(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckptguard")
    t = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    photo = d / "photo.png"
    bopgen.write_png(photo, np.zeros((40, 40, 3), np.uint8))
    return str(t), str(q), photo


def _save(run: Path, step: int, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    where = {"step": step, "epoch": 0, "batch": step}
    ckpt.save(run, build_model("base", input_size=32, feature_dim=8), {"banks": {}, **where},
              where)
    return run


def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _local(src, tmp_path) -> Path:
    local = tmp_path / "t.h5"
    local.write_bytes(Path(src).read_bytes())
    return local


def _no_features(bank) -> bool:
    with Bank(bank) as b:
        return b.features is None


def _commands(run, banks, tmp_path) -> dict:
    """Each command that loads a checkpoint, as (main, argv); outputs under ``tmp_path``."""
    t, q, photo = banks
    local = _local(t, tmp_path)
    return {
        "index": (index_main, ["--checkpoint", str(run), "--bank", str(local)]),
        "eval": (eval_main, ["--checkpoint", str(run), "--bank", str(local), "--queries", q,
                             "--out", str(tmp_path / "ev"), "--no-progress", "--figures", "0"]),
        "predict": (predict_main, ["--checkpoint", str(run), "--bank", str(local), "--image",
                                   str(photo), "--K", "100,100,20,20", "--box", "5,5,20,20",
                                   "--out", str(tmp_path / "pred"), "--quiet",
                                   "--cache-dir", str(tmp_path / "cache")]),
        "train --resume": (train_main, ["--templates", t, "--queries", q, "--out", str(run),
                                        "input_size=32", "progress=false", "tensorboard=false",
                                        "--resume"]),
    }


def _nothing_written(tmp_path) -> bool:
    return (_no_features(tmp_path / "t.h5") and not (tmp_path / "ev").exists()
            and not (tmp_path / "pred").exists() and not (tmp_path / "ev.partial").exists()
            and not (tmp_path / "pred.partial").exists())


@pytest.mark.parametrize("tool", ["index", "eval", "predict", "train --resume"])
def test_weights_corrupted_under_an_intact_header_are_refused(banks, tmp_path, capsys, tool):
    run = _save(tmp_path / "run", 3)
    weights = run / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-64:] = bytes(64)  # the last tensor's bytes; the header still parses
    weights.write_bytes(bytes(data))
    assert load_file(str(weights))  # safetensors alone does not notice
    before = _snapshot(run)
    main, argv = _commands(run, banks, tmp_path)[tool]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{run}: {MISMATCH}" in err and err.count("\n") == 1, err
    assert "older" not in err  # resume used to take it for a manifest not yet renamed
    assert _snapshot(run) == before and _nothing_written(tmp_path)
    with pytest.raises(ckpt.CheckpointError) as refused:
        ckpt.load_model(run)
    assert MISMATCH in str(refused.value)


def test_intact_weights_load_and_key_the_features_by_their_sha256(banks, tmp_path):
    run = _save(tmp_path / "run", 3)
    model = ckpt.load_model(run)  # the manifest's sha256 is checked and kept with the model
    assert model.checkpoint_sha256 == ckpt.sha256_file(run / "model.safetensors")
    (run / ckpt.MANIFEST).unlink()  # as the shipped checkpoints: nothing to check against
    assert ckpt.load_model(run).checkpoint_sha256 == model.checkpoint_sha256


def test_resume_without_manifest_refuses_files_of_different_steps(banks, tmp_path, capsys):
    run = _save(tmp_path / "run", 1)
    old_state = (run / "state.pt").read_bytes()
    _save(run, 2, seed=1)
    (run / "state.pt").write_bytes(old_state)  # a kill between two renames, in an old run
    (run / ckpt.MANIFEST).unlink()
    before = _snapshot(run)
    main, argv = _commands(run, banks, tmp_path)["train --resume"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{run}: checkpoint files come from different saves" in err
    for told in ("model.safetensors (step 2)", "config.json (step 2)", "state.pt (step 1)"):
        assert told in err, err
    assert _snapshot(run) == before
    _save(run, 2, seed=1)  # files of one step, still no manifest: resumable, with a warning
    (run / ckpt.MANIFEST).unlink()
    assert f"no {ckpt.MANIFEST}" in ckpt.verify(run)


@pytest.mark.parametrize("tool", ["index", "eval", "predict", "train --resume"])
@pytest.mark.parametrize("model", ["absent", "a string"])
def test_config_without_model_entry_is_one_line_naming_it(banks, tmp_path, capsys, tool,
                                                          model):
    run = _save(tmp_path / "run", 3)
    config = run / "config.json"
    record = json.loads(config.read_text())
    if model == "absent":
        del record["model"]
    else:
        record["model"] = "base"
    config.write_text(json.dumps(record))
    (run / ckpt.MANIFEST).unlink()  # a hand-made run folder: no manifest to compare with
    before = _snapshot(run)
    main, argv = _commands(run, banks, tmp_path)[tool]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{config}: no 'model' entry (not a checkpoint of matcher.train)" in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert _snapshot(run) == before and _nothing_written(tmp_path)
