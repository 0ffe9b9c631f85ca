"""`convert`'s LiDAR policy: VelodyneScan -> sensor_msgs/PointCloud2 per revolution, extrinsics -> /tf_static.

A scan topic `/lidar_<color>_scan` becomes `/lidar_<color>_pointcloud` (velodyne_pointcloud's Transform
nodelet, model 32E, min_range 3.0, max_range 130.0, as Ford's launch file: toolkit.lidar.decode), in the
sensor's own frame (the scan's header.frame_id) and with the scan's header stamp (shifted to GPS time with
every other stamp). The extrinsics files (`extrinsics_lidar_<color>.yaml`, parent `body` FRD) become one
tf2_msgs/TFMessage on `/tf_static` at the bag's start, turned into the FLU body like every other frame
(p_flu = D p_frd, R' = D R, D = diag(1, -1, -1)) when frames are converted. Messages go through the one codec.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import FRD_TO_FLU, matrix_to_quat, quat_to_matrix
from toolkit.lidar.decode import POINT_DTYPE, POINT_FIELDS, Decoder, read_calibration
from toolkit.lidar.extrinsics import Extrinsics, read_extrinsics
from toolkit.ros.columns import decode, encode
from toolkit.ros.typestores import ros1_typestore

SCAN_MSGTYPE = "velodyne_msgs/msg/VelodyneScan"
CLOUD_MSGTYPE = "sensor_msgs/msg/PointCloud2"
TF_MSGTYPE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"
CALIBRATION_FILE = "calibration_hdl32e.yaml"
LIDAR_MODES = ("points", "packets", "both")


def sensor_name(scan_topic: str) -> str:
    """`/lidar_red_scan` -> `lidar_red` (the frame and extrinsics name)."""
    name = scan_topic.strip("/").rsplit("/", 1)[-1]
    return name[: -len("_scan")] if name.endswith("_scan") else name


def cloud_topic(scan_topic: str) -> str:
    """`/v2/lidar_red_scan` -> `/v2/lidar_red_pointcloud`."""
    base = scan_topic[: -len("_scan")] if scan_topic.endswith("_scan") else scan_topic
    return base + "_pointcloud"


def extrinsics_path(directory: Path, sensor: str) -> Path:
    """Where a sensor's extrinsics file lies (Ford's naming: extrinsics_lidar_red.yaml)."""
    return directory / f"extrinsics_{sensor}.yaml"


@dataclass
class ScanToCloud:
    """Turns a connection's VelodyneScan ROS 1 payloads into PointCloud2 payloads (CDR or ROS 1)."""

    decoder: Decoder
    topic: str
    encoding: str  # "cdr" or "ros1"
    offset_ns: int | None = None  # subtracted from header stamps (CDR output on the GPS timeline)
    points: int = 0
    scans: int = 0
    packets: int = 0

    msgtype = CLOUD_MSGTYPE

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, sizes) of the clouds of the scans buf[off:off+length]."""
        cols = decode(buf, off, length, SCAN_MSGTYPE, "ros1", ros1_typestore())
        n_pk = cols["packets#n"].astype(np.int64)
        data = cols["packets[].data"].reshape(-1, 1206)
        pk_t = cols["packets[].stamp.sec"].astype(np.int64) * 1_000_000_000 + cols["packets[].stamp.nanosec"]
        starts = np.concatenate([[0], np.cumsum(n_pk)])
        clouds = []
        for i in range(len(n_pk)):
            what = f"{self.topic} scan {int(cols['header.seq'][i])}"
            clouds.append(self.decoder.decode(data[starts[i] : starts[i + 1]], pk_t[starts[i] : starts[i + 1]], what))
        t = cols["header.stamp.sec"].astype(np.int64) * 1_000_000_000 + cols["header.stamp.nanosec"]
        if self.offset_ns is not None:
            t = t - self.offset_ns
            if t.size and t.min() < 0:
                raise InputError(f"{self.topic}: a header stamp falls before time zero on the GPS timeline")
        self.scans += len(n_pk)
        self.packets += int(n_pk.sum())
        self.points += sum(len(c) for c in clouds)
        pay = encode_clouds(t, cols["header.frame_id"], clouds, self.encoding)
        sizes = np.asarray(pay.length, dtype=np.int64)
        pool = np.asarray(pay.buf, dtype=np.uint8)
        if len(sizes) and not (np.asarray(pay.off)[0] == 0 and (np.diff(pay.off) == sizes[:-1]).all()):
            pool = np.concatenate([pay.message(i) for i in range(len(sizes))])
        return pool, sizes


def encode_clouds(t_ns: np.ndarray, frames: np.ndarray, clouds: list[np.ndarray], encoding: str):
    """PointCloud2 messages (unorganized, height 1, XYZIRT) of point arrays through the codec."""
    n = len(clouds)
    width = np.array([len(c) for c in clouds], dtype=np.int64)
    f = len(POINT_FIELDS)
    cols = {
        "header.stamp.sec": (t_ns // 1_000_000_000).astype(np.int32),
        "header.stamp.nanosec": (t_ns % 1_000_000_000).astype(np.uint32),
        "header.frame_id": np.asarray(frames),
        "height": np.ones(n, np.uint32),
        "width": width.astype(np.uint32),
        "fields#n": np.full(n, f, np.int64),
        "fields[].name": np.tile(np.array([x[0] for x in POINT_FIELDS], dtype="S"), n),
        "fields[].offset": np.tile(np.array([x[1] for x in POINT_FIELDS], np.uint32), n),
        "fields[].datatype": np.tile(np.array([x[2] for x in POINT_FIELDS], np.uint8), n),
        "fields[].count": np.tile(np.array([x[3] for x in POINT_FIELDS], np.uint32), n),
        "is_bigendian": np.zeros(n, np.uint8),
        "point_step": np.full(n, POINT_DTYPE.itemsize, np.uint32),
        "row_step": (width * POINT_DTYPE.itemsize).astype(np.uint32),
        "data#n": width * POINT_DTYPE.itemsize,
        "data": np.concatenate([c.view(np.uint8).reshape(-1) for c in clouds]) if n else np.zeros(0, np.uint8),
        "is_dense": np.ones(n, np.uint8),
    }
    if encoding == "ros1":
        cols["header.seq"] = np.arange(n, dtype=np.uint32)
    return encode(cols, CLOUD_MSGTYPE, encoding, n=n)


def load_calibration(directory: Path) -> Decoder:
    """The decoder for the calibration file in `directory` (InputError naming the file when absent/malformed)."""
    return Decoder(read_calibration(directory / CALIBRATION_FILE))


def static_transforms(directory: Path, sensors: list[str], to_flu: bool) -> list[Extrinsics]:
    """Each sensor's extrinsics (body <- lidar), FRD body turned into FLU when `to_flu`."""
    out = []
    for s in sensors:
        e = read_extrinsics(extrinsics_path(directory, s), sensor=s)
        if e.child_frame != s:
            raise InputError(
                f"{extrinsics_path(directory, s)}: child_frame_id is {e.child_frame!r}, but the scans of sensor {s} "
                f"are in frame {s!r}"
            )
        if to_flu:
            r = FRD_TO_FLU @ quat_to_matrix(np.asarray(e.rotation_xyzw, dtype=np.float64))
            e = Extrinsics(e.parent_frame, e.child_frame, FRD_TO_FLU @ np.asarray(e.translation_m), matrix_to_quat(r))
        out.append(e)
    return out


def tf_static_payload(extrinsics: list[Extrinsics], t_ns: int, encoding: str) -> bytes:
    """One tf2_msgs/TFMessage with every extrinsic transform, stamped t_ns, through the codec."""
    k = len(extrinsics)
    tr = np.array([e.translation_m for e in extrinsics], dtype=np.float64).reshape(k, 3)
    q = np.array([e.rotation_xyzw for e in extrinsics], dtype=np.float64).reshape(k, 4)
    cols = {
        "transforms#n": np.array([k], np.int64),
        "transforms[].header.stamp.sec": np.full(k, t_ns // 1_000_000_000, np.int32),
        "transforms[].header.stamp.nanosec": np.full(k, t_ns % 1_000_000_000, np.uint32),
        "transforms[].header.frame_id": np.array([e.parent_frame for e in extrinsics], dtype="S"),
        "transforms[].child_frame_id": np.array([e.child_frame for e in extrinsics], dtype="S"),
    }
    if encoding == "ros1":
        cols["transforms[].header.seq"] = np.zeros(k, np.uint32)
    for j, c in enumerate("xyz"):
        cols[f"transforms[].transform.translation.{c}"] = tr[:, j]
    for j, c in enumerate("xyzw"):
        cols[f"transforms[].transform.rotation.{c}"] = q[:, j]
    return encode(cols, TF_MSGTYPE, encoding, n=1).message(0)
