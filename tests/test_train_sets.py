"""Training keeps its object sets apart: test files refused, validation objects apart from training
objects (``--val-templates``), the objects of the training pairs recorded, the checkpoint chosen
on validation kept in DIR/best."""

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import bankgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.training.cli import main  # noqa: E402
from template_bank import save_bank  # noqa: E402

torch.set_num_threads(2)
FAST = ["input_size=32", "batch_size=16", "warmup_iters=2", "progress=false", "log_every=1",
        "tensorboard=false"]


@pytest.fixture(scope="module")
def banks(tmp_path_factory):
    d = tmp_path_factory.mktemp("sets")
    t = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    vt = trainbanks.write(d / "vt.h5", (3,), 32, level=1)
    vq = trainbanks.write(d / "vq.h5", (3,), 32, level=1, queries=True, seed=4)
    return d, str(t), str(q), str(vt), str(vq)


def _prepared_like(path: Path, purpose: str | None) -> Path:
    """A query set as ``matcher.prepare`` writes it (its producer, its purpose mark)."""
    rows = trainbanks.render_rows((1, 2), 32, level=1, queries=True, seed=5)
    cfg = {"dataset": "lm", "test_set": "seen"}
    if purpose:
        cfg["purpose"] = purpose
    return save_bank(path, "queries", bankgen.objects((1, 2)), rows, config=cfg,
                     producer="matcher.prepare 0.1.0", overwrite=True)


@pytest.mark.parametrize("purpose", ["test", None])  # None: written before prepare marked files
def test_prepared_real_test_sets_are_refused(tmp_path, banks, capsys, purpose):
    _, t, _, _, _ = banks
    q = _prepared_like(tmp_path / "lm_seen.h5", purpose)
    out = tmp_path / "run"
    assert main(["--templates", t, "--queries", str(q), "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert f"{q} is a test set" in err and "matcher.prepare" in err
    assert not out.exists()


def test_prepared_training_side_is_accepted(tmp_path, banks):
    _, t, _, _, _ = banks
    q = _prepared_like(tmp_path / "lm_train.h5", "training")
    assert main(["--templates", t, "--queries", str(q), "--out", str(tmp_path / "run"), *FAST,
                 "epochs=1"]) == 0


def test_val_templates_keep_validation_objects_out_of_training(tmp_path, banks):
    _, t, q, vt, vq = banks
    out = tmp_path / "run"
    assert main(["--templates", t, "--val-templates", vt, "--queries", q, "--val-queries", vq,
                 "--out", str(out), *FAST, "epochs=2"]) == 0
    cfg = ckpt.read_config(out)
    assert cfg["pair_objects"] == [1, 2] and cfg["val_objects"] == [3]
    assert list(cfg["val_templates"]) == [vt] and list(cfg["val_queries"]) == [vq]
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    data = lines[0]
    assert data["train_objects"] == [1, 2] and data["pair_objects"] == [1, 2]
    vals = [x for x in lines if "acc15" in x]
    assert len(vals) == 3 and all(x["val_templates"] == 16 for x in vals)  # object 3 only
    # DIR/best: the checkpoint of the best validation Acc15 (epoch 0 = untrained included)
    best = ckpt.read_config(out / "best")
    assert best["val_acc15"] == max(x["acc15"] for x in vals)
    first_best = next(x for x in vals if x["acc15"] == best["val_acc15"])
    assert best["epoch"] == first_best["epoch"]
    assert ckpt.load_model(out / "best").config["name"] == "base"


def test_an_object_in_training_and_validation_templates_is_refused(tmp_path, banks, capsys):
    _, t, q, _, _ = banks
    assert main(["--templates", t, "--val-templates", t, "--queries", q, "--out",
                 str(tmp_path / "run"), *FAST]) == 2
    assert "in both --templates and --val-templates" in capsys.readouterr().err


def test_queries_without_templates_are_counted_in_the_refusal(tmp_path, banks, capsys):
    """Queries of an object no bank holds used to vanish from the count ('0 without templates
    of their object' while all of them had none)."""
    _, t, _, _, _ = banks
    q = trainbanks.write(tmp_path / "q9.h5", (9,), 32, level=1, queries=True, seed=6)
    assert main(["--templates", t, "--queries", str(q), "--out", str(tmp_path / "run"),
                 *FAST]) == 2
    err = capsys.readouterr().err
    n = len(trainbanks.render_rows((9,), 32, level=1, queries=True, seed=6)["obj_id"])
    assert f"{n} queries of the files have no template of their object" in err
