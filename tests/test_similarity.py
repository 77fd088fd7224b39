"""Sim / Sim* against a direct per-template reference; InfoNCE and the triplet baseline."""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matcher.search.similarity import grid_mask, sim, sim_star, similarity  # noqa: E402
from matcher.training.losses import info_nce, triplet_pairwise  # noqa: E402


def reference(q, t, m, delta=None):
    """One (query, template) pair at a time, per cell, in float64 numpy: the paper's formulas."""
    q, t, m = (np.asarray(x, np.float64) for x in (q, t, m))
    out = np.zeros((len(q), len(t)))
    for a in range(len(q)):
        for b in range(len(t)):
            qa = q[a] / np.maximum(np.linalg.norm(q[a], axis=0), 1e-8)
            tb = t[b] / np.maximum(np.linalg.norm(t[b], axis=0), 1e-8)
            cells = (qa * tb).sum(0)  # (H, W) cosine per cell
            if delta is not None:
                cells = np.where(cells > delta, cells, 0.0)
            n = m[b].sum()
            out[a, b] = (cells * m[b]).sum() / n if n else 0.0
    return out


@pytest.fixture
def data():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(5, 16, 7, 7, generator=g)
    t = torch.randn(9, 16, 7, 7, generator=g)
    t[:3] = q[:3] + 0.3 * torch.randn(3, 16, 7, 7, generator=g)  # some similar pairs
    m = (torch.rand(9, 7, 7, generator=g) > 0.4).float()
    m[4] = 0  # an empty template mask
    return q, t, m


def test_sim_matches_reference(data):
    q, t, m = data
    np.testing.assert_allclose(sim(q, t, m).numpy(), reference(q, t, m), atol=1e-5)


@pytest.mark.parametrize("delta", [0.0, 0.2, 0.5])
def test_sim_star_matches_reference_and_chunking(data, delta):
    q, t, m = data
    expected = reference(q, t, m, delta)
    for chunk in (1, 4, 1024):
        got = sim_star(q, t, m, delta=delta, chunk=chunk).numpy()
        np.testing.assert_allclose(got, expected, atol=1e-5)


def test_empty_mask_scores_zero_and_no_nan(data):
    q, t, m = data
    for scores in (sim(q, t, m), sim_star(q, t, m)):
        assert torch.isfinite(scores).all()
        assert (scores[:, 4] == 0).all()


def test_delta_boundary_is_strict():
    # one cell with cosine exactly 0.5, one with cosine 1: delta = 0.5 drops the first
    q = torch.tensor([[1.0, 1.0], [0.0, 0.0]]).reshape(1, 2, 1, 2)
    t = torch.tensor([[0.5, 1.0], [math.sqrt(0.75), 0.0]]).reshape(1, 2, 1, 2)
    m = torch.ones(1, 1, 2)
    assert sim(q, t, m).item() == pytest.approx(0.75, abs=1e-6)
    assert sim_star(q, t, m, delta=0.5).item() == pytest.approx(0.5, abs=1e-6)
    assert sim_star(q, t, m, delta=0.4999).item() == pytest.approx(0.75, abs=1e-6)


def test_switches_and_float16(data):
    q, t, m = data
    np.testing.assert_allclose(similarity(q, t, m, use_occlusion=False).numpy(),
                               sim(q, t, m).numpy())
    no_mask = similarity(q, t, m, use_mask=False, use_occlusion=False)
    np.testing.assert_allclose(no_mask.numpy(), reference(q, t, np.ones_like(m.numpy())),
                               atol=1e-5)
    half = sim_star(q.half().float(), t.half().float(), m)
    assert (half.argmax(1) == sim_star(q, t, m).argmax(1)).all()


def test_gradients_flow(data):
    q, t, m = data
    q = q.clone().requires_grad_(True)
    loss = -sim_star(q, t, m).diagonal().sum()
    loss.backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda x: sim(x, t[:2].double(), m[:2].double()),
                                    (q[:2].detach().double().requires_grad_(True),))


def test_grid_mask_any_coverage_counts():
    mask = torch.zeros(1, 8, 8)
    mask[0, 0, 0] = 1  # one pixel of the top-left 2x2 cell
    grid = grid_mask(mask, (4, 4))
    assert grid.shape == (1, 4, 4) and grid[0, 0, 0] == 1 and grid.sum() == 1


def test_info_nce_variants_by_hand():
    s = torch.tensor([[0.9, 0.1, 0.2], [0.3, 0.8, 0.0], [0.1, 0.4, 0.7]])
    logits = s.numpy() / 0.1
    incl = np.mean([np.log(np.exp(r).sum()) - r[i] for i, r in enumerate(logits)])
    excl = np.mean([np.log(np.exp(np.delete(r, i)).sum()) - r[i] for i, r in enumerate(logits)])
    assert info_nce(s, exclude_positive=False).item() == pytest.approx(incl, rel=1e-5)
    assert info_nce(s, exclude_positive=True).item() == pytest.approx(excl, rel=1e-5)
    assert info_nce(s) < info_nce(s.T.flip(0))  # a worse matching costs more
    with pytest.raises(ValueError, match="M >= B"):  # fewer templates than queries
        info_nce(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="at least 2"):
        info_nce(torch.zeros(1, 1))


def test_triplet_pairwise_by_hand():
    a, p, n = torch.zeros(1, 2), torch.tensor([[0.1, 0.0]]), torch.tensor([[1.0, 0.0]])
    expected = max(0.0, 1 - 1.0 / (0.01 + 0.01)) + 0.01
    assert triplet_pairwise(a, p, n).item() == pytest.approx(expected)
    far = triplet_pairwise(a, p, torch.tensor([[0.0, 0.0]]))  # negative on the anchor
    assert far.item() == pytest.approx(1.0 + 0.01)
