"""`toolkit info`'s LiDAR lines: revolutions, packets and points per revolution of VelodyneScan / PointCloud2 topics.

Bags and MCAP files are read through the one codec; a scan's points are counted as convert makes them
(toolkit.lidar.decode with the HDL-32E range limits), on at most `sample` revolutions spread over the topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.ford.lidar_convert import CLOUD_MSGTYPE, SCAN_MSGTYPE
from toolkit.ros.columns import decode
from toolkit.ros.records import time_ns

SAMPLE_REVOLUTIONS = 50


@dataclass(frozen=True)
class LidarTopic:
    """One LiDAR topic's revolutions and per-revolution sizes (packets: None for point clouds)."""

    topic: str
    msgtype: str
    revolutions: int
    packets_per_rev: tuple[float, int, int] | None  # mean, min, max
    points_per_rev: tuple[float, int, int] | None  # over the sampled revolutions
    sampled: int


def _stats(x: np.ndarray) -> tuple[float, int, int] | None:
    return (float(x.mean()), int(x.min()), int(x.max())) if x.size else None


def _scan_points(cols: dict, pick: np.ndarray) -> np.ndarray:
    from toolkit.lidar.decode import Decoder

    dec = Decoder()
    n = cols["packets#n"].astype(np.int64)
    s = np.concatenate([[0], np.cumsum(n)])
    data = cols["packets[].data"].reshape(-1, 1206)
    t = time_ns(cols, "packets[].stamp")
    return np.array([len(dec.decode(data[s[i] : s[i + 1]], t[s[i] : s[i + 1]])) for i in pick if n[i]], np.int64)


def bag_lidar_topics(path: str | Path, sample: int = SAMPLE_REVOLUTIONS) -> list[LidarTopic]:
    """The VelodyneScan topics of a ROS 1 bag."""
    from toolkit.io.bag1 import Bag1
    from toolkit.ros.typestores import ros1_typestore

    out = []
    with Bag1(Path(path)) as bag:
        topics = sorted({c.topic for c in bag.connections if c.msgtype == SCAN_MSGTYPE})
        for topic in topics:
            ids = {c.id for c in bag.connections if c.topic == topic}
            packets, points = [], []
            chunks = [c for c in bag.chunks if any(i in ids for i in c.counts)]
            every = max(1, len(chunks) // max(sample, 1))
            for k, info in enumerate(chunks):
                cm = bag.read_chunk(info, ids)
                if not len(cm):
                    continue
                cols = decode(cm.buf, cm.data_off, cm.data_len, SCAN_MSGTYPE, "ros1", ros1_typestore())
                packets.append(cols["packets#n"].astype(np.int64))
                if k % every == 0 and sum(len(p) for p in points) < sample:
                    points.append(_scan_points(cols, np.arange(min(len(cm), 1))))
            pk = np.concatenate(packets) if packets else np.zeros(0, np.int64)
            pts = np.concatenate(points) if points else np.zeros(0, np.int64)
            out.append(LidarTopic(topic, SCAN_MSGTYPE, len(pk), _stats(pk), _stats(pts), len(pts)))
    return out


def mcap_lidar_topics(path: str | Path, sample: int = SAMPLE_REVOLUTIONS) -> list[LidarTopic]:
    """The PointCloud2 and VelodyneScan topics of an MCAP file (CDR or ROS 1 encoded)."""
    from mcap.reader import make_reader

    from toolkit.ros.typestores import typestore_for

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = [c for c in (summary.channels.values() if summary else []) if _type(summary, c) in _LIDAR_TYPES]
        out = []
        for ch in sorted(chans, key=lambda c: c.topic):
            msgtype = _type(summary, ch)
            enc = "ros1" if ch.message_encoding == "ros1" else "cdr"
            payloads = [m.data for _s, _c, m in reader.iter_messages(topics=[ch.topic])]
            if not payloads:
                out.append(LidarTopic(ch.topic, msgtype, 0, None, None, 0))
                continue
            buf = np.frombuffer(b"".join(payloads), np.uint8)
            lens = np.array([len(p) for p in payloads], np.int64)
            off = np.concatenate([[0], np.cumsum(lens)[:-1]])
            cols = decode(buf, off, lens, msgtype, enc, typestore_for(enc))
            if msgtype == CLOUD_MSGTYPE:
                pts = cols["width"].astype(np.int64) * cols["height"].astype(np.int64)
                out.append(LidarTopic(ch.topic, msgtype, len(pts), None, _stats(pts), len(pts)))
            else:
                pk = cols["packets#n"].astype(np.int64)
                pick = np.unique(np.linspace(0, len(pk) - 1, min(sample, len(pk))).round().astype(np.int64))
                pts = _scan_points(cols, pick)
                out.append(LidarTopic(ch.topic, msgtype, len(pk), _stats(pk), _stats(pts), len(pts)))
    return out


_LIDAR_TYPES = (SCAN_MSGTYPE, CLOUD_MSGTYPE)


def _type(summary, ch) -> str:
    from toolkit.ros.typestores import norm_type

    return norm_type(summary.schemas[ch.schema_id].name) if ch.schema_id in summary.schemas else ""


def lidar_topics(path: str | Path) -> list[LidarTopic]:
    """LiDAR topics of a .bag or .mcap (none for other files)."""
    read = {".bag": bag_lidar_topics, ".mcap": mcap_lidar_topics}.get(Path(path).suffix)
    return read(path) if read else []


def format_lidar(topics: list[LidarTopic]) -> str:
    """The info section: one line per LiDAR topic."""
    if not topics:
        return ""

    def fmt(s: tuple[float, int, int] | None) -> str:
        return "-" if s is None else f"{s[0]:.1f} ({s[1]}-{s[2]})"

    w = max(len(t.topic) for t in topics)
    lines = ["", f"{'lidar':<{w}}  {'revolutions':>11}  {'packets/rev':>18}  points/rev"]
    for t in topics:
        pts = fmt(t.points_per_rev)
        if t.points_per_rev is not None and t.sampled < t.revolutions:
            pts += f" over {t.sampled} sampled"
        lines.append(f"{t.topic:<{w}}  {t.revolutions:>11}  {fmt(t.packets_per_rev):>18}  {pts}")
    return "\n".join(lines)
