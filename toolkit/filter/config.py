"""The parameters of one robot_localization EKF node: `EkfConfig` and its inputs' `SensorConfig`.

Plain validated values with robot_localization's defaults, shared by `toolkit.filter.params` (which
builds them from ekf.yaml keys) and `toolkit.filter.api` (which runs them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from toolkit.errors import ConfigError
from toolkit.filter import kernel as K
from toolkit.filter.sensors import StaticTransform

KINDS = ("pose", "twist", "odom", "imu")


@dataclass(frozen=True)
class SensorConfig:
    """One robot_localization input, e.g. `pose0`.

    update_vector: the 15 booleans of `pose0_config` (x, y, z, roll, pitch, yaw, vx, ..., az).
    rejection_threshold: Mahalanobis gate in sigmas (`pose0_rejection_threshold`; default off);
    for odometry and IMU inputs the specific `*_pose/_twist/_linear_acceleration_rejection_threshold`
    override it. `topic` is the input topic (used by `toolkit localize`).
    """

    name: str
    kind: str  # "pose" | "twist" | "odom" | "imu"
    update_vector: tuple[bool, ...]
    differential: bool = False
    relative: bool = False
    rejection_threshold: float = math.inf
    pose_rejection_threshold: float | None = None
    twist_rejection_threshold: float | None = None
    linear_acceleration_rejection_threshold: float | None = None
    remove_gravitational_acceleration: bool = False
    topic: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"{self.name}: unknown sensor kind {self.kind!r}; use one of {', '.join(KINDS)}")
        uv = tuple(bool(v) for v in self.update_vector)
        if len(uv) != 15:
            raise ConfigError(f"{self.name}_config: expected 15 booleans, got {len(uv)}")
        object.__setattr__(self, "update_vector", uv)
        if self.differential and self.relative:
            # robot_localization: "Both ... were set to true. Using differential mode."
            object.__setattr__(self, "relative", False)


@dataclass(frozen=True)
class EkfConfig:
    """The parameters of one robot_localization EKF node (defaults are robot_localization's).

    mode: "timer" reproduces the ROS node over a bag (ticks at `frequency`); "per_message" predicts
    and corrects at every measurement in stamp order and publishes after each.
    differential_covariance: "correct" (default; velocity covariance propagated with 1/dt^2 in the body
    frame) or "ros" (robot_localization's (C_k + C_k-1) * dt). jacobian: "correct" (default) or "ros"
    (ekf.cpp's sign defect in d yaw / d pitch, see kernel._jacobian). acceleration_lever_arm: subtract the
    centripetal term omega x (omega x r) of an IMU mounted at r (robot_localization ignores it).
    """

    frequency: float = 30.0
    sensor_timeout: float | None = None  # default 1 / frequency
    two_d_mode: bool = False
    map_frame: str = "map"
    odom_frame: str = "odom"
    base_link_frame: str = "base_link"
    base_link_frame_output: str | None = None
    world_frame: str | None = None  # default odom_frame
    process_noise: np.ndarray = field(default_factory=lambda: K.DEFAULT_PROCESS_NOISE_DIAG.copy())  # diagonals: 15x15
    initial_estimate_covariance: np.ndarray = field(default_factory=lambda: K.DEFAULT_INITIAL_COVARIANCE_DIAG.copy())
    initial_state: np.ndarray = field(default_factory=lambda: np.zeros(15))
    dynamic_process_noise_covariance: bool = False
    smooth_lagged_data: bool = False
    history_length: float = 0.0
    predict_to_current_time: bool = False
    permit_corrected_publication: bool = False
    gravitational_acceleration: float = 9.80665
    publish_tf: bool = True
    sensors: tuple[SensorConfig, ...] = ()
    static_transforms: tuple[StaticTransform, ...] = ()
    mode: str = "timer"
    differential_covariance: str = "correct"
    acceleration_lever_arm: bool = True
    jacobian: str = "correct"

    def __post_init__(self) -> None:
        if not (self.frequency > 0 and math.isfinite(self.frequency)):
            raise ConfigError(f"frequency: must be a positive number, got {self.frequency}")
        if self.mode not in ("timer", "per_message"):
            raise ConfigError(f"mode: {self.mode!r}; use 'timer' or 'per_message'")
        if self.jacobian not in ("correct", "ros"):
            raise ConfigError(f"jacobian: {self.jacobian!r}; use 'correct' or 'ros'")
        if self.differential_covariance not in ("correct", "ros"):
            raise ConfigError(f"differential_covariance: {self.differential_covariance!r}; use 'correct' or 'ros'")
        for key in ("process_noise", "initial_estimate_covariance"):
            m = np.asarray(getattr(self, key), float)
            if m.shape == (15,):
                m = np.diag(m)
            if m.shape != (15, 15):
                raise ConfigError(f"{key}: expected 15 diagonal values or a 15x15 matrix, got shape {m.shape}")
            object.__setattr__(self, key, m)
        s = np.asarray(self.initial_state, float).reshape(-1)
        if s.shape != (15,):
            raise ConfigError(f"initial_state: expected 15 values, got {s.size}")
        object.__setattr__(self, "initial_state", s)
        names = [s.name for s in self.sensors]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"sensor names must be unique; repeated: {', '.join(sorted(dup))}")

    @property
    def world(self) -> str:
        return self.world_frame or self.odom_frame

    @property
    def child_frame(self) -> str:
        return self.base_link_frame_output or self.base_link_frame

    @property
    def timeout_s(self) -> float:
        return 1.0 / self.frequency if self.sensor_timeout is None else float(self.sensor_timeout)
