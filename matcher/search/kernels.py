"""Sim* over a whole template bank in one pass (CPU kernels, numba), and the cell stores.

Why a kernel: Sim* (Eq. 6) thresholds every per-cell cosine before summing, so it is not one
matrix product. Composed from torch ops, each (query, template, cell) score is written to memory
and read back for the threshold and the sum. The kernels below visit each template once, decode
its cells in registers, accumulate the C-wide dot products of one chunk of ``CHUNK`` cells at a
time (vectorised over the chunk's cells, channels unrolled: C is a compile-time constant),
threshold and sum, and write one number per (query, template). Threads run over blocks of
templates; each template's bytes are prefetched ``PREFETCH_BYTES`` ahead of the arithmetic
(a single query over 21,672 synthetic templates took 18.1 ms without, 14.2-14.7 ms with it, in
the first version of this layout).

Layout (chunks): each template keeps only the chunks of ``CHUNK`` consecutive cells (row-major
index into the h x w grid) that cover its mask, chosen greedily (a chunk starts at the first mask
cell not yet covered; chunks never overlap). Chunk t of the store starts at cell ``start[t]``;
template n owns chunks ``coff[n]`` to ``coff[n + 1]``; channel c of the chunk's cell i is
``vals[(t * C + c) * CHUNK + i]``, so a template is one contiguous stream. Cells of a chunk
outside the mask (and beyond the grid) are stored as zeros: they add exactly 0 to any sum.
Measured on 28 x 28 grids: 349 stored cells per template against 263 mask cells on the LINEMOD
templates (the earlier first-to-last-mask-cell span stored 606), 397 against 549 on the
benchmark's synthetic banks. Queries are read at ``start[t] + i`` from a copy padded with
``CHUNK`` zero cells. Three stores (``CellStore.kind``):

* ``"bf16"``: unit cells as bfloat16 bit patterns (``uint16``, round to nearest even), plus one
  mask byte per chunk (bit i: cell i; kept for ``mask_of`` only). Per-cell cosine error <=
  ~4e-3. On CPUs with AVX512-BF16 (and C a multiple of 4) the store takes the "quads" layout of
  ``matcher.search.bf16_dot`` and is searched with hardware bfloat16 dot products (the query
  rounded to bfloat16 too); elsewhere (``CellStore.build(quads=False)``) the portable kernel
  below.
* ``"int8"``: per-cell scale. Cell x (unit norm) is stored as ``v = round(127 * x / max|x|)``
  (int8 in [-127, 127]) and ``scale = 1 / ||v||`` (float32, one per stored cell), so the decoded
  cell ``scale * v`` has unit norm again (the quantisation moves its direction only); ``scale``
  is 0 off the mask (that is the mask: ``mask_of`` is ``scale != 0``) and 1 for an all-zero mask
  cell. 1 B per value + 4 B per cell: 20 B per cell against bf16's 32 (16 channels).
* ``"fp32"``: unit cells as float32 (as bf16 otherwise): exact, 64 B per cell; the reference
  of the benchmarks at sizes where the torch search is too slow.

The "without M" ablation needs every cell: a second, full store built on first use
(``CellStore.build(masked=False)``: chunks over the whole grid).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

try:
    from llvmlite import ir
    from numba import njit, prange, types
    from numba.core import cgutils
    from numba.extending import intrinsic
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - the torch path is used instead
    HAVE_NUMBA = False

from matcher.search import bf16_dot  # noqa: E402

SIM_NO_THRESHOLD = -2.0  # below any cosine: Sim (Eq. 4) as Sim* with this delta (no -inf: fastmath)
KINDS = ("bf16", "int8", "fp32")
BLOCK = 32  # templates per thread task: one scratch allocation per block, fair load balance
CHUNK = 8  # cells per stored chunk: 8 float32 lanes (one AVX2 vector); 16 stores 13 % more;
# at most 8: a chunk's mask is one byte
assert bf16_dot.CELLS == CHUNK  # the hardware kernel's chunk (it cannot import this module)
PREFETCH_BYTES = 2048  # how far ahead of the arithmetic a template's bytes are fetched: 1 and
# 4 KB measured alike, 8 KB slower (single query, 21,672 synthetic templates, 2 cores)


def to_bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 array -> bfloat16 bit patterns (uint16), round to nearest even (torch's rule for
    finite values; tests/test_search_store.py). numpy: each bf16 search converts its query,
    and no torch op (nor torch's thread pool) runs beside the search kernel's threads."""
    bits = np.ascontiguousarray(x, np.float32).view(np.uint32)
    return ((bits + (np.uint32(0x7FFF) + ((bits >> 16) & 1))) >> 16).astype(np.uint16)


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

    @intrinsic
    def _prefetch(typingctx, arr, idx):
        """Fetch the cache line of ``arr[idx]`` into every cache level (LLVM's prefetch: no
        fault past the array's end, so the index need not be checked)."""
        if not isinstance(arr, types.Array) or not isinstance(idx, types.Integer):
            return None

        def codegen(context, builder, signature, args):
            data = context.make_array(signature.args[0])(context, builder, args[0]).data
            ptr = builder.gep(data, [args[1]])
            i32 = ir.IntType(32)
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), [ptr.type, i32, i32, i32]),
                "llvm.prefetch.p0")
            builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, keep in all levels, data
            return context.get_dummy_value()
        return types.void(arr, idx), codegen

    @njit(inline="always")
    def _int8(v):
        return np.float32(v)

    _DECODE = {"bf16": _bf16, "int8": _int8, "fp32": _int8}  # float32(float32) is a no-op
    _ITEM = {"bf16": 2, "int8": 1, "fp32": 4}  # bytes per stored value

    @functools.cache
    def _kernel(kind: str, channels: int):
        """The kernel of one store kind and channel count: C is a compile-time constant, so
        that LLVM unrolls the channel loop and vectorises over a chunk's cells (the dot
        products stay in registers; with a run-time C it vectorises over channels and is 3x
        slower, measured)."""
        decode, scaled, c_dim, w = _DECODE[kind], kind == "int8", channels, CHUNK
        item = _ITEM[kind]
        ahead = PREFETCH_BYTES // item  # in values
        lines = max(1, c_dim * w * item // 64)  # cache lines per chunk

        @njit(parallel=True, fastmath=True, cache=True)
        def kernel(vals, start, coff, scale, inv_count, rows, q, delta, out):
            # q (Q, C, HW + CHUNK) float32 unit cells, zero-padded; out (Q, R) float32.
            # Unsigned indices on purpose: a signed one gets numba's negative-index
            # wraparound, which keeps LLVM from vectorising (5x slower, measured).
            n_rows, n_q = rows.shape[0], q.shape[0]
            for blk in prange((n_rows + BLOCK - 1) // BLOCK):  # pragma: no cover - compiled
                # queries outside, templates inside: a query's cells (50 KB) stay in L1/L2
                # over the block's templates; the other order streams all queries from L3
                # for every template
                for j in range(n_q):
                    qj = q[j]
                    for k in range(blk * BLOCK, min(n_rows, (blk + 1) * BLOCK)):
                        n = rows[k]
                        acc = np.float32(0.0)
                        for t in range(np.uint64(coff[n]), np.uint64(coff[n + 1])):
                            a, base = np.uint64(start[t]), t * np.uint64(c_dim * w)
                            for line in range(lines):
                                _prefetch(vals, base + np.uint64(ahead + 64 // item * line))
                            for i in range(w):
                                d = np.float32(0.0)
                                for c in range(c_dim):
                                    d += decode(vals[base + np.uint64(c * w + i)]) * qj[
                                        np.uint64(c), a + np.uint64(i)]
                                v = d * scale[t * np.uint64(w) + np.uint64(i)] if scaled else d
                                acc += v if v > delta else np.float32(0.0)
                        out[j, k] = acc * inv_count[n]
        return kernel

    # numba's cache keys on this file: after changing bf16_dot's code generation, touch it
    # (bf16_dot: the 512-bit "quads" layout)
    @functools.cache
    def _quads_kernel(channels: int):
        """The bf16 kernel of the "quads" layout: hardware bfloat16 dot products
        (``matcher.search.bf16_dot``), a bfloat16 query ``(Q, C / 4 * S)``."""
        quads = channels // 4
        score = bf16_dot.template_score(quads, PREFETCH_BYTES // 2)

        @njit(parallel=True, fastmath=True, cache=True)
        def kernel(vals, start, coff, inv_count, rows, q, delta, out):
            n_rows, n_q = rows.shape[0], q.shape[0]
            stride = np.uint64(q.shape[1] // quads)
            for blk in prange((n_rows + BLOCK - 1) // BLOCK):  # pragma: no cover - compiled
                for j in range(n_q):
                    qj = q[j]
                    for k in range(blk * BLOCK, min(n_rows, (blk + 1) * BLOCK)):
                        n = rows[k]
                        out[j, k] = score(vals, start, np.uint64(coff[n]),
                                          np.uint64(coff[n + 1]), qj, stride,
                                          delta) * inv_count[n]
        return kernel

    @njit(cache=True)
    def _greedy_chunks(flat, w):  # pragma: no cover - compiled
        """First cells ``(T,)`` int32 of the chunks covering each row of ``flat (N, HW)`` bool
        (a chunk starts at the first cell not yet covered), and chunks per row ``(N,)``."""
        n, hw = flat.shape
        starts = np.empty(n * ((hw + w - 1) // w), np.int32)
        count = np.zeros(n, np.int64)
        t = 0
        for k in range(n):
            end = -1
            for x in range(hw):
                if flat[k, x] and x >= end:
                    starts[t] = x
                    t += 1
                    count[k] += 1
                    end = x + w
        return starts[:t], count


def _chunks(flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``start (T,)`` (uint16 for grids up to 65,528 cells, else int32) and ``coff (N + 1,)``
    int64 of the chunks covering ``flat``."""
    if HAVE_NUMBA:
        starts, count = _greedy_chunks(np.ascontiguousarray(flat, np.bool_), CHUNK)
    else:  # pragma: no cover - the store is only searched by the numba kernel
        raise RuntimeError("the cell store needs numba (pip install numba)")
    if flat.shape[1] + CHUNK <= np.iinfo(np.uint16).max:
        starts = starts.astype(np.uint16)
    return starts, np.concatenate([[0], np.cumsum(count)]).astype(np.int64)


_DTYPES = {"bf16": np.uint16, "int8": np.int8, "fp32": np.float32}


@dataclass
class CellStore:
    """Unit cells of N templates, kept as chunks of ``CHUNK`` cells (module docstring)."""

    kind: str  # "bf16", "int8" or "fp32"
    vals: np.ndarray  # (T * C * CHUNK,) uint16 bf16 bits, int8 or float32
    start: np.ndarray  # (T,) uint16 (or int32) first cell of each chunk (row-major index)
    coff: np.ndarray  # (N + 1,) int64: template n owns chunks coff[n] .. coff[n + 1] - 1
    mask: np.ndarray  # (T,) uint8, bit i: cell i of the chunk is a mask cell; int8: (0,)
    scale: np.ndarray  # int8: (T * CHUNK,) float32 per-cell scale, 0 off the mask; else (1,)
    inv_count: np.ndarray  # (N,) float32, 1 / |M| (0 for an empty mask)
    layout: str = "planar"  # "planar": vals[(t C + c) CHUNK + i]; bf16 "quads": bf16_dot's

    @classmethod
    def build(cls, cells: np.ndarray, mask: np.ndarray, masked: bool = True,
              normalize=None, kind: str = "bf16", quads: bool | None = None) -> CellStore:
        """``cells (N, C, HW)`` float cells (unit norm along C, or made so block by block by
        ``normalize``), ``mask (N, HW)`` uint8. ``quads``: bf16 in the layout of the hardware
        dot product (default: where the CPU has it and C is a multiple of 4)."""
        if kind not in KINDS:
            raise ValueError(f"cell store must be one of {KINDS}, not {kind!r}")
        n, c, hw = cells.shape
        auto = bf16_dot.HAVE_BF16_DOT and kind == "bf16" and c % 4 == 0
        quads = auto if quads is None else bool(quads)
        if quads and (kind != "bf16" or c % 4 or not bf16_dot.HAVE_BF16_DOT):
            raise ValueError(f"the quads layout needs the bf16 store, C a multiple of 4 and a "
                             f"CPU with AVX512-BF16, got {kind!r} with C = {c}")
        real = mask.astype(bool)
        start, coff = _chunks(real if masked else np.ones_like(real))
        count = real.sum(1) if masked else np.full(n, hw)
        inv = np.where(count > 0, 1.0 / np.maximum(count, 1), 0.0).astype(np.float32)
        total = len(start) * CHUNK
        vals = np.empty(total * c, _DTYPES[kind])
        mbits = np.zeros(len(start) if kind != "int8" else 0, np.uint8)
        weights = (1 << np.arange(CHUNK)).astype(np.uint8)  # cell i -> bit i
        scale = np.zeros(total if kind == "int8" else 1, np.float32)
        lanes = np.arange(CHUNK)
        block = 4096  # convert in blocks: bounded float32 temporaries
        for s in range(0, n, block):
            e = min(n, s + block)
            part = cells[s:e]
            part = normalize(part) if normalize is not None else part
            m = real[s:e] if masked else np.ones((e - s, hw), bool)
            part = np.asarray(part, np.float32).reshape(e - s, c, hw)
            if kind == "int8":
                v, sc = quantize_int8(part)
                sc = np.pad(sc * m, ((0, 0), (0, CHUNK)))
            else:
                v = np.asarray(part * m[:, None], np.float32)
                v = to_bf16_bits(v) if kind == "bf16" else v
            v = np.pad(v, ((0, 0), (0, 0), (0, CHUNK)))  # chunks may run past the grid
            mp = np.pad(m, ((0, 0), (0, CHUNK)))
            a, b = coff[s], coff[e]
            tpl = np.repeat(np.arange(e - s), np.diff(coff[s:e + 1]))  # block-local template
            cell = start[a:b, None].astype(np.int64) + lanes  # (T_b, CHUNK)
            got = v[tpl[:, None, None], np.arange(c)[None, :, None], cell[:, None, :]]
            if quads:  # (T_b, C, CHUNK) -> (T_b, C / 4, CHUNK, 4)
                got = got.reshape(b - a, c // 4, 4, CHUNK).transpose(0, 1, 3, 2)
            vals[a * c * CHUNK:b * c * CHUNK] = got.ravel()
            if kind == "int8":
                scale[a * CHUNK:b * CHUNK] = sc[tpl[:, None], cell].ravel()
            else:
                mbits[a:b] = (mp[tpl[:, None], cell] * weights).sum(1, dtype=np.uint8)
        return cls(kind, vals, start, coff, mbits, scale, inv, "quads" if quads else "planar")

    def __len__(self) -> int:
        return len(self.inv_count)

    @property
    def stored_cells(self) -> int:
        """Cells kept (chunks x CHUNK): what one query's search multiplies and reads."""
        return len(self.start) * CHUNK

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in (self.vals, self.start, self.coff, self.mask, self.scale,
                                      self.inv_count))

    def _scatter(self, n: int, per_chunk: np.ndarray, hw: int) -> np.ndarray:
        """Chunk rows ``(T_n, ..., CHUNK)`` of template n onto the grid ``(..., HW)``."""
        out = np.zeros(per_chunk.shape[1:-1] + (hw + CHUNK,), per_chunk.dtype)
        for t, a in enumerate(self.start[self.coff[n]:self.coff[n + 1]]):
            out[..., a:a + CHUNK] = per_chunk[t]
        return out[..., :hw]

    def mask_of(self, n: int, hw: int) -> np.ndarray:
        """Template n's mask ``(HW,)`` uint8."""
        a, b = self.coff[n], self.coff[n + 1]
        if self.kind == "int8":
            src = self.scale[a * CHUNK:b * CHUNK].reshape(-1, CHUNK) != 0
        else:
            src = (self.mask[a:b, None] >> np.arange(CHUNK, dtype=np.uint8)) & 1
        return self._scatter(n, src.astype(np.uint8), hw)

    def cells(self, n: int, channels: int, hw: int) -> np.ndarray:
        """Template n's decoded cells as float32 ``(C, HW)`` (zeros where nothing is stored)."""
        a, b = self.coff[n], self.coff[n + 1]
        raw = self.vals[a * channels * CHUNK:b * channels * CHUNK].reshape(-1, channels, CHUNK)
        if self.layout == "quads":
            raw = raw.reshape(-1, channels // 4, CHUNK, 4).transpose(0, 1, 3, 2).reshape(
                -1, channels, CHUNK)
        if self.kind == "bf16":
            raw = from_bf16_bits(raw)
        elif self.kind == "int8":
            raw = raw * self.scale[a * CHUNK:b * CHUNK].reshape(-1, 1, CHUNK)
        return self._scatter(n, np.asarray(raw, np.float32), hw)


def sim_star_cpu(store: CellStore, rows: np.ndarray, queries: np.ndarray,
                 delta: float) -> np.ndarray:
    """Scores ``(Q, len(rows))`` float32 for unit query cells ``queries (Q, C, HW)`` float32."""
    if not HAVE_NUMBA:
        raise RuntimeError("the CPU search kernel needs numba (pip install numba); "
                           "use backend='torch'")
    out = np.empty((len(queries), len(rows)), np.float32)
    n_q, c, hw = queries.shape
    q = np.zeros((n_q, c, hw + CHUNK), np.float32)
    q[:, :, :hw] = queries  # a chunk may run CHUNK - 1 cells past the grid
    rows = np.ascontiguousarray(rows, np.int64)
    if store.layout == "quads":  # bf16 query, channels in groups of 4 per cell
        qb = to_bf16_bits(q.reshape(n_q, c // 4, 4, hw + CHUNK).transpose(0, 1, 3, 2))
        _quads_kernel(c)(store.vals, store.start, store.coff, store.inv_count, rows,
                         qb.reshape(n_q, -1), np.float32(delta), out)
        return out
    _kernel(store.kind, c)(store.vals, store.start, store.coff, store.scale, store.inv_count,
                           rows, q, np.float32(delta), out)
    return out
