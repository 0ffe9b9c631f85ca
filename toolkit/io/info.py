"""What is in a .bag, .mcap or .rrd file: topics, types, counts, rates, time range (entities and rows for .rrd).

Only indexes are read where the format has them (bag index records, MCAP summary and message indexes), so
`info` on a large file is quick and needs little memory.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

from toolkit.errors import InputError
from toolkit.io.opcodes import message_index
from toolkit.io.reader import check_input


@dataclass(frozen=True)
class TopicInfo:
    """One topic (a bag connection group, an MCAP channel, an .rrd entity)."""

    topic: str
    msgtype: str
    count: int
    first_ns: int | None
    last_ns: int | None

    @property
    def rate_hz(self) -> float | None:
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass(frozen=True)
class FileInfo:
    """Summary of a file. For .rrd, `topics` are entity paths (msgtype: components) and counts are rows."""

    path: Path
    kind: str
    topics: list[TopicInfo]
    start_ns: int | None
    end_ns: int | None
    size_bytes: int
    details: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def messages(self) -> int:
        return sum(t.count for t in self.topics)

    @property
    def duration_s(self) -> float | None:
        if self.start_ns is None or self.end_ns is None:
            return None
        return (self.end_ns - self.start_ns) / 1e9


def file_info(path: str | os.PathLike[str]) -> FileInfo:
    """Summarize a .bag, .mcap or .rrd file; InputError if it is missing, of another kind or unreadable."""
    p = check_input(path, (".bag", ".mcap", ".rrd"))
    return {".bag": _bag_info, ".mcap": _mcap_info, ".rrd": _rrd_info}[p.suffix.lower()](p)


# --------------------------------------------------------------------------------------------- bag


def _bag_info(p: Path) -> FileInfo:
    from toolkit.io.bag1 import Bag1

    with Bag1(p) as bag:
        summary = bag.index_summary()
        by_topic: dict[tuple[str, str], list[int]] = {}
        for c in bag.connections:
            n, t0, t1 = summary.get(c.id, (0, None, None))
            a = by_topic.setdefault((c.topic, c.msgtype), [0, t0, t1])
            a[0] += n
            if t0 is not None:
                a[1] = t0 if a[1] is None else min(a[1], t0)
                a[2] = t1 if a[2] is None else max(a[2], t1)
        topics = [TopicInfo(t, m, v[0], v[1], v[2]) for (t, m), v in sorted(by_topic.items())]
        details = {"format": "ROS 1 bag v2.0", "chunks": str(len(bag.chunks)), "connections": str(len(bag.connections))}
        starts = [t.first_ns for t in topics if t.first_ns is not None]
        ends = [t.last_ns for t in topics if t.last_ns is not None]
        if bag.chunks:
            # the first chunk's compression stands for the bag (rosbag writes one kind per bag)
            details["compression"] = bag.chunk_compression(bag.chunks[0])
    return FileInfo(p, "bag", topics, min(starts, default=None), max(ends, default=None), p.stat().st_size, details)


# --------------------------------------------------------------------------------------------- mcap


def _mcap_info(p: Path) -> FileInfo:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return _mcap_info_by_scan(p, header.profile)
            ranges = _mcap_channel_ranges(f, summary)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except (McapError, struct.error, OSError, ValueError, KeyError, EOFError, AssertionError) as err:
        raise InputError(f"{p}: cannot read the MCAP file ({type(err).__name__}: {err}); is it complete?") from None
    st = summary.statistics
    topics = []
    for cid, ch in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
        schema = summary.schemas.get(ch.schema_id)
        t0, t1 = ranges.get(cid, (None, None))
        topics.append(TopicInfo(ch.topic, schema.name if schema else "", st.channel_message_counts.get(cid, 0), t0, t1))
    compressions = sorted({ci.compression or "none" for ci in summary.chunk_indexes})
    details = {
        "format": "MCAP",
        "profile": header.profile,
        "library": header.library,
        "chunks": str(st.chunk_count),
        "compression": ",".join(compressions) or "none",
        "message_encoding": ",".join(sorted({c.message_encoding for c in summary.channels.values()})),
    }
    start = st.message_start_time if st.message_count else None
    end = st.message_end_time if st.message_count else None
    return FileInfo(p, "mcap", topics, start, end, p.stat().st_size, details, metadata)


def _mcap_channel_ranges(f, summary) -> dict[int, tuple[int, int]]:
    """Exact first/last log time per channel from the message index records (no chunk is decompressed)."""
    out: dict[int, tuple[int, int]] = {}
    for ci in summary.chunk_indexes:
        for cid, off in ci.message_index_offsets.items():
            pairs = message_index(f, off)
            if not len(pairs):
                continue
            t0, t1 = int(pairs[:, 0].min()), int(pairs[:, 0].max())
            a = out.get(cid)
            out[cid] = (t0, t1) if a is None else (min(a[0], t0), max(a[1], t1))
    return out


def _mcap_info_by_scan(p: Path, profile: str) -> FileInfo:
    """An MCAP without summary (not finished cleanly): count by reading every message."""
    from mcap.reader import make_reader

    acc: dict[tuple[str, str], list[int]] = {}
    with open(p, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            a = acc.setdefault((channel.topic, schema.name if schema else ""), [0, msg.log_time, msg.log_time])
            a[0] += 1
            a[1] = min(a[1], msg.log_time)
            a[2] = max(a[2], msg.log_time)
    topics = [TopicInfo(t, m, v[0], v[1], v[2]) for (t, m), v in sorted(acc.items())]
    first, last = min((t.first_ns for t in topics), default=None), max((t.last_ns for t in topics), default=None)
    details = {"format": "MCAP (no summary; scanned)", "profile": profile}
    return FileInfo(p, "mcap", topics, first, last, p.stat().st_size, details)


# --------------------------------------------------------------------------------------------- rrd


def _rrd_info(p: Path) -> FileInfo:
    from toolkit.io.rrd_read import recording_stats

    try:
        rec = recording_stats(p)
    except InputError:
        raise
    except Exception as err:  # rerun raises ValueError / RuntimeError / its own errors on bad files
        raise InputError(f"{p}: cannot read the .rrd recording ({type(err).__name__}: {err})") from None
    timelines: dict[str, tuple[int, int]] = {}
    for s in rec.entities.values():
        for tl, (lo, hi) in s.ranges.items():
            old = timelines.get(tl, (lo, hi))
            timelines[tl] = (min(old[0], lo), max(old[1], hi))
    # The timeline that dates the recording: the toolkit's GPS timeline, a conventional name, or the only one.
    primary = next((tl for tl in ("gps_time", "log_time", "t", "time") if tl in timelines), None)
    if primary is None and len(timelines) == 1:
        primary = next(iter(timelines))
    topics = []
    for e, s in rec.entities.items():
        lo, hi = s.ranges.get(primary, (None, None)) if primary else (None, None)
        topics.append(TopicInfo(e, ",".join(sorted(s.components)), s.rows + s.static_rows, lo, hi))
    details = {
        "format": "Rerun recording",
        "application_id": rec.application_id,
        "recording_id": rec.recording_id,
        "timelines": ",".join(sorted(timelines)),
    }
    for tl, (lo, hi) in sorted(timelines.items()):
        details[f"timeline {tl}"] = f"{lo} .. {hi}"
    start, end = timelines[primary] if primary else (None, None)
    return FileInfo(p, "rrd", topics, start, end, p.stat().st_size, details)


# --------------------------------------------------------------------------------------------- text


def _fmt_t(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.6f}"


def _archetypes(components: str, most: int = 3) -> str:
    """`Points3D:positions,Points3D:radii,Scalars:scalars` -> `Points3D,Scalars` (at most `most`, then +N)."""
    parts = [c for c in components.split(",") if c]
    if parts and not any(":" in c for c in parts):  # recording properties: plain key names
        return f"{len(parts)} properties"
    names = sorted({c.split(":", 1)[0] for c in parts})
    if len(names) > most:
        return ",".join(names[:most]) + f",+{len(names) - most}"
    return ",".join(names) or "-"


def format_info(info: FileInfo, show_metadata: bool = True) -> str:
    """A human-readable table of a FileInfo."""
    lines = [f"path:      {info.path}", f"kind:      {info.kind} ({info.details.get('format', '')})"]
    lines.append(f"size:      {info.size_bytes / 1e6:.1f} MB")
    lines += [f"{k + ':':<10} {v}" for k, v in info.details.items() if k != "format"]
    dur = info.duration_s
    lines += [f"start:     {_fmt_t(info.start_ns)} s", f"end:       {_fmt_t(info.end_ns)} s"]
    lines.append(f"duration:  {'-' if dur is None else f'{dur:.3f} s'}")
    lines.append(f"{('rows' if info.kind == 'rrd' else 'messages') + ':':<10} {info.messages}")
    kinds = {t.topic: _archetypes(t.msgtype) if info.kind == "rrd" else t.msgtype for t in info.topics}
    name_w = max([len(t.topic) for t in info.topics] + [5])
    type_w = max([len(k) for k in kinds.values()] + [4])
    head = "entity" if info.kind == "rrd" else "topic"
    typ = "archetypes" if info.kind == "rrd" else "type"
    lines += ["", f"{head:<{name_w}}  {typ:<{type_w}}  {'count':>9}  {'rate Hz':>9}"]
    for t in info.topics:
        rate = "-" if t.rate_hz is None else f"{t.rate_hz:.2f}"
        lines.append(f"{t.topic:<{name_w}}  {kinds[t.topic]:<{type_w}}  {t.count:>9}  {rate:>9}")
    if show_metadata and info.metadata:
        lines += ["", "metadata:"]
        for name, vals in info.metadata.items():
            lines += [f"  {name}", *(f"    {k}: {v}" for k, v in vals.items())]
    return "\n".join(lines)
