"""The follower's LiDAR point clouds for a recording: PointCloud2 topics of a converted MCAP, every n-th revolution
of the fuse window, moved into the vehicle's body frame with the /tf_static extrinsics (as ROS tf would).

An MCAP that carries the raw velodyne_msgs/VelodyneScan packets instead (what `convert` copies through today)
is decoded with the reference HDL-32E decoder (toolkit.lidar.hdl32e: velodyne_pointcloud's geometry and range
limits), its extrinsics taken from /tf_static or else from the `extrinsics_<frame>.yaml` files beside the input
(Ford's FRD body, turned into FLU like every converted frame). Only a recording uses the clouds (the metrics do
not), so they are read after the run, revolution by revolution, straight from the file: nothing of them is kept
in the decoded-input cache.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.config import FuseConfig
from toolkit.fuse.load import FuseInput
from toolkit.model import FuseResult, PointCloudSeries
from toolkit.perceive.revolutions import iter_sensor_revolutions


def load_follower_clouds(
    path: Path | str,
    follower_vehicle: int,
    t0_ns: int,
    t1_ns: int,
    every_n: int,
    calibration_dir: Path | str | None = None,
) -> dict[str, PointCloudSeries]:
    """Every `every_n`-th revolution stamped in [t0_ns, t1_ns] of each of the follower's PointCloud2 topics (or,
    without any, VelodyneScan topics) in the MCAP at `path`, in the body frame (the parent of the sensor's frame in
    /tf_static, else the extrinsics files in `calibration_dir`); {} without any."""
    parts: dict[str, list] = {}
    for rev in iter_sensor_revolutions(
        path, follower_vehicle, t0_ns, t1_ns, every_n=every_n, calibration_dir=calibration_dir
    ):
        parts.setdefault(rev.frame, []).append((rev.t_ns, rev.xyz_m, rev.intensity))
    return {
        name: PointCloudSeries(
            name=name,
            t_ns=np.array([r[0] for r in rows], np.int64),
            counts=np.array([len(r[1]) for r in rows], np.int64),
            xyz_m=np.concatenate([r[1] for r in rows]).reshape(-1, 3),
            intensity=np.concatenate([r[2] for r in rows]),
        )
        for name, rows in sorted(parts.items())
    }


def add_follower_clouds(result: FuseResult, inp: FuseInput, config: FuseConfig) -> None:
    """Attach the follower's point clouds of the run's window to `result` (for its .rrd), when `record.lidar` is
    on and the input MCAP has them."""
    truth = result.streams.get("follower/ground_truth")
    if not config.record.lidar or not inp.mcap or truth is None or len(truth) == 0:
        return
    result.clouds = load_follower_clouds(
        inp.mcap,
        inp.follower_vehicle,
        int(truth.t_ns[0]),
        int(truth.t_ns[-1]),
        config.record.lidar_every_n,
        calibration_dir=inp.calibration_dir or None,
    )
