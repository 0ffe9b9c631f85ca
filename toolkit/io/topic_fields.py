"""Reader names for the columns of a decoded topic (toolkit.ros.columns): runs of values as (n, k) arrays.

A message type is a std_msgs/Header followed by strings and fixed-size values (or one sequence of such
messages: tf2_msgs/TFMessage's transforms, one row per element). Runs of values get reader names (GROUPS:
"pose" is position and orientation, 7 float64); other values keep their field path; header.frame_id is
"frame", child_frame_id "child".
"""

from __future__ import annotations

import functools

import numpy as np
from rosbags.typesys.base import TypesysError

from toolkit.errors import InputError
from toolkit.ros import columns
from toolkit.ros.layout import list_fields

# reader names for runs of values: type -> name -> (path of the first value, number of values)
_POSE = {"pose": ("pose.position.x", 7)}
_POSE_COV = {"pose": ("pose.pose.position.x", 7), "pose_cov": ("pose.covariance", 36)}
_TWIST_COV = {"twist": ("twist.twist.linear.x", 6), "twist_cov": ("twist.covariance", 36)}
GROUPS: dict[str, dict[str, tuple[str, int]]] = {
    "geometry_msgs/msg/PoseStamped": _POSE,
    "geometry_msgs/msg/PoseWithCovarianceStamped": _POSE_COV,
    "geometry_msgs/msg/TransformStamped": {"pose": ("transform.translation.x", 7)},
    "nav_msgs/msg/Odometry": {**_POSE_COV, **_TWIST_COV},
    "geometry_msgs/msg/TwistWithCovarianceStamped": _TWIST_COV,
    "geometry_msgs/msg/TwistStamped": {"twist": ("twist.linear.x", 6)},
    "sensor_msgs/msg/Imu": {
        "orientation": ("orientation.x", 4),
        "orientation_cov": ("orientation_covariance", 9),
        "angular_velocity": ("angular_velocity.x", 3),
        "angular_velocity_cov": ("angular_velocity_covariance", 9),
        "linear_acceleration": ("linear_acceleration.x", 3),
        "linear_acceleration_cov": ("linear_acceleration_covariance", 9),
    },
    "sensor_msgs/msg/NavSatFix": {
        "status": ("status.status", 1),
        "service": ("status.service", 1),
        "lla": ("latitude", 3),
        "position_cov": ("position_covariance", 9),
        "position_cov_type": ("position_covariance_type", 1),
    },
}
STRING_NAMES = {"header.frame_id": "frame", "child_frame_id": "child"}
_HEADER = ("header.seq", "header.stamp.sec", "header.stamp.nanosec", "header.frame_id")


Plan = tuple[str, tuple[tuple[str, tuple[str, ...]], ...], tuple[tuple[str, str], ...]]


@functools.cache
def plan(msgtype: str, encoding: str) -> Plan:
    """(row prefix, runs: (name, column paths), strings: (name, column path)) of a message type: prefix is
    "" for a message, "<sequence>[]." for a message that is one sequence of messages. ValueError for a type
    that does not start with a std_msgs/Header or holds other sequences."""
    flat = list_fields(msgtype, encoding)
    prefix, rowtype = "", msgtype
    if flat[0].kind == "sequence" and "/" in flat[0].ros_type and all(f.within == flat[0].path for f in flat[1:]):
        prefix, rowtype = flat[0].path + "[].", flat[0].ros_type
        flat = flat[1:]
    paths = [f.path.removeprefix(prefix) for f in flat]
    head = [p for p in paths[:4] if p in _HEADER]
    if head != [p for p in _HEADER if encoding == "ros1" or p != "header.seq"]:
        raise ValueError(f"{msgtype}: does not start with a std_msgs/Header")
    starts = {first: (name, k) for name, (first, k) in GROUPS.get(rowtype, {}).items()}
    runs: list[tuple[str, tuple[str, ...]]] = []
    strings: list[tuple[str, str]] = [("frame", prefix + "header.frame_id")]
    i = len(head)
    while i < len(flat):
        f, p = flat[i], paths[i]
        if f.kind == "string":
            strings.append((STRING_NAMES.get(p, p), f.path))
            i += 1
            continue
        if f.kind not in ("primitive", "array"):
            raise ValueError(f"{msgtype}: {p} is a {f.kind}")
        name, k = starts.get(p, (p, f.count))
        got, run = 0, []
        while got < k:  # a run of values of one type
            g = flat[i]
            if g.kind not in ("primitive", "array") or g.dtype != f.dtype:
                raise ValueError(f"{msgtype}: {name} is not {k} values of one type")
            got += g.count
            run.append(g.path)
            i += 1
        runs.append((name, tuple(run)))
    return prefix, tuple(runs), tuple(strings)


def can_decode(msgtype: str) -> bool:
    """Whether `decode` reads this message type."""
    try:
        plan(msgtype, "cdr")
    except (ValueError, KeyError, TypesysError):
        return False
    return True


def unique_strings(values: np.ndarray) -> tuple[list[str], np.ndarray]:
    """A (n,) bytes column as (unique strings, each row's index into them)."""
    if len(values) == 0:
        return [], np.zeros(0, np.int64)
    if np.all(values == values[0]):  # the usual case: one frame id per topic
        uniq, inv = values[:1], np.zeros(len(values), np.int64)
    else:
        uniq, inv = np.unique(values, return_inverse=True)
    return [bytes(u).decode("utf-8", "replace") for u in uniq], inv.reshape(-1).astype(np.int64, copy=False)


def decode(
    buf: np.ndarray,
    off: np.ndarray,
    length: np.ndarray,
    msgtype: str,
    encoding: str,
    topic: str,
    skip: frozenset[str] = frozenset(),
) -> dict:
    """Fields of n serialized messages (payload i = buf[off[i]:off[i]+length[i]]): stamp_ns (n,), strings as
    (unique values, per-row index), one (n, k) array per run of values not in `skip`; for a sequence type,
    one row per element and `message`, the message each row came from."""
    prefix, runs, strings = plan(msgtype, encoding)
    try:
        cols = columns.decode(buf, off, length, msgtype, encoding)
    except InputError as err:
        raise InputError(f"{topic}: {err}") from None
    sec = cols[prefix + "header.stamp.sec"]
    sec = (sec.view(np.uint32) if encoding == "ros1" else sec).astype(np.int64)  # ROS 1 time is unsigned
    out: dict = {"stamp_ns": sec * 1_000_000_000 + cols[prefix + "header.stamp.nanosec"]}
    for name, path in strings:
        out[name] = unique_strings(cols[path])
    for name, paths in runs:
        if name in skip:
            continue
        if len(paths) == 1:
            v = cols[paths[0]]
            out[name] = v.reshape(len(v), -1)
        else:
            out[name] = np.column_stack([cols[p] for p in paths])
    if prefix:
        counts = cols[prefix[:-3] + "#n"]
        out["message"] = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    return out
