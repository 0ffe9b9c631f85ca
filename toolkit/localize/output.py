"""The output of `toolkit localize`: nav_msgs/Odometry and tf2_msgs/TFMessage CDR records, built all at once.

The layouts come from the typestore (toolkit.ros): every message of a run has the same frame ids, so
each is one constant prefix (CDR header, stamp slot, strings) followed by a block of float64 values.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from toolkit.io.mcap_writer import fixed_records
from toolkit.ros.layout import plan
from toolkit.ros.records import new_records, rows

ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True)
class _Template:
    """Messages of one type and frames: the constant bytes, where the stamp and the float64 block start."""

    head: np.ndarray  # the bytes before the float64 block
    stamp: int
    doubles: int
    size: int


@functools.cache
def _template(msgtype: str, frame: str, child: str) -> _Template:
    if msgtype == TF:
        pre, first, n = "transforms.0.", "transforms.0.transform.translation.x", 7
        sizes = {"transforms": 1, f"{pre}header.frame_id": frame, f"{pre}child_frame_id": child}
    else:
        pre, first, n = "", "pose.pose.position.x", 85
        sizes = {"header.frame_id": frame, "child_frame_id": child}
    layout = plan(msgtype, "cdr", sizes)
    start = layout.offset(first)
    if start + 8 * n != layout.size:
        raise AssertionError(f"{msgtype}: the float64 values are not one block at the end")
    row = rows(new_records(layout, 1, {k: v for k, v in sizes.items() if isinstance(v, str)}))[0]
    return _Template(row[:start].copy(), layout.offset(f"{pre}header.stamp.sec"), start, layout.size)


def _build(msgtype: str, frame: str, child: str, t_ns: np.ndarray, values: np.ndarray, out: np.ndarray | None):
    tpl = _template(msgtype, frame, child)
    n = len(t_ns)
    arr = np.zeros((n, tpl.size), np.uint8) if out is None else out
    arr[:, : tpl.doubles] = tpl.head
    _fill_stamp(arr, tpl.stamp, t_ns)
    arr[:, tpl.doubles :] = np.ascontiguousarray(values, np.float64).view(np.uint8).reshape(n, -1)
    return arr


def encode_odometry_cdr(
    t_ns: np.ndarray,
    state: np.ndarray,
    q: np.ndarray,
    pose_cov: np.ndarray,
    twist_cov: np.ndarray,
    frame: str,
    child: str,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(n, size) uint8: nav_msgs/msg/Odometry CDR messages, all built at once (into `out` when given: every
    byte of it is written)."""
    n = len(t_ns)
    d = np.empty((n, 85))
    d[:, 0:3] = state[:, 0:3]
    d[:, 3:7] = q
    d[:, 7:43] = pose_cov.reshape(n, 36)
    d[:, 43:49] = state[:, 6:12]
    d[:, 49:85] = twist_cov.reshape(n, 36)
    return _build(ODOMETRY, frame, child, t_ns, d, out)


def encode_tf_cdr(
    t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, frame: str, child: str, out: np.ndarray | None = None
) -> np.ndarray:
    """(n, size) uint8: tf2_msgs/msg/TFMessage CDR messages with one transform each (into `out` when given)."""
    return _build(TF, frame, child, t_ns, np.concatenate([p, q], axis=1), out)


def _fill_stamp(arr: np.ndarray, pos: int, t_ns: np.ndarray) -> None:
    t = np.asarray(t_ns, np.int64)
    sec = np.floor_divide(t, 1_000_000_000).astype("<i4")
    nsec = np.mod(t, 1_000_000_000).astype("<u4")
    arr[:, pos : pos + 4] = sec.view(np.uint8).reshape(-1, 4)
    arr[:, pos + 4 : pos + 8] = nsec.view(np.uint8).reshape(-1, 4)


def write_output(w, t_ns, state, q, pose_cov, twist_cov, frame, child, publish_tf: bool, topic_out: str) -> None:
    """The published states as Odometry (and, with publish_tf, odom->base_link TFMessage) records, one batch:
    odometry_i, tf_i interleaved, encoded straight into the MCAP records (zstd chunks written at once)."""
    n = len(t_ns)
    chans = [w.channel_id(topic_out, ODOMETRY)]
    widths = [_template(ODOMETRY, frame, child).size]
    if publish_tf:
        chans.append(w.channel_id("/tf", TF))
        widths.append(_template(TF, frame, child).size)
    recs, views, starts = fixed_records(chans, t_ns, widths)
    encode_odometry_cdr(t_ns, state, q, pose_cov, twist_cov, frame, child, out=views[0])
    if publish_tf:
        encode_tf_cdr(t_ns, state[:, :3], q, frame, child, out=views[1])
    k = len(chans)
    w.write_records(np.tile(np.array(chans, np.int64), n), np.repeat(np.asarray(t_ns, np.int64), k), recs, starts)
