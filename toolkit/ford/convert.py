"""`toolkit convert`'s policy: Ford ROS 1 bags (one per vehicle) -> one MCAP, namespaced, on the GPS timeline,
NED/FRD -> ENU/FLU.

Decides, per bag, what the generic transcoder (toolkit.io.convert) does: a Ford bag (it has the Ford
topics) gets its vehicle's namespace (`/v2`, from the file name or --vehicle), its clock put on the GPS
timeline from /gps_time (host - GPS offset, toolkit.io.clock), and its fields changed to ENU/FLU; other
bags are copied generically: every topic, no clock sync, no frame change. Also checks the set of bags (one
per vehicle, overlapping in GPS time) and writes the conversion's metadata records.
"""

from __future__ import annotations

import fnmatch
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import ConfigError, InputError
from toolkit.ford.schema import TOPIC_TYPES, parse_log_name
from toolkit.io import frames as fr
from toolkit.io.atomic import check_not_input, check_writable
from toolkit.io.bag1 import Bag1, BagConnection
from toolkit.io.clock import ClockOffset, estimate_offset
from toolkit.io.convert import BagRules, gather_rows, new_stores, transcode
from toolkit.ros import layout as rl
from toolkit.ros.records import matching_rows, time_ns

GPS_TIME_TOPIC = "/gps_time"
CLOCK_SAMPLE_CHUNKS = 64  # /gps_time is read from at most this many chunks spread over the bag

# --------------------------------------------------------------------------------------------- options / results


@dataclass(frozen=True)
class ConvertOptions:
    """What to convert and how. `frame`/`clock_sync` None means: the default for each bag's kind."""

    encoding: str = "ros2"
    frame: str | None = None
    clock_sync: bool | None = None
    topics: tuple[str, ...] = ()
    exclude: tuple[str, ...] = ()
    vehicles: dict[str, int] = field(default_factory=dict)
    namespaces: dict[str, str] = field(default_factory=dict)
    force: bool = False
    chunk_size: int = 4 * 1024 * 1024
    lidar: str = "points"  # VelodyneScan topics: points (PointCloud2) | packets (copied) | both
    calibration: Path | None = None  # directory of the LiDAR calibration/extrinsics files; None: beside each bag


@dataclass(frozen=True)
class BagReport:
    """What was done with one input bag."""

    path: Path
    kind: str  # "ford" or "generic"
    namespace: str
    vehicle: int | None
    clock: ClockOffset | None
    frame: str  # "enu" (converted) or "as-recorded"
    messages: int
    topics: dict[str, int]
    gps_start_ns: int | None
    gps_end_ns: int | None


@dataclass(frozen=True)
class ConvertResult:
    """The outcome of a conversion: per bag reports, per output topic counts, sizes and time."""

    output: Path
    encoding: str
    bags: list[BagReport]
    topic_counts: dict[str, int]
    messages: int
    input_bytes: int
    output_bytes: int
    seconds: float
    warnings: list[str]


# --------------------------------------------------------------------------------------------- bag analysis


@dataclass
class _BagPlan:
    path: Path
    bag: Bag1
    kind: str
    vehicle: int | None
    namespace: str
    clock: ClockOffset | None
    convert_frames: bool
    wanted: dict[int, str]  # connection id -> output topic
    size: int
    derived: dict = field(default_factory=dict)  # connection id -> (output topic, ScanToCloud)
    statics: list = field(default_factory=list)  # StaticMessage (/tf_static)

    def rules(self) -> BagRules:
        """What the transcoder does with this bag."""
        offset = self.clock.host_minus_gps_ns if self.clock else None
        return BagRules(self.path, self.bag, self.wanted, offset, self.convert_frames, self.derived, self.statics)


def is_ford_bag(conns: Sequence[BagConnection]) -> bool:
    """Whether a bag has the Ford topics (at least two of them, with their Ford types)."""
    have = {(c.topic, c.msgtype) for c in conns}
    return sum((t, m) in have for t, m in TOPIC_TYPES.items()) >= 2


def _lookup(mapping: dict[str, Any], path: Path) -> Any:
    for key in (str(path), path.name, path.stem, str(path.resolve())):
        if key in mapping:
            return mapping[key]
    return None


def _selected(topic: str, out_topic: str, options: ConvertOptions) -> bool:
    def hit(pats: Sequence[str]) -> bool:
        return any(fnmatch.fnmatchcase(t, p) for p in pats for t in (topic, out_topic))

    if options.topics and not hit(options.topics):
        return False
    return not hit(options.exclude)


def read_gps_time(bag: Bag1, store1: Any, max_chunks: int = CLOCK_SAMPLE_CHUNKS) -> tuple[np.ndarray, np.ndarray]:
    """(host header stamps, GPS time_ref) of /gps_time messages from up to `max_chunks` chunks spread evenly."""
    ids = {c.id for c in bag.connections if c.topic == GPS_TIME_TOPIC}
    chunks = [c for c in bag.chunks if any(i in ids for i in c.counts)]
    if len(chunks) > max_chunks:
        pick = np.unique(np.linspace(0, len(chunks) - 1, max_chunks).round().astype(int))
        chunks = [chunks[i] for i in pick]
    host, gps = [], []
    msgtype = "sensor_msgs/msg/TimeReference"
    layouts: dict[int, Any] = {}
    for info in chunks:
        cm = bag.read_chunk(info, ids)
        for L in np.unique(cm.data_len):
            sel = np.flatnonzero(cm.data_len == L)
            rows = gather_rows(cm.buf, cm.data_off[sel], int(L))
            remaining = np.arange(len(sel))
            while remaining.size:
                lay = layouts.get(int(L))
                if lay is None or not matching_rows(rows[remaining[:1]], lay)[0]:
                    try:
                        shape = rl.shape_of(rows[remaining[0]].tobytes(), msgtype, "ros1", store1)
                    except (ValueError, KeyError) as err:
                        raise InputError(f"a {msgtype} message does not match its definition ({err})") from None
                    lay = rl.plan(msgtype, "ros1", shape, store1)
                    layouts[int(L)] = lay
                m = matching_rows(rows[remaining], lay)
                rec = np.ascontiguousarray(rows[remaining[m]]).view(lay.dtype).reshape(-1)
                host.append(time_ns(rec, "header.stamp"))
                gps.append(time_ns(rec, "time_ref"))
                remaining = remaining[~m]
    if not host:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(host), np.concatenate(gps)


# a ROS name: tokens of letters, digits and underscores, each starting with a letter or underscore
_NAMESPACE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)*$")


def _check_options(paths: Sequence[Path], options: ConvertOptions) -> None:
    """ConfigError for a --vehicle / --namespace naming no given bag, and for a namespace that is no ROS name."""
    names = {k for p in paths for k in (str(p), p.name, p.stem, str(p.resolve()))}
    given = ", ".join(p.name for p in paths)
    for flag, mapping in (("--vehicle", options.vehicles), ("--namespace", options.namespaces)):
        for key, val in mapping.items():
            if key not in names:
                raise ConfigError(f"{flag} {key}={val}: {key} is not one of the bags given ({given})")
    for key, ns in options.namespaces.items():
        norm = "/" + ns.strip("/") if ns.strip("/") else ""
        if not _NAMESPACE.match(norm):
            raise ConfigError(
                f"--namespace {key}={ns}: not a ROS namespace (letters, digits and _, separated by /, e.g. /v1)"
            )


def _analyse(paths: Sequence[Path], options: ConvertOptions, store1: Any, warnings: list[str]) -> list[_BagPlan]:
    plans: list[_BagPlan] = []
    for path in paths:
        bag = Bag1(path)
        bag.open()
        kind = "ford" if is_ford_bag(bag.connections) else "generic"
        vehicle = _lookup(options.vehicles, path)
        if vehicle is None and kind == "ford":
            name = parse_log_name(path)
            vehicle = name.vehicle if name else None
        ns = _lookup(options.namespaces, path)
        if ns is None:
            if kind == "ford":
                if vehicle is None:
                    raise InputError(
                        f"{path}: cannot tell which vehicle this Ford bag is; name it like 2017-07-24-V1-Log1.bag "
                        f"or pass --vehicle {path.name}=1"
                    )
                ns = f"/v{int(vehicle)}"
            else:
                ns = f"/v{int(vehicle)}" if vehicle is not None else ""
        ns = "/" + ns.strip("/") if ns.strip("/") else ""
        clock = None
        sync = options.clock_sync
        if kind == "generic":
            if sync:
                raise ConfigError(
                    f"{path} is not a Ford bag (no Ford topics); clock sync needs /gps_time from a Ford bag"
                )
            if options.frame == "enu":
                raise ConfigError(f"{path} is not a Ford bag (no Ford topics); --frame enu applies to Ford bags only")
            warnings.append(
                f"{path.name} is not a Ford bag: copied generically (every topic as is, no clock sync, no frame change)"
            )
        elif sync is not False:
            counts = bag.counts_by_connection()
            if not any(c.topic == GPS_TIME_TOPIC and counts[c.id] for c in bag.connections):
                raise InputError(
                    f"{path}: no /gps_time messages, so its clock cannot be put on the GPS timeline "
                    "(pass --no-clock-sync to convert it on its own host clock)"
                )
            host, gps = read_gps_time(bag, store1)
            clock = estimate_offset(host, gps, name=str(path))
            if clock.spread_ns > 1e6 or clock.n_outliers > 0.1 * clock.n_samples:
                warnings.append(
                    f"{path.name}: the host-GPS offset is uncertain (spread {clock.spread_ns / 1e3:.0f} us, "
                    f"{clock.n_outliers} of {clock.n_samples} pairs rejected)"
                )
        convert_frames = kind == "ford" and options.encoding == "ros2" and options.frame in (None, "enu")
        wanted = {}
        for c in bag.connections:
            out = f"{ns}{c.topic}" if c.topic.startswith("/") else f"{ns}/{c.topic}"
            if _selected(c.topic, out, options):
                wanted[c.id] = out
        plan = _BagPlan(path, bag, kind, vehicle, ns, clock, convert_frames, wanted, path.stat().st_size)
        if kind == "ford":
            _plan_lidar(plan, options)
            _plan_objects(plan, options)
        plans.append(plan)
    return plans


def _check_topics(plans: list[_BagPlan], options: ConvertOptions, warnings: list[str]) -> None:
    """InputError when two bags would write the same output topic (a shared namespace merges two vehicles) or
    when --topics selects nothing; a warning for each --topics pattern that matches no topic."""
    owner: dict[str, Path] = {}
    for p in plans:
        for out in [*p.wanted.values(), *(topic for topic, _fn in p.derived.values())]:  # copied and derived
            first = owner.setdefault(out, p.path)
            if first != p.path:
                raise InputError(
                    f"{first.name} and {p.path.name} would both write {out} (namespace {p.namespace or '(none)'}); "
                    "give each bag its own --namespace"
                )
    if options.topics:
        every = sorted({c.topic for p in plans for c in p.bag.connections})
        if not owner:
            raise ConfigError(
                f"--topics {','.join(options.topics)} matches no topic of the bags; topics: {', '.join(every)}"
            )
        for pat in options.topics:
            outs = [out for p in plans for c in p.bag.connections for out in (c.topic, p.wanted.get(c.id, ""))]
            if not any(fnmatch.fnmatchcase(t, pat) for t in outs if t):
                warnings.append(f"--topics {pat} matches no topic of the bags")


def _plan_lidar(plan: _BagPlan, options: ConvertOptions) -> None:
    """VelodyneScan topics of a Ford bag: clouds derived and/or scans copied per --lidar, and /tf_static."""
    from toolkit.ford import lidar_convert as lc
    from toolkit.io.convert import StaticMessage

    if options.lidar not in lc.LIDAR_MODES:
        raise ConfigError(f"unknown --lidar {options.lidar!r}; use one of {', '.join(lc.LIDAR_MODES)}")
    scans = [c for c in plan.bag.connections if c.msgtype == lc.SCAN_MSGTYPE and c.id in plan.wanted]
    if not scans:
        return
    directory = Path(options.calibration) if options.calibration is not None else plan.path.parent
    sensors = sorted({lc.sensor_name(c.topic) for c in scans})
    ros2 = options.encoding == "ros2"
    extr = lc.static_transforms(directory, sensors, plan.convert_frames)
    if options.lidar != "packets":
        decoder = lc.load_calibration(directory)
        offset = plan.clock.host_minus_gps_ns if (plan.clock and ros2) else None
        for c in scans:
            out = plan.wanted[c.id]
            fn = lc.ScanToCloud(decoder, f"{plan.path.name} {c.topic}", "cdr" if ros2 else "ros1", offset)
            plan.derived[c.id] = (lc.cloud_topic(out), fn)
            if options.lidar == "points":
                del plan.wanted[c.id]
    t0 = plan.bag.start_ns - (plan.clock.host_minus_gps_ns if plan.clock else 0)
    stamp = t0 if ros2 else plan.bag.start_ns
    payload = lc.tf_static_payload(extr, stamp, "cdr" if ros2 else "ros1")
    plan.statics.append(StaticMessage(f"{plan.namespace}{lc.TF_STATIC_TOPIC}", lc.TF_MSGTYPE, t0, payload))


def _plan_objects(plan: _BagPlan, options: ConvertOptions) -> None:
    """MarkerArray topics of a Ford bag (synth's /ground_truth/objects) in CDR output: re-encoded for ROS 2,
    on the GPS timeline, ENU/FLU when frames are converted (toolkit.ford.objects_convert)."""
    from toolkit.ford.objects_convert import MARKERS_MSGTYPE, MarkersToCdr

    if options.encoding != "ros2":
        return  # ROS 1 output copies the bytes as they are
    offset = plan.clock.host_minus_gps_ns if plan.clock else None
    for c in plan.bag.connections:
        if c.msgtype == MARKERS_MSGTYPE and c.id in plan.wanted and c.id not in plan.derived:
            fn = MarkersToCdr(f"{plan.path.name} {c.topic}", offset, plan.convert_frames)
            plan.derived[c.id] = (plan.wanted.pop(c.id), fn)


def _check_plans(plans: list[_BagPlan], warnings: list[str]) -> None:
    seen: dict[int, Path] = {}
    for p in plans:
        if p.kind != "ford" or p.vehicle is None:
            continue
        if p.vehicle in seen:
            raise InputError(
                f"{seen[p.vehicle].name} and {p.path.name} are both vehicle V{p.vehicle}; give one bag per vehicle "
                "(or set --vehicle BAG=N)"
            )
        seen[p.vehicle] = p.path
    synced = [p for p in plans if p.clock is not None and p.bag.chunks]
    if synced and any(p.clock is None for p in plans):
        warnings.append("some bags are on GPS time and some on their host clock; their times are not comparable")
    if len(synced) > 1:
        lo = max(p.bag.start_ns - p.clock.host_minus_gps_ns for p in synced)
        hi = min(p.bag.end_ns - p.clock.host_minus_gps_ns for p in synced)
        if lo >= hi:
            spans = ", ".join(
                f"{p.path.name} GPS {(p.bag.start_ns - p.clock.host_minus_gps_ns) / 1e9:.1f}-"
                f"{(p.bag.end_ns - p.clock.host_minus_gps_ns) / 1e9:.1f} s"
                for p in synced
            )
            raise InputError(f"the logs do not overlap in GPS time ({spans}); convert bags of the same drive together")


def convert(
    inputs: Sequence[str | os.PathLike[str]],
    output: str | os.PathLike[str],
    options: ConvertOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ConvertResult:
    """Convert ROS 1 bags to one MCAP file (see the module docstring); returns what was done."""
    from toolkit.io.mcap_writer import McapWriter

    options = options or ConvertOptions()
    t_start = time.perf_counter()
    if options.encoding not in ("ros2", "ros1"):
        raise ConfigError(f"unknown encoding {options.encoding!r}; use ros2 or ros1")
    if options.frame not in (None, "enu", "ned"):
        raise ConfigError(f"unknown frame {options.frame!r}; use enu or ned")
    if options.encoding == "ros1" and options.frame == "enu":
        raise ConfigError("--encoding ros1 copies the ROS 1 bytes losslessly; frame conversion needs --encoding ros2")
    out = Path(output)
    paths = [Path(p) for p in inputs]
    if not paths:
        raise ConfigError("no input bags given")
    for p in paths:
        if p.suffix != ".bag":
            raise InputError(f"{p}: expected a ROS 1 .bag file")
    if len({p.resolve() for p in paths}) != len(paths):
        raise InputError("the same bag is given twice")
    _check_options(paths, options)
    check_writable(out, options.force)
    check_not_input([out], paths)
    warnings: list[str] = []
    stores = new_stores()
    plans: list[_BagPlan] = []
    try:
        plans = _analyse(paths, options, stores[0], warnings)
        _check_plans(plans, warnings)
        _check_topics(plans, options, warnings)
        ros2 = options.encoding == "ros2"
        profile = "ros2" if ros2 else "ros1"
        rules = [p.rules() for p in plans]
        with McapWriter(out, force=options.force, profile=profile, chunk_size=options.chunk_size, batched=True) as w:
            per_bag = transcode(
                rules, w, stores, ros2, warnings, lambda w: _write_metadata(w, plans, options), progress
            )
    finally:
        for p in plans:
            p.bag.close()
    reports = []
    topic_counts: dict[str, int] = {}
    for bi, plan in enumerate(plans):
        tc = per_bag[bi]
        topic_counts.update(tc)
        off = plan.clock.host_minus_gps_ns if plan.clock else None
        reports.append(
            BagReport(
                plan.path,
                plan.kind,
                plan.namespace,
                plan.vehicle,
                plan.clock,
                "enu" if plan.convert_frames else "as-recorded",
                sum(tc.values()),
                tc,
                plan.bag.start_ns - off if off is not None else None,
                plan.bag.end_ns - off if off is not None else None,
            )
        )
    return ConvertResult(
        out,
        options.encoding,
        reports,
        topic_counts,
        int(sum(topic_counts.values())),
        sum(p.size for p in plans),
        out.stat().st_size,
        time.perf_counter() - t_start,
        warnings,
    )


def _write_metadata(w: Any, plans: list[_BagPlan], options: ConvertOptions) -> None:
    from toolkit import __version__ as version

    ros2 = options.encoding == "ros2"
    w.metadata(
        "toolkit.convert",
        {
            "inputs": ",".join(p.path.name for p in plans),
            "encoding": options.encoding,
            "frame": "enu" if any(p.convert_frames for p in plans) else "as-recorded",
            "timeline": "gps" if any(p.clock for p in plans) else "host",
            "header_stamps": "gps" if ros2 and any(p.clock for p in plans) else "as-recorded",
            "toolkit_version": version,
        },
    )
    for p in plans:
        vals = {
            "bag": p.path.name,
            "kind": p.kind,
            "namespace": p.namespace,
            "vehicle": "" if p.vehicle is None else str(p.vehicle),
            "clock_sync": "yes" if p.clock else "no",
        }
        if p.clock:
            vals.update(p.clock.as_metadata())
            vals["timeline"] = "GPS time from /gps_time time_ref; log_time = record time - host_minus_gps_ns"
            vals["header_stamps"] = "shifted to GPS time" if ros2 else "host clock (ros1 bytes copied unchanged)"
        w.metadata(f"clock_sync{p.namespace or '/' + p.path.stem}", vals)
    frames_meta = fr.FRAME_METADATA_ENU if any(p.convert_frames for p in plans) else fr.FRAME_METADATA_NED
    frames_meta = {**frames_meta, "bags": ",".join(p.path.name for p in plans if p.kind == "ford")}
    if any(p.convert_frames and _has_markers(p) for p in plans):
        frames_meta["markers"] = MARKERS_FRAME_NOTE
    w.metadata("frames", frames_meta)


MARKERS_FRAME_NOTE = (
    "visualization_msgs/MarkerArray (/ground_truth/objects): pose.position p_enu = C p_ned, pose.orientation "
    "R' = C R D (body frame_id: D p, D R D), points D p, scale kept, frame_id kept (map is then ENU)"
)


def _has_markers(p: _BagPlan) -> bool:
    from toolkit.ford.objects_convert import MarkersToCdr

    return any(isinstance(fn, MarkersToCdr) for _topic, fn in p.derived.values())
