"""One roof HDL-32E of a scenario vehicle, simulated revolution by revolution: ray-cast returns -> packets.

The head spins at 600 rpm from a random azimuth; packet k's first firing is at t_start + k * 552.96 us
(GPS time), its blocks 46.08 us apart (toolkit.lidar.hdl32e). Each block's sensor pose is the vehicle's
ground truth (200 Hz, toolkit.ford.scenario) interpolated at the block's time and composed with the
mount's extrinsics; each laser's origin moves on with the sensor's velocity to its own firing time.
A revolution is the run of packets whose first block azimuth lies in one turn (the scan boundary is the
azimuth wrap, as the driver's cut at 0 deg). The moving cars (the other vehicle, oncoming traffic) are
re-posed from their truth for each of SUB_BATCHES runs of whole packets (~12.5 ms) at the run's middle
time, and move at that velocity within it (so a turning or accelerating car is off its truth by under a
millimetre and 0.01 deg at any firing, not 1.6 deg and 1/2 a t^2 by the revolution's end); the culling is
once per revolution, with the moving cars' bounds grown by how far the re-posing moves them. Noise and
dropouts draw from the simulator's numpy Generator; memory is one revolution's arrays, whatever the duration.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from toolkit.ford import lidar_rig
from toolkit.ford.raycast import (
    GRAZING_COS,
    N_AZIMUTH_BINS,
    N_ELEVATION_BANDS,
    bin_primitives,
    block_poses,
    cast_blocks,
    ego_table,
)
from toolkit.ford.scenario import PERIOD_NS
from toolkit.ford.scene import (
    EGO_REFLECTIVITY,
    GROUND_REFLECTIVITY,
    Cars,
    Primitives,
    Scene,
    car_primitives,
    ego_primitives,
)
from toolkit.geometry import quat_to_matrix
from toolkit.lidar import hdl32e

CULL_RANGE_M = hdl32e.MAX_RANGE_M + 10.0
STATIC_REUSE_M = 25.0  # the static primitives in reach are re-selected when the sensor has moved this far
SUB_BATCHES = 8  # runs of whole packets per revolution, each with the moving cars re-posed at its middle time


@dataclass(frozen=True)
class Revolution:
    """One revolution of one sensor: its packets and what every ray hit (for tests and ground truth)."""

    index: int
    packets: np.ndarray  # (n, 1206) uint8
    t_first_ns: np.ndarray  # (n,) GPS time of each packet's first firing
    range_m: np.ndarray  # (n, 12, 32) float32 as encoded before quantization (0 = no return)
    hit: np.ndarray  # (n, 12, 32) int32: primitive index, or raycast.HIT_GROUND / HIT_EGO / HIT_NONE
    block_origin: np.ndarray  # (n*12, 3) sensor origin (NED) at each block's first firing
    block_rot: np.ndarray  # (n*12, 3, 3) world <- sensor at each block
    block_vel: np.ndarray  # (n*12, 3) sensor velocity (NED)
    primitives: Primitives  # the Primitives table `hit` indexes: the scene's static ones, then the moving cars'
    n_static: int  # hits >= n_static are on `cars[primitives.owner[hit]]`
    cars: Cars  # the moving cars of this revolution, posed at t_ref_ns (as `primitives`)
    t_ref_ns: int  # the revolution's first firing: `primitives` are posed then (the culling's pose)
    sub_start: np.ndarray  # (s+1,) first block of each sub-batch, then the block count
    sub_t_ref_ns: np.ndarray  # (s,) each sub-batch's middle time, at which its moving primitives are posed
    moving_center: np.ndarray  # (s, m, 3) the moving primitives' centres in each sub-batch (at sub_t_ref_ns)
    moving_axes: np.ndarray  # (s, m, 3, 3)
    moving_vel: np.ndarray  # (s, m, 3)


class LidarSimulator:
    """The revolutions of sensor `color` on vehicle `vehicle` (1 lead, 2 follower) of a scene."""

    def __init__(
        self,
        scene: Scene,
        vehicle: int,
        color: str,
        rng: np.random.Generator,
        rpm: float = hdl32e.DEFAULT_RPM,
        sigma_m: float = hdl32e.RANGE_NOISE_SIGMA_M,
        max_range_m: float = hdl32e.MAX_RANGE_M,
    ) -> None:
        self.scene = scene
        self.vehicle = vehicle
        self.mount = lidar_rig.MOUNTS[color]
        self.rng = rng
        self.rpm = rpm
        self.sigma_m = sigma_m
        self.max_range_m = max_range_m
        self.truth = scene.scenario.truth(vehicle)
        self._static_xy: np.ndarray | None = None
        self._static: Primitives | None = None
        self._max_rate = float(np.abs(self.truth.w_body).max())
        ext = self.mount.extrinsics()
        self.r_bs = quat_to_matrix(ext.rotation_xyzw)
        self.t_bs = ext.translation_m
        self.azimuth0_deg = float(rng.uniform(0.0, 360.0))
        self.t0_ns = int(self.truth.t_ns[0]) + int(rng.integers(0, 552_960))
        az = np.radians(np.arange(hdl32e.AZIMUTH_UNITS_PER_REV) * 0.01)
        self.cos_az, self.sin_az = np.cos(az), np.sin(az)
        self.cos_w, self.sin_w = np.cos(hdl32e.VERTICAL_ANGLE_RAD), np.sin(hdl32e.VERTICAL_ANGLE_RAD)
        self.laser_dt_s = np.ascontiguousarray(hdl32e.firing_offsets_us()[0] * 1e-6)
        ego = ego_primitives()
        self.ego_range = np.empty((hdl32e.AZIMUTH_UNITS_PER_REV, hdl32e.N_LASERS))
        ego_table(self.r_bs, self.t_bs, ego.center, ego.axes, ego.half, self.cos_w, self.sin_w, self.cos_az,
                  self.sin_az, self.ego_range)  # fmt: skip
        w = hdl32e.VERTICAL_ANGLE_RAD
        edges = np.linspace(w.min() - 1e-6, w.max() + 1e-6, N_ELEVATION_BANDS + 1)
        self.laser_band = np.clip(np.searchsorted(edges, w, side="right") - 1, 0, N_ELEVATION_BANDS - 1)
        self.band_lo, self.band_hi = edges[:-1], edges[1:]
        n_cells = N_AZIMUTH_BINS * N_ELEVATION_BANDS
        self._bin_start = np.zeros(n_cells + 1, np.int64)
        self._bin_items = np.zeros(1 << 15, np.int64)
        self._counts = np.zeros(n_cells, np.int64)
        self._units_per_packet = hdl32e.PACKET_DURATION_US * 1e-6 * rpm / 60.0 * hdl32e.AZIMUTH_UNITS_PER_REV

    def _static_near(self, xy: np.ndarray) -> Primitives:
        """The scene's static primitives that can be in range of a sensor within STATIC_REUSE_M of xy (cached)."""
        if self._static_xy is None or np.hypot(*(xy - self._static_xy)) > STATIC_REUSE_M:
            st = self.scene.static
            reach = np.hypot(*(st.center[:, :2] - xy).T) - st.bound
            keep = np.flatnonzero(reach <= CULL_RANGE_M + STATIC_REUSE_M)
            self._static = st.rows(keep)
            self._static_xy = np.array(xy, dtype=np.float64)
        return self._static

    def packet_range(self, t_start_ns: int, t_end_ns: int) -> range:
        """Packet indices whose firings all lie in [t_start, t_end] (and in the truth's span)."""
        t_lo = max(t_start_ns, int(self.truth.t_ns[0]))
        t_hi = min(t_end_ns, int(self.truth.t_ns[-1])) - 552_960
        k0 = max(0, math.ceil((t_lo - self.t0_ns) / 552_960))
        k1 = max(k0, math.floor((t_hi - self.t0_ns) / 552_960) + 1)
        return range(k0, k1)

    def revolution_bounds(self, t_start_ns: int, t_end_ns: int) -> list[tuple[int, int, int]]:
        """(revolution number, first packet, end packet) of each complete revolution inside the time span."""
        ks = self.packet_range(t_start_ns, t_end_ns)
        if len(ks) == 0:
            return []
        unwrapped = np.rint(self.azimuth0_deg * 100.0 + np.arange(ks.start, ks.stop) * self._units_per_packet)
        rev = (unwrapped // hdl32e.AZIMUTH_UNITS_PER_REV).astype(np.int64)
        cuts = np.flatnonzero(np.diff(rev)) + 1
        return [(int(rev[a]), ks.start + int(a), ks.start + int(b)) for a, b in itertools.pairwise(cuts)]

    def revolutions(self, t_start_ns: int, t_end_ns: int) -> Iterator[Revolution]:
        """Every complete revolution in the span, in order."""
        for number, k0, k1 in self.revolution_bounds(t_start_ns, t_end_ns):
            yield self.revolution(number, k0, k1)

    def revolution(self, number: int, k0: int, k1: int, ideal: bool = False) -> Revolution:
        """Packets k0..k1-1 cast and encoded. `ideal`: a frozen, noise-free snapshot (no sensor or car motion
        during the revolution, no range noise, no dropouts, solid foliage and glass), for independent checks."""
        n = k1 - k0
        sched = hdl32e.firing_schedule(self.t0_ns, self.azimuth0_deg, k0, n, self.rpm)
        t_block = (sched.t_first_ns[:, None] + np.rint(np.arange(12) * hdl32e.FIRING_CYCLE_US * 1e3)).reshape(-1)
        t_block = t_block.astype(np.int64)
        nb = len(t_block)
        origin, r_ws, vel = np.empty((nb, 3)), np.empty((nb, 3, 3)), np.empty((nb, 3))
        tr = self.truth
        block_poses(int(tr.t_ns[0]), float(PERIOD_NS), tr.p_ned, tr.q_ned, tr.v_body, tr.w_body, t_block, self.r_bs,
                    self.t_bs, origin, r_ws, vel)  # fmt: skip
        if ideal:
            vel[:] = 0.0
        t_ref = int(t_block[0])
        mid = len(t_block) // 2
        cars = self.scene.moving_cars(self.vehicle, t_ref, origin[mid, :2], CULL_RANGE_M)
        moving = car_primitives(cars, np.arange(len(cars)))
        static = self._static_near(origin[mid, :2])
        n_static = len(static)
        prims = Primitives.concat([static, moving])
        if ideal:
            prims = replace(prims, vel=np.zeros_like(prims.vel), hit_prob=np.ones(len(prims)),
                            extra_sigma=np.zeros(len(prims)))  # fmt: skip
        block_t = (t_block - t_ref) * 1e-9
        sub_start, sub_t, sub_center, sub_axes, sub_vel = self._sub_batches(
            t_block, block_t, sched.azimuth_cdeg.reshape(-1), origin[mid], r_ws[mid], cars, prims, n_static, ideal
        )
        # cull from the mid-revolution pose, each bounding sphere grown by how far the primitive can move relative
        # to a ray's origin between the mid pose and any firing: its velocity relative to the sensor's at mid over
        # the farther half of the revolution, plus the sensor's departure from that straight line and its motion
        # within a firing (a tight bound: a hit's distance stays >= near_key, its direction inside the cells)
        span_s = float(block_t[-1])
        centre_mid = prims.center + prims.vel * block_t[mid]
        rel_speed = np.linalg.norm(prims.vel - vel[mid], axis=1)
        dt_mid = block_t - block_t[mid]
        wobble = float(np.linalg.norm(origin - origin[mid] - vel[mid] * dt_mid[:, None], axis=1).max())
        wobble += float(np.linalg.norm(vel, axis=1).max()) * float(np.abs(self.laser_dt_s).max()) + 0.05
        bound = prims.bound + rel_speed * float(np.abs(dt_mid).max()) + wobble
        # the re-posed moving cars leave the revolution's straight lines by at most their departure at a
        # sub-batch's ends (both paths are linear within a sub-batch): grow their bounds by that
        bound[n_static:] += _departure(t_block, block_t, sub_start, sub_t, sub_center, sub_vel, prims, n_static)
        yaw_margin = self._max_rate * span_s + 0.01
        near_key = np.linalg.norm(centre_mid - origin[mid], axis=1) - bound
        order = np.argsort(near_key, kind="stable")
        while True:
            need = bin_primitives(origin[mid], r_ws[mid], centre_mid, bound, order, CULL_RANGE_M, yaw_margin,
                                  self.band_lo, self.band_hi, self._bin_start, self._bin_items,
                                  self._counts)  # fmt: skip
            if need <= len(self._bin_items):
                break
            self._bin_items = np.zeros(2 * need, np.int64)
        gauss = self.rng.standard_normal((nb, hdl32e.N_LASERS), dtype=np.float32)
        bits = self.rng.integers(0, 1 << 32, size=(nb, hdl32e.N_LASERS), dtype=np.uint32)
        kinds = (np.float32, np.uint16, np.uint8, np.int32)
        out_range, out_units, out_int, out_hit = (np.empty((nb, hdl32e.N_LASERS), k) for k in kinds)
        g = self.scene.ground
        azimuth = sched.azimuth_cdeg.reshape(-1).astype(np.int64)
        prev, has_prev = np.zeros((hdl32e.N_LASERS, 5)), np.zeros(hdl32e.N_LASERS, np.bool_)  # carried across calls
        # one kernel call: the moving rows are swapped in at each sub-batch's first block, and each block's time
        # counts from its sub-batch's reference time
        sub_of = np.repeat(np.arange(len(sub_t)), np.diff(sub_start))
        cast_blocks(
            origin, vel, r_ws, azimuth, (t_block - np.asarray(sub_t)[sub_of]) * 1e-9, self.laser_dt_s,
            self.laser_band, N_ELEVATION_BANDS, self.cos_w, self.sin_w, self.cos_az, self.sin_az,
            self.ego_range, EGO_REFLECTIVITY,
            g.down_m, g.cls, g.x0_m, g.y0_m, 1.0 / g.cell_m, GROUND_REFLECTIVITY,
            prims.kind, prims.center, prims.vel, prims.axes, prims.half, prims.bound, near_key, prims.refl,
            prims.hit_prob, prims.extra_sigma, self._bin_start, self._bin_items, gauss, bits,
            self.max_range_m, 0.0 if ideal else self.sigma_m, 0.0 if ideal else GRAZING_COS, out_range,
            out_units, out_int, out_hit, prev, has_prev, np.asarray(sub_start, np.int64),
            np.ascontiguousarray(sub_center), np.ascontiguousarray(sub_axes), np.ascontiguousarray(sub_vel),
        )  # fmt: skip
        shape = (n, hdl32e.BLOCKS_PER_PACKET, hdl32e.N_LASERS)
        packets = hdl32e.encode_packets(sched.azimuth_cdeg, None, out_int.reshape(shape),
                                        hdl32e.timestamp_us_past_hour(sched.t_first_ns),
                                        units=out_units.reshape(shape))  # fmt: skip
        return Revolution(
            index=number,
            packets=packets,
            t_first_ns=sched.t_first_ns,
            range_m=out_range.reshape(shape),
            hit=out_hit.reshape(shape),
            block_origin=origin,
            block_rot=r_ws,
            block_vel=vel,
            primitives=prims,
            n_static=len(static),
            cars=cars,
            t_ref_ns=t_ref,
            sub_start=sub_start,
            sub_t_ref_ns=sub_t,
            moving_center=sub_center,
            moving_axes=sub_axes,
            moving_vel=sub_vel,
        )

    def _sub_batches(self, t_block, block_t, block_az, origin, r_ws, cars, prims, n_static, ideal):
        """Block bounds (whole packets), middle times and the moving primitives' centre, axes and velocity of each
        sub-batch: the same cars re-posed from their truth. The grid of SUB_BATCHES is shifted so that the other
        scenario vehicle's centre is swept in the middle of one (its own heading then within its sweep's few ms:
        < 0.05 deg at 20 deg/s, where a sub-batch's ends are 0.13 deg off). `ideal`: one batch, frozen."""
        nb = len(t_block)
        n = nb // hdl32e.BLOCKS_PER_PACKET
        if ideal or n < 2:
            m = prims
            sub_start = np.array([0, nb], np.int64)
            return (sub_start, t_block[:1].copy(), m.center[None, n_static:], m.axes[None, n_static:],
                    m.vel[None, n_static:])  # fmt: skip
        length = n / SUB_BATCHES
        centre = 0.5 * n
        other = np.flatnonzero(np.asarray(cars.ids) == f"V{3 - self.vehicle}")
        if len(other):
            mid = nb // 2
            u = r_ws.T @ (cars.center[other[0]] + cars.vel[other[0]] * block_t[mid] - origin)
            az = math.degrees(math.atan2(-u[1], u[0])) * 100.0 % hdl32e.AZIMUTH_UNITS_PER_REV
            gap = np.abs((block_az.astype(np.float64) - az + 18000.0) % 36000.0 - 18000.0)
            centre = int(np.argmin(gap)) // hdl32e.BLOCKS_PER_PACKET + 0.5
        edges = np.rint(centre - length / 2 + length * np.arange(-SUB_BATCHES - 1, SUB_BATCHES + 2))
        edges = np.unique(np.clip(np.concatenate([[0.0, n], edges]), 0, n)).astype(np.int64)
        sub_start = hdl32e.BLOCKS_PER_PACKET * edges
        sub_start[-1] = nb
        sub_t = (t_block[sub_start[:-1]] + t_block[sub_start[1:] - 1]) // 2
        n_sub, m = len(sub_t), len(cars)
        posed = car_primitives(self.scene.moving_cars_at(self.vehicle, sub_t, cars), np.tile(np.arange(m), n_sub))

        def per_sub(a: np.ndarray) -> np.ndarray:  # rows [lower bodies of all, cabins of all] -> (n_sub, 2m, ...)
            lower, cabin = a[: n_sub * m], a[n_sub * m :]
            shape = (n_sub, m, *a.shape[1:])
            return np.concatenate([lower.reshape(shape), cabin.reshape(shape)], axis=1)

        return sub_start, sub_t, per_sub(posed.center), per_sub(posed.axes), per_sub(posed.vel)


def _departure(t_block, block_t, sub_start, sub_t, sub_center, sub_vel, prims, n_static) -> np.ndarray:
    """(m,) the farthest each moving primitive's sub-batch path (centre + vel * (t - sub_t)) gets from the
    revolution's straight line (centre + vel * block_t) at any block: at a sub-batch's first or last block."""
    ends = np.stack([sub_start[:-1], sub_start[1:] - 1], axis=1)  # (s, 2)
    dt_sub = (t_block[ends] - sub_t[:, None]) * 1e-9  # (s, 2)
    path = sub_center[:, None] + sub_vel[:, None] * dt_sub[:, :, None, None]  # (s, 2, m, 3)
    line = prims.center[n_static:] + prims.vel[n_static:] * block_t[ends][:, :, None, None]
    dev = np.linalg.norm(path - line, axis=-1)  # (s, 2, m)
    return dev.max(axis=(0, 1)) + 1e-6 if dev.size else np.zeros(len(prims) - n_static)
