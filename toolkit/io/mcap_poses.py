"""Read pose and GPS topics of an MCAP in one pass, columnar (no per-message deserialization).

The payloads of a topic are gathered as bytes and parsed in one numpy view (toolkit.ros.records);
a topic whose messages do not share one layout falls back to rosbags' deserializer. Both ROS 2
(cdr) and ROS 1 (ros1) encoded channels are read. A missing required topic is an InputError naming
it and listing the topics present.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolkit.errors import InputError
from toolkit.ros.records import first_strings, get_vector, stamps_ns, uniform_records
from toolkit.trajectory import Trajectory

POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
)
GPS_TYPE = "sensor_msgs/msg/NavSatFix"


@dataclass
class TopicData:
    """Poses per topic, GPS fixes per topic ((t_ns, (N, 3) lat_deg, lon_deg, alt_m)), file metadata."""

    streams: dict[str, Trajectory] = field(default_factory=dict)
    gps: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _norm_type(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else name


def _present(channels: dict[int, tuple[str, str, str]]) -> str:
    names = sorted({f"{topic} ({mt.split('/')[-1]})" for topic, mt, _enc in channels.values()})
    return ", ".join(names) if names else "none"


def read_topics(path: str | Path, topics: list[str], optional: list[str] | tuple[str, ...] = ()) -> TopicData:
    """Poses of every topic in `topics` (all required) and of `optional` pose/GPS topics that exist."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    out = TopicData()
    try:
        with open(p, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise InputError(f"{p}: MCAP without a summary section; is it complete? (re-run the conversion)")
            channels = {
                cid: (ch.topic, _norm_type(summary.schemas[ch.schema_id].name), ch.message_encoding)
                for cid, ch in summary.channels.items()
            }
            present = {t for t, _mt, _e in channels.values()}
            missing = [t for t in topics if t not in present]
            if missing:
                raise InputError(
                    f"{p}: missing the topic(s) fuse needs: {', '.join(missing)}; present: {_present(channels)}"
                )
            wanted = [t for t in (*topics, *optional) if t in present]
            for t in wanted:
                mts = {mt for tt, mt, _e in channels.values() if tt == t}
                ok = (*POSE_TYPES, GPS_TYPE)
                if not mts <= set(ok):
                    raise InputError(f"{p}: topic {t} carries {', '.join(sorted(mts))}, not a pose or NavSatFix")
            payloads: dict[str, list] = {t: [] for t in wanted}
            kinds: dict[str, tuple[str, str]] = {}
            for topic, mt, enc in channels.values():
                if topic in payloads and topic not in kinds:
                    kinds[topic] = (mt, enc)
            by_channel = _read_indexed(fh, summary, {cid for cid, c in channels.items() if c[0] in payloads})
            if by_channel is not None:
                for cid, parts in by_channel.items():
                    payloads[channels[cid][0]].extend(parts)
            else:
                for _schema, channel, message in reader.iter_messages(topics=wanted):
                    payloads[channel.topic].append(message.data)
            for md in reader.iter_metadata():
                out.metadata[md.name] = dict(md.metadata)
    except InputError:
        raise
    except (McapError, OSError, ValueError, KeyError, EOFError) as err:
        raise InputError(f"{p}: cannot read as MCAP ({type(err).__name__}: {err})") from None
    for t in wanted:
        data = _as_payloads(payloads[t])
        if len(data) == 0:
            if t in topics:
                raise InputError(f"{p}: topic {t} has no messages")
            continue
        msgtype, enc = kinds[t]
        ros1 = enc == "ros1"
        if msgtype == GPS_TYPE:
            out.gps[t] = _decode_gps(data, ros1)
        else:
            out.streams[t] = _decode_poses(t, msgtype, data, ros1)
    return out


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise InputError(f"unsupported MCAP chunk compression {compression!r}")


def _read_indexed(fh, summary, channel_ids: set[int]) -> dict[int, list] | None:
    """Payloads per channel through the chunk and message indexes: only the wanted messages are cut out
    of each decompressed chunk (vectorized), no record-by-record parsing. None when the file has no
    chunk indexes (then the caller uses the streaming reader)."""
    import struct

    if not summary.chunk_indexes:
        return None
    out: dict[int, list] = {cid: [] for cid in channel_ids}
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        wanted = [cid for cid in channel_ids if cid in ci.message_index_offsets]
        if not wanted:
            continue
        fh.seek(ci.chunk_start_offset)
        head = fh.read(9 + 8 + 8 + 8 + 4 + 4)
        if len(head) < 41 or head[0] != 0x06:
            return None
        clen = struct.unpack_from("<I", head, 37)[0]
        comp = fh.read(clen).decode()
        (rec_len,) = struct.unpack("<Q", fh.read(8))
        chunk = np.frombuffer(_decompress(comp, fh.read(rec_len), ci.uncompressed_size), dtype=np.uint8)
        for cid in wanted:
            fh.seek(ci.message_index_offsets[cid])
            h = fh.read(15)
            if len(h) < 15 or h[0] != 0x07:
                return None
            (nbytes,) = struct.unpack_from("<I", h, 11)
            pairs = np.frombuffer(fh.read(nbytes), dtype="<u8").reshape(-1, 2)
            off = pairs[:, 1].astype(np.int64)
            if len(off) == 0:
                continue
            if np.any(off + 31 > len(chunk)) or np.any(chunk[off] != 0x05):
                return None
            rlen = chunk[off[:, None] + np.arange(1, 9)].copy().view("<u8").reshape(-1).astype(np.int64)
            dlen = rlen - 22
            start = off + 31
            if np.all(dlen == dlen[0]):
                out[cid].append(chunk[start[:, None] + np.arange(int(dlen[0]))])
            else:
                out[cid].extend(bytes(chunk[a : a + n]) for a, n in zip(start.tolist(), dlen.tolist(), strict=True))
    return out


def _as_payloads(parts: list) -> np.ndarray | list[bytes]:
    """One (n, L) uint8 array when every message has the same length, else a list of bytes."""
    if parts and all(isinstance(p, np.ndarray) for p in parts) and len({p.shape[1] for p in parts}) == 1:
        return np.concatenate(parts) if len(parts) > 1 else parts[0]
    out: list[bytes] = []
    for p in parts:
        if isinstance(p, np.ndarray):
            out.extend(bytes(row) for row in p)
        else:
            out.append(p)
    return out


def _deserialize(msgtype: str, data: list[bytes], ros1: bool) -> list:
    from toolkit.ros.typestores import ros1_typestore, ros2_typestore

    store = ros1_typestore() if ros1 else ros2_typestore()
    fn = store.deserialize_ros1 if ros1 else store.deserialize_cdr
    return [fn(bytes(d), msgtype) for d in data]


def _decode_poses(topic: str, msgtype: str, data: list[bytes], ros1: bool) -> Trajectory:
    dec = uniform_records(data, msgtype, "ros1" if ros1 else "cdr")
    cov = None
    if dec is not None:
        rec, lay = dec
        strings = first_strings(rec, lay)
        t = stamps_ns(rec)
        pose = "pose" if msgtype == "geometry_msgs/msg/PoseStamped" else "pose.pose"
        pos = get_vector(rec, f"{pose}.position")
        q = get_vector(rec, f"{pose}.orientation", 4)
        if "pose.covariance" in rec.dtype.names:
            cov = np.asarray(rec["pose.covariance"], dtype=np.float64).reshape(-1, 6, 6)
        frame = strings.get("header.frame_id", "map")
        child = strings.get("child_frame_id", "base_link")
    else:
        msgs = _deserialize(msgtype, data, ros1)
        plain = msgtype == "geometry_msgs/msg/PoseStamped"
        poses = [m.pose if plain else m.pose.pose for m in msgs]
        t = np.array([int(m.header.stamp.sec) * 1_000_000_000 + int(_nsec(m.header.stamp)) for m in msgs], np.int64)
        pos = np.array([(a.position.x, a.position.y, a.position.z) for a in poses])
        q = np.array([(a.orientation.x, a.orientation.y, a.orientation.z, a.orientation.w) for a in poses])
        if "Covariance" in msgtype or msgtype.endswith("Odometry"):
            cov = np.stack([np.asarray(m.pose.covariance, np.float64).reshape(6, 6) for m in msgs])
        frame = msgs[0].header.frame_id
        child = getattr(msgs[0], "child_frame_id", "") or "base_link"
    if cov is not None and not np.any(cov):
        cov = None
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t) < 0):
        t, pos, q = t[order], pos[order], q[order]
        cov = None if cov is None else cov[order]
    bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(q).all(axis=1))
    if bad.any():
        keep = ~bad
        t, pos, q = t[keep], pos[keep], q[keep]
        cov = None if cov is None else cov[keep]
    qn = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(qn < 1e-6):
        raise InputError(f"topic {topic}: zero quaternion in {int((qn < 1e-6).sum())} message(s)")
    meta = {"topic": topic, "msgtype": msgtype, "dropped_non_finite": int(bad.sum())}
    return Trajectory(t, pos, q / qn, cov, frame=frame.lstrip("/") or "map", child_frame=child.lstrip("/"), meta=meta)


def _nsec(stamp) -> int:
    return getattr(stamp, "nanosec", getattr(stamp, "nsec", 0))


def _decode_gps(data: list[bytes], ros1: bool) -> tuple[np.ndarray, np.ndarray]:
    dec = uniform_records(data, GPS_TYPE, "ros1" if ros1 else "cdr")
    if dec is not None:
        rec, _ = dec
        t = stamps_ns(rec)
        lla = np.stack([rec["latitude"], rec["longitude"], rec["altitude"]], axis=1).astype(np.float64)
    else:
        msgs = _deserialize(GPS_TYPE, data, ros1)
        t = np.array([int(m.header.stamp.sec) * 1_000_000_000 + int(_nsec(m.header.stamp)) for m in msgs], np.int64)
        lla = np.array([(m.latitude, m.longitude, m.altitude) for m in msgs])
    order = np.argsort(t, kind="stable")
    t, lla = t[order], lla[order]
    ok = np.isfinite(lla).all(axis=1)
    return t[ok], lla[ok]
