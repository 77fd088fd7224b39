"""The shipped checkpoint: package data, model card, ``--checkpoint pretrained`` in
matcher.index and PoseEstimator, loadable without the ImageNet weights package."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_lite_pytorch")

import trainbanks  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from posekit.datasets import load_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(2)


def test_the_default_checkpoint_ships_with_its_card():
    assert ckpt.DEFAULT_PRETRAINED in ckpt.shipped_checkpoints()
    folder = ckpt.resolve_checkpoint("pretrained")
    assert folder == ckpt.resolve_checkpoint(f"pretrained:{ckpt.DEFAULT_PRETRAINED}")
    assert (folder / "model.safetensors").stat().st_size <= 30 * 2**20
    card = (folder / "MODEL_CARD.md").read_text()
    for section in ("## Data", "## Command", "## Hours", "## Seeds", "## Measured"):
        assert section in card, section
    rec = json.loads((folder / "config.json").read_text())
    assert rec["model"]["name"] == "lite0" and rec["model"]["input_size"] == 224
    # trained on the training objects only: no validation or test object formed a pair
    split = load_json("training_objects.json")
    held = set(split["pretrained_split"]["val"]) | set(split["pretrained_split"]["test"])
    assert not held & set(rec["pair_objects"]) and set(rec["val_objects"]) <= held


def test_pretrained_loads_without_the_weights_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "efficientnet_lite0_pytorch_model", None)
    model = ckpt.load_model("pretrained")
    with torch.no_grad():
        out = model(torch.rand(1, 3, 224, 224))
    assert tuple(out.shape) == (1, 16, 28, 28) and torch.isfinite(out).all()


@pytest.fixture(scope="module")
def bank224(tmp_path_factory):
    d = tmp_path_factory.mktemp("p224")
    return trainbanks.write(d / "t.h5", (1, 2), 224, level=1)


def test_index_and_estimator_take_pretrained(bank224):
    from matcher.engine.estimator import PoseEstimator
    from template_bank import Bank

    proc = subprocess.run([sys.executable, "-m", "matcher.index", "--checkpoint", "pretrained",
                           "--bank", str(bank224)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    est = PoseEstimator("pretrained", [bank224])
    bank = Bank(bank224)
    rows = [0, 5, 17]
    for row in rows:  # a template as the query finds itself (known answer)
        hyp = est.estimate(bank.read("rgb", row), k=1)[0]
        assert hyp.template == row and hyp.obj_id == int(bank.read("obj_id")[row])
        assert np.isfinite(hyp.score)


def test_the_mixed_variant_is_shipped_by_name_and_holds_the_default_heads_features():
    """``pretrained:lite0-mix``: 56 channels per cell, of which the first 16 are the default
    model's head features (each cell's part at its own scale: cosine 1 per cell)."""
    import torch

    from matcher.nets.checkpoint import load_model, shipped_checkpoints

    assert {"lite0-mix", "lite0-occlusion"} <= set(shipped_checkpoints())
    mix, head = load_model("pretrained:lite0-mix"), load_model("pretrained:lite0-occlusion")
    x = torch.rand(1, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = mix(x), head(x)
    assert a.shape == (1, 56, 28, 28) and mix.config["mix"] == [0.5, 0.5, 0.0]
    cos = torch.nn.functional.cosine_similarity(a[:, :16], b, dim=1)
    assert torch.allclose(cos, torch.ones_like(cos), atol=1e-4)
