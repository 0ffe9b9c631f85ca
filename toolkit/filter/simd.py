"""A 16-lane row combination for the compiled EKF, as a numba intrinsic emitting LLVM vector IR.

numba leaves LLVM's SLP vectorizer off and fully unrolls 16-iteration loops before the loop vectorizer
sees them, so the 15-state covariance algebra ran as scalar code. `comb16` computes one 16-wide row

    dst[d : d + 16] = base[b : b + 16] + sum_{a < k} coef[c + a] * src[s + 16 * rows[r + a] : ... + 16]

(flat element offsets into C-contiguous arrays; src rows are 16 elements apart) with two <8 x double>
accumulators held in registers; `comb16x4` does four such rows sharing the src rows (eight independent
accumulator chains, so the adds' latency is hidden). Every lane does the same IEEE multiply and add, in
the same order, as the scalar loop `s = base[j]; for a: s += coef[a] * src[rows[a], j]` (no fused
multiply-add: LLVM does not contract without fast-math), so results are bit-identical to it; the tests
check that.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

LANES = 16


def _make_comb(nrows: int):
    """The intrinsic for `nrows` rows at once (independent accumulator chains hide the add latency)."""

    def impl(typingctx, dst, d, base, b, src, s, rows, r, coef, c, k):
        for arr in (dst, base, src, coef):
            if not (isinstance(arr, types.Array) and arr.dtype == types.float64 and arr.layout == "C"):
                return None
        if not (isinstance(rows, types.Array) and rows.dtype == types.int64 and rows.layout == "C"):
            return None
        ip = types.intp
        sig = types.void(dst, ip, base, ip, src, ip, rows, ip, coef, ip, ip)

        def codegen(context, builder, signature, args):
            dst_v, d_v, base_v, b_v, src_v, s_v, rows_v, r_v, coef_v, c_v, k_v = args
            f64 = ir.DoubleType()
            i64 = ir.IntType(64)
            vec = ir.VectorType(f64, 8)
            vptr = vec.as_pointer()
            tys = signature.args

            def data(i, value):
                return context.make_array(tys[i])(context, builder, value).data

            dst_p = data(0, dst_v)
            base_p = data(2, base_v)
            src_p = data(4, src_v)
            rows_p = data(6, rows_v)
            coef_p = data(8, coef_v)

            def const(v):
                return ir.Constant(i64, v)

            def ptr8(p, off):
                return builder.bitcast(builder.gep(p, [off]), vptr)

            accs = []
            for q in range(nrows):
                bq = builder.add(b_v, const(LANES * q))
                lo = builder.load(ptr8(base_p, bq), align=8)
                hi = builder.load(ptr8(base_p, builder.add(bq, const(8))), align=8)
                accs.append((cgutils.alloca_once_value(builder, lo), cgutils.alloca_once_value(builder, hi)))
            zero8 = ir.Constant(ir.VectorType(ir.IntType(32), 8), [0] * 8)
            with cgutils.for_range(builder, k_v) as loop:
                a = loop.index
                row = builder.load(builder.gep(rows_p, [builder.add(r_v, a)]))
                so = builder.add(s_v, builder.mul(row, const(LANES)))
                s_lo = builder.load(ptr8(src_p, so), align=8)
                s_hi = builder.load(ptr8(src_p, builder.add(so, const(8))), align=8)
                for q, (acc_lo, acc_hi) in enumerate(accs):
                    f = builder.load(builder.gep(coef_p, [builder.add(builder.add(c_v, const(LANES * q)), a)]))
                    fv = builder.insert_element(ir.Constant(vec, ir.Undefined), f, ir.Constant(ir.IntType(32), 0))
                    fv = builder.shuffle_vector(fv, ir.Constant(vec, ir.Undefined), zero8)
                    builder.store(builder.fadd(builder.load(acc_lo), builder.fmul(fv, s_lo)), acc_lo)
                    builder.store(builder.fadd(builder.load(acc_hi), builder.fmul(fv, s_hi)), acc_hi)
            for q, (acc_lo, acc_hi) in enumerate(accs):
                dq = builder.add(d_v, const(LANES * q))
                builder.store(builder.load(acc_lo), ptr8(dst_p, dq), align=8)
                builder.store(builder.load(acc_hi), ptr8(dst_p, builder.add(dq, const(8))), align=8)
            return context.get_dummy_value()

        return sig, codegen

    impl.__name__ = f"comb16x{nrows}" if nrows > 1 else "comb16"
    return intrinsic(impl)


comb16 = _make_comb(1)
comb16.__doc__ = """dst[d:d+16] = base[b:b+16] + sum_{a<k} coef[c+a] * src[s+16*rows[r+a] : +16] (element offsets)."""
comb16x4 = _make_comb(4)
comb16x4.__doc__ = """comb16 for four consecutive rows: dst/base/coef row q at offset + 16 q, the same src rows."""
