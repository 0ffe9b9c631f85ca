"""NED world / FRD body (Ford) -> ENU world / FLU body (REP-103), for whole columns of messages at once.

Which fields of which message type are world vectors, body vectors, orientations or covariances is the
table `FRAME_RULES`; the conversion itself is toolkit.geometry's (exact rotations, no yaw-only shortcut):
positions and world vectors x_enu = C x_ned, body vectors x_flu = D x_frd, orientations R' = C R D,
covariances S' = M S M^T with M the matrix of the vector they describe. NavSatFix is geodetic and untouched.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from toolkit.geometry import FRD_TO_FLU, frd_to_flu_vector, ned_frd_to_enu_flu_quat, ned_to_enu_vector

# kinds of field; `vector?` is a world vector when the message's frame_id names a world frame, else a body vector
POSITION, QUAT, BODY_VEC, BODY_COV3, VECTOR_BY_FRAME = "position", "quat", "body_vector", "body_cov3", "vector_by_frame"

# msgtype -> [(field path, kind)]; `{k}` stands for every element of a sequence
FRAME_RULES: dict[str, list[tuple[str, str]]] = {
    "geometry_msgs/msg/PoseStamped": [("pose.position", POSITION), ("pose.orientation", QUAT)],
    "tf2_msgs/msg/TFMessage": [
        ("transforms.{k}.transform.translation", POSITION),
        ("transforms.{k}.transform.rotation", QUAT),
    ],
    "sensor_msgs/msg/Imu": [
        ("orientation", QUAT),
        # orientation error angles are about the body axes (roll, pitch, yaw of the sensor)
        ("orientation_covariance", BODY_COV3),
        ("angular_velocity", BODY_VEC),
        ("angular_velocity_covariance", BODY_COV3),
        ("linear_acceleration", BODY_VEC),
        ("linear_acceleration_covariance", BODY_COV3),
    ],
    "geometry_msgs/msg/Vector3Stamped": [("vector", VECTOR_BY_FRAME)],
}
# field sizes in float64 elements
KIND_SIZE = {POSITION: 3, QUAT: 4, BODY_VEC: 3, BODY_COV3: 9, VECTOR_BY_FRAME: 3}

WORLD_FRAME_IDS = frozenset({"map", "world", "odom", "ned", "enu", "earth", "local"})


# world frames every vehicle shares (REP-105: map and earth are world-fixed for all robots): never tf-prefixed;
# a vehicle's own frames (body, imu, gps, lidar_*, and odom, which REP-105 gives each robot) are
SHARED_FRAME_IDS = frozenset({"map", "world", "earth", "ned", "enu"})


def is_world_frame(frame_id: str) -> bool:
    """Whether a header frame_id names a world frame (vectors in it are NED), rather than the vehicle body
    (a tf prefix aside: `v1/odom` is a world frame, `v1/body` is not)."""
    return frame_id.strip("/").rsplit("/", 1)[-1].lower() in WORLD_FRAME_IDS


def prefixed_frame(frame_id: str, prefix: str) -> str:
    """`frame_id` under a vehicle's tf prefix, as a multi-robot ROS setup names frames (`body` -> `v1/body`):
    shared world frames (SHARED_FRAME_IDS), empty ids and ids already under the prefix stay as they are."""
    bare = frame_id.lstrip("/")
    if not prefix or not bare or bare.lower() in SHARED_FRAME_IDS or bare.startswith(prefix + "/"):
        return frame_id
    return f"{prefix}/{bare}"


def cov3_body_frd_to_flu(cov_flat: np.ndarray) -> np.ndarray:
    """(N, 9) row-major 3x3 covariances of body vectors FRD -> FLU (D S D^T, exact sign flips)."""
    c = cov_flat.reshape(-1, 3, 3)
    return (FRD_TO_FLU @ c @ FRD_TO_FLU.T).reshape(-1, 9)


_CONVERT: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    POSITION: ned_to_enu_vector,
    QUAT: ned_frd_to_enu_flu_quat,
    BODY_VEC: frd_to_flu_vector,
    BODY_COV3: cov3_body_frd_to_flu,
}


def convert_field(kind: str, values: np.ndarray, world: np.ndarray | bool = False) -> np.ndarray:
    """Converted copy of an (N, k) float64 field of `kind`; `world` (per row) decides VECTOR_BY_FRAME."""
    if kind == VECTOR_BY_FRAME:
        w = np.broadcast_to(np.asarray(world, bool), (len(values),))
        return np.where(w[:, None], ned_to_enu_vector(values), frd_to_flu_vector(values))
    return _CONVERT[kind](values)


FRAME_METADATA_ENU = {
    "world_frame": "ENU (x east, y north, z up), REP-103; converted from the Ford NED map frame",
    "body_frame": "FLU (x forward, y left, z up), REP-103; converted from the Ford FRD body frame",
    "converted": "PoseStamped position/orientation, TFMessage translation/rotation, Imu orientation, "
    "angular_velocity, linear_acceleration and their covariances, Vector3Stamped (world or body by frame_id)",
    "untouched": "NavSatFix (geodetic), frame_id strings",
    "rule": "p_enu = (y, x, -z)_ned; R_enu_flu = C R_ned_frd D with C = [[0,1,0],[1,0,0],[0,0,-1]], D = diag(1,-1,-1)",
}
FRAME_METADATA_NED = {
    "world_frame": "NED (x north, y east, z down), as recorded",
    "body_frame": "FRD (x forward, y right, z down), as recorded",
    "converted": "nothing",
}
