"""Compiled HDL-32E decoder: one revolution's packets -> the points velodyne_pointcloud's Transform nodelet makes.

Same arithmetic as velodyne_pointcloud (rawdata.cc, model 32E) in float32: distance = units * 0.002, the
block azimuth for all 32 lasers, cos/sin of the 0.01 deg rotation from a float32 table, cos/sin of the
calibration's vert_correction, x = d cos w cos a, y = -d cos w sin a, z = d sin w; points kept when
min_range <= d <= max_range; time = the firing's offset in its packet (32E timing_offsets) + the packet's
stamp - the scan's first packet stamp, seconds. Output: the driver's XYZIRT point layout (POINT_DTYPE).
The packet format is toolkit.lidar.hdl32e's (the one table).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from toolkit.errors import InputError
from toolkit.lidar import hdl32e as h

# velodyne_pointcloud's PointcloudXYZIRT layout: x y z intensity float32, ring uint16, time float32 (packed, 22 bytes)
POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)
_POINT_BYTES = POINT_DTYPE.itemsize
# sensor_msgs/PointField: name, offset, datatype (7 = FLOAT32, 4 = UINT16), count
POINT_FIELDS = (("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("ring", 16, 4, 1),
                ("time", 18, 7, 1))  # fmt: skip


@dataclass(frozen=True)
class Calibration:
    """Per-laser vertical angles (laser_id order) and the ring of each laser (rank of the angle, 0 = lowest)."""

    vert_correction_rad: np.ndarray  # (32,) float64
    ring: np.ndarray  # (32,) uint16
    distance_resolution_m: float = h.DISTANCE_RESOLUTION_M


def default_calibration() -> Calibration:
    """The HDL-32E's nominal calibration (hdl32e.calibration_dict, = velodyne_pointcloud's 32db.yaml)."""
    return calibration_from_dict(h.calibration_dict(), "the built-in HDL-32E table")


def calibration_from_dict(d: object, name: str) -> Calibration:
    """Calibration from the driver's YAML layout; InputError for other layouts or per-laser corrections."""
    try:
        lasers = sorted(d["lasers"], key=lambda x: int(x["laser_id"]))  # type: ignore[index]
        vert = np.array([float(x["vert_correction"]) for x in lasers], dtype=np.float64)
        res = float(d.get("distance_resolution", h.DISTANCE_RESOLUTION_M))  # type: ignore[union-attr]
        nonzero = [k for x in lasers for k in h.CORRECTIONS if float(x.get(k, 0.0)) != 0.0]
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise InputError(f"{name}: not a velodyne_pointcloud calibration file ({type(err).__name__}: {err})") from None
    if len(vert) != h.N_LASERS or [int(x["laser_id"]) for x in lasers] != list(range(h.N_LASERS)):
        raise InputError(f"{name}: an HDL-32E calibration lists laser_id 0..31, this one has {len(vert)} lasers")
    if nonzero:
        raise InputError(f"{name}: per-laser {nonzero[0]} is not supported (HDL-32E calibrations have none)")
    if res != h.DISTANCE_RESOLUTION_M:
        raise InputError(f"{name}: distance_resolution {res} is not the HDL-32E's {h.DISTANCE_RESOLUTION_M}")
    ring = np.argsort(np.argsort(vert, kind="stable"), kind="stable").astype(np.uint16)
    return Calibration(vert, ring, res)


def read_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read a velodyne_pointcloud calibration YAML (InputError naming the file when missing or malformed)."""
    import yaml

    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{p}: LiDAR calibration file not found; pass --calibration DIR holding it") from None
    except (OSError, yaml.YAMLError) as err:
        raise InputError(f"{p}: cannot read the LiDAR calibration ({err})") from None
    return calibration_from_dict(d, str(p))


@numba.njit(cache=True, nogil=True)
def _scan_counts(buf, pk_off, scan_start, lo, hi, pid, counts):  # pragma: no cover - compiled
    """Points of every scan (packets pk_off[scan_start[s]:scan_start[s + 1]], each the offset of its 1206 bytes
    in buf) within [lo, hi] distance units; checks every packet first: returns -1, or 2 * p (+1) for packet p
    with another product id (a block flag other than 0xEEFF)."""
    for p in range(pk_off.shape[0]):
        o = pk_off[p]
        if buf[o + 1205] != pid:
            return 2 * p
        for b in range(12):
            if buf[o + 100 * b] != 0xFF or buf[o + 100 * b + 1] != 0xEE:
                return 2 * p + 1
    for s in range(scan_start.shape[0] - 1):
        n = 0
        for p in range(scan_start[s], scan_start[s + 1]):
            o = pk_off[p]
            for b in range(12):
                base = o + b * 100 + 4
                for j in range(32):
                    u = np.int64(buf[base + 3 * j]) | (np.int64(buf[base + 3 * j + 1]) << 8)
                    if u >= lo and u <= hi and u > 0:
                        n += 1
        counts[s] = n
    return -1


@numba.njit(cache=True, nogil=True)
def _fill(
    buf, pk_off, scan_start, t_rel_s, tables, ring, offsets_s, lo, hi, res, out, out_start, counts
):  # pragma: no cover
    """Scan s's counts[s] points as XYZIRT records (POINT_DTYPE) in the bytes out[out_start[s]:], firing order."""
    cos_rot, sin_rot, cos_vert, sin_vert = tables
    for s in range(scan_start.shape[0] - 1):
        a = out_start[s]
        pts = out[a : a + counts[s] * _POINT_BYTES].view(POINT_DTYPE)
        k = 0
        for p in range(scan_start[s], scan_start[s + 1]):
            row = pk_off[p]
            for b in range(12):
                base = row + b * 100
                az = np.int64(buf[base + 2]) | (np.int64(buf[base + 3]) << 8)
                if az >= 36000:
                    az = az % 36000
                cr = cos_rot[az]
                sr = sin_rot[az]
                for j in range(32):
                    o = base + 4 + 3 * j
                    u = np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)
                    if u == 0 or u < lo or u > hi:
                        continue
                    d = np.float32(u) * res
                    xy = d * cos_vert[j]
                    pt = pts[k]
                    pt.x = xy * cr
                    pt.y = -(xy * sr)
                    pt.z = d * sin_vert[j]
                    pt.intensity = np.float32(buf[o + 2])
                    pt.ring = ring[j]
                    pt.time = np.float32(offsets_s[b, j] + t_rel_s[p])
                    k += 1


class Decoder:
    """Decodes whole revolutions (VelodyneScan packets) into POINT_DTYPE arrays."""

    def __init__(
        self,
        calibration: Calibration | None = None,
        min_range_m: float = h.MIN_RANGE_M,
        max_range_m: float = h.MAX_RANGE_M,
    ) -> None:
        cal = calibration or default_calibration()
        self.calibration = cal
        self.res = np.float32(cal.distance_resolution_m)
        a = np.arange(h.AZIMUTH_UNITS_PER_REV, dtype=np.float32) * np.float32(0.01 * math.pi / 180.0)
        # cosf/sinf of the float32 angle (velodyne_pointcloud's tables), correctly rounded
        self.cos_rot = np.cos(a.astype(np.float64)).astype(np.float32)
        self.sin_rot = np.sin(a.astype(np.float64)).astype(np.float32)
        vert = cal.vert_correction_rad.astype(np.float32)
        self.cos_vert = np.cos(vert.astype(np.float64)).astype(np.float32)
        self.sin_vert = np.sin(vert.astype(np.float64)).astype(np.float32)
        self.ring = cal.ring.astype(np.uint16)
        self.offsets_s = h.firing_offsets_us() * 1e-6
        # range limits in whole distance units, as the float comparison d >= min_range selects them
        u = np.arange(65536, dtype=np.float32) * self.res
        keep = (u >= np.float32(min_range_m)) & (u <= np.float32(max_range_m))
        idx = np.flatnonzero(keep)
        self.lo, self.hi = (int(idx[0]), int(idx[-1])) if idx.size else (1, 0)

    def decode(self, packets: np.ndarray, stamps_ns: np.ndarray, what: str = "scan") -> np.ndarray:
        """(n, 1206) uint8 packets with their (n,) stamps (ns) -> points, time relative to the first packet."""
        m = np.ascontiguousarray(packets, dtype=np.uint8)
        if m.ndim != 2 or m.shape[1] != h.PACKET_BYTES:
            raise InputError(f"{what}: HDL-32E packets are {h.PACKET_BYTES} bytes, got an array of shape {m.shape}")
        pk_off = np.arange(m.shape[0], dtype=np.int64) * h.PACKET_BYTES
        counts = self.count(m.reshape(-1), pk_off, np.array([0, m.shape[0]], np.int64), [what])  # checks too
        out = np.empty(int(counts[0]), dtype=POINT_DTYPE)
        one = np.array([0, m.shape[0]], np.int64)
        self.fill(m.reshape(-1), pk_off, one, stamps_ns, out.view(np.uint8), np.zeros(1, np.int64), counts)
        return out

    def count(self, buf: np.ndarray, pk_off: np.ndarray, scan_start: np.ndarray, names: list[str]) -> np.ndarray:
        """Points of each scan of packets at buf[pk_off] (scan s: packets scan_start[s] to scan_start[s + 1]),
        after checking the packets (InputError naming the scan, names[s], for another model or a damaged one)."""
        sizes = np.diff(scan_start)
        if (sizes == 0).any():
            s = int(np.flatnonzero(sizes == 0)[0])
            raise InputError(f"{names[s]}: a VelodyneScan with zero packets; the bag is damaged or not an HDL-32E log")
        if pk_off.size and (pk_off.min() < 0 or pk_off.max() + h.PACKET_BYTES > len(buf)):
            raise InputError(f"{names[0]}: a packet runs past its message")
        counts = np.empty(len(sizes), np.int64)
        bad = _scan_counts(buf, pk_off, scan_start, self.lo, self.hi, h.PRODUCT_ID_HDL32E, counts)
        if bad >= 0:
            p = bad // 2
            s = int(np.searchsorted(scan_start, p, side="right") - 1)
            k = p - int(scan_start[s])
            if bad % 2 == 0:
                pid = int(buf[pk_off[p] + h.PRODUCT_ID_OFFSET])
                raise InputError(
                    f"{names[s]}: packet {k} is not from an HDL-32E (product id 0x{pid:02x}, expected "
                    f"0x{h.PRODUCT_ID_HDL32E:02x}); only HDL-32E logs are decoded (convert with --lidar packets to "
                    "copy them)"
                )
            raise InputError(
                f"{names[s]}: packet {k} has a block flag other than 0xEEFF: not HDL-32E single-return data"
            )
        return counts

    def fill(self, buf, pk_off, scan_start, stamps_ns, out: np.ndarray, out_start: np.ndarray, counts) -> None:
        """Write the points of every scan (counts[s] of them, from `count`) as POINT_DTYPE records into the bytes
        out[out_start[s]:] (e.g. straight into PointCloud2 messages); each point's time is relative to its scan's
        first packet stamp (stamps_ns, one per packet)."""
        scan_start = np.asarray(scan_start, np.int64)
        t = np.asarray(stamps_ns, dtype=np.int64)
        first = np.repeat(t[scan_start[:-1]], np.diff(scan_start))
        t_rel = (t - first).astype(np.float64) * 1e-9
        tables = (self.cos_rot, self.sin_rot, self.cos_vert, self.sin_vert)
        _fill(buf, np.ascontiguousarray(pk_off, np.int64), scan_start, t_rel, tables, self.ring, self.offsets_s,
              self.lo, self.hi, self.res, out, np.ascontiguousarray(out_start, np.int64),
              np.ascontiguousarray(counts, np.int64))  # fmt: skip


# --------------------------------------------------------------------------- points in a vehicle's body frame
# toolkit.perceive's reading of VelodyneScan packets: hdl32e.packet_points' float64 arithmetic (the reference:
# d = units * 0.002, d * (cos w cos a, -cos w sin a, sin w) with a = radians(azimuth * 0.01)), rounded to float32,
# then p_body = R p + t in float32 exactly as numpy's float32 matmul computes it (OpenBLAS sgemm: the products
# accumulated by fused multiply-adds in k order), so the points are bit-identical to that numpy pipeline (for
# two points or more: numpy multiplies a single row by gemv, which sums in another order, ~1 ulp apart).


@numba.extending.intrinsic
def _fma32(typingctx, a, b, c):  # pragma: no cover - compiled
    """float32 fused multiply-add a * b + c (one rounding), as the BLAS kernels compute."""
    sig = numba.types.float32(numba.types.float32, numba.types.float32, numba.types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@numba.njit(cache=True, nogil=True)
def cloud_to_body(x, y, z, intensity, time_s, rot, trans):  # pragma: no cover - compiled
    """A point cloud's fields (any numeric dtypes, strided views of its data; `intensity` / `time_s` empty when the
    cloud has none) -> (N, 3) float32 body-frame points (`rot @ p + trans`, numpy's float32 matmul), float32
    intensities (0 without), float32 times (0 without), the rows whose float32 x, y, z are not all finite dropped."""
    n = x.shape[0]
    xyz = np.empty((n, 3), np.float32)
    inten = np.zeros(n, np.float32)
    t_out = np.zeros(n, np.float32)
    has_i = intensity.shape[0] == n
    has_t = time_s.shape[0] == n
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = trans[0], trans[1], trans[2]
    k = 0
    for i in range(n):
        px = np.float32(x[i])
        py = np.float32(y[i])
        pz = np.float32(z[i])
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            continue
        xyz[k, 0] = _fma32(pz, r02, _fma32(py, r01, px * r00)) + t0
        xyz[k, 1] = _fma32(pz, r12, _fma32(py, r11, px * r10)) + t1
        xyz[k, 2] = _fma32(pz, r22, _fma32(py, r21, px * r20)) + t2
        if has_i:
            inten[k] = np.float32(intensity[i])
        if has_t:
            t_out[k] = np.float32(time_s[i])
        k += 1
    return xyz[:k], inten[:k], t_out[:k]


@numba.njit(cache=True, nogil=True)
def _scan_body(
    buf, data_off, stamp_off, cos_a, sin_a, cw, sw, offset_s, lo, hi, res, pid, rot, trans
):  # pragma: no cover
    """One VelodyneScan's packets (data at buf[data_off[p]:], stamp sec/nanosec at buf[stamp_off[p]:]) ->
    (status, xyz (N, 3) f32 body frame, intensity f32, t_rel f32 after the last packet's stamp), in one pass into
    arrays of the packets' capacity (views of their first N); status -1, or 2 * p (+1) for packet p with another
    product id (a block flag other than 0xEEFF)."""
    n_pk = data_off.shape[0]
    cap = n_pk * 12 * 32
    xyz = np.empty((cap, 3), np.float32)
    inten = np.empty(cap, np.float32)
    t_rel = np.empty(cap, np.float32)
    last = _stamp_ns(buf, stamp_off[n_pk - 1])
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = trans[0], trans[1], trans[2]
    k = 0
    for p in range(n_pk):
        o = data_off[p]
        if buf[o + 1205] != pid:
            return 2 * p, xyz[:0], inten[:0], t_rel[:0]
        dt = np.float64(_stamp_ns(buf, stamp_off[p]) - last) * 1e-9
        for b in range(12):
            base = o + b * 100
            if buf[base] != 0xFF or buf[base + 1] != 0xEE:
                return 2 * p + 1, xyz[:0], inten[:0], t_rel[:0]
            az = np.int64(buf[base + 2]) | (np.int64(buf[base + 3]) << 8)
            ca = cos_a[az]
            sa = sin_a[az]
            for j in range(32):
                q = base + 4 + 3 * j
                u = np.int64(buf[q]) | (np.int64(buf[q + 1]) << 8)
                if u < lo or u > hi:
                    continue
                d = np.float64(u) * res
                x = np.float32(d * (cw[j] * ca))
                y = np.float32(d * (-cw[j] * sa))
                z = np.float32(d * sw[j])
                # numpy's float32 (N, 3) @ rot.T + trans: OpenBLAS sgemm's FMA chain over k, then the add
                xyz[k, 0] = _fma32(z, r02, _fma32(y, r01, x * r00)) + t0
                xyz[k, 1] = _fma32(z, r12, _fma32(y, r11, x * r10)) + t1
                xyz[k, 2] = _fma32(z, r22, _fma32(y, r21, x * r20)) + t2
                inten[k] = np.float32(buf[q + 2])
                t_rel[k] = np.float32(dt + offset_s[b, j])
                k += 1
    return -1, xyz[:k], inten[:k], t_rel[:k]


@numba.njit(cache=True, nogil=True, inline="always")
def _u32(buf, o):  # pragma: no cover - compiled
    """The little-endian uint32 at buf[o:]."""
    return np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8) | (np.int64(buf[o + 2]) << 16) | (np.int64(buf[o + 3]) << 24)


@numba.njit(cache=True, nogil=True, inline="always")
def _stamp_ns(buf, o):  # pragma: no cover - compiled
    """builtin_interfaces/Time (int32 sec, uint32 nanosec, little-endian) at buf[o:] in ns."""
    sec = _u32(buf, o)
    if sec >= 2**31:
        sec -= 2**32
    return sec * 1_000_000_000 + _u32(buf, o + 4)


class BodyDecoder:
    """VelodyneScan packets straight from their message bytes to body-frame points (see above): the points
    `hdl32e.packet_points` gives (min_range 3.0, max_range 130.0), as float32, moved by one extrinsic."""

    def __init__(self, min_range_m: float = h.MIN_RANGE_M, max_range_m: float = h.MAX_RANGE_M) -> None:
        a = np.radians(np.arange(65536, dtype=np.float64) * 0.01)  # every raw azimuth (no wrap, as the reference)
        self.cos_a, self.sin_a = np.cos(a), np.sin(a)
        self.cw, self.sw = np.cos(h.VERTICAL_ANGLE_RAD), np.sin(h.VERTICAL_ANGLE_RAD)
        self.offset_s = h.firing_offsets_us() * 1e-6
        d = np.arange(65536, dtype=np.float64) * h.DISTANCE_RESOLUTION_M  # the reference's range test, per unit
        idx = np.flatnonzero((d > 0) & (d >= min_range_m) & (d <= max_range_m))
        self.lo, self.hi = (int(idx[0]), int(idx[-1])) if idx.size else (1, 0)

    def decode(
        self,
        buf: np.ndarray,
        data_off: np.ndarray,
        stamp_off: np.ndarray,
        rot: np.ndarray,
        trans: np.ndarray,
        what: str,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) float32 body-frame points, (N,) float32 intensities, (N,) float32 firing times after the last
        packet's stamp of one scan's packets in `buf` (uint8; packet p's 1206 bytes at data_off[p], its stamp at
        stamp_off[p]); `rot`, `trans`: body <- sensor. InputError naming `what` for another model or damage."""
        if len(data_off) == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32)
        if data_off.min() < 0 or data_off.max() + h.PACKET_BYTES > len(buf) or stamp_off.max() + 8 > len(buf):
            raise InputError(f"{what}: a packet runs past its message (truncated or corrupt file)")
        status, xyz, inten, t_rel = _scan_body(
            buf, np.ascontiguousarray(data_off, np.int64), np.ascontiguousarray(stamp_off, np.int64), self.cos_a,
            self.sin_a, self.cw, self.sw, self.offset_s, self.lo, self.hi, h.DISTANCE_RESOLUTION_M,
            h.PRODUCT_ID_HDL32E, np.ascontiguousarray(rot, np.float32), np.ascontiguousarray(trans, np.float32),
        )  # fmt: skip
        if status >= 0:
            p = status // 2
            if status % 2 == 0:
                pid = int(buf[data_off[p] + h.PRODUCT_ID_OFFSET])
                raise InputError(
                    f"{what}: packet {p} is not from an HDL-32E (product id 0x{pid:02x}, expected "
                    f"0x{h.PRODUCT_ID_HDL32E:02x}): give packets of the right sensor model"
                )
            raise InputError(f"{what}: packet {p} has a block flag other than 0xEEFF: not HDL-32E single-return data")
        return xyz, inten, t_rel
