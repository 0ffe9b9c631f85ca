"""The output of `toolkit localize`: nav_msgs/Odometry and tf2_msgs/TFMessage CDR records, built all at once."""

from __future__ import annotations

import numpy as np

from toolkit.io.mcap_writer import fixed_records


def _cdr_string_bytes(s: str, pos: int) -> tuple[bytes, int]:
    """A CDR string at relative position `pos` (aligned to 4 first): bytes and the new position."""
    pad = (-pos) % 4
    raw = s.encode() + b"\x00"
    return b"\x00" * pad + len(raw).to_bytes(4, "little") + raw, pos + pad + 4 + len(raw)


def _cdr_template(frame: str, child: str, n_doubles: int, prefix: bytes = b"") -> tuple[bytes, int, int]:
    """Encapsulation + prefix + stamp + frame + child, aligned for doubles: (bytes, stamp_pos, double_pos)."""
    body = bytearray(prefix)
    stamp_pos = 4 + len(body)
    body += b"\x00" * 8
    s, pos = _cdr_string_bytes(frame, len(body))
    body += s
    s, pos = _cdr_string_bytes(child, pos)
    body += s
    pad = (-pos) % 8
    body += b"\x00" * pad
    head = b"\x00\x01\x00\x00" + bytes(body)
    return head, stamp_pos, len(head)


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
    head, sp, dp = _cdr_template(frame, child, 85)
    n = len(t_ns)
    arr = np.zeros((n, dp + 85 * 8), np.uint8) if out is None else out
    arr[:, :dp] = np.frombuffer(head, np.uint8)
    _fill_stamp(arr, sp, t_ns)
    d = np.empty((n, 85))
    d[:, 0:3] = state[:, 0:3]
    d[:, 3:7] = q
    d[:, 7:43] = pose_cov.reshape(n, 36)
    d[:, 43:49] = state[:, 6:12]
    d[:, 49:85] = twist_cov.reshape(n, 36)
    arr[:, dp:] = d.view(np.uint8).reshape(n, -1)
    return arr


def encode_tf_cdr(
    t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, frame: str, child: str, out: np.ndarray | None = None
) -> np.ndarray:
    """(n, size) uint8: tf2_msgs/msg/TFMessage CDR messages with one transform each (into `out` when given)."""
    head, sp, dp = _cdr_template(frame, child, 7, prefix=(1).to_bytes(4, "little"))
    n = len(t_ns)
    arr = np.zeros((n, dp + 56), np.uint8) if out is None else out
    arr[:, :dp] = np.frombuffer(head, np.uint8)
    _fill_stamp(arr, sp, t_ns)
    d = np.concatenate([p, q], axis=1)
    arr[:, dp:] = np.ascontiguousarray(d).view(np.uint8).reshape(n, -1)
    return arr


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
    chans = [w.channel_id(topic_out, "nav_msgs/msg/Odometry")]
    widths = [_cdr_template(frame, child, 85)[2] + 85 * 8]
    if publish_tf:
        chans.append(w.channel_id("/tf", "tf2_msgs/msg/TFMessage"))
        widths.append(_cdr_template(frame, child, 7, prefix=(1).to_bytes(4, "little"))[2] + 56)
    recs, views, starts = fixed_records(chans, t_ns, widths)
    encode_odometry_cdr(t_ns, state, q, pose_cov, twist_cov, frame, child, out=views[0])
    if publish_tf:
        encode_tf_cdr(t_ns, state[:, :3], q, frame, child, out=views[1])
    k = len(chans)
    w.write_records(np.tile(np.array(chans, np.int64), n), np.repeat(np.asarray(t_ns, np.int64), k), recs, starts)
