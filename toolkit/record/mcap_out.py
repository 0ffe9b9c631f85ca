"""Write one fuse run to an MCAP of ROS 2 messages, readable by rosbags, evo, Foxglove and ROS 2 tools.

Topics ("/" + the FuseResult stream name, all in the global `map` frame):
- /smart/ground_truth, /follower/ground_truth: geometry_msgs/PoseStamped
- /smart/raw, /follower/raw, /follower/noisy_raw, /follower/perceived: geometry_msgs/PoseWithCovarianceStamped
- /follower/node1, /follower/node2, /follower/baseline: nav_msgs/Odometry with pose and twist covariance
  (child frame base_link; the twist in the body frame, as robot_localization publishes it)
- /follower/smoother (with [smoother] on): nav_msgs/Odometry at the keyframes, the pose covariance its
  marginal at the ellipsoid rate (record.covariance_rate_hz) and NaN between, no twist
- /tf: tf2_msgs/TFMessage, map -> odom (from node 2 and node 1) and odom -> base_link (node 1)
- with perception.source = "lidar" (FuseResult.detections), one message per LiDAR revolution, the types and
  layout of `toolkit detect`'s file (toolkit.record.detection_msgs), frame base_link (the follower's body):
  /follower/detections (vision_msgs/Detection3DArray: every fitted box, class_id lead for the associated one),
  /follower/detections/markers (visualization_msgs/MarkerArray: the boxes as CUBEs and the V2V gate),
  /follower/lead/relative_pose and /follower/lead/predicted_relative_pose (PoseWithCovarianceStamped: the
  associated relative pose and its V2V prediction)
The resolved configuration, the metrics and the run facts are MCAP metadata records (`fuse_config`
with dotted keys, toolkit.record.flatten, `fuse_metrics`, `fuse_run`). Messages are serialized columnar
(toolkit.ros.records: byte-identical to rosbags' serializer) and the file is written atomically.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.model import FuseResult
from toolkit.record.detection_msgs import POSE_COV, TF, DetectionTopics, Encoded, encode_series
from toolkit.record.flatten import text_config
from toolkit.record.rrd_paths import FUSED_STREAMS
from toolkit.ros import layout as rl
from toolkit.ros.columns import starts_of
from toolkit.ros.records import records_for, set_stamps, set_vector
from toolkit.trajectory import Trajectory

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TRUTH = ("smart/ground_truth", "follower/ground_truth")
# with LiDAR perception: the messages of `toolkit detect` (toolkit.record.detection_msgs), under the role's name
DETECTION_TOPICS = DetectionTopics(
    detections="/follower/detections",
    markers="/follower/detections/markers",
    relative="/follower/lead/relative_pose",
    predicted="/follower/lead/predicted_relative_pose",
    perceived="/follower/perceived",
)


def _strings(msgtype: str, frame: str, child: str = "") -> dict[str, str | int]:
    if msgtype == TF:
        return {"transforms": 1, "transforms.0.header.frame_id": frame, "transforms.0.child_frame_id": child}
    if msgtype == ODOMETRY:
        return {"header.frame_id": frame, "child_frame_id": child}
    return {"header.frame_id": frame}


def _fill_pose(rec: np.ndarray, msgtype: str, traj: Trajectory) -> None:
    set_stamps(rec, traj.t_ns)
    pose = "pose" if msgtype == POSE_STAMPED else "pose.pose"
    set_vector(rec, f"{pose}.position", traj.p)
    set_vector(rec, f"{pose}.orientation", traj.q)
    if msgtype != POSE_STAMPED and traj.cov is not None:
        rec["pose.covariance"] = traj.cov.reshape(-1, 36)


def _fill_odometry(rec: np.ndarray, traj: Trajectory) -> None:
    _fill_pose(rec, ODOMETRY, traj)
    if traj.twist is not None:
        set_vector(rec, "twist.twist.linear", traj.twist[:, :3])
        set_vector(rec, "twist.twist.angular", traj.twist[:, 3:6])
    if traj.twist_cov is not None:
        rec["twist.covariance"] = traj.twist_cov.reshape(-1, 36)


def _fill_tf(rec: np.ndarray, t_ns: np.ndarray, p: np.ndarray, q: np.ndarray) -> None:
    set_stamps(rec, t_ns, header="transforms.0.header")
    set_vector(rec, "transforms.0.transform.translation", p)
    set_vector(rec, "transforms.0.transform.rotation", q)


def _message_plan(result: FuseResult) -> list[tuple[str, str, np.ndarray, dict[str, str], Any]]:
    """(topic, msgtype, t_ns, string fields, fill(rec)) of every topic of the file, in file order."""
    plan: list[tuple[str, str, np.ndarray, dict[str, str], Any]] = []
    for name, traj in result.streams.items():
        if len(traj) == 0:
            continue
        frame, topic = traj.frame or "map", "/" + name
        if name in FUSED_STREAMS:
            strings = _strings(ODOMETRY, frame, traj.child_frame or "base_link")
            plan.append((topic, ODOMETRY, traj.t_ns, strings, lambda r, tr=traj: _fill_odometry(r, tr)))
        else:
            msgtype = POSE_STAMPED if name in TRUTH else POSE_COV
            fill = lambda r, tr=traj, mt=msgtype: _fill_pose(r, mt, tr)  # noqa: E731
            plan.append((topic, msgtype, traj.t_ns, _strings(msgtype, frame), fill))
    for tf in result.transforms:  # map -> odom, odom -> base_link
        fill = lambda r, tf=tf: _fill_tf(r, tf.t_ns, tf.p, tf.q)  # noqa: E731
        plan.append(("/tf", TF, tf.t_ns, _strings(TF, tf.frame, tf.child_frame), fill))
    return plan


def write_fuse_mcap(
    path: Path | str, result: FuseResult, force: bool = True, chunk_bytes: int = 4 << 20, name: Path | None = None
) -> Path:
    """Write every stream of `result` as ROS 2 messages to `path` (atomic; see the module docstring); `name`:
    the file named in messages when `path` is a temporary name."""
    from toolkit.io.mcap_writer import McapWriter

    target = Path(path)
    check_writable(target, force)
    if not result.streams:
        raise InputError("nothing to record: the fuse result holds no stream")
    plan = _message_plan(result)
    # every message of the file serialized into one zeroed buffer, topic after topic (each topic's records are
    # fixed-size rows: CDR header + fields), so the chunks below are cut out of it without further copies
    widths = [rl.plan(mt, "cdr", st).size for _tp, mt, _t, st, _f in plan]
    counts = [len(t) for _tp, _mt, t, _st, _f in plan]
    base = np.cumsum([0, *(np.array(widths, dtype=np.int64) * np.array(counts, dtype=np.int64))])  # topic starts
    data = np.zeros(int(base[-1]), dtype=np.uint8)
    for i, (_tp, mt, _t, st, fill) in enumerate(plan):
        rec, _lay = records_for(mt, "cdr", counts[i], st, buffer=data[base[i] : base[i + 1]])
        fill(rec)
    lengths = np.repeat(np.array(widths, dtype=np.int64), counts)
    offsets = starts_of(lengths)  # the records lie back to back
    t_all = np.concatenate([t for _tp, _mt, t, _st, _f in plan]).astype(np.int64, copy=False)
    encoded = detection_topics(result)
    if encoded:  # the detections' messages (variable-size, serialized by record.detection_msgs) after the poses'
        base_det = np.cumsum([len(data)] + [len(e.payloads.buf) for e in encoded])
        data = np.concatenate([data, *(e.payloads.buf for e in encoded)])
        offsets = np.concatenate([offsets, *(e.payloads.off + b for e, b in zip(encoded, base_det, strict=False))])
        lengths = np.concatenate([lengths, *(e.payloads.length for e in encoded)])
        t_all = np.concatenate([t_all, *(np.asarray(e.t_ns, np.int64) for e in encoded)])
    with McapWriter(target, force=force, profile="ros2", batched=True, chunk_size=chunk_bytes, name=name) as w:
        cids = [w.channel_id(tp, mt) for tp, mt, _t, _st, _f in plan]
        cids += [w.channel_id(e.topic, e.msgtype) for e in encoded]
        ch = np.repeat(np.array(cids, dtype=np.int64), counts + [len(e.t_ns) for e in encoded])
        # messages in log-time order across topics (what players and Foxglove expect), ~chunk_bytes a chunk
        w.write_in_time_order(ch, t_all, data, offsets, lengths)
        w.metadata("fuse_config", text_config(result.config))
        w.metadata("fuse_metrics", {k: repr(float(v)) for k, v in result.metrics.items()})
        w.metadata("fuse_run", _run_facts(result))
    return target


def detection_topics(result: FuseResult) -> list[Encoded]:
    """The detections' topics of the run (none without `result.detections`), named by role like the rest of the
    file: the boxes, markers and relative poses in the follower's body frame `base_link`."""
    series = result.detections
    if series is None or len(series.t_ns) == 0:
        return []
    return encode_series(series, DETECTION_TOPICS)


def _run_facts(result: FuseResult) -> dict[str, Any]:
    facts: dict[str, Any] = {f"timing_s.{k}": f"{v:.6f}" for k, v in result.timings_s.items()}
    facts["origin_enu_m"] = json.dumps([float(x) for x in result.origin_enu_m])
    facts["streams"] = ",".join(result.streams)
    return facts
