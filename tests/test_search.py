"""matcher.search.search_index: the bank search equals a brute-force per-template reference."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matcher.search import kernels as search_kernels  # noqa: E402
from matcher.search.scoring import SIM_STAR  # noqa: E402
from matcher.search.search_index import SearchIndex  # noqa: E402
from matcher.search.similarity import similarity  # noqa: E402

BACKENDS = ["torch"] + (["numba"] if search_kernels.HAVE_NUMBA else [])


def brute(q, t, m, delta=0.2, use_mask=True, use_occlusion=True):
    """Float64, one (query, template) pair at a time: Eq. 4 / Eq. 6 of the paper."""
    out = np.zeros((len(q), len(t)))
    for a in range(len(q)):
        qa = q[a] / np.maximum(np.linalg.norm(q[a], axis=0), 1e-8)
        for b in range(len(t)):
            tb = t[b] / np.maximum(np.linalg.norm(t[b], axis=0), 1e-8)
            cells = (qa * tb).sum(0)
            mb = m[b] if use_mask else np.ones_like(m[b])
            if use_occlusion:
                cells = np.where(cells > delta, cells, 0.0)
            n = mb.sum()
            out[a, b] = (cells * mb).sum() / n if n else 0.0
    return out


def random_bank(rng, n=40, c=8, h=6, w=7, q=5):
    t = rng.standard_normal((n, c, h, w))
    m = (rng.random((n, h, w)) > 0.4).astype(np.uint8)
    m[3] = 0  # an empty mask scores 0
    m[4, :2] = 0  # cell range starts late
    qs = rng.standard_normal((q, c, h, w))
    qs[:, :, :2] = t[7, :, :2] + 0.1 * rng.standard_normal((q, c, 2, w))
    return t, m, qs


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("flags", [dict(), dict(use_mask=False), dict(use_occlusion=False),
                                   dict(delta=0.0), dict(delta=0.5)])
def test_scores_match_brute_force(backend, flags):
    rng = np.random.default_rng(0)
    t, m, qs = random_bank(rng)
    index = SearchIndex(t, m, np.arange(len(t)) // 10, backend=backend, batch=2,
                        unmasked=flags.get("use_mask") is False)
    got = index.scores(qs, scoring=SIM_STAR.replace(**flags))
    ref = brute(qs, t, m, **flags)
    tol = 1e-2 if backend == "numba" else 1e-5  # bf16 cell store
    if backend == "numba" and flags.get("use_occlusion", True):
        # a cosine within bf16 rounding of delta may cross it: that moves a score by up to
        # max(delta, its cosine) / |M|, so most scores are within tol, none beyond that
        err = np.abs(got - ref)
        count = m.reshape(len(m), -1).sum(1)
        bound = tol + (max(flags.get("delta", 0.2), 0.0) + 1e-2) / np.maximum(count, 1)
        assert (err <= tol).mean() >= 0.97 and (err <= bound[None]).all()
    else:
        np.testing.assert_allclose(got, ref, atol=tol)
    assert got[:, 3].tolist() == [0.0] * len(qs) or flags.get("use_mask") is False


@pytest.mark.parametrize("backend", BACKENDS)
def test_top1_equals_brute_force_on_random_banks(backend):
    rng = np.random.default_rng(1)
    agree = total = 0
    for _ in range(5):
        t, m, qs = random_bank(rng, n=200, c=16, h=8, w=8, q=8)
        index = SearchIndex(t, m, backend=backend)
        hits = index.topk(qs, k=3)
        ref = brute(qs, t, m)
        best = ref.argmax(1)
        margin = np.sort(ref, 1)[:, -1] - np.sort(ref, 1)[:, -2]
        clear = margin > 0.01  # the bf16 store may swap only near-ties
        assert (hits.rows[clear, 0] == best[clear]).all()
        agree += int((hits.rows[:, 0] == best).sum())
        total += len(qs)
        assert (np.diff(hits.scores, axis=1) <= 0).all()
    assert agree == total or backend == "numba"


def test_agrees_with_training_similarity():
    rng = np.random.default_rng(2)
    t, m, qs = random_bank(rng)
    index = SearchIndex(t, m, backend=BACKENDS[-1])
    ref = similarity(torch.tensor(qs).float(), torch.tensor(t).float(),
                     torch.tensor(m).float()).numpy()
    np.testing.assert_allclose(index.scores(qs), ref, atol=1e-2)


def test_rows_subset_and_objects():
    rng = np.random.default_rng(3)
    t, m, qs = random_bank(rng)
    index = SearchIndex(t, m, np.arange(len(t)) // 10)
    rows = index.rows_of([2])
    assert rows.tolist() == list(range(20, 30))
    hits = index.topk(qs, k=2, rows=rows)
    assert set(hits.rows.ravel()) <= set(rows)
    np.testing.assert_allclose(index.scores(qs, rows), index.scores(qs)[:, rows])
    with pytest.raises(ValueError, match="no template of objects"):
        index.rows_of([99])


def test_global_descriptors():
    rng = np.random.default_rng(4)
    d = rng.standard_normal((30, 12))
    index = SearchIndex(d)
    q = d[[5, 9]] * 3.0
    hits = index.topk(q, k=1)
    assert hits.rows[:, 0].tolist() == [5, 9]
    np.testing.assert_allclose(hits.scores[:, 0], 1.0, atol=1e-5)


def test_cell_similarity_heat_map():
    rng = np.random.default_rng(5)
    t, m, qs = random_bank(rng)
    index = SearchIndex(t, m)
    heat = index.cell_similarity(t[8], 8)
    assert heat.shape == t.shape[2:]
    assert np.isnan(heat[m[8] == 0]).all()
    np.testing.assert_allclose(heat[m[8] == 1], 1.0, atol=1e-2)


def test_bad_input():
    rng = np.random.default_rng(6)
    t, m, qs = random_bank(rng)
    with pytest.raises(ValueError, match="empty"):
        SearchIndex(t[:0], m[:0])
    with pytest.raises(ValueError, match="masks"):
        SearchIndex(t, m[:, :3])
    index = SearchIndex(t, m)
    with pytest.raises(ValueError, match="do not match the index"):
        index.scores(qs[:, :4])
    if index.backend == "numba":
        with pytest.raises(ValueError, match="unmasked=True"):
            index.scores(qs, scoring=SIM_STAR.replace(use_mask=False))
    with pytest.raises(ValueError, match="backend"):
        SearchIndex(t, m, backend="faiss")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("flags", [dict(), dict(use_mask=False), dict(use_occlusion=False)])
def test_cuda_search_equals_cpu_search(flags):
    """The torch backend on CUDA (the GPU path) against the exhaustive CPU search."""
    rng = np.random.default_rng(3)
    t, m, qs = random_bank(rng, n=300, c=16, h=12, w=12, q=32)
    obj = np.arange(len(t)) // 30
    unmasked = flags.get("use_mask") is False
    cpu = SearchIndex(t, m, obj, unmasked=unmasked)  # numba when installed, else torch on CPU
    gpu = SearchIndex(t, m, obj, device="cuda", backend="torch", unmasked=unmasked)
    sc = SIM_STAR.replace(**flags)
    a, b = cpu.topk(qs, 5, scoring=sc), gpu.topk(qs, 5, scoring=sc)
    np.testing.assert_allclose(b.scores, a.scores, atol=2e-2)  # bf16 / fp16 stores
    assert (a.rows[:, 0] == b.rows[:, 0]).mean() >= 0.95
