"""Compiled core of the EKF: robot_localization's 15-state omnidirectional model, predict and correct.

State order (robot_localization's `StateMembers`): x, y, z, roll, pitch, yaw (world frame),
vx, vy, vz, vroll, vpitch, vyaw (body frame), ax, ay, az (body frame).

Everything here is numba-compiled (cache=True, no fastmath) and allocation-free in the per-measurement
path: callers hand in preallocated work arrays (`make_work`). `run_ops` executes a whole schedule of
operations (process a measurement, predict to a time, save/restore a history state, publish) in one
compiled call, so Python is never entered per message.
"""

from __future__ import annotations

import numpy as np
from numba import njit

STATE_SIZE = 15
X, Y, Z, ROLL, PITCH, YAW, VX, VY, VZ, VROLL, VPITCH, VYAW, AX, AY, AZ = range(15)
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "vroll", "vpitch", "vyaw", "ax", "ay", "az")

# robot_localization's defaults (filter_base.cpp reset(), ros_filter.cpp loadParams()).
DEFAULT_PROCESS_NOISE_DIAG = np.array(
    [0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015]
)
DEFAULT_INITIAL_COVARIANCE_DIAG = np.full(15, 1e-9)

# operation codes of a schedule (see run_ops)
OP_PROCESS = 0  # arg: measurement index
OP_PREDICT_TO = 1  # t: target time
OP_SAVE = 2  # arg: history id
OP_RESTORE = 3  # arg: history id
OP_PUBLISH = 4  # arg: output row

# status of a measurement after run_ops
ST_UNPROCESSED = 0
ST_FUSED = 1
ST_GATED = 2
ST_INIT = 3
ST_EMPTY = 4  # no finite value left to fuse

# per-measurement flags for state-dependent adjustments applied at correction time
FLAG_TWIST_LEVER = 1  # linear velocity += r x omega_state (sensor offset r in the body frame)
FLAG_ACC_GRAVITY_FROM_STATE = 2  # acceleration -= R(state rpy)^T (0, 0, g) (IMU without orientation)
FLAG_ACC_CENTRIPETAL = 4  # acceleration -= omega x (omega x r)

PI = np.pi
TAU = 2.0 * np.pi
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


@njit(cache=True)
def clamp_rotation(a: float) -> float:
    """Wrap an angle into [-pi, pi] the way robot_localization's clampRotation does."""
    while a > PI:
        a -= TAU
    while a < -PI:
        a += TAU
    return a


@njit(cache=True)
def wrap_state_angles(x: np.ndarray) -> None:
    x[ROLL] = clamp_rotation(x[ROLL])
    x[PITCH] = clamp_rotation(x[PITCH])
    x[YAW] = clamp_rotation(x[YAW])


@njit(cache=True)
def fill_transfer(x: np.ndarray, dt: float, A: np.ndarray) -> None:
    """The transfer function A(x, dt) of ekf.cpp (x_next = A x). A must start as (or stay) identity elsewhere."""
    _transfer(
        np.sin(x[ROLL]), np.cos(x[ROLL]), np.sin(x[PITCH]), np.cos(x[PITCH]), np.sin(x[YAW]), np.cos(x[YAW]), dt, A
    )


@njit(cache=True)
def _transfer(sr: float, cr: float, sp: float, cp: float, sy: float, cy: float, dt: float, A: np.ndarray) -> None:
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


@njit(cache=True)
def fill_jacobian(x: np.ndarray, dt: float, A: np.ndarray, J: np.ndarray, ros_jacobian: bool = False) -> None:
    """The analytic Jacobian of A(x, dt) x as ekf.cpp builds it (A filled first by fill_transfer).

    ekf.cpp has one sign defect, in d(yaw)/d(pitch): it writes -cos(r) tan(p)/cos(p) vyaw where the
    derivative of cos(r)/cos(p) vyaw is +cos(r) tan(p)/cos(p) vyaw. The correct term is the default;
    `ros_jacobian=True` reproduces robot_localization's (EkfConfig.jacobian = "ros").
    """
    _jacobian(
        x, np.sin(x[ROLL]), np.cos(x[ROLL]), np.sin(x[PITCH]), np.cos(x[PITCH]), np.sin(x[YAW]), np.cos(x[YAW]),
        dt, A, J, ros_jacobian,
    )  # fmt: skip


@njit(cache=True)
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


def typed_lists(*arrays_per_stream: list[np.ndarray]) -> tuple:
    """numba typed Lists of per-stream arrays, the form run_ops takes its measurement data in."""
    from numba.typed import List

    out = []
    for arrays in arrays_per_stream:
        lst = List()
        for a in arrays:
            lst.append(a)
        out.append(lst)
    return tuple(out)


def make_work() -> tuple[np.ndarray, ...]:
    """Preallocated work arrays for predict/correct (one set per filter)."""
    return _new_work()


@njit(cache=True)
def _new_work() -> tuple[np.ndarray, ...]:
    n = STATE_SIZE
    return (
        np.eye(n),  # 0: A (transfer function)
        np.zeros((n, n)),  # 1: J (Jacobian)
        np.zeros((n, n)),  # 2: J P / M = (I - K H) P
        np.zeros((n, n)),  # 3: (J P)^T / S, then S^-1 in rows
        np.zeros((n, n)),  # 4: K^T (k x 15) / inverse
        np.zeros((n, n)),  # 5: rows: index, innovation, state scratch
        np.zeros((n, n)),  # 6: S kept
        np.zeros((n, n)),  # 7: D^T = (M H^T - K R)^T (k x 15)
        np.zeros((n, n)),  # 8: S^-1
    )


@njit(cache=True)
def predict(
    x: np.ndarray,
    P: np.ndarray,
    dt: float,
    Q: np.ndarray,
    dynamic_q: bool,
    work: tuple[np.ndarray, ...],
    ros_jacobian: bool = False,
) -> None:
    """ekf.cpp predict(): x = A(x) x, angles wrapped, P = J P J^T + dt Q (Q scaled by |v|^2 if dynamic)."""
    n = STATE_SIZE
    A = work[0]
    J = work[1]
    JP = work[2]
    xt = work[5][2]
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
    # state: x = A x over the structural nonzeros (A's lie within J's pattern)
    pat = JAC_PATTERN
    for i in range(n):
        s = 0.0
        for a in range(pat[i, 0]):
            k = pat[i, 1 + a]
            s += A[i, k] * x[k]
        xt[i] = s
    for i in range(n):
        x[i] = xt[i]
    wrap_state_angles(x)
    # JP = J P, rows as sparse combinations of P's rows
    for i in range(n):
        for j in range(n):
            JP[i, j] = 0.0
        for a in range(pat[i, 0]):
            k = pat[i, 1 + a]
            f = J[i, k]
            for j in range(n):
                JP[i, j] += f * P[k, j]
    # P = (J P) J^T over J's structural nonzeros
    for i in range(n):  # upper triangle only
        for j in range(i, n):
            s = 0.0
            for a in range(pat[j, 0]):
                k = pat[j, 1 + a]
                s += JP[i, k] * J[j, k]
            P[i, j] = s
    # + dt Q, and exact symmetry (upper triangle mirrored)
    for i in range(n):
        for j in range(i, n):
            q = Q[i, j]
            if dynamic_q and i < VX and j < VX:
                q = q * vnorm2
            v = P[i, j] + dt * q
            P[i, j] = v
            P[j, i] = v


@njit(cache=True)
def _rcov(cov6: np.ndarray, off: int, dex: np.ndarray, i: int, j: int) -> float:
    """Entry (i, j) of a measurement's 15x15 covariance stored as a 6x6 block at `off` plus a diagonal."""
    if i >= off and i < off + 6 and j >= off and j < off + 6:
        return cov6[i - off, j - off]
    if i == j:
        return dex[i]
    return 0.0


@njit(cache=True)
def _invert_inplace(S: np.ndarray, inv: np.ndarray, n: int) -> bool:
    """Gauss-Jordan inverse of S[:n, :n] (destroyed) into inv[:n, :n], partial pivoting."""
    for i in range(n):
        for j in range(n):
            inv[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        best = abs(S[c, c])
        for r in range(c + 1, n):
            v = abs(S[r, c])
            if v > best:
                best = v
                p = r
        if best == 0.0 or not np.isfinite(best):
            return False
        if p != c:
            for j in range(n):
                t = S[c, j]
                S[c, j] = S[p, j]
                S[p, j] = t
                t = inv[c, j]
                inv[c, j] = inv[p, j]
                inv[p, j] = t
        d = 1.0 / S[c, c]
        for j in range(n):
            S[c, j] *= d
            inv[c, j] *= d
        for r in range(n):
            if r != c:
                f = S[r, c]
                if f != 0.0:
                    for j in range(n):
                        S[r, j] -= f * S[c, j]
                        inv[r, j] -= f * inv[c, j]
    return True


@njit(cache=True)
def correct(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    mask: np.ndarray,
    cov6: np.ndarray,
    off: int,
    dex: np.ndarray,
    threshold: float,
    work: tuple[np.ndarray, ...],
    innov_out: np.ndarray,
) -> tuple[int, float]:
    """ekf.cpp correct(): subset update with Joseph form; returns (status, squared Mahalanobis distance).

    Entries selected by `mask` whose value is NaN/inf are left out. The measurement covariance diagonal
    is made positive and clamped to >= 1e-9. The innovation's angles are wrapped. A measurement whose
    squared Mahalanobis distance is >= threshold^2 is rejected whole (status ST_GATED, state untouched).
    `innov_out` (15,) receives the innovation, NaN where unused. The covariance update is the Joseph
    form (I - KH) P (I - KH)^T + K R K^T, evaluated as M - (M H^T - K R) K^T with M = (I - KH) P
    and M H^T - K R = P H^T - K S.
    """
    n = STATE_SIZE
    M = work[2]
    S = work[3]
    Kt = work[4]  # K^T: k x 15
    sc = work[5]
    Rs = work[6]  # S = H P H^T + R, kept
    D = work[7]
    Si = work[8]
    idxf = sc[0]
    inn = sc[1]
    for i in range(n):
        innov_out[i] = np.nan
    k = 0
    for i in range(n):
        if mask[i] and np.isfinite(z[i]):
            idxf[k] = i
            k += 1
    if k == 0:
        return ST_EMPTY, 0.0
    # S = H P H^T + R (R's diagonal made positive and clamped)
    for a in range(k):
        ia = int(idxf[a])
        for b in range(k):
            ib = int(idxf[b])
            r = _rcov(cov6, off, dex, ia, ib)
            if a == b:
                if r < 0.0:
                    r = -r
                if r < 1e-9:
                    r = 1e-9
            S[a, b] = P[ia, ib] + r
            Rs[a, b] = S[a, b]  # kept: the inversion destroys S
    ok = _invert_inplace(S, Si, k)
    if not ok:
        return ST_EMPTY, np.nan
    # K^T = S^-1 H P  (rows: combinations of P's rows idx)
    for b in range(k):
        for j in range(n):
            Kt[b, j] = 0.0
        for a in range(k):
            f = Si[b, a]
            ra = int(idxf[a])
            for j in range(n):
                Kt[b, j] += f * P[ra, j]
    # innovation with wrapped angles
    for a in range(k):
        ia = int(idxf[a])
        v = z[ia] - x[ia]
        if ia == ROLL or ia == PITCH or ia == YAW:
            while v < -PI:
                v += TAU
            while v > PI:
                v -= TAU
        inn[a] = v
        innov_out[ia] = v
    # squared Mahalanobis distance
    d2 = 0.0
    for a in range(k):
        s = 0.0
        for b in range(k):
            s += Si[a, b] * inn[b]
        d2 += inn[a] * s
    if d2 >= threshold * threshold:
        return ST_GATED, d2
    # x += K innovation
    for a in range(k):
        f = inn[a]
        for i in range(n):
            x[i] += Kt[a, i] * f
    # M = (I - K H) P = P - K (H P): its upper triangle, and its columns idx (for D)
    for i in range(n):
        for j in range(i, n):
            M[i, j] = P[i, j]
        for a in range(k):
            f = Kt[a, i]
            ra = int(idxf[a])
            for j in range(i, n):
                M[i, j] -= f * P[ra, j]
    # D = M H^T - K R = P H^T - K (H P H^T + R) = P H^T - K S, stored transposed (k x 15):
    # D^T[b, :] = P[idx_b, :] - sum_a S[a, b] K^T[a, :]
    for b in range(k):
        rb = int(idxf[b])
        for j in range(n):
            D[b, j] = P[rb, j]
        for a in range(k):
            f = Rs[a, b]
            for j in range(n):
                D[b, j] -= f * Kt[a, j]
    # P = M - D K^T (upper triangle), then exact symmetry
    for i in range(n):
        for j in range(i, n):
            P[i, j] = M[i, j]
        for b in range(k):
            f = D[b, i]
            for j in range(i, n):
                P[i, j] -= f * Kt[b, j]
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    wrap_state_angles(x)
    return ST_FUSED, d2


@njit(cache=True)
def _adjust(z: np.ndarray, x: np.ndarray, flags: int, r: np.ndarray, g: float) -> None:
    """State-dependent parts of the sensor models, applied at correction time."""
    wx = x[VROLL]
    wy = x[VPITCH]
    wz = x[VYAW]
    if flags & FLAG_TWIST_LEVER:
        # v_body = R v_sensor + r x omega  (robot_localization's prepareTwist)
        z[VX] += r[1] * wz - r[2] * wy
        z[VY] += r[2] * wx - r[0] * wz
        z[VZ] += r[0] * wy - r[1] * wx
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
        c0 = wy * r[2] - wz * r[1]
        c1 = wz * r[0] - wx * r[2]
        c2 = wx * r[1] - wy * r[0]
        z[AX] -= wy * c2 - wz * c1
        z[AY] -= wz * c0 - wx * c2
        z[AZ] -= wx * c1 - wy * c0


@njit(cache=True, nogil=True)
def run_ops(
    op_code: np.ndarray,
    op_arg: np.ndarray,
    op_t: np.ndarray,
    t_ns: np.ndarray,
    z_l,
    mask_l,
    cov_l,
    flags_l,
    stream_all: np.ndarray,
    row_all: np.ndarray,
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

    Measurement m is row r = row_all[m] of stream s = stream_all[m], stamped t_ns[m]. The streams' arrays
    come as numba typed Lists (no concatenated copies): values z_l[s][r] (15,), update mask mask_l[s][r],
    6x6 covariance block cov_l[s][r], state-dependent adjustment flags flags_l[s][r]. Per stream s:
    block offset off_s[s], diagonal outside the block dex_s[s], sensor lever arm lever_s[s], gate
    thresh_s[s] (sigmas).

    OP_PROCESS i: robot_localization's processMeasurement (first one initializes; predict only when the
    stamp is newer than the last measurement; last measurement time advances only forward).
    Compiled with nogil: independent filters can run in threads.
    OP_PREDICT_TO t: predict to t and set the last measurement time to t (predict_to_current_time /
    sensor_timeout). OP_SAVE/OP_RESTORE id: filter-state history (ring of n_slots). OP_PUBLISH row: copy
    stamp, state and the pose/twist covariance blocks to the outputs.
    """
    x = x0.copy()
    P = P0.copy()
    work = _new_work()
    z = np.zeros(15)
    ns = max(n_slots, 1)
    h_x = np.zeros((ns, 15))
    h_P = np.zeros((ns, 15, 15))
    h_t = np.zeros(ns, dtype=np.int64)
    h_init = np.zeros(ns, dtype=np.bool_)
    initialized = False
    last_t = np.int64(0)
    n_pub = 0
    for o in range(op_code.shape[0]):
        code = op_code[o]
        if code == OP_PROCESS:
            m = op_arg[o]
            sid = stream_all[m]
            r = row_all[m]
            tm = t_ns[m]
            zr = z_l[sid]
            mk = mask_l[sid][r]
            cv = cov_l[sid][r]
            fl = flags_l[sid][r]
            for i in range(15):
                z[i] = zr[r, i]
            if not initialized:
                _adjust(z, x, fl, lever_s[sid], gravity)
                if two_d:
                    z[Z] = 0.0
                    z[ROLL] = 0.0
                    z[PITCH] = 0.0
                    z[VZ] = 0.0
                    z[VROLL] = 0.0
                    z[VPITCH] = 0.0
                    z[AZ] = 0.0
                off = off_s[sid]
                for i in range(15):
                    if mk[i] and np.isfinite(z[i]):
                        x[i] = z[i]
                for i in range(15):
                    if mk[i] and np.isfinite(z[i]):
                        for j in range(15):
                            if mk[j] and np.isfinite(z[j]):
                                P[i, j] = _rcov(cv, off, dex_s[sid], i, j)
                initialized = True
                last_t = tm
                d_status[m] = ST_INIT
                d_nis[m] = 0.0
                for i in range(15):
                    d_innov[m, i] = np.nan
            else:
                delta = tm - last_t
                if delta > 0:
                    predict(x, P, delta * NS, Q, dynamic_q, work, ros_jacobian)
                _adjust(z, x, fl, lever_s[sid], gravity)
                if two_d:
                    z[Z] = 0.0
                    z[ROLL] = 0.0
                    z[PITCH] = 0.0
                    z[VZ] = 0.0
                    z[VROLL] = 0.0
                    z[VPITCH] = 0.0
                    z[AZ] = 0.0
                st, d2 = correct(x, P, z, mk, cv, off_s[sid], dex_s[sid], thresh_s[sid], work, d_innov[m])
                d_status[m] = st
                d_nis[m] = d2
                if delta >= 0:
                    last_t = tm
        elif code == OP_PREDICT_TO:
            if initialized:
                dt = op_t[o] - last_t
                if dt != 0:
                    predict(x, P, dt * NS, Q, dynamic_q, work, ros_jacobian)
                last_t = op_t[o]
        elif code == OP_SAVE:
            s = op_arg[o] % ns
            for i in range(15):
                h_x[s, i] = x[i]
                for j in range(15):
                    h_P[s, i, j] = P[i, j]
            h_t[s] = last_t
            h_init[s] = initialized
        elif code == OP_RESTORE:
            s = op_arg[o] % ns
            for i in range(15):
                x[i] = h_x[s, i]
                for j in range(15):
                    P[i, j] = h_P[s, i, j]
            last_t = h_t[s]
            initialized = h_init[s]
        elif code == OP_PUBLISH:
            if initialized:
                r = n_pub
                out_t[r] = last_t
                for i in range(15):
                    out_x[r, i] = x[i]
                for i in range(6):
                    for j in range(6):
                        out_pose_cov[r, i, j] = P[i, j]
                        out_twist_cov[r, i, j] = P[6 + i, 6 + j]
                n_pub += 1
    return n_pub
