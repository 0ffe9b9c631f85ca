"""Compiled core of the EKF: robot_localization's 15-state omnidirectional model, predict and correct.

State order (robot_localization's `StateMembers`): x, y, z, roll, pitch, yaw (world frame),
vx, vy, vz, vroll, vpitch, vyaw (body frame), ax, ay, az (body frame).

Everything here is numba-compiled (cache=True, no fastmath) and allocation-free in the per-measurement
path (work arrays from `_new_work`). `run_ops_flat` executes a whole schedule of
operations (process a measurement, predict to a time, save/restore a history state, publish) in one
compiled call over flat measurement arrays (`flatten_streams`), so Python is never entered per message.
Inside, the covariance is kept padded to 16x16 and the O(n^2 k) algebra runs as 16-lane vector row
combinations (toolkit.filter.simd), bit-identical to the plain scalar loops.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from toolkit.filter.simd import comb16, comb16x4, keep_alive, mirror16_lower, mirror16_upper, transpose16, unmanaged

STATE_SIZE = 15
X, Y, Z, ROLL, PITCH, YAW, VX, VY, VZ, VROLL, VPITCH, VYAW, AX, AY, AZ = range(15)
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "vroll", "vpitch", "vyaw", "ax", "ay", "az")

# robot_localization's defaults (filter_base.cpp reset(), ros_filter.cpp loadParams()).
DEFAULT_PROCESS_NOISE_DIAG = np.array(
    [0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015]
)
DEFAULT_INITIAL_COVARIANCE_DIAG = np.full(15, 1e-9)

# operation codes of a schedule (see run_ops_flat)
OP_PROCESS = 0  # arg: measurement index
OP_PREDICT_TO = 1  # t: target time
OP_SAVE = 2  # arg: history id
OP_RESTORE = 3  # arg: history id
OP_PUBLISH = 4  # arg: output row

# status of a measurement after run_ops_flat
ST_UNPROCESSED = 0
ST_FUSED = 1
ST_GATED = 2
ST_INIT = 3
ST_EMPTY = 4  # no finite value left to fuse

TWO_D_FORCED = (Z, ROLL, PITCH, VZ, VROLL, VPITCH, AZ)  # two_d_mode: measured as zero (_two_d), tiny variance

# per-measurement flags for state-dependent adjustments applied at correction time
FLAG_TWIST_LEVER = 1  # linear velocity += r x omega_state (sensor offset r in the body frame)
FLAG_ACC_GRAVITY_FROM_STATE = 2  # acceleration -= R(state rpy)^T (0, 0, g) (IMU without orientation)
FLAG_ACC_CENTRIPETAL = 4  # acceleration -= omega x (omega x r)

PI = np.pi
TAU = 2.0 * np.pi
# clamp_rotation's loop runs at most ~8 steps; larger angles take the exact remainder first
WRAP_LOOP_MAX_RAD = 16.0 * np.pi
NS = 1e-9


def _jacobian_pattern() -> np.ndarray:
    """Structural nonzeros of ekf.cpp's Jacobian per row: (15, 15) int64, column list then -1 padding."""
    rows = {
        X: (X, ROLL, PITCH, YAW, VX, VY, VZ, AX, AY, AZ),
        Y: (Y, ROLL, PITCH, YAW, VX, VY, VZ, AX, AY, AZ),
        Z: (Z, ROLL, PITCH, VX, VY, VZ, AX, AY, AZ),
        ROLL: (ROLL, PITCH, VROLL, VPITCH, VYAW),
        PITCH: (ROLL, PITCH, VPITCH, VYAW),
        YAW: (ROLL, PITCH, YAW, VPITCH, VYAW),
        VX: (VX, AX),
        VY: (VY, AY),
        VZ: (VZ, AZ),
    }
    pat = np.full((15, 16), -1, np.int64)
    for i in range(15):
        cols = rows.get(i, (i,))
        pat[i, 0] = len(cols)
        pat[i, 1 : 1 + len(cols)] = cols
    return pat


JAC_PATTERN = _jacobian_pattern()  # row i: count, then the columns


@njit(cache=True, inline="always")
def clamp_rotation(a: float) -> float:
    """Wrap an angle into [-pi, pi] the way robot_localization's clampRotation does.

    Bounded whatever the input: beyond WRAP_LOOP_MAX_RAD the exact remainder np.fmod(a, TAU) comes
    first (the repeated subtraction alone would take |a| / 2 pi steps, and never end for inf; inf
    gives nan); below it the result is the repeated subtraction's, bit for bit."""
    if a > WRAP_LOOP_MAX_RAD or a < -WRAP_LOOP_MAX_RAD:
        a = np.fmod(a, TAU)
    while a > PI:
        a -= TAU
    while a < -PI:
        a += TAU
    return a


@njit(cache=True, inline="always")
def wrap_state_angles(x: np.ndarray) -> None:
    x[ROLL] = clamp_rotation(x[ROLL])
    x[PITCH] = clamp_rotation(x[PITCH])
    x[YAW] = clamp_rotation(x[YAW])


@njit(cache=True, inline="always")
def _transfer(sr: float, cr: float, sp: float, cp: float, sy: float, cy: float, dt: float, A: np.ndarray) -> None:
    """The transfer function A(x, dt) of ekf.cpp (x_next = A x) from x's roll, pitch, yaw sines and cosines; A must
    start as (or stay) identity elsewhere."""
    cpi = 1.0 / cp
    tp = sp * cpi
    A[X, VX] = cy * cp * dt
    A[X, VY] = (cy * sp * sr - sy * cr) * dt
    A[X, VZ] = (cy * sp * cr + sy * sr) * dt
    A[X, AX] = 0.5 * A[X, VX] * dt
    A[X, AY] = 0.5 * A[X, VY] * dt
    A[X, AZ] = 0.5 * A[X, VZ] * dt
    A[Y, VX] = sy * cp * dt
    A[Y, VY] = (sy * sp * sr + cy * cr) * dt
    A[Y, VZ] = (sy * sp * cr - cy * sr) * dt
    A[Y, AX] = 0.5 * A[Y, VX] * dt
    A[Y, AY] = 0.5 * A[Y, VY] * dt
    A[Y, AZ] = 0.5 * A[Y, VZ] * dt
    A[Z, VX] = -sp * dt
    A[Z, VY] = cp * sr * dt
    A[Z, VZ] = cp * cr * dt
    A[Z, AX] = 0.5 * A[Z, VX] * dt
    A[Z, AY] = 0.5 * A[Z, VY] * dt
    A[Z, AZ] = 0.5 * A[Z, VZ] * dt
    A[ROLL, VROLL] = dt
    A[ROLL, VPITCH] = sr * tp * dt
    A[ROLL, VYAW] = cr * tp * dt
    A[PITCH, VPITCH] = cr * dt
    A[PITCH, VYAW] = -sr * dt
    A[YAW, VPITCH] = sr * cpi * dt
    A[YAW, VYAW] = cr * cpi * dt
    A[VX, AX] = dt
    A[VY, AY] = dt
    A[VZ, AZ] = dt


@njit(cache=True, inline="always")
def _jacobian(
    x: np.ndarray,
    sr: float,
    cr: float,
    sp: float,
    cp: float,
    sy: float,
    cy: float,
    dt: float,
    A: np.ndarray,
    J: np.ndarray,
    ros_jacobian: bool,
) -> None:
    """The analytic Jacobian of A(x, dt) x into J as ekf.cpp builds it (A filled first by _transfer).

    ekf.cpp has one sign defect, in d(yaw)/d(pitch): it writes -cos(r) tan(p)/cos(p) vyaw where the
    derivative of cos(r)/cos(p) vyaw is +cos(r) tan(p)/cos(p) vyaw. The correct term is the default;
    `ros_jacobian=True` reproduces robot_localization's (EkfConfig.jacobian = "ros").
    """
    xv = x[VX]
    yv = x[VY]
    zv = x[VZ]
    pv = x[VPITCH]
    yawv = x[VYAW]
    xa = x[AX]
    ya = x[AY]
    za = x[AZ]
    cpi = 1.0 / cp
    tp = sp * cpi
    h = 0.5 * dt * dt

    for i in range(STATE_SIZE):
        for a in range(JAC_PATTERN[i, 0]):
            j = JAC_PATTERN[i, 1 + a]
            J[i, j] = A[i, j]

    yc = cy * sp * cr + sy * sr
    zc = -cy * sp * sr + sy * cr
    dfx_dr = (yc * yv + zc * zv) * dt + (yc * ya + zc * za) * h
    dfr_dr = 1.0 + (cr * tp * pv - sr * tp * yawv) * dt

    xc = -cy * sp
    yc = cy * cp * sr
    zc = cy * cp * cr
    dfx_dp = (xc * xv + yc * yv + zc * zv) * dt + (xc * xa + yc * ya + zc * za) * h
    dfr_dp = (cpi * cpi * sr * pv + cpi * cpi * cr * yawv) * dt

    xc = -sy * cp
    yc = -sy * sp * sr - cy * cr
    zc = -sy * sp * cr + cy * sr
    dfx_dy = (xc * xv + yc * yv + zc * zv) * dt + (xc * xa + yc * ya + zc * za) * h

    yc = sy * sp * cr - cy * sr
    zc = -sy * sp * sr - cy * cr
    dfy_dr = (yc * yv + zc * zv) * dt + (yc * ya + zc * za) * h
    dfp_dr = (-sr * pv - cr * yawv) * dt

    xc = -sy * sp
    yc = sy * cp * sr
    zc = sy * cp * cr
    dfy_dp = (xc * xv + yc * yv + zc * zv) * dt + (xc * xa + yc * ya + zc * za) * h

    xc = cy * cp
    yc = cy * sp * sr - sy * cr
    zc = cy * sp * cr + sy * sr
    dfy_dy = (xc * xv + yc * yv + zc * zv) * dt + (xc * xa + yc * ya + zc * za) * h

    yc = cp * cr
    zc = -cp * sr
    dfz_dr = (yc * yv + zc * zv) * dt + (yc * ya + zc * za) * h
    dfyaw_dr = (cr * cpi * pv - sr * cpi * yawv) * dt

    xc = -cp
    yc = -sp * sr
    zc = -sp * cr
    dfz_dp = (xc * xv + yc * yv + zc * zv) * dt + (xc * xa + yc * ya + zc * za) * h
    if ros_jacobian:
        dfyaw_dp = (sr * tp * cpi * pv - cr * tp * cpi * yawv) * dt
    else:
        dfyaw_dp = (sr * tp * cpi * pv + cr * tp * cpi * yawv) * dt

    J[X, ROLL] = dfx_dr
    J[X, PITCH] = dfx_dp
    J[X, YAW] = dfx_dy
    J[Y, ROLL] = dfy_dr
    J[Y, PITCH] = dfy_dp
    J[Y, YAW] = dfy_dy
    J[Z, ROLL] = dfz_dr
    J[Z, PITCH] = dfz_dp
    J[ROLL, ROLL] = dfr_dr
    J[ROLL, PITCH] = dfr_dp
    J[PITCH, ROLL] = dfp_dr
    J[YAW, ROLL] = dfyaw_dr
    J[YAW, PITCH] = dfyaw_dp


# --------------------------------------------------------------------------- padded work storage
#
# Inside the compiled loop the covariance lives in a 16x16 array (row/column 15 zero) and every work
# matrix has 16 columns, so the O(n^2 k) algebra runs as 16-lane row combinations (simd.comb16: two
# 8-wide vector accumulators). Every entry is computed by the same IEEE operations in the same order as
# the textbook scalar loops, so results are bit-identical to them.

W = 16  # padded row length
WK_A = 0  # A (transfer function), 15x15 used
WK_J = 1  # J (Jacobian), 15x15 used
WK_JP = 2  # predict: J P
WK_T = 3  # predict: (J P)^T
WK_U = 4  # predict: row j = column j of (J P) J^T
WK_HP = 5  # correct: H P (k x 16): the measured rows of P
WK_S = 6  # S = H P H^T + R, destroyed by the inversion
WK_RS = 7  # S kept
WK_SI = 8  # S^-1
WK_KT = 9  # K^T (k x 16)
WK_DT = 10  # D^T = (P H^T - K S)^T (k x 16)
WK_JC = 11  # row i: J's structural nonzeros of row i, in JAC_PATTERN order
WK_C = 12  # coefficient scratch rows
WK_C2 = 13  # coefficient scratch rows
WK_Z = 14  # zeros
WK_Q = 15  # Q transposed (row j = column j of the process noise), padding zero
WK_QD = 16  # WK_Q with the 6x6 pose block scaled by |v|^2 (dynamic_process_noise_covariance)
N_WORK = 17
IM_PAT = 0  # int planes: row i = JAC_PATTERN's columns of row i
IM_SEQ = 1  # row 0 = 0, 1, 2, ...
IM_IDX = 2  # row 0 = the measured state indices
N_IWORK = 3


@njit(cache=True, inline="always")
def _o(plane: int, row: int) -> int:
    """Flat element offset of row `row` of work plane `plane`."""
    return (plane * W + row) * W


@njit(cache=True)
def _new_work() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The work planes of predict and correct: float (N_WORK, 16, 16), int (N_IWORK, 16, 16), vectors (4, 16), and a
    padded 16x16 covariance."""
    mats = np.zeros((N_WORK, W, W))
    for i in range(STATE_SIZE):
        mats[WK_A, i, i] = 1.0
    imats = np.zeros((N_IWORK, W, W), np.int64)
    for i in range(STATE_SIZE):
        for a in range(JAC_PATTERN[i, 0]):
            imats[IM_PAT, i, a] = JAC_PATTERN[i, 1 + a]
    for a in range(W):
        imats[IM_SEQ, 0, a] = a
    vecs = np.zeros((4, W))  # 1: innovation, 2: state scratch (0, 3 spare)
    P16 = np.zeros((W, W))
    return (mats, imats, vecs, P16)


@njit(cache=True, nogil=True, inline="always")
def _predict16(
    x: np.ndarray, P: np.ndarray, dt: float, dynamic_q: bool, mats: np.ndarray, imats: np.ndarray, xt: np.ndarray,
    ros_jacobian: bool, A: np.ndarray, J: np.ndarray,
) -> None:  # fmt: skip
    """predict() on the padded covariance P (16x16, row/column 15 zero), the process noise read from the
    planes WK_Q / WK_QD (`_set_q`). A (identity off its transfer entries) and J are 2D work arrays of
    their own, not views of `mats` (a view costs reference counting per predict); xt[15] holds dt."""
    n = STATE_SIZE
    sr = np.sin(x[ROLL])
    cr = np.cos(x[ROLL])
    sp = np.sin(x[PITCH])
    cp = np.cos(x[PITCH])
    sy = np.sin(x[YAW])
    cy = np.cos(x[YAW])
    _transfer(sr, cr, sp, cp, sy, cy, dt, A)
    _jacobian(x, sr, cr, sp, cp, sy, cy, dt, A, J, ros_jacobian)
    vnorm2 = 0.0
    if dynamic_q:
        for i in range(VX, AX):
            vnorm2 += x[i] * x[i]
    pat = JAC_PATTERN
    # state: x = A x over the structural nonzeros (A's lie within J's pattern)
    for i in range(n):
        s = 0.0
        for a in range(pat[i, 0]):
            k = pat[i, 1 + a]
            s += A[i, k] * x[k]
        xt[i] = s
    for i in range(n):
        x[i] = xt[i]
    wrap_state_angles(x)
    # J's structural nonzeros per row, then J P as sparse combinations of P's rows
    for i in range(n):
        for a in range(pat[i, 0]):
            mats[WK_JC, i, a] = J[i, pat[i, 1 + a]]
    zero = _o(WK_Z, 0)
    for i in range(n):
        comb16(mats, _o(WK_JP, i), mats, zero, P, 0, imats, _o(IM_PAT, i), mats, _o(WK_JC, i), pat[i, 0])
    # T = (J P)^T (row 15 of J P is zero); then column j of (J P) J^T = sum_k J[j, k] T[k, :] (row j of U)
    transpose16(mats, _o(WK_T, 0), mats, _o(WK_JP, 0))
    for j in range(n):
        comb16(mats, _o(WK_U, j), mats, zero, mats, _o(WK_T, 0), imats, _o(IM_PAT, j), mats, _o(WK_JC, j), pat[j, 0])
    # P = (J P) J^T + dt Q: entry (i, j), i <= j, is U[j, i] + dt Q[i, j] (Q[i, j] |v|^2 in the dynamic
    # 6x6 block), computed as row j of U + dt row j of Q^T; the lower triangle is mirrored up for
    # exact symmetry (simd.mirror16_lower), the padding row and column stay zero
    qp = WK_Q
    if dynamic_q:
        qp = WK_QD
        for j in range(VX):
            for i in range(VX):
                mats[WK_QD, j, i] = mats[WK_Q, j, i] * vnorm2
    xt[W - 1] = dt
    seq = _o(IM_SEQ, 0)
    for j in range(n):
        comb16(P, j * W, mats, _o(WK_U, j), mats, _o(qp, 0), imats, seq + j, xt, W - 1, 1)
    mirror16_lower(P, 0)


@njit(cache=True, nogil=True)
def _set_q(mats: np.ndarray, Q: np.ndarray) -> None:
    """Planes WK_Q and WK_QD = Q transposed, padded with zeros (predict reads Q through them)."""
    for j in range(W):
        for i in range(W):
            v = Q[i, j] if i < STATE_SIZE and j < STATE_SIZE else 0.0
            mats[WK_Q, j, i] = v
            mats[WK_QD, j, i] = v


@njit(cache=True)
def _rcov(cov6: np.ndarray, off: int, dex: np.ndarray, i: int, j: int) -> float:
    """Entry (i, j) of a measurement's 15x15 covariance stored as a 6x6 block at `off` plus a diagonal."""
    if i >= off and i < off + 6 and j >= off and j < off + 6:
        return cov6[i - off, j - off]
    if i == j:
        return dex[i]
    return 0.0


@njit(cache=True, inline="always")
def _invert_inplace(M: np.ndarray, ps: int, pi: int, n: int) -> bool:
    """Gauss-Jordan inverse of S = M[ps, :n, :n] (destroyed) into inv = M[pi, :n, :n], partial pivoting.

    Columns <= c of S are never read again after step c, so S's row operations skip them (inv is
    exactly what the full row operations give). The planes are indexed in place (no views: a view
    costs an atomic reference-count update in the per-measurement path).
    """
    for i in range(n):
        for j in range(n):
            M[pi, i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        best = abs(M[ps, c, c])
        for r in range(c + 1, n):
            v = abs(M[ps, r, c])
            if v > best:
                best = v
                p = r
        if best == 0.0 or not np.isfinite(best):
            return False
        if p != c:
            for j in range(c, n):
                t = M[ps, c, j]
                M[ps, c, j] = M[ps, p, j]
                M[ps, p, j] = t
            for j in range(n):
                t = M[pi, c, j]
                M[pi, c, j] = M[pi, p, j]
                M[pi, p, j] = t
        d = 1.0 / M[ps, c, c]
        for j in range(c + 1, n):
            M[ps, c, j] *= d
        for j in range(n):
            M[pi, c, j] *= d
        for r in range(n):
            if r != c:
                f = M[ps, r, c]
                if f != 0.0:
                    for j in range(c + 1, n):
                        M[ps, r, j] -= f * M[ps, c, j]
                    for j in range(n):
                        M[pi, r, j] -= f * M[pi, c, j]
    return True


# inlined into run_ops_flat: compiled as a function of its own it would save ~4 s of the first compile, but the
# call (its ~100 exploded array arguments) costs ~4 % of the filter's speed
@njit(cache=True, nogil=True, inline="always")
def _correct16(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    mask: np.ndarray,
    cov6: np.ndarray,
    row: int,
    crow: int,
    off: int,
    dex: np.ndarray,
    sid: int,
    threshold: float,
    mats: np.ndarray,
    imats: np.ndarray,
    inn: np.ndarray,
    innov_out: np.ndarray,
    m: int,
) -> tuple[int, float]:
    """ekf.cpp correct() on the padded covariance P (16x16) with row `row` of mask (N, 15), block `crow` of cov6
    (M, 6, 6) and the diagonal dex[sid]; returns (status, squared Mahalanobis distance), the innovation (angles
    wrapped, NaN where unused) in row m of innov_out. (Indexing the whole arrays, rather than taking row views,
    keeps reference counting out of the per-measurement path.)

    Entries selected by the mask whose value is NaN/inf are left out. The measurement covariance diagonal is made
    positive and clamped to >= 1e-9. A measurement whose squared Mahalanobis distance is >= threshold^2 is
    rejected whole (ST_GATED, state untouched). The covariance update is the Joseph form, see below."""
    n = STATE_SIZE
    for i in range(n):
        innov_out[m, i] = np.nan
    k = 0
    for i in range(n):
        if mask[row, i] and np.isfinite(z[i]):
            imats[IM_IDX, 0, k] = i
            k += 1
    if k == 0:
        return ST_EMPTY, 0.0
    seq = _o(IM_SEQ, 0)
    # H P: the measured rows of P, contiguous
    for a in range(k):
        comb16(mats, _o(WK_HP, a), P, imats[IM_IDX, 0, a] * W, P, 0, imats, seq, mats, 0, 0)
    # S = H P H^T + R (R's diagonal made positive and clamped)
    for a in range(k):
        ia = imats[IM_IDX, 0, a]
        ina = ia >= off and ia < off + 6
        for b in range(k):
            ib = imats[IM_IDX, 0, b]
            r = 0.0
            if ina and ib >= off and ib < off + 6:
                r = cov6[crow, ia - off, ib - off]
            mats[WK_S, a, b] = mats[WK_HP, a, ib] + r
        r = cov6[crow, ia - off, ia - off] if ina else dex[sid, ia]
        if r < 0.0:
            r = -r
        if r < 1e-9:
            r = 1e-9
        mats[WK_S, a, a] = mats[WK_HP, a, ia] + r
        for b in range(k):
            mats[WK_RS, a, b] = mats[WK_S, a, b]  # kept: the inversion destroys S
    ok = _invert_inplace(mats, WK_S, WK_SI, k)
    if not ok:
        return ST_EMPTY, np.nan
    # K^T = S^-1 H P
    zero = _o(WK_Z, 0)
    for b in range(k):
        comb16(mats, _o(WK_KT, b), mats, zero, mats, _o(WK_HP, 0), imats, seq, mats, _o(WK_SI, b), k)
    # innovation with wrapped angles
    for a in range(k):
        ia = imats[IM_IDX, 0, a]
        v = z[ia] - x[ia]
        if ia == ROLL or ia == PITCH or ia == YAW:
            v = clamp_rotation(v)
        inn[a] = v
        innov_out[m, ia] = v
    # squared Mahalanobis distance
    d2 = 0.0
    for a in range(k):
        s = 0.0
        for b in range(k):
            s += mats[WK_SI, a, b] * inn[b]
        d2 += inn[a] * s
    if d2 >= threshold * threshold:
        return ST_GATED, d2
    # x += K innovation
    for a in range(k):
        f = inn[a]
        for i in range(n):
            x[i] += mats[WK_KT, a, i] * f
    # D = M H^T - K R = P H^T - K (H P H^T + R) = P H^T - K S, stored transposed (k x 16):
    # D^T[b, :] = (H P)[b, :] - sum_a S[a, b] K^T[a, :]
    c0 = _o(WK_C, 0)
    for b in range(k):
        for a in range(k):
            mats[WK_C, 0, a] = -mats[WK_RS, a, b]
        comb16(mats, _o(WK_DT, b), mats, _o(WK_HP, b), mats, _o(WK_KT, 0), imats, seq, mats, c0, k)
    # Joseph form (I - K H) P (I - K H)^T + K R K^T = M - D K^T with M = (I - K H) P = P - K (H P):
    # row i = P[i, :] - sum_a K[i, a] (H P)[a, :] - sum_b D[i, b] K^T[b, :]; its upper part is kept
    for i in range(n):
        for a in range(k):
            mats[WK_C, i, a] = -mats[WK_KT, a, i]
            mats[WK_C2, i, a] = -mats[WK_DT, a, i]
    # row 15 (padding) of WK_C / WK_C2 combines with zero coefficients: nothing writes it, it stays zero
    for i0 in range(0, W, 4):
        comb16x4(P, i0 * W, P, i0 * W, mats, _o(WK_HP, 0), imats, seq, mats, _o(WK_C, i0), k)
        comb16x4(P, i0 * W, P, i0 * W, mats, _o(WK_KT, 0), imats, seq, mats, _o(WK_C2, i0), k)
    mirror16_upper(P, 0)  # exact symmetry from the upper triangle; the padding row and column zero
    wrap_state_angles(x)
    return ST_FUSED, d2


@njit(cache=True, inline="always")
def _adjust(z: np.ndarray, x: np.ndarray, flags: int, lever: np.ndarray, sid: int, g: float) -> None:
    """State-dependent parts of the sensor models, applied at correction time (r = lever[sid])."""
    wx = x[VROLL]
    wy = x[VPITCH]
    wz = x[VYAW]
    if flags & FLAG_TWIST_LEVER:
        # v_body = R v_sensor + r x omega  (robot_localization's prepareTwist)
        z[VX] += lever[sid, 1] * wz - lever[sid, 2] * wy
        z[VY] += lever[sid, 2] * wx - lever[sid, 0] * wz
        z[VZ] += lever[sid, 0] * wy - lever[sid, 1] * wx
    if flags & FLAG_ACC_GRAVITY_FROM_STATE:
        # gravity (0, 0, g) in the body frame: R_world_body^T e_z g = g * third row of R
        sr = np.sin(x[ROLL])
        cr = np.cos(x[ROLL])
        sp = np.sin(x[PITCH])
        cp = np.cos(x[PITCH])
        z[AX] -= -sp * g
        z[AY] -= cp * sr * g
        z[AZ] -= cp * cr * g
    if flags & FLAG_ACC_CENTRIPETAL:
        # a_body = a_sensor - omega x (omega x r)
        c0 = wy * lever[sid, 2] - wz * lever[sid, 1]
        c1 = wz * lever[sid, 0] - wx * lever[sid, 2]
        c2 = wx * lever[sid, 1] - wy * lever[sid, 0]
        z[AX] -= wy * c2 - wz * c1
        z[AY] -= wz * c0 - wx * c2
        z[AZ] -= wx * c1 - wy * c0


@njit(cache=True, nogil=True)
def columns_used(mask: np.ndarray) -> np.ndarray:
    """mask.any(axis=0) for an (n, m) bool array, in one compiled pass (numpy's is ~5x slower)."""
    out = np.zeros(mask.shape[1], np.bool_)
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            if mask[i, j]:
                out[j] = True
    return out


@njit(cache=True, nogil=True)
def _all_rows_equal(c: np.ndarray) -> bool:
    """Whether every row of c (n, m) equals the first (bitwise-equal values; stops at the first difference)."""
    for i in range(1, c.shape[0]):
        for j in range(c.shape[1]):
            if c[i, j] != c[0, j]:
                return False
    return True


def flatten_streams(z_l, mask_l, cov_l, flags_l, stream: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-stream measurement arrays as flat contiguous arrays, the global row of each measurement, and
    its covariance row: a stream whose covariance blocks are all equal (typical of IMUs and wheel
    odometry), or given as one block (1, 6, 6), keeps one block, which saves the copy and the memory
    traffic of the others."""
    start = np.cumsum([0, *map(len, z_l[:-1])], dtype=np.int64)[: len(z_l)]  # each stream's first row

    def cat(arrays, dtype, shape):
        if len(arrays) == 1:
            return np.ascontiguousarray(arrays[0], dtype).reshape(-1, *shape)
        return np.concatenate(arrays) if arrays else np.zeros((0, *shape), dtype)

    arrays = [np.ascontiguousarray(a, np.float64).reshape(-1, 6, 6) for a in cov_l]
    # one block for a stream (sensors.Stream.cov6 (1, 6, 6)) serves every one of its measurements
    const = [len(a) == 1 or (len(a) > 1 and _all_rows_equal(a.reshape(len(a), 36))) for a in arrays]
    arrays = [a[:1] if c else a for a, c in zip(arrays, const, strict=True)]
    cstart = np.cumsum([0, *map(len, arrays[:-1])], dtype=np.int64)[: len(arrays)]
    z = cat([np.asarray(a, np.float64).reshape(-1, 15) for a in z_l], np.float64, (15,))
    mask = cat([np.asarray(a, np.bool_).reshape(-1, 15) for a in mask_l], np.bool_, (15,))
    cov6 = cat(arrays, np.float64, (6, 6))
    flags = cat([np.asarray(a, np.int64).reshape(-1) for a in flags_l], np.int64, ()).reshape(-1)
    stream = np.asarray(stream, np.int64)
    row = np.asarray(row, np.int64)
    if len(start) == 0:
        return z, mask, cov6, flags, row.copy(), row.copy()
    g = np.ascontiguousarray(row + start[stream])
    const_s = np.array(const, bool)
    cg = np.ascontiguousarray(np.where(const_s[stream], 0, row) + cstart[stream])
    return z, mask, cov6, flags, g, cg


@njit(cache=True, nogil=True)
def run_ops_flat(
    op_code: np.ndarray,
    op_arg: np.ndarray,
    op_t: np.ndarray,
    t_ns: np.ndarray,
    z_all: np.ndarray,
    mask_all: np.ndarray,
    cov_all: np.ndarray,
    flags_all: np.ndarray,
    stream_all: np.ndarray,
    row_all: np.ndarray,
    cov_row: np.ndarray,
    off_s: np.ndarray,
    dex_s: np.ndarray,
    lever_s: np.ndarray,
    thresh_s: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    Q: np.ndarray,
    dynamic_q: bool,
    two_d: bool,
    gravity: float,
    n_slots: int,
    ros_jacobian: bool,
    out_t: np.ndarray,
    out_x: np.ndarray,
    out_pose_cov: np.ndarray,
    out_twist_cov: np.ndarray,
    d_innov: np.ndarray,
    d_nis: np.ndarray,
    d_status: np.ndarray,
) -> int:
    """Execute a schedule of filter operations; returns the number of published rows.

    Measurement m is row r = row_all[m] of the flat measurement arrays, from stream s = stream_all[m],
    stamped t_ns[m]: values z_all[r] (15,), update mask mask_all[r], state-dependent adjustment flags
    flags_all[r], 6x6 covariance block cov_all[cov_row[m]]. Per stream s: block offset off_s[s], diagonal outside
    the block dex_s[s], sensor lever arm lever_s[s], gate thresh_s[s] (sigmas).

    OP_PROCESS i: robot_localization's processMeasurement (first one initializes; predict only when the
    stamp is newer than the last measurement; last measurement time advances only forward).
    Compiled with nogil: independent filters can run in threads.
    OP_PREDICT_TO t: predict to t and set the last measurement time to t (predict_to_current_time /
    sensor_timeout). OP_SAVE/OP_RESTORE id: filter-state history (ring of n_slots). OP_PUBLISH row: copy
    stamp, state and the pose/twist covariance blocks to the outputs.
    """
    n = STATE_SIZE
    # every array is used through an alias without reference counting (simd.unmanaged): the inlined
    # helpers' argument bindings and views then cost no atomic operations per measurement
    op_code, op_arg, op_t, t_ns = unmanaged(op_code), unmanaged(op_arg), unmanaged(op_t), unmanaged(t_ns)
    z_all, mask_all, cov_all, flags_all = (
        unmanaged(z_all),
        unmanaged(mask_all),
        unmanaged(cov_all),
        unmanaged(flags_all),
    )
    stream_all, row_all, cov_row = unmanaged(stream_all), unmanaged(row_all), unmanaged(cov_row)
    off_s, dex_s, lever_s, thresh_s = unmanaged(off_s), unmanaged(dex_s), unmanaged(lever_s), unmanaged(thresh_s)
    x0, P0, Q = unmanaged(x0), unmanaged(P0), unmanaged(Q)
    out_t, out_x, out_pose_cov, out_twist_cov = (
        unmanaged(out_t),
        unmanaged(out_x),
        unmanaged(out_pose_cov),
        unmanaged(out_twist_cov),
    )
    d_innov, d_nis, d_status = unmanaged(d_innov), unmanaged(d_nis), unmanaged(d_status)
    x_mem = np.zeros(W)
    x = unmanaged(x_mem)
    for i in range(n):
        x[i] = x0[i]
    P_mem = np.zeros((W, W))  # padded: row/column 15 stay zero
    P = unmanaged(P_mem)
    for i in range(n):
        for j in range(n):
            P[i, j] = P0[i, j]
    mats_mem, imats_mem, vecs_mem, _P16 = _new_work()
    mats, imats, vecs = unmanaged(mats_mem), unmanaged(imats_mem), unmanaged(vecs_mem)
    _set_q(mats, Q)
    inn = vecs[1]
    xt = vecs[2]
    A_mem = np.zeros((W, W))  # transfer function (identity off its transfer entries) and Jacobian
    A = unmanaged(A_mem)
    for i in range(n):
        A[i, i] = 1.0
    J_mem = np.zeros((W, W))
    J = unmanaged(J_mem)
    z_mem = np.zeros(W)
    z = unmanaged(z_mem)
    ns = max(n_slots, 1)
    hx_mem = np.zeros((ns, W))
    hP_mem = np.zeros((ns, W, W))
    ht_mem = np.zeros(ns, dtype=np.int64)
    hi_mem = np.zeros(ns, dtype=np.bool_)
    h_x, h_P, h_t, h_init = unmanaged(hx_mem), unmanaged(hP_mem), unmanaged(ht_mem), unmanaged(hi_mem)
    initialized = False
    last_t = np.int64(0)
    n_pub = 0
    for o in range(op_code.shape[0]):
        code = op_code[o]
        # one predict call site for both operations (each inlined copy of _predict16 costs compile time):
        # a measurement predicts to its stamp when newer than the last one, OP_PREDICT_TO to its time
        step = np.int64(0)
        if initialized:
            if code == OP_PROCESS:
                step = max(t_ns[op_arg[o]] - last_t, 0)
            elif code == OP_PREDICT_TO:
                step = op_t[o] - last_t
        if step != 0:
            _predict16(x, P, step * NS, dynamic_q, mats, imats, xt, ros_jacobian, A, J)
        if code == OP_PROCESS:
            m = op_arg[o]
            sid = stream_all[m]
            r = row_all[m]
            tm = t_ns[m]
            fl = flags_all[r]
            for i in range(n):
                z[i] = z_all[r, i]
            if fl != 0:
                _adjust(z, x, fl, lever_s, sid, gravity)
            if two_d:
                _two_d(z)
            if not initialized:
                off = off_s[sid]
                for i in range(n):
                    if mask_all[r, i] and np.isfinite(z[i]):
                        x[i] = z[i]
                for i in range(n):
                    if mask_all[r, i] and np.isfinite(z[i]):
                        for j in range(n):
                            if mask_all[r, j] and np.isfinite(z[j]):
                                P[i, j] = _rcov(cov_all[cov_row[m]], off, dex_s[sid], i, j)
                initialized = True
                last_t = tm
                d_status[m] = ST_INIT
                d_nis[m] = 0.0
                for i in range(n):
                    d_innov[m, i] = np.nan
            else:
                st, d2 = _correct16(
                    x, P, z, mask_all, cov_all, r, cov_row[m], off_s[sid], dex_s, sid, thresh_s[sid], mats, imats,
                    inn, d_innov, m,
                )  # fmt: skip
                d_status[m] = st
                d_nis[m] = d2
                if tm >= last_t:
                    last_t = tm
        elif code == OP_PREDICT_TO:
            if initialized:
                last_t = op_t[o]
        elif code == OP_SAVE:
            s = op_arg[o] % ns
            for i in range(n):
                h_x[s, i] = x[i]
                for j in range(n):
                    h_P[s, i, j] = P[i, j]
            h_t[s] = last_t
            h_init[s] = initialized
        elif code == OP_RESTORE:
            s = op_arg[o] % ns
            for i in range(n):
                x[i] = h_x[s, i]
                for j in range(n):
                    P[i, j] = h_P[s, i, j]
            last_t = h_t[s]
            initialized = h_init[s]
        elif code == OP_PUBLISH:
            if initialized:
                r = n_pub
                out_t[r] = last_t
                for i in range(n):
                    out_x[r, i] = x[i]
                for i in range(6):
                    for j in range(6):
                        out_pose_cov[r, i, j] = P[i, j]
                        out_twist_cov[r, i, j] = P[6 + i, 6 + j]
                n_pub += 1
    keep_alive(x_mem)
    keep_alive(P_mem)
    keep_alive(mats_mem)
    keep_alive(imats_mem)
    keep_alive(vecs_mem)
    keep_alive(A_mem)
    keep_alive(J_mem)
    keep_alive(z_mem)
    keep_alive(hx_mem)
    keep_alive(hP_mem)
    keep_alive(ht_mem)
    keep_alive(hi_mem)
    return n_pub


@njit(cache=True, inline="always")
def _two_d(z: np.ndarray) -> None:
    z[Z] = 0.0
    z[ROLL] = 0.0
    z[PITCH] = 0.0
    z[VZ] = 0.0
    z[VROLL] = 0.0
    z[VPITCH] = 0.0
    z[AZ] = 0.0
