"""The smoother's values: its settings, its measurement sets, the problem it solves and what it returns.

The state of one keyframe is one 18-vector (see the package docstring): the pose in the world frame as
(x, y, z, roll, pitch, yaw), its time derivatives, and the raw-pose error (the unknown map -> odom
offset of the raw poses, drifting as a Gauss-Markov process).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import ConfigError, InputError
from toolkit.ford.sensors import noise_model
from toolkit.trajectory import Trajectory

POSE_DIM = 6
STATE_DIM = 18
POSE = slice(0, 6)
RATE = slice(6, 12)
BIAS = slice(12, 18)
ANGLES = slice(3, 6)
SOLVERS = ("batch", "fixed_lag")
ROBUST_LOSSES = ("none", "huber", "cauchy")
FOLLOWER_VEHICLE = 2  # the synthetic scenario's follower (V2), whose /pose_raw error the defaults describe


def follower_raw_error(vehicle: int = FOLLOWER_VEHICLE) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(sigma, tau_s) per pose coordinate (m, rad; s) of the synthetic vehicle's slowly varying /pose_raw error:
    its Gauss-Markov part (toolkit.ford.sensors.noise_model, the one definition: 0.1 m / 40 s per horizontal
    axis, V2's z 0.25 m / 5 s, roll and pitch 0.02 deg, yaw 0.12 deg / 60 s). The white part is the message's."""
    n = noise_model(vehicle)
    sigma = n.raw_gm_sigma
    tau = (*n.raw_pos_gm_tau_s, *(n.raw_att_gm_tau_s,) * 3)
    return tuple(float(v) for v in sigma), tuple(float(v) for v in tau)


RAW_BIAS_SIGMA, RAW_BIAS_TAU_S = follower_raw_error()


@dataclass(frozen=True)
class SmootherSettings:
    """How the smoother models the motion and the raw-pose error, and how it solves.

    accel_psd: white-acceleration power spectral density per pose coordinate, (m/s^2)^2/Hz for x, y, z and
    (rad/s^2)^2/Hz for roll, pitch, yaw (the constant-velocity prior). raw_bias_sigma / raw_bias_tau_s: the
    raw poses' slowly varying error (stationary Gauss-Markov: std and correlation time per coordinate; inf
    tau: a constant offset; defaults: the synthetic follower's, follower_raw_error)."""

    solver: str = "batch"
    lag_s: float = 2.0
    keyframe_hz: float = 30.0
    robust: str = "none"
    robust_k: float = 3.0
    accel_psd: tuple[float, ...] = (1.0, 1.0, 0.1, 0.01, 0.01, 0.1)
    raw_bias_sigma: tuple[float, ...] = RAW_BIAS_SIGMA
    raw_bias_tau_s: tuple[float, ...] = RAW_BIAS_TAU_S
    max_iterations: int = 30
    covariance_rate_hz: float = 1.0

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ConfigError(f"smoother.solver = {self.solver!r}; choose one of {', '.join(SOLVERS)}")
        if self.robust not in ROBUST_LOSSES:
            raise ConfigError(f"smoother.robust = {self.robust!r}; choose one of {', '.join(ROBUST_LOSSES)}")
        if not self.lag_s > 0:
            raise ConfigError(f"smoother.lag_s = {self.lag_s:g}; the smoother's lag must be > 0 s (e.g. 2.0)")
        if not self.keyframe_hz > 0:
            raise ConfigError(f"smoother.keyframe_hz = {self.keyframe_hz:g}; need a rate > 0 Hz")
        if not self.robust_k > 0:
            raise ConfigError(f"smoother.robust_k = {self.robust_k:g}; need a loss threshold > 0 (sigmas)")
        for name in ("accel_psd", "raw_bias_sigma", "raw_bias_tau_s"):
            v = getattr(self, name)
            if len(v) != POSE_DIM or not all(x > 0 for x in v):
                raise ConfigError(f"smoother.{name} = {list(v)}; need 6 values > 0 (x, y, z, roll, pitch, yaw)")
        if self.max_iterations < 1:
            raise ConfigError(f"smoother.max_iterations = {self.max_iterations}; need at least 1")


@dataclass(frozen=True, eq=False)
class PoseMeasurements:
    """One stream of pose measurements: z = (x, y, z, roll, pitch, yaw) in the world frame, with covariance.

    mask: the coordinates the stream measures (the rest free, like a robot_localization *_config);
    biased: the measurement's error includes the raw-pose error state (the raw poses)."""

    name: str
    t_ns: np.ndarray
    z: np.ndarray  # (M, 6)
    cov: np.ndarray  # (M, 6, 6)
    mask: np.ndarray  # (6,) bool
    biased: bool = False

    @classmethod
    def from_trajectory(cls, name: str, traj: Trajectory, mask=(True,) * 6, biased: bool = False) -> PoseMeasurements:
        """The poses of `traj` as measurements (its covariance, or a unit one on every coordinate)."""
        z = np.concatenate([traj.p, geo.rpy_from_quat(traj.q)], axis=1)
        cov = traj.cov if traj.cov is not None else np.broadcast_to(np.eye(6), (len(traj), 6, 6))
        return cls(
            name, np.asarray(traj.t_ns, np.int64), z, np.asarray(cov, np.float64), np.asarray(mask[:6], bool), biased
        )

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, eq=False)
class Problem:
    """Keyframe stamps, measurement streams and the Gaussian prior on the first keyframe's state."""

    keyframe_t_ns: np.ndarray
    measurements: tuple[PoseMeasurements, ...]
    prior_mean: np.ndarray  # (18,)
    prior_cov: np.ndarray  # (18, 18)

    def __post_init__(self) -> None:
        if len(self.keyframe_t_ns) < 2:
            raise InputError(f"the smoother needs at least 2 keyframes, got {len(self.keyframe_t_ns)}")
        if sum(len(m) for m in self.measurements) == 0:
            raise InputError(
                "the smoother has no perceived poses and no raw poses in its window; check the time window "
                "and that perception is enabled"
            )


@dataclass(frozen=True, eq=False)
class Solution:
    """The smoother's estimate: the state of every keyframe, marginal covariances of some, and how it went."""

    t_ns: np.ndarray  # (K,) keyframe stamps
    state: np.ndarray  # (K, 18)
    covariance_rows: np.ndarray  # (R,) keyframe indices with a marginal covariance
    covariance: np.ndarray  # (R, 18, 18)
    solver: str
    converged: bool
    iterations: int
    initial_error: float
    final_error: float
    num_factors: int
    num_measurements: int
    timings_s: dict[str, float] = field(default_factory=dict)

    def message(self) -> str:
        """One line on how the solve went (what a user reads when it did not converge)."""
        state = "converged" if self.converged else "did NOT converge"
        return (
            f"smoother ({self.solver}) {state} after {self.iterations} iteration(s): "
            f"error {self.initial_error:.6g} -> {self.final_error:.6g} over {self.num_factors} factors"
        )

    def trajectory(self, frame: str = "map", child_frame: str = "base_link") -> Trajectory:
        """The keyframe poses as a Trajectory; covariance (ROS order) at the marginal rows, NaN elsewhere."""
        p = self.state[:, 0:3].copy()
        q = geo.quat_from_rpy(self.state[:, 3], self.state[:, 4], self.state[:, 5])
        cov = np.full((len(self.t_ns), 6, 6), np.nan)
        cov[self.covariance_rows] = self.covariance[:, POSE, POSE]
        return Trajectory(self.t_ns.copy(), p, q, cov, frame=frame, child_frame=child_frame)
