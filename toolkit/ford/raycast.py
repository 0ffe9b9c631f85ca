"""The compiled LiDAR ray caster: one call casts every firing of a run of HDL-32E blocks into the scene.

Rays (all in the NED world frame): laser j of block b leaves the sensor origin at its firing time,
o = o_b + v_b dt_j, along R_b (cos w_j cos a_b, -cos w_j sin a_b, sin w_j) (toolkit.lidar.hdl32e's geometry),
where the block pose (o_b, R_b) and sensor velocity v_b are the ground truth interpolated at the block's
first firing. The nearest hit wins among: the own vehicle (a per-sensor table by azimuth and laser, in the
body frame, so the roof occludes and is later masked by the 3 m minimum range), the primitives (oriented
boxes, vertical cylinders, spheres; moving ones translate with their velocity during the run), and the
ground (a bilinear height grid, hit by Newton steps from the local tangent plane). Primitives are culled
per block by azimuth bins (built per run by `bin_primitives`) and per ray by their bounding sphere.

A hit becomes a return with probability min(1, cos(incidence) / grazing_cos) (GRAZING_COS) (dropouts at grazing angles)
times the primitive's hit probability (foliage, glass), and only within the maximum range; its range gets
Gaussian noise (sigma plus the primitive's extra sigma) and its intensity is the surface's reflectivity
scaled by (0.35 + 0.65 cos(incidence)) with a little jitter. Everything is compiled with numba (cache=True;
the per-ray helpers inlined into the kernel at numba's IR level, ~6 % faster than calls) and allocation-free
inside the loops (per call it allocates only per-laser state and the primitives' culling rows);
the caller owns every other array. Hot-loop indices are unsigned where numba would otherwise emit negative-index
wraparound code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from toolkit.lidar.hdl32e import DISTANCE_RESOLUTION_M

KIND_BOX = 0
KIND_CYLINDER = 1
KIND_SPHERE = 2

HIT_NONE = -3
HIT_EGO = -2
HIT_GROUND = -1

GRAZING_COS = 0.06  # below ~86.6 deg of incidence the return probability falls linearly to 0
GROUND_TOLERANCE_M = 2e-3  # Newton stops within 2 mm (vertically) of the ground, a tenth of the range noise
N_AZIMUTH_BINS = 720
N_ELEVATION_BANDS = 8
_INF = np.inf


@njit(cache=True, nogil=True, inline="always")
def _box_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, a, hx, hy, hz):
    """Entry distance and cos(incidence) of a ray into an oriented box (axes = columns of a); inf if none."""
    px, py, pz = ox - cx, oy - cy, oz - cz
    tmin = -_INF
    tmax = _INF
    cosi = 0.0
    for i in range(3):  # the slab of each box axis (unrolled by the compiler)
        h = (hx, hy, hz)[i]
        o = a[0, i] * px + a[1, i] * py + a[2, i] * pz
        d = a[0, i] * dx + a[1, i] * dy + a[2, i] * dz
        if abs(d) < 1e-12:
            if abs(o) > h:
                return _INF, 0.0
        else:
            inv = 1.0 / d
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > tmin:
                tmin = t1
                cosi = abs(d)
            if t2 < tmax:
                tmax = t2
    if tmax < tmin or tmin <= 0.0:
        return _INF, 0.0
    return tmin, cosi


@njit(cache=True, nogil=True, inline="always")
def _cylinder_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, r, hz):
    """Entry distance and cos(incidence) of a ray into a vertical (world z) cylinder's side; inf if none."""
    px, py = ox - cx, oy - cy
    a = dx * dx + dy * dy
    if a < 1e-12:
        return _INF, 0.0
    b = px * dx + py * dy
    c = px * px + py * py - r * r
    disc = b * b - a * c
    if disc < 0.0:
        return _INF, 0.0
    t = (-b - math.sqrt(disc)) / a
    if t <= 0.0:
        return _INF, 0.0
    z = oz + t * dz - cz
    if abs(z) > hz:
        return _INF, 0.0
    return t, abs((px + t * dx) * dx + (py + t * dy) * dy) / r


@njit(cache=True, nogil=True, inline="always")
def _sphere_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, r):
    """Entry distance and cos(incidence) of a ray into a sphere; inf if none."""
    px, py, pz = ox - cx, oy - cy, oz - cz
    b = px * dx + py * dy + pz * dz
    c = px * px + py * py + pz * pz - r * r
    disc = b * b - c
    if disc < 0.0:
        return _INF, 0.0
    t = -b - math.sqrt(disc)
    if t <= 0.0:
        return _INF, 0.0
    return t, abs((px + t * dx) * dx + (py + t * dy) * dy + (pz + t * dz) * dz) / r


@njit(cache=True, nogil=True, inline="always")
def _ground_at(x, y, flat, nx, ny, x0, y0, inv_cell):
    """Bilinear ground (down coordinate) and its gradient at world (x, y); the grid's edge extends outward.
    `flat` is the (ny, nx) height grid flattened (down[j, i] at j * nx + i), indexed unsigned: numba then emits
    no negative-index wraparound for the four loads (with the culling rows below, ~9 % of the kernel's time)."""
    fx = min(max((x - x0) * inv_cell, 0.0), nx - 1.000001)
    fy = min(max((y - y0) * inv_cell, 0.0), ny - 1.000001)
    i = int(fx)
    j = int(fy)
    u = fx - i
    v = fy - j
    # down[j, i]: row j along y (east), column i along x (north)
    o = np.uint64(j * nx + i)
    h00 = flat[o]
    h10 = flat[o + np.uint64(1)]
    h01 = flat[o + np.uint64(nx)]
    h11 = flat[o + np.uint64(nx + 1)]
    a = h00 + (h10 - h00) * u
    b = h01 + (h11 - h01) * u
    h = a + (b - a) * v
    gx = ((h10 - h00) * (1.0 - v) + (h11 - h01) * v) * inv_cell
    gy = (b - a) * inv_cell
    return h, gx, gy


@njit(cache=True, nogil=True, inline="always")
def _ground_hit(ox, oy, oz, dx, dy, dz, t_limit, h0, gx0, gy0, flat, nx, ny, x0, y0, inv_cell):
    """Distance along the ray to the height grid, and the ground and its gradient there: Newton steps from the
    tangent plane that has height h0 at the origin (x, y) and gradient (gx0, gy0). (cos(incidence) is
    _ground_cos, taken only for the rays the ground ends up returning.)"""
    h, gx, gy = h0, gx0, gy0
    t = 0.0
    f = oz - h  # < 0: above the ground (NED down)
    for _ in range(8):
        fp = dz - gx * dx - gy * dy
        if fp <= 1e-6:
            return _INF, 0.0, 0.0, 0.0
        t -= f / fp
        if t <= 0.0:
            return _INF, 0.0, 0.0, 0.0
        if t > t_limit:  # past the limit: a hit within it only if the ray is below the ground there
            t = t_limit
            h, gx, gy = _ground_at(ox + t * dx, oy + t * dy, flat, nx, ny, x0, y0, inv_cell)
            f = oz + t * dz - h
            if f < 0.0:
                return _INF, 0.0, 0.0, 0.0
            continue
        h, gx, gy = _ground_at(ox + t * dx, oy + t * dy, flat, nx, ny, x0, y0, inv_cell)
        f = oz + t * dz - h
        if abs(f) < GROUND_TOLERANCE_M:
            return t, h, gx, gy
    return _INF, 0.0, 0.0, 0.0


@njit(cache=True, nogil=True, inline="always")
def _ground_cos(dx, dy, dz, gx, gy):
    """cos(incidence) of a ray on the ground whose gradient is (gx, gy) where it hits."""
    return abs(dz - gx * dx - gy * dy) / math.sqrt(1.0 + gx * gx + gy * gy)


@njit(cache=True, nogil=True)
def bin_primitives(
    origin, r_ws, center, bound, order, max_range_m, margin_rad, band_lo, band_hi, bin_start, bin_items, counts
) -> int:
    """Cells (azimuth bin x elevation band, sensor frame at `origin`, rotation world <- sensor `r_ws`) of the
    primitives in range, as CSR: cell = azimuth bin * n_bands + band; band b spans [band_lo[b], band_hi[b]] rad.
    Primitives enter each cell in the given `order` (the caller sorts them by their nearest possible range).

    Returns the number of items needed (if larger than bin_items, nothing usable was written: grow and retry).
    """
    n_bands = band_lo.shape[0]
    n_cells = bin_start.shape[0] - 1
    nb = n_cells // n_bands
    for i in range(n_cells):
        counts[i] = 0
    two_pi = 2.0 * math.pi
    need = 0
    for pass_ in range(2):
        if pass_ == 1:
            if need > bin_items.shape[0]:
                return need
            bin_start[0] = 0
            for i in range(n_cells):
                bin_start[i + 1] = bin_start[i] + counts[i]
                counts[i] = 0
        for kk in range(order.shape[0]):
            k = order[kk]
            ux = center[k, 0] - origin[0]
            uy = center[k, 1] - origin[1]
            uz = center[k, 2] - origin[2]
            dist = math.sqrt(ux * ux + uy * uy + uz * uz)
            r = bound[k]
            if dist - r > max_range_m:
                continue
            # into the sensor frame: s = R^T u
            sx = r_ws[0, 0] * ux + r_ws[1, 0] * uy + r_ws[2, 0] * uz
            sy = r_ws[0, 1] * ux + r_ws[1, 1] * uy + r_ws[2, 1] * uz
            sz = r_ws[0, 2] * ux + r_ws[1, 2] * uy + r_ws[2, 2] * uz
            horiz = math.sqrt(sx * sx + sy * sy)
            lo, hi = 0, nb - 1
            e_lo, e_hi = -10.0, 10.0
            if dist > r + 0.05:
                ang = math.asin(min(1.0, r / dist)) + margin_rad
                el = math.atan2(sz, horiz)
                e_lo, e_hi = el - ang, el + ang
                if horiz > r + 0.5:
                    half = math.asin(min(1.0, r / horiz)) + margin_rad
                    if half < math.pi:
                        az = math.atan2(-sy, sx)
                        if az < 0.0:
                            az += two_pi
                        lo = math.floor((az - half) / two_pi * nb)
                        hi = math.floor((az + half) / two_pi * nb)
                        if hi - lo >= nb - 1:
                            lo, hi = 0, nb - 1
            for band in range(n_bands):
                if band_hi[band] < e_lo or band_lo[band] > e_hi:
                    continue
                for ib in range(lo, hi + 1):
                    i = (ib % nb) * n_bands + band
                    if pass_ == 0:
                        counts[i] += 1
                        need += 1
                    else:
                        bin_items[bin_start[i] + counts[i]] = k
                        counts[i] += 1
    return need


@njit(cache=True, nogil=True)
def ego_table(r_bs, t_bs, box_center, box_axes, box_half, cos_w, sin_w, cos_az, sin_az, out):
    """(36000, 32) range to the own vehicle's boxes (body frame) of each azimuth unit and laser; inf if none."""
    n_az = out.shape[0]
    for ia in range(n_az):
        ca, sa = cos_az[ia], sin_az[ia]
        for j in range(out.shape[1]):
            sx, sy, sz = cos_w[j] * ca, -cos_w[j] * sa, sin_w[j]
            dx = r_bs[0, 0] * sx + r_bs[0, 1] * sy + r_bs[0, 2] * sz
            dy = r_bs[1, 0] * sx + r_bs[1, 1] * sy + r_bs[1, 2] * sz
            dz = r_bs[2, 0] * sx + r_bs[2, 1] * sy + r_bs[2, 2] * sz
            best = _INF
            for k in range(box_center.shape[0]):
                t, _ = _box_hit(
                    t_bs[0], t_bs[1], t_bs[2], dx, dy, dz,
                    box_center[k, 0], box_center[k, 1], box_center[k, 2],
                    box_axes[k], box_half[k, 0], box_half[k, 1], box_half[k, 2],
                )  # fmt: skip
                if t < best:
                    best = t
            out[ia, j] = best


@njit(cache=True, nogil=True)
def block_poses(t0_ns, period_ns, p, q, v_body, w_body, t_ns, r_bs, t_bs, out_origin, out_rot, out_vel):
    """Sensor origin, world <- sensor rotation and velocity at times t_ns from a regularly sampled body truth
    (positions p, quaternions q (x, y, z, w), FRD body velocity and rate): linear in position, velocity and
    rate, normalized linear in the quaternion (over 5 ms the difference to slerp is below 1e-9 rad)."""
    n_truth = p.shape[0]
    for b in range(t_ns.shape[0]):
        f = (t_ns[b] - t0_ns) / period_ns
        i = min(max(math.floor(f), 0), n_truth - 2)
        a = min(max(f - i, 0.0), 1.0)
        s = (
            1.0
            if q[i, 0] * q[i + 1, 0] + q[i, 1] * q[i + 1, 1] + q[i, 2] * q[i + 1, 2] + q[i, 3] * q[i + 1, 3] >= 0
            else -1.0
        )
        x = q[i, 0] + a * (s * q[i + 1, 0] - q[i, 0])
        y = q[i, 1] + a * (s * q[i + 1, 1] - q[i, 1])
        z = q[i, 2] + a * (s * q[i + 1, 2] - q[i, 2])
        w = q[i, 3] + a * (s * q[i + 1, 3] - q[i, 3])
        nrm = 1.0 / math.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x * nrm, y * nrm, z * nrm, w * nrm
        r00 = 1 - 2 * (y * y + z * z)
        r01 = 2 * (x * y - z * w)
        r02 = 2 * (x * z + y * w)
        r10 = 2 * (x * y + z * w)
        r11 = 1 - 2 * (x * x + z * z)
        r12 = 2 * (y * z - x * w)
        r20 = 2 * (x * z - y * w)
        r21 = 2 * (y * z + x * w)
        r22 = 1 - 2 * (x * x + y * y)
        # velocity of the sensor point in the body: v + w x t_bs
        wx = w_body[i, 0] + a * (w_body[i + 1, 0] - w_body[i, 0])
        wy = w_body[i, 1] + a * (w_body[i + 1, 1] - w_body[i, 1])
        wz = w_body[i, 2] + a * (w_body[i + 1, 2] - w_body[i, 2])
        vx = v_body[i, 0] + a * (v_body[i + 1, 0] - v_body[i, 0]) + wy * t_bs[2] - wz * t_bs[1]
        vy = v_body[i, 1] + a * (v_body[i + 1, 1] - v_body[i, 1]) + wz * t_bs[0] - wx * t_bs[2]
        vz = v_body[i, 2] + a * (v_body[i + 1, 2] - v_body[i, 2]) + wx * t_bs[1] - wy * t_bs[0]
        for k in range(3):
            out_origin[b, k] = p[i, k] + a * (p[i + 1, k] - p[i, k])
        out_origin[b, 0] += r00 * t_bs[0] + r01 * t_bs[1] + r02 * t_bs[2]
        out_origin[b, 1] += r10 * t_bs[0] + r11 * t_bs[1] + r12 * t_bs[2]
        out_origin[b, 2] += r20 * t_bs[0] + r21 * t_bs[1] + r22 * t_bs[2]
        out_vel[b, 0] = r00 * vx + r01 * vy + r02 * vz
        out_vel[b, 1] = r10 * vx + r11 * vy + r12 * vz
        out_vel[b, 2] = r20 * vx + r21 * vy + r22 * vz
        for c in range(3):
            out_rot[b, 0, c] = r00 * r_bs[0, c] + r01 * r_bs[1, c] + r02 * r_bs[2, c]
            out_rot[b, 1, c] = r10 * r_bs[0, c] + r11 * r_bs[1, c] + r12 * r_bs[2, c]
            out_rot[b, 2, c] = r20 * r_bs[0, c] + r21 * r_bs[1, c] + r22 * r_bs[2, c]


@njit(cache=True, nogil=True)
def cast_blocks(
    block_origin,
    block_vel,
    block_r,
    block_az,
    block_t,
    laser_dt,
    laser_band,
    n_bands,
    cos_w,
    sin_w,
    cos_az,
    sin_az,
    ego_range,
    ego_refl,
    down,
    ground_cls,
    x0,
    y0,
    inv_cell,
    cls_refl,
    kind,
    center,
    vel,
    axes,
    half,
    bound,
    near_key,
    refl,
    hit_prob,
    extra_sigma,
    bin_start,
    bin_items,
    gauss,
    bits,
    max_range_m,
    sigma_m,
    grazing_cos,
    out_range,
    out_units,
    out_intensity,
    out_hit,
    prev,
    has_prev,
    sub_start,
    sub_center,
    sub_axes,
    sub_vel,
):
    """Cast the 32 rays of each block; write range (m, 0 = no return), its packet units (2 mm, rounded to the
    nearest; 0 = no return), intensity and what was hit.

    near_key[k]: a lower bound of any hit distance on primitive k during the run (the cells are sorted by it).
    A primitive's centre during block b is center + vel * block_t[b] (block_t: s after the run's reference time).
    `prev` (32, 5) / `has_prev` (32,) bool: each laser's last ground hit, carried from call to call (the caller
    zeroes has_prev before a run's first call), so a run cast in several calls is cast as in one.
    The last M primitives move: from block sub_start[i] on (sub_start: S + 1 block indices), their centres,
    axes and velocities are sub_center[i], sub_axes[i], sub_vel[i] ((S, M, 3), (S, M, 3, 3), (S, M, 3)), and
    block_t counts from the time those hold; M = 0 (empty sub arrays) keeps center, axes, vel throughout.
    `bits` (nb, 32) uint32 random words: high 16 bits decide the return, low 16 bits porous pass-through,
    bits 8..15 jitter the intensity. `gauss` (nb, 32) standard normals for the range noise.
    """
    nb = block_az.shape[0]
    n_lasers = cos_w.shape[0]
    # each laser's last ground hit (x, y, height, gradient): the tangent plane there starts the next block's
    # Newton steps for the same laser (a few centimetres away), one grid evaluation instead of two or three
    n_bins = (bin_start.shape[0] - 1) // n_bands
    t_limit = max_range_m + 5.0
    ny, nx = ground_cls.shape
    # each primitive's culling data in one 64-byte row (centre, velocity, bounding radius, near key), read with
    # unsigned indices in the candidate loop, the kernel's hottest: no wraparound selects, one cache line
    n_prim = kind.shape[0]
    pk = np.empty(n_prim * 8)
    for k in range(n_prim):
        for c in range(3):
            pk[8 * k + c] = center[k, c]
            pk[8 * k + 3 + c] = vel[k, c]
        pk[8 * k + 6] = bound[k]
        pk[8 * k + 7] = near_key[k]
    ax = axes.copy()
    n_moving = sub_center.shape[1]
    n_fixed = n_prim - n_moving
    sub = -1
    u8 = np.uint64(8)
    gny, gnx = down.shape
    gflat = down.reshape(-1)
    # each laser's outcome in the current block: distance, hit, cos(incidence), reflectivity, extra range sigma
    l_best = np.empty(n_lasers)
    l_hit = np.empty(n_lasers, np.int64)
    l_cos = np.empty(n_lasers)
    l_refl = np.empty(n_lasers)
    l_extra = np.empty(n_lasers)
    grazing = grazing_cos > 0.0
    grazing_div = grazing_cos if grazing else 1.0
    for b in range(nb):
        while n_moving > 0 and sub + 1 < sub_start.shape[0] - 1 and b >= sub_start[sub + 1]:
            sub += 1  # the moving primitives re-posed for this run of blocks
            for m in range(n_moving):
                k = n_fixed + m
                for c in range(3):
                    pk[8 * k + c] = sub_center[sub, m, c]
                    pk[8 * k + 3 + c] = sub_vel[sub, m, c]
                    for e in range(3):
                        ax[k, c, e] = sub_axes[sub, m, c, e]
        ia = block_az[b]
        ca, sa = cos_az[ia], sin_az[ia]
        r = block_r[b]
        tb = block_t[b]
        cell0 = (ia * n_bins // 36000) * n_bands
        h0, gx0, gy0 = _ground_at(block_origin[b, 0], block_origin[b, 1], gflat, gnx, gny, x0, y0, inv_cell)
        # the block's pose as scalars: read once, not per laser (stores to the outputs could alias them; ~3 %)
        r00, r01, r02 = r[0, 0], r[0, 1], r[0, 2]
        r10, r11, r12 = r[1, 0], r[1, 1], r[1, 2]
        r20, r21, r22 = r[2, 0], r[2, 1], r[2, 2]
        bx, by, bz = block_origin[b, 0], block_origin[b, 1], block_origin[b, 2]
        vx, vy, vz = block_vel[b, 0], block_vel[b, 1], block_vel[b, 2]
        for j in range(n_lasers):
            best = ego_range[ia, j]
            if best < _INF:  # the own vehicle (its table): no ray to set up, nothing else to look for
                l_best[j] = best
                l_hit[j] = HIT_EGO
                l_cos[j] = 1.0
                l_refl[j] = ego_refl
                l_extra[j] = 0.0
                continue
            sx, sy, sz = cos_w[j] * ca, -cos_w[j] * sa, sin_w[j]
            dx = r00 * sx + r01 * sy + r02 * sz
            dy = r10 * sx + r11 * sy + r12 * sz
            dz = r20 * sx + r21 * sy + r22 * sz
            dt = laser_dt[j]
            ox = bx + vx * dt
            oy = by + vy * dt
            oz = bz + vz * dt
            u_por = (bits[b, j] & 0xFFFF) * (1.0 / 65536.0)
            hit = HIT_NONE
            cosi = 1.0
            reflect = ego_refl
            extra = 0.0
            if has_prev[j]:
                pgx, pgy = prev[j, 3], prev[j, 4]
                ph = prev[j, 2] + pgx * (ox - prev[j, 0]) + pgy * (oy - prev[j, 1])
            else:
                ph, pgx, pgy = h0, gx0, gy0
            tg, gh, ggx, ggy = _ground_hit(
                ox, oy, oz, dx, dy, dz, t_limit, ph, pgx, pgy, gflat, gnx, gny, x0, y0, inv_cell
            )
            if tg < _INF:
                has_prev[j] = True
                prev[j, 0] = ox + tg * dx
                prev[j, 1] = oy + tg * dy
                prev[j, 2] = gh
                prev[j, 3] = ggx
                prev[j, 4] = ggy
            else:
                has_prev[j] = False
            if tg < best:
                best = tg
                hit = HIT_GROUND
            cell = cell0 + laser_band[j]
            for q in range(np.uint64(bin_start[cell]), np.uint64(bin_start[cell + 1])):
                k = np.uint64(bin_items[q])
                k8 = k * u8
                if pk[k8 + np.uint64(7)] > best:
                    break  # the cell is sorted by near_key: nothing further can be nearer
                cx = pk[k8] + pk[k8 + np.uint64(3)] * tb
                cy = pk[k8 + np.uint64(1)] + pk[k8 + np.uint64(4)] * tb
                cz = pk[k8 + np.uint64(2)] + pk[k8 + np.uint64(5)] * tb
                ux, uy, uz = cx - ox, cy - oy, cz - oz
                tc = ux * dx + uy * dy + uz * dz
                rb = pk[k8 + np.uint64(6)]
                if tc < -rb or tc - rb > best:
                    continue
                if ux * ux + uy * uy + uz * uz - tc * tc > rb * rb:
                    continue
                if kind[k] == KIND_BOX:
                    t, ci = _box_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, ax[k], half[k, 0], half[k, 1], half[k, 2])
                elif kind[k] == KIND_CYLINDER:
                    t, ci = _cylinder_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, half[k, 0], half[k, 2])
                else:
                    t, ci = _sphere_hit(ox, oy, oz, dx, dy, dz, cx, cy, cz, half[k, 0])
                if t < best:
                    if hit_prob[k] < 1.0 and u_por >= hit_prob[k]:
                        continue
                    best = t
                    cosi = ci
                    hit = np.int64(k)
            if hit == HIT_GROUND:
                cosi = _ground_cos(dx, dy, dz, prev[j, 3], prev[j, 4])  # the gradient at this hit
                gx = ox + best * dx
                gy = oy + best * dy
                ci_ = min(max(int((gx - x0) * inv_cell + 0.5), 0), nx - 1)
                cj_ = min(max(int((gy - y0) * inv_cell + 0.5), 0), ny - 1)
                reflect = cls_refl[ground_cls[cj_, ci_]]
            elif hit >= 0:
                reflect = refl[hit]
                extra = extra_sigma[hit]
            l_best[j] = best
            l_hit[j] = hit
            l_cos[j] = cosi
            l_refl[j] = reflect
            l_extra[j] = extra
        # the block's returns, without branches (selects; ~3 % faster than the per-ray early exits)
        for j in range(n_lasers):
            best = l_best[j]
            hit = l_hit[j]
            cosi = l_cos[j]
            word = bits[b, j]
            u_ret = (word >> 16) * (1.0 / 65536.0)
            p = cosi / grazing_div if grazing else 1.0
            drop = (hit == HIT_NONE) | (best > max_range_m) | ((hit != HIT_EGO) & (p < 1.0) & (u_ret >= p))
            rng_m = best + (sigma_m + l_extra[j]) * gauss[b, j]
            rng_m = 0.0 if rng_m < 0.0 else rng_m
            rng_m = 0.0 if drop else rng_m
            u = math.floor(rng_m * (1.0 / DISTANCE_RESOLUTION_M) + 0.5)
            u = u if u <= 65535.0 else 0.0
            level = l_refl[j] * (0.35 + 0.65 * cosi) + (((word >> 8) & 0xFF) * (1.0 / 256.0) - 0.5) * 4.0
            level = 0.0 if drop else min(255.0, max(0.0, level))
            out_hit[b, j] = HIT_NONE if drop else hit
            out_range[b, j] = rng_m
            out_units[b, j] = np.uint16(u)
            out_intensity[b, j] = np.uint8(level)
