"""Sim* of one template on CPUs with AVX512-BF16: bfloat16 dot products in hardware (numba).

``vdpbf16ps`` multiplies pairs of bfloat16 values and adds both products to a float32 lane: 8
cells x 2 channels per instruction (256-bit), so the C channels of a chunk of 8 cells take C / 2
instructions, with no decoding of the stored bits (the portable kernel of
``matcher.search.kernels`` widens each value and multiplies it in float32: about 3x the
instructions). Measured on 21,672 synthetic templates (2 cores, ``benchmarks/search.py``):
batched 4.1 against 6.3 ms per query with the portable kernel. The query is rounded to
bfloat16 too; the products are exact in float32 and summed in
float32, so a cosine moves by at most ~4e-3 more than with the portable kernel (the tests bound
both against the float32 search).

Layout ("pairs"): channel pairs interleaved per cell. Chunk t holds ``P = C / 2`` vectors of
16 values; vector p is ``[c=2p, 2p+1 of cell 0, of cell 1, ..., of cell 7]``:
``vals[t * 16P + 16p + 2i + r]`` is channel ``2p + r`` of the chunk's cell i. The query is laid
out the same way over the whole grid, ``q[p * S + 2 * cell + r]`` with ``S = 2 (HW + CHUNK)``.

``HAVE_BF16_DOT``: the host CPU has AVX512-BF16 and AVX512-VL (Intel Cooper Lake, Sapphire
Rapids and later, AMD Zen 4 and later); elsewhere the portable kernel runs.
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
    HAVE_BF16_DOT = bool(_features.get("avx512bf16") and _features.get("avx512vl"))
except ImportError:  # pragma: no cover - no numba: the torch search runs
    HAVE_BF16_DOT = False

CELLS = 8  # cells per chunk: one 256-bit register of float32 sums (kernels.CHUNK)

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
    def template_score(pairs: int, prefetch_values: int):
        """An intrinsic ``f(vals, start, t0, t1, q, q_stride, delta) -> float32``: the sum over
        chunks t0 .. t1 - 1 and their cells of the channel dot product d when d > delta (the
        numerator of Sim*; module docstring's layout). Each chunk's bytes are prefetched
        ``prefetch_values`` values ahead."""
        lines = max(1, 32 * pairs // 64)

        @intrinsic
        def score(typingctx, vals, start, t0, t1, q, q_stride, delta):
            sig = types.float32(vals, start, t0, t1, q, q_stride, delta)

            def codegen(context, builder, signature, args):
                va, sa, a0, a1, qa, qs, dl = args
                arr = lambda i, v: context.make_array(signature.args[i])(  # noqa: E731
                    context, builder, v).data
                vdata, sdata, qdata = arr(0, va), arr(1, sa), arr(4, qa)
                f32, i16, i32, i64 = ir.FloatType(), ir.IntType(16), ir.IntType(32), ir.IntType(64)
                v8f, v16i, v16b = (ir.VectorType(f32, CELLS), ir.VectorType(i16, 2 * CELLS),
                                   ir.VectorType(_BFloat(), 2 * CELLS))
                dot = cgutils.get_or_insert_function(
                    builder.module, ir.FunctionType(v8f, [v8f, v16b, v16b]),
                    "llvm.x86.avx512bf16.dpbf16ps.256")
                fetch = cgutils.get_or_insert_function(
                    builder.module, ir.FunctionType(ir.VoidType(), [vdata.type, i32, i32, i32]),
                    "llvm.prefetch.p0")
                zero = ir.Constant(v8f, None)
                d = builder.insert_element(zero, dl, i32(0))
                d = builder.shuffle_vector(d, zero, ir.Constant(ir.VectorType(i32, CELLS),
                                                                [0] * CELLS))
                total = cgutils.alloca_once_value(builder, zero)

                def load(data, index):  # 16 values (32 bytes) as 16 bfloat16
                    ptr = builder.bitcast(builder.gep(data, [index]), v16i.as_pointer())
                    return builder.bitcast(builder.load(ptr, align=2), v16b)

                with cgutils.for_range(builder, builder.sub(a1, a0)) as loop:
                    t = builder.add(a0, loop.index)
                    base = builder.mul(t, i64(2 * CELLS * pairs))
                    for line in range(lines):  # read, keep in all levels, data
                        at = builder.gep(vdata, [builder.add(base, i64(prefetch_values
                                                                       + 32 * line))])
                        builder.call(fetch, [at, i32(0), i32(3), i32(1)])
                    cell = builder.zext(builder.load(builder.gep(sdata, [t])), i64)
                    q0 = builder.mul(cell, i64(2))
                    acc = zero
                    for p in range(pairs):
                        acc = builder.call(dot, [acc, load(vdata, builder.add(base, i64(16 * p))),
                                                 load(qdata, builder.add(q0, builder.mul(
                                                     qs, i64(p))))])
                    kept = builder.select(builder.fcmp_ordered(">", acc, d), acc, zero)
                    builder.store(builder.fadd(builder.load(total), kept), total)
                lanes = builder.load(total)
                out = builder.extract_element(lanes, i32(0))
                for i in range(1, CELLS):
                    out = builder.fadd(out, builder.extract_element(lanes, i32(i)))
                return out
            return sig, codegen
        return score
