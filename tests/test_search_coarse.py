"""matcher.search.coarse_fine: coarse-to-fine search against the exhaustive search, on synthetic
banks whose neighbouring templates are alike (matcher.search.synthetic)."""

import numpy as np
import pytest

from matcher.search import kernels, synthetic
from matcher.search.coarse_fine import (
    CoarseToFine,
    cover_views,
    mean_spacing_deg,
    plan_from_poses,
    view_inplane_plan,
)
from matcher.search.search_index import SearchIndex

STORE = "int8" if kernels.HAVE_NUMBA else "bf16"


@pytest.fixture(scope="module")
def bank():
    rng = np.random.default_rng(0)
    field = synthetic.ViewField(rng, grid=12)
    b = synthetic.view_bank(field, 162, 12)
    index = SearchIndex(b.maps, b.masks, b.view // 40, store=STORE)
    qs = synthetic.queries(field, rng, 200)
    return b, index, qs, index.topk(qs, 3)


def recall(bank, **plan_kw) -> float:
    b, index, qs, exhaustive = bank
    plan = view_inplane_plan(b.dirs, b.view, b.inplane, b.n_inplane, **plan_kw)
    return float((index.topk(qs, 1, plan=plan).rows[:, 0] == exhaustive.rows[:, 0]).mean())


def test_recall_of_the_exhaustive_top1(bank):
    spacing = mean_spacing_deg(bank[0].dirs)  # 15.1 deg for 162 views
    assert recall(bank, inplane_step=3) >= 0.99  # 1/3 of the rows scored first
    assert recall(bank, inplane_step=2, view_spacing_deg=2 * spacing) >= 0.99  # 1/10 first
    # the measurement discriminates: a too coarse plan, one candidate refined, misses some
    assert recall(bank, inplane_step=3, view_spacing_deg=3 * spacing, keep=1) < 0.95


def test_refining_every_candidate_is_exhaustive(bank):
    b, index, qs, exhaustive = bank
    plan = view_inplane_plan(b.dirs, b.view, b.inplane, b.n_inplane, inplane_step=3)
    plan = CoarseToFine(plan.coarse, plan.indptr, plan.fine, keep=len(plan.coarse))
    hits = index.topk(qs[:20], 3, plan=plan)
    assert (hits.rows == exhaustive.rows[:20]).all()
    assert (hits.scores == exhaustive.scores[:20]).all()


def test_plan_structure(bank):
    b = bank[0]
    plan = view_inplane_plan(b.dirs, b.view, b.inplane, b.n_inplane, inplane_step=3)
    assert len(plan.coarse) == 162 * 4 and (b.inplane[plan.coarse] % 3 == 0).all()
    covered = np.zeros(len(b.view), bool)
    covered[plan.fine] = True
    assert covered.all()  # every template is some coarse row's neighbour
    m = 5
    fine = plan.fine[plan.indptr[m]:plan.indptr[m + 1]]
    step = (b.inplane[fine] - b.inplane[plan.coarse[m]]) % 12
    assert set(step.tolist()) == {0, 1, 2, 3, 9, 10, 11}
    kept = cover_views(b.dirs, 30.0)
    cos = b.dirs @ b.dirs[kept].T
    assert (cos.max(1) >= np.cos(np.radians(30.0)) - 1e-12).all() and len(kept) < 162 / 2


def test_known_object_rows(bank):
    b, index, qs, _ = bank
    rows = index.rows_of([1])
    plan = view_inplane_plan(b.dirs, b.view, b.inplane, b.n_inplane, inplane_step=3)
    hits = index.topk(qs[:30], 2, rows=rows, plan=plan)
    assert set(hits.rows.ravel()) <= set(rows.tolist())
    exact = index.topk(qs[:30], 1, rows=rows)
    assert (hits.rows[:, 0] == exact.rows[:, 0]).mean() >= 0.95


def test_plan_from_poses_keeps_objects_apart(bank):
    b = bank[0]
    obj = np.repeat([3, 7], len(b.view))  # two objects with the same views and steps
    view_dir = np.tile(b.dirs[b.view], (2, 1))
    inplane_deg = np.tile(b.inplane * 30.0, 2)
    plan = plan_from_poses(obj, view_dir, inplane_deg, inplane_step=3, view_factor=2.0)
    per = len(plan.coarse) // 2
    assert (obj[plan.coarse] == 3).sum() == per and (obj[plan.coarse] == 7).sum() == per
    for m in range(len(plan.coarse)):
        fine = plan.fine[plan.indptr[m]:plan.indptr[m + 1]]
        assert (obj[fine] == obj[plan.coarse[m]]).all()
    covered = np.zeros(len(obj), bool)
    covered[plan.fine] = True
    assert covered.all()
