"""Python entry points into the EKF kernel's inlined steps, for the tests (production runs only run_ops_flat)."""

from __future__ import annotations

import math

import numpy as np

from toolkit.filter import kernel as K


def fill_transfer(x: np.ndarray, dt: float, a: np.ndarray, j: np.ndarray | None = None, ros: bool = False) -> None:
    """The transfer function A(x, dt) into a (identity elsewhere) and, when j is given, its Jacobian into j."""
    sc = (math.sin(x[3]), math.cos(x[3]), math.sin(x[4]), math.cos(x[4]), math.sin(x[5]), math.cos(x[5]))
    K._transfer(*sc, dt, a)
    if j is not None:
        K._jacobian(np.ascontiguousarray(x, float), *sc, dt, a, j, ros)


def predict(x: np.ndarray, P: np.ndarray, dt: float, Q: np.ndarray, dynamic_q: bool) -> None:
    """ekf.cpp predict() on x (15,) and P (15, 15) in place, through the kernel's padded predict."""
    mats, imats, vecs, P16 = K._new_work()
    K._set_q(mats, np.ascontiguousarray(Q, float))
    P16[:15, :15] = P
    K._predict16(x, P16, dt, dynamic_q, mats, imats, vecs[2], False, mats[K.WK_A], mats[K.WK_J])
    P[:] = P16[:15, :15]


def correct(x, P, z, mask, cov6, off: int, dex, threshold: float, innov: np.ndarray) -> tuple[int, float]:
    """ekf.cpp correct() on x and P in place (one measurement: cov6 (6, 6) at offset off, diagonal dex outside it),
    through the kernel's padded correct; returns (status, squared Mahalanobis distance)."""
    mats, imats, vecs, P16 = K._new_work()
    P16[:15, :15] = P
    st, d2 = K._correct16(
        x, P16, np.ascontiguousarray(z, float), np.asarray(mask, bool).reshape(1, 15),
        np.ascontiguousarray(cov6, float).reshape(1, 6, 6), 0, 0, off, np.asarray(dex, float).reshape(1, 15), 0,
        float(threshold), mats, imats, vecs[1], innov.reshape(1, 15), 0,
    )  # fmt: skip
    if st == K.ST_FUSED:
        P[:] = P16[:15, :15]
    return st, d2


def run_ops(op_code, op_arg, op_t, t_ns, z_l, mask_l, cov_l, flags_l, stream, row, *rest) -> int:
    """run_ops_flat with the measurement data given per stream (measurement m: row row[m] of stream stream[m])."""
    z, mask, cov6, flags, g, cg = K.flatten_streams(z_l, mask_l, cov_l, flags_l, stream, row)
    return K.run_ops_flat(op_code, op_arg, op_t, t_ns, z, mask, cov6, flags, np.asarray(stream, np.int64), g, cg, *rest)
