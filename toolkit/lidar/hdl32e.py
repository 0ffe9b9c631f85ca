"""The Velodyne HDL-32E packet format, defined once: laser table, firing timing, encode and reference decode.

Sources: Velodyne's HDL-32E user manual (packet layout, firing timing) and the ROS velodyne driver
(velodyne_pointcloud/params/32db.yaml for the vertical angles, rawdata.cc for the 32E geometry and timing).

One packet (1206 bytes, the UDP payload that `velodyne_msgs/VelodynePacket.data` carries):
    12 blocks of 100 bytes: block flag 0xEEFF (bytes FF EE), azimuth uint16 LE in 0.01 deg (0..35999),
        32 x (distance uint16 LE in 2 mm units, 0 = no return; intensity uint8), channel j = laser_id j
    bytes 1200..1203: timestamp uint32 LE, microseconds past the top of the hour of the packet's first firing
    byte 1204: return mode (0x37 strongest), byte 1205: product id (0x21 HDL-32E)
Timing: one block = one firing sequence of all 32 lasers = 46.08 us; the lasers fire in pairs (j, j+1)
1.152 us apart, so laser j of block b fires at b * 46.08 + (j // 2) * 1.152 us after the packet's first
firing; a packet spans 552.96 us, 1808.4 packets/s whatever the spin rate.
Geometry (velodyne_pointcloud, ROS axes x forward, y left, z up): a return of range d at block azimuth
a and vertical angle w lies at (d cos w cos a, -d cos w sin a, d sin w); the head spins clockwise seen from
above, so the azimuth grows from +x towards -y. All 32 lasers of a block use the block's azimuth.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError

N_LASERS = 32
BLOCKS_PER_PACKET = 12
PACKET_BYTES = 1206
BLOCK_FLAG = 0xEEFF
PRODUCT_ID_OFFSET = 1205
RETURN_MODE_STRONGEST = 0x37
PRODUCT_ID_HDL32E = 0x21

DISTANCE_RESOLUTION_M = 0.002
AZIMUTH_UNITS_PER_REV = 36000  # 0.01 deg
FIRING_CYCLE_US = 46.08
LASER_PAIR_US = 1.152
PACKET_DURATION_US = BLOCKS_PER_PACKET * FIRING_CYCLE_US  # 552.96
PACKETS_PER_S = 1e6 / PACKET_DURATION_US  # 1808.4
DEFAULT_RPM = 600.0
US_PER_HOUR = 3_600_000_000

# Ford's velodyne_pointcloud launch: min_range 3.0 (masks the own roof), max_range 130.0
MIN_RANGE_M = 3.0
MAX_RANGE_M = 130.0
RANGE_NOISE_SIGMA_M = 0.02  # the manual's "< 2 cm" accuracy
# velodyne_pointcloud's per-laser calibration corrections besides vert_correction (all 0 for the HDL-32E)
CORRECTIONS = tuple(
    "dist_correction dist_correction_x dist_correction_y focal_distance focal_slope horiz_offset_correction "
    "rot_correction vert_offset_correction".split()
)

# vertical angle of laser_id 0..31 in packet (firing) order, degrees (HDL-32E manual; = 32db.yaml)
VERTICAL_ANGLE_DEG = np.array(
    [-30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00, -2.67, -22.67, -1.33,
     -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33, -14.67, 6.67, -13.33, 8.00, -12.00,
     9.33, -10.67, 10.67],
    dtype=np.float64,
)  # fmt: skip
VERTICAL_ANGLE_RAD = np.radians(VERTICAL_ANGLE_DEG)
# ring of each laser_id: rank of its vertical angle, 0 = lowest (as velodyne_pointcloud numbers them)
RING = np.argsort(np.argsort(VERTICAL_ANGLE_DEG, kind="stable"), kind="stable").astype(np.uint16)

_FIELDS = np.dtype([("distance", "<u2"), ("intensity", "u1")])
_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("returns", _FIELDS, (N_LASERS,))])
PACKET_DTYPE = np.dtype(
    [("blocks", _BLOCK, (BLOCKS_PER_PACKET,)), ("timestamp", "<u4"), ("return_mode", "u1"), ("product_id", "u1")]
)
assert PACKET_DTYPE.itemsize == PACKET_BYTES


def firing_offsets_us() -> np.ndarray:
    """(12, 32) firing time of laser j of block b after the packet's first firing, microseconds."""
    block = np.arange(BLOCKS_PER_PACKET, dtype=np.float64)[:, None]
    pair = (np.arange(N_LASERS) // 2).astype(np.float64)[None, :]
    return block * FIRING_CYCLE_US + pair * LASER_PAIR_US


@dataclass(frozen=True)
class PacketFields:
    """The decoded fields of n packets (distance 0 = no return)."""

    azimuth_cdeg: np.ndarray  # (n, 12) uint16, 0.01 deg
    distance_m: np.ndarray  # (n, 12, 32) float64, multiples of 2 mm
    intensity: np.ndarray  # (n, 12, 32) uint8
    timestamp_us: np.ndarray  # (n,) uint32, past the top of the hour
    return_mode: np.ndarray  # (n,) uint8
    product_id: np.ndarray  # (n,) uint8


def timestamp_us_past_hour(t_ns: np.ndarray | int) -> np.ndarray:
    """The packet timestamp field for absolute times (ns since the epoch): microseconds past the top of the hour."""
    return ((np.asarray(t_ns, dtype=np.int64) // 1000) % US_PER_HOUR).astype(np.uint32)


def distance_units(distance_m: np.ndarray) -> np.ndarray:
    """Ranges in metres -> the packet's uint16 2 mm units (round to nearest); NaN, <= 0 or too far -> 0 (no return)."""
    d = np.asarray(distance_m, dtype=np.float64)
    units = np.rint(np.where(np.isfinite(d), d, 0.0) / DISTANCE_RESOLUTION_M)
    return np.where((units > 0) & (units <= 65535), units, 0).astype(np.uint16)


def encode_packets(
    azimuth_cdeg: np.ndarray,
    distance_m: np.ndarray | None,
    intensity: np.ndarray,
    timestamp_us: np.ndarray,
    return_mode: int = RETURN_MODE_STRONGEST,
    product_id: int = PRODUCT_ID_HDL32E,
    out: np.ndarray | None = None,
    *,
    units: np.ndarray | None = None,
) -> np.ndarray:
    """(n, 1206) uint8 packet bytes from (n, 12) azimuths (modulo 36000), (n, 12, 32) ranges (through
    `distance_units`; or the uint16 2 mm `units`, distance_m None) and intensities, and (n,) timestamps; `out`: an
    (n, 1206) uint8 buffer to fill instead of allocating one."""
    az = np.asarray(azimuth_cdeg)
    n = az.shape[0]
    if az.shape != (n, BLOCKS_PER_PACKET):
        raise ValueError(f"azimuth_cdeg must be (n, {BLOCKS_PER_PACKET}), got {az.shape}")
    if out is None:
        out = np.empty((n, PACKET_BYTES), dtype=np.uint8)
    rec = out.reshape(n * PACKET_BYTES).view(PACKET_DTYPE)
    blocks = rec["blocks"]
    blocks["flag"] = BLOCK_FLAG
    blocks["azimuth"] = np.mod(np.rint(az).astype(np.int64), AZIMUTH_UNITS_PER_REV)
    blocks["returns"]["distance"] = distance_units(distance_m) if units is None else units
    blocks["returns"]["intensity"] = intensity
    rec["timestamp"] = np.asarray(timestamp_us, dtype=np.int64) % US_PER_HOUR
    rec["return_mode"] = return_mode
    rec["product_id"] = product_id
    return out


def _as_matrix(packets: np.ndarray | bytes | list[bytes]) -> np.ndarray:
    if isinstance(packets, (bytes, bytearray, memoryview)):
        packets = [bytes(packets)]
    if isinstance(packets, list):
        bad = [i for i, p in enumerate(packets) if len(p) != PACKET_BYTES]
        if bad:
            raise InputError(f"HDL-32E packet {bad[0]} has {len(packets[bad[0]])} bytes, not {PACKET_BYTES}")
        packets = np.frombuffer(b"".join(packets), dtype=np.uint8).reshape(-1, PACKET_BYTES)
    m = np.ascontiguousarray(packets, dtype=np.uint8)
    if m.ndim != 2 or m.shape[1] != PACKET_BYTES:
        raise InputError(f"HDL-32E packets must be {PACKET_BYTES} bytes each, got an array of shape {m.shape}")
    return m


def decode_packets(packets: np.ndarray | bytes | list[bytes]) -> PacketFields:
    """Reference (plain numpy) decode of HDL-32E packets; raises InputError on a bad size, flag or product id."""
    m = _as_matrix(packets)
    rec = m.reshape(-1).view(PACKET_DTYPE)
    blocks = rec["blocks"]
    if m.shape[0]:
        bad = np.flatnonzero(rec["product_id"] != PRODUCT_ID_HDL32E)
        if bad.size:
            raise InputError(
                f"packet {bad[0]} is not from an HDL-32E (product id 0x{rec['product_id'][bad[0]]:02x}, "
                f"expected 0x{PRODUCT_ID_HDL32E:02x}): give packets of the right sensor model"
            )
        bad = np.flatnonzero((blocks["flag"] != BLOCK_FLAG).any(axis=1))
        if bad.size:
            raise InputError(f"packet {bad[0]} has a block flag other than 0xEEFF: not HDL-32E single-return data")
    return PacketFields(
        azimuth_cdeg=blocks["azimuth"].copy(),
        distance_m=blocks["returns"]["distance"] * DISTANCE_RESOLUTION_M,
        intensity=blocks["returns"]["intensity"].copy(),
        timestamp_us=rec["timestamp"].copy(),
        return_mode=rec["return_mode"].copy(),
        product_id=rec["product_id"].copy(),
    )


def laser_directions(azimuth_cdeg: np.ndarray) -> np.ndarray:
    """(..., 32, 3) unit ray directions in the sensor frame (x fwd, y left, z up) for block azimuths (...)."""
    a = np.radians(np.asarray(azimuth_cdeg, dtype=np.float64) * 0.01)[..., None]
    cw, sw = np.cos(VERTICAL_ANGLE_RAD), np.sin(VERTICAL_ANGLE_RAD)
    return np.stack([cw * np.cos(a), -cw * np.sin(a), np.broadcast_to(sw, (*a.shape[:-1], N_LASERS))], axis=-1)


@dataclass(frozen=True)
class Points:
    """Returns of decoded packets as points in the sensor frame, in packet, block, laser order."""

    xyz_m: np.ndarray  # (k, 3) float64
    intensity: np.ndarray  # (k,) uint8
    ring: np.ndarray  # (k,) uint16
    laser: np.ndarray  # (k,) uint16 laser_id
    packet: np.ndarray  # (k,) int64 packet index
    time_offset_us: np.ndarray  # (k,) float64 firing time after its packet's first firing


def packet_points(fields: PacketFields, min_range_m: float = MIN_RANGE_M, max_range_m: float = MAX_RANGE_M) -> Points:
    """Reference points of decoded packets as velodyne_pointcloud computes them (32db calibration, range limits)."""
    xyz = fields.distance_m[..., None] * laser_directions(fields.azimuth_cdeg)
    d = fields.distance_m
    keep = (d > 0) & (d >= min_range_m) & (d <= max_range_m)
    n = d.shape[0]
    grid = np.broadcast_to
    laser = grid(np.arange(N_LASERS, dtype=np.uint16), d.shape)
    packet = grid(np.arange(n, dtype=np.int64)[:, None, None], d.shape)
    return Points(
        xyz_m=xyz[keep],
        intensity=fields.intensity[keep],
        ring=RING[laser[keep]],
        laser=laser[keep],
        packet=packet[keep],
        time_offset_us=grid(firing_offsets_us(), d.shape)[keep],
    )


@dataclass(frozen=True)
class FiringSchedule:
    """When each firing of n consecutive packets happens and at which block azimuth."""

    t_first_ns: np.ndarray  # (n,) int64 time of each packet's first firing
    azimuth_cdeg: np.ndarray  # (n, 12) uint16 block azimuths, 0..35999


def firing_schedule(
    t0_ns: int, azimuth0_deg: float, first_packet: int, n_packets: int, rpm: float = DEFAULT_RPM
) -> FiringSchedule:
    """Packets first_packet .. first_packet+n-1 of a head spinning at `rpm` that fired packet 0 at t0 and azimuth0:
    packet k starts at t0 + k * 552.96 us exactly (counted from 0, so no rounding accumulates; to the ns), a block's
    azimuth is the head angle at its first firing, to 0.01 deg."""
    k = np.arange(first_packet, first_packet + n_packets, dtype=np.int64)
    t_first = t0_ns + (k * 552_960_000) // 1000  # 552.96 us in ps, exact integer arithmetic
    block_us = k[:, None] * PACKET_DURATION_US + np.arange(BLOCKS_PER_PACKET)[None, :] * FIRING_CYCLE_US
    az = azimuth0_deg * 100.0 + block_us * 1e-6 * (rpm / 60.0) * AZIMUTH_UNITS_PER_REV
    az_units = np.mod(np.rint(az).astype(np.int64), AZIMUTH_UNITS_PER_REV).astype(np.uint16)
    return FiringSchedule(t_first_ns=t_first, azimuth_cdeg=az_units)


def calibration_dict() -> dict:
    """The 32E calibration in the ROS velodyne driver's YAML layout (as 32db.yaml; read by velodyne-decoder too)."""

    def laser(i: int) -> dict:  # its keys in alphabetical order, as 32db.yaml lists them
        vert = float(math.radians(float(VERTICAL_ANGLE_DEG[i])))
        return dict(sorted({**dict.fromkeys(CORRECTIONS, 0.0), "laser_id": i, "vert_correction": vert}.items()))

    lasers = [laser(i) for i in range(N_LASERS)]
    return {"lasers": lasers, "num_lasers": N_LASERS, "distance_resolution": DISTANCE_RESOLUTION_M}


def write_calibration(path: str | os.PathLike[str]) -> None:
    """Write the calibration YAML atomically."""
    import yaml

    from toolkit.io.atomic import write_text

    head = "# Velodyne HDL-32E calibration (velodyne_pointcloud format), written by toolkit\n"
    write_text(path, head + yaml.safe_dump(calibration_dict(), sort_keys=False, default_flow_style=None, width=120))
