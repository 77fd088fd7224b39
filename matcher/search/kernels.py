"""Sim* over a whole template bank in one pass (CPU kernel, numba), and the bf16 cell store.

Why a kernel: Sim* (Eq. 6) thresholds every per-cell cosine before summing, so it is not one
matrix product. Composed from torch ops, each (query, template, cell) score is written to memory
and read back for the threshold and the sum; for 21,672 templates of 28 x 28 cells that is 17 M
scores per query, and the search runs 80-170 ms per query on 2 cores. The kernel below visits
each template once (its cells stay in L1), computes the 16-wide dot products for every query of
the batch, thresholds and sums in registers, and writes one number per (query, template).

Storage: template cells are unit-normalised and kept as bfloat16 bit patterns (``uint16``):
half the bytes of float32 (21,672 x 28 x 28 x 16 x 2 B = 544 MB, the paper's figure), and the
conversion to float32 is a 16-bit shift. bf16 keeps 8 mantissa bits: per-cell cosines move by
at most ~4e-3, which changes the ranking only between templates whose scores tie to that level
(``benchmarks/search.py`` measures top-1 agreement with the float32 reference).

Each template is stored and scanned only over its mask's cell span (first to last mask cell in
row-major order): cells outside the mask contribute nothing to Sim / Sim*, and a compact object
spans about 3/4 of the grid rows, so this saves memory and time alike. The "without M" ablation
needs every cell: it builds a second, full store on first use (``CellStore.build(masked=False)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

try:
    from numba import njit, prange
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - the torch path is used instead
    HAVE_NUMBA = False

SIM_NO_THRESHOLD = -2.0  # below any cosine: Sim (Eq. 4) as Sim* with this delta (no -inf: fastmath)


def to_bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 array -> bfloat16 bit patterns (uint16), round to nearest even (torch's rule)."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(torch.bfloat16)
    return t.view(torch.int16).numpy().view(np.uint16)


def from_bf16_bits(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


if HAVE_NUMBA:
    @njit(parallel=True, fastmath=True, cache=True)
    def _sim_star(bits, off, mask, moff, lo, span, inv_count, rows, q, delta, out):
        # Template n's cells [lo[n], lo[n] + span[n]) are stored channel-major at
        # bits[off[n]:off[n] + C * span[n]] (bf16 bit patterns), its mask at
        # mask[moff[n]:moff[n] + span[n]]; q (Q, C, HW) float32 unit cells; out (Q, R) float32.
        # Offsets are unsigned on purpose: a signed index (possibly negative, so wrapped around)
        # keeps LLVM from vectorising the loops (5x slower, measured).
        c_dim = q.shape[1]
        n_q = q.shape[0]
        for k in prange(rows.shape[0]):  # pragma: no cover - compiled
            n = rows[k]
            length = span[n]
            a, o = np.uint64(lo[n]), np.uint64(off[n])
            if length <= 0:
                for j in range(n_q):
                    out[j, k] = 0.0
                continue
            t = np.empty((c_dim, length), np.uint32)
            for c in range(c_dim):
                base = o + np.uint64(c * length)
                for i in range(length):
                    t[c, i] = np.uint32(bits[base + np.uint64(i)]) << 16
            tf = t.view(np.float32)
            m = mask[moff[n]:moff[n] + length]
            s = np.empty(length, np.float32)
            for j in range(n_q):
                for i in range(length):
                    s[i] = tf[0, i] * q[j, 0, a + np.uint64(i)]
                for c in range(1, c_dim):
                    for i in range(length):
                        s[i] += tf[c, i] * q[j, c, a + np.uint64(i)]
                acc = np.float32(0.0)
                for i in range(length):
                    v = s[i]
                    if v > delta and m[i] != 0:
                        acc += v
                out[j, k] = acc * inv_count[n]


@dataclass
class CellStore:
    """Unit cells of N templates, each kept over one contiguous cell span, as bf16 bits.

    ``lo[n]``, ``span[n]``: the template's first stored cell (row-major index into the h x w
    grid) and the number of cells stored; with ``masked=True`` the span runs from the first to
    the last mask cell (cells outside it cannot contribute to Sim / Sim*), else all cells.
    """

    bits: np.ndarray  # (sum_n C * span[n],) uint16
    off: np.ndarray  # (N,) int64 offsets into bits
    mask: np.ndarray  # (sum_n span[n],) uint8 template mask over the span
    moff: np.ndarray  # (N,) int64 offsets into mask
    lo: np.ndarray  # (N,) int64
    span: np.ndarray  # (N,) int64
    inv_count: np.ndarray  # (N,) float32, 1 / |M| (0 for an empty mask)

    @classmethod
    def build(cls, cells: np.ndarray, mask: np.ndarray, masked: bool = True,
              normalize=None) -> CellStore:
        """``cells (N, C, HW)`` float cells (unit norm along C, or made so block by block by
        ``normalize``), ``mask (N, HW)`` uint8."""
        n, c, hw = cells.shape
        flat = mask.astype(bool)
        if masked:
            any_cell = flat.any(1)
            lo = np.where(any_cell, flat.argmax(1), 0).astype(np.int64)
            hi = np.where(any_cell, hw - flat[:, ::-1].argmax(1), 0).astype(np.int64)
            count = flat.sum(1)
            inv = np.where(count > 0, 1.0 / np.maximum(count, 1), 0.0)
            store_mask = mask
        else:  # every cell counts (the "without M" ablation)
            lo, hi = np.zeros(n, np.int64), np.full(n, hw, np.int64)
            inv = np.full(n, 1.0 / hw)
            store_mask = np.ones_like(mask)
        span = hi - lo
        moff = np.concatenate([[0], np.cumsum(span)[:-1]]).astype(np.int64)
        off = moff * c
        bits = np.empty(int(span.sum()) * c, np.uint16)
        mflat = np.empty(int(span.sum()), np.uint8)
        block = 4096  # convert in blocks: bounded float32 temporaries
        for s in range(0, n, block):
            part = cells[s:s + block]
            b16 = to_bf16_bits(normalize(part) if normalize is not None else part)
            for k in range(len(b16)):
                i = s + k
                a, length = lo[i], span[i]
                bits[off[i]:off[i] + c * length] = b16[k, :, a:a + length].ravel()
                mflat[moff[i]:moff[i] + length] = store_mask[i, a:a + length]
        return cls(bits, off, mflat, moff, lo, span, inv.astype(np.float32))

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.bits, self.off, self.mask, self.moff, self.lo,
                                      self.span, self.inv_count))

    def mask_of(self, n: int, hw: int) -> np.ndarray:
        """Template n's mask ``(HW,)`` uint8 (zeros outside its span)."""
        out = np.zeros(hw, np.uint8)
        a, length = self.lo[n], self.span[n]
        out[a:a + length] = self.mask[self.moff[n]:self.moff[n] + length]
        return out

    def cells(self, n: int, channels: int, hw: int) -> np.ndarray:
        """Template n's stored cells as float32 ``(C, HW)`` (zeros outside its span)."""
        out = np.zeros((channels, hw), np.float32)
        a, length, o = self.lo[n], self.span[n], self.off[n]
        out[:, a:a + length] = from_bf16_bits(self.bits[o:o + channels * length]).reshape(
            channels, length)
        return out


def sim_star_cpu(store: CellStore, rows: np.ndarray, queries: np.ndarray,
                 delta: float) -> np.ndarray:
    """Scores ``(Q, len(rows))`` float32 for unit query cells ``queries (Q, C, HW)`` float32."""
    if not HAVE_NUMBA:
        raise RuntimeError("the CPU search kernel needs numba (pip install numba); "
                           "use backend='torch'")
    out = np.empty((len(queries), len(rows)), np.float32)
    _sim_star(store.bits, store.off, store.mask, store.moff, store.lo, store.span,
              store.inv_count, np.ascontiguousarray(rows, np.int64),
              np.ascontiguousarray(queries, np.float32), np.float32(delta), out)
    return out
