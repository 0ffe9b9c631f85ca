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
from toolkit.ros import layout as rl
from toolkit.ros.columns import Payloads, decode, encode
from toolkit.ros.records import records_for, set_stamps
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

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
        pay = encode_clouds(t, cols["header.frame_id"], clouds, self.encoding, cols["header.seq"])
        return pay.buf, pay.length


def _cloud_sizes(frame: str, n_points: int) -> dict:
    sizes: dict = {"header.frame_id": frame, "fields": len(POINT_FIELDS), "data": n_points * POINT_DTYPE.itemsize}
    for i, f in enumerate(POINT_FIELDS):
        sizes[f"fields.{i}.name"] = f[0]
    return sizes


def encode_clouds(t_ns: np.ndarray, frames: np.ndarray, clouds: list[np.ndarray], encoding: str, seq=None) -> Payloads:
    """PointCloud2 messages (unorganized, height 1, XYZIRT) of point arrays: records of the codec's layouts,
    built in one buffer (one layout per point count, from the typestore)."""
    n = len(clouds)
    layouts = [
        rl.plan(CLOUD_MSGTYPE, encoding, _cloud_sizes(_text(frames[i]), len(clouds[i])), ros_store(encoding))
        for i in range(n)
    ]
    length = np.array([lay.size for lay in layouts], dtype=np.int64)
    off = np.zeros(n, dtype=np.int64)
    np.cumsum(length[:-1], out=off[1:])
    buf = np.empty(int(length.sum()), dtype=np.uint8)
    for i, cloud in enumerate(clouds):
        sizes = _cloud_sizes(_text(frames[i]), len(cloud))
        rec, _ = records_for(CLOUD_MSGTYPE, encoding, 1, sizes, ros_store(encoding), buf[off[i] : off[i] + length[i]])
        set_stamps(rec, t_ns[i : i + 1])
        if encoding == "ros1":
            rec["header.seq"] = 0 if seq is None else seq[i]
        rec["height"] = 1
        rec["width"] = len(cloud)
        for k, (_name, f_off, dtype, count) in enumerate(POINT_FIELDS):
            rec[f"fields.{k}.offset"] = f_off
            rec[f"fields.{k}.datatype"] = dtype
            rec[f"fields.{k}.count"] = count
        rec["is_bigendian"] = 0
        rec["point_step"] = POINT_DTYPE.itemsize
        rec["row_step"] = POINT_DTYPE.itemsize * len(cloud)
        if len(cloud):
            rec["data"][0] = cloud.view(np.uint8).reshape(-1)
        rec["is_dense"] = 1
    return Payloads(buf, off, length)


def _text(frame: object) -> str:
    return frame.decode() if isinstance(frame, bytes) else str(frame)


def ros_store(encoding: str):
    """The codec's shared store of an encoding."""
    return ros1_typestore() if encoding == "ros1" else ros2_typestore()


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
