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

from toolkit import geometry as geo
from toolkit.config import FuseConfig
from toolkit.errors import InputError
from toolkit.fuse.load import FuseInput
from toolkit.model import FuseResult, PointCloudSeries

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])  # p_flu = D p_frd (Ford's body frame to REP-103)
# sensor_msgs/PointField datatypes -> numpy (little-endian, as every Ford log and the driver write them)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


def cloud_topics(channels: dict[str, str], follower_vehicle: int) -> list[str]:
    """The follower's PointCloud2 topics (`/v<N>/...`), sorted; its VelodyneScan topics when it has none."""
    prefix = f"/v{follower_vehicle}/"
    mine = {t: _norm(ty) for t, ty in channels.items() if t.startswith(prefix)}
    clouds = sorted(t for t, ty in mine.items() if ty == POINTCLOUD2)
    return clouds or sorted(t for t, ty in mine.items() if ty == VELODYNE_SCAN)


def scan_points(msg) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points in the sensor frame and (N,) float32 intensities of a deserialized VelodyneScan, decoded as
    velodyne_pointcloud's Transform nodelet does (model 32E, min_range 3.0, max_range 130.0)."""
    from toolkit.lidar import hdl32e

    if not msg.packets:
        return np.zeros((0, 3)), np.zeros(0, np.float32)
    pts = hdl32e.packet_points(hdl32e.decode_packets(np.stack([np.asarray(p.data, np.uint8) for p in msg.packets])))
    return pts.xyz_m, pts.intensity.astype(np.float32)


def file_extrinsics(folder: Path, frame: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) body FLU <- sensor from Ford's `extrinsics_<frame>.yaml` (FRD body) in `folder`; None if absent."""
    from toolkit.lidar.extrinsics import read_extrinsics

    path = folder / f"extrinsics_{frame}.yaml"
    if not path.is_file():
        return None
    e = read_extrinsics(path, frame)
    return FRD_TO_FLU @ geo.quat_to_matrix(e.rotation_xyzw), FRD_TO_FLU @ np.asarray(e.translation_m, np.float64)


def _norm(msgtype: str) -> str:
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


def cloud_fields(msg) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 x, y, z and (N,) float32 intensity (0 without one) of a deserialized PointCloud2; rows of
    NaN coordinates (a non-dense cloud's holes) dropped."""
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} has no x, y, z fields")
    if msg.is_bigendian:
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} is big-endian; convert it little-endian")
    names = [n for n in ("x", "y", "z", "intensity") if n in fields]
    formats = []
    for n in names:
        if fields[n].datatype not in POINTFIELD_DTYPES:
            raise InputError(f"PointCloud2 field {n} has an unknown datatype {fields[n].datatype}")
        formats.append(POINTFIELD_DTYPES[fields[n].datatype])
    n_points = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if n_points == 0 or step == 0:
        return np.zeros((0, 3)), np.zeros(0, np.float32)
    if len(data) < n_points * step:
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} has fewer data bytes than its points")
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": [fields[n].offset for n in names], "itemsize": step}
    )
    rec = data[: n_points * step].view(dtype)
    xyz = np.column_stack([rec["x"], rec["y"], rec["z"]]).astype(np.float64)
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else np.zeros(n_points, np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    return xyz[keep], inten[keep]


def static_transforms(msgs) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """child frame -> (parent frame, translation (3,), quaternion xyzw (4,)) of deserialized TFMessages."""
    out: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
    for msg in msgs:
        for tf in msg.transforms:
            t, r = tf.transform.translation, tf.transform.rotation
            out[tf.child_frame_id.lstrip("/")] = (
                tf.header.frame_id.lstrip("/"),
                np.array([t.x, t.y, t.z]),
                np.array([r.x, r.y, r.z, r.w]),
            )
    return out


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
    from mcap.reader import make_reader

    from toolkit.ros.typestores import ros2_typestore  # velodyne_msgs registered

    store = ros2_typestore()
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                return {}
            schemas = summary.schemas
            channels = {c.topic: schemas[c.schema_id].name for c in summary.channels.values()}
            topics = cloud_topics(channels, follower_vehicle)
            if not topics:
                return {}
            tf_topics = [t for t in (f"/v{follower_vehicle}/tf_static", "/tf_static") if t in channels]
            tf_msgs = [store.deserialize_cdr(m.data, TFMESSAGE) for _s, _c, m in reader.iter_messages(tf_topics)]
            extrinsics = {
                child: (geo.quat_to_matrix(q), t) for child, (_parent, t, q) in static_transforms(tf_msgs).items()
            }
            scans = _norm(channels[topics[0]]) == VELODYNE_SCAN
            seen: dict[str, int] = {}
            parts: dict[str, list] = {}
            for _s, channel, m in reader.iter_messages(topics, log_time_order=True):
                k = seen.get(channel.topic, 0)
                seen[channel.topic] = k + 1
                if k % every_n:
                    continue
                msg = store.deserialize_cdr(m.data, VELODYNE_SCAN if scans else POINTCLOUD2)
                t_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
                if not t0_ns <= t_ns <= t1_ns:
                    continue
                frame = msg.header.frame_id.lstrip("/")
                if frame not in extrinsics and calibration_dir is not None:
                    found = file_extrinsics(Path(calibration_dir), frame)
                    if found is not None:
                        extrinsics[frame] = found
                if frame not in extrinsics:
                    raise InputError(
                        f"{path}: no /tf_static transform to the LiDAR frame {frame!r} of {channel.topic} (nor an "
                        f"extrinsics_{frame}.yaml beside the input); convert the bags with their extrinsics files"
                    )
                r_bs, t_bs = extrinsics[frame]
                xyz, inten = scan_points(msg) if scans else cloud_fields(msg)
                body = xyz @ r_bs.T + t_bs  # p_body = R p_lidar + t
                parts.setdefault(frame, []).append((t_ns, body.astype(np.float32), inten))
    except InputError:
        raise
    except Exception as err:  # mcap / rosbags errors on a damaged file
        raise InputError(f"{path}: cannot read its point clouds ({type(err).__name__}: {err})") from err
    return {name: _series(name, rows) for name, rows in sorted(parts.items())}


def _series(name: str, rows: list) -> PointCloudSeries:
    return PointCloudSeries(
        name=name,
        t_ns=np.array([r[0] for r in rows], np.int64),
        counts=np.array([len(r[1]) for r in rows], np.int64),
        xyz_m=np.concatenate([r[1] for r in rows]).reshape(-1, 3),
        intensity=np.concatenate([r[2] for r in rows]),
    )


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
