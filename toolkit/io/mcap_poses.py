"""The pose and GPS topics `toolkit fuse` reads, as Trajectory values and GPS fixes (on the one topic reader).

Both ROS 2 (cdr) and ROS 1 (ros1) encoded channels are read. A missing required topic is a
MissingTopicError naming it and carrying the topics present.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolkit.errors import InputError, MissingTopicError
from toolkit.io.topics import GPS_TYPE, POSE_TYPES, TopicArrays, norm_topic, open_topics, pose_columns
from toolkit.trajectory import Trajectory

FUSE_TYPES = (*(t for t in POSE_TYPES if t != "tf2_msgs/msg/TFMessage"), GPS_TYPE)


@dataclass
class TopicData:
    """Poses per topic, GPS fixes per topic ((t_ns, (N, 3) lat_deg, lon_deg, alt_m)), file metadata."""

    streams: dict[str, Trajectory] = field(default_factory=dict)
    gps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def read_topics(path: str | Path, topics: list[str], optional: list[str] | tuple[str, ...] = ()) -> TopicData:
    """Poses of every topic in `topics` (all required) and of `optional` pose/GPS topics that exist."""
    p = Path(path)
    out = TopicData()
    with open_topics(p) as src:
        try:
            src.require(topics)
        except MissingTopicError as err:
            raise MissingTopicError(
                f"{p}: missing the topic(s) fuse needs: {', '.join(err.missing)}; present: {src.present()}",
                err.missing,
                err.present,
            ) from None
        wanted = [t for t in (*topics, *optional) if norm_topic(t) in src.topics]
        for t in wanted:
            if src.topics[norm_topic(t)] not in FUSE_TYPES:
                raise InputError(f"{p}: topic {t} carries {src.topics[norm_topic(t)]}, not a pose or NavSatFix")
        data = src.read(wanted, {t: frozenset({"twist", "twist_cov", "position_cov"}) for t in wanted})
        out.metadata = src.metadata
    for t in wanted:
        td = data.get(norm_topic(t))
        if td is None:
            if t in topics:
                raise InputError(f"{p}: topic {t} has no messages")
            continue
        if td.msgtype == GPS_TYPE:
            out.gps[t] = _gps_fixes(td)
        else:
            out.streams[t] = _poses(t, td)
    return out


def _poses(topic: str, td: TopicArrays) -> Trajectory:
    """The topic's poses sorted by header stamp, non-finite ones dropped, quaternions normalized."""
    t, pos, q, cov = pose_columns(td)
    frame = td.strings["frame"][0][td.strings["frame"][1][0]]
    child = td.strings["child"][0][td.strings["child"][1][0]] if "child" in td.strings else "base_link"
    if cov is not None and not np.any(cov):
        cov = None
    bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(q).all(axis=1))
    keep = np.argsort(t, kind="stable")
    keep = keep[~bad[keep]]
    t, pos, q, cov = t[keep], pos[keep], q[keep], None if cov is None else cov[keep]
    qn = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(qn < 1e-6):
        raise InputError(f"topic {topic}: zero quaternion in {int((qn < 1e-6).sum())} message(s)")
    meta = {"topic": topic, "msgtype": td.msgtype, "dropped_non_finite": int(bad.sum())}
    return Trajectory(t, pos, q / qn, cov, frame=frame.lstrip("/") or "map", child_frame=child.lstrip("/"), meta=meta)


def _gps_fixes(td: TopicArrays) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and (lat, lon, alt) of the finite fixes, sorted by header stamp."""
    order = np.argsort(td.stamp_ns, kind="stable")
    t, lla = td.stamp_ns[order], td.fields["lla"][order]
    ok = np.isfinite(lla).all(axis=1)
    return t[ok], lla[ok]
