"""`toolkit convert`'s policy: Ford ROS 1 bags (one per vehicle) -> one MCAP, namespaced, on the GPS timeline,
NED/FRD -> ENU/FLU.

Decides, per bag, what the generic transcoder (toolkit.io.convert) does: a Ford bag (it has the Ford
topics) gets its vehicle's namespace (`/v2`, from the file name or --vehicle), its clock put on the GPS
timeline from /gps_time (host - GPS offset, toolkit.io.clock), and its fields changed to ENU/FLU; other
bags are copied generically: every topic, no clock sync, no frame change. Also checks the set of bags (one
per vehicle, overlapping in GPS time) and writes the conversion's metadata records.

Frames (CDR output), as a multi-robot ROS setup names them: a Ford bag's frame ids get its vehicle's tf prefix
(the namespace without its slash: `v2/body`, `v2/imu`, `v2/gps`, `v2/lidar_red`; --frame-prefix), the shared
world frame `map` stays, and `<ns>/tf_static` holds the vehicle's static transforms: body -> imu (the IMU's
lever arm, axes aligned: schema.IMU_LEVER_ARM_FRD_M), body -> gps (identity: /gps reports the position of
the body's reference point, like /pose_raw) and body -> lidar_* (the extrinsics files), so each vehicle's
frames are one tree under map (map -> body from /tf).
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
from toolkit.ford.schema import BODY_FRAME, IMU_LEVER_ARM_FRD_M, TOPIC_TYPES, parse_log_name
from toolkit.geometry import FRD_TO_FLU
from toolkit.io import frames as fr
from toolkit.io.atomic import check_not_input, check_writable
from toolkit.io.bag1 import Bag1, BagConnection
from toolkit.io.clock import ClockOffset, estimate_offset
from toolkit.io.convert import BagRules, StaticMessage, new_stores, transcode
from toolkit.lidar.extrinsics import Extrinsics
from toolkit.ros.columns import decode
from toolkit.ros.records import time_ns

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
    # tf prefix of every bag's frame ids (CDR output); None: a Ford bag's namespace without its slash ("v2"),
    # a generic bag's frames as recorded; "": every bag's frames as recorded. frame_prefixes: per bag.
    frame_prefix: str | None = None
    frame_prefixes: dict[str, str] = field(default_factory=dict)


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


@dataclass(frozen=True)
class ConvertResult:
    """The outcome of a conversion: per bag reports, per output topic counts, sizes and time."""

    output: Path
    encoding: str
    bags: list[BagReport]
    topic_counts: dict[str, int]
    messages: int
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
    derived: dict = field(default_factory=dict)  # connection id -> (output topic, ScanToCloud)
    statics: list = field(default_factory=list)  # StaticMessage (/tf_static)
    frame_prefix: str = ""  # tf prefix of the bag's frame ids ("": as recorded)

    def rules(self) -> BagRules:
        """What the transcoder does with this bag (VelodyneScan packet stamps move with the header stamps)."""
        from toolkit.ford.lidar_convert import PACKET_STAMPS, SCAN_MSGTYPE

        offset = self.clock.host_minus_gps_ns if self.clock else None
        shift = {SCAN_MSGTYPE: (PACKET_STAMPS,)} if self.kind == "ford" else {}
        return BagRules(self.path, self.bag, self.wanted, offset, self.convert_frames, self.derived, self.statics,
                        self.frame_prefix, shift)  # fmt: skip


def is_ford_bag(conns: Sequence[BagConnection]) -> bool:
    """Whether a bag has the Ford topics (at least two of them, with their Ford types)."""
    have = {(c.topic, c.msgtype) for c in conns}
    return sum((t, m) in have for t, m in TOPIC_TYPES.items()) >= 2


def _lookup(mapping: dict[str, Any], path: Path) -> Any:
    return next((mapping[k] for k in (str(path), path.name, path.stem, str(path.resolve())) if k in mapping), None)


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
    host, gps = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for info in chunks:
        cm = bag.read_chunk(info, ids)
        cols = decode(cm.buf, cm.data_off, cm.data_len, "sensor_msgs/msg/TimeReference", "ros1", store1)
        host.append(time_ns(cols, "header.stamp"))
        gps.append(time_ns(cols, "time_ref"))
    return np.concatenate(host), np.concatenate(gps)


# a ROS name: tokens of letters, digits and underscores, each starting with a letter or underscore
_NAMESPACE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)*$")


def _check_options(paths: Sequence[Path], options: ConvertOptions) -> None:
    """ConfigError for a --vehicle / --namespace / --frame-prefix naming no given bag, for a namespace or prefix
    that is no ROS name, and for a frame prefix with ROS 1 output (its bytes are copied as recorded)."""
    names = {k for p in paths for k in (str(p), p.name, p.stem, str(p.resolve()))}
    given = ", ".join(p.name for p in paths)
    flags = (("--vehicle", options.vehicles), ("--namespace", options.namespaces),
             ("--frame-prefix", options.frame_prefixes))  # fmt: skip
    for flag, mapping in flags:
        for key, val in mapping.items():
            if key not in names:
                raise ConfigError(f"{flag} {key}={val}: {key} is not one of the bags given ({given})")
    for key, ns in options.namespaces.items():
        norm = "/" + ns.strip("/") if ns.strip("/") else ""
        if not _NAMESPACE.match(norm):
            raise ConfigError(
                f"--namespace {key}={ns}: not a ROS namespace (letters, digits and _, separated by /, e.g. /v1)"
            )
    prefixes = [("", options.frame_prefix or ""), *options.frame_prefixes.items()]
    for key, pre in prefixes:
        shown = f"{key}={pre}" if key else pre
        if pre.strip("/") and not _NAMESPACE.match("/" + pre.strip("/")):
            raise ConfigError(
                f"--frame-prefix {shown}: not a ROS name (letters, digits and _, separated by /, e.g. v1)"
            )
        if pre.strip("/") and options.encoding == "ros1":
            raise ConfigError(
                f"--frame-prefix {shown}: --encoding ros1 copies the ROS 1 bytes as recorded; "
                "renaming frames needs --encoding ros2"
            )


def _analyse(
    paths: Sequence[Path], options: ConvertOptions, store1: Any, warnings: list[str], opened: list[Bag1]
) -> list[_BagPlan]:
    """Each bag's plan; every bag it opens goes to `opened` at once, for the caller to close even if this raises."""
    plans: list[_BagPlan] = []
    for path in paths:
        bag = Bag1(path)
        bag.open()
        opened.append(bag)
        kind = "ford" if is_ford_bag(bag.connections) else "generic"
        vehicle = _lookup(options.vehicles, path)
        if vehicle is None and kind == "ford":
            name = parse_log_name(path)
            vehicle = name.vehicle if name else None
        ns = _lookup(options.namespaces, path)
        if ns is None:
            if kind == "ford" and vehicle is None:
                raise InputError(
                    f"{path}: cannot tell which vehicle this Ford bag is; name it like 2017-07-24-V1-Log1.bag "
                    f"or pass --vehicle {path.name}=1"
                )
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
        plan = _BagPlan(path, bag, kind, vehicle, ns, clock, convert_frames, wanted)
        plan.frame_prefix = _frame_prefix(plan, options)
        if kind == "ford":
            extrinsics = _plan_lidar(plan, options)
            _plan_statics(plan, options, extrinsics)
            _plan_objects(plan, options)
        plans.append(plan)
    return plans


def _frame_prefix(plan: _BagPlan, options: ConvertOptions) -> str:
    """The bag's tf prefix (see ConvertOptions.frame_prefix); always "" for ROS 1 output (bytes as recorded)."""
    if options.encoding != "ros2":
        return ""
    pre = _lookup(options.frame_prefixes, plan.path)
    if pre is None:
        pre = options.frame_prefix
    if pre is None:
        pre = plan.namespace if plan.kind == "ford" else ""
    return pre.strip("/")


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


def _plan_lidar(plan: _BagPlan, options: ConvertOptions) -> list:
    """VelodyneScan topics of a Ford bag: clouds derived and/or scans copied per --lidar; returns the LiDARs'
    extrinsics (body <- lidar_*, FLU when frames are converted) for /tf_static."""
    from toolkit.ford import lidar_convert as lc

    if options.lidar not in lc.LIDAR_MODES:
        raise ConfigError(f"unknown --lidar {options.lidar!r}; use one of {', '.join(lc.LIDAR_MODES)}")
    scans = [c for c in plan.bag.connections if c.msgtype == lc.SCAN_MSGTYPE and c.id in plan.wanted]
    if not scans:
        return []
    directory = Path(options.calibration) if options.calibration is not None else plan.path.parent
    sensors = sorted({lc.sensor_name(c.topic) for c in scans})
    ros2 = options.encoding == "ros2"
    extr = lc.static_transforms(directory, sensors, plan.convert_frames)
    if options.lidar != "packets":
        decoder = lc.load_calibration(directory)
        offset = plan.clock.host_minus_gps_ns if (plan.clock and ros2) else None
        for c in scans:
            out = plan.wanted[c.id]
            fn = lc.ScanToCloud(decoder, f"{plan.path.name} {c.topic}", "cdr" if ros2 else "ros1", offset,
                                plan.frame_prefix)  # fmt: skip
            plan.derived[c.id] = (lc.cloud_topic(out), fn)
            if options.lidar == "points":
                del plan.wanted[c.id]
    return extr


def _plan_statics(plan: _BagPlan, options: ConvertOptions, lidars: list) -> None:
    """`<ns>/tf_static` of a Ford bag: body -> imu, body -> gps and body -> each LiDAR, under the bag's tf prefix
    (see the module docstring), at the bag's start; written unless --topics / --exclude leave it out."""
    from toolkit.ford import lidar_convert as lc
    from toolkit.ford.sensors import GPS_FRAME, IMU_FRAME

    topic = f"{plan.namespace}{lc.TF_STATIC_TOPIC}"
    if not _selected(lc.TF_STATIC_TOPIC, topic, options) and not lidars:
        return
    imu_m = np.asarray(IMU_LEVER_ARM_FRD_M, np.float64)
    if plan.convert_frames:
        imu_m = FRD_TO_FLU @ imu_m
    identity = (0.0, 0.0, 0.0, 1.0)
    extr = [Extrinsics(BODY_FRAME, IMU_FRAME, tuple(imu_m.tolist()), identity),
            Extrinsics(BODY_FRAME, GPS_FRAME, (0.0, 0.0, 0.0), identity), *lidars]  # fmt: skip
    pre = plan.frame_prefix
    extr = [Extrinsics(fr.prefixed_frame(e.parent_frame, pre), fr.prefixed_frame(e.child_frame, pre), e.translation_m,
                       e.rotation_xyzw) for e in extr]  # fmt: skip
    ros2 = options.encoding == "ros2"
    t0 = plan.bag.start_ns - (plan.clock.host_minus_gps_ns if plan.clock else 0)
    stamp = t0 if ros2 else plan.bag.start_ns
    payload = lc.tf_static_payload(extr, stamp, "cdr" if ros2 else "ros1")
    plan.statics.append(StaticMessage(topic, lc.TF_MSGTYPE, t0, payload))


def _plan_objects(plan: _BagPlan, options: ConvertOptions) -> None:
    """MarkerArray topics of a Ford bag (synth's /ground_truth/objects) in CDR output: re-encoded for ROS 2,
    on the GPS timeline, ENU/FLU when frames are converted (toolkit.ford.objects_convert)."""
    from toolkit.ford.objects_convert import MARKERS_MSGTYPE, MarkersToCdr

    if options.encoding != "ros2":
        return  # ROS 1 output copies the bytes as they are
    offset = plan.clock.host_minus_gps_ns if plan.clock else None
    for c in plan.bag.connections:
        if c.msgtype == MARKERS_MSGTYPE and c.id in plan.wanted and c.id not in plan.derived:
            fn = MarkersToCdr(f"{plan.path.name} {c.topic}", offset, plan.convert_frames, plan.frame_prefix)
            plan.derived[c.id] = (plan.wanted.pop(c.id), fn)


def _check_plans(plans: list[_BagPlan], warnings: list[str], ros2: bool = True) -> None:
    by_prefix: dict[str, Path] = {}
    for p in plans:
        if ros2 and p.kind == "ford" and (first := by_prefix.setdefault(p.frame_prefix, p.path)) != p.path:
            shown = f"the frame prefix {p.frame_prefix!r}" if p.frame_prefix else "no frame prefix"
            warnings.append(
                f"{first.name} and {p.path.name} both name their frames with {shown} (body, imu, ...): viewers and "
                "tf will mix the two vehicles' frames; give each bag its own --frame-prefix BAG=PREFIX"
            )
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
    opened: list[Bag1] = []
    try:
        plans = _analyse(paths, options, stores[0], warnings, opened)
        _check_plans(plans, warnings, options.encoding == "ros2")
        _check_topics(plans, options, warnings)
        ros2 = options.encoding == "ros2"
        profile = "ros2" if ros2 else "ros1"
        rules = [p.rules() for p in plans]
        with McapWriter(out, force=options.force, profile=profile, chunk_size=options.chunk_size, batched=True) as w:
            per_bag = transcode(
                rules, w, stores, ros2, warnings, lambda w: _write_metadata(w, plans, options), progress
            )
    finally:
        for bag in opened:
            bag.close()
    topic_counts = {topic: n for tc in per_bag for topic, n in tc.items()}
    frame = {True: "enu", False: "as-recorded"}
    reports = [BagReport(p.path, p.kind, p.namespace, p.vehicle, p.clock, frame[p.convert_frames], sum(tc.values()), tc)
               for p, tc in zip(plans, per_bag, strict=True)]  # fmt: skip
    return ConvertResult(
        out,
        options.encoding,
        reports,
        topic_counts,
        int(sum(topic_counts.values())),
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
            "frame_prefix": p.frame_prefix,
        }
        if p.clock:
            vals.update(p.clock.as_metadata())
            vals["timeline"] = "GPS time from /gps_time time_ref; log_time = record time - host_minus_gps_ns"
            vals["header_stamps"] = "shifted to GPS time" if ros2 else "host clock (ros1 bytes copied unchanged)"
        w.metadata(f"clock_sync{p.namespace or '/' + p.path.stem}", vals)
    frames_meta = fr.FRAME_METADATA_ENU if any(p.convert_frames for p in plans) else fr.FRAME_METADATA_NED
    frames_meta = {**frames_meta, "bags": ",".join(p.path.name for p in plans if p.kind == "ford")}
    if any(p.frame_prefix for p in plans):
        frames_meta["frame_ids"] = (
            "each vehicle's frames under its tf prefix (clock_sync records: frame_prefix), e.g. v2/body, v2/imu, "
            "v2/gps, v2/lidar_red; map is shared; <ns>/tf_static: body -> imu, gps, lidar_*"
        )
        frames_meta["untouched"] = "NavSatFix (geodetic)"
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
