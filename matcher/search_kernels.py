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

Each template is scanned only over its mask's cell range ``[lo, hi)`` (first to last mask cell in
row-major order) when the mask is used: cells outside the mask contribute nothing to Sim / Sim*.
"""

from __future__ import annotations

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
    def _sim_star(bits, mask, lo, hi, inv_count, rows, q, delta, out):  # pragma: no cover
        # bits (N, C, HW) uint16 bf16 cells; mask (N, HW) uint8; lo/hi (N,) cell range;
        # inv_count (N,) 1 / |M|; rows (R,) templates to score; q (Q, C, HW) float32 unit cells;
        # out (Q, R) float32.
        c_dim = bits.shape[1]
        n_q = q.shape[0]
        for k in prange(rows.shape[0]):
            n = rows[k]
            a = lo[n]
            length = hi[n] - a
            if length <= 0:
                for j in range(n_q):
                    out[j, k] = 0.0
                continue
            t = np.empty((c_dim, length), np.uint32)
            for c in range(c_dim):
                for i in range(length):
                    t[c, i] = np.uint32(bits[n, c, a + i]) << 16
            tf = t.view(np.float32)
            m = mask[n, a:a + length]
            s = np.empty(length, np.float32)
            for j in range(n_q):
                qj = q[j]
                for i in range(length):
                    s[i] = tf[0, i] * qj[0, a + i]
                for c in range(1, c_dim):
                    for i in range(length):
                        s[i] += tf[c, i] * qj[c, a + i]
                acc = np.float32(0.0)
                for i in range(length):
                    v = s[i]
                    if v > delta and m[i] != 0:
                        acc += v
                out[j, k] = acc * inv_count[n]


def sim_star_cpu(bits: np.ndarray, mask: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 inv_count: np.ndarray, rows: np.ndarray, queries: np.ndarray,
                 delta: float) -> np.ndarray:
    """Scores ``(Q, len(rows))`` float32 for unit query cells ``queries (Q, C, HW)`` float32."""
    if not HAVE_NUMBA:
        raise RuntimeError("the CPU search kernel needs numba (pip install numba); "
                           "use backend='torch'")
    out = np.empty((len(queries), len(rows)), np.float32)
    _sim_star(bits, mask, lo, hi, inv_count, np.ascontiguousarray(rows, np.int64),
              np.ascontiguousarray(queries, np.float32), np.float32(delta), out)
    return out
