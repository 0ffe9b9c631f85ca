"""Read a Rerun .rrd recording back: entity paths, row counts, time ranges and decoded columns.

For `toolkit info FILE.rrd`, `toolkit evaluate` (`recording.rrd:/follower/node2`) and for tests that check
what the writer stored. Works on any .rrd (rerun 0.41 `rerun.chunk.RrdReader`), with a footer (what the SDK's
file sink writes) or without one (a stream saved as it arrived: `rerun --save`, read by a whole-file scan);
rerun is imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import InputError
from toolkit.trajectory import Trajectory

# where a fuse recording keeps each stream's per-time poses (toolkit.record.rrd_paths.pose_entity)
POSE_ROOT = "world/pose"


@dataclass
class EntityStats:
    """What one entity of a recording holds."""

    entity_path: str
    rows: int = 0  # time-indexed rows (all chunks)
    static_rows: int = 0
    components: set[str] = field(default_factory=set)  # columns that are not timelines or rerun's controls
    timelines: set[str] = field(default_factory=set)
    ranges: dict[str, tuple[int, int]] = field(default_factory=dict)  # timeline -> (min, max), int64


@dataclass(frozen=True)
class RecordingStats:
    """A recording's ids and what each of its entities holds (recording properties included)."""

    application_id: str
    recording_id: str
    entities: dict[str, EntityStats]


@dataclass(frozen=True)
class ComponentData:
    """One component of one entity, every row concatenated in time order.

    values: every value of every row, nested lists flattened, as (n, k) for fixed-size items (positions,
    quaternions) or (n,) for scalars and strings; lengths: items per row at the outer level (instances;
    for a line strip: strips, whose points are all in `values`).
    """

    values: np.ndarray
    lengths: np.ndarray


@dataclass(frozen=True)
class EntityData:
    t: np.ndarray  # (rows,) int64 on the requested timeline; empty for static data
    components: dict[str, ComponentData]


def _reader(path: Path | str) -> Any:
    import warnings

    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such recording")
    try:
        with warnings.catch_warnings():  # a footer-less stream is read by a scan: fine for these readers
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            return RrdReader(p)
    except (RuntimeError, ValueError, OSError) as err:
        raise InputError(f"{p}: not a readable .rrd recording ({str(err).splitlines()[0]})") from err


def _chunks(path: Path | str, content: str | None = None) -> tuple[Any, list[Any]]:
    """The first recording store (None without one) and its chunks, optionally of the entities matching `content`."""
    reader = _reader(path)
    try:
        stores = reader.recordings()
        if not stores:
            return None, []
        stream = reader.stream(store=stores[0])
        if content is not None:
            stream = stream.filter(content=content)
        return stores[0], stream.to_chunks()
    except (RuntimeError, ValueError) as err:
        raise InputError(f"{path}: cannot read the recording ({str(err).splitlines()[0]})") from err


def recording_stats(path: Path | str) -> RecordingStats:
    """The first recording's ids and, per entity path (sorted), its rows, components, timelines and ranges."""
    rec, chunks = _chunks(path)
    if rec is None:
        raise InputError(f"{path}: the .rrd file holds no recording")
    stats: dict[str, EntityStats] = {}
    for chunk in chunks:
        s = stats.setdefault(chunk.entity_path, EntityStats(chunk.entity_path))
        rb = chunk.to_record_batch()
        names = [f.name for f in rb.schema]
        timelines = [n for n in chunk.timeline_names if n in names]
        s.timelines.update(timelines)
        s.components.update(n for n in names if n not in timelines and not n.startswith("rerun."))
        if chunk.is_static:
            s.static_rows += chunk.num_rows
            continue
        s.rows += chunk.num_rows
        for tl in timelines if chunk.num_rows else ():
            t = _int64(rb.column(tl))
            lo, hi = int(t.min()), int(t.max())
            old = s.ranges.get(tl, (lo, hi))
            s.ranges[tl] = (min(old[0], lo), max(old[1], hi))
    return RecordingStats(rec.application_id, rec.recording_id, dict(sorted(stats.items())))


def inspect_rrd(path: Path | str, include_properties: bool = False) -> dict[str, EntityStats]:
    """Per entity path: time-indexed rows, static rows, components, timelines, time ranges."""
    entities = recording_stats(path).entities
    return {e: s for e, s in entities.items() if include_properties or not e.startswith("/__properties")}


def summarize_rrd(path: Path | str) -> dict[str, int]:
    """Entity path -> row count: time-indexed rows, or the static rows of an entity that has only static data."""
    return {e: (s.rows if s.rows else s.static_rows) for e, s in inspect_rrd(path).items()}


def read_entity(path: Path | str, entity_path: str, timeline: str = "gps_time", static: bool = False) -> EntityData:
    """Decoded components of one entity: its time-indexed rows sorted by `timeline`, or its static rows."""
    entity = entity_path if entity_path.startswith("/") else f"/{entity_path}"
    batches = [
        c.to_record_batch()
        for c in _chunks(path, content=entity)[1]
        if c.entity_path == entity and c.is_static == static and c.num_rows
    ]
    if not static:
        batches = [b for b in batches if timeline in b.schema.names]
    if not batches:
        raise InputError(f"{path}: no {'static' if static else timeline} data for entity {entity}")
    t = np.concatenate([_int64(b.column(timeline)) for b in batches]) if not static else np.zeros(0, np.int64)
    order = None if static or np.all(np.diff(t) >= 0) else np.argsort(t, kind="stable")
    comps: dict[str, ComponentData] = {}
    names = sorted({n for b in batches for n in b.schema.names if ":" in n})
    for name in names:
        if not all(name in b.schema.names for b in batches):
            continue
        pieces = [_decode(b.column(name)) for b in batches]
        lengths = np.concatenate([p[1] for p in pieces])
        values = np.concatenate([p[0] for p in pieces])
        if order is not None:
            if len(values) != lengths.sum():
                raise InputError(f"{path}: cannot reorder nested component {name} of {entity}")
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            idx = np.concatenate([np.arange(starts[i], starts[i] + lengths[i]) for i in order]).astype(np.int64)
            values, lengths = values[idx], lengths[order]
        comps[name] = ComponentData(values=values, lengths=lengths)
    return EntityData(t=t if order is None else t[order], components=comps)


def read_properties(path: Path | str, name: str) -> dict[str, Any]:
    """Recording property `name` (as written by `send_property`) as {field: first value}."""
    out: dict[str, Any] = {}
    for chunk in _chunks(path, content=f"/__properties/{name}")[1]:
        if chunk.entity_path != f"/__properties/{name}":
            continue
        rb = chunk.to_record_batch()
        for field_name in rb.schema.names:
            if field_name.startswith("rerun."):
                continue
            row = rb.column(field_name).to_pylist()[0]
            out[field_name.split(":")[-1]] = row[0] if isinstance(row, list) and len(row) == 1 else row
    return out


def read_stream_trajectory(path: Path | str, stream: str) -> Trajectory:
    """The per-time poses of one stream of a fuse recording (e.g. "follower/node2") in world ENU.

    Positions are stored as float32 relative to the recording's local origin (property `origin`),
    so they come back to within float32 resolution of that offset (sub-millimetre within a few km).
    """
    name = stream.strip("/")
    root = f"/{POSE_ROOT}/"
    try:
        data = read_entity(path, f"{POSE_ROOT}/{name}")
    except InputError:
        streams = sorted(e.removeprefix(root) for e in summarize_rrd(path) if e.startswith(root))
        raise InputError(f"{path}: no stream {name} (streams: {', '.join(streams) or 'none'})") from None
    if "Transform3D:translation" not in data.components or "Transform3D:quaternion" not in data.components:
        raise InputError(f"{path}: stream {name} has no per-time poses")
    origin = read_properties(path, "origin")
    if not {"east_m", "north_m", "up_m"} <= set(origin):
        raise InputError(f"{path}: the recording stores no local origin (not from toolkit fuse?); use its MCAP")
    offset = np.array([origin["east_m"], origin["north_m"], origin["up_m"]], np.float64)
    p = np.asarray(data.components["Transform3D:translation"].values, np.float64).reshape(-1, 3) + offset
    q = np.asarray(data.components["Transform3D:quaternion"].values, np.float64).reshape(-1, 4)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Trajectory(data.t, p, q, frame="map", meta={"stream": name})


def _int64(col: Any) -> np.ndarray:
    import pyarrow as pa

    return np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64)


def _decode(col: Any) -> tuple[np.ndarray, np.ndarray]:
    """A component column (list<item>) to (flattened values, instances per row)."""
    import pyarrow as pa

    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    lengths = np.asarray(col.value_lengths().fill_null(0).to_numpy(zero_copy_only=False), dtype=np.int64)
    values = col.flatten()
    width = 1
    while (
        pa.types.is_list(values.type) or pa.types.is_large_list(values.type) or pa.types.is_fixed_size_list(values.type)
    ):
        if pa.types.is_fixed_size_list(values.type):
            width *= values.type.list_size
        values = values.flatten()
    if pa.types.is_string(values.type) or pa.types.is_large_string(values.type):
        return np.asarray(values.to_pylist(), dtype=object), lengths
    arr = np.asarray(values.to_numpy(zero_copy_only=False))
    return (arr.reshape(-1, width) if width > 1 else arr), lengths
