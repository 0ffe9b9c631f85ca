"""Test-only point sets: a 32-beam spinning sensor (HDL-32E geometry) ray-cast onto a sloped road and boxes.

Independent of toolkit.detect: plain numpy slab intersections, nearest hit per ray, seeded range noise.
The sensor sits at `sensor` in the follower's body frame (x forward, y left, z up; the body origin on the
road); boxes are (centre x, y, z, length, width, height, yaw)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# HDL-32E: 32 lasers from -30.67 deg to +10.67 deg, 1.333 deg apart; ~2170 firings per revolution at 600 rpm
ELEVATION_DEG = np.linspace(-30.67, 10.67, 32)
AZIMUTH_STEP_DEG = 0.166


@dataclass(frozen=True)
class Box:
    """An oriented box: centre, extents, heading (rad)."""

    x: float
    y: float
    z: float
    length: float
    width: float
    height: float
    yaw: float


def car_box(
    origin_x: float,
    origin_y: float,
    yaw: float,
    center_offset=(1.35, 0.0, 0.74),
    size=(4.87, 1.85, 1.48),
    ground_z: float = 0.0,
) -> Box:
    """The box of a car whose body origin is at (origin_x, origin_y, ground_z) heading `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy, oz = center_offset
    return Box(origin_x + c * ox - s * oy, origin_y + s * ox + c * oy, ground_z + oz, *size, yaw)


def rays(
    azimuth_step_deg: float = AZIMUTH_STEP_DEG,
    window_deg: tuple[float, float] | None = None,
    azimuth0_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(directions (R, 3) unit, ring (R,)) of one revolution, or of its firings with azimuths inside
    `window_deg` (lo, hi), on the same azimuth grid (its first firing at azimuth0_deg: the head's phase)."""
    az = np.arange(0.0, 360.0, azimuth_step_deg) + azimuth0_deg % azimuth_step_deg
    if window_deg is not None:
        lo, hi = window_deg
        az = az[((az - lo) % 360.0) <= ((hi - lo) % 360.0)]
    az = np.radians(az)
    el = np.radians(ELEVATION_DEG)
    a, e = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    ring = np.broadcast_to(np.arange(32), a.shape).reshape(-1)
    return d, ring


def _box_hits(origin: np.ndarray, d: np.ndarray, box: Box) -> np.ndarray:
    """Distance along each ray to the box (inf: no hit), by the slab method in the box's frame."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    o = origin - np.array([box.x, box.y, box.z])
    ol = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]])
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
    half = np.array([box.length, box.width, box.height]) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def scan(
    boxes: list[Box],
    rng: np.random.Generator,
    sensor=(0.0, 0.0, 1.9),
    slope: float = 0.0,
    range_sigma_m: float = 0.02,
    min_range_m: float = 3.0,
    max_range_m: float = 100.0,
    azimuth_step_deg: float = AZIMUTH_STEP_DEG,
    window_deg: tuple[float, float] | None = None,
    azimuth0_deg: float = 0.0,
    tilt_deg: tuple[float, float] = (0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (M, 3) float32, ring (M,), hit (M,): -1 ground, else the box index) of one revolution.

    The road is the plane z = slope * x (a grade along the follower's heading). `window_deg`: cast only the
    firings inside this azimuth window (a test about one object need not cast the whole revolution);
    `azimuth0_deg`: the head's phase, where its azimuth grid starts; `tilt_deg`: the head's roll and pitch."""
    d, ring = rays(azimuth_step_deg, window_deg, azimuth0_deg)
    if tilt_deg != (0.0, 0.0):  # the head rolled about x, then pitched about y (a tilted mount)
        r, p = np.radians(tilt_deg)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(r), -np.sin(r)], [0.0, np.sin(r), np.cos(r)]])
        ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
        d = d @ (ry @ rx).T
    origin = np.asarray(sensor, dtype=np.float64)
    denom = d[:, 2] - slope * d[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = (slope * origin[0] - origin[2]) / denom
    t_best = np.where(t_ground > 0, t_ground, np.inf)
    hit = np.full(len(d), -1)
    for k, box in enumerate(boxes):
        t = _box_hits(origin, d, box)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        hit = np.where(closer, k, hit)
    ok = np.isfinite(t_best) & (t_best >= min_range_m) & (t_best <= max_range_m)
    t = t_best[ok] + range_sigma_m * rng.standard_normal(int(ok.sum()))
    pts = origin + d[ok] * t[:, None]
    return pts.astype(np.float32), ring[ok], hit[ok]


def window_around(box: Box, sensor=(0.0, 0.0), margin_deg: float = 8.0) -> tuple[float, float]:
    """An azimuth window (deg) that holds the whole box as seen from `sensor`, with a margin."""
    r = np.hypot(box.x - sensor[0], box.y - sensor[1])
    bearing = np.degrees(np.arctan2(box.y - sensor[1], box.x - sensor[0]))
    half = np.degrees(np.arcsin(min(1.0, 0.5 * np.hypot(box.length, box.width) / r))) + margin_deg
    return (bearing - half) % 360.0, (bearing + half) % 360.0


def street(rng: np.random.Generator, lead_x: float = 15.0) -> tuple[list[Box], int]:
    """A street around the follower: the lead car ahead in its lane, rows of parked cars (the lead's size),
    an oncoming car, building facades and poles. Returns (boxes, index of the lead)."""
    boxes = [car_box(lead_x, 0.2, 0.02)]
    for side in (-1.0, 1.0):
        for x in np.arange(-45.0, 60.0, 6.5):
            if rng.random() < 0.7:
                boxes.append(car_box(x + rng.uniform(-0.5, 0.5), side * 5.5, rng.normal(0.0, 0.05), ground_z=0.0))
        boxes.append(Box(10.0, side * 12.0, 3.0, 140.0, 0.4, 6.0, 0.0))  # facade
        for x in np.arange(-40.0, 60.0, 20.0):
            boxes.append(Box(x, side * 8.0, 3.0, 0.25, 0.25, 6.0, 0.0))  # pole
    boxes.append(car_box(35.0, -2.8, np.pi))  # oncoming
    return boxes, 0
