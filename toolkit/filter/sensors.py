"""Sensor inputs and their preprocessing into flat measurement arrays (vectorized numpy, no per-message loops).

Each robot_localization input becomes one or more *streams* (`pose0`; `odom0_pose` + `odom0_twist`;
`imu0_pose` + `imu0_twist` + `imu0_acceleration`), as robot_localization splits them. For every message
a stream yields a 15-vector of values, a 15-bool update mask and a 6x6 covariance block (at state offset
0, 6 or 12), plus per stream a 15-diagonal for entries outside the block (two_d_mode's forced entries):
exactly the inputs of robot_localization's Ekf::correct. Frames are handled like ros_filter.cpp's preparePose /
prepareTwist / prepareAcceleration, with static transforms instead of tf.

Differences from robot_localization (ROS 1, noetic), deliberate and documented:
- differential mode: robot_localization sets the velocity covariance to (C_k + C_k-1) * dt, which has
  the wrong units and shrinks as the rate rises; the correct first-order propagation of
  v = (p_k - p_k-1) / dt is R^T (C_k + C_k-1) R / dt^2 (R the previous pose's rotation, so the
  covariance is in the body frame the velocity is expressed in). That is the default here;
  `differential_covariance="ros"` restores robot_localization's formula.
- IMU orientation with a rotated mounting: the body attitude is R_world_imu R_body_imu^T (exact);
  robot_localization subtracts roll/pitch/yaw offsets and rotates roll/pitch by the mounting yaw, which
  agrees for the common mountings (yaw-only, upside-down) and is approximate for general ones. The mask
  and covariance are turned by the mounting yaw as robot_localization does.
- state-dependent terms (the twist lever arm r x omega, gravity from the state attitude for an IMU
  without orientation, the optional centripetal acceleration lever arm) are evaluated inside the
  compiled loop with the state at correction time, not at message arrival.
- acceleration lever arm: robot_localization ignores the IMU's offset for accelerations (a TODO in
  prepareAcceleration); here omega x (omega x r) is removed (EkfConfig.acceleration_lever_arm=False
  restores robot_localization). Angular acceleration is not in the state, so its term is left out.
- frames come from static transforms (EkfConfig.static_transforms, `--tf`, /tf_static) instead of tf;
  a pose in a frame other than world_frame is mapped through them (an error names a missing one).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.filter import kernel as K
from toolkit.trajectory import Trajectory

TWO_D_VARIANCE = 1e-6


# --------------------------------------------------------------------------- input series


@dataclass(frozen=True)
class TwistSeries:
    """geometry_msgs/TwistWithCovarianceStamped over time; `frame` is header.frame_id (the sensor frame)."""

    t_ns: np.ndarray
    linear: np.ndarray  # (N, 3) m/s
    angular: np.ndarray  # (N, 3) rad/s
    cov: np.ndarray | None = None  # (N, 6, 6)
    frame: str = ""
    log_t_ns: np.ndarray | None = None  # record (arrival) times; default: the stamps

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class ImuSeries:
    """sensor_msgs/Imu over time; covariances (N, 3, 3); a [0, 0] entry of -1 means 'not provided'."""

    t_ns: np.ndarray
    orientation: np.ndarray  # (N, 4) x, y, z, w
    orientation_cov: np.ndarray
    angular_velocity: np.ndarray  # (N, 3)
    angular_velocity_cov: np.ndarray
    linear_acceleration: np.ndarray  # (N, 3) specific force, m/s^2
    linear_acceleration_cov: np.ndarray
    frame: str = ""
    log_t_ns: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class OdometrySeries:
    """nav_msgs/Odometry over time: pose (frame = header.frame_id) and twist (frame = child_frame_id)."""

    pose: Trajectory
    twist: TwistSeries
    log_t_ns: np.ndarray | None = None

    @property
    def t_ns(self) -> np.ndarray:
        return self.pose.t_ns

    def __len__(self) -> int:
        return len(self.pose)


@dataclass(frozen=True)
class StaticTransform:
    """A fixed transform like static_transform_publisher's: the pose of `child` in `parent`."""

    parent: str
    child: str
    p: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @staticmethod
    def from_xyz_ypr(x: float, y: float, z: float, yaw: float, pitch: float, roll: float, parent: str, child: str):
        """static_transform_publisher argument order (x y z yaw pitch roll parent child; radians)."""
        q = geo.quat_from_rpy(roll, pitch, yaw)
        return StaticTransform(parent, child, (float(x), float(y), float(z)), tuple(float(v) for v in q))


class TransformTree:
    """Lookup of static transforms by frame names, chaining edges in either direction (like tf)."""

    def __init__(self, transforms: tuple[StaticTransform, ...] | list[StaticTransform] = ()) -> None:
        self._edges: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
        for tf in transforms:
            p = np.asarray(tf.p, float)
            q = np.asarray(tf.q, float)
            q = q / np.linalg.norm(q)
            self._edges.setdefault(tf.parent, []).append((tf.child, p, q))
            pi, qi = geo.invert(p, q)
            self._edges.setdefault(tf.child, []).append((tf.parent, pi, qi))

    def frames(self) -> list[str]:
        return sorted(self._edges)

    def lookup(self, target: str, source: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(p, q) of the `source` frame in `target` (maps source coordinates to target), or None."""
        if target == source:
            return np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
        seen = {target}
        todo = deque([(target, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))])
        while todo:
            frame, p, q = todo.popleft()
            for nxt, pe, qe in self._edges.get(frame, []):
                if nxt in seen:
                    continue
                pn, qn = geo.compose(p, q, pe, qe)
                if nxt == source:
                    return pn, qn
                seen.add(nxt)
                todo.append((nxt, pn, qn))
        return None


# --------------------------------------------------------------------------- streams


@dataclass
class Stream:
    """Preprocessed measurements of one robot_localization stream (e.g. `odom0_twist`)."""

    name: str
    input_name: str
    threshold: float
    t_ns: np.ndarray  # (n,) header stamps
    log_t_ns: np.ndarray  # (n,) arrival times
    msg_index: np.ndarray  # (n,) index of the source message in its input
    part: int  # order of this stream among its input's streams (pose 0, twist 1, acceleration 2)
    z: np.ndarray  # (n, 15)
    mask: np.ndarray  # (n, 15) bool
    cov6: np.ndarray  # (n, 6, 6), or (1, 6, 6): one block shared by every message (constant covariance)
    off: int  # state offset of the covariance block
    dex: np.ndarray  # (15,) diagonal entries outside the block (two_d_mode's forced variances)
    flags: np.ndarray  # (n,) int32
    lever: np.ndarray  # (3,) sensor offset in the body frame
    counts: dict[str, int] = field(default_factory=dict)  # old_stamp, nonfinite, ignored

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class Frames:
    world: str
    base_link: str
    tree: TransformTree
    two_d: bool = False
    gravity: float = 9.80665
    differential_covariance: str = "correct"  # or "ros"
    acceleration_lever_arm: bool = True


def accepted_in_arrival_order(t_ns: np.ndarray, log_t_ns: np.ndarray) -> np.ndarray:
    """robot_localization's per-topic check: a message stamped before the previous accepted one is ignored.

    Messages arrive in record-time order; a message is kept when its stamp >= every earlier stamp.
    Returns a bool mask in the input's order.
    """
    n = len(t_ns)
    if n == 0:
        return np.zeros(0, bool)
    if _is_sorted(log_t_ns):  # the usual case: the stable order is the identity
        ts = np.asarray(t_ns)
        prev_max = np.maximum.accumulate(np.concatenate([[np.iinfo(np.int64).min], ts[:-1]]))
        return ts >= prev_max
    order = np.argsort(log_t_ns, kind="stable")
    ts = t_ns[order]
    prev_max = np.maximum.accumulate(np.concatenate([[np.iinfo(np.int64).min], ts[:-1]]))
    ok = np.empty(n, bool)
    ok[order] = ts >= prev_max
    return ok


def _is_sorted(a: np.ndarray) -> bool:
    a = np.asarray(a)
    return len(a) < 2 or bool(np.all(a[1:] >= a[:-1]))


def _by_arrival(idx: np.ndarray, log_t: np.ndarray) -> np.ndarray:
    """idx stably sorted by log_t[idx] (idx itself when already in that order: no sort, no copy)."""
    key = log_t[idx]
    return idx if _is_sorted(key) else idx[np.argsort(key, kind="stable")]


def _mask_rows(r: np.ndarray, upd: np.ndarray) -> np.ndarray:
    """robot_localization's mask trick: rotate diag(update) and keep rows of length >= 1e-6."""
    m = r * upd.astype(float)[None, :]  # r @ diag(upd)
    return np.linalg.norm(m, axis=-1) >= 1e-6


def _rot6(r: np.ndarray) -> np.ndarray:
    big = np.zeros((*r.shape[:-2], 6, 6))
    big[..., :3, :3] = r
    big[..., 3:, 3:] = r
    return big


_SERIAL_GEMM_MNK = 1 << 17  # OpenBLAS runs a GEMM on the calling thread up to 4 * 65536 multiply-adds


def _rows_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for a tall a (M, K) and a small b (K, N), in row blocks small enough for OpenBLAS to run each
    on the calling thread. One big GEMM would wake its thread pool, whose threads spin against the other
    jobs of a busy machine (several times slower there). Every row's product is computed the same way
    whatever the blocking, so the result is bit-identical to a @ b."""
    a = np.asarray(a, float)
    m, k = a.shape
    step = max(1, _SERIAL_GEMM_MNK // max(1, k * b.shape[1]))
    if m <= step:
        return a @ b
    # blocks of equal size (never a one-row block: numpy would take a vector-matrix path for it)
    size = -(-m // -(-m // step))
    out = np.empty((m, b.shape[1]))
    for i in range(0, m, size):
        np.matmul(a[i : i + size], b, out=out[i : i + size])
    return out


def _rotate_stack(r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """r @ c[i] @ r.T for a stack c (n, k, k) and one matrix r, as two large GEMMs (no batched matmul)."""
    c = np.asarray(c, float)
    if np.array_equal(r, np.eye(len(r))):
        return c.copy()
    n, k, _ = c.shape
    tmp = _rows_matmul(c.reshape(n * k, k), r.T).reshape(n, k, k)  # c r^T
    return np.ascontiguousarray(
        _rows_matmul(np.swapaxes(tmp, 1, 2).reshape(n * k, k), r.T).reshape(n, k, k).swapaxes(1, 2)
    )


def _yaw_matrix(q: np.ndarray) -> np.ndarray:
    yaw = geo.yaw_from_quat(q)
    return geo.quat_to_matrix(geo.quat_from_yaw(yaw))


def _clean_quat(q: np.ndarray) -> np.ndarray:
    """All-zero quaternions become identity (robot_localization's 'bad quaternion' rule); others normalized."""
    q = np.array(q, dtype=float, copy=True)
    n = np.linalg.norm(q, axis=1)
    if np.all(n > 0.0) and np.all(np.isfinite(n)):  # the usual case: no masks, no fancy-index copies
        q /= n[:, None]
        return q
    bad = (n == 0.0) | ~np.isfinite(n)
    zero = n == 0.0
    q[zero] = (0.0, 0.0, 0.0, 1.0)
    ok = ~bad
    q[ok] = q[ok] / n[ok, None]
    return q


def _finish(
    name: str,
    input_name: str,
    threshold: float,
    t: np.ndarray,
    log_t: np.ndarray,
    idx: np.ndarray,
    part: int,
    z: np.ndarray,
    mask: np.ndarray,
    cov6: np.ndarray,
    off: int,
    frames: Frames,
    counts: dict[str, int],
    flags: np.ndarray | None = None,
    lever: np.ndarray | None = None,
) -> Stream:
    """The Stream of prepared measurements: two_d_mode's forced entries set, non-finite entries dropped from
    the update (counted); flags none and lever zero unless given."""
    n = len(t)
    dex = np.zeros(15)
    if frames.two_d:
        z[:, list(K.TWO_D_FORCED)] = 0.0
        mask[:, list(K.TWO_D_FORCED)] = True
        for s in K.TWO_D_FORCED:
            if off <= s < off + 6:
                cov6[:, s - off, s - off] = TWO_D_VARIANCE
            else:
                dex[s] = TWO_D_VARIANCE
    # NaN / inf: drop the affected entries from the update, count the messages
    nonfinite = np.zeros(n, bool)
    fin_cov = np.isfinite(cov6)
    if not fin_cov.all():
        cov6 = np.where(fin_cov, cov6, 0.0)
    fin = np.isfinite(z)
    if not fin.all() or not fin_cov.all():
        var_ok = np.ones((n, 15), bool)
        blk = min(6, 15 - off)
        var_ok[:, off : off + blk] = np.diagonal(fin_cov, axis1=1, axis2=2)[:, :blk]
        bad = mask & (~fin | ~var_ok)
        nonfinite = bad.any(axis=1)
        mask = mask & ~bad
    counts = dict(counts)
    counts["nonfinite"] = counts.get("nonfinite", 0) + int(nonfinite.sum())
    return Stream(
        name=name,
        input_name=input_name,
        threshold=float(threshold),
        t_ns=np.asarray(t, np.int64),
        log_t_ns=np.asarray(log_t, np.int64),
        msg_index=np.asarray(idx, np.int64),
        part=part,
        z=np.ascontiguousarray(z, float),
        mask=np.ascontiguousarray(mask, bool),
        cov6=np.ascontiguousarray(cov6, float),
        off=off,
        dex=dex,
        flags=np.zeros(n, np.int32) if flags is None else np.asarray(flags, np.int32),
        lever=np.zeros(3) if lever is None else np.asarray(lever, float),
        counts=counts,
    )


def _lookup(frames: Frames, target: str, source: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    if source in ("", target):
        return np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
    found = frames.tree.lookup(target, source)
    if found is None:
        known = ", ".join(frames.tree.frames()) or "none"
        raise InputError(
            f"{what}: no transform from frame {source!r} to {target!r}; give one with --tf "
            f"'x y z yaw pitch roll {target} {source}' (static frames known: {known})"
        )
    return found


def _pose_part(
    name: str,
    sensor,
    part: int,
    t: np.ndarray,
    log_t: np.ndarray,
    idx: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    cov: np.ndarray,
    msg_frame: str,
    upd: np.ndarray,
    threshold: float,
    frames: Frames,
    counts: dict[str, int],
    imu_mount: np.ndarray | None = None,
) -> Stream:
    """preparePose for the accepted messages `idx` of t, log_t (p, q, cov already taken; pose in `msg_frame`;
    IMU orientation when imu_mount is given)."""
    t, log_t = _take(t, idx), _take(log_t, idx)
    differential, relative = sensor.differential, sensor.relative
    n = len(t)
    q = _clean_quat(q)
    upd = np.asarray(upd, bool)
    p_tf, q_tf, r_mask = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), np.eye(3)  # mask and covariance rotation
    if imu_mount is not None:
        # body attitude from the IMU's: R_wb = R_wi R_bi^T; mask and covariance turned by the mounting yaw
        q = geo.quat_multiply(q, np.broadcast_to(geo.quat_conjugate(imu_mount), q.shape))
        r_mask = _yaw_matrix(imu_mount)
    elif not differential:
        p_tf, q_tf = _lookup(frames, frames.world, msg_frame, name)
        r_mask = geo.quat_to_matrix(q_tf)
    upd_pos = _mask_rows(r_mask, upd[0:3])
    upd_rot = _mask_rows(r_mask, upd[3:6])
    cov = _rotate_stack(_rot6(r_mask), cov)

    if differential:
        # consecutive accepted poses -> body-frame velocity (ros_filter.cpp 7a-7e); none from fewer than two
        pp, qp = p[:-1], q[:-1]
        dp, dq = geo.relative(pp, qp, p[1:], q[1:])
        dt = (t[1:] - t[:-1]).astype(float) * 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            v = dp / dt[:, None]
            w = geo.rpy_from_quat(dq) / dt[:, None]
            if frames.differential_covariance == "ros":
                cov6 = (cov[1:] + cov[:-1]) * dt[:, None, None]
            else:
                rb = _rot6(np.swapaxes(geo.quat_to_matrix(qp), -1, -2))
                cov6 = rb @ (cov[1:] + cov[:-1]) @ np.swapaxes(rb, -1, -2) / (dt * dt)[:, None, None]
        z = np.zeros((len(dt), 15))
        z[:, 6:9] = v
        z[:, 9:12] = w
        mask = np.zeros((len(dt), 15), bool)
        mask[:, 6:9] = upd_pos
        mask[:, 9:12] = upd_rot
        return _finish(name, sensor.name, threshold, t[1:], log_t[1:], idx[1:], part, z, mask, cov6, 6, frames, counts)

    if relative and n:
        p, q = geo.relative(np.broadcast_to(p[0], p.shape), np.broadcast_to(q[0], q.shape), p, q)
    if imu_mount is None:
        p, q = geo.compose(np.broadcast_to(p_tf, p.shape), np.broadcast_to(q_tf, q.shape), p, q)
    z = np.zeros((n, 15))
    z[:, 0:3] = p
    z[:, 3:6] = geo.rpy_from_quat(q)
    mask = np.zeros((n, 15), bool)
    mask[:, 0:3] = upd_pos
    mask[:, 3:6] = upd_rot
    return _finish(name, sensor.name, threshold, t, log_t, idx, part, z, mask, cov, 0, frames, counts)


def _twist_part(
    name: str,
    sensor,
    part: int,
    t: np.ndarray,
    log_t: np.ndarray,
    idx: np.ndarray,
    lin: np.ndarray,
    ang: np.ndarray,
    cov: np.ndarray,
    msg_frame: str,
    upd: np.ndarray,
    threshold: float,
    frames: Frames,
    counts: dict[str, int],
) -> Stream:
    """prepareTwist for the accepted messages `idx` of t, log_t (lin, ang, cov already taken): rotate into
    base_link; lever arm r x omega added at correction time."""
    t, log_t = _take(t, idx), _take(log_t, idx)
    n = len(t)
    p_tf, q_tf = _lookup(frames, frames.base_link, msg_frame, name)
    r = geo.quat_to_matrix(q_tf)
    upd = np.asarray(upd, bool)
    z = np.zeros((n, 15))
    z[:, 6:9] = _rows_matmul(lin, r.T)
    z[:, 9:12] = _rows_matmul(ang, r.T)
    mask = np.zeros((n, 15), bool)
    mask[:, 6:9] = _mask_rows(r, upd[6:9])
    mask[:, 9:12] = _mask_rows(r, upd[9:12])
    cov6 = _rotate_stack(_rot6(r), cov)
    lever = np.asarray(p_tf, float)
    flags = np.full(n, K.FLAG_TWIST_LEVER if np.any(lever != 0.0) else 0, np.int32)
    return _finish(name, sensor.name, threshold, t, log_t, idx, part, z, mask, cov6, 6, frames, counts, flags, lever)


def _log_times(series_log: np.ndarray | None, t: np.ndarray) -> np.ndarray:
    if series_log is None:
        return np.asarray(t, np.int64)
    lt = np.asarray(series_log, np.int64)
    if len(lt) != len(t):
        raise InputError(f"log times have {len(lt)} rows for {len(t)} messages")
    return lt


def _accepted(t: np.ndarray, series_log: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """(log_t, idx, counts) of an input stamped t: its arrival times, the indices of the messages robot_localization
    accepts in arrival order, and the counts of messages and of those it drops for an old stamp."""
    log_t = _log_times(series_log, t)
    ok = accepted_in_arrival_order(t, log_t)
    return log_t, _by_arrival(np.flatnonzero(ok), log_t), {"old_stamp": int((~ok).sum()), "messages": len(t)}


def _part_update(upd: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """The update vector restricted to state entries lo..hi-1 (pose 0-6, twist 6-12, acceleration 12-15)."""
    out = np.zeros(15, bool)
    out[lo:hi] = np.asarray(upd, bool)[lo:hi]
    return out


def _pose_input(
    name: str, sensor, part: int, threshold: float, pose: Trajectory, upd: np.ndarray, t, log_t, idx, frames, counts
) -> Stream:
    """The pose stream of a pose or odometry input (accepted messages `idx`)."""
    cov = pose.cov if pose.cov is not None else np.zeros((len(t), 6, 6))
    cov = _take(cov, idx) if sensor.differential else _take_cov(cov, idx)
    p, q = _take(pose.p, idx), _take(pose.q, idx)
    return _pose_part(name, sensor, part, t, log_t, idx, p, q, cov, pose.frame, upd, threshold, frames, counts)


def _twist_input(
    name: str, sensor, part: int, threshold: float, tw: TwistSeries, upd: np.ndarray, t, log_t, idx, frames, counts
) -> Stream:
    """The twist stream of a twist or odometry input (accepted messages `idx`)."""
    cov = _take_cov(tw.cov if tw.cov is not None else np.zeros((len(t), 6, 6)), idx)
    lin, ang = _take(np.asarray(tw.linear, float), idx), _take(np.asarray(tw.angular, float), idx)
    return _twist_part(name, sensor, part, t, log_t, idx, lin, ang, cov, tw.frame, upd, threshold, frames, counts)


def pose_streams(sensor, data: Trajectory, frames: Frames) -> list[Stream]:
    """A `poseN` input (PoseWithCovarianceStamped): one stream."""
    t = data.t_ns
    log_t, idx, counts = _accepted(t, data.log_t_ns)
    upd = _part_update(sensor.update_vector, 0, 6)
    return [_pose_input(sensor.name, sensor, 0, sensor.rejection_threshold, data, upd, t, log_t, idx, frames, counts)]


def twist_streams(sensor, data: TwistSeries, frames: Frames) -> list[Stream]:
    """A `twistN` input (TwistWithCovarianceStamped): one stream."""
    t = np.asarray(data.t_ns, np.int64)
    log_t, idx, counts = _accepted(t, data.log_t_ns)
    upd = _part_update(sensor.update_vector, 6, 12)
    return [_twist_input(sensor.name, sensor, 0, sensor.rejection_threshold, data, upd, t, log_t, idx, frames, counts)]


def odom_streams(sensor, data: OdometrySeries, frames: Frames) -> list[Stream]:
    """An `odomN` input: a pose stream (`NAME_pose`) and a twist stream (`NAME_twist`)."""
    t = data.pose.t_ns
    log_t, idx, counts = _accepted(t, data.log_t_ns if data.log_t_ns is not None else data.pose.log_t_ns)
    common = (t, log_t, idx, frames, counts)
    out = []
    pu = _part_update(sensor.update_vector, 0, 6)
    if pu.any():
        thr = _thr(sensor.pose_rejection_threshold, sensor.rejection_threshold)
        out.append(_pose_input(f"{sensor.name}_pose", sensor, 0, thr, data.pose, pu, *common))
    tu = _part_update(sensor.update_vector, 6, 12)
    if tu.any():
        thr = _thr(sensor.twist_rejection_threshold, sensor.rejection_threshold)
        out.append(_twist_input(f"{sensor.name}_twist", sensor, 1, thr, data.twist, tu, *common))
    return out


def _take_cov(c: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Covariances c[idx] (n, k, k); when every message of the input has the same one (typical of IMUs and
    wheel odometry), that one block only (1, k, k): rotating, checking and copying n equal blocks is
    skipped, and the kernel reads a constant stream's covariance from one block anyway."""
    c = np.asarray(c, float)
    if len(idx) > 1 and len(c) > 1:
        flat = c.reshape(len(c), -1)
        if flat.flags.c_contiguous and K._all_rows_equal(flat):
            return c[idx[:1]]
    return _take(c, idx)


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[idx] without the copy when idx is simply 0..n-1 (the usual case: every message accepted, in order)."""
    a = np.asarray(a)
    if len(idx) == len(a) and (len(idx) == 0 or (idx[0] == 0 and idx[-1] == len(a) - 1 and np.all(np.diff(idx) == 1))):
        return a
    return a[idx]


def _thr(specific: float | None, general: float) -> float:
    return float(general if specific is None else specific)


def _not_provided(cov3: np.ndarray) -> np.ndarray:
    return np.abs(cov3[:, 0, 0] + 1.0) < 1e-9


def imu_streams(sensor, data: ImuSeries, frames: Frames) -> list[Stream]:
    """An `imuN` input: orientation (`NAME_pose`), angular velocity (`NAME_twist`), linear acceleration."""
    upd = np.asarray(sensor.update_vector, bool)
    t = np.asarray(data.t_ns, np.int64)
    log_t = _log_times(data.log_t_ns, t)
    ok = accepted_in_arrival_order(t, log_t)
    n_old = int((~ok).sum())
    p_m, q_m = _lookup(frames, frames.base_link, data.frame, sensor.name)
    r_m = geo.quat_to_matrix(q_m)
    oc = np.asarray(data.orientation_cov, float).reshape(-1, 3, 3)
    wc = np.asarray(data.angular_velocity_cov, float).reshape(-1, 3, 3)
    ac = np.asarray(data.linear_acceleration_cov, float).reshape(-1, 3, 3)
    q_msg = _clean_quat(np.asarray(data.orientation, float).reshape(-1, 4))
    out = []

    def accepted(cov3: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
        """The accepted messages that provide this part (in arrival order), and the part's counts."""
        absent = _not_provided(cov3)
        counts = {"old_stamp": n_old, "ignored": int((ok & absent).sum()), "messages": len(t)}
        return _by_arrival(np.flatnonzero(ok & ~absent), log_t), counts

    pu = _part_update(upd, 0, 6)
    if pu.any():
        idx, counts = accepted(oc)
        c3 = _take(oc, idx) if sensor.differential else _take_cov(oc, idx)  # differential: every block
        cov = np.zeros((len(c3), 6, 6))
        cov[:, 3:, 3:] = c3
        thr = _thr(sensor.pose_rejection_threshold, sensor.rejection_threshold)
        p0, q = np.zeros((len(idx), 3)), _take(q_msg, idx)
        name = f"{sensor.name}_pose"
        out.append(_pose_part(name, sensor, 0, t, log_t, idx, p0, q, cov, data.frame, pu, thr, frames, counts, q_m))
    tu = _part_update(upd, 6, 12)
    if tu.any():
        idx, counts = accepted(wc)
        c3 = _take_cov(wc, idx)
        cov = np.zeros((len(c3), 6, 6))
        cov[:, 3:, 3:] = c3
        thr = _thr(sensor.twist_rejection_threshold, sensor.rejection_threshold)
        lin, ang = np.zeros((len(idx), 3)), _take(np.asarray(data.angular_velocity, float), idx)
        name = f"{sensor.name}_twist"
        out.append(_twist_part(name, sensor, 1, t, log_t, idx, lin, ang, cov, data.frame, tu, thr, frames, counts))
    au = _part_update(upd, 12, 15)
    if au.any():
        idx, counts = accepted(ac)
        acc = np.array(_take(np.asarray(data.linear_acceleration, float), idx))
        n = len(idx)
        flags = np.zeros(n, np.int32)
        if sensor.remove_gravitational_acceleration:
            no_orient = _not_provided(oc)[idx]
            # noetic: gravity removed in the IMU frame with the message's orientation, before rotating
            g_imu = geo.quat_rotate(geo.quat_conjugate(_take(q_msg, idx)), np.array([0.0, 0.0, frames.gravity]))
            acc = np.where(no_orient[:, None], acc, acc - g_imu)
            flags[no_orient] |= K.FLAG_ACC_GRAVITY_FROM_STATE
        z = np.zeros((n, 15))
        z[:, 12:15] = _rows_matmul(acc, r_m.T)
        mask = np.zeros((n, 15), bool)
        mask[:, 12:15] = _mask_rows(r_m, au[12:15])
        c3 = _rotate_stack(r_m, _take_cov(ac, idx))
        cov6 = np.zeros((len(c3), 6, 6))
        cov6[:, :3, :3] = c3
        lever = np.asarray(p_m, float)
        if frames.acceleration_lever_arm and np.any(lever != 0.0):
            flags |= K.FLAG_ACC_CENTRIPETAL
        thr = _thr(sensor.linear_acceleration_rejection_threshold, sensor.rejection_threshold)
        name, ti, li = f"{sensor.name}_acceleration", _take(t, idx), _take(log_t, idx)
        out.append(_finish(name, sensor.name, thr, ti, li, idx, 2, z, mask, cov6, 12, frames, counts, flags, lever))
    return out


def build_streams(sensors, inputs: dict, frames: Frames) -> list[Stream]:
    """Streams of every configured sensor; `inputs` maps sensor name to its series."""
    out: list[Stream] = []
    for s in sensors:
        if s.name not in inputs:
            have = ", ".join(sorted(inputs)) or "none"
            raise InputError(f"no input data for sensor {s.name!r} (inputs given: {have})")
        data = inputs[s.name]
        if s.kind == "pose":
            if not isinstance(data, Trajectory):
                raise InputError(f"sensor {s.name!r} is a pose input; give a Trajectory")
            out += pose_streams(s, data, frames)
        elif s.kind == "twist":
            out += twist_streams(s, data, frames)
        elif s.kind == "odom":
            if isinstance(data, Trajectory):
                data = OdometrySeries(pose=data, twist=_zero_twist(data))
            out += odom_streams(s, data, frames)
        elif s.kind == "imu":
            out += imu_streams(s, data, frames)
        else:
            raise InputError(f"sensor {s.name!r}: unknown kind {s.kind!r}")
    return out


def _zero_twist(traj: Trajectory) -> TwistSeries:
    n = len(traj)
    return TwistSeries(traj.t_ns, np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 6, 6)), traj.child_frame)
