"""The one streaming reader of a vehicle's LiDAR revolutions in its body frame: PointCloud2 topics of a converted
MCAP (or the raw velodyne_msgs/VelodyneScan packets, decoded with toolkit.lidar.hdl32e), moved into the body frame
with the /tf_static extrinsics (else the `extrinsics_<frame>.yaml` files beside the input), one revolution at a
time, so memory stays flat in the recording's length. The recording (fuse/clouds.py) and the detector
(perceive/lidar.py) both read through it.

For detection each sensor's revolutions are first re-cut so their seam lies behind the vehicle
(`recut_revolutions`), then merged, one body-frame cloud per revolution of the rig (`merge_revolutions`): the
sensors spin at the same rate with fixed phase offsets (the synthetic rig: ~55 ms between front and rear), so a
group starts at a revolution and takes the next revolution of every other sensor stamped within one period of
it (a sensor never twice). The points are NOT de-skewed: each stays in the body frame
of its own firing time, as velodyne_pointcloud publishes them. For the lead vehicle, which moves with the
follower, that is the consistent choice: a point of it in the body frame at its firing time is the relative
geometry at that time, which changes slowly; de-skewing by the ego motion alone would shift it by the lead's own
motion (~1.5 m in 100 ms at 15 m/s). Every point keeps its time (`t_rel_s`, relative to the group's stamp), so
a detection can be stamped when its points were seen. Stamps: velodyne_driver stamps a scan with its last
packet's time, and velodyne_pointcloud's `time` field counts from the first packet (see SensorRevolution).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numba
import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.ros.typestores import norm_type

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
FRD_TO_FLU = geo.FRD_TO_FLU  # p_flu = D p_frd (Ford's body frame to REP-103)
REVOLUTION_NS = 100_000_000  # HDL-32E at 600 rpm
PACKET_BYTES = 1206  # toolkit.lidar.hdl32e.PACKET_BYTES (VelodynePacket.data: uint8[1206])
# sensor_msgs/PointField datatypes -> numpy (little-endian, as every Ford log and the driver write them)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


@dataclass(frozen=True)
class SensorRevolution:
    """One revolution of one LiDAR in the vehicle's body frame (FLU)."""

    frame: str  # the sensor's frame without the vehicle's tf prefix, e.g. "lidar_red" (of `v2/lidar_red`)
    topic: str
    t_ns: int  # header stamp: velodyne_driver stamps a scan with its LAST packet's time
    xyz_m: np.ndarray  # (N, 3) float32, body frame
    intensity: np.ndarray  # (N,) float32
    # (N,) float32 firing time of each point relative to t_ns (mostly negative: before the stamp). From a
    # VelodyneScan: its packets' stamps and the 32E firing offsets. From a PointCloud2: velodyne_pointcloud's
    # `time` counts from the scan's first packet, so time - max(time) (the last packet's points at ~0; off by
    # less than one packet, 0.55 ms); 0 where the cloud has no time field
    t_rel_s: np.ndarray


@dataclass(frozen=True)
class Revolution:
    """One revolution of the rig: the chosen sensors' revolutions merged in the body frame."""

    t_ns: int  # the earliest member's stamp
    xyz_m: np.ndarray  # (N, 3) float32
    t_rel_s: np.ndarray  # (N,) float32 firing time relative to t_ns
    frames: tuple[str, ...]  # the sensors merged, in the order of their points
    counts: tuple[int, ...]  # points per sensor

    def __len__(self) -> int:
        return len(self.xyz_m)


def lidar_topics(channels: dict[str, str], vehicle: int) -> list[str]:
    """The vehicle's PointCloud2 topics (`/v<N>/...`), sorted; its VelodyneScan topics when it has none."""
    prefix = f"/v{vehicle}/"
    mine = {t: norm_type(ty) for t, ty in channels.items() if t.startswith(prefix)}
    clouds = sorted(t for t, ty in mine.items() if ty == POINTCLOUD2)
    return clouds or sorted(t for t, ty in mine.items() if ty == VELODYNE_SCAN)


def select_sensors(topics: list[str], sensors: Iterable[str] | None) -> list[str]:
    """The topics of the chosen sensors (colours such as "red", or frames "lidar_red"; None or empty: all)."""
    wanted = [s.strip().removeprefix("lidar_") for s in sensors or () if s.strip()]
    if not wanted or wanted == ["all"]:
        return topics
    out = [t for t in topics if any(f"lidar_{c}_" in t.rsplit("/", 1)[-1] for c in wanted)]
    missing = [c for c in wanted if not any(f"lidar_{c}_" in t for t in out)]
    if missing:
        have = ", ".join(topics) or "none"
        raise InputError(f"no LiDAR topic of the sensor(s) {', '.join(missing)} (LiDAR topics here: {have})")
    return out


def cloud_points(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) float64 x, y, z, (N,) float32 intensity (0 without one) and (N,) float32 time after the header stamp
    (0 without a `time` field) of a deserialized PointCloud2; rows of NaN coordinates (a non-dense cloud's holes)
    dropped."""
    rec = cloud_record(msg)
    if rec is None:
        return np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros(0, np.float32)
    n_points = len(rec)
    names = rec.dtype.names
    xyz = np.empty((n_points, 3))
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = rec["x"], rec["y"], rec["z"]
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else np.zeros(n_points, np.float32)
    t_rel = rec["time"].astype(np.float32) if "time" in names else np.zeros(n_points, np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    return xyz[keep], inten[keep], t_rel[keep]


def cloud_record(msg) -> np.ndarray | None:
    """The points of a deserialized PointCloud2 as a structured view of its data (fields x, y, z and, when
    present, intensity and time; no copy), None without points; InputError for a cloud that cannot be read."""
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} has no x, y, z fields")
    if msg.is_bigendian:
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} is big-endian; convert it little-endian")
    names = [n for n in ("x", "y", "z", "intensity", "time") if n in fields]
    formats = []
    for n in names:
        if fields[n].datatype not in POINTFIELD_DTYPES:
            raise InputError(f"PointCloud2 field {n} has an unknown datatype {fields[n].datatype}")
        formats.append(POINTFIELD_DTYPES[fields[n].datatype])
    n_points = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if n_points == 0 or step == 0:
        return None
    if len(data) < n_points * step:
        raise InputError(f"a PointCloud2 in frame {msg.header.frame_id!r} has fewer data bytes than its points")
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": [fields[n].offset for n in names], "itemsize": step}
    )
    return data[: n_points * step].view(dtype)


def cloud_body_points(msg, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`cloud_points(msg)` in float32 with the points moved to the body frame (float32 `R p + t`, as numpy's
    float32 matmul) and the times counted from the last point's (`time` counts from the scan's first packet, the
    stamp is its last's), in one compiled pass over the cloud's fields in place."""
    from toolkit.lidar.decode import cloud_to_body

    rec = cloud_record(msg)
    if rec is None:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32)
    names = rec.dtype.names
    none = np.zeros(0, np.float32)
    inten, t = rec["intensity"] if "intensity" in names else none, rec["time"] if "time" in names else none
    body, inten, t_rel = cloud_to_body(rec["x"], rec["y"], rec["z"], inten, t, rot, trans)
    if len(t_rel):
        t_rel = t_rel - t_rel.max()
    return body, inten, t_rel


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


def file_extrinsics(folder: Path, frame: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) body FLU <- sensor from Ford's `extrinsics_<frame>.yaml` (FRD body) in `folder`; None if absent."""
    from toolkit.lidar.extrinsics import read_extrinsics

    path = folder / f"extrinsics_{frame}.yaml"
    if not path.is_file():
        return None
    e = read_extrinsics(path, frame)
    return FRD_TO_FLU @ geo.quat_to_matrix(e.rotation_xyzw), FRD_TO_FLU @ np.asarray(e.translation_m, np.float64)


def mcap_channels(path: Path | str) -> dict[str, str]:
    """topic -> message type of an MCAP's channels (InputError on a file that is not a readable MCAP)."""
    return _channels(_summary(path))


def _summary(path: Path | str):
    """The MCAP's summary (None without one; InputError on a file that is not a readable MCAP)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            return make_reader(fh).get_summary()
    except Exception as err:  # mcap errors on a damaged file
        raise InputError(f"{path}: cannot read its index ({type(err).__name__}: {err})") from err


def _channels(summary) -> dict[str, str]:
    if summary is None:
        return {}
    return {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}


def iter_sensor_revolutions(
    path: Path | str,
    vehicle: int,
    t0_ns: int,
    t1_ns: int,
    sensors: Iterable[str] | None = None,
    every_n: int = 1,
    calibration_dir: Path | str | None = None,
) -> Iterator[SensorRevolution]:
    """Every `every_n`-th revolution (counted per topic from the topic's start) stamped in [t0_ns, t1_ns] of the
    vehicle's chosen LiDAR topics (PointCloud2, else VelodyneScan), in log-time order, in the body frame (the
    parent of the sensor's frame in /tf_static, else the extrinsics files in `calibration_dir`). Nothing without
    LiDAR topics (see `lidar_topics` to tell). Read straight from the MCAP's chunks (io.topics.iter_message_batches,
    one reused buffer): a VelodyneScan's packets decoded from the bytes (lidar.decode.BodyDecoder: hdl32e's points),
    a PointCloud2's fields viewed in place; moved by `R p + t` in float32."""
    from toolkit.io.topics import iter_message_batches
    from toolkit.lidar.decode import BodyDecoder
    from toolkit.ros.typestores import ros2_typestore  # velodyne_msgs registered

    store = ros2_typestore()
    path = Path(path)
    try:
        summary = _summary(path)  # parsed once for the three reads
        channels = _channels(summary)
        topics = select_sensors(lidar_topics(channels, vehicle), sensors)
        if not topics:
            return
        tf_topics = [t for t in (f"/v{vehicle}/tf_static", "/tf_static") if t in channels]
        tf_msgs = [
            store.deserialize_cdr(_payload(b, i), TFMESSAGE) for b in iter_message_batches(path, tf_topics, summary)
            for i in range(len(b))
        ]  # fmt: skip
        extrinsics = {
            child: (geo.quat_to_matrix(q), t) for child, (_parent, t, q) in static_transforms(tf_msgs).items()
        }
        scans = norm_type(channels[topics[0]]) == VELODYNE_SCAN
        decoder = BodyDecoder() if scans else None
        body32: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        seen: dict[str, int] = {}
        for batch in iter_message_batches(path, topics, summary):
            buf = batch.buf
            for i in range(len(batch)):
                topic = batch.topics[batch.topic[i]]
                k = seen.get(topic, 0)
                seen[topic] = k + 1
                if k % every_n:
                    continue
                off, n = int(batch.off[i]), int(batch.length[i])
                if n < 12 or buf[off] != 0 or buf[off + 1] != 1:
                    raise InputError(f"{path}: a {topic} message is not little-endian CDR (or is cut short)")
                t_ns = _stamp(buf, off)
                if not t0_ns <= t_ns <= t1_ns:
                    continue
                msg = None if scans else store.deserialize_cdr(_payload(batch, i), POINTCLOUD2)
                frame = (_scan_frame(buf, off, n) if scans else msg.header.frame_id).lstrip("/")
                sensor = frame.rsplit("/", 1)[-1]  # `v2/lidar_red` (convert's tf prefix) -> lidar_red
                if frame not in body32:
                    found = extrinsics.get(frame)
                    if found is None and calibration_dir is not None:
                        found = file_extrinsics(Path(calibration_dir), sensor)
                    if found is None:
                        raise InputError(
                            f"{path}: no /tf_static transform to the LiDAR frame {frame!r} of {topic} (nor an "
                            f"extrinsics_{sensor}.yaml beside the input); convert the bags with their extrinsics files"
                        )
                    # p_body = R p_lidar + t in float32 (the points' 2 mm resolution is far above its epsilon)
                    body32[frame] = (found[0].astype(np.float32), found[1].astype(np.float32))
                rot, trans = body32[frame]
                if scans:
                    data_off, stamp_off = _packet_offsets(buf, off, n, topic)
                    body, inten, t_rel = decoder.decode(buf, data_off, stamp_off, rot, trans, topic)
                else:
                    body, inten, t_rel = cloud_body_points(msg, rot, trans)
                yield SensorRevolution(sensor, topic, t_ns, body, inten, t_rel)
    except GeneratorExit:  # closed early (first: at interpreter exit the module's names may be gone)
        raise
    except InputError:
        raise
    except Exception as err:  # mcap / rosbags errors on a damaged file
        raise InputError(f"{path}: cannot read its point clouds ({type(err).__name__}: {err})") from err


def _payload(batch, i: int) -> memoryview:
    """Message i of a batch, as a view of its bytes (valid until the batch's buffer is reused)."""
    off = int(batch.off[i])
    return memoryview(batch.buf)[off : off + int(batch.length[i])]


def _stamp(buf: np.ndarray, off: int) -> int:
    """header.stamp (ns) of the CDR message at buf[off:] (the header's place is the same in every layout)."""
    o = off + _header_offsets()[0]
    sec, nsec = buf[o : o + 8].view("<i4")[0], buf[o + 4 : o + 8].view("<u4")[0]
    return int(sec) * 1_000_000_000 + int(nsec)


def _scan_frame(buf: np.ndarray, off: int, n: int) -> str:
    """header.frame_id of the CDR message at buf[off:]."""
    o = off + _header_offsets()[1]
    size = int(buf[o : o + 4].view("<u4")[0])  # CDR string length, with its NUL
    if o + 4 + size > off + n:
        raise ValueError("a string runs past its message")
    return bytes(buf[o + 4 : o + 3 + size]).decode()


@lru_cache(maxsize=1)
def _header_offsets() -> tuple[int, int]:
    """Byte offsets (CDR header included) of header.stamp.sec and of header.frame_id's length prefix, the same
    for every message type with a std_msgs/Header first (toolkit.ros.layout's plan of VelodyneScan)."""
    from toolkit.ros.layout import plan

    lay = plan(VELODYNE_SCAN, "cdr", (0, 0))
    return lay.offset("header.stamp.sec"), lay.offset("header.frame_id#n")


@lru_cache(maxsize=64)
def _scan_layout(frame_len: int) -> tuple[int, int, int, int]:
    """(offset of the packet count, of packet 0's stamp, of packet 0's data, bytes from one packet to the next) in
    a CDR VelodyneScan whose frame_id has `frame_len` bytes (toolkit.ros.layout's plan)."""
    from toolkit.ros.layout import plan

    lay = plan(VELODYNE_SCAN, "cdr", (frame_len, 2))
    stamp0 = lay.offset("packets.0.stamp.sec")
    return lay.offset("packets#n"), stamp0, lay.offset("packets.0.data"), lay.offset("packets.1.stamp.sec") - stamp0


def _packet_offsets(buf: np.ndarray, off: int, n: int, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Offsets in buf of every packet's data and stamp of the CDR VelodyneScan at buf[off : off + n]."""
    o = off + _header_offsets()[1]
    frame_len = int(buf[o : o + 4].view("<u4")[0]) - 1
    count_off, stamp0, data0, stride = _scan_layout(max(frame_len, 0))
    n_pk = int(buf[off + count_off : off + count_off + 4].view("<u4")[0])
    if n_pk and data0 + (n_pk - 1) * stride + PACKET_BYTES > n:
        raise InputError(f"{topic}: a VelodyneScan with {n_pk} packets has only {n} bytes (truncated or corrupt file)")
    k = np.arange(n_pk, dtype=np.int64) * stride + off
    return k + data0, k + stamp0


def recut_revolutions(
    revolutions: Iterable[SensorRevolution], seam_rad: float = np.pi, joined: bool = True
) -> Iterator[SensorRevolution | RecutParts]:
    """Each sensor's revolutions re-cut where it looks towards body azimuth `seam_rad` (default: straight back), so
    what lies ahead is scanned in one sweep (a message's revolution starts wherever the spin was, often ahead: a lead
    straight ahead would show half its rear face 100 ms after the other half, sheared by the relative motion). A
    re-cut revolution is the previous message's points after its seam time and this message's before its own,
    stamped at the previous seam; the first head and last tail (partial revolutions) are dropped, one message held
    per sensor. `joined=False`: each as its RecutParts, which the merges join with the rig's others in one copy."""
    held: dict[str, tuple[SensorRevolution, float, bool]] = {}
    for rev in revolutions:
        cut = _seam_time_s(rev, seam_rad)
        in_order = _sorted(rev.t_rel_s)
        prev = held.get(rev.frame)
        held[rev.frame] = (rev, cut, in_order)
        if prev is None:
            continue
        p, p_cut, p_in_order = prev
        t0 = p.t_ns + round(p_cut * 1e9)
        tail = _side(p.t_rel_s, p_cut, p_in_order, after=True)
        head = _side(rev.t_rel_s, cut, in_order, after=False)
        shift_prev = np.float32((p.t_ns - t0) * 1e-9)
        shift_now = np.float32((rev.t_ns - t0) * 1e-9)
        parts = RecutParts(rev.frame, rev.topic, t0, ((p, tail, shift_prev), (rev, head, shift_now)))
        yield parts.join() if joined else parts


@dataclass(frozen=True)
class RecutParts:
    """A re-cut revolution before its points are copied together: the previous message's tail and this one's head,
    each with the shift of its firing times to the new stamp."""

    frame: str
    topic: str
    t_ns: int
    parts: tuple[tuple[SensorRevolution, slice | np.ndarray, np.float32], ...]  # (message, its points, shift)

    def __len__(self) -> int:
        return sum(len(r.t_rel_s[sel]) for r, sel, _s in self.parts)

    def join(self) -> SensorRevolution:
        """The re-cut revolution as one SensorRevolution."""
        ps = self.parts
        return SensorRevolution(
            frame=self.frame,
            topic=self.topic,
            t_ns=self.t_ns,
            xyz_m=np.concatenate([r.xyz_m[sel] for r, sel, _s in ps]).reshape(-1, 3),
            intensity=np.concatenate([r.intensity[sel] for r, sel, _s in ps]),
            t_rel_s=np.concatenate([r.t_rel_s[sel] + shift for r, sel, shift in ps]).astype(np.float32),
        )


def _side(t_s: np.ndarray, cut_s: float, in_order: bool, after: bool) -> slice | np.ndarray:
    """The points fired at or `after` `cut_s`, else before it (compared in float32, as numpy compares the float32
    times with a float): a slice when the times are `in_order` (firing order: a scan's always are), else a mask."""
    if in_order:
        k = int(np.searchsorted(t_s, np.float32(cut_s), side="left"))
        return slice(k, None) if after else slice(0, k)
    return t_s >= cut_s if after else t_s < cut_s


def _sorted(t_s: np.ndarray) -> bool:
    """Whether the times never decrease."""
    return bool(np.all(t_s[1:] >= t_s[:-1]))


def _seam_time_s(rev: SensorRevolution, seam_rad: float) -> float:
    """When in its revolution the sensor looked towards body azimuth `seam_rad` (the median firing time of the
    returns within 5 deg of it; the median of all without any; half a revolution before the stamp without points)."""
    if len(rev.xyz_m) == 0:
        return -REVOLUTION_NS * 0.5e-9
    c, s = np.float32(np.cos(seam_rad)), np.float32(np.sin(seam_rad))
    return float(_seam_median(rev.xyz_m, rev.t_rel_s, c, s, np.float32(np.tan(np.radians(5.0)))))


@numba.njit(cache=True, nogil=True)
def _seam_median(xyz, t_s, c, s, tan_half):  # pragma: no cover - compiled
    """np.median (float32) of the times of the points within the wedge |y c - x s| < tan_half * (x c + y s),
    x c + y s > 0 (float32 arithmetic, as numpy's on the float32 columns); of all the times when none is in it."""
    n = t_s.shape[0]
    sel = np.empty(n, np.float32)
    m = 0
    for i in range(n):
        x = xyz[i, 0]
        y = xyz[i, 1]
        u = x * c + y * s
        if u > 0 and abs(y * c - x * s) < tan_half * u:
            sel[m] = t_s[i]
            m += 1
    if m == 0:
        sel[:] = t_s
        m = n
    v = np.sort(sel[:m])
    h = m // 2
    if m % 2:
        return v[h]
    return (v[h - 1] + v[h]) / np.float32(2.0)


def merge_revolutions(
    revolutions: Iterable[SensorRevolution | RecutParts], period_ns: int = REVOLUTION_NS
) -> Iterator[Revolution]:
    """The sensors' revolutions grouped into revolutions of the rig (see the module docstring): a group opens at a
    revolution and takes every other sensor's next one stamped less than `period_ns` after it."""
    group: list[SensorRevolution | RecutParts] = []
    for rev in revolutions:
        if group and (rev.t_ns - group[0].t_ns >= period_ns or any(g.frame == rev.frame for g in group)):
            yield _merged(group)
            group = []
        group.append(rev)
    if group:
        yield _merged(group)


def single_revolutions(revolutions: Iterable[SensorRevolution | RecutParts], window: int = 8) -> Iterator[Revolution]:
    """Each sensor's revolution on its own, in stamp order (a reorder buffer of `window` revolutions: the sensors'
    re-cut stamps interleave): with four sensors a perceived pose every ~25 ms instead of every 100 ms."""
    heap: list[tuple[int, int, SensorRevolution | RecutParts]] = []
    for k, rev in enumerate(revolutions):
        heapq.heappush(heap, (rev.t_ns, k, rev))
        if len(heap) > window:
            yield _merged([heapq.heappop(heap)[2]])
    while heap:
        yield _merged([heapq.heappop(heap)[2]])


def _merged(group: list[SensorRevolution | RecutParts]) -> Revolution:
    """The group's points in one body-frame cloud, times relative to the earliest stamp: copied once from the
    messages (a RecutParts' two parts directly), times shifted as the joined revolutions' would be (float32)."""
    t0 = min(g.t_ns for g in group)
    pieces = []  # (points of one message, selection, the re-cut's shift or None, the group's shift)
    for g in group:
        shift = np.float32((g.t_ns - t0) * 1e-9)
        if isinstance(g, RecutParts):
            pieces += [(r, sel, s, shift) for r, sel, s in g.parts]
        else:
            pieces.append((g, slice(None), None, shift))
    sizes = [len(r.t_rel_s[sel]) for r, sel, _s, _g in pieces]
    xyz = np.empty((sum(sizes), 3), np.float32)
    t_rel = np.empty(sum(sizes), np.float32)
    o = 0
    for (r, sel, s, shift), n in zip(pieces, sizes, strict=True):
        xyz[o : o + n] = r.xyz_m[sel]
        out = t_rel[o : o + n]
        np.add(r.t_rel_s[sel], shift if s is None else s, out=out)
        if s is not None:
            out += shift  # two float32 roundings, as the joined revolution's times shifted again
        o += n
    counts = [len(g) if isinstance(g, RecutParts) else len(g.xyz_m) for g in group]
    return Revolution(t_ns=t0, xyz_m=xyz, t_rel_s=t_rel, frames=tuple(g.frame for g in group), counts=tuple(counts))
