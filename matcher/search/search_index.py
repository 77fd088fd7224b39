"""Template retrieval: top-k templates by Sim* (or Sim, or global cosine) over a whole bank.

``SearchIndex`` holds the features of every template of one or more banks in memory:

* local features: ``maps (N, C, h, w)`` float (any float dtype), ``masks (N, h, w)`` 0/1 on the
  same grid (``matcher.search.similarity.grid_mask``'s rule); cells are unit-normalised at
  build time.
* global descriptors (``*-global`` models): ``maps (N, D)``; the score is the cosine.

Queries are given in the same layout as the templates, ``(Q, C, h, w)`` (or ``(Q, D)``), any
float dtype, unnormalised. Scores follow ``matcher.search.similarity`` exactly (Eq. 4 / Eq. 6);
``scores`` and ``topk`` take the choice as one ``matcher.search.scoring.Scoring`` (delta and the
ablation switches ``use_mask``, ``use_occlusion``; default the paper's Sim*, ``SIM_STAR``);
template ids are row numbers of the index.

Backends: ``"numba"`` (CPU: one fused pass over a cell store, ``store="bf16"`` (default),
``"int8"`` (about 60 % of bf16's bytes) or ``"fp32"`` (exact); ``matcher/search/kernels.py``
states the quantisation rules and the layout) and
``"torch"`` (any device, float16 on CUDA / float32 on CPU; ``matcher.search.similarity``, blocked
over templates). ``"auto"`` picks numba on CPU when installed. The numba store keeps the
chunks of 8 cells that cover each template's mask; ``unmasked=True`` also keeps every cell,
which the "without M" ablation needs.
Memory is bounded by the store plus ``Q x block`` scores: queries are processed in batches of
``batch`` (default 64). ``topk(..., plan=...)`` searches coarse-to-fine
(``matcher.search.coarse_fine``) instead of scoring every row.

Exact re-rank (``set_rerank(reader, n)``, used with the int8 store): the exhaustive top-``n``
(at least k) of the store are scored again in float32 from features that ``reader`` returns for
those rows only (e.g. the bank's float16 ``/features`` on disk), so the store's quantisation
cannot swap near-tied templates and the memory stays the store's. Measured on 200
LINEMOD-protocol scenes over 21,672 templates: int8 top-1 = fp32 98.5 % alone, 100 % with the
best 2 re-ranked. Coarse-to-fine searches re-rank their best ``n`` the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from matcher.search import kernels
from matcher.search.coarse_fine import CoarseToFine
from matcher.search.scoring import SIM_STAR, Scoring
from matcher.search.similarity import similarity


@dataclass
class Hits:
    """Top-k of each query: ``rows`` (Q, k) int64 index rows, ``scores`` (Q, k) float32."""

    rows: np.ndarray
    scores: np.ndarray


def _np(x) -> np.ndarray:
    """numpy view of features; float16 stays float16 (converted block by block later)."""
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    x = np.asarray(x)
    return x if x.dtype in (np.float16, np.float32) else x.astype(np.float32)


def _unit_cells(maps: np.ndarray) -> np.ndarray:
    """(N, C, h, w) -> (N, C, h*w) float32, unit norm along C (zero cells stay zero)."""
    x = np.ascontiguousarray(maps, np.float32).reshape(len(maps), maps.shape[1], -1)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-8)


def _exact_scores(q: np.ndarray, t: np.ndarray, m: np.ndarray, scoring: Scoring) -> np.ndarray:
    """float32 Sim* / Sim of one query's unit cells ``q (C, HW)`` against a few templates'
    ``t (R, C, HW)``, masks ``m (R, HW)``: ``matcher.search.similarity``'s rule restated in
    numpy for the re-rank's 2-4 candidates (tests/test_search_store.py holds it to the fp32
    search). Measured per single query at 21,672 templates: torch's ``similarity`` added 6 ms
    (per-call overhead, its thread pool beside the kernel's), an fp32 cell store of the
    candidates searched by the same kernel 2-3 ms (building the store), this 0.5 ms."""
    m = m if scoring.use_mask else np.ones_like(m)
    cos = np.einsum("ci,rci->ri", q, t)
    if scoring.use_occlusion:
        cos = np.where(cos > scoring.delta, cos, np.float32(0.0))
    count = m.sum(1)
    return np.where(count > 0, (cos * m).sum(1) / np.maximum(count, 1), 0.0).astype(np.float32)


def _select(s: np.ndarray, rows: np.ndarray, k: int) -> Hits:
    """Top-k of scores ``s (Q, R)`` over ``rows (R,)``, highest first (ties: lower position)."""
    k = min(int(k), s.shape[1])
    part = np.argpartition(-s, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(s, part, 1), axis=1, kind="stable")
    best = np.take_along_axis(part, order, 1)
    return Hits(rows[best], np.take_along_axis(s, best, 1))


class SearchIndex:
    def __init__(self, maps, masks=None, obj_ids=None, *, backend: str = "auto",
                 device: str | torch.device = "cpu", batch: int = 64, unmasked: bool = False,
                 dtype: torch.dtype | None = None, store: str = "bf16"):
        maps = _np(maps)
        if store not in kernels.KINDS:
            raise ValueError(f"store must be one of {kernels.KINDS}, not {store!r}")
        self.store = store  # numba backend's cell store: "bf16" (default) or "int8"
        self._dtype = dtype  # torch backend: None = float16 on CUDA, float32 on CPU
        self.is_global = maps.ndim == 2
        if maps.ndim not in (2, 4):
            raise ValueError(f"template features must be (N, C, h, w) or (N, D), got "
                             f"{maps.shape}")
        n = len(maps)
        if n == 0:
            raise ValueError("the template bank is empty: nothing to search")
        self.obj_ids = (np.zeros(n, np.int64) if obj_ids is None
                        else np.asarray(obj_ids, np.int64).reshape(-1))
        if len(self.obj_ids) != n:
            raise ValueError(f"{len(self.obj_ids)} object ids for {n} templates")
        self.device = torch.device(device)
        if backend == "auto":
            backend = "numba" if kernels.HAVE_NUMBA and self.device.type == "cpu" else "torch"
        if backend not in ("numba", "torch"):
            raise ValueError(f"backend must be 'auto', 'numba' or 'torch', not {backend!r}")
        if backend == "numba" and not kernels.HAVE_NUMBA:
            raise ValueError("backend 'numba' needs numba installed")
        self.backend = "torch" if self.is_global else backend
        if self.backend == "torch" and store != "bf16" and not self.is_global:
            raise ValueError(f"store={store!r} is a cell store of the numba backend; the torch "
                             f"backend keeps {dtype or 'float16 on CUDA, float32 on CPU'}")
        self.batch = int(batch)
        self.unmasked = bool(unmasked)
        self._rerank = None  # (reader, n): see set_rerank
        if self.is_global:
            d = torch.from_numpy(maps.astype(np.float32))
            self._desc = torch.nn.functional.normalize(d, dim=1).to(self.device)
            self.grid, self.channels = (1, 1), maps.shape[1]
            return
        if masks is None:
            raise ValueError("local features need template masks (N, h, w)")
        masks = (np.asarray(masks) > 0).astype(np.uint8)
        if masks.shape != (n, *maps.shape[2:]):
            raise ValueError(f"masks {masks.shape} do not match features {maps.shape}")
        self.channels, self.grid = maps.shape[1], tuple(maps.shape[2:])
        self._build_local(maps, masks)

    def _build_local(self, maps: np.ndarray, masks: np.ndarray) -> None:
        n = len(maps)
        flat = masks.reshape(n, -1)
        if self.backend == "numba":
            # normalised block by block inside build: no float32 copy of the whole bank
            raw = maps.reshape(n, self.channels, -1)
            build = kernels.CellStore.build
            self._store = build(raw, flat, masked=True, normalize=_unit_cells, kind=self.store)
            # every cell, for the "without M" ablation only (twice the memory otherwise unused)
            self._full = (build(raw, flat, masked=False, normalize=_unit_cells, kind=self.store)
                          if self.unmasked else None)
        else:
            cells = _unit_cells(maps)
            dtype = self._dtype or (torch.float16 if self.device.type == "cuda"
                                    else torch.float32)
            self._cells = torch.from_numpy(cells.reshape(n, self.channels, *self.grid)).to(
                self.device, dtype)
            self._tmask = torch.from_numpy(masks).to(self.device, dtype)

    def __len__(self) -> int:
        return len(self.obj_ids)

    @property
    def nbytes(self) -> int:
        """Bytes held by the template store (what a search reads)."""
        if self.is_global:
            return self._desc.numel() * self._desc.element_size()
        if self.backend == "numba":
            return self._store.nbytes + (self._full.nbytes if self._full is not None else 0)
        return (self._cells.numel() * self._cells.element_size()
                + self._tmask.numel() * self._tmask.element_size())

    def rows_of(self, obj_ids) -> np.ndarray:
        rows = np.flatnonzero(np.isin(self.obj_ids, list(obj_ids)))
        if not len(rows):
            raise ValueError(f"no template of objects {sorted(obj_ids)} in the index (it holds "
                             f"{sorted(set(self.obj_ids.tolist()))})")
        return rows

    # ----------------------------------------------------------------- scoring
    def _check_queries(self, q: np.ndarray) -> np.ndarray:
        want = (self.channels,) if self.is_global else (self.channels, *self.grid)
        if q.ndim != len(want) + 1 or tuple(q.shape[1:]) != want:
            raise ValueError(f"query features {tuple(q.shape)} do not match the index "
                             f"(Q, {', '.join(map(str, want))})")
        return q

    def scores(self, queries, rows=None, *, scoring: Scoring = SIM_STAR) -> np.ndarray:
        """``(Q, R)`` float32 scores of every query against templates ``rows`` (default all)."""
        q = self._check_queries(_np(queries))
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, np.int64)
        out = np.empty((len(q), len(rows)), np.float32)
        for s in range(0, len(q), self.batch):
            out[s:s + self.batch] = self._score_block(q[s:s + self.batch], rows, scoring)
        return out

    def _score_block(self, q, rows, scoring: Scoring) -> np.ndarray:
        if self.is_global:
            qd = torch.nn.functional.normalize(
                torch.from_numpy(q.astype(np.float32)).to(self.device), dim=1)
            return (qd @ self._desc[torch.from_numpy(rows).to(self.device)].T).cpu().numpy()
        if self.backend == "torch":
            r = torch.from_numpy(rows).to(self.device)
            qt = torch.from_numpy(q).to(self.device, self._cells.dtype)
            s = similarity(qt, self._cells[r], self._tmask[r], use_mask=scoring.use_mask,
                           use_occlusion=scoring.use_occlusion, delta=scoring.delta)
            return s.float().cpu().numpy()
        # the fused kernel knows Sim* only: Sim is Sim* with a threshold below any cosine
        d = scoring.delta if scoring.use_occlusion else kernels.SIM_NO_THRESHOLD
        store = self._store
        if not scoring.use_mask:
            if self._full is None:
                raise ValueError("use_mask=False needs the unmasked cells: build the index "
                                 "with unmasked=True")
            store = self._full
        return kernels.sim_star_cpu(store, rows, _unit_cells(q), d)

    def set_rerank(self, reader, n: int = 2) -> None:
        """Re-score the best ``n`` templates of every exhaustive search exactly: ``reader(rows)``
        (sorted unique int64 rows) returns their ``(maps (R, C, h, w), masks (R, h, w))``."""
        if self.is_global:
            raise ValueError("re-ranking applies to local features")
        if int(n) < 1:
            raise ValueError(f"re-rank n must be >= 1, got {n}")
        self._rerank = (reader, int(n))

    def _reranked(self, queries, hits: Hits, k: int, scoring: Scoring) -> Hits:
        reader, _ = self._rerank
        uniq = np.unique(hits.rows)
        maps, masks = reader(uniq)
        t = _unit_cells(np.asarray(maps))
        m = (np.asarray(masks) > 0).reshape(len(uniq), -1).astype(np.float32)
        q = _unit_cells(_np(queries))
        pos = np.searchsorted(uniq, hits.rows)  # (Q, n): each query's own candidates only
        s = np.stack([_exact_scores(q[j], t[p], m[p], scoring) for j, p in enumerate(pos)])
        order = np.argsort(-s, axis=1, kind="stable")[:, :k]
        return Hits(np.take_along_axis(hits.rows, order, 1), np.take_along_axis(s, order, 1))

    def topk(self, queries, k: int = 1, rows=None, *, plan: CoarseToFine | None = None,
             scoring: Scoring = SIM_STAR) -> Hits:
        """Best ``k`` templates per query (highest score first) among ``rows`` (default all),
        scored by ``scoring``.

        ``plan``: search coarse-to-fine (``matcher.search.coarse_fine``) instead of scoring
        every row: the best ``k`` of the coarse rows and of the refined neighbourhoods."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, np.int64)
        n = k if self._rerank is None else max(k, self._rerank[1])
        if plan is not None:
            hits = self._topk_coarse_fine(queries, n, rows, plan, scoring)
        else:
            hits = _select(self.scores(queries, rows, scoring=scoring), rows, n)
        if self._rerank is None:
            return hits
        return self._reranked(queries, hits, min(k, hits.rows.shape[1]), scoring)

    def _topk_coarse_fine(self, queries, k: int, rows: np.ndarray, plan: CoarseToFine,
                          scoring: Scoring) -> Hits:
        if len(rows) != len(self) or (rows != np.arange(len(self))).any():
            plan = plan.restricted(rows, len(self))
        if not len(plan.coarse):
            raise ValueError("the coarse-to-fine plan has no coarse row among the searched rows")
        q = self._check_queries(_np(queries))
        coarse = self.scores(q, plan.coarse, scoring=scoring)
        keep = min(plan.keep, len(plan.coarse))
        best = np.argpartition(-coarse, keep - 1, axis=1)[:, :keep]
        is_coarse = np.zeros(len(self), bool)
        is_coarse[plan.coarse] = True
        out_rows, out_scores = [], []
        for j in range(len(q)):  # each query refines its own neighbourhoods
            fine = plan.refine_rows(best[j])
            fine = fine[~is_coarse[fine]]  # scored already
            cand = np.concatenate([plan.coarse, fine])
            s = np.concatenate([coarse[j], self.scores(q[j:j + 1], fine, scoring=scoring)[0]])
            hits = _select(s[None], cand, k)
            out_rows.append(hits.rows[0])
            out_scores.append(hits.scores[0])
        return Hits(np.stack(out_rows), np.stack(out_scores))

    def cell_similarity(self, query, row: int) -> np.ndarray:
        """Per-cell cosine ``(h, w)`` of one query ``(C, h, w)`` against template ``row``, NaN
        outside the template mask (the heat map of the paper's figures)."""
        if self.is_global:
            raise ValueError("global descriptors have no cells")
        q = _unit_cells(_np(query)[None])[0]
        hw = q.shape[1]
        if self.backend == "numba":
            t = self._store.cells(row, self.channels, hw)
            mask = self._store.mask_of(row, hw)
        else:
            t = self._cells[row].float().cpu().numpy().reshape(self.channels, -1)
            mask = self._tmask[row].cpu().numpy().reshape(-1)
        s = (q * t).sum(0)
        s[mask == 0] = np.nan
        return s.reshape(self.grid)
