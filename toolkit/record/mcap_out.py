"""Write one fuse run to an MCAP of ROS 2 messages, readable by rosbags, evo, Foxglove and ROS 2 tools.

Topics ("/" + the FuseResult stream name, all in the global `map` frame):
- /smart/ground_truth, /follower/ground_truth: geometry_msgs/PoseStamped
- /smart/raw, /follower/raw, /follower/noisy_raw, /follower/perceived: geometry_msgs/PoseWithCovarianceStamped
- /follower/node1, /follower/node2, /follower/baseline: nav_msgs/Odometry with pose and twist covariance
  (child frame base_link; the twist in the body frame, as robot_localization publishes it)
- /tf: tf2_msgs/TFMessage, map -> odom (from node 2 and node 1) and odom -> base_link (node 1)
The resolved configuration, the metrics and the run facts are MCAP metadata records (`fuse_config`
with dotted keys, `fuse_metrics`, `fuse_run`). Messages are serialized columnar
(toolkit.io.cdr_columns: byte-identical to rosbags' serializer) and the file is written atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.io import cdr_columns as cc
from toolkit.io.atomic import check_writable
from toolkit.record.model import FuseResult
from toolkit.trajectory import Trajectory

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
FUSED = ("follower/node1", "follower/node2", "follower/baseline")
TRUTH = ("smart/ground_truth", "follower/ground_truth")


def topic_of(stream: str) -> str:
    return "/" + stream


def flat_config(config: dict, prefix: str = "") -> dict[str, str]:
    """Dotted keys -> TOML-like text values (lists as JSON, inf as `inf`)."""
    out: dict[str, str] = {}
    for k, v in config.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flat_config(v, key + "."))
        elif isinstance(v, bool):
            out[key] = "true" if v else "false"
        elif isinstance(v, float) and math.isinf(v):
            out[key] = "inf" if v > 0 else "-inf"
        elif isinstance(v, list | tuple):
            out[key] = json.dumps(list(v))
        else:
            out[key] = str(v)
    return out


def _pose_records(msgtype: str, traj: Trajectory, frame: str, child: str = "") -> tuple[np.ndarray, cc.Layout]:
    strings = {"frame_id": frame}
    if msgtype == ODOMETRY:
        strings["child_frame_id"] = child
    rec, lay = cc.new_records(msgtype, len(traj), strings)
    cc.set_stamps(rec, traj.t_ns)
    for i, k in enumerate(("px", "py", "pz")):
        rec[k] = traj.p[:, i]
    for i, k in enumerate(("qx", "qy", "qz", "qw")):
        rec[k] = traj.q[:, i]
    if msgtype != POSE_STAMPED and traj.cov is not None:
        rec["pose_cov"] = traj.cov.reshape(-1, 36)
    return rec, lay


def _odometry_records(traj: Trajectory) -> tuple[np.ndarray, cc.Layout]:
    rec, lay = _pose_records(ODOMETRY, traj, traj.frame or "map", traj.child_frame or "base_link")
    twist = traj.meta.get("twist")
    if twist is not None:
        for i, k in enumerate(("vx", "vy", "vz", "wx", "wy", "wz")):
            rec[k] = twist[:, i]
    tcov = traj.meta.get("twist_cov")
    if tcov is not None:
        rec["twist_cov"] = np.asarray(tcov).reshape(-1, 36)
    return rec, lay


def _tf_records(t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, parent: str, child: str):
    rec, lay = cc.new_records(TF, len(t_ns), {"frame_id": parent, "child_frame_id": child})
    cc.set_stamps(rec, t_ns)
    for i, k in enumerate(("tx", "ty", "tz")):
        rec[k] = p[:, i]
    for i, k in enumerate(("qx", "qy", "qz", "qw")):
        rec[k] = q[:, i]
    return rec, lay


def tf_series(result: FuseResult) -> list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]]:
    """(parent, child, t_ns, p, q) of map -> odom and odom -> base_link, from nodes 1 and 2."""
    node1 = result.streams.get("follower/node1")
    node2 = result.streams.get("follower/node2")
    if node1 is None or "map_to_odom_p" not in node1.meta:
        return []
    p_wl = np.asarray(node1.meta["map_to_odom_p"], dtype=np.float64)
    q_wl = np.asarray(node1.meta["map_to_odom_q"], dtype=np.float64)
    pi, qi = geo.invert(p_wl, q_wl)
    p1, q1 = geo.compose(np.broadcast_to(pi, node1.p.shape), np.broadcast_to(qi, node1.q.shape), node1.p, node1.q)
    out = [("odom", "base_link", node1.t_ns, p1, q1)]
    if node2 is not None and len(node2):
        from toolkit.pipeline import map_to_odom_series

        m2o = map_to_odom_series(node2, Trajectory(node1.t_ns, p1, q1))
        out.insert(0, ("map", "odom", m2o.t_ns, m2o.p, m2o.q))
    return out


def _rows(rec: np.ndarray, lay: cc.Layout) -> np.ndarray:
    """(n, prefix + itemsize) uint8: each record's serialized bytes, CDR header included."""
    n, size = len(rec), lay.dtype.itemsize
    out = np.empty((n, len(lay.prefix) + size), dtype=np.uint8)
    out[:, : len(lay.prefix)] = np.frombuffer(lay.prefix, dtype=np.uint8)
    out[:, len(lay.prefix) :] = np.ascontiguousarray(rec).view(np.uint8).reshape(n, size)
    return out


def write_fuse_mcap(path: Path | str, result: FuseResult, force: bool = True, chunk_bytes: int = 4 << 20) -> Path:
    """Write every stream of `result` as ROS 2 messages to `path` (atomic; see the module docstring)."""
    from toolkit.io.mcap_writer import McapWriter

    target = Path(path)
    check_writable(target, force)
    if not result.streams:
        raise InputError("nothing to record: the fuse result holds no stream")
    batches: list[tuple[str, str, np.ndarray, np.ndarray]] = []  # topic, type, t_ns, (n, L) bytes
    for name, traj in result.streams.items():
        if len(traj) == 0:
            continue
        if name in FUSED:
            rec, lay = _odometry_records(traj)
            msgtype = ODOMETRY
        elif name in TRUTH:
            rec, lay = _pose_records(POSE_STAMPED, traj, traj.frame or "map")
            msgtype = POSE_STAMPED
        else:
            rec, lay = _pose_records(POSE_COV, traj, traj.frame or "map")
            msgtype = POSE_COV
        batches.append((topic_of(name), msgtype, traj.t_ns, _rows(rec, lay)))
    for parent, child, t, p, q in tf_series(result):
        rec, lay = _tf_records(t, p, q, parent, child)
        batches.append(("/tf", TF, t, _rows(rec, lay)))
    with McapWriter(target, force=force, profile="ros2", batched=True, chunk_size=chunk_bytes) as w:
        cids = np.array([w.channel_id(topic, msgtype) for topic, msgtype, _t, _d in batches], dtype=np.int64)
        data = np.concatenate([b[3].reshape(-1) for b in batches])
        lengths = np.concatenate([np.full(len(b[2]), b[3].shape[1], dtype=np.int64) for b in batches])
        offsets = np.zeros(len(lengths), dtype=np.int64)
        np.cumsum(lengths[:-1], out=offsets[1:])
        t_all = np.concatenate([b[2] for b in batches])
        ch = np.concatenate([np.full(len(b[2]), cids[i]) for i, b in enumerate(batches)])
        # messages in log-time order across topics (what players and Foxglove expect), ~chunk_bytes a chunk
        order = np.argsort(t_all, kind="stable")
        cum = np.cumsum(lengths[order])
        cuts = np.searchsorted(cum, np.arange(chunk_bytes, int(cum[-1]) + chunk_bytes, chunk_bytes), side="right")
        lo = 0
        for hi in [*np.unique(np.clip(cuts, 1, len(order))).tolist(), len(order)]:
            if hi <= lo:
                continue
            sel = order[lo:hi]
            w.write_batch(ch[sel], t_all[sel], data, offsets[sel], lengths[sel])
            lo = hi
        w.metadata("fuse_config", flat_config(result.config))
        w.metadata("fuse_metrics", {k: repr(float(v)) for k, v in result.metrics.items()})
        w.metadata("fuse_run", _run_facts(result))
    return target


def _run_facts(result: FuseResult) -> dict[str, Any]:
    facts: dict[str, Any] = {f"timing_s.{k}": f"{v:.6f}" for k, v in result.timings_s.items()}
    facts["origin_enu_m"] = json.dumps([float(x) for x in result.origin_enu_m])
    facts["streams"] = ",".join(result.streams)
    return facts
