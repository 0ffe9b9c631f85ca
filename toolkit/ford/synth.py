"""`toolkit synth`: the synthetic two-vehicle scenario written as two Ford-format ROS 1 bags.

The scenario (toolkit.ford.scenario) gives the truth, the sensor models (toolkit.ford.sensors)
the per-topic values and timing; here each topic becomes one numpy structured array laid out
exactly as its ROS 1 serialization (fixed size, since every frame id is constant), and the
fast writer (toolkit.ford.bagwrite) writes the bag. Message definitions and MD5 sums come from
rosbags' noetic typestore, so the bags are indistinguishable in format from the real logs.

Frames (NED world, FRD body): /pose_ground_truth, /pose_raw, /pose_localized in `map`; /tf one
transform `map` -> `body` (the true pose); /velocity_raw in `body` (FRD body velocity); /imu in
`imu` (FRD axes, at schema.IMU_LEVER_ARM_FRD_M); /gps and /gps_time in `gps` (source `gps`).
Header seq is the message's index on its topic's nominal grid (gaps = dropped messages; for the
200 Hz topics it indexes Scenario.smart / .follower). Times: header stamps and record times on the
vehicle's host clock; /gps_time time_ref and the truth on the GPS timeline (Unix ns, UTC).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.errors import ConfigError, OutputExistsError, ToolkitError
from toolkit.ford import lidar_rig, schema
from toolkit.ford.bagwrite import COMPRESSIONS, RawTopic, write_bag
from toolkit.ford.scenario import Scenario, check_scenario_args, generate_scenario
from toolkit.ford.sensors import (
    GPS_FRAME,
    GPS_TIME_SOURCE,
    IMU_FRAME,
    VELOCITY_FRAME,
    Timing,
    VehicleSensors,
    draw_host_offsets,
    simulate_sensors,
)
from toolkit.io.atomic import atomic_output, check_writable

DEFAULT_SEED = 0
# Bump whenever the generated data change for a given seed (caches of converted scenarios should key on it).
GENERATOR_VERSION = 3
DEFAULT_DATE = "2017-07-24"
CALLER_ID = "/ford_synth"
NAVSAT_STATUS_GBAS_FIX = 2  # differentially corrected fix
NAVSAT_SERVICE_GPS = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2

_DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")


@dataclass(frozen=True)
class SynthResult:
    """What `write_ford_bags` wrote: bag per vehicle (1 smart, 2 follower), host clock offsets, the truth.

    `sensors` holds every topic's values and timing per vehicle, exactly as written (for tests and
    for callers that want the raw arrays without reading the bags back).
    """

    bags: dict[int, Path]
    host_minus_gps_ns: dict[int, int]
    scenario: Scenario
    sensors: dict[int, VehicleSensors] | None = None
    lidar_files: tuple[Path, ...] = ()  # calibration and extrinsics YAML files (with --lidar)
    lidar_scans: dict[int, dict[str, int]] | None = None  # scans per LiDAR topic, per vehicle


# --------------------------------------------------------------------------- ROS 1 layouts


def _header_dtype(frame: str) -> list[tuple]:
    return [("seq", "<u4"), ("sec", "<u4"), ("nsec", "<u4"), ("frame_len", "<u4"), ("frame", f"S{len(frame)}")]


def _fill_header(a: np.ndarray, timing: Timing, frame: str) -> None:
    a["seq"] = timing.seq
    a["sec"] = timing.stamp_ns // 1_000_000_000
    a["nsec"] = timing.stamp_ns % 1_000_000_000
    a["frame_len"] = len(frame)
    a["frame"] = frame.encode()


def _as_rows(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint8).reshape(len(a), a.dtype.itemsize)


def encode_pose_stamped(timing: Timing, p: np.ndarray, q: np.ndarray, frame: str = schema.WORLD_FRAME) -> np.ndarray:
    """geometry_msgs/PoseStamped, (N, L) uint8."""
    a = np.empty(len(timing), dtype=np.dtype([*_header_dtype(frame), ("p", "<f8", (3,)), ("q", "<f8", (4,))]))
    _fill_header(a, timing, frame)
    a["p"] = p
    a["q"] = q
    return _as_rows(a)


def encode_tf(
    timing: Timing, p: np.ndarray, q: np.ndarray, frame: str = schema.WORLD_FRAME, child: str = schema.BODY_FRAME
) -> np.ndarray:
    """tf2_msgs/TFMessage with one geometry_msgs/TransformStamped frame -> child."""
    dt = np.dtype(
        [
            ("count", "<u4"),
            *_header_dtype(frame),
            ("child_len", "<u4"),
            ("child", f"S{len(child)}"),
            ("t", "<f8", (3,)),
            ("q", "<f8", (4,)),
        ]
    )
    a = np.empty(len(timing), dtype=dt)
    a["count"] = 1
    _fill_header(a, timing, frame)
    a["child_len"] = len(child)
    a["child"] = child.encode()
    a["t"] = p
    a["q"] = q
    return _as_rows(a)


def encode_vector3_stamped(timing: Timing, v: np.ndarray, frame: str = VELOCITY_FRAME) -> np.ndarray:
    """geometry_msgs/Vector3Stamped."""
    a = np.empty(len(timing), dtype=np.dtype([*_header_dtype(frame), ("v", "<f8", (3,))]))
    _fill_header(a, timing, frame)
    a["v"] = v
    return _as_rows(a)


def encode_imu(
    timing: Timing,
    q: np.ndarray,
    q_cov: np.ndarray,
    w: np.ndarray,
    w_cov: np.ndarray,
    f: np.ndarray,
    f_cov: np.ndarray,
    frame: str = IMU_FRAME,
) -> np.ndarray:
    """sensor_msgs/Imu."""
    dt = np.dtype(
        [
            *_header_dtype(frame),
            ("q", "<f8", (4,)),
            ("q_cov", "<f8", (9,)),
            ("w", "<f8", (3,)),
            ("w_cov", "<f8", (9,)),
            ("f", "<f8", (3,)),
            ("f_cov", "<f8", (9,)),
        ]
    )
    a = np.empty(len(timing), dtype=dt)
    _fill_header(a, timing, frame)
    a["q"] = q
    a["q_cov"] = q_cov
    a["w"] = w
    a["w_cov"] = w_cov
    a["f"] = f
    a["f_cov"] = f_cov
    return _as_rows(a)


def encode_navsatfix(
    timing: Timing, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, cov: np.ndarray, frame: str = GPS_FRAME
) -> np.ndarray:
    """sensor_msgs/NavSatFix (status GBAS fix, GPS service, diagonal known covariance)."""
    dt = np.dtype(
        [
            *_header_dtype(frame),
            ("status", "i1"),
            ("service", "<u2"),
            ("lat", "<f8"),
            ("lon", "<f8"),
            ("alt", "<f8"),
            ("cov", "<f8", (9,)),
            ("cov_type", "u1"),
        ]
    )
    a = np.empty(len(timing), dtype=dt)
    _fill_header(a, timing, frame)
    a["status"] = NAVSAT_STATUS_GBAS_FIX
    a["service"] = NAVSAT_SERVICE_GPS
    a["lat"] = lat
    a["lon"] = lon
    a["alt"] = alt
    a["cov"] = cov
    a["cov_type"] = COVARIANCE_TYPE_DIAGONAL_KNOWN
    return _as_rows(a)


def encode_time_reference(timing: Timing, source: str = GPS_TIME_SOURCE, frame: str = GPS_FRAME) -> np.ndarray:
    """sensor_msgs/TimeReference: header.stamp the host clock, time_ref the GPS time."""
    dt = np.dtype(
        [*_header_dtype(frame), ("ref_sec", "<u4"), ("ref_nsec", "<u4"), ("src_len", "<u4"), ("src", f"S{len(source)}")]
    )
    a = np.empty(len(timing), dtype=dt)
    _fill_header(a, timing, frame)
    a["ref_sec"] = timing.t_gps_ns // 1_000_000_000
    a["ref_nsec"] = timing.t_gps_ns % 1_000_000_000
    a["src_len"] = len(source)
    a["src"] = source.encode()
    return _as_rows(a)


def ford_topics(sensors: VehicleSensors) -> list[RawTopic]:
    """The Ford topics of one vehicle, serialized, in schema.TOPICS order."""
    store = schema.ros1_typestore()
    s = sensors
    payload: dict[str, tuple[np.ndarray, np.ndarray]] = {
        "/pose_ground_truth": (
            s.ground_truth.timing.record_ns,
            encode_pose_stamped(s.ground_truth.timing, s.ground_truth.p_ned, s.ground_truth.q_ned),
        ),
        "/pose_raw": (s.raw.timing.record_ns, encode_pose_stamped(s.raw.timing, s.raw.p_ned, s.raw.q_ned)),
        "/pose_localized": (
            s.localized.timing.record_ns,
            encode_pose_stamped(s.localized.timing, s.localized.p_ned, s.localized.q_ned),
        ),
        "/tf": (s.tf_timing.record_ns, encode_tf(s.tf_timing, s.ground_truth.p_ned, s.ground_truth.q_ned)),
        "/velocity_raw": (s.velocity.timing.record_ns, encode_vector3_stamped(s.velocity.timing, s.velocity.v)),
        "/imu": (
            s.imu.timing.record_ns,
            encode_imu(
                s.imu.timing, s.imu.q_ned, s.imu.orientation_cov, s.imu.w_frd, s.imu.w_cov, s.imu.f_frd, s.imu.f_cov
            ),
        ),
        "/gps": (
            s.gps.timing.record_ns,
            encode_navsatfix(s.gps.timing, s.gps.lat_deg, s.gps.lon_deg, s.gps.alt_m, s.gps.cov_enu),
        ),
        "/gps_time": (s.gps_time.record_ns, encode_time_reference(s.gps_time)),
    }
    out = []
    for spec in schema.TOPICS:
        msgdef, md5 = store.generate_msgdef(spec.msgtype)
        record_ns, data = payload[spec.topic]
        out.append(RawTopic(spec.topic, spec.msgtype, msgdef, md5, record_ns, data, callerid=CALLER_ID))
    return out


# --------------------------------------------------------------------------- top level


def bag_paths(out_dir: str | Path, date: str = DEFAULT_DATE, log: int = 1) -> dict[int, Path]:
    """Where the bags of vehicles 1 and 2 go: `{date}-V{n}-Log{log}.bag` in out_dir."""
    return {v: Path(out_dir) / f"{date}-V{v}-Log{log}.bag" for v in (1, 2)}


def _check_args(out_dir: Path, date: str, log: int, compression: str) -> None:
    if not isinstance(date, str) or not _DATE_RE.match(date):
        raise ConfigError(f"bad date {date!r}; give it as YYYY-MM-DD, like 2017-07-24")
    if isinstance(log, bool) or not isinstance(log, int | np.integer) or log < 0:
        raise ConfigError(f"log must be a non-negative integer, got {log}")
    if compression not in COMPRESSIONS:
        raise ConfigError(f"unknown compression {compression!r}; use one of {', '.join(COMPRESSIONS)}")
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f"{out_dir} exists and is not a directory; give an output directory")


def simulate(
    duration_s: float = 300.0, seed: int = DEFAULT_SEED, date: str = DEFAULT_DATE
) -> tuple[Scenario, dict[int, int], dict[int, VehicleSensors]]:
    """The scenario, host clock offsets and every topic of both vehicles, without writing anything."""
    scenario = generate_scenario(duration_s, seed, date)
    offsets = draw_host_offsets(np.random.default_rng([int(seed), 1]))
    sensors = {v: simulate_sensors(scenario, v, np.random.default_rng([int(seed), 2, v]), offsets[v]) for v in (1, 2)}
    return scenario, offsets, sensors


def write_ford_bags(
    out_dir: str | Path,
    duration_s: float = 300.0,
    seed: int = DEFAULT_SEED,
    date: str = DEFAULT_DATE,
    log: int = 1,
    force: bool = False,
    compression: str = "none",
    lidar: Sequence[str] = (),
    progress: Callable[[float, float], None] | None = None,
) -> SynthResult:
    """Generate the scenario and write `{date}-V1-Log{log}.bag` (smart) and `-V2-` (follower) into out_dir.

    `lidar`: roof HDL-32E colours (toolkit.ford.lidar_rig.COLORS) to simulate into both bags, with the
    calibration and extrinsics files beside them; none by default (the bags are then as without it).
    Both bags are written to temporary names and renamed only when both are complete; existing
    bags are refused unless `force`. `progress(done, total)` follows the LiDAR revolutions.
    """
    out = Path(out_dir)
    check_scenario_args(duration_s, seed)
    _check_args(out, date, log, compression)
    colors = tuple(lidar)
    bad = [c for c in colors if c not in lidar_rig.COLORS]
    if bad:
        raise ConfigError(f"unknown LiDAR {bad[0]!r}; use some of {', '.join(lidar_rig.COLORS)}")
    paths = bag_paths(out, date, int(log))
    for p in paths.values():
        check_writable(p, force)
    if colors:
        from toolkit.ford.lidar_write import lidar_file_paths

        for p in lidar_file_paths(out, colors):
            check_writable(p, force)
    scenario, offsets, sensors = simulate(duration_s, seed, date)
    files: tuple[Path, ...] = ()
    scans = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        with atomic_output(paths[1], force) as tmp1, atomic_output(paths[2], force) as tmp2:
            if not colors:
                write_bag(tmp1, ford_topics(sensors[1]), compression=compression)
                write_bag(tmp2, ford_topics(sensors[2]), compression=compression)
            else:
                scans = _write_lidar_bags({1: tmp1, 2: tmp2}, scenario, sensors, offsets, colors, seed,
                                          compression, progress)  # fmt: skip
        if colors:
            from toolkit.ford.lidar_write import write_lidar_files

            files = tuple(write_lidar_files(out, colors))
    except OSError as err:
        raise ToolkitError(f"cannot write the bags into {out}: {err.strerror or err}") from err
    return SynthResult(
        bags=paths,
        host_minus_gps_ns=offsets,
        scenario=scenario,
        sensors=sensors,
        lidar_files=files,
        lidar_scans=scans,
    )


def _write_lidar_bags(tmp, scenario, sensors, offsets, colors, seed, compression, progress):
    """Both vehicles' bags with LiDAR (toolkit.ford.lidar_write), progress over both."""
    from toolkit.ford.lidar_write import write_lidar_bag
    from toolkit.ford.scene import Scene

    scene = Scene(scenario)
    scans = {}
    for v in (1, 2):

        def part(done, total, v=v):
            if progress is not None:
                progress((v - 1) * total + done, 2 * total)

        scans[v] = write_lidar_bag(tmp[v], ford_topics(sensors[v]), scene, v, colors, offsets[v], seed,
                                   compression=compression, callerid=CALLER_ID, progress=part)  # fmt: skip
    return scans
