"""Every parameter of `toolkit fuse` in one typed configuration: nested frozen dataclasses.

Loaded from TOML (`load_config(recipe, overrides)`), overridden with `--set section.key=value`
(the value in TOML syntax; a bare word is taken as a string), validated field by field with a
ConfigError naming the dotted key. `config_to_dict` / `config_from_dict` round-trip through plain
dicts (what TOML files, recording metadata and sweep cache keys hold).

The node tables use robot_localization's parameter names (an ekf.yaml's keys), so a tuned
robot_localization setup carries over: `pose0_config` is the 15-bool update vector in state order
(x, y, z, roll, pitch, yaw, vx, vy, vz, vroll, vpitch, vyaw, ax, ay, az).

Node 2 fuses the follower's raw poses in one of three modes (`node2.raw_fusion`):
- "relative" (default, the paper's): robot_localization's `pose0_relative`: every raw pose is taken
  relative to the first one, in the local (start) frame, and mapped into the global frame through
  the static global -> local transform (the follower's known start pose). This is what the paper
  describes ("T_O^C is fused relatively, while T_W^C are fused as absolute measurements"): the raw
  poses then only carry the motion since the start, so their absolute (map) error does not compete
  with the perceived poses.
- "absolute": the raw poses fused as absolute map poses (no start transform involved).
- "differential": consecutive raw poses turned into body velocities (`pose0_differential`); the
  absolute pose then comes from perception only.

Node 2 fuses the perceived poses as absolute 6-DoF poses (`pose1_config`), as the paper does. Its
simulator perturbs only x, y and yaw, so a perceived pose's z, roll and pitch are those of the ground
truth (covariance: the perception floors); set `pose1_config` to x, y, yaw only for a test in which
perception carries no height or tilt information.
"""

from __future__ import annotations

import math
import tomllib
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal

import tomli_w

from toolkit.errors import ConfigError
from toolkit.io.atomic import write_text

DEFAULT_SEED = 0

# robot_localization's defaults (ekf.yaml of the package, diagonal of process_noise_covariance).
RL_PROCESS_NOISE_DIAG: tuple[float, ...] = (
    0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015,
)  # fmt: skip
RL_INITIAL_COV_DIAG: tuple[float, ...] = (1e-9,) * 15

# Physical bounds of values that have them: a recording longer than ~11 days, a distance beyond
# 1000 km or a (co)variance beyond 1e6 (a std of 1 km, or 1000 rad) is a typo, and beyond these the
# nanosecond clock (int64) or the EKF's arithmetic overflows.
MAX_SPAN_S = 1e6
MAX_DISTANCE_M = 1e6
MAX_COVARIANCE = 1e6

_T, _F = True, False
# x, y, z, roll, pitch, yaw of a pose; the rest (rates, accelerations) never measured by a pose.
POSE6_CONFIG: tuple[bool, ...] = (_T, _T, _T, _T, _T, _T, _F, _F, _F, _F, _F, _F, _F, _F, _F)


def _f(default: Any, doc: str, lo: float | None = None, hi: float | None = None, **kw: Any) -> Any:
    """A field with a docstring and an optional closed range [lo, hi] (None: unbounded)."""
    md = {"doc": doc, "lo": lo, "hi": hi, **kw}
    if isinstance(default, tuple | list | dict):
        return field(default_factory=lambda: default, metadata=md)
    return field(default=default, metadata=md)


@dataclass(frozen=True)
class InputConfig:
    """Which vehicles play which role, and which part of the recording is used."""

    smart_vehicle: int = _f(1, "vehicle number of the smart lead vehicle (topics /v<N>/...)", 1)
    follower_vehicle: int = _f(2, "vehicle number of the ADAS follower", 1)
    start_s: float = _f(0.0, "skip this many seconds after the start of both vehicles' overlap", 0.0, MAX_SPAN_S)
    duration_s: float = _f(0.0, "use this many seconds of the overlap (0: all of it)", 0.0, MAX_SPAN_S)
    scenario_duration_s: float = _f(300.0, "length of the embedded default scenario (no INPUT)", 1.0, 7200.0)
    scenario_seed: int = _f(0, "seed of the embedded default scenario's generator", 0)
    scenario_lidar: str = _f(
        "none",
        "roof LiDARs simulated into the embedded scenario: none, all or a comma list of red, blue, green, yellow "
        "(with LiDAR it is generated, converted with its point clouds and cached apart from the default)",
    )
    scenario_distractors: float = _f(
        1.0,
        "density of the LiDAR scenario's parked and oncoming cars, a multiplier of the generator's (0: none; the "
        "parking lanes are full from about 2.2)",
        0.0,
        10.0,
    )


@dataclass(frozen=True)
class RawNoiseConfig:
    """Paper, "Raw Poses": x, y += N(0, sigma_m); yaw rotated by N(0, gamma_deg) (follower only)."""

    sigma_m: float = _f(2.5, "std of the noise added to x and y of the follower's raw poses (m)", 0.0, 1000.0)
    gamma_deg: float = _f(0.0, "std of the yaw rotation added to the follower's raw poses (deg)", 0.0, 180.0)
    yaw_pivot: Literal["body", "start"] = _f(
        "body",
        "what the yaw noise turns about: 'body' (the paper's R' = R q(theta): the orientation only) or 'start' "
        "(the whole pose about the first raw pose, as a rotation of the start frame: the position moves too)",
    )
    covariance: Literal["known", "fixed"] = _f(
        "known", "message covariance: 'known' = from the added noise (plus the floors), 'fixed' = the fixed_* values"
    )
    floor_sigma_m: float = _f(0.2, "position std of /pose_raw itself, added in quadrature (m)", 0.0, 1000.0)
    floor_sigma_deg: float = _f(0.2, "orientation std of /pose_raw itself, added in quadrature (deg)", 0.0, 180.0)
    z_sigma_m: float = _f(1.0, "z std in the message covariance (m); raw z is not perturbed", 0.0, 1000.0)
    fixed_sigma_m: float = _f(1.0, "x, y std when covariance = 'fixed' (m)", 0.0, 1000.0)
    fixed_sigma_deg: float = _f(1.0, "roll, pitch, yaw std when covariance = 'fixed' (deg)", 0.0, 180.0)
    correlation_time_s: float = _f(
        0.0,
        "correlation time of /pose_raw's own error (the floors); > 0: the floor variances inflated to their "
        "white equivalent, x (1 + 2 tau f) at the raw rate f (honest); 0: white, as the paper's filter assumed",
        0.0,
        MAX_SPAN_S,
    )


@dataclass(frozen=True)
class PerceptionConfig:
    """Paper, "Perception Simulator": the follower's pose seen from the smart vehicle, with noise."""

    enabled: bool = _f(True, "simulate perception (false: node 2 equals the baseline)")
    sigma_m: float = _f(0.3, "std of the noise on x and y of the relative pose (m)", 0.0, 1000.0)
    gamma_deg: float = _f(10.0, "std of the yaw rotation of the relative pose (deg)", 0.0, 180.0)
    max_dt_s: float = _f(
        0.1, "produce a perceived pose only where both vehicles have poses closer than this (s)", 0.0, MAX_SPAN_S
    )
    interpolate: bool = _f(False, "pair by interpolating the smart vehicle's pose instead of nearest neighbour")
    smart_pose: Literal["ground_truth", "raw"] = _f(
        "ground_truth", "smart vehicle's world pose used to compose back: its ground truth or its own /pose_raw"
    )
    max_range_m: float = _f(math.inf, "no detection beyond this distance between the vehicles (m)", 0.0)
    fov_deg: float = _f(360.0, "field of view of the follower's camera, centred on its heading (deg)", 0.0, 360.0)
    floor_sigma_m: float = _f(0.05, "position std added in quadrature in the message covariance (m)", 0.0, 1000.0)
    floor_sigma_deg: float = _f(0.1, "yaw std added in quadrature in the message covariance (deg)", 0.0, 180.0)
    outlier_fraction: float = _f(0.0, "fraction of perceived poses replaced by gross outliers", 0.0, 1.0)
    outlier_offset_m: float = _f(
        10.0, "distance of an outlier from the true pose, random direction (m)", 0.0, MAX_DISTANCE_M
    )
    source: Literal["simulated", "lidar", "topic"] = _f(
        "simulated",
        "where the perceived poses come from: 'simulated' (the paper's simulator, the keys above), 'lidar' (the "
        "lead vehicle detected in the follower's LiDAR of the input, [detect]), 'topic' (perception.topic)",
    )
    topic: str = _f(
        "", "with source = 'topic': the input's geometry_msgs/PoseWithCovarianceStamped topic of perceived poses"
    )
    lidar: str = _f(
        "all", "with source = 'lidar': the follower's LiDARs to use: 'all' or a comma list of red, blue, green, yellow"
    )
    lidar_merge: Literal["rig", "sensor"] = _f(
        "rig",
        "with source = 'lidar': 'rig' detects once per revolution of the rig, the sensors' points merged (~10 Hz); "
        "'sensor' detects in each sensor's revolution on its own (four sensors: ~40 Hz of perceived poses)",
    )
    v2v_latency_s: float = _f(
        0.05, "with source = 'lidar': delay of the smart vehicle's broadcast pose (V2V) at the follower (s)", 0.0, 10.0
    )
    v2v_loss_fraction: float = _f(
        0.0, "with source = 'lidar': fraction of the smart vehicle's broadcast poses lost on the link", 0.0, 0.99
    )


@dataclass(frozen=True)
class DetectConfig:
    """The lead-vehicle detector of perception.source = 'lidar' (toolkit.detect.params; defaults: a Ford Fusion
    and the toolkit's synthetic Ford body frame, origin at the rear axle centre 0.30 m above the road)."""

    vehicle_length_m: float = _f(4.87, "the lead vehicle's length (m)", 0.5, 30.0)
    vehicle_width_m: float = _f(1.85, "the lead vehicle's width (m)", 0.3, 5.0)
    vehicle_height_m: float = _f(1.48, "the lead vehicle's height (m)", 0.3, 6.0)
    vehicle_box_center_m: tuple[float, ...] = _f(
        (1.435, 0.0, 0.44),
        "x, y, z of the box centre from the vehicle's body origin in its body frame (FLU, m): a fitted box maps "
        "to the body origin through it",
        -30.0,
        30.0,
    )
    vehicle_length_sigma_m: float = _f(
        0.05, "how far the body's length may be off the model (m; the synthetic Fusion: 0)", 0.0, 5.0
    )
    vehicle_width_sigma_m: float = _f(
        0.03, "how far the body's width may be off the model (m; the synthetic Fusion: 0)", 0.0, 5.0
    )
    corner_sigma_m: float = _f(
        0.05,
        "how far a body's corners may be off a box: rounded corners, mirrors (m; the synthetic Fusion: 0)",
        0.0,
        5.0,
    )
    yaw_floor_deg: float = _f(0.3, "the smallest yaw std a box claims (deg; the synthetic Fusion: 0.05)", 0.0, 90.0)
    time_sigma_s: float = _f(
        0.0,
        "how well a box's time (its points' mean firing time) is known: the body moves by the fitted relative speed "
        "times this (s; the firing times are the packets' own: 0)",
        0.0,
        1.0,
    )
    height_sigma_m: float = _f(
        0.05,
        "std of the lead's body origin height over the road under it: tyres, suspension, load (m; the synthetic "
        "Fusion: 0.01); the road's height is the ground estimate under the box",
        0.0,
        10.0,
    )
    gate_d2: float = _f(
        13.82, "association gate: squared Mahalanobis distance over x, y (13.82: chi-square(2) 99.9 %)", 0.1, 1000.0
    )
    acquire_jitter_m: float = _f(
        0.0,
        "acquisition: how much a candidate's offset from the V2V prediction may move between revolutions beyond the "
        "boxes' covariances (the follower estimate's own jitter, m)",
        0.0,
        10.0,
    )
    confirm_revolutions: int = _f(4, "revolutions a candidate must persist before a track starts", 1, 1000)
    max_coast_s: float = _f(1.0, "the track bridges occlusions this long (s)", 0.0, 60.0)
    ground_tolerance_m: float = _f(
        0.1, "a grid cell's lowest point within this of the ground line is ground (m)", 0.0, 2.0
    )
    ground_max_slope: float = _f(0.15, "road grade the ground line may follow (rise over run)", 0.0, 1.0)
    min_height_m: float = _f(0.15, "points lower than this above the ground are ground (m)", 0.0, 2.0)
    max_height_m: float = _f(2.6, "points higher than this above the ground are clutter: canopy, signs (m)", 0.1, 10.0)
    min_range_m: float = _f(2.5, "points nearer the body origin than this are dropped (m)", 0.0, 100.0)
    max_range_m: float = _f(80.0, "points farther than this are dropped (m)", 1.0, 300.0)
    cluster_cell_m: float = _f(0.3, "cell of the occupancy grid the points are clustered on (m)", 0.05, 5.0)
    merge_gap_m: float = _f(
        2.0, "clusters this close merge when together they fit the vehicle's diagonal (m)", 0.0, 20.0
    )
    min_points: int = _f(6, "a vehicle candidate has at least this many points", 1)
    max_extent_m: float = _f(7.0, "a vehicle candidate's longest x, y span is at most this (m)", 0.5, 50.0)
    range_bins_m: tuple[float, ...] = _f(
        (0.0, 10.0, 20.0, 30.0, 50.0, 80.0, 130.0), "edges of the range bins detection is scored in (m)", 0.0, 1e4
    )
    wrong_m: float = _f(
        2.0, "an association farther than this from the lead's true body origin is wrong (m)", 0.0, 100.0
    )
    visible_min_points: int = _f(10, "the lead counts as visible with this many points inside its true box", 1)


@dataclass(frozen=True)
class DecimateConfig:
    """Rate decimation like ROS `topic_tools drop`: keep 1 of every n messages.

    The paper dropped the smart vehicle's pose topic to ~5 Hz. Paired with the 200 Hz follower within
    max_dt = 0.1 s, a 5 Hz smart stream would still give a perceived pose for nearly every follower
    pose, so what is decimated here is the perception output (perceived poses at ~5 Hz), which is
    what the experiment means: the filter gets perception at 5 Hz."""

    raw_keep_every: int = _f(1, "keep 1 of every n follower raw poses (2: 200 Hz -> 100 Hz)", 1)
    perception_keep_every: int = _f(1, "keep 1 of every n perceived poses (40: 200 Hz -> 5 Hz)", 1)


@dataclass(frozen=True)
class _EkfNodeConfig:
    """What both EKF nodes take (robot_localization parameter names); their sensors are in the subclasses."""

    frequency: float = _f(30.0, "timer rate (Hz): queued measurements fused, a state published per tick", 0.1, 1e4)
    sensor_timeout: float = _f(0.0, "predict without measurements after this long (s); 0: 1/frequency", 0.0, MAX_SPAN_S)
    two_d_mode: bool = _f(False, "planar mode: z, roll, pitch and their rates held at 0")
    mode: Literal["timer", "per_message"] = _f(
        "timer", "'timer': robot_localization's node (batches per tick); 'per_message': predict+correct per message"
    )
    process_noise_covariance: tuple[float, ...] = _f(RL_PROCESS_NOISE_DIAG, "15 diagonal values or 225", kind="cov")
    initial_estimate_covariance: tuple[float, ...] = _f(RL_INITIAL_COV_DIAG, "15 diagonal values or 225", kind="cov")


@dataclass(frozen=True)
class Node1Config(_EkfNodeConfig):
    """EKF node 1 (robot_localization parameter names): the follower's raw poses in the local frame."""

    pose0_config: tuple[bool, ...] = _f(POSE6_CONFIG, "15 bools: state entries the raw poses update")
    pose0_relative: bool = _f(False, "raw poses relative to the first one")
    pose0_differential: bool = _f(False, "raw poses differentiated into velocities")
    pose0_rejection_threshold: float = _f(math.inf, "Mahalanobis gate of the raw poses (sigmas)", 0.0)


@dataclass(frozen=True)
class Node2Config(_EkfNodeConfig):
    """EKF node 2 (robot_localization parameter names), global frame: pose0 = raw, pose1 = perceived."""

    raw_fusion: Literal["relative", "absolute", "differential"] = _f(
        "relative", "how node 2 fuses the raw poses (relative is the paper's; see the module docs)"
    )
    baseline_covariance: Literal["anchored", "filter"] = _f(
        "anchored",
        "'anchored' (honest): with relative raw fusion the baseline's map-frame covariance keeps the first raw "
        "pose's (the anchor's) for good; 'filter': the filter's own, as robot_localization publishes it (the paper)",
    )
    pose0_config: tuple[bool, ...] = _f(POSE6_CONFIG, "15 bools: state entries the raw poses update")
    pose0_rejection_threshold: float = _f(math.inf, "Mahalanobis gate of the raw poses (sigmas)", 0.0)
    pose1_config: tuple[bool, ...] = _f(
        POSE6_CONFIG, "15 bools: state entries the perceived poses update (the paper: the full pose)"
    )
    pose1_rejection_threshold: float = _f(math.inf, "Mahalanobis gate of the perceived poses (sigmas)", 0.0)


@dataclass(frozen=True)
class EvaluateConfig:
    """How estimates are compared with ground truth (the metrics; the error series are always map-frame).

    The paper evaluated with rpg_trajectory_evaluation, which aligns the estimate to the ground truth
    first; "posyaw" (its 4-DoF alignment) reproduces its Table I on the default scenario (fused 0.08 m
    vs 0.82 m without perception; paper 0.095 m vs 0.846 m). Alignment also removes the constant offset
    that relative raw-pose fusion inherits from the first noisy raw pose; "none" keeps it (the error in
    the map frame).
    """

    align: Literal["none", "se3", "posyaw", "sim3"] = _f(
        "posyaw",
        "alignment before the metrics, as rpg_trajectory_evaluation (the paper's evaluation); none: map-frame error",
    )
    max_diff_s: float = _f(
        0.01, "largest stamp difference when associating estimate and ground truth (s)", 0.0, MAX_SPAN_S
    )
    interpolate: bool = _f(True, "associate by interpolating the ground truth at the estimate's stamps")
    distances_m: tuple[float, ...] = _f(
        (10.0, 50.0, 100.0),
        "sub-trajectory lengths of the relative errors (m); metric names re_<len>m_...",
        0.0,
        MAX_DISTANCE_M,
    )
    relative: bool = _f(True, "compute relative errors (rpg RE) besides the absolute trajectory error")


@dataclass(frozen=True)
class RecordConfig:
    """What goes into the recordings."""

    covariance_rate_hz: float = _f(1.0, "position covariance ellipsoids per second per fused stream (.rrd)", 0.0, 200.0)
    covariance_sigma: float = _f(3.0, "ellipsoid half-axes in standard deviations", 0.1, 10.0)
    lidar: bool = _f(True, "add the follower's LiDAR point clouds to the .rrd when the input has them")
    lidar_every_n: int = _f(10, "record every n-th revolution of each LiDAR (10: 1 Hz at 600 rpm)", 1)
    lidar_color: Literal["height", "intensity"] = _f("height", "colour the points by height or by intensity")


@dataclass(frozen=True)
class SmootherConfig:
    """The factor-graph smoother over the same measurements as node 2 (toolkit.smooth; needs gtsam): the
    reference for what filtering costs. Its model: constant velocity with white acceleration, the raw poses
    as measurements of the pose plus a Gauss-Markov raw-pose error state, the perceived poses as pose
    measurements (node 2's pose0_config / pose1_config say which coordinates)."""

    enabled: bool = _f(False, "run the smoother (needs gtsam: pip install 'gtsam>=4.3')")
    solver: Literal["batch", "fixed_lag"] = _f(
        "batch", "batch: Levenberg-Marquardt over the whole run; fixed_lag: iSAM2 keeping lag_s seconds"
    )
    lag_s: float = _f(2.0, "window of the fixed-lag smoother (s); must be > 0")
    keyframe_hz: float = _f(0.0, "keyframes per second; 0: node 2's output rate (node2.frequency)", 0.0, 1000.0)
    robust: Literal["none", "huber", "cauchy"] = _f("none", "robust loss on every measurement")
    robust_k: float = _f(3.0, "robust loss threshold (whitened residual norm, sigmas)")
    accel_psd: tuple[float, ...] = _f(
        (1.0, 1.0, 0.1, 0.01, 0.01, 0.1),
        "white-acceleration PSD of the motion prior: x, y, z ((m/s^2)^2/Hz), roll, pitch, yaw ((rad/s^2)^2/Hz)",
    )
    raw_bias_sigma: tuple[float, ...] = _f(
        (),
        "std of the raw poses' slowly varying error: x, y, z (m), roll, pitch, yaw (deg); empty: the synthetic "
        "follower's /pose_raw Gauss-Markov error (toolkit/ford/sensors.py: 0.1, 0.1, 0.25 m, 0.02, 0.02, 0.12 deg)",
    )
    raw_bias_tau_s: tuple[float, ...] = _f(
        (),
        "correlation time of that error per coordinate (s; inf: constant); empty: the synthetic follower's "
        "(40, 40, 5, 60, 60, 60 s)",
    )
    start_sigma_m: float = _f(0.001, "std of the known start position (the map -> odom transform, m)", 0.0)
    start_sigma_deg: float = _f(0.01, "std of the known start orientation (deg)", 0.0)
    max_iterations: int = _f(
        30, "Levenberg-Marquardt iterations (IRLS rounds: 4x) before giving up, reported as not converged", 1
    )


@dataclass(frozen=True)
class FuseConfig:
    """The whole configuration of one fuse run."""

    seed: int = _f(DEFAULT_SEED, "seed of every random draw of the simulator (noise, outliers)", 0)
    input: InputConfig = field(default_factory=InputConfig)
    raw_noise: RawNoiseConfig = field(default_factory=RawNoiseConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    decimate: DecimateConfig = field(default_factory=DecimateConfig)
    node1: Node1Config = field(default_factory=Node1Config)
    node2: Node2Config = field(default_factory=Node2Config)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)


# --------------------------------------------------------------------------- validation


def _invalid(key: str, value: Any, message: str) -> ConfigError:
    """The ConfigError of a key's bad value: `key: message`, carrying both (load_config's hint reads them)."""
    return ConfigError(f"{key}: {message}", key=key, value=value)


# a scalar field's type -> the TOML values it takes (an int for a float; a bool is neither) and their name
_SCALARS: dict[type, tuple[tuple[type, ...], str]] = {
    bool: ((bool,), "true or false"),
    int: ((int,), "an integer"),
    float: ((int, float), "a number"),
    str: ((str,), "a string"),
}


def _coerce(key: str, hint: Any, value: Any, meta: dict) -> Any:
    """The value checked against the field's type and range, converted (int -> float, list -> tuple)."""
    origin = typing.get_origin(hint)

    def bad(message: str) -> ConfigError:
        return _invalid(key, value, message)

    if origin is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise bad(f"{value!r} is not one of {', '.join(repr(c) for c in choices)}")
        return value
    if hint in _SCALARS:
        types, what = _SCALARS[hint]
        if not isinstance(value, types) or (isinstance(value, bool) and hint is not bool):
            raise bad(f"expected {what}, got {value!r}")
        out: Any = float(value) if hint is float else value
        if hint is float and math.isnan(out):
            raise bad("NaN is not allowed")
    elif origin is tuple:
        (elem, _ellipsis) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise bad(f"expected a list, got {value!r}")
        items = tuple(_coerce(f"{key}[{i}]", elem, v, meta) for i, v in enumerate(value))  # each in the range
        if elem is bool and len(items) != 15:
            raise bad(f"expected 15 booleans (robot_localization's update vector), got {len(items)}")
        if meta.get("kind") == "cov":
            if len(items) not in (15, 225):
                raise bad(f"expected 15 (diagonal) or 225 (full 15x15) numbers, got {len(items)}")
            if any(v < 0 for v in items[:: (16 if len(items) == 225 else 1)]):
                raise bad("diagonal values must be >= 0")
            big = next((v for v in items if not abs(v) <= MAX_COVARIANCE), None)
            if big is not None:
                raise bad(
                    f"{big!r} is out of range (entries must lie within +-{MAX_COVARIANCE:g}: a std of "
                    f"{math.sqrt(MAX_COVARIANCE):g} m or rad)"
                )
        return items
    else:  # pragma: no cover - a field type this module does not handle is a programming error
        raise TypeError(f"{key}: unsupported field type {hint!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and out < lo:
        raise bad(f"{value!r} is out of range (must be >= {lo:g})")
    if hi is not None and out > hi:
        raise bad(f"{value!r} is out of range (must be <= {hi:g})")
    return out


def _from_dict(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a table, got {data!r}", key=prefix, value=data)
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    for k in data:
        if k not in known:
            where = prefix.rstrip(".") or "the top level"
            raise ConfigError(
                f"unknown configuration key {prefix}{k!s} (known in {where}: {', '.join(sorted(known))})",
                key=f"{prefix}{k!s}",
            )
    kwargs = {}
    for name, f in known.items():
        if name not in data:
            continue
        hint = hints[name]
        if is_dataclass(hint):
            kwargs[name] = _from_dict(hint, data[name], f"{prefix}{name}.")
        else:
            kwargs[name] = _coerce(f"{prefix}{name}", hint, data[name], dict(f.metadata))
    return cls(**kwargs)


def _check_consistency(cfg: FuseConfig) -> FuseConfig:
    if cfg.input.scenario_lidar.strip().lower() not in ("", "none"):
        from toolkit.ford.lidar_rig import parse_lidar_arg  # lazy: the rig's names, only to check the key

        parse_lidar_arg(cfg.input.scenario_lidar, "input.scenario_lidar")
    if cfg.input.smart_vehicle == cfg.input.follower_vehicle:
        raise ConfigError(
            f"input.follower_vehicle: the follower must differ from the smart vehicle (both {cfg.input.smart_vehicle})"
        )
    for node, key in (("node1", "pose0_config"), ("node2", "pose0_config"), ("node2", "pose1_config")):
        if not any(getattr(getattr(cfg, node), key)):
            raise ConfigError(f"{node}.{key}: updates no state entry; set at least one true")
    if cfg.smoother.enabled and not cfg.smoother.lag_s > 0:
        raise ConfigError(f"smoother.lag_s = {cfg.smoother.lag_s:g}; the smoother's lag must be > 0 s (e.g. 2.0)")
    _check_perception(cfg)
    if cfg.node1.pose0_relative and cfg.node1.pose0_differential:  # robot_localization: differential wins
        raise ConfigError("node1.pose0_relative and node1.pose0_differential are both true; set at most one")
    return cfg


LIDAR_SENSORS = ("red", "blue", "green", "yellow")  # the Ford vehicles' roof HDL-32Es


def lidar_sensors(value: str) -> tuple[str, ...]:
    """perception.lidar ('all' or a comma list of colours) -> the colours; () for all."""
    text = value.strip().lower()
    if text == "all":
        return ()
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in LIDAR_SENSORS]
    if bad or not names:
        raise ConfigError(
            f"perception.lidar: {value!r} names {'no sensor' if not names else f'an unknown sensor {bad[0]!r}'}; use "
            f"all or a comma list of {', '.join(LIDAR_SENSORS)}",
            key="perception.lidar",
            value=value,
        )
    return tuple(c for c in LIDAR_SENSORS if c in names)


def _check_perception(cfg: FuseConfig) -> None:
    p, d = cfg.perception, cfg.detect
    lidar_sensors(p.lidar)
    if p.source == "topic" and not p.topic.strip():
        raise ConfigError(
            "perception.source = 'topic' needs perception.topic: the input's PoseWithCovarianceStamped topic of "
            "perceived poses (e.g. --set perception.topic=/v2/perceived_pose)",
            key="perception.topic",
            value=p.topic,
        )
    if len(d.vehicle_box_center_m) != 3:
        n = len(d.vehicle_box_center_m)
        raise _invalid(
            "detect.vehicle_box_center_m", list(d.vehicle_box_center_m), f"expected 3 numbers (x, y, z in m), got {n}"
        )
    bins = d.range_bins_m
    if len(bins) < 2 or list(bins) != sorted(set(bins)):
        raise _invalid("detect.range_bins_m", list(bins), f"{list(bins)} must be at least 2 increasing edges (m)")
    for lo, hi in (("min_range_m", "max_range_m"), ("min_height_m", "max_height_m")):
        if getattr(d, lo) >= getattr(d, hi):
            text = f"= {getattr(d, lo):g} must be below detect.{hi} = {getattr(d, hi):g}"
            raise ConfigError(f"detect.{lo} {text}", key=f"detect.{lo}", value=getattr(d, lo))


def config_from_dict(data: dict) -> FuseConfig:
    """A validated FuseConfig from a plain (TOML-like) dict; missing keys keep their defaults."""
    return _check_consistency(_from_dict(FuseConfig, data, ""))


def config_to_dict(cfg: Any) -> dict:
    """A plain dict (tuples as lists) of a configuration dataclass, every key present."""
    out: dict[str, Any] = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def _set_in_dict(data: dict, key: str, value: Any) -> None:
    """Set a dotted key in a full config dict (every key present), naming unknown keys."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"bad configuration key {key!r}; use section.key")
    node = data
    for i, part in enumerate(parts[:-1]):
        sub = node.get(part)
        if not isinstance(sub, dict):
            raise ConfigError(f"unknown configuration key {key} ({'.'.join(parts[: i + 1])} is not a section)")
        node = sub
    if parts[-1] not in node:
        section = ".".join(parts[:-1]) or "the top level"
        raise ConfigError(f"unknown configuration key {key} (known in {section}: {', '.join(sorted(node))})")
    if isinstance(node[parts[-1]], dict):
        raise ConfigError(f"{key} is a section; set one of its keys ({', '.join(sorted(node[parts[-1]]))})")
    node[parts[-1]] = value


def set_dotted(cfg: FuseConfig, key: str, value: Any) -> FuseConfig:
    """A copy of `cfg` with the dotted key (e.g. "perception.sigma_m") set to `value`, validated."""
    data = config_to_dict(cfg)
    _set_in_dict(data, key, value)
    return config_from_dict(data)


def parse_override(text: str) -> tuple[str, Any]:
    """`section.key=value` -> (key, value); the value in TOML syntax, a bare word as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"bad --set {text!r}; use section.key=value (value in TOML syntax)")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as `raw` or `ground_truth`
    return key, value


def load_toml(path: str | Path) -> tuple[dict, str]:
    """A TOML file as a dict, and its text; errors as ConfigError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such recipe file (see recipes/ for examples)")
    try:
        text = path.read_text(encoding="utf-8")
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); a recipe is a TOML file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror})") from None


def _deep_merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(recipe: Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> FuseConfig:
    """Defaults, then the recipe's values, then each `section.key=value` override, validated together.

    A recipe's `[sweep]` table (toolkit sweep's) is ignored, so a single-cell recipe runs as is (and a
    grid recipe's list-valued key can be pinned with an override)."""
    data = load_toml(recipe)[0] if recipe is not None else {}
    is_grid = data.pop("sweep", None) is not None
    merged = _deep_merge(config_to_dict(FuseConfig()), data)
    for text in overrides:  # all set first, validated together (so V1/V2 can be swapped in one go)
        key, value = parse_override(text)
        try:
            _set_in_dict(merged, key, value)
        except ConfigError:
            _set_in_dict(config_to_dict(FuseConfig()), key, value)  # unknown key: name it plainly
            raise ConfigError(f"{recipe}: cannot set {key}: not a key of the recipe's configuration") from None
    try:
        return config_from_dict(merged)
    except ConfigError as err:
        if recipe is None:
            raise
        try:
            config_from_dict(data)
        except ConfigError as err_recipe:
            same = err_recipe.key is not None and (err_recipe.key, repr(err_recipe.value)) == (err.key, repr(err.value))
            if same:  # the recipe's own entry is at fault: say where it is
                hint = ""
                if is_grid and isinstance(err.value, list):
                    hint = "; this recipe is a grid: run it with `toolkit sweep`, or pick one value with --set"
                raise ConfigError(f"{recipe}: {err}{hint}") from None
        raise


def write_config_toml(path: Path, cfg: FuseConfig | dict, force: bool = True) -> Path:
    """Write the resolved configuration as TOML (inf as TOML's `inf`), atomically (toolkit.io.atomic.write_text)."""
    return write_text(path, tomli_w.dumps(cfg if isinstance(cfg, dict) else config_to_dict(cfg)), force)
