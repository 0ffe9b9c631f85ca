"""Perceived poses brought by the user (perception.source = "topic"): a geometry_msgs/PoseWithCovarianceStamped
topic of the input, read through the one topic reader (toolkit.io.topics), as T_W^C with its covariance."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.errors import InputError, MissingTopicError
from toolkit.io.topics import norm_topic, open_topics, pose_columns
from toolkit.trajectory import Trajectory

POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"


def read_perceived_topic(
    path: Path | str, topic: str, t0_ns: int, t1_ns: int, frame: str = "map", child_frame: str = "base_link"
) -> Trajectory:
    """The poses of `topic` (PoseWithCovarianceStamped, header stamps on the input's timeline) stamped in
    [t0_ns, t1_ns], sorted by stamp. InputError: the topic absent (naming the PoseWithCovarianceStamped topics
    there are), of another type (naming it), without messages in the window, or with a non-positive variance."""
    name = norm_topic(topic)
    with open_topics(path) as src:
        if name not in src.topics:
            have = src.present([POSE_WITH_COVARIANCE])
            raise MissingTopicError(
                f"{path}: no topic {name} (perception.topic); PoseWithCovarianceStamped topics here: {have}",
                (name,),
                src.topics,
            )
        msgtype = src.topics[name]
        if msgtype != POSE_WITH_COVARIANCE:
            raise InputError(
                f"{path}: perception.topic {name} carries {msgtype}; perceived poses must be {POSE_WITH_COVARIANCE} "
                "(a pose with its covariance)"
            )
        data = src.read([name]).get(name)
    if data is None or len(data) == 0:
        raise InputError(f"{path}: perception.topic {name} has no messages")
    t, p, q, cov = pose_columns(data)
    order = np.argsort(t, kind="stable")
    keep = order[(t[order] >= t0_ns) & (t[order] <= t1_ns)]
    if len(keep) == 0:
        raise InputError(
            f"{path}: none of the {len(t)} poses of perception.topic {name} falls in the fuse window "
            f"({t0_ns * 1e-9:.3f} .. {t1_ns * 1e-9:.3f} s); check its header stamps (GPS time, as the converted input)"
        )
    c = cov[keep]
    diag = np.diagonal(c, axis1=1, axis2=2)
    if not (np.isfinite(c).all() and (diag[:, [0, 1, 5]] > 0).all()):
        raise InputError(
            f"{path}: perception.topic {name} has poses with a non-positive or non-finite x, y or yaw variance; "
            "every perceived pose needs its covariance"
        )
    return Trajectory(
        t[keep].copy(), p[keep].copy(), q[keep].copy(), np.ascontiguousarray(c), frame=frame, child_frame=child_frame
    )
