"""Ground and clutter removal for a roof-mounted sensor on a road: a ground line per azimuth sector.

The x, y plane around the sensor is cut into azimuth sectors (a pseudo-angle, no atan2) and range bins.
Walking each sector outward, a bin whose lowest point lies within a tolerance of the ground line
extrapolated from the previous ground bins (the first one: within first_tolerance_m of ground_z0_m) is
ground and moves the line (its slope measured over at least slope_base_m and limited to a road grade;
the tolerance stops growing past max_gap_m); a bin
whose lowest point is higher (a car's side, a wall), or whose points span more than max_cell_spread_m
in height (a far car's lower-body ring just above the road, its cabin ring above), keeps the
extrapolated line. A point is kept when it lies between min_height_m and max_height_m above its
bin's ground, inside the range limits, and its bin has no return between structure_min_m and
structure_max_m (higher than any car's roof, lower than most canopies: a facade, a pole, a truck).
Compiled passes: the points, the bins, the points twice.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from toolkit.detect.params import GroundParams


@nb.njit(cache=True, inline="always")
def _pseudo_angle(dx: float, dy: float) -> float:
    """A monotonic stand-in for atan2(dy, dx) in [0, 4): the 'diamond angle'."""
    s = abs(dx) + abs(dy)
    if s == 0.0:
        return 0.0
    a = dy / s
    if dx >= 0.0:
        return a if dy >= 0.0 else 4.0 + a
    return 2.0 - a


@nb.njit(cache=True, inline="always")
def _cell(dx: float, dy: float, r: float, sec_scale: float, inv_bin: float, n_sec: int, n_bin: int) -> int:
    """The polar grid cell (sector * n_bin + range bin) of an offset (dx, dy) at range r from the grid's centre."""
    s = int(_pseudo_angle(dx, dy) * sec_scale)
    if s >= n_sec:
        s = n_sec - 1
    b = int(r * inv_bin)
    if b >= n_bin:
        b = n_bin - 1
    return s * n_bin + b


@nb.njit(cache=True)
def _ground_mask(
    xyz: np.ndarray,
    cx: float,
    cy: float,
    n_sec: int,
    bin_m: float,
    z0: float,
    tol: float,
    tol_per_m: float,
    max_slope: float,
    h_min: float,
    h_max: float,
    r_min: float,
    r_max: float,
    slope_base: float,
    max_gap: float,
    max_spread: float,
    tol0: float,
    s_lo: float,
    s_hi: float,
    keep: np.ndarray,
    height: np.ndarray,
    ground_z: np.ndarray,
) -> int:
    n = xyz.shape[0]
    n_bin = ground_z.shape[1]
    zmin = np.full(n_sec * n_bin, np.inf)
    zmax = np.full(n_sec * n_bin, -np.inf)
    gz = ground_z.reshape(-1)
    cell = np.empty(n, dtype=np.int32)
    inv_bin = 1.0 / bin_m
    sec_scale = n_sec / 4.0
    for i in range(n):
        dx = xyz[i, 0] - cx
        dy = xyz[i, 1] - cy
        r = np.sqrt(dx * dx + dy * dy)
        if r < r_min or r >= r_max:
            cell[i] = -1
            continue
        c = _cell(dx, dy, r, sec_scale, inv_bin, n_sec, n_bin)
        cell[i] = c
        z = xyz[i, 2]
        if z < zmin[c]:
            zmin[c] = z
        if z > zmax[c]:
            zmax[c] = z
    for s in range(n_sec):
        g = z0  # last ground cell's height and range
        rg = 0.0
        g_ref = z0  # the slope's anchor, at least slope_base_m behind
        r_ref = 0.0
        slope = 0.0
        for b in range(n_bin):
            r = (b + 0.5) * bin_m
            pred = g + slope * (r - rg)
            zm = zmin[s * n_bin + b]
            flat = zmax[s * n_bin + b] - zm <= max_spread
            allowed = tol + tol_per_m * min(r - rg, max_gap) if rg > 0.0 else tol0
            if flat and abs(zm - pred) <= allowed if rg == 0.0 else flat and zm <= pred + allowed:
                if r - r_ref >= slope_base:
                    slope = min(max((zm - g_ref) / (r - r_ref), -max_slope), max_slope)
                    g_ref = zm
                    r_ref = r
                g = zm
                rg = r
                ground_z[s, b] = zm
            else:
                ground_z[s, b] = pred
    tall = np.zeros(n_sec * n_bin, dtype=np.bool_)  # bins with returns between s_lo and s_hi: a structure
    for i in range(n):
        c = cell[i]
        if c < 0:
            height[i] = np.nan
            continue
        h = xyz[i, 2] - gz[c]
        height[i] = h
        if s_lo < h < s_hi:
            tall[c] = True
    n_keep = 0
    for i in range(n):
        c = cell[i]
        k = c >= 0 and height[i] > h_min and height[i] < h_max and not tall[c]
        keep[i] = k
        n_keep += k
    return n_keep


# the GroundParams floats _ground_mask takes, in its argument order (bin_m .. s_hi)
_MASK_PARAMS = (
    "bin_m ground_z0_m tolerance_m slope_change_per_m max_slope min_height_m max_height_m min_range_m max_range_m "
    "slope_base_m max_gap_m max_cell_spread_m first_tolerance_m structure_min_m structure_max_m"
).split()


def remove_ground(xyz: np.ndarray, params: GroundParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keep mask (N,) bool: obstacle points, height (N,) above the estimated ground (NaN out of range),
    ground_z (sectors, bins): the ground height estimate) of one revolution's points `xyz` (N, 3) in the
    body frame."""
    xyz = np.ascontiguousarray(xyz)
    n_bin = max(1, int(np.ceil(params.max_range_m / params.bin_m)))
    keep = np.empty(len(xyz), dtype=np.bool_)
    height = np.empty(len(xyz))
    ground_z = np.empty((params.n_sectors, n_bin))
    cx, cy = params.center_xy_m
    floats = (float(getattr(params, k)) for k in _MASK_PARAMS)
    _ground_mask(xyz, float(cx), float(cy), int(params.n_sectors), *floats, keep, height, ground_z)
    return keep, height, ground_z


@nb.njit(cache=True)
def _ground_at(xy, cx, cy, ground_z, bin_m, r_min, r_max, out):  # pragma: no cover - compiled
    n_sec, n_bin = ground_z.shape
    gz = ground_z.reshape(-1)
    for k in range(xy.shape[0]):
        dx = xy[k, 0] - cx
        dy = xy[k, 1] - cy
        r = np.sqrt(dx * dx + dy * dy)
        if r < r_min or r >= r_max:
            out[k] = np.nan
        else:
            out[k] = gz[_cell(dx, dy, r, n_sec / 4.0, 1.0 / bin_m, n_sec, n_bin)]


def ground_height_at(xy: np.ndarray, ground_z: np.ndarray, params: GroundParams) -> np.ndarray:
    """The ground estimate `ground_z` (remove_ground's) at body-frame positions `xy` (K, 2): the height of the road
    there, the ground line extrapolated under whatever stands on it (NaN outside the range limits); the cells
    are remove_ground's own (one cell function)."""
    xy = np.ascontiguousarray(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    out = np.empty(len(xy))
    cx, cy = params.center_xy_m
    _ground_at(xy, float(cx), float(cy), np.ascontiguousarray(ground_z), float(params.bin_m),
               float(params.min_range_m), float(params.max_range_m), out)  # fmt: skip
    return out
