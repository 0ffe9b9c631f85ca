"""memcpy(dst, d, src, s, nbytes) for numba-compiled copy loops over uint8 arrays (one llvm.memcpy, no overlap)."""

from __future__ import annotations

from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def memcpy(typingctx, dst, d, src, s, nbytes):
    """dst[d : d + nbytes] = src[s : s + nbytes] for uint8 arrays, inside numba-compiled code."""
    sig = types.void(dst, types.intp, src, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        dst_v, d_v, src_v, s_v, n_v = args
        dp = context.make_array(signature.args[0])(context, builder, dst_v).data
        sp = context.make_array(signature.args[2])(context, builder, src_v).data
        cgutils.raw_memcpy(builder, builder.gep(dp, [d_v]), builder.gep(sp, [s_v]), n_v, 1)
        return context.get_dummy_value()

    return sig, codegen
