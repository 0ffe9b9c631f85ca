"""Sensor and timing models of a Ford vehicle: what its bag records, given the ground truth.

- /pose_ground_truth, /tf: the true pose.
- /pose_raw: truth + first-order Gauss-Markov error (0.1 m per horizontal axis, 40 s correlation:
  calibrated to the paper's basic experiment, RAW_XY_GM_SIGMA_M) + centimetre white noise; attitude
  errors the same way (0.02 deg roll/pitch, 0.08-0.12 deg yaw). The follower's raw z is far noisier
  (the paper saw this on the real V2): decimetres of white and 5 s Gauss-Markov noise.
- /pose_localized (20 Hz): map-based localization, x, y, yaw corrected to centimetres; z, roll,
  pitch as the raw pose; stamped at scan time, recorded 30-80 ms later (processing).
- /velocity_raw: FRD body velocity + white noise (frame `body`).
- /imu (~180 Hz, frame `imu`, axes aligned with the body, origin at schema.IMU_LEVER_ARM_FRD_M):
  specific force (including gravity) and body rate at the lever arm, with constant biases and
  white noise that grows with speed (vibration); orientation = the raw attitude. No earth rate.
- /gps: the raw position as WGS84 geodetic through the map origin (altitude datum 0 m at the
  origin, since none is published), /gps_time: header.stamp host clock, time_ref GPS time.

Timing: topic groups share a nominal grid and drop pattern (200 Hz truth + tf, 200 Hz raw +
velocity, 180 Hz imu + gps + gps_time, 20 Hz localized), with 7-9 % of the intervals longer than
nominal (the real V2 /pose_ground_truth: 7.8 % of its intervals > 7.5 ms), i.e. about a tenth of
the messages dropped (mostly single, short bursts, rarely an outage of 50-200 ms); header stamps =
GPS time + the vehicle's constant host-clock offset + tens of microseconds of jitter (0.2 % of /gps_time stamps are
2-30 ms late, as a robust offset estimate must tolerate); record time = stamp + a sub-millisecond
latency (FIFO per topic, so record times never go backwards within a topic).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from toolkit.ford.scenario import PERIOD_NS, Scenario, VehicleTruth, ar1_filter
from toolkit.ford.schema import IMU_LEVER_ARM_FRD_M, ORIGIN_LAT_DEG, ORIGIN_LON_DEG
from toolkit.geometry import (
    enu_to_geodetic,
    ned_to_enu_vector,
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_rotate,
)

GRAVITY_MPS2 = 9.8032  # normal gravity at the map origin (42.29 N, ~180 m)
GPS_ORIGIN_ALT_M = 0.0  # geodetic altitude of the NED origin used for /gps
IMU_FRAME = "imu"
GPS_FRAME = "gps"
VELOCITY_FRAME = "body"
GPS_TIME_SOURCE = "gps"
IMU_RATE_HZ = 180.0
LOCALIZED_RATE_HZ = 20.0
# Horizontal Gauss-Markov error of /pose_raw (1-sigma per axis), calibrated to the paper's basic experiment:
# on the real V2, raw poses without added noise fused with 5 m / 5 deg perception gave a mean translation
# error of 0.127 m, so the real-time Applanix solution is accurate to about a decimetre.
RAW_XY_GM_SIGMA_M = (0.1, 0.1)
# Roll and pitch Gauss-Markov error of /pose_raw: a real-time POS LV class solution, a few hundredths of a
# degree. It matters beyond its size: relative raw-pose fusion anchors at the first raw pose, so its tilt
# turns the whole trajectory (z error growing with the distance driven).
RAW_RP_GM_SIGMA_RAD = (np.radians(0.02), np.radians(0.02))


@dataclass(frozen=True)
class NoiseModel:
    """Error parameters of one vehicle (1-sigma; per axis x, y, z or roll, pitch, yaw)."""

    raw_pos_gm_sigma_m: tuple[float, float, float]
    raw_pos_gm_tau_s: tuple[float, float, float]
    raw_pos_white_sigma_m: tuple[float, float, float]
    raw_att_gm_sigma_rad: tuple[float, float, float]
    raw_att_gm_tau_s: float
    raw_att_white_sigma_rad: float
    loc_xy_gm_sigma_m: float
    loc_xy_gm_tau_s: float
    loc_xy_white_sigma_m: float
    loc_yaw_sigma_rad: float
    vel_white_sigma_mps: float
    acc_bias_sigma_mps2: float
    acc_white_sigma_mps2: float  # at rest (engine idle); vibration adds acc_vib_per_mps per m/s of speed
    acc_vib_per_mps: float
    gyro_bias_sigma_rps: float
    gyro_white_sigma_rps: float
    gyro_vib_per_mps: float
    gap_fraction: tuple[float, float]  # range of the fraction of intervals with dropped messages, per topic group
    jitter_sigma_ns: float
    latency_min_ns: float
    latency_mean_ns: float
    localized_latency_ns: tuple[float, float]  # map matching: scan time stamp, published after processing

    @property
    def raw_gm_sigma(self) -> tuple[float, ...]:
        """The /pose_raw error's slowly varying (Gauss-Markov) part, per pose coordinate (x, y, z, roll, pitch,
        yaw; m and rad)."""
        return (*self.raw_pos_gm_sigma_m, *self.raw_att_gm_sigma_rad)

    @property
    def raw_white_sigma(self) -> tuple[float, ...]:
        """The /pose_raw error's white part, per pose coordinate (m and rad)."""
        return (*self.raw_pos_white_sigma_m, *(self.raw_att_white_sigma_rad,) * 3)


def noise_model(vehicle: int) -> NoiseModel:
    """V1 (smart) and V2 (follower) differ in the raw z (V2's is visibly noisy)."""
    deg = np.pi / 180.0
    common = dict(
        raw_att_gm_tau_s=60.0,
        raw_att_white_sigma_rad=0.005 * deg,
        loc_xy_gm_sigma_m=0.03,
        loc_xy_gm_tau_s=3.0,
        loc_xy_white_sigma_m=0.015,
        loc_yaw_sigma_rad=0.05 * deg,
        vel_white_sigma_mps=0.015,
        acc_bias_sigma_mps2=0.003,
        acc_white_sigma_mps2=0.03,
        acc_vib_per_mps=0.005,
        gyro_bias_sigma_rps=5e-5,
        gyro_white_sigma_rps=0.001,
        gyro_vib_per_mps=0.0002,
        gap_fraction=(0.07, 0.09),  # the real V2 /pose_ground_truth: 7.8 % of intervals > 7.5 ms
        jitter_sigma_ns=25_000.0,
        latency_min_ns=300_000.0,
        latency_mean_ns=700_000.0,
        localized_latency_ns=(30e6, 80e6),
    )
    if vehicle == 1:
        return NoiseModel(
            raw_pos_gm_sigma_m=(*RAW_XY_GM_SIGMA_M, 0.15),
            raw_pos_gm_tau_s=(40.0, 40.0, 60.0),
            raw_pos_white_sigma_m=(0.01, 0.01, 0.015),
            raw_att_gm_sigma_rad=(*RAW_RP_GM_SIGMA_RAD, 0.08 * deg),
            **common,
        )
    # V2's z: "very noisy and uncharacteristic of the sensor specifications" (paper, Results): mostly fast
    # noise (decimetres, white and a 5 s Gauss-Markov part) that a filter averages, not a slow offset
    return NoiseModel(
        raw_pos_gm_sigma_m=(*RAW_XY_GM_SIGMA_M, 0.25),
        raw_pos_gm_tau_s=(40.0, 40.0, 5.0),
        raw_pos_white_sigma_m=(0.012, 0.012, 0.30),
        raw_att_gm_sigma_rad=(*RAW_RP_GM_SIGMA_RAD, 0.12 * deg),
        **common,
    )


# --------------------------------------------------------------------------- streams


@dataclass(frozen=True)
class Timing:
    """Per message: header seq (nominal index), true GPS time, header stamp and record time (host clock), ns."""

    seq: np.ndarray
    t_gps_ns: np.ndarray
    stamp_ns: np.ndarray
    record_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.seq)


@dataclass(frozen=True)
class PoseStream:
    timing: Timing
    p_ned: np.ndarray
    q_ned: np.ndarray


@dataclass(frozen=True)
class VectorStream:
    timing: Timing
    v: np.ndarray


@dataclass(frozen=True)
class ImuStream:
    """Measured orientation, body rate and specific force (FRD, at the lever arm); the noise-free ones too."""

    timing: Timing
    q_ned: np.ndarray
    w_frd: np.ndarray
    f_frd: np.ndarray
    w_true: np.ndarray
    f_true: np.ndarray
    orientation_cov: np.ndarray  # (9,) row-major, the same for every message
    w_cov: np.ndarray
    f_cov: np.ndarray


@dataclass(frozen=True)
class GpsStream:
    timing: Timing
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    cov_enu: np.ndarray  # (9,)


@dataclass(frozen=True)
class VehicleSensors:
    """Everything one vehicle's bag carries, per topic, plus the record/stamp timing of each message."""

    vehicle: int
    host_minus_gps_ns: int
    ground_truth: PoseStream
    tf_timing: Timing
    raw: PoseStream
    localized: PoseStream
    velocity: VectorStream
    imu: ImuStream
    gps: GpsStream
    gps_time: Timing  # time_ref = t_gps_ns
    noise: NoiseModel


# --------------------------------------------------------------------------- random processes


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, sigma: float, tau_s: float) -> np.ndarray:
    """A stationary first-order Gauss-Markov sequence: x[k+1] = phi x[k] + sqrt(1 - phi^2) sigma w."""
    phi = np.exp(-dt_s / tau_s)
    w = rng.standard_normal(n) * sigma * np.sqrt(1.0 - phi * phi)
    if n:
        w[0] = rng.standard_normal() * sigma
    return ar1_filter(w, phi)


def _drop_mask(rng: np.random.Generator, n: int, gap_fraction: float, rate_hz: float) -> np.ndarray:
    """Keep-mask with about `gap_fraction` of the intervals longer than nominal: each gap one dropped message
    (mostly), a short burst, or rarely a 50-200 ms outage. Overlapping gaps merge, hence the 1.04."""
    p_long = 0.01
    long_lo, long_hi = max(2, round(0.05 * rate_hz)), max(3, round(0.2 * rate_hz))
    n_bursts = rng.binomial(n, min(1.0, 1.04 * gap_fraction))
    starts = rng.integers(1, max(n - 1, 2), size=n_bursts)
    lengths = np.where(
        rng.random(n_bursts) < p_long,
        rng.integers(long_lo, long_hi + 1, n_bursts),
        rng.geometric(1.0 / 1.25, size=n_bursts),
    )
    idx = np.repeat(starts, lengths) + (np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths))
    keep = np.ones(n, dtype=bool)
    keep[idx[idx < n - 1]] = False
    return keep


def _nominal_times(t0_ns: int, duration_s: float, rate_hz: float, phase_ns: int) -> np.ndarray:
    n = int(np.floor((duration_s * 1e9 - phase_ns) * rate_hz / 1e9))
    k = np.arange(n, dtype=np.int64)
    return t0_ns + phase_ns + np.round(k * (1e9 / rate_hz)).astype(np.int64)


def _fifo(record_ns: np.ndarray) -> np.ndarray:
    """A topic's messages arrive in publish order (one FIFO queue): a late one holds up those behind it."""
    return np.maximum.accumulate(record_ns)


def _latency(rng: np.random.Generator, n: int, noise: NoiseModel) -> np.ndarray:
    lat = noise.latency_min_ns + rng.exponential(noise.latency_mean_ns - noise.latency_min_ns, n)
    return np.round(lat).astype(np.int64)


def _group_timing(
    rng: np.random.Generator, t_nominal: np.ndarray, host_offset_ns: int, noise: NoiseModel, window_ns: tuple[int, int]
) -> tuple[np.ndarray, Timing]:
    """Drop a few percent, keep the recording window [lo, hi) of GPS time, stamp on the host clock.

    Returns the kept indices into t_nominal and the Timing of the group's first topic.
    """
    rate_hz = 1e9 / np.median(np.diff(t_nominal)) if len(t_nominal) > 1 else 1.0
    keep = np.flatnonzero(_drop_mask(rng, len(t_nominal), rng.uniform(*noise.gap_fraction), rate_hz))
    keep = keep[(t_nominal[keep] >= window_ns[0]) & (t_nominal[keep] < window_ns[1])]
    t = t_nominal[keep]
    stamp = t + host_offset_ns + np.round(rng.normal(0.0, noise.jitter_sigma_ns, len(t))).astype(np.int64)
    return keep, Timing(keep.astype(np.uint32), t, stamp, _fifo(stamp + _latency(rng, len(t), noise)))


def _relatency(rng: np.random.Generator, timing: Timing, noise: NoiseModel) -> Timing:
    """Another topic of the same packet: same stamps, its own arrival latency."""
    return replace(timing, record_ns=_fifo(timing.stamp_ns + _latency(rng, len(timing), noise)))


def draw_host_offsets(rng: np.random.Generator) -> dict[int, int]:
    """Constant host-clock-minus-GPS-time offsets (ns) of vehicles 1 and 2: 0.3-2.5 s each, apart by > 0.25 s."""
    while True:
        mag = rng.uniform(0.3, 2.5, size=2)
        sign = rng.choice([-1.0, 1.0], size=2)
        off = np.round(mag * sign * 1e9).astype(np.int64)
        if abs(off[0] - off[1]) > 250_000_000:
            return {1: int(off[0]), 2: int(off[1])}


def _interp_rows(t_new: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    tn = (t_new - t[0]).astype(np.float64)
    tt = (t - t[0]).astype(np.float64)
    return np.stack([np.interp(tn, tt, x[:, i]) for i in range(x.shape[1])], axis=1)


def _perturb_attitude(q: np.ndarray, err_rpy: np.ndarray) -> np.ndarray:
    """Apply an attitude error given as a small rotation vector in the world (NED) frame."""
    return quat_normalize(quat_multiply(quat_from_rotvec(err_rpy), q))


def specific_force(truth: VehicleTruth, lever_arm_frd_m=IMU_LEVER_ARM_FRD_M) -> np.ndarray:
    """Specific force (m/s^2, FRD) an ideal accelerometer at the lever arm measures: a_imu - g."""
    r = np.asarray(lever_arm_frd_m, dtype=np.float64)
    g_body = quat_rotate(quat_conjugate(truth.q_ned), np.array([0.0, 0.0, GRAVITY_MPS2]))
    w = truth.w_body
    return truth.a_body - g_body + np.cross(truth.dw_body, r) + np.cross(w, np.cross(w, r))


# --------------------------------------------------------------------------- one vehicle


def simulate_sensors(
    scenario: Scenario, vehicle: int, rng: np.random.Generator, host_minus_gps_ns: int
) -> VehicleSensors:
    """All topics of `vehicle` (1 smart, 2 follower) for the scenario, drawn from `rng`."""
    noise = noise_model(vehicle)
    truth = scenario.truth(vehicle)
    t0 = scenario.t0_gps_ns
    dur = scenario.duration_s
    n = len(truth)
    dt = PERIOD_NS * 1e-9
    window = (t0, t0 + round(dur * 1e9))  # both recordings cover the whole scenario

    # Ground truth and tf (the same packet), at the nominal 200 Hz grid.
    keep_gt, gt_timing = _group_timing(rng, truth.t_ns, host_minus_gps_ns, noise, window)
    ground_truth = PoseStream(gt_timing, truth.p_ned[keep_gt], truth.q_ned[keep_gt])
    tf_timing = _relatency(rng, gt_timing, noise)

    # Raw error processes on the full 200 Hz grid (so other rates can interpolate them).
    gm_pos = np.stack(
        [gauss_markov(rng, n, dt, noise.raw_pos_gm_sigma_m[i], noise.raw_pos_gm_tau_s[i]) for i in range(3)], axis=1
    )
    gm_att = np.stack(
        [gauss_markov(rng, n, dt, noise.raw_att_gm_sigma_rad[i], noise.raw_att_gm_tau_s) for i in range(3)], axis=1
    )
    keep_raw, raw_timing = _group_timing(rng, truth.t_ns, host_minus_gps_ns, noise, window)
    white_p = rng.standard_normal((len(keep_raw), 3)) * np.asarray(noise.raw_pos_white_sigma_m)
    white_a = rng.standard_normal((len(keep_raw), 3)) * noise.raw_att_white_sigma_rad
    raw = PoseStream(
        raw_timing,
        truth.p_ned[keep_raw] + gm_pos[keep_raw] + white_p,
        _perturb_attitude(truth.q_ned[keep_raw], gm_att[keep_raw] + white_a),
    )
    vel_timing = _relatency(rng, raw_timing, noise)
    velocity = VectorStream(
        vel_timing, truth.v_body[keep_raw] + rng.standard_normal((len(keep_raw), 3)) * noise.vel_white_sigma_mps
    )

    # IMU, GPS and GPS time: one 180 Hz packet.
    phase = int(rng.integers(0, int(1e9 / IMU_RATE_HZ)))
    t_imu_nom = _nominal_times(t0, dur, IMU_RATE_HZ, phase)
    _, imu_timing = _group_timing(rng, t_imu_nom, host_minus_gps_ns, noise, window)
    t_imu = imu_timing.t_gps_ns
    tr_imu = scenario.sample(vehicle, t_imu)
    f_true = specific_force(tr_imu)
    w_true = tr_imu.w_body
    acc_bias = rng.standard_normal(3) * noise.acc_bias_sigma_mps2
    gyro_bias = rng.standard_normal(3) * noise.gyro_bias_sigma_rps
    m = len(t_imu)
    # white noise grows with speed (engine and road vibration)
    acc_sd = noise.acc_white_sigma_mps2 + noise.acc_vib_per_mps * tr_imu.speed_mps
    gyro_sd = noise.gyro_white_sigma_rps + noise.gyro_vib_per_mps * tr_imu.speed_mps
    att_err_imu = _interp_rows(t_imu, truth.t_ns, gm_att) + rng.standard_normal((m, 3)) * noise.raw_att_white_sigma_rad
    att_var = np.asarray(noise.raw_att_gm_sigma_rad) ** 2 + noise.raw_att_white_sigma_rad**2
    imu = ImuStream(
        imu_timing,
        _perturb_attitude(tr_imu.q_ned, att_err_imu),
        w_true + gyro_bias + rng.standard_normal((m, 3)) * gyro_sd[:, None],
        f_true + acc_bias + rng.standard_normal((m, 3)) * acc_sd[:, None],
        w_true,
        f_true,
        np.diag(att_var).ravel(),
        np.diag(np.full(3, np.mean(gyro_sd**2))).ravel(),
        np.diag(np.full(3, np.mean(acc_sd**2))).ravel(),
    )
    gps_timing = _relatency(rng, imu_timing, noise)
    p_gps = (
        tr_imu.p_ned
        + _interp_rows(t_imu, truth.t_ns, gm_pos)
        + rng.standard_normal((m, 3)) * np.asarray(noise.raw_pos_white_sigma_m)
    )
    geo = enu_to_geodetic(ned_to_enu_vector(p_gps), ORIGIN_LAT_DEG, ORIGIN_LON_DEG, GPS_ORIGIN_ALT_M)
    pos_sd = np.sqrt(np.asarray(noise.raw_pos_gm_sigma_m) ** 2 + np.asarray(noise.raw_pos_white_sigma_m) ** 2)
    gps = GpsStream(gps_timing, geo[:, 0], geo[:, 1], geo[:, 2], np.diag(pos_sd[[1, 0, 2]] ** 2).ravel())
    gps_time = _relatency(rng, imu_timing, noise)
    # Rare host-side stamping delays on /gps_time (a robust offset estimate must ignore them).
    late = rng.random(len(gps_time)) < 0.002
    extra = np.where(late, np.round(rng.uniform(2e6, 30e6, len(gps_time))).astype(np.int64), 0)
    gps_time = Timing(gps_time.seq, gps_time.t_gps_ns, gps_time.stamp_ns + extra, _fifo(gps_time.record_ns + extra))

    # Localized pose at 20 Hz: x, y, yaw from map matching; z, roll, pitch as the raw solution.
    phase = int(rng.integers(0, int(1e9 / LOCALIZED_RATE_HZ)))
    t_loc_nom = _nominal_times(t0, dur, LOCALIZED_RATE_HZ, phase)
    keep_loc, loc_timing = _group_timing(rng, t_loc_nom, host_minus_gps_ns, noise, window)
    processing = np.round(rng.uniform(*noise.localized_latency_ns, len(keep_loc))).astype(np.int64)
    loc_timing = replace(loc_timing, record_ns=_fifo(loc_timing.record_ns + processing))
    t_loc = loc_timing.t_gps_ns
    tr_loc = scenario.sample(vehicle, t_loc)
    k = len(t_loc)
    dt_loc = 1.0 / LOCALIZED_RATE_HZ
    # The 20 Hz error processes run on the full nominal grid, then the drops are applied.
    n_loc = len(t_loc_nom)
    loc_xy = (
        np.stack(
            [gauss_markov(rng, n_loc, dt_loc, noise.loc_xy_gm_sigma_m, noise.loc_xy_gm_tau_s) for _ in range(2)], axis=1
        )[keep_loc]
        + rng.standard_normal((k, 2)) * noise.loc_xy_white_sigma_m
    )
    raw_at_loc = _interp_rows(t_loc, truth.t_ns, np.concatenate([gm_pos, gm_att], axis=1))
    p_loc = tr_loc.p_ned.copy()
    p_loc[:, :2] += loc_xy
    p_loc[:, 2] += raw_at_loc[:, 2]
    att_loc = np.column_stack([raw_at_loc[:, 3], raw_at_loc[:, 4], rng.standard_normal(k) * noise.loc_yaw_sigma_rad])
    localized = PoseStream(loc_timing, p_loc, _perturb_attitude(tr_loc.q_ned, att_loc))

    return VehicleSensors(
        vehicle=vehicle,
        host_minus_gps_ns=int(host_minus_gps_ns),
        ground_truth=ground_truth,
        tf_timing=tf_timing,
        raw=raw,
        localized=localized,
        velocity=velocity,
        imu=imu,
        gps=gps,
        gps_time=gps_time,
        noise=noise,
    )
