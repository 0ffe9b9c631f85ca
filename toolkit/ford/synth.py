"""`toolkit synth`: the synthetic two-vehicle scenario written as two Ford-format ROS 1 bags.

The scenario (toolkit.ford.scenario) gives the truth, the sensor models (toolkit.ford.sensors)
the per-topic values and timing; here each topic becomes one numpy structured array laid out
exactly as its ROS 1 serialization (fixed size, since every frame id is constant), and the
fast writer (toolkit.io.bag1_write) writes the bag. Message definitions and MD5 sums come from
rosbags' noetic typestore, so the bags are indistinguishable in format from the real logs.

Frames (NED world, FRD body): /pose_ground_truth, /pose_raw, /pose_localized in `map`; /tf one
transform `map` -> `body` (the true pose); /velocity_raw in `body` (FRD body velocity); /imu in
`imu` (FRD axes, at schema.IMU_LEVER_ARM_FRD_M); /gps and /gps_time in `gps` (source `gps`).
Header seq is the message's index on its topic's nominal grid (gaps = dropped messages; for the
200 Hz topics it indexes Scenario.smart / .follower). Times: header stamps and record times on the
vehicle's host clock; /gps_time time_ref and the truth on the GPS timeline (Unix ns, UTC).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.errors import ConfigError, OutputExistsError, write_error
from toolkit.ford import lidar_rig, schema
from toolkit.ford.scenario import Scenario, check_scenario_args, default_t0_gps_ns, generate_scenario
from toolkit.ford.sensors import (
    GPS_FRAME,
    GPS_TIME_SOURCE,
    IMU_FRAME,
    VELOCITY_FRAME,
    GpsStream,
    ImuStream,
    PoseStream,
    Timing,
    VectorStream,
    VehicleSensors,
    draw_host_offsets,
    simulate_sensors,
)
from toolkit.io.atomic import check_writable, output_group
from toolkit.io.bag1_write import COMPRESSIONS, RawTopic, write_bag
from toolkit.ros.records import records_for, rows, set_stamps, set_time, set_vector
from toolkit.ros.typestores import ros1_typestore

DEFAULT_SEED = 0
DEFAULT_DATE = "2017-07-24"
CALLER_ID = "/ford_synth"
NAVSAT_STATUS_GBAS_FIX = 2  # differentially corrected fix
NAVSAT_SERVICE_GPS = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2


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


# --------------------------------------------------------------------------- ROS 1 messages


def _records(msgtype: str, timing: Timing, strings: dict[str, str]) -> np.ndarray:
    """Zeroed ROS 1 records of a topic (toolkit.ros layout) with the header (seq, stamp, frame) filled."""
    rec, _lay = records_for(msgtype, "ros1", len(timing), strings)
    rec["header.seq"] = timing.seq
    set_stamps(rec, timing.stamp_ns)
    return rec


def pose_stamped(s: PoseStream) -> np.ndarray:
    """geometry_msgs/PoseStamped in `map`, (N, L) uint8."""
    rec = _records("geometry_msgs/msg/PoseStamped", s.timing, {"header.frame_id": schema.WORLD_FRAME})
    set_vector(rec, "pose.position", s.p_ned)
    set_vector(rec, "pose.orientation", s.q_ned)
    return rows(rec)


def tf_message(timing: Timing, s: PoseStream) -> np.ndarray:
    """tf2_msgs/TFMessage with one geometry_msgs/TransformStamped map -> body: the pose s at `timing`."""
    tr = "transforms.0"
    sizes = {"transforms": 1, f"{tr}.header.frame_id": schema.WORLD_FRAME, f"{tr}.child_frame_id": schema.BODY_FRAME}
    rec, _lay = records_for("tf2_msgs/msg/TFMessage", "ros1", len(timing), sizes)
    rec[f"{tr}.header.seq"] = timing.seq
    set_stamps(rec, timing.stamp_ns, header=f"{tr}.header")
    set_vector(rec, f"{tr}.transform.translation", s.p_ned)
    set_vector(rec, f"{tr}.transform.rotation", s.q_ned)
    return rows(rec)


def vector3_stamped(s: VectorStream) -> np.ndarray:
    """geometry_msgs/Vector3Stamped in `body`."""
    rec = _records("geometry_msgs/msg/Vector3Stamped", s.timing, {"header.frame_id": VELOCITY_FRAME})
    set_vector(rec, "vector", s.v)
    return rows(rec)


def imu(s: ImuStream) -> np.ndarray:
    """sensor_msgs/Imu in `imu`."""
    rec = _records("sensor_msgs/msg/Imu", s.timing, {"header.frame_id": IMU_FRAME})
    set_vector(rec, "orientation", s.q_ned)
    rec["orientation_covariance"] = s.orientation_cov
    set_vector(rec, "angular_velocity", s.w_frd)
    rec["angular_velocity_covariance"] = s.w_cov
    set_vector(rec, "linear_acceleration", s.f_frd)
    rec["linear_acceleration_covariance"] = s.f_cov
    return rows(rec)


def navsatfix(s: GpsStream) -> np.ndarray:
    """sensor_msgs/NavSatFix in `gps` (status GBAS fix, GPS service, diagonal known covariance)."""
    rec = _records("sensor_msgs/msg/NavSatFix", s.timing, {"header.frame_id": GPS_FRAME})
    rec["status.status"] = NAVSAT_STATUS_GBAS_FIX
    rec["status.service"] = NAVSAT_SERVICE_GPS
    rec["latitude"] = s.lat_deg
    rec["longitude"] = s.lon_deg
    rec["altitude"] = s.alt_m
    rec["position_covariance"] = s.cov_enu
    rec["position_covariance_type"] = COVARIANCE_TYPE_DIAGONAL_KNOWN
    return rows(rec)


def time_reference(timing: Timing) -> np.ndarray:
    """sensor_msgs/TimeReference in `gps`, source `gps`: header.stamp the host clock, time_ref the GPS time."""
    rec = _records("sensor_msgs/msg/TimeReference", timing, {"header.frame_id": GPS_FRAME, "source": GPS_TIME_SOURCE})
    set_time(rec, "time_ref", timing.t_gps_ns)
    return rows(rec)


def ford_topics(sensors: VehicleSensors) -> list[RawTopic]:
    """The Ford topics of one vehicle, serialized, in schema.TOPICS order."""
    store = ros1_typestore()
    s = sensors
    payload: dict[str, tuple[Timing, np.ndarray]] = {
        "/pose_ground_truth": (s.ground_truth.timing, pose_stamped(s.ground_truth)),
        "/pose_raw": (s.raw.timing, pose_stamped(s.raw)),
        "/pose_localized": (s.localized.timing, pose_stamped(s.localized)),
        "/tf": (s.tf_timing, tf_message(s.tf_timing, s.ground_truth)),
        "/velocity_raw": (s.velocity.timing, vector3_stamped(s.velocity)),
        "/imu": (s.imu.timing, imu(s.imu)),
        "/gps": (s.gps.timing, navsatfix(s.gps)),
        "/gps_time": (s.gps_time, time_reference(s.gps_time)),
    }
    out = []
    for spec in schema.TOPICS:
        msgdef, md5 = store.generate_msgdef(spec.msgtype)
        timing, data = payload[spec.topic]
        out.append(RawTopic(spec.topic, spec.msgtype, msgdef, md5, timing.record_ns, data, callerid=CALLER_ID))
    return out


# --------------------------------------------------------------------------- top level


def bag_paths(out_dir: str | Path, date: str = DEFAULT_DATE, log: int = 1) -> dict[int, Path]:
    """Where the bags of vehicles 1 and 2 go: `{date}-V{n}-Log{log}.bag` in out_dir."""
    return {v: Path(out_dir) / f"{date}-V{v}-Log{log}.bag" for v in (1, 2)}


def _check_args(out_dir: Path, date: str, log: int, compression: str) -> None:
    default_t0_gps_ns(date)  # a ConfigError for a bad date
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
    distractors: float = 1.0,
    lidar_vehicles: Sequence[int] = (1, 2),
) -> SynthResult:
    """Generate the scenario and write `{date}-V1-Log{log}.bag` (smart) and `-V2-` (follower) into out_dir.

    `lidar`: roof HDL-32E colours (toolkit.ford.lidar_rig.COLORS) to simulate into both bags, with the
    calibration and extrinsics files beside them; none by default (the bags are then as without it).
    `distractors`: the density of the LiDAR scene's parked and oncoming cars (toolkit.ford.scene.Scene).
    `lidar_vehicles`: the vehicles that carry those LiDARs (both by default); another vehicle's bag is then
    exactly its bag without LiDAR (no scans, no /ground_truth/objects), and a LiDAR vehicle's bag is the same
    bytes whichever others carry one (every draw is seeded per vehicle and sensor).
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
    lidar_on = tuple(sorted({int(v) for v in lidar_vehicles}))
    if not lidar_on or any(v not in (1, 2) for v in lidar_on):
        raise ConfigError(f"lidar_vehicles {tuple(lidar_vehicles)} must name vehicle 1 (smart), 2 (follower) or both")
    if colors or distractors != 1.0:
        from toolkit.ford.scene import check_distractors  # lazy: the scene (scipy) only with LiDAR

        check_distractors(distractors)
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
        with output_group([paths[1], paths[2]], force) as group:  # both bags or neither
            for v in sorted({1, 2} - set(lidar_on if colors else ())):  # a vehicle without LiDAR: its plain bag
                write_bag(group.temp(paths[v]), ford_topics(sensors[v]), compression=compression)
            if colors:
                scans = _write_lidar_bags({v: group.temp(paths[v]) for v in lidar_on}, scenario, sensors, offsets,
                                          colors, seed, compression, progress, distractors)  # fmt: skip
        if colors:
            from toolkit.ford.lidar_write import write_lidar_files

            files = tuple(write_lidar_files(out, colors))
    except OSError as err:
        raise write_error(err, f"the bags into {out}") from err
    return SynthResult(
        bags=paths, host_minus_gps_ns=offsets, scenario=scenario, sensors=sensors, lidar_files=files, lidar_scans=scans
    )


_LIDAR_JOB: dict = {}  # what a forked worker writing the other vehicle's bag inherits


def _lidar_job(v: int) -> dict[str, int]:
    """Write vehicle v's bag with LiDAR from the state the parent left in _LIDAR_JOB (a forked worker)."""
    from toolkit.ford.lidar_write import write_lidar_bag

    j = _LIDAR_JOB
    return write_lidar_bag(j["tmp"][v], ford_topics(j["sensors"][v]), j["scene"], v, j["colors"], j["offsets"][v],
                           j["seed"], compression=j["compression"], callerid=CALLER_ID,
                           progress=j["progress"] if v == min(j["tmp"]) else None,
                           split=len(j["tmp"]) == 1)  # fmt: skip


def _write_lidar_bags(tmp, scenario, sensors, offsets, colors, seed, compression, progress, distractors=1.0):
    """The bags with LiDAR (toolkit.ford.lidar_write) of the vehicles in `tmp` (vehicle -> temporary path): with
    both, vehicle 2 in a forked process when the machine has a second core (the two bags are independent), vehicle
    1 here; with one vehicle, half its sensors cast in a forked process (lidar_write's split). Progress follows
    the first vehicle's revolutions. Returns scans per LiDAR topic, per vehicle."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from toolkit.ford.lidar_write import can_fork
    from toolkit.ford.scene import Scene

    scene = Scene(scenario, distractors=distractors)
    _LIDAR_JOB.update(tmp=tmp, sensors=sensors, scene=scene, colors=colors, offsets=offsets, seed=seed,
                      compression=compression, progress=progress)  # fmt: skip
    try:
        if len(tmp) == 2 and can_fork():
            with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork")) as pool:
                other = pool.submit(_lidar_job, 2)
                scans = {1: _lidar_job(1)}
                scans[2] = other.result()
        else:
            scans = {v: _lidar_job(v) for v in sorted(tmp)}
    finally:
        _LIDAR_JOB.clear()
    return scans
