"""`convert`'s LiDAR policy: VelodyneScan -> sensor_msgs/PointCloud2 per revolution, extrinsics -> /tf_static.

A scan topic `/lidar_<color>_scan` becomes `/lidar_<color>_pointcloud` (velodyne_pointcloud's Transform
nodelet, model 32E, min_range 3.0, max_range 130.0, as Ford's launch file: toolkit.lidar.decode), in the
sensor's own frame (the scan's header.frame_id, under the vehicle's tf prefix: `v2/lidar_red`) and with the
scan's header stamp (shifted to GPS time with every other stamp). Scans copied as they are (--lidar packets)
have their packets' stamps shifted with the header's (PACKET_STAMPS), so a driver sees one clock. The
extrinsics files (`extrinsics_lidar_<color>.yaml`, parent `body` FRD) become one
tf2_msgs/TFMessage on `/tf_static` at the bag's start, turned into the FLU body like every other frame
(p_flu = D p_frd, R' = D R, D = diag(1, -1, -1)) when frames are converted. Messages go through the one codec.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import FRD_TO_FLU, matrix_to_quat, quat_to_matrix
from toolkit.io.frames import prefixed_frame
from toolkit.io.mcap_writer import copy_segments
from toolkit.lidar.decode import POINT_DTYPE, POINT_FIELDS, Decoder, read_calibration
from toolkit.lidar.extrinsics import Extrinsics, read_extrinsics
from toolkit.ros import layout as rl
from toolkit.ros.columns import Payloads, encode
from toolkit.ros.records import records_for
from toolkit.ros.transcode import prefixes_match_at, u32_at
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

SCAN_MSGTYPE = "velodyne_msgs/msg/VelodyneScan"
CLOUD_MSGTYPE = "sensor_msgs/msg/PointCloud2"
TF_MSGTYPE = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC = "/tf_static"
CALIBRATION_FILE = "calibration_hdl32e.yaml"
LIDAR_MODES = ("points", "packets", "both")
PACKET_STAMPS = "packets[].stamp"  # each packet's own time (host clock as recorded), shifted like the header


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
    frame_prefix: str = ""  # the vehicle's tf prefix of the clouds' frame ids ("": the scans' own)
    points: int = 0
    scans: int = 0
    packets: int = 0

    msgtype = CLOUD_MSGTYPE

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, sizes) of the clouds of the scans buf[off:off+length]: every scan's points decoded straight
        into its PointCloud2 message (no per-scan arrays), the messages' constant bytes from the codec."""
        sc = scan_index(buf, off, length)
        t = sc.stamp_ns
        if self.offset_ns is not None:
            t = t - self.offset_ns
            if t.size and t.min() < 0:
                raise InputError(f"{self.topic}: a header stamp falls before time zero on the GPS timeline")
        names = [f"{self.topic} scan {int(q)}" for q in sc.seq]
        counts = self.decoder.count(buf, sc.pk_data, sc.scan_start, names)
        frames = sc.frame
        if self.frame_prefix:
            renamed = {f: prefixed_frame(_text(f), self.frame_prefix) for f in dict.fromkeys(frames)}
            frames = np.array([renamed[f] for f in frames], dtype=object)
        pay, data_off = cloud_messages(t, frames, counts, self.encoding, sc.seq)
        self.decoder.fill(buf, sc.pk_data, sc.scan_start, sc.pk_stamp_ns, pay.buf, data_off, counts)
        self.scans += len(counts)
        self.packets += len(sc.pk_data)
        self.points += int(counts.sum())
        return pay.buf, pay.length


@dataclass(frozen=True)
class ScanIndex:
    """Where the parts of n VelodyneScan ROS 1 messages lie in their buffer (layouts from the codec)."""

    seq: np.ndarray  # (n,) header.seq
    stamp_ns: np.ndarray  # (n,) header.stamp
    frame: np.ndarray  # (n,) header.frame_id (bytes)
    scan_start: np.ndarray  # (n + 1,) scan i's packets are pk_*[scan_start[i] : scan_start[i + 1]]
    pk_data: np.ndarray  # offset of each packet's 1206 data bytes
    pk_stamp_ns: np.ndarray  # each packet's stamp


def scan_index(buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> ScanIndex:
    """The ScanIndex of the VelodyneScan messages buf[off[i]:+length[i]]: messages of one length share a
    shape (string length, packet count), checked per message against the codec's layout of that shape."""
    store = ros1_typestore()
    n = len(off)
    seq = np.zeros(n, np.int64)
    stamp = np.zeros(n, np.int64)
    frame = np.zeros(n, dtype=object)
    n_pk = np.zeros(n, np.int64)
    pk0 = np.zeros(n, np.int64)
    stride = data_rel = 0
    todo = np.arange(n)
    while todo.size:
        i0 = int(todo[0])
        raw = buf[off[i0] : off[i0] + length[i0]].tobytes()
        try:
            lay = rl.plan(SCAN_MSGTYPE, "ros1", rl.shape_of(raw, SCAN_MSGTYPE, "ros1", store), store)
        except (ValueError, KeyError) as err:
            raise InputError(f"a VelodyneScan message does not match its definition ({err})") from None
        same = todo[length[todo] == lay.size]
        src = off[same]
        ok = prefixes_match_at(buf, src, lay)
        mine, src = same[ok], src[ok]
        todo = np.setdiff1d(todo, mine, assume_unique=True)
        seq[mine] = u32_at(buf, src + lay.offset("header.seq"))
        stamp[mine] = _time_at(buf, src + lay.offset("header.stamp.sec"))
        so, sn = lay.strings.get("header.frame_id", (0, 0))
        chars = buf[(src[:, None] + so + np.arange(sn)).reshape(-1)].reshape(len(src), sn)
        frame[mine] = [bytes(r) for r in chars] if sn else b""
        k = lay.prefixes["packets"][1]
        n_pk[mine] = k
        if k:
            base = lay.offset("packets.0.stamp.sec")
            pk0[mine] = src + base
            data_rel = lay.offset("packets.0.data") - base
            stride = lay.offset("packets.1.stamp.sec") - base if k > 1 else stride
    scan_start = np.zeros(n + 1, np.int64)
    np.cumsum(n_pk, out=scan_start[1:])
    k = np.arange(int(scan_start[-1]), dtype=np.int64) - np.repeat(scan_start[:-1], n_pk)
    pk_stamp = np.repeat(pk0, n_pk) + k * stride
    return ScanIndex(seq, stamp, frame, scan_start, pk_stamp + data_rel, _time_at(buf, pk_stamp))


def _time_at(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """ns of the ROS time (u32 sec, u32 nsec) at byte offsets `at`."""
    return u32_at(buf, at) * 1_000_000_000 + u32_at(buf, at + 4)


def _cloud_sizes(frame: str, n_points: int) -> dict:
    sizes: dict = {"header.frame_id": frame, "fields": len(POINT_FIELDS), "data": n_points * POINT_DTYPE.itemsize}
    for i, f in enumerate(POINT_FIELDS):
        sizes[f"fields.{i}.name"] = f[0]
    return sizes


@lru_cache(maxsize=64)
def _cloud_template(frame: str, encoding: str) -> tuple[np.ndarray, dict[str, int]]:
    """The bytes of a PointCloud2 of no points in `frame` (height 1, XYZIRT fields, point_step 22, dense),
    through the codec, and the offsets to patch: width, row_step, the data length prefix (the points follow
    it, then is_dense), header stamp, seq (ROS 1)."""
    rec, lay = records_for(CLOUD_MSGTYPE, encoding, 1, _cloud_sizes(frame, 0), ros_store(encoding))
    rec["height"] = 1
    for k, (_name, f_off, dtype, count) in enumerate(POINT_FIELDS):
        rec[f"fields.{k}.offset"] = f_off
        rec[f"fields.{k}.datatype"] = dtype
        rec[f"fields.{k}.count"] = count
    rec["is_bigendian"] = 0
    rec["point_step"] = POINT_DTYPE.itemsize
    rec["is_dense"] = 1
    at = {name: lay.offset(name) for name in ("width", "row_step", "header.stamp.sec", "header.stamp.nanosec")}
    at["data#n"] = lay.prefixes["data"][0]
    if encoding == "ros1":
        at["header.seq"] = lay.offset("header.seq")
    return rec.view(np.uint8).reshape(-1).copy(), at


def cloud_messages(t_ns, frames, counts, encoding: str, seq=None) -> tuple[Payloads, np.ndarray]:
    """PointCloud2 messages (unorganized, height 1, XYZIRT) of counts[i] points each, all but the points
    written, and where each message's point bytes go (for Decoder.fill)."""
    counts = np.asarray(counts, np.int64)
    n = len(counts)
    frames = np.asarray(frames, dtype=object)
    names = [_text(f) for f in frames]
    temp = {f: _cloud_template(f, encoding) for f in dict.fromkeys(names)}
    size_t = np.array([temp[f][0].size for f in names], np.int64)
    head = np.array([temp[f][1]["data#n"] + 4 for f in names], np.int64)
    data = counts * POINT_DTYPE.itemsize
    length = size_t + data
    off = np.zeros(n, dtype=np.int64)
    np.cumsum(length[:-1], out=off[1:])
    buf = np.empty(int(length.sum()), dtype=np.uint8)
    for f, (tb, at) in temp.items():
        sel = np.flatnonzero(np.array([x == f for x in names], bool))
        o, h = off[sel], at["data#n"] + 4
        copy_segments(buf, o, tb, np.zeros(len(o), np.int64), np.full(len(o), h, np.int64))
        copy_segments(buf, o + h + data[sel], tb, np.full(len(o), h, np.int64), np.full(len(o), tb.size - h, np.int64))
        _put_u32(buf, o + at["width"], counts[sel])
        _put_u32(buf, o + at["row_step"], data[sel])
        _put_u32(buf, o + at["data#n"], data[sel])
        t = np.asarray(t_ns, np.int64)[sel]
        _put_u32(buf, o + at["header.stamp.sec"], t // 1_000_000_000)
        _put_u32(buf, o + at["header.stamp.nanosec"], t % 1_000_000_000)
        if encoding == "ros1":
            _put_u32(buf, o + at["header.seq"], np.zeros(len(o), np.int64) if seq is None else np.asarray(seq)[sel])
    return Payloads(buf, off, length), off + head


def _put_u32(buf: np.ndarray, at: np.ndarray, values: np.ndarray) -> None:
    """Little-endian uint32 values written at byte offsets `at` (any alignment)."""
    v = np.asarray(values).astype("<u4").view(np.uint8).reshape(-1, 4)
    buf[(np.asarray(at, np.int64)[:, None] + np.arange(4)).reshape(-1)] = v.reshape(-1)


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
