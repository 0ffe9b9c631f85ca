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
# sensor_msgs/PointField: name, offset, datatype (7 = FLOAT32, 4 = UINT16), count
POINT_FIELDS = (("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1), ("ring", 16, 4, 1),
                ("time", 18, 7, 1))  # fmt: skip

_CORRECTIONS = (
    "dist_correction",
    "dist_correction_x",
    "dist_correction_y",
    "focal_distance",
    "focal_slope",
    "horiz_offset_correction",
    "rot_correction",
    "vert_offset_correction",
)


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
        nonzero = [k for x in lasers for k in _CORRECTIONS if float(x.get(k, 0.0)) != 0.0]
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


@numba.njit(cache=True)
def _count(units: np.ndarray, lo: int, hi: int) -> int:
    n = 0
    for u in units.ravel():
        if u >= lo and u <= hi and u > 0:
            n += 1
    return n


@numba.njit(cache=True)
def _fill(mat, t_rel_s, cos_rot, sin_rot, cos_vert, sin_vert, ring, offsets_s, lo, hi, res, x, y, z, inten, rg, tm):
    k = 0
    for p in range(mat.shape[0]):
        row = mat[p]
        for b in range(12):
            base = b * 100
            az = np.int64(row[base + 2]) | (np.int64(row[base + 3]) << 8)
            if az >= 36000:
                az = az % 36000
            cr = cos_rot[az]
            sr = sin_rot[az]
            for j in range(32):
                o = base + 4 + 3 * j
                u = np.int64(row[o]) | (np.int64(row[o + 1]) << 8)
                if u == 0 or u < lo or u > hi:
                    continue
                d = np.float32(u) * res
                xy = d * cos_vert[j]
                x[k] = xy * cr
                y[k] = -(xy * sr)
                z[k] = d * sin_vert[j]
                inten[k] = np.float32(row[o + 2])
                rg[k] = ring[j]
                tm[k] = np.float32(offsets_s[b, j] + t_rel_s[p])
                k += 1
    return k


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
        if m.shape[0] == 0:
            raise InputError(f"{what}: a VelodyneScan with zero packets; the bag is damaged or not an HDL-32E log")
        check_packets(m, what)
        t = np.asarray(stamps_ns, dtype=np.int64)
        t_rel = (t - t[0]).astype(np.float64) * 1e-9
        rec = m.reshape(-1).view(h.PACKET_DTYPE)
        units = rec["blocks"]["returns"]["distance"]
        n = _count(units, self.lo, self.hi)
        out = np.empty(n, dtype=POINT_DTYPE)
        cols = [np.empty(n, np.float32) for _ in range(4)]
        rg = np.empty(n, np.uint16)
        tm = np.empty(n, np.float32)
        _fill(m, t_rel, self.cos_rot, self.sin_rot, self.cos_vert, self.sin_vert, self.ring, self.offsets_s,
              self.lo, self.hi, self.res, *cols, rg, tm)  # fmt: skip
        for name, c in zip(("x", "y", "z", "intensity"), cols, strict=True):
            out[name] = c
        out["ring"] = rg
        out["time"] = tm
        return out


def check_packets(m: np.ndarray, what: str = "scan") -> None:
    """InputError unless every packet is HDL-32E single-return data (product id 0x21, block flags 0xEEFF)."""
    pid = m[:, h.PRODUCT_ID_OFFSET]
    bad = np.flatnonzero(pid != h.PRODUCT_ID_HDL32E)
    if bad.size:
        raise InputError(
            f"{what}: packet {bad[0]} is not from an HDL-32E (product id 0x{pid[bad[0]]:02x}, expected "
            f"0x{h.PRODUCT_ID_HDL32E:02x}); only HDL-32E logs are decoded (convert with --lidar packets to copy them)"
        )
    flags = m[:, : h.BLOCKS_PER_PACKET * h.BLOCK_BYTES].reshape(len(m), h.BLOCKS_PER_PACKET, h.BLOCK_BYTES)[:, :, :2]
    ok = (flags[..., 0] == 0xFF) & (flags[..., 1] == 0xEE)
    bad = np.flatnonzero(~ok.all(axis=1))
    if bad.size:
        raise InputError(f"{what}: packet {bad[0]} has a block flag other than 0xEEFF: not HDL-32E single-return data")
