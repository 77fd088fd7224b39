"""Sim* over a whole template bank in one pass (CPU kernels, numba), and the cell stores.

Why a kernel: Sim* (Eq. 6) thresholds every per-cell cosine before summing, so it is not one
matrix product. Composed from torch ops, each (query, template, cell) score is written to memory
and read back for the threshold and the sum. The kernels below visit each template once, decode
its cells in registers, accumulate the C-wide dot products of 16 cells at a time (vectorised over
cells, channels unrolled by 4: the partial sums of a template stay in L1), threshold and sum, and
write one number per (query, template). Threads run over blocks of templates.

Layout: each template is stored over its mask's cell span only (first to last mask cell in
row-major order; cells outside the mask contribute nothing), channel-major: the value of channel
c of the span's cell i is ``vals[off[n] + c * span[n] + i]``. Two stores (``CellStore.kind``):

* ``"bf16"``: unit cells as bfloat16 bit patterns (``uint16``, round to nearest even); cells
  outside the mask are stored as zeros (they then add exactly 0 to any sum). 2 B per value plus
  one mask byte per cell (kept for ``mask_of`` only). Per-cell cosine error <= ~4e-3.
* ``"int8"``: per-cell scale. Cell x (unit norm) is stored as ``v = round(127 * x / max|x|)``
  (int8 in [-127, 127]) and ``scale = 1 / ||v||`` (float32, one per cell), so the decoded cell
  ``scale * v`` has unit norm again (the quantisation moves its direction only); ``scale`` is 0
  outside the mask (that is the mask: ``mask_of`` is ``scale != 0``) and 1 for an all-zero mask
  cell. 1 B per value + 4 B per cell: 20 B per cell against bf16's 33 (16 channels).
* ``"fp32"``: unit cells as float32 (as bf16 otherwise): exact, 65 B per cell; the reference
  of the benchmarks at sizes where the torch search is too slow.

The "without M" ablation needs every cell: a second, full store built on first use
(``CellStore.build(masked=False)``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

try:
    from llvmlite import ir
    from numba import njit, prange, types
    from numba.extending import intrinsic
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - the torch path is used instead
    HAVE_NUMBA = False

SIM_NO_THRESHOLD = -2.0  # below any cosine: Sim (Eq. 4) as Sim* with this delta (no -inf: fastmath)
KINDS = ("bf16", "int8", "fp32")
BLOCK = 32  # templates per thread task: one scratch allocation per block, fair load balance


def to_bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 array -> bfloat16 bit patterns (uint16), round to nearest even (torch's rule)."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x, np.float32)).to(torch.bfloat16)
    return t.view(torch.int16).numpy().view(np.uint16)


def from_bf16_bits(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


def quantize_int8(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit cells ``(N, C, HW)`` -> int8 values (same shape) and float32 scales ``(N, HW)``
    (the module docstring's rule; zero cells get scale 1 and values 0)."""
    peak = np.abs(cells).max(1, keepdims=True)
    v = np.rint(cells * (127.0 / np.where(peak > 0, peak, 1.0))).astype(np.int8)
    norm = np.sqrt((v.astype(np.float32) ** 2).sum(1))
    return v, np.where(norm > 0, 1.0 / np.maximum(norm, 1e-30), 1.0).astype(np.float32)


if HAVE_NUMBA:
    @intrinsic
    def _bf16(typingctx, bits):
        """bfloat16 bits (uint16) -> float32: widen, shift by 16, reinterpret (numba has no
        bit cast of scalars; LLVM vectorises these three instructions)."""
        if bits != types.uint16:
            return None

        def codegen(context, builder, signature, args):
            i32 = ir.IntType(32)
            wide = builder.shl(builder.zext(args[0], i32), ir.Constant(i32, 16))
            return builder.bitcast(wide, ir.FloatType())
        return types.float32(types.uint16), codegen

    @njit(inline="always")
    def _int8(v):
        return np.float32(v)

    _DECODE = {"bf16": _bf16, "int8": _int8, "fp32": _int8}  # float32(float32) is a no-op

    @functools.cache
    def _kernel(kind: str, channels: int):
        """The kernel of one store kind and channel count: C is a compile-time constant, so
        that LLVM unrolls the channel loop and vectorises over cells (the dot products stay in
        registers; with a run-time C it vectorises over channels and is 3x slower, measured)."""
        decode, scaled, c_dim = _DECODE[kind], kind == "int8", channels

        @njit(parallel=True, fastmath=True, cache=True)
        def kernel(vals, off, scale, soff, lo, span, inv_count, rows, q, delta, out):
            # q (Q, C, HW) float32 unit cells; out (Q, R) float32. Unsigned indices on
            # purpose: a signed one gets numba's negative-index wraparound, which keeps LLVM
            # from vectorising (5x slower, measured).
            n_rows, n_q = rows.shape[0], q.shape[0]
            for blk in prange((n_rows + BLOCK - 1) // BLOCK):  # pragma: no cover - compiled
                # queries outside, templates inside: a query's cells (50 KB) stay in L1 over
                # the block's templates (in L2); the other order streams all queries from L3
                # for every template
                for j in range(n_q):
                    qj = q[j]
                    for k in range(blk * BLOCK, min(n_rows, (blk + 1) * BLOCK)):
                        n = rows[k]
                        length, a = np.uint64(span[n]), np.uint64(lo[n])
                        o, so = np.uint64(off[n]), np.uint64(soff[n])
                        acc = np.float32(0.0)
                        for i in range(length):
                            d = np.float32(0.0)
                            for c in range(c_dim):
                                d += decode(vals[o + np.uint64(c) * length + i]) * qj[
                                    np.uint64(c), a + i]
                            v = d * scale[so + i] if scaled else d
                            acc += v if v > delta else np.float32(0.0)
                        out[j, k] = acc * inv_count[n]
        return kernel


def _span(flat: np.ndarray, masked: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First stored cell, cell count and 1/|M| of every template."""
    n, hw = flat.shape
    if not masked:  # every cell counts (the "without M" ablation)
        return np.zeros(n, np.int64), np.full(n, hw, np.int64), np.full(n, 1.0 / hw, np.float32)
    any_cell = flat.any(1)
    lo = np.where(any_cell, flat.argmax(1), 0).astype(np.int64)
    hi = np.where(any_cell, hw - flat[:, ::-1].argmax(1), 0).astype(np.int64)
    count = flat.sum(1)
    inv = np.where(count > 0, 1.0 / np.maximum(count, 1), 0.0).astype(np.float32)
    return lo, hi - lo, inv


@dataclass
class CellStore:
    """Unit cells of N templates, each kept over one contiguous cell span (module docstring).

    ``lo[n]``, ``span[n]``: the template's first stored cell (row-major index into the h x w
    grid) and the number of cells stored; with ``masked=True`` the span runs from the first to
    the last mask cell, else all cells.
    """

    kind: str  # "bf16", "int8" or "fp32"
    vals: np.ndarray  # (sum_n C * span[n],) uint16 bf16 bits, int8 or float32
    off: np.ndarray  # (N,) int64 offsets into vals
    mask: np.ndarray  # (sum_n span[n],) uint8 mask over the span; int8: (0,) (see scale)
    scale: np.ndarray  # int8: (sum_n span[n],) float32 per-cell scale, 0 off the mask; else (1,)
    moff: np.ndarray  # (N,) int64 offsets into mask / scale
    lo: np.ndarray  # (N,) int64
    span: np.ndarray  # (N,) int64
    inv_count: np.ndarray  # (N,) float32, 1 / |M| (0 for an empty mask)

    @classmethod
    def build(cls, cells: np.ndarray, mask: np.ndarray, masked: bool = True,
              normalize=None, kind: str = "bf16") -> CellStore:
        """``cells (N, C, HW)`` float cells (unit norm along C, or made so block by block by
        ``normalize``), ``mask (N, HW)`` uint8."""
        if kind not in KINDS:
            raise ValueError(f"cell store must be one of {KINDS}, not {kind!r}")
        n, c, _ = cells.shape
        store_mask = mask if masked else np.ones_like(mask)
        lo, span, inv = _span(store_mask.astype(bool), masked)
        moff = np.concatenate([[0], np.cumsum(span)[:-1]]).astype(np.int64)
        total = int(span.sum())
        vals = np.empty(total * c, {"bf16": np.uint16, "int8": np.int8, "fp32": np.float32}[kind])
        mflat = np.empty(total if kind != "int8" else 0, np.uint8)
        scale = np.zeros(total if kind == "int8" else 1, np.float32)
        block = 4096  # convert in blocks: bounded float32 temporaries
        for s in range(0, n, block):
            part = cells[s:s + block]
            part = normalize(part) if normalize is not None else part
            m = store_mask[s:s + block].astype(bool)
            if kind != "int8":  # zeros off the mask add 0
                v, sc = np.asarray(part * m[:, None], np.float32), None
                v = to_bf16_bits(v) if kind == "bf16" else v
            else:
                v, sc = quantize_int8(np.asarray(part, np.float32))
                sc = sc * m
            for k in range(len(v)):
                i = s + k
                a, length, o = lo[i], span[i], moff[i]
                vals[o * c:(o + length) * c] = v[k, :, a:a + length].ravel()
                if kind != "int8":
                    mflat[o:o + length] = m[k, a:a + length]
                else:
                    scale[o:o + length] = sc[k, a:a + length]
        return cls(kind, vals, moff * c, mflat, scale, moff, lo, span, inv)

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.vals, self.off, self.mask, self.scale, self.moff,
                                      self.lo, self.span, self.inv_count))

    def mask_of(self, n: int, hw: int) -> np.ndarray:
        """Template n's mask ``(HW,)`` uint8 (zeros outside its span)."""
        out = np.zeros(hw, np.uint8)
        a, length, o = self.lo[n], self.span[n], self.moff[n]
        src = self.mask[o:o + length] if self.kind != "int8" else self.scale[o:o + length] != 0
        out[a:a + length] = src
        return out

    def cells(self, n: int, channels: int, hw: int) -> np.ndarray:
        """Template n's decoded cells as float32 ``(C, HW)`` (zeros outside its span)."""
        out = np.zeros((channels, hw), np.float32)
        a, length, o = self.lo[n], self.span[n], self.off[n]
        raw = self.vals[o:o + channels * length].reshape(channels, length)
        if self.kind != "int8":
            out[:, a:a + length] = from_bf16_bits(raw) if self.kind == "bf16" else raw
        else:
            m = self.moff[n]
            out[:, a:a + length] = raw * self.scale[m:m + length]
        return out


def sim_star_cpu(store: CellStore, rows: np.ndarray, queries: np.ndarray,
                 delta: float) -> np.ndarray:
    """Scores ``(Q, len(rows))`` float32 for unit query cells ``queries (Q, C, HW)`` float32."""
    if not HAVE_NUMBA:
        raise RuntimeError("the CPU search kernel needs numba (pip install numba); "
                           "use backend='torch'")
    out = np.empty((len(queries), len(rows)), np.float32)
    kernel = _kernel(store.kind, int(queries.shape[1]))
    kernel(store.vals, store.off, store.scale, store.moff, store.lo, store.span, store.inv_count,
           np.ascontiguousarray(rows, np.int64), np.ascontiguousarray(queries, np.float32),
           np.float32(delta), out)
    return out
