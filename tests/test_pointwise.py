"""matcher.nets.pointwise: the cache-blocked 1x1 head equals the two convolutions it replaces."""

import pytest

torch = pytest.importorskip("torch")

from matcher.nets import pointwise  # noqa: E402
from matcher.nets.pointwise import PointwiseMLP, _FusedMLP  # noqa: E402


def _pair(in_ch=7, hidden=32, out_ch=5):
    torch.manual_seed(0)
    fused = PointwiseMLP(in_ch, hidden, out_ch)
    plain = PointwiseMLP(in_ch, hidden, out_ch, fused=False)
    plain.load_state_dict(fused.state_dict())
    return fused, plain


def test_gradcheck_float64(monkeypatch):
    monkeypatch.setattr(pointwise, "CHUNK_ROWS", 7)  # several chunks and a ragged last one
    torch.manual_seed(1)
    args = [torch.randn(30, 4), torch.randn(6, 4), torch.randn(6), torch.randn(3, 6),
            torch.randn(3)]
    args = [a.double().requires_grad_() for a in args]
    assert torch.autograd.gradcheck(_FusedMLP.apply, args)


@pytest.mark.parametrize("chunk", [1024, 50])
def test_matches_two_convolutions(monkeypatch, chunk):
    monkeypatch.setattr(pointwise, "CHUNK_ROWS", chunk)
    fused, plain = _pair()
    x = torch.rand(3, 7, 11, 13)
    assert fused.use_fused(x) and not plain.use_fused(x)
    gy = torch.randn(3, 5, 11, 13)
    outs = []
    for m in (fused, plain):
        xx = x.clone().requires_grad_()
        y = m(xx)
        grads = torch.autograd.grad(y, [xx, *m.parameters()], gy)
        outs.append((y.detach(), grads))
    (ya, ga), (yb, gb) = outs
    assert ya.shape == (3, 5, 11, 13)
    torch.testing.assert_close(ya, yb, rtol=1e-5, atol=1e-6)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_falls_back_under_autocast_and_float64():
    fused, _ = _pair()
    x = torch.rand(2, 7, 4, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not fused.use_fused(x)
        assert fused(x).dtype == torch.bfloat16
    assert not fused.double().use_fused(x.double())
