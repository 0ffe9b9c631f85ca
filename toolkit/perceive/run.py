"""`toolkit detect`: LiDAR detection of the lead vehicle over a converted MCAP, written as a detections MCAP
(toolkit.perceive.write) with a detection report (toolkit.perceive.report).

Inputs read from the MCAP (vehicles by `input.smart_vehicle` / `input.follower_vehicle`):
- the follower's LiDAR revolutions (its PointCloud2 topics, `--lidar` choosing the sensors; default all of them),
  moved into its body frame through /tf_static (or the extrinsics files beside the input);
- the follower's own estimate for the V2V prediction: /v<F>/pose_raw (its own localization) by default, or
  any PoseStamped / PoseWithCovarianceStamped / Odometry topic (`--follower-topic`); a topic without
  covariance gets the /pose_raw floors (raw_noise.floor_sigma_m, raw_noise.floor_sigma_deg);
- the smart vehicle's broadcast per perception.smart_pose (its /pose_ground_truth or its /pose_raw);
- both vehicles' /pose_ground_truth, when present, to score the detections (else the report says it is unscored).
Every check that can fail runs before any revolution is read; the output appears only when complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toolkit.config import FuseConfig, set_dotted
from toolkit.errors import ConfigError, InputError
from toolkit.io.topics import norm_topic
from toolkit.model import DetectionSeries
from toolkit.perceive.report import DetectionReport, detection_report
from toolkit.trajectory import Trajectory

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
FOLLOWER_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
)
BAG_MAGIC = b"#ROSBAG"

Progress = Callable[[str, float], None]  # (stage, fraction done)


def no_progress(stage: str, fraction: float) -> None:
    """The default progress callback: nothing."""


@dataclass(frozen=True)
class DetectOptions:
    """What the command line adds to the configuration."""

    lidar: str | None = None  # "red,blue" | "all"; None: all of the follower's sensors
    follower_topic: str | None = None  # None: /v<F>/pose_raw
    force: bool = False
    json: Path | None = None  # also write the report as JSON here (committed together with the MCAP)


@dataclass(frozen=True)
class DetectInput:
    """Everything read from the input before detection (the LiDAR revolutions are streamed later)."""

    path: Path
    lidar_topics: tuple[str, ...]
    follower_topic: str
    follower_estimate: Trajectory
    smart_broadcast: Trajectory
    smart_truth: Trajectory | None
    follower_truth: Trajectory | None
    t0_ns: int
    t1_ns: int
    calibration_dir: Path
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class DetectRun:
    """One `toolkit detect` run: what was read, what detection made of it, what was written."""

    input: DetectInput
    output: Path
    series: DetectionSeries
    perceived: Trajectory
    report: DetectionReport
    wall_s: float
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def duration_s(self) -> float:
        return (self.input.t1_ns - self.input.t0_ns) * 1e-9


# --------------------------------------------------------------------------- checks, before any work


def check_output(output: Path, force: bool, suffix: str = ".mcap", option: str = "-o") -> None:
    """A `suffix` file name whose folder is one or can be made (its nearest existing ancestor is a folder; the
    missing ones are created when the outputs are written), not in the way of anything unless --force."""
    from toolkit.io.atomic import check_writable

    output = Path(output)
    if output.suffix != suffix:
        raise ConfigError(f"{option} {output}: give a {suffix} file name")
    missing = missing_folders([output])
    folder = missing[0].parent if missing else output.parent
    if not folder.is_dir():
        raise InputError(f"cannot write {output}: {folder} is a file, not a folder; choose another {option}")
    check_writable(output, force)


def missing_folders(paths: list[Path]) -> list[Path]:
    """The folders of `paths` that do not exist yet, each with its missing ancestors, outermost first."""
    out: list[Path] = []
    for p in paths:
        chain = []
        folder = Path(p).parent
        while not folder.exists() and folder != folder.parent:
            chain.append(folder)
            folder = folder.parent
        out += [f for f in reversed(chain) if f not in out]
    return out


def check_outputs(output: Path, options: DetectOptions) -> None:
    """The detections MCAP and the optional JSON report: writable names, not the same file."""
    check_output(output, options.force)
    if options.json is not None:
        check_output(options.json, options.force, ".json", "--json")
        if Path(options.json).resolve() == Path(output).resolve():
            raise ConfigError("--json and -o name the same file")


def check_converted(path: Path) -> Path:
    """The input as a Path if it is an MCAP; a ROS 1 bag (by name or by its first bytes) is refused with the
    command that converts it."""
    from toolkit.io.reader import check_input

    p = Path(path)
    if p.is_file():
        with open(p, "rb") as fh:
            head = fh.read(len(BAG_MAGIC))
        if p.suffix == ".bag" or head == BAG_MAGIC:
            raise InputError(
                f"{p} is a ROS 1 bag; detect reads a converted MCAP: run `toolkit convert {p} [the other "
                "vehicle's bag] -o converted.mcap` first"
            )
    p = check_input(p)
    if p.suffix != ".mcap":
        raise InputError(f"{p}: detect reads a converted .mcap")
    return p


def follower_lidar_topics(path: Path, topics: dict[str, str], cfg: FuseConfig) -> tuple[str, ...]:
    """The follower's LiDAR topics perception.lidar chooses (toolkit.perceive.revolutions' rule; InputError naming
    the topics present when it has none, or none of the chosen sensors)."""
    from toolkit.config import lidar_sensors
    from toolkit.perceive.lidar import no_lidar_message
    from toolkit.perceive.revolutions import lidar_topics, select_sensors

    found = lidar_topics(topics, cfg.input.follower_vehicle)
    if not found:
        raise InputError(no_lidar_message(path, cfg.input.follower_vehicle, topics))
    return tuple(select_sensors(found, lidar_sensors(cfg.perception.lidar)))


def _with_floor_cov(traj: Trajectory, sigma_m: float, sigma_deg: float) -> Trajectory:
    """`traj` with the floors as its covariance when it has none (x, y, z: sigma_m; roll, pitch, yaw: sigma_deg)."""
    if traj.cov is not None:
        return traj
    cov = np.zeros((len(traj), 6, 6))
    cov[:, [0, 1, 2], [0, 1, 2]] = sigma_m**2
    cov[:, [3, 4, 5], [3, 4, 5]] = np.radians(sigma_deg) ** 2
    return Trajectory(traj.t_ns, traj.p, traj.q, cov, frame=traj.frame, child_frame=traj.child_frame, meta=traj.meta)


def read_detect_input(path: Path, cfg: FuseConfig, options: DetectOptions) -> DetectInput:
    """Check the input and read its poses (see the module docstring); InputError naming what is wrong."""
    from toolkit.io.mcap_poses import read_topics
    from toolkit.io.topics import open_topics

    path = check_converted(path)
    smart, follower = cfg.input.smart_vehicle, cfg.input.follower_vehicle
    with open_topics(path) as src:
        topics = dict(src.topics)
    clouds = follower_lidar_topics(path, topics, cfg)
    f_topic = norm_topic(options.follower_topic or f"/v{follower}/pose_raw")
    if f_topic not in topics:
        poses = sorted(t for t, ty in topics.items() if ty in FOLLOWER_TYPES)
        raise InputError(
            f"no follower estimate {f_topic} in the input; pose topics there: {', '.join(poses) or 'none'} "
            "(choose one with --follower-topic)"
        )
    if topics[f_topic] not in FOLLOWER_TYPES:
        raise InputError(
            f"--follower-topic {f_topic} carries {topics[f_topic]}; it must be a PoseStamped, "
            "PoseWithCovarianceStamped or Odometry"
        )
    s_name = "pose_ground_truth" if cfg.perception.smart_pose == "ground_truth" else "pose_raw"
    s_topic = f"/v{smart}/{s_name}"
    if s_topic not in topics:
        other = "raw" if s_name == "pose_ground_truth" else "ground_truth"
        raise InputError(
            f"no smart-vehicle broadcast {s_topic} in the input (perception.smart_pose = "
            f'"{cfg.perception.smart_pose}"); use --set perception.smart_pose={other} or another input.smart_vehicle'
        )
    truths = [f"/v{v}/pose_ground_truth" for v in (smart, follower)]
    data = read_topics(path, [f_topic, s_topic], optional=truths)
    floor = (cfg.raw_noise.floor_sigma_m, cfg.raw_noise.floor_sigma_deg)
    est = _with_floor_cov(data.streams[f_topic], *floor)
    broadcast = data.streams[s_topic]
    if s_name == "pose_raw":
        broadcast = _with_floor_cov(broadcast, *floor)
    s_truth, f_truth = (data.streams.get(t) for t in truths)
    notes = []
    if s_truth is None or f_truth is None:
        s_truth = f_truth = None
        notes.append("no scoring: the input lacks " + " and ".join(t for t in truths if t not in data.streams))
    t0 = max(int(est.t_ns[0]), int(broadcast.t_ns[0]))
    t1 = min(int(est.t_ns[-1]), int(broadcast.t_ns[-1]))
    t0 += round(cfg.input.start_s * 1e9)
    if cfg.input.duration_s > 0:
        t1 = min(t1, t0 + round(cfg.input.duration_s * 1e9))
    if t1 <= t0:
        raise InputError(
            f"{path}: the follower estimate {f_topic} and the broadcast {s_topic} do not overlap in time"
            + (" after input.start_s" if cfg.input.start_s > 0 else "")
        )
    return DetectInput(
        path=path,
        lidar_topics=clouds,
        follower_topic=f_topic,
        follower_estimate=est,
        smart_broadcast=broadcast,
        smart_truth=s_truth,
        follower_truth=f_truth,
        t0_ns=t0,
        t1_ns=t1,
        calibration_dir=path.parent,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------- the run


def run_detect(
    input_path: str | os.PathLike[str],
    output: str | os.PathLike[str],
    cfg: FuseConfig,
    options: DetectOptions | None = None,
    progress: Progress = no_progress,
) -> DetectRun:
    """Detect the lead vehicle in every revolution of the input, write the detections MCAP, report."""
    from toolkit.io.atomic import check_not_input, output_group
    from toolkit.perceive.settings import lidar_settings
    from toolkit.perceive.write import encode_detections, write_detections_mcap
    from toolkit.record.detection_msgs import topics_for

    t_start = time.perf_counter()
    options = options or DetectOptions()
    if options.lidar is not None:
        cfg = set_dotted(cfg, "perception.lidar", options.lidar)
    output = Path(output)
    check_outputs(output, options)
    inp = read_detect_input(Path(input_path), cfg, options)
    check_not_input([output, *([options.json] if options.json else [])], [inp.path])
    perception = _perceive(inp, cfg, progress)
    series = perception.series
    wrong_to = _wrong_to(inp, series, cfg) if inp.follower_truth is not None else ()
    report = detection_report(
        series,
        len(perception.perceived),
        perception.bins,
        wrong_m=cfg.detect.wrong_m,
        wrong_to=wrong_to,
        empty_scans=perception.n_empty,
    )
    progress("write", 0.0)
    est_at = _estimate_at(inp.follower_estimate, series.t_ns)
    encoded = encode_detections(
        series,
        perception.perceived,
        topics_for(cfg.input.follower_vehicle),
        *_box_origins(series, lidar_settings(cfg).detect.vehicle),
        observed_t_ns=perception.observed_t_ns,
        follower_estimate=est_at,
    )
    targets = [output, *([options.json] if options.json is not None else [])]
    created = missing_folders(targets)  # made by the write (as fuse and convert make theirs); removed if it fails
    try:
        with output_group(targets, options.force) as group:  # the MCAP and the JSON: both or neither
            write_detections_mcap(group.temp(output), encoded, _metadata(inp, cfg, report), force=True, name=output)
            if options.json is not None:
                group.temp(options.json).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    except BaseException:
        for folder in reversed(created):
            with contextlib.suppress(OSError):  # only an empty one: nothing of another writer's goes
                folder.rmdir()
        raise
    progress("write", 1.0)
    return DetectRun(
        input=inp,
        output=output,
        series=series,
        perceived=perception.perceived,
        report=report,
        wall_s=time.perf_counter() - t_start,
        notes=inp.notes,
    )


def _wrong_to(inp: DetectInput, series: DetectionSeries, cfg: FuseConfig) -> tuple[tuple[str, int], ...]:
    """(name, count) of the scene objects the wrong associations went to, most frequent first (the input's
    /v<F>/ground_truth/objects): a distractor's name when its box centre is within half a vehicle length of the
    associated box's, "the lead, misplaced" when the nearest is the lead itself, "nothing" when no object is near;
    () without wrong associations or objects."""
    from collections import Counter

    from toolkit.perceive.objects import nearest_objects, read_scene_objects
    from toolkit.perceive.report import wrong_associations

    wrong = wrong_associations(series, cfg.detect.wrong_m)
    if len(wrong) == 0:
        return ()
    objects = read_scene_objects(inp.path, cfg.input.follower_vehicle)
    if objects is None:
        return ()
    vehicle = cfg.detect.vehicle_box_center_m
    found = nearest_objects(objects, inp.follower_truth, series.t_ns[wrong], series.rel[wrong], vehicle)
    near = 0.5 * cfg.detect.vehicle_length_m
    names = [
        "the lead, misplaced" if role == "lead" else (name if np.isfinite(d) and d < near else "nothing")
        for name, role, d in found
    ]
    return tuple(Counter(names).most_common())


def _box_origins(series: DetectionSeries, vehicle) -> tuple[np.ndarray, np.ndarray]:
    """Each box's body origin (B, 3) by the vehicle model (o = c - R(yaw) box_center_m, as toolkit.detect.boxfit
    maps it) and (x, y, yaw) covariance (B, 3, 3), known for the associated box only (its relative pose's), -1
    ("unknown") for the others."""
    c = np.asarray(series.box_center_m, np.float64)
    yaw = np.asarray(series.box_yaw_rad, np.float64)
    dx, dy, dz = vehicle.box_center_m
    origin = np.column_stack(
        [
            c[:, 0] - (np.cos(yaw) * dx - np.sin(yaw) * dy),
            c[:, 1] - (np.sin(yaw) * dx + np.cos(yaw) * dy),
            c[:, 2] - dz,
        ]
    )
    cov = np.full((len(yaw), 3, 3), -1.0)
    first = np.concatenate([[0], np.cumsum(series.counts)[:-1]]).astype(np.int64)
    assoc = np.flatnonzero(series.associated_box >= 0)
    lead = first[assoc] + series.associated_box[assoc]
    cov[lead] = series.rel_cov[assoc]
    return origin, cov


def _estimate_at(est: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """The follower estimate interpolated at the revolution stamps it covers (for the output's /tf)."""
    from toolkit.sim.pairing import interpolate_at

    it = interpolate_at(est, np.asarray(t_ns, np.int64), 200_000_000)
    return Trajectory(np.asarray(t_ns, np.int64)[it.query_idx], it.p, it.q, frame="map", child_frame="base_link")


def _metadata(inp: DetectInput, cfg: FuseConfig, report: DetectionReport) -> dict[str, dict[str, str]]:
    from toolkit.config import config_to_dict
    from toolkit.record.flatten import text_config

    return {
        "detect_report": {"json": json.dumps(report.to_dict())},
        "detect_config": text_config(config_to_dict(cfg)),
        "detect_run": {
            "input": str(inp.path),
            "lidar_topics": ",".join(inp.lidar_topics),
            "follower_topic": inp.follower_topic,
            "t0_ns": str(inp.t0_ns),
            "t1_ns": str(inp.t1_ns),
            "scored": json.dumps(report.scored),
        },
    }


def _perceive(inp: DetectInput, cfg: FuseConfig, progress: Progress):
    """toolkit.perceive.lidar over the input's window, with the configuration's settings (perceive.settings)."""
    from toolkit.perceive.lidar import lidar_perception
    from toolkit.perceive.settings import lidar_settings

    progress("detect", 0.0)
    result = lidar_perception(
        inp.path,
        cfg.input.smart_vehicle,
        cfg.input.follower_vehicle,
        inp.follower_estimate,
        inp.smart_broadcast,
        inp.t0_ns,
        inp.t1_ns,
        lidar_settings(cfg),
        np.random.default_rng(cfg.seed),
        smart_truth=inp.smart_truth,
        follower_truth=inp.follower_truth,
        calibration_dir=inp.calibration_dir,
        progress=lambda f: progress("detect", max(f, 1e-9)),
    )
    progress("detect", 1.0)
    return result
