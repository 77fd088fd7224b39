"""matcher.nets.inference: the traced, frozen network equals the eager one (float32) and stays
close under bfloat16; matcher.index records the precision and recomputes on a change."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

import trainbanks  # noqa: E402

from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.nets.inference import inference_forward  # noqa: E402
from matcher.nets.models import build_model  # noqa: E402
from matcher.search.cli import main as index_main  # noqa: E402
from template_bank import Bank  # noqa: E402


def _rel(a, b):
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("name, size", [("base", 64), ("lite0", 224)])
def test_frozen_float32_equals_eager_and_bf16_stays_close(name, size):
    if name == "lite0":
        pytest.importorskip("efficientnet_lite_pytorch")
    torch.manual_seed(0)
    kw = {"imagenet": False} if name == "lite0" else {"input_size": size}
    model = build_model(name, **kw).eval()
    x = torch.rand(5, 3, size, size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = model(x)
    fast = inference_forward(model, "float32")(x)
    assert fast.shape == ref.shape and _rel(fast, ref) < 1e-4
    bf16 = inference_forward(model, "bfloat16")(x).float()
    assert 0 < _rel(bf16, ref) < 0.1  # bfloat16 keeps 8 bits of mantissa


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision 'fp8'"):
        inference_forward(build_model("base", input_size=32), "fp8")


def test_index_records_the_precision_and_recomputes_on_a_change(tmp_path, capsys):
    bank = trainbanks.write(tmp_path / "t.h5", (1,), 32, level=1)
    run = tmp_path / "run"
    torch.manual_seed(0)
    ckpt.save(run, build_model("base", input_size=32, feature_dim=8),
              {"banks": {}, "step": 0, "epoch": 0})
    maps = {}
    for precision in ("float32", "bfloat16", "float32"):
        assert index_main(["--checkpoint", str(run), "--bank", str(bank), "--precision",
                           precision, "--device", "cpu"]) == 0
        with Bank(bank) as b:
            fs = b.features
            assert fs.extractor == ("base" if precision == "float32" else "base+bf16")
            maps[precision] = fs.maps().astype(np.float32)
    assert "replacing the features" in capsys.readouterr().err
    diff = np.abs(maps["bfloat16"] - maps["float32"]).max()
    assert 0 < diff < 0.1 * np.abs(maps["float32"]).max()
