"""One rule for an image-size mismatch: matcher.index, matcher.eval and PoseEstimator
refuse a bank (templates or queries) whose images are not at the model's input size, naming the
file and both sizes (exit 2), unless resizing is asked for; then the features are those of the
resize rule (bilinear RGB, nearest masks: matcher.nets.image_input.fit)."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")
pytest.importorskip("PIL")

import torch.nn.functional as F  # noqa: E402
import trainbanks  # noqa: E402

from matcher.evaluation.cli import main as eval_main  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from matcher.search.similarity import grid_mask  # noqa: E402
from template_bank import Bank  # noqa: E402


@pytest.fixture(scope="module")
def sizes(tmp_path_factory):
    d = tmp_path_factory.mktemp("size")
    torch.manual_seed(0)
    ckpt.save(d / "run", build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    return {"dir": d, "run": str(d / "run"),
            "t32": trainbanks.write(d / "t32.h5", (1, 2), 32, level=1),
            "t40": trainbanks.write(d / "t40.h5", (1, 2), 40, level=1),
            "q32": trainbanks.write(d / "q32.h5", (1, 2), 32, level=1, queries=True, seed=3),
            "q40": trainbanks.write(d / "q40.h5", (1, 2), 40, level=1, queries=True, seed=3)}


def _copy(src, dst: Path) -> Path:
    dst.write_bytes(Path(src).read_bytes())
    return dst


def test_index_refuses_another_size_unless_resize(sizes, tmp_path, capsys):
    bank = _copy(sizes["t40"], tmp_path / "t40.h5")
    assert index_main(["--checkpoint", sizes["run"], "--bank", str(bank)]) == 2
    err = capsys.readouterr().err
    assert str(bank) in err and "40x40 but the model takes 32x32" in err and "--resize" in err
    with Bank(bank) as b:
        assert b.features is None  # nothing written
    assert index_main(["--checkpoint", sizes["run"], "--bank", str(bank), "--resize",
                       "--dtype", "float32"]) == 0
    model = ckpt.load_model(sizes["run"])
    with Bank(bank) as b, torch.no_grad():  # what the former implicit resize computed
        rgb = torch.from_numpy(b.read("rgb")).permute(0, 3, 1, 2).float() / 255
        x = F.interpolate(rgb, size=(32, 32), mode="bilinear", align_corners=False,
                          antialias=True)
        m = F.interpolate(torch.from_numpy(b.read("mask").astype(np.float32))[:, None],
                          size=(32, 32), mode="nearest")[:, 0]
        want = model(x).float()
        fs = b.features
        np.testing.assert_allclose(fs.maps(), want.numpy(), atol=1e-5, rtol=1e-5)
        np.testing.assert_array_equal(fs.masks(), grid_mask(m, want.shape[-2:]).numpy())


@pytest.mark.parametrize("which", ["bank", "queries"])
def test_eval_refuses_another_size_unless_resize(sizes, tmp_path, capsys, which):
    t = _copy(sizes["t40" if which == "bank" else "t32"], tmp_path / "t.h5")
    q = sizes["q40" if which == "queries" else "q32"]
    bad = t if which == "bank" else q
    args = ["--checkpoint", sizes["run"], "--bank", str(t), "--queries", str(q), "--out",
            str(tmp_path / "ev"), "--no-progress", "--figures", "0"]
    assert eval_main(args) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "40x40 but the model takes 32x32" in err and "--resize" in err
    assert not (tmp_path / "ev").exists()
    with Bank(t) as b:
        assert b.features is None  # refused before any compute
    assert eval_main(args + ["--resize"]) == 0
    assert (tmp_path / "ev" / "report.md").is_file()


def test_estimator_refuses_another_size_unless_resize(sizes, tmp_path):
    from matcher.engine.estimator import PoseEstimator

    t40 = _copy(sizes["t40"], tmp_path / "t40.h5")
    with pytest.raises(ValueError, match=r"t40\.h5: images are 40x40 but the model takes 32x32"):
        PoseEstimator(sizes["run"], [t40])
    t32 = _copy(sizes["t32"], tmp_path / "t32.h5")
    est = PoseEstimator(sizes["run"], [t32])
    crop = np.zeros((40, 40, 3), np.uint8)
    with pytest.raises(ValueError, match="crop_rgb: images are 40x40.*resize=True"):
        est.estimate(crop)
    assert len(PoseEstimator(sizes["run"], [t32], resize=True).estimate(crop, k=2)) == 2
    assert len(PoseEstimator(sizes["run"], [t40], resize=True).estimate(crop, k=2)) == 2
