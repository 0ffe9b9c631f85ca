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

Also here: `transpose16` and `mirror16_upper` / `mirror16_lower` (16x16 transposes and exact
symmetrization with vector shuffles: scalar stores there would stall the vector loads of the rows that
follow, as store-to-load forwarding fails), and `unmanaged` / `keep_alive` (array aliases without
reference counting for the compiled loop). All move data only: no arithmetic.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

LANES = 16


def _f64_c(*arrs) -> bool:
    return all(isinstance(a, types.Array) and a.dtype == types.float64 and a.layout == "C" for a in arrs)


def _make_comb(nrows: int):
    """The intrinsic for `nrows` rows at once (independent accumulator chains hide the add latency)."""

    def impl(typingctx, dst, d, base, b, src, s, rows, r, coef, c, k):
        if not _f64_c(dst, base, src, coef):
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


# ----------------------------------------------------------------------------- reference-count-free aliases


@intrinsic
def unmanaged(typingctx, arr):
    """The same array without its reference-counted owner (meminfo and parent set to NULL).

    numba increments and decrements (atomically) an array's reference count whenever a view is taken
    or an array is bound to an argument of an inlined function; in the per-measurement loop that is
    about a dozen atomic operations per measurement. Views and bindings of an alias made here carry a
    NULL meminfo, so those updates fold away. The caller must keep the original alive while the
    alias is used (arguments are kept alive by the caller; locals with `keep_alive` after the loop).
    """
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        a = cgutils.create_struct_proxy(signature.args[0])(context, builder, value=args[0])
        a.meminfo = cgutils.get_null_value(a.meminfo.type)
        a.parent = cgutils.get_null_value(a.parent.type)
        return a._getvalue()

    return arr(arr), codegen


@intrinsic
def keep_alive(typingctx, arr):
    """A no-op use of `arr`: it stays referenced (alive) up to this point of the function."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        return context.get_dummy_value()

    return types.void(arr), codegen


# ----------------------------------------------------------------------------- 16x16 transposes


def _transpose8(builder, a: list) -> list:
    """The 8 columns of the 8x8 block whose rows are the <8 x double> vectors `a` (24 two-input shuffles).

    Each vector's content is tracked as (row, column) pairs while the network is built, so the output
    order is checked at compile time rather than assumed.
    """
    i32 = ir.IntType(32)
    vecs = [(v, [(r, c) for c in range(8)]) for r, v in enumerate(a)]
    for width in (1, 2, 4):  # stage: interleave `width`-lane blocks of vectors `width` apart
        lo = [j for blk in range(0, 8, 2 * width) for j in (*range(blk, blk + width), *range(8 + blk, 8 + blk + width))]
        hi = [j + width for j in lo]
        out: list = [None] * 8
        for i in range(8):
            if i & width:
                continue
            (x, cx), (y, cy) = vecs[i], vecs[i + width]
            both = cx + cy
            for dst, mask in ((i, lo), (i + width, hi)):
                v = builder.shuffle_vector(x, y, ir.Constant(ir.VectorType(i32, 8), mask))
                out[dst] = (v, [both[j] for j in mask])
        vecs = out
    cols: list = [None] * 8
    for v, content in vecs:
        c = content[0][1]
        if content != [(r, c) for r in range(8)]:  # pragma: no cover - a wrong network fails at compile time
            raise AssertionError("transpose network produced a mixed vector")
        cols[c] = v
    return cols


def _half_rows(context, builder, ary_ty, ary_v, off_v):
    """Pointer to half-row k (8 doubles at element offset off + 8 k) of a 16-wide block."""
    vptr = ir.VectorType(ir.DoubleType(), 8).as_pointer()
    base = context.make_array(ary_ty)(context, builder, ary_v).data
    i64 = ir.IntType(64)

    def ptr(k: int):
        return builder.bitcast(builder.gep(base, [builder.add(off_v, ir.Constant(i64, 8 * k))]), vptr)

    return ptr


def _transposed(builder, rows: list) -> list:
    """The 32 half-rows (row r: halves 2r, 2r + 1) of the transpose of the 16x16 block `rows`."""
    out: list = [None] * 32
    for bi in range(2):  # input rows 8 bi .. 8 bi + 7 become output half bi
        for bj in range(2):  # input half bj becomes output rows 8 bj .. 8 bj + 7
            cols = _transpose8(builder, [rows[2 * (8 * bi + r) + bj] for r in range(8)])
            for c in range(8):
                out[2 * (8 * bj + c) + bi] = cols[c]
    return out


@intrinsic
def transpose16(typingctx, dst, d, src, s):
    """dst[d + 16 k + i] = src[s + 16 i + k] for i, k < 16: a 16x16 block of doubles transposed with
    vector shuffles (all loads before the stores, so dst may be src). Scalar stores of a transpose
    would also stall the vector loads that read the rows next (no store-to-load forwarding)."""
    if not _f64_c(dst, src):
        return None
    sig = types.void(dst, types.intp, src, types.intp)

    def codegen(context, builder, signature, args):
        dst_v, d_v, src_v, s_v = args
        src_p = _half_rows(context, builder, signature.args[2], src_v, s_v)
        rows = [builder.load(src_p(k), align=8) for k in range(32)]
        out = _transposed(builder, rows)
        dst_p = _half_rows(context, builder, signature.args[0], dst_v, d_v)
        for k in range(32):
            builder.store(out[k], dst_p(k), align=8)
        return context.get_dummy_value()

    return sig, codegen


def _make_mirror(upper: bool):
    """The intrinsic making a padded 16x16 block exactly symmetric from one triangle (row/column 15 zeroed)."""

    def impl(typingctx, a, p):
        if not _f64_c(a):
            return None
        sig = types.void(a, types.intp)

        def codegen(context, builder, signature, args):
            a_v, p_v = args
            ptr = _half_rows(context, builder, signature.args[0], a_v, p_v)
            rows = [builder.load(ptr(k), align=8) for k in range(32)]
            cols = _transposed(builder, rows)
            f64 = ir.DoubleType()
            vec = ir.VectorType(f64, 8)
            bvec = ir.VectorType(ir.IntType(1), 8)
            zero = ir.Constant(vec, [0.0] * 8)
            for j in range(16):
                for h in range(2):
                    lanes = range(8 * h, 8 * h + 8)
                    keep = [(i >= j) if upper else (i <= j) for i in lanes]  # lanes taken from row j itself
                    if j == LANES - 1:
                        v = zero
                    elif all(keep):
                        v = rows[2 * j + h]
                    elif not any(keep):
                        v = cols[2 * j + h]
                    else:
                        v = builder.select(ir.Constant(bvec, keep), rows[2 * j + h], cols[2 * j + h])
                    if h == 1 and j != LANES - 1:  # lane 15: padding column
                        v = builder.select(ir.Constant(bvec, [1] * 7 + [0]), v, zero)
                    builder.store(v, ptr(2 * j + h), align=8)
            return context.get_dummy_value()

        return sig, codegen

    impl.__name__ = "mirror16_upper" if upper else "mirror16_lower"
    return intrinsic(impl)


mirror16_upper = _make_mirror(True)
mirror16_upper.__doc__ = """a[p + 16 j + i] = a[p + 16 i + j] for j > i (lower triangle from the upper) in the 16x16
block at element offset p; row and column 15 set to zero."""
mirror16_lower = _make_mirror(False)
mirror16_lower.__doc__ = """a[p + 16 i + j] = a[p + 16 j + i] for j > i (upper triangle from the lower) in the 16x16
block at element offset p; row and column 15 set to zero."""
