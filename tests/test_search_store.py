"""matcher.search.kernels cell stores: the int8 and bf16 stores against the fp32 reference.

Exact where the store is exact (the kernel scores equal a float64 computation on the decoded
cells; masks round-trip), agreement rates where quantisation may swap near-ties.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matcher.search import kernels  # noqa: E402
from matcher.search.scoring import SIM_STAR  # noqa: E402
from matcher.search.search_index import SearchIndex  # noqa: E402
from matcher.search.similarity import sim_star  # noqa: E402

SIM = SIM_STAR.replace(use_occlusion=False)  # Eq. 4

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="the CPU kernels need numba")


def unit(x):
    x = x.reshape(len(x), x.shape[1], -1)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-8)


def near_tie_bank(rng, views=60, variants=8, c=16, h=12, w=12, q=48, spread=0.35):
    """Groups of templates that are small perturbations of one map (like neighbouring views
    and in-plane steps): their scores differ by little, so quantisation can swap them."""
    base = rng.standard_normal((views, 1, c, h, w)).astype(np.float32)
    t = (base + spread * rng.standard_normal((views, variants, c, h, w))).reshape(-1, c, h, w)
    yy, xx = np.mgrid[:h, :w]
    cy, cx, r = rng.uniform(4, 8, (3, len(t), 1, 1))
    m = (((yy - cy) ** 2 + (xx - cx) ** 2) <= (r * 0.8) ** 2).astype(np.uint8)
    src = rng.integers(0, len(t), q)
    qs = t[src] + 0.6 * rng.standard_normal((q, c, h, w)).astype(np.float32)
    occluded = rng.random((q, 1, h, w)) < 0.3
    qs = np.where(occluded, rng.standard_normal(qs.shape).astype(np.float32), qs)
    return t, m, qs


def fp32_scores(t, m, qs, delta=0.2):
    return sim_star(torch.from_numpy(qs), torch.from_numpy(t), torch.from_numpy(m).float(),
                    delta).numpy()


def decoded_scores(store, qs, c, hw, delta=0.2):
    """float64 Sim* of the decoded cells: what the kernel must compute from this store."""
    cells = np.stack([store.cells(n, c, hw) for n in range(len(store))]).astype(np.float64)
    masks = np.stack([store.mask_of(n, hw) for n in range(len(store))]).astype(np.float64)
    q = unit(qs).astype(np.float32)
    if store.layout == "quads":  # the hardware bf16 dot product rounds the query to bf16 too
        q = kernels.from_bf16_bits(kernels.to_bf16_bits(q))
    cos = np.einsum("qci,nci->qni", q.astype(np.float64), cells)
    kept = np.where(cos > delta, cos, 0.0) * masks[None]
    count = masks.sum(1)
    return np.where(count > 0, kept.sum(2) / np.maximum(count, 1), 0.0)


def test_bf16_bits_round_to_nearest_even_as_torch():
    rng = np.random.default_rng(10)
    x = np.concatenate([rng.standard_normal(20000).astype(np.float32) * 10.0 ** rng.integers(
        -30, 30, 20000), np.float32([0.0, -0.0, 1.0, 1.00390625, 1.01171875, -1.01171875,
                                     3e38, 1e-40, -1e-40])]).astype(np.float32)
    ref = torch.from_numpy(x).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    np.testing.assert_array_equal(kernels.to_bf16_bits(x), ref)  # ties to even included
    np.testing.assert_array_equal(kernels.from_bf16_bits(ref), torch.from_numpy(x).to(
        torch.bfloat16).float().numpy())


def test_int8_quantisation_rule():
    rng = np.random.default_rng(0)
    cells = unit(rng.standard_normal((50, 16, 9)).astype(np.float32))
    cells[3, :, 2] = 0.0  # a zero cell
    v, scale = kernels.quantize_int8(cells)
    assert v.dtype == np.int8 and scale.dtype == np.float32
    peak = np.abs(v.astype(int)).max(1)
    assert (peak[cells.any(1)] == 127).all()  # each nonzero cell uses the full int8 range
    assert v[3, :, 2].tolist() == [0] * 16 and scale[3, 2] == 1.0
    decoded = v * scale[:, None]
    norms = np.linalg.norm(decoded, axis=1)[cells.any(1)]
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)  # unit norm again
    cos = (decoded * cells).sum(1)[cells.any(1)]
    assert cos.min() > 1 - 2e-4  # only the direction moves, by < 1.2 degrees


@pytest.mark.parametrize("kind", kernels.KINDS)
def test_store_round_trip_and_exact_scores(kind):
    rng = np.random.default_rng(1)
    t, m, qs = near_tie_bank(rng, views=10, variants=4, q=6)
    m[5] = 0  # empty mask: score 0
    m[6, :3] = 0
    index = SearchIndex(t, m, backend="numba", store=kind)
    hw = m[0].size
    for n in range(len(t)):
        assert index._store.mask_of(n, hw).tolist() == m[n].ravel().tolist()
    got = index.scores(qs)
    ref = decoded_scores(index._store, qs, t.shape[1], hw)
    # the kernel is exact on its store (vdpbf16ps rounds each pair sum to float32: 1e-5)
    np.testing.assert_allclose(got, ref, atol=1e-5 if index._store.layout == "quads" else 2e-6)
    assert got[:, 5].tolist() == [0.0] * len(qs)
    tol = 1e-5 if kind == "fp32" else 5e-3  # quantisation error
    np.testing.assert_allclose(got, fp32_scores(t, m, qs), atol=tol)


def test_chunks_cover_each_mask_greedily_without_overlap():
    """The layout's rule: a chunk starts at the first mask cell not yet covered, so chunks
    never overlap, every mask cell is covered, and no other start rule needs fewer chunks."""
    rng = np.random.default_rng(7)
    flat = rng.random((40, 63)) < rng.uniform(0.05, 0.9, (40, 1))
    flat[0] = False  # an empty mask owns no chunk
    flat[1, -1] = True  # the grid's last cell: its chunk runs past the grid
    start, coff = kernels._chunks(flat)
    assert coff[0] == 0 and coff[1] == 0 and coff[-1] == len(start)
    w = kernels.CHUNK
    for n in range(len(flat)):
        s = start[coff[n]:coff[n + 1]].astype(int)
        covered = np.zeros(63 + w, bool)
        for a in s:
            assert flat[n, a] and not covered[a]  # starts on an uncovered mask cell
            covered[a:a + w] = True
        assert covered[:63][flat[n]].all()
        assert (np.diff(s) >= w).all()
        # lower bound: cells farther apart than a chunk can never share one
        cells, need, end = np.flatnonzero(flat[n]), 0, -1
        for x in cells:
            need, end = (need + 1, x + w) if x >= end else (need, end)
        assert len(s) == need


@pytest.mark.parametrize("kind", kernels.KINDS)
def test_odd_grid_and_edge_cells_score_exactly(kind):
    """A 7 x 9 grid (63 cells, not a multiple of the chunk) with mask cells at both ends."""
    rng = np.random.default_rng(8)
    t = rng.standard_normal((30, 16, 7, 9)).astype(np.float32)
    m = (rng.random((30, 7, 9)) < 0.5).astype(np.uint8)
    m[:, 0, 0] = m[:, -1, -1] = 1
    m[3] = 1  # a full mask
    qs = rng.standard_normal((5, 16, 7, 9)).astype(np.float32)
    index = SearchIndex(t, m, backend="numba", store=kind, unmasked=True)
    for n in range(len(t)):
        assert index._store.mask_of(n, 63).tolist() == m[n].ravel().tolist()
    exact = 1e-5 if index._store.layout == "quads" else 2e-6
    np.testing.assert_allclose(index.scores(qs), decoded_scores(index._store, qs, 16, 63),
                               atol=exact)
    tol = 1e-5 if kind == "fp32" else 5e-3  # quantisation error (no threshold to cross)
    sim = SearchIndex(t, m, backend="torch").scores(qs, scoring=SIM)
    np.testing.assert_allclose(index.scores(qs, scoring=SIM), sim, atol=tol)
    if kind == "fp32":
        np.testing.assert_allclose(index.scores(qs), fp32_scores(t, m, qs), atol=tol)
    full = SearchIndex(t, np.ones_like(m), backend="torch").scores(qs, scoring=SIM)
    np.testing.assert_allclose(index.scores(qs, scoring=SIM.replace(use_mask=False)), full,
                               atol=tol)


@pytest.mark.skipif(not kernels.bf16_dot.HAVE_BF16_DOT, reason="needs AVX512-BF16")
def test_bf16_quads_layout_and_portable_kernel_agree():
    """The hardware bf16 dot product (quads layout, bfloat16 query) against the portable
    kernel on the same bf16 cells (planar layout, float32 query): same decoded cells, scores
    within the query's bfloat16 rounding; the quads layout is refused where it cannot run."""
    rng = np.random.default_rng(9)
    t, m, qs = near_tie_bank(rng, views=20, variants=4, q=16)
    raw, flat = unit(t).astype(np.float32), m.reshape(len(m), -1)
    quads = kernels.CellStore.build(raw, flat, kind="bf16", quads=True)
    planar = kernels.CellStore.build(raw, flat, kind="bf16", quads=False)
    assert (quads.layout, planar.layout) == ("quads", "planar")
    for n in (0, 7, len(t) - 1):
        np.testing.assert_array_equal(quads.cells(n, 16, 144), planar.cells(n, 16, 144))
        np.testing.assert_array_equal(quads.mask_of(n, 144), planar.mask_of(n, 144))
    q, rows = unit(qs).astype(np.float32), np.arange(len(t))
    a = kernels.sim_star_cpu(quads, rows, q, 0.2)
    b = kernels.sim_star_cpu(planar, rows, q, 0.2)
    err = np.abs(a - b)  # a cosine within the rounding of delta may cross it: delta / |M|
    assert (err < 1e-3).mean() >= 0.97 and err.max() < 0.21 / flat.sum(1).min()
    assert (a.argmax(1) == b.argmax(1)).mean() >= 0.9
    np.testing.assert_allclose(a, decoded_scores(quads, qs, 16, 144), atol=1e-5)
    np.testing.assert_allclose(b, decoded_scores(planar, qs, 16, 144), atol=2e-6)
    with pytest.raises(ValueError, match="quads layout"):
        kernels.CellStore.build(raw, flat, kind="int8", quads=True)
    with pytest.raises(ValueError, match="multiple of 4"):
        kernels.CellStore.build(raw[:, :14], flat, kind="bf16", quads=True)
    assert kernels.CellStore.build(unit(t[:, :14]), flat).layout == "planar"  # auto: C % 4


@pytest.mark.skipif(not kernels.bf16_dot.HAVE_BF16_DOT, reason="needs AVX512-BF16")
@pytest.mark.parametrize("c", [4, 8, 32])
def test_bf16_quads_kernel_other_channel_counts(c):
    """The hardware kernel's code is generated per channel count: each computes Sim* of its
    decoded cells (C = 16 above)."""
    rng = np.random.default_rng(c)
    t = rng.standard_normal((40, c, 144)).astype(np.float32)
    m = (rng.random((40, 144)) < 0.5).astype(np.uint8)
    qs = rng.standard_normal((3, c, 144)).astype(np.float32)
    qs[1] = t[5] + 0.3 * qs[1]  # one query near template 5
    store = kernels.CellStore.build(unit(t).astype(np.float32), m)
    assert store.layout == "quads"
    got = kernels.sim_star_cpu(store, np.arange(40), unit(qs).astype(np.float32), 0.2)
    np.testing.assert_allclose(got, decoded_scores(store, qs, c, 144), atol=1e-5)
    assert got[1].argmax() == 5


@pytest.mark.parametrize("kind", kernels.KINDS)
def test_top1_agreement_with_fp32(kind):
    rng = np.random.default_rng(2)
    agree = total = 0
    for _ in range(3):
        t, m, qs = near_tie_bank(rng, spread=0.15)  # median top-2 gap 0.011, min 3e-5
        ref = fp32_scores(t, m, qs).argmax(1)
        got = SearchIndex(t, m, backend="numba", store=kind).topk(qs).rows[:, 0]
        agree += int((got == ref).sum())
        total += len(qs)
    assert agree / total >= 0.99, f"{kind}: top-1 = fp32 on {agree}/{total}"


def test_int8_with_exact_rerank_is_the_fp32_top_k():
    """set_rerank: the int8 store's best candidates re-scored from float features give the
    fp32 order and scores; without it the int8 top-1 swaps some near ties."""
    rng = np.random.default_rng(6)
    t, m, qs = near_tie_bank(rng, spread=0.02, q=96)  # near ties: int8 alone swaps 3 of 96
    ref = fp32_scores(t, m, qs)
    index = SearchIndex(t, m, backend="numba", store="int8")
    alone = index.topk(qs, 3).rows
    reads = []
    index.set_rerank(lambda rows: (reads.append(rows), (t[rows], m[rows]))[1], 4)
    hits = index.topk(qs, 3)
    assert (alone[:, 0] != ref.argmax(1)).any()
    assert (hits.rows[:, 0] == ref.argmax(1)).all()
    np.testing.assert_allclose(hits.scores, np.take_along_axis(ref, hits.rows, 1), atol=1e-5)
    assert all((np.diff(r) > 0).all() for r in reads)  # sorted unique rows, as h5py wants
    assert sum(len(r) for r in reads) <= 4 * len(qs)  # only the candidates are read
    with pytest.raises(ValueError, match=">= 1"):
        index.set_rerank(lambda rows: None, 0)


def test_coarse_to_fine_is_reranked_too():
    """A plan whose coarse rows are every template finds the exhaustive candidates; with the
    re-rank set, its top-1 is fp32's, as the exhaustive search's."""
    from matcher.search.coarse_fine import CoarseToFine

    rng = np.random.default_rng(6)
    t, m, qs = near_tie_bank(rng, spread=0.02, q=96)
    ref = fp32_scores(t, m, qs).argmax(1)
    n = len(t)
    plan = CoarseToFine(np.arange(n), np.zeros(n + 1, np.int64), np.zeros(0, np.int64), keep=8)
    index = SearchIndex(t, m, backend="numba", store="int8")
    assert (index.topk(qs, plan=plan).rows[:, 0] != ref).any()  # near ties int8 swaps
    index.set_rerank(lambda rows: (t[rows], m[rows]), 4)
    assert (index.topk(qs, plan=plan).rows[:, 0] == ref).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("kind", kernels.KINDS)
def test_cuda_search_equals_cpu_store(kind):
    """The torch search on CUDA (float16 and float32) against the exhaustive CPU search."""
    rng = np.random.default_rng(6)
    t, m, qs = near_tie_bank(rng, views=40, variants=8, q=64, spread=0.35)
    cpu = SearchIndex(t, m, backend="numba", store=kind).topk(qs, 3)
    for dtype in (torch.float16, torch.float32):
        gpu = SearchIndex(t, m, device="cuda", backend="torch", dtype=dtype).topk(qs, 3)
        np.testing.assert_allclose(gpu.scores, cpu.scores, atol=1e-2)
        assert (gpu.rows[:, 0] == cpu.rows[:, 0]).mean() >= 0.98


def test_int8_halves_the_values():
    rng = np.random.default_rng(3)
    t, m, _ = near_tie_bank(rng, views=10, variants=4, q=1)
    a = SearchIndex(t, m, backend="numba", store="bf16")._store
    b = SearchIndex(t, m, backend="numba", store="int8")._store
    assert b.vals.nbytes * 2 == a.vals.nbytes
    cells, chunks = a.stored_cells, len(a.start)
    assert b.stored_cells == cells and a.start.dtype == np.uint16
    # beside the values: per chunk its first cell (2 B) and, bf16, one mask byte; per
    # template 12 B (chunk offset, 1 / |M|); int8: one float32 scale per cell
    assert a.nbytes - a.vals.nbytes == chunks * 3 + len(t) * 12 + 8 + 4
    assert b.nbytes - b.vals.nbytes == chunks * 2 + cells * 4 + len(t) * 12 + 8


@pytest.mark.parametrize("kind", kernels.KINDS)
def test_unmasked_and_sim_on_int8(kind):
    rng = np.random.default_rng(4)
    t, m, qs = near_tie_bank(rng, views=6, variants=4, q=5)
    index = SearchIndex(t, m, backend="numba", store=kind, unmasked=True)
    torch_index = SearchIndex(t, m, backend="torch", unmasked=True)
    for flags in (dict(use_mask=False), dict(use_occlusion=False), dict(delta=0.5)):
        sc = SIM_STAR.replace(**flags)
        err = np.abs(index.scores(qs, scoring=sc) - torch_index.scores(qs, scoring=sc))
        if flags.get("delta"):  # a cosine within ~4e-3 of delta may cross it: delta / |M|
            assert (err < 5e-3).mean() >= 0.97 and err.max() < 0.52 / m.sum((1, 2)).min()
        else:
            assert err.max() < 5e-3


def test_bad_store_and_query_shape():
    rng = np.random.default_rng(5)
    t, m, qs = near_tie_bank(rng, views=2, variants=2, q=2)
    with pytest.raises(ValueError, match="store must be one of"):
        SearchIndex(t, m, store="int4")
    with pytest.raises(ValueError, match="numba backend"):
        SearchIndex(t, m, store="int8", backend="torch")
    index = SearchIndex(t, m, store="int8")
    with pytest.raises(ValueError, match=r"\(Q, 16, 12, 12\)"):
        index.scores(qs[:, :, :6])
