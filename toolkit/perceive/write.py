"""The detections MCAP of `toolkit detect`: what LiDAR detection made of each of the follower's revolutions, as
ROS 2 messages (CDR) that Foxglove, Rerun, rosbags and ROS 2 tools read.

Topics: the DetectionSeries topics of toolkit.record.detection_msgs (/v<F>/detections, /v<F>/detections/markers,
/v<F>/lead/relative_pose, /v<F>/lead/predicted_relative_pose; frame `base_link`), and
- /v<F>/perceived_pose: geometry_msgs/msg/PoseWithCovarianceStamped, frame `map`: the follower's perceived
  world pose T_W^C with its propagated covariance (what `perception.source = "topic"` of fuse reads);
- /tf: tf2_msgs/msg/TFMessage, map -> base_link at each revolution from the follower estimate the V2V
  prediction used (so a viewer places the body-frame boxes in the world).
Metadata records: `detect_report` (toolkit.perceive.report's JSON under key `json`), `detect_config` (the
resolved keys), `detect_run` (input, sensors, follower topic, window). Written atomically
(toolkit.io.mcap_writer): nothing appears under the name unless all of it was written.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from toolkit.model import DetectionSeries
from toolkit.record.detection_msgs import (
    BODY_FRAME,
    POSE_COV,
    TF,
    WORLD_FRAME,
    DetectionTopics,
    Encoded,
    encode_series,
    pose_cov_payloads,
    tf_payloads,
)
from toolkit.trajectory import Trajectory


def encode_detections(
    series: DetectionSeries,
    perceived: Trajectory,
    topics: DetectionTopics,
    box_origin_m: np.ndarray | None = None,
    box_cov: np.ndarray | None = None,
    follower_estimate: Trajectory | None = None,
    observed_t_ns: np.ndarray | None = None,
) -> list[Encoded]:
    """Every topic of the detections MCAP, serialized: the series' (encode_series), the perceived poses and,
    with `follower_estimate` (the follower's poses at the revolutions), /tf map -> base_link."""
    out = encode_series(series, topics, box_origin_m, box_cov, observed_t_ns)
    pcov = perceived.cov if perceived.cov is not None else np.zeros((len(perceived), 6, 6))
    payloads = pose_cov_payloads(perceived.t_ns, perceived.p, perceived.q, pcov, perceived.frame or WORLD_FRAME)
    out.append(Encoded(topics.perceived, POSE_COV, perceived.t_ns, payloads))
    if follower_estimate is not None and len(follower_estimate):
        tf = tf_payloads(follower_estimate, WORLD_FRAME, BODY_FRAME)
        out.append(Encoded(topics.tf, TF, follower_estimate.t_ns, tf))
    return out


def write_detections_mcap(
    path: str | os.PathLike[str],
    encoded: list[Encoded],
    metadata: dict[str, dict[str, str]] | None = None,
    force: bool = False,
    chunk_bytes: int = 4 << 20,
    name: Path | None = None,
) -> Path:
    """Write the encoded topics to `path` (atomic: nothing under that name unless all of it is written), messages
    in log-time order across topics, plus the metadata records; `name`: the file named in messages when `path`
    is a temporary name (toolkit.io.atomic.OutputGroup)."""
    from toolkit.io.mcap_writer import McapWriter

    target = Path(path)
    bases = np.cumsum([0] + [len(e.payloads.buf) for e in encoded])
    data = np.concatenate([e.payloads.buf for e in encoded]) if encoded else np.zeros(0, np.uint8)
    offsets = np.concatenate(
        [e.payloads.off + base for e, base in zip(encoded, bases, strict=False)] or [np.zeros(0, np.int64)]
    )
    lengths = np.concatenate([e.payloads.length for e in encoded] or [np.zeros(0, np.int64)])
    t_all = np.concatenate([np.asarray(e.t_ns, np.int64) for e in encoded] or [np.zeros(0, np.int64)])
    with McapWriter(target, force=force, profile="ros2", batched=True, chunk_size=chunk_bytes, name=name) as w:
        cids = np.array([w.channel_id(e.topic, e.msgtype) for e in encoded], dtype=np.int64)
        ch = np.repeat(cids, [len(e.t_ns) for e in encoded])
        w.write_in_time_order(ch, t_all, data, offsets, lengths)
        for name, values in (metadata or {}).items():
            w.metadata(name, values)
    return target
