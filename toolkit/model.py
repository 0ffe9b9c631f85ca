"""The domain model: what `fuse` produces and the recorders (.rrd, MCAP) consume; plain arrays, no behaviour."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class SensorDiagnostics:
    """Per-measurement filter diagnostics of one sensor input of one EKF node."""

    name: str  # e.g. "node2/perception"
    t_ns: np.ndarray  # (M,) measurement stamps
    labels: tuple[str, ...]  # names of the innovation components, e.g. ("x", "y", "yaw")
    innovation: np.ndarray  # (M, k); NaN where a component was not used
    nis: np.ndarray  # (M,) normalized innovation squared
    gated: np.ndarray  # (M,) bool: rejected by the Mahalanobis gate


@dataclass(frozen=True)
class ErrorSeries:
    """Error of one estimate against ground truth over time."""

    name: str  # e.g. "node2"
    t_ns: np.ndarray
    trans_err_m: np.ndarray  # (M,) Euclidean position error
    yaw_err_rad: np.ndarray  # (M,) wrapped yaw error


@dataclass(frozen=True)
class GpsTrack:
    """Geodetic positions (WGS84) of a vehicle."""

    name: str
    t_ns: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray


@dataclass(frozen=True)
class PointCloudSeries:
    """The point clouds of one LiDAR, one revolution per row, in the vehicle's body frame (FLU) at each stamp."""

    name: str  # the sensor's frame, e.g. "lidar_red"
    t_ns: np.ndarray  # (R,) revolution stamps
    counts: np.ndarray  # (R,) points per revolution
    xyz_m: np.ndarray  # (sum(counts), 3) float32, body frame
    intensity: np.ndarray  # (sum(counts),) float32


@dataclass(frozen=True)
class DetectionSeries:
    """Lead-vehicle detection per LiDAR revolution of the follower (R rows), in the follower's body frame (FLU)
    at each revolution's stamp; the fitted boxes of all revolutions flattened (B rows, `counts` per revolution).

    `status` codes are toolkit.detect.associate's (0 associated, 1 no candidate, 2 ambiguous, 3 no prediction,
    4 acquiring). Relative poses are the smart vehicle's body origin (x, y, yaw) in the follower's body frame;
    `truth_rel` is the ground truth's (NaN where unknown); `visible` whether the scene's ground truth says the
    lead vehicle was in view (all True where unknown)."""

    t_ns: np.ndarray  # (R,) revolution stamps
    status: np.ndarray  # (R,) int8
    counts: np.ndarray  # (R,) boxes per revolution
    associated_box: np.ndarray  # (R,) index of the associated box within its revolution, -1 otherwise
    rel: np.ndarray  # (R, 3) associated relative pose, NaN where none
    rel_cov: np.ndarray  # (R, 3, 3)
    predicted: np.ndarray  # (R, 3) the V2V prediction of the relative pose, NaN where none
    predicted_cov: np.ndarray  # (R, 3, 3) its covariance (the gate is drawn from it)
    truth_rel: np.ndarray  # (R, 3)
    visible: np.ndarray  # (R,) bool
    box_center_m: np.ndarray  # (B, 3) box centres
    box_size_m: np.ndarray  # (B, 3) full extents along the box's length, width and height axes
    box_yaw_rad: np.ndarray  # (B,) heading of each box's length axis
    gate_d2: float = 13.82  # the association gate (squared Mahalanobis distance) the run used


@dataclass
class FuseResult:
    """Every intermediate stream of one fuse run, on the GPS timeline, in the global ENU frame.

    `streams` names: "smart/ground_truth", "smart/raw", "follower/ground_truth", "follower/raw",
    "follower/noisy_raw", "follower/perceived", "follower/node1", "follower/node2",
    "follower/baseline" (fused estimates carry their pose covariance and twist). `transforms`: the /tf
    series, each a Trajectory from its `frame` to its `child_frame` (map -> odom implied by node 2, then
    odom -> base_link of node 1); empty when node 1 was not run. With the smoother on, the stream
    "follower/smoother" (its pose covariance at the ellipsoid rate, NaN between). `notes`: one-line
    remarks a user must see (a smoother that did not converge). `clouds`: the follower's LiDAR point
    clouds by sensor (every n-th revolution, for the .rrd), when the input has them.
    """

    streams: dict[str, Trajectory]
    errors: dict[str, ErrorSeries] = field(default_factory=dict)
    diagnostics: dict[str, SensorDiagnostics] = field(default_factory=dict)
    gps: dict[str, GpsTrack] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    origin_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    transforms: tuple[Trajectory, ...] = ()
    notes: tuple[str, ...] = ()  # what the run noticed (input shorter than asked, vehicles far apart, ...)
    clouds: dict[str, PointCloudSeries] = field(default_factory=dict)
    detections: DetectionSeries | None = None  # with perception.source = "lidar": each revolution's detection
