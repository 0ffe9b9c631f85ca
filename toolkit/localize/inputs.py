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


def known_frames(config, transforms=()) -> frozenset[str]:
    """The frame names the parameters and static transforms (the file's, --tf, the params') speak of."""
    names = {config.map_frame, config.odom_frame, config.base_link_frame, config.world}
    for t in (*config.static_transforms, *transforms):
        names |= {t.parent, t.child}
    return frozenset(names)


def resolve_frame(frame: str, topic: str, known: frozenset[str]) -> str:
    """A message's frame id as the parameters name it: convert gives each vehicle's frames the tf prefix of its
    namespace (`v2/imu` on /v2/imu), as a multi-robot ROS setup does; params written for the bare Ford names
    (base_link_frame body, --tf '... body imu') resolve it relative to the topic's namespace, as tf_prefix did.
    As recorded when the names known include it or lack its bare form."""
    ns = topic.strip("/").rpartition("/")[0]
    if frame in known or not ns or not frame.startswith(ns + "/"):
        return frame
    bare = frame[len(ns) + 1 :]
    return bare if bare in known else frame


def sensor_series(sensor: SensorConfig, td: TopicArrays, known: frozenset[str] = frozenset()):
    """The sensor's input series from a decoded topic (stamps in record order); frame ids resolved against the
    `known` frame names (resolve_frame)."""
    log_t = td.log_t_ns
    cat = dict(td.fields)
    if sensor.kind == "odom" and not np.any(np.asarray(sensor.update_vector, bool)[:6]):
        cat.pop("pose_cov", None)  # no pose stream: odom_streams never reads the pose covariance
    frame = resolve_frame(td.one_string("frame", "frame_id"), sensor.topic, known)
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
        child = resolve_frame(td.one_string("child", "child_frame_id"), sensor.topic, known)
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
