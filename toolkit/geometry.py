"""Vectorized rigid-body geometry: quaternions (x, y, z, w), rotation matrices, roll-pitch-yaw,
SE(3) composition, NED/FRD <-> ENU/FLU and geodetic <-> local tangent plane.

Every function takes arrays with any leading shape (..., 4), (..., 3) or (..., 3, 3) and works
on all rows at once; there are no per-pose Python loops here.
"""

from __future__ import annotations

import numpy as np

# --------------------------------------------------------------------------- angles


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles (rad) to (-pi, pi], as robot_localization does."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


# --------------------------------------------------------------------------- quaternions


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with w >= 0 (a canonical sign, so equal rotations compare equal)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a), both (x, y, z, w)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:4]], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz),
            2 * (xy - wz),
            2 * (xz + wy),
            2 * (xy + wz),
            1 - 2 * (xx + zz),
            2 * (yz - wx),
            2 * (xz - wy),
            2 * (yz + wx),
            1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape((*q.shape[:-1], 3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) from rotation matrices, numerically stable on every branch."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd's method: pick the largest of w, x, y, z to divide by.
    cands = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cands, axis=1)
    rows = np.arange(len(k))
    s = np.sqrt(np.maximum(1.0 + 2.0 * cands[rows, k] - tr, 1e-300)) * 2.0
    d0, d1, d2 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    xy, xz, yz = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    zero = np.zeros_like(tr)
    # s (x, y, z, w) on the branch of each largest component (w, x, y, z), that one itself s^2 / 4 (set below)
    branches = np.stack([[d0, d1, d2, zero], [zero, xy, xz, d0], [xy, zero, yz, d1], [xz, yz, zero, d2]])
    q = branches[k, :, rows] / s[:, None]
    q[rows, np.array([3, 0, 1, 2])[k]] = 0.25 * s
    return quat_normalize(q).reshape((*shape, 4))


def quat_from_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Quaternions of R = Rz(yaw) Ry(pitch) Rx(roll) (ROS tf's fixed-axis roll, pitch, yaw)."""
    roll, pitch, yaw = np.broadcast_arrays(
        np.asarray(roll, np.float64), np.asarray(pitch, np.float64), np.asarray(yaw, np.float64)
    )
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def rpy_from_quat(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) (..., 3) of unit quaternions, inverse of `quat_from_rpy`."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of unit quaternions."""
    return rpy_from_quat(q)[..., 2]


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Quaternions of rotations about z by `yaw` (rad)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def quat_from_rotvec(rv: np.ndarray) -> np.ndarray:
    """Quaternions from rotation vectors (axis * angle, rad)."""
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = angle / 2
    # sin(half)/angle -> 1/2 as angle -> 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([rv * k, np.cos(half)], axis=-1)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of unit quaternions."""
    q = np.asarray(q, dtype=np.float64)
    s = np.linalg.norm(q[..., :3], axis=-1)
    return 2.0 * np.arctan2(s, np.abs(q[..., 3]))


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation from q0 (alpha = 0) to q1 (alpha = 1), rowwise."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def interpolate_pose(
    t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, i0: np.ndarray, i1: np.ndarray, t_query_ns: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of a sampled trajectory (stamps t_ns, positions p, quaternions q) at query stamps, each between
    its samples i0 and i1: linear position, slerp orientation; alpha = 0 where the two share a stamp. The
    caller picks the bracketing samples (its own rule for exact stamps and ends)."""
    t0 = t_ns[i0]
    span = (t_ns[i1] - t0).astype(np.float64)
    alpha = np.where(span > 0, (t_query_ns - t0).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
    p0 = p[i0]
    return p0 + alpha[:, None] * (p[i1] - p0), slerp(q[i0], q[i1], alpha)


# --------------------------------------------------------------------------- SE(3)


def compose(p_a: np.ndarray, q_a: np.ndarray, p_b: np.ndarray, q_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_a * T_b for poses given as (position, quaternion)."""
    return p_a + quat_rotate(q_a, p_b), quat_multiply(q_a, q_b)


def invert(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T^-1 for poses given as (position, quaternion)."""
    qi = quat_conjugate(q)
    return -quat_rotate(qi, p), qi


def relative(p_a: np.ndarray, q_a: np.ndarray, p_b: np.ndarray, q_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_a^-1 * T_b: pose b expressed in the frame of pose a."""
    pi, qi = invert(p_a, q_a)
    return compose(pi, qi, p_b, q_b)


# --------------------------------------------------------------------------- NED/FRD <-> ENU/FLU (REP-103)

# Coordinates of a vector: ENU = C NED (x north -> y, y east -> x, z down -> -z); C = C^T = C^-1,
# a proper rotation (180 deg about (1, 1, 0)/sqrt 2), Q_NED_TO_ENU as a quaternion.
# Body axes: FLU = D @ FRD (180 deg about x); D = D^T = D^-1.
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
Q_NED_TO_ENU = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])
Q_FRD_TO_FLU = np.array([1.0, 0.0, 0.0, 0.0])


def ned_to_enu_vector(v: np.ndarray) -> np.ndarray:
    """World-frame vectors (positions, world velocities) from NED to ENU; also the inverse."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def frd_to_flu_vector(v: np.ndarray) -> np.ndarray:
    """Body-frame vectors (body velocity, angular rate, specific force) FRD to FLU; also the inverse."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def ned_frd_to_enu_flu_quat(q: np.ndarray) -> np.ndarray:
    """Orientation of an FRD body in a NED world -> orientation of the FLU body in the ENU world.

    R_enu_flu = C R_ned_frd D; yaw_enu = pi/2 - yaw_ned for a level vehicle. Self-inverse.
    """
    q = np.asarray(q, dtype=np.float64)
    return quat_multiply(
        quat_multiply(np.broadcast_to(Q_NED_TO_ENU, q.shape), q), np.broadcast_to(Q_FRD_TO_FLU, q.shape)
    )


def rotate_covariance6(cov: np.ndarray, r: np.ndarray) -> np.ndarray:
    """6x6 covariances (position, rotation) re-expressed in axes rotated by the 3x3 matrix `r`."""
    big = np.zeros((*r.shape[:-2], 6, 6))
    big[..., :3, :3] = r
    big[..., 3:, 3:] = r
    return big @ cov @ np.swapaxes(big, -1, -2)


# --------------------------------------------------------------------------- geodetic <-> local tangent plane (WGS84)

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def _geodetic_to_ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + alt_m) * np.cos(lat) * np.cos(lon),
            (n + alt_m) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + alt_m) * np.sin(lat),
        ],
        axis=-1,
    )


def _ecef_to_enu_matrix(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    lat, lon = np.radians(lat0_deg), np.radians(lon0_deg)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def geodetic_to_enu(
    lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray, lat0_deg: float, lon0_deg: float, alt0_m: float = 0.0
) -> np.ndarray:
    """Exact WGS84 geodetic -> local ENU (m) about the origin (lat0, lon0, alt0)."""
    lat_deg, lon_deg, alt_m = np.broadcast_arrays(
        np.asarray(lat_deg, np.float64), np.asarray(lon_deg, np.float64), np.asarray(alt_m, np.float64)
    )
    d = _geodetic_to_ecef(lat_deg, lon_deg, alt_m) - _geodetic_to_ecef(
        np.float64(lat0_deg), np.float64(lon0_deg), np.float64(alt0_m)
    )
    return d @ _ecef_to_enu_matrix(lat0_deg, lon0_deg).T


def enu_to_geodetic(enu: np.ndarray, lat0_deg: float, lon0_deg: float, alt0_m: float = 0.0) -> np.ndarray:
    """Exact inverse of `geodetic_to_enu`: (..., 3) ENU -> (..., 3) (lat_deg, lon_deg, alt_m)."""
    enu = np.asarray(enu, dtype=np.float64)
    ecef = enu @ _ecef_to_enu_matrix(lat0_deg, lon0_deg) + _geodetic_to_ecef(
        np.float64(lat0_deg), np.float64(lon0_deg), np.float64(alt0_m)
    )
    x, y, z = np.moveaxis(ecef, -1, 0)
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    lat = np.arctan2(z, r * (1.0 - WGS84_E2))
    for _ in range(6):  # fixed-point iteration converges to < 1e-12 rad from this start
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        alt = r / np.cos(lat) - n
        lat = np.arctan2(z, r * (1.0 - WGS84_E2 * n / (n + alt)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    alt = r / np.cos(lat) - n
    return np.stack([np.degrees(lat), np.degrees(lon), alt], axis=-1)
