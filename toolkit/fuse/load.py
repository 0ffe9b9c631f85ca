"""Loading a fuse run's input streams: both vehicles' poses (and GPS) from a converted MCAP."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from toolkit.errors import InputError, MissingTopicError
from toolkit.model import GpsTrack
from toolkit.trajectory import Trajectory

POSE_TOPICS = ("pose_ground_truth", "pose_raw")
GPS_TOPIC = "gps"


@dataclass(frozen=True)
class FuseInput:
    """Everything `run_fuse` reads from the input, loaded once (a sweep shares it across cells)."""

    source: str
    smart_vehicle: int
    follower_vehicle: int
    smart_truth: Trajectory
    smart_raw: Trajectory
    follower_truth: Trajectory
    follower_raw: Trajectory
    gps: dict[str, GpsTrack] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    load_s: float = 0.0
    mcap: str = ""  # the MCAP the streams came from (a recording reads the point clouds from it)
    calibration_dir: str = ""  # the folder of the input (bags or MCAP): the LiDAR extrinsics files beside it


def load_fuse_input(path: Path, smart_vehicle: int, follower_vehicle: int) -> FuseInput:
    """Both vehicles' /pose_ground_truth, /pose_raw (and /gps when present) from a converted MCAP."""
    from toolkit.io.mcap_poses import read_topics  # lazy: the mcap reader

    need = {f"/v{v}/{t}": (v, t) for v in (smart_vehicle, follower_vehicle) for t in POSE_TOPICS}
    gps = [f"/v{v}/{GPS_TOPIC}" for v in (smart_vehicle, follower_vehicle)]
    try:
        data = read_topics(path, list(need), optional=gps)
    except MissingTopicError as err:
        found = sorted({int(m[1]) for t in err.present if (m := re.fullmatch(r"/v(\d+)/pose_ground_truth", t))})
        if found:
            raise MissingTopicError(
                f"{err}; vehicles with ground truth here: {', '.join(f'V{v}' for v in found)} "
                "(choose them with --set input.smart_vehicle=N --set input.follower_vehicle=M)",
                err.missing,
                err.present,
            ) from None
        raise
    conv = data.metadata.get("toolkit.convert", {})
    if conv and (conv.get("frame") != "enu" or conv.get("header_stamps") not in (None, "gps")):
        raise InputError(
            f"{path}: converted with frame {conv.get('frame')!r} and header stamps {conv.get('header_stamps')!r}; "
            "fuse needs ENU poses stamped on the GPS timeline: convert with the defaults (--encoding ros2, ENU)"
        )
    traj = {need[k]: v for k, v in data.streams.items() if k in need}
    tracks: dict[str, GpsTrack] = {}
    for name, v in (("smart", smart_vehicle), ("follower", follower_vehicle)):
        fix = data.gps.get(f"/v{v}/{GPS_TOPIC}")
        if fix is not None:
            tracks[name] = GpsTrack(name, fix[0], fix[1][:, 0], fix[1][:, 1], fix[1][:, 2])
    return FuseInput(
        source=str(path),
        smart_vehicle=smart_vehicle,
        follower_vehicle=follower_vehicle,
        smart_truth=traj[(smart_vehicle, "pose_ground_truth")],
        smart_raw=traj[(smart_vehicle, "pose_raw")],
        follower_truth=traj[(follower_vehicle, "pose_ground_truth")],
        follower_raw=traj[(follower_vehicle, "pose_raw")],
        gps=tracks,
        metadata=data.metadata,
        mcap=str(path),
    )
