"""Entity paths and colours of a fuse recording: the contract between the .rrd writer, its blueprint and readers.

Kept free of any rerun import so tests, `toolkit info` and the blueprint can name entities cheaply.
"""

from __future__ import annotations

TIMELINE = "gps_time"  # timestamp timeline, int64 ns

WORLD = "world"  # 3D view root, ENU relative to FuseResult.origin_enu_m
MAP = "map"  # geodetic entities (map view root)
ERRORS = "errors"
DIAGNOSTICS = "diagnostics"
RUN = "run"  # config and metrics as text documents

TRANSLATION_ERROR = f"{ERRORS}/translation_m"
YAW_ERROR = f"{ERRORS}/yaw_deg"
CONFIG_DOC = f"{RUN}/config"
METRICS_DOC = f"{RUN}/metrics"

# The streams of a FuseResult, in drawing order (later ones on top).
STREAMS = (
    "smart/ground_truth",
    "smart/raw",
    "follower/ground_truth",
    "follower/raw",
    "follower/noisy_raw",
    "follower/perceived",
    "follower/node1",
    "follower/baseline",
    "follower/smoother",
    "follower/node2",
)

MEASUREMENT_STREAMS = ("follower/noisy_raw", "follower/perceived")  # also drawn as points, with a trail
FUSED_STREAMS = ("follower/node1", "follower/node2", "follower/baseline", "follower/smoother")  # the estimates

# RGB per stream; estimates in saturated colours, references in neutral ones (dark viewer background).
STREAM_COLORS: dict[str, tuple[int, int, int]] = {
    "smart/ground_truth": (80, 150, 255),
    "smart/raw": (150, 195, 255),
    "follower/ground_truth": (245, 245, 245),
    "follower/raw": (150, 150, 150),
    "follower/noisy_raw": (255, 160, 40),
    "follower/perceived": (255, 225, 70),
    "follower/node1": (190, 120, 255),
    "follower/baseline": (255, 95, 85),
    "follower/node2": (60, 215, 120),
    "follower/smoother": (40, 200, 255),
}
GATED_COLOR = (255, 0, 200)
_FALLBACK = ((0, 200, 200), (200, 200, 0), (200, 0, 200), (120, 200, 255), (255, 180, 180))


def stream_color(name: str) -> tuple[int, int, int]:
    """Colour of a stream, or of an error series / sensor named after it ("node2" -> "follower/node2")."""
    if name in STREAM_COLORS:
        return STREAM_COLORS[name]
    for key, color in STREAM_COLORS.items():
        if key.split("/")[-1] == name or f"follower/{name}" == key:
            return color
    if f"{name}/ground_truth" in STREAM_COLORS:  # a vehicle name: "smart", "follower"
        return STREAM_COLORS[f"{name}/ground_truth"]
    head = name.split("/")[0]
    if f"follower/{head}" in STREAM_COLORS:
        return STREAM_COLORS[f"follower/{head}"]
    return _FALLBACK[sum(map(ord, name)) % len(_FALLBACK)]


def path_entity(stream: str) -> str:
    """Static line strip of the whole trajectory."""
    return f"{WORLD}/path/{stream}"


def pose_entity(stream: str) -> str:
    """Per-time Transform3D: the moving vehicle frame of this stream."""
    return f"{WORLD}/pose/{stream}"


def points_entity(stream: str) -> str:
    """Per-time Points3D of a measurement stream (the 3D view shows the last seconds as a trail)."""
    return f"{WORLD}/points/{stream}"


def body_entity(stream: str) -> str:
    """Static vehicle box in the moving frame (child of pose_entity)."""
    return f"{pose_entity(stream)}/body"


def covariance_entity(stream: str) -> str:
    """Decimated position covariance ellipsoids, in the moving frame of the estimate (child of pose_entity)."""
    return f"{pose_entity(stream)}/covariance"


CLOUD_CARRIER = "follower/ground_truth"  # the vehicle whose body frame the clouds and detections are in
CLOUDS = f"{WORLD}/lidar"


def cloud_frame_entity(sensor: str) -> str:
    """Per-time Transform3D of one LiDAR's revolutions: the carrier's pose at each revolution's stamp (an older
    revolution stays where it was seen while the carrier drives on)."""
    return f"{CLOUDS}/{sensor}"


def cloud_entity(sensor: str) -> str:
    """Per-time Points3D of one LiDAR's revolutions in the follower's body frame (child of cloud_frame_entity)."""
    return f"{cloud_frame_entity(sensor)}/points"


def gated_entity(sensor: str) -> str:
    """Static 3D points of measurements rejected by the gate."""
    return f"{WORLD}/gated/{sensor}"


def translation_error_entity(name: str) -> str:
    return f"{TRANSLATION_ERROR}/{name}"


def yaw_error_entity(name: str) -> str:
    return f"{YAW_ERROR}/{name}"


def nis_entity(sensor: str) -> str:
    return f"{DIAGNOSTICS}/nis/{sensor}"


def nis_gated_entity(sensor: str) -> str:
    """NIS of the gated measurements only, drawn as markers over the NIS line."""
    return f"{DIAGNOSTICS}/nis/{sensor}/gated"


def innovation_entity(sensor: str) -> str:
    """All innovation components of a sensor, one scalar per component in each row (NaN: not fused)."""
    return f"{DIAGNOSTICS}/innovation/{sensor}"


def gps_track_entity(name: str) -> str:
    return f"{MAP}/track/{name}"


def gps_position_entity(name: str) -> str:
    return f"{MAP}/position/{name}"


# --- LiDAR detection (FuseResult.detections): 3D parts in the follower's body frame at each revolution, like clouds

DETECTION = "detection"  # time series root of the detection view
DETECTION_3D = f"{WORLD}/detection"  # Transform3D per revolution: the carrier's pose at the revolution's stamp
DETECTION_BOXES = f"{DETECTION_3D}/boxes"  # every fitted box of each revolution (the associated one marked)
DETECTION_PREDICTED = f"{DETECTION_3D}/predicted"  # the V2V-predicted box (vehicle model at the predicted pose)
DETECTION_GATE = f"{DETECTION_3D}/gate"  # the prediction's Mahalanobis gate ellipse on the road plane
DETECTION_ERROR_XY = f"{DETECTION}/error_m"  # associated relative pose - truth: x, y (m)
DETECTION_ERROR_YAW = f"{DETECTION}/error_yaw_deg"
DETECTION_NEES = f"{DETECTION}/nees/value"  # relative-pose NEES (3 DoF) of each associated revolution
DETECTION_NEES_LO = f"{DETECTION}/nees/band_lo"  # per-sample chi-square(3) 2.5 % and 97.5 % quantiles
DETECTION_NEES_HI = f"{DETECTION}/nees/band_hi"
DETECTION_COUNTS = f"{DETECTION}/counts"  # boxes, associated (0/1), lead visible (0/1) per revolution
DETECTION_STATUS = f"{DETECTION}/status"  # toolkit.detect.associate status code per revolution

ASSOCIATED_COLOR = (255, 225, 70)  # the perceived stream's yellow: the associated box is what perception reports
CANDIDATE_COLOR = (150, 150, 150)  # the other fitted boxes
PREDICTED_COLOR = (255, 120, 220)  # the V2V prediction and its gate
NEES_BAND_COLOR = (200, 200, 200)
