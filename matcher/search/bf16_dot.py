"""Sim* of one template on CPUs with AVX512-BF16: bfloat16 dot products in hardware (numba).

``vdpbf16ps`` (512-bit) multiplies pairs of bfloat16 values and adds both products to each of
16 float32 lanes, so one instruction covers 8 cells x 4 channels, and the C channels of a chunk
of 8 cells take C / 4 instructions, with no decoding of the stored bits (the portable kernel of
``matcher.search.kernels`` widens each value and multiplies it in float32: about 6x the
instructions). Lanes 2i and 2i + 1 hold two halves of cell i's dot product; one in-register
swap and add gives each of them the whole (then every kept cell is summed twice, and the sum
halved: exact in float32). The query is rounded to bfloat16 too; the products are exact in
float32 and summed in float32, so a cosine moves by at most ~4e-3 more than with the portable
kernel (the tests bound both against the float32 search).

Measured on 21,672 synthetic templates (2 cores, one process, kernels timed alternately, a
scratch comparison with the first hardware layout, 256-bit "pairs" tried first, which is no
longer in the code): the single query takes 0.77x its time, 1.2x the read floor against 1.5x;
with the templates in L1 (the compute alone) 0.6x. Four accumulators instead of one, or
prefetching 1 or 4 KB ahead instead of 2, measured alike. The reproducible figures are
``benchmarks/search.py``'s (docs/search.md).

Layout ("quads"): channels in groups of 4 per cell. Chunk t holds ``G = C / 4`` vectors of 32
values; vector g is ``[c = 4g .. 4g + 3 of cell 0, of cell 1, ..., of cell 7]``:
``vals[t * 32G + 32g + 4i + r]`` is channel ``4g + r`` of the chunk's cell i. The query is laid
out the same way over the whole grid, ``q[g * S + 4 * cell + r]`` with ``S = 4 (HW + CHUNK)``,
so the 32 query values of a chunk starting at any cell are one contiguous load.

``HAVE_BF16_DOT``: the host CPU has AVX512-BF16 (Intel Cooper Lake, Sapphire Rapids and later,
AMD Zen 4 and later); elsewhere the portable kernel runs.
"""

from __future__ import annotations

import functools

try:
    import llvmlite.binding as llvm
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    _features = llvm.get_host_cpu_features()
    HAVE_BF16_DOT = bool(_features.get("avx512bf16") and _features.get("avx512f"))
except ImportError:  # pragma: no cover - no numba: the torch search runs
    HAVE_BF16_DOT = False

CELLS = 8  # cells per chunk (kernels.CHUNK): 8 cells x 2 halves = one 512-bit register

if HAVE_BF16_DOT:
    class _BFloat(ir.types._BaseFloatType):
        """LLVM's ``bfloat`` (llvmlite has no such type; the IR is text, so its name is
        enough)."""

        null = "0.0"
        intrinsic_name = "bf16"

        def __str__(self):
            return "bfloat"

        def format_constant(self, value):
            return str(value)

    _BFloat._create_instance()

    @functools.cache
    def template_score(quads: int, prefetch_values: int):
        """An intrinsic ``f(vals, start, t0, t1, q, q_stride, delta) -> float32``: the sum over
        chunks t0 .. t1 - 1 and their cells of the channel dot product d when d > delta (the
        numerator of Sim*; module docstring's layout). Each chunk's bytes are prefetched
        ``prefetch_values`` values ahead."""
        lanes = 2 * CELLS

        @intrinsic
        def score(typingctx, vals, start, t0, t1, q, q_stride, delta):
            sig = types.float32(vals, start, t0, t1, q, q_stride, delta)

            def codegen(context, builder, signature, args):
                va, sa, a0, a1, qa, qs, dl = args
                arr = lambda i, v: context.make_array(signature.args[i])(  # noqa: E731
                    context, builder, v).data
                vdata, sdata, qdata = arr(0, va), arr(1, sa), arr(4, qa)
                f32, i16, i32, i64 = ir.FloatType(), ir.IntType(16), ir.IntType(32), ir.IntType(64)
                vf, vi, vb = (ir.VectorType(f32, lanes), ir.VectorType(i16, 2 * lanes),
                              ir.VectorType(_BFloat(), 2 * lanes))
                dot = cgutils.get_or_insert_function(
                    builder.module, ir.FunctionType(vf, [vf, vb, vb]),
                    "llvm.x86.avx512bf16.dpbf16ps.512")
                fetch = cgutils.get_or_insert_function(
                    builder.module, ir.FunctionType(ir.VoidType(), [vdata.type, i32, i32, i32]),
                    "llvm.prefetch.p0")
                zero = ir.Constant(vf, None)
                d = builder.insert_element(zero, dl, i32(0))
                d = builder.shuffle_vector(d, zero, ir.Constant(ir.VectorType(i32, lanes),
                                                                [0] * lanes))
                swap = ir.Constant(ir.VectorType(i32, lanes), [j ^ 1 for j in range(lanes)])
                total = cgutils.alloca_once_value(builder, zero)

                def load(data, index):  # 32 values (64 bytes, one cache line) as bfloat16
                    ptr = builder.bitcast(builder.gep(data, [index]), vi.as_pointer())
                    return builder.bitcast(builder.load(ptr, align=2), vb)

                with cgutils.for_range(builder, builder.sub(a1, a0)) as loop:
                    t = builder.add(a0, loop.index)
                    base = builder.mul(t, i64(4 * CELLS * quads))
                    for line in range(quads):  # read, keep in all levels, data
                        at = builder.gep(vdata, [builder.add(base, i64(prefetch_values
                                                                       + 32 * line))])
                        builder.call(fetch, [at, i32(0), i32(3), i32(1)])
                    q0 = builder.mul(builder.zext(builder.load(builder.gep(sdata, [t])), i64),
                                     i64(4))
                    acc = zero
                    for g in range(quads):
                        acc = builder.call(dot, [acc, load(vdata, builder.add(base, i64(32 * g))),
                                                 load(qdata, builder.add(q0, builder.mul(
                                                     qs, i64(g))))])
                    acc = builder.fadd(acc, builder.shuffle_vector(acc, acc, swap))
                    kept = builder.select(builder.fcmp_ordered(">", acc, d), acc, zero)
                    builder.store(builder.fadd(builder.load(total), kept), total)
                sums = builder.load(total)
                out = builder.extract_element(sums, i32(0))
                for i in range(1, lanes):
                    out = builder.fadd(out, builder.extract_element(sums, i32(i)))
                return builder.fmul(out, ir.Constant(f32, 0.5))  # each cell was counted twice
            return sig, codegen
        return score
