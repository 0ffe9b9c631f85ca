"""The EKF's input series of `toolkit localize`, built from the one topic reader's whole-topic arrays."""

from __future__ import annotations

import numpy as np

from toolkit.errors import InputError
from toolkit.filter.api import SensorConfig
from toolkit.filter.sensors import ImuSeries, OdometrySeries, StaticTransform, TwistSeries
from toolkit.io.topics import TopicArrays
from toolkit.trajectory import Trajectory

KIND_TYPES = {
    "pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseStamped"),
    "odom": ("nav_msgs/msg/Odometry",),
    "twist": ("geometry_msgs/msg/TwistWithCovarianceStamped", "geometry_msgs/msg/TwistStamped"),
    "imu": ("sensor_msgs/msg/Imu",),
}
TF_STATIC = "/tf_static"
TF_TYPE = "tf2_msgs/msg/TFMessage"


def skipped_fields(sensors: list[SensorConfig]) -> frozenset[str]:
    """Message fields no stream of these sensors (on one topic) reads: odometry pose or twist left out of
    the update vector (odom_streams builds no stream from it)."""
    out = None
    for s in sensors:
        skip = set()
        if s.kind == "odom":
            upd = np.asarray(s.update_vector, bool)
            if not upd[:6].any():
                skip |= {"pose", "pose_cov"}
            if not upd[6:12].any():
                skip |= {"twist", "twist_cov"}
        out = skip if out is None else out & skip
    return frozenset(out or ())


def sensor_series(sensor: SensorConfig, td: TopicArrays):
    """The sensor's input series from a decoded topic (stamps in record order)."""
    log_t = td.log_t_ns
    cat = dict(td.fields)
    if sensor.kind == "odom" and not np.any(np.asarray(sensor.update_vector, bool)[:6]):
        cat.pop("pose_cov", None)  # no pose stream: odom_streams never reads the pose covariance
    frame = td.one_string("frame", "frame_id")
    t = td.stamp_ns
    n = len(t)
    if sensor.kind == "odom":  # fields left undecoded (skipped_fields): never read, stand-ins without copies
        cat.setdefault("pose", np.broadcast_to(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (n, 7)))
        cat.setdefault("twist", np.broadcast_to(np.zeros(6), (n, 6)))
        cat.setdefault("twist_cov", np.broadcast_to(np.zeros(36), (n, 36)))
    if sensor.kind == "pose":
        cov = cat["pose_cov"].reshape(n, 6, 6) if "pose_cov" in cat else None
        pose = cat["pose"]
        return Trajectory(t, pose[:, :3], pose[:, 3:7], cov, frame=frame, log_t_ns=log_t)
    if sensor.kind == "twist":
        tw = cat["twist"]
        cov = cat["twist_cov"].reshape(n, 6, 6) if "twist_cov" in cat else None
        return TwistSeries(t, tw[:, :3], tw[:, 3:], cov, frame, log_t)
    if sensor.kind == "odom":
        child = td.one_string("child", "child_frame_id")
        pose = cat["pose"]
        pose_cov = cat["pose_cov"].reshape(n, 6, 6) if "pose_cov" in cat else None
        traj = Trajectory(t, pose[:, :3], pose[:, 3:7], pose_cov, frame=frame, child_frame=child)
        tw = cat["twist"]
        twist = TwistSeries(t, tw[:, :3], tw[:, 3:], cat["twist_cov"].reshape(n, 6, 6), child, log_t)
        return OdometrySeries(traj, twist, log_t)
    return ImuSeries(
        t,
        cat["orientation"],
        cat["orientation_cov"].reshape(n, 3, 3),
        cat["angular_velocity"],
        cat["angular_velocity_cov"].reshape(n, 3, 3),
        cat["linear_acceleration"],
        cat["linear_acceleration_cov"].reshape(n, 3, 3),
        frame,
        log_t,
    )


def static_transforms(td: TopicArrays | None) -> list[StaticTransform]:
    """Every transform of a decoded /tf_static topic, in message order."""
    if td is None:
        return []
    pose = td.fields["pose"]
    frames, children = td.values("frame"), td.values("child")
    return [
        StaticTransform(frames[i], children[i], tuple(pose[i, :3].tolist()), tuple(pose[i, 3:7].tolist()))
        for i in range(len(td))
    ]


def check_types(topics: dict[str, str], sensors: list[SensorConfig], norm) -> None:
    """InputError when a sensor's topic carries a type its kind cannot read."""
    for s in sensors:
        topic = norm(s.topic)
        typ = topics[topic]
        if typ not in KIND_TYPES[s.kind]:
            raise InputError(
                f"{topic} ({s.name}) carries {typ}; a {s.kind} input needs {' or '.join(KIND_TYPES[s.kind])}"
            )
