"""The world around the synthetic route, as the roof LiDARs see it, consistent with the scenario's poses.

Built from the lead vehicle's path (it drives the centre of the right lane; NED world, metres):
- road: two 3.6 m lanes about a centre line 1.8 m left of the lead's path, parking lanes at +-4.8 m,
  curbs at +-6 m, sidewalks to +-9 m, then lots/grass; the ground is a 2 m height grid whose height is
  the road surface (0.30 m below the vehicles' body origin, toolkit.ford.lidar_rig) at the nearest
  centre-line point, so the vehicles ride exactly on it; ground classes set the reflectivity;
- buildings: boxes set back 11-16 m from the centre line on both sides, with gaps (the facades);
- street lights (8 m poles, 7 m out), trees (a trunk cylinder and a porous crown sphere);
- parked cars in the parking lanes, and oncoming traffic in the left lane; some of both have the
  lead vehicle's size (a Ford Fusion, 4.87 x 1.85 x 1.48 m); their density is a knob (`distractors`);
- the two scenario vehicles themselves. Every car is a lower body box and an inset cabin box (glass:
  dark, and porous), not a single cuboid.
Objects are placed only where they stay clear of every stretch of road (the route may pass a place twice).
All randomness comes from a numpy Generator seeded from the scenario's seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Self

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from toolkit.errors import ConfigError
from toolkit.ford import lidar_rig
from toolkit.ford.raycast import KIND_BOX, KIND_CYLINDER, KIND_SPHERE
from toolkit.ford.scenario import Scenario
from toolkit.geometry import quat_to_matrix

LANE_WIDTH_M = 3.6
CENTRE_OFFSET_M = -LANE_WIDTH_M / 2  # the road's centre line, left of the lead's path (FRD y < 0)
PARKING_OFFSET_M = 4.8
CURB_OFFSET_M = 6.0
SIDEWALK_OFFSET_M = 9.0
ONCOMING_OFFSET_M = -LANE_WIDTH_M / 2  # from the centre line
GRID_CELL_M = 2.0
GRID_MARGIN_M = 170.0
CAR_CLEARANCE_M = 0.15
LOWER_BODY_FRACTION = 0.64  # top of the lower body / height
PATH_TABLE_STEP_M = 0.25  # the lead's path tabulated for the traffic (chord error < 1 mm)
# buildings are cut into boxes of at most this size (tighter bounding spheres for the ray caster's culling); 20 m
# beats 5, 7, 10, 14 m and whole buildings (fewer cell entries against looser spheres; same packet bytes)
BUILDING_PIECE_M = 20.0
PARKED_PROBABILITY = 0.45  # a parking slot holds a car (times the distractor density)
MAX_DISTRACTORS = 10.0

# ground classes and their reflectivity (intensity byte at normal incidence)
GROUND_ASPHALT, GROUND_CONCRETE, GROUND_GRASS = 0, 1, 2
GROUND_REFLECTIVITY = np.array([9.0, 38.0, 24.0])
EGO_REFLECTIVITY = 40.0
GLASS_REFLECTIVITY = 7.0
GLASS_HIT_PROBABILITY = 0.7
FOLIAGE_HIT_PROBABILITY = 0.55
FOLIAGE_EXTRA_SIGMA_M = 0.10

# (name, length, width, height, probability)
CAR_TYPES = (
    ("fusion", 4.87, 1.85, 1.48, 0.35),
    ("compact", 4.35, 1.78, 1.45, 0.25),
    ("suv", 4.75, 1.92, 1.72, 0.25),
    ("pickup", 5.85, 2.03, 1.92, 0.15),
)


def check_distractors(distractors: float) -> None:
    """The distractor density must be a number in [0, MAX_DISTRACTORS] (checked before anything is written)."""
    ok = isinstance(distractors, int | float) and not isinstance(distractors, bool)
    if not ok or not 0.0 <= distractors <= MAX_DISTRACTORS:
        raise ConfigError(
            f"distractor density {distractors!r} is out of range; give a multiplier from 0 (none) to "
            f"{MAX_DISTRACTORS:g} (1: the generator's parked and oncoming cars)"
        )


@dataclass(frozen=True)
class Ground:
    """The ground height grid: down_m[j, i] at x = x0 + i cell, y = y0 + j cell (NED), and its class."""

    down_m: np.ndarray  # (ny, nx) float64
    cls: np.ndarray  # (ny, nx) uint8
    x0_m: float
    y0_m: float
    cell_m: float

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear ground (down coordinate) at world points, the grid's edge extended."""
        ny, nx = self.down_m.shape
        fx = np.clip((np.asarray(x) - self.x0_m) / self.cell_m, 0.0, nx - 1.000001)
        fy = np.clip((np.asarray(y) - self.y0_m) / self.cell_m, 0.0, ny - 1.000001)
        i, j = fx.astype(np.int64), fy.astype(np.int64)
        u, v = fx - i, fy - j
        d = self.down_m
        a = d[j, i] + (d[j, i + 1] - d[j, i]) * u
        b = d[j + 1, i] + (d[j + 1, i + 1] - d[j + 1, i]) * u
        return a + (b - a) * v


class _Table:
    """A dataclass of per-row arrays (its first field has one entry per row): rows of it, tables joined."""

    def __len__(self) -> int:
        return len(getattr(self, next(iter(self.__dataclass_fields__))))

    def rows(self, keep: np.ndarray) -> Self:
        return type(self)(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))

    @classmethod
    def concat(cls, parts: list[Self]) -> Self:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__))


@dataclass(frozen=True)
class Primitives(_Table):
    """Ray-castable shapes (see toolkit.ford.raycast): boxes (axes = columns of a rotation, half sizes),
    vertical cylinders (half = (radius, -, half height)), spheres (half = (radius, -, -)); centres move with vel."""

    kind: np.ndarray  # (n,) int64
    center: np.ndarray  # (n, 3)
    vel: np.ndarray  # (n, 3) m/s
    axes: np.ndarray  # (n, 3, 3)
    half: np.ndarray  # (n, 3)
    bound: np.ndarray  # (n,) bounding sphere radius
    refl: np.ndarray  # (n,) reflectivity
    hit_prob: np.ndarray  # (n,)
    extra_sigma: np.ndarray  # (n,) m
    owner: np.ndarray  # (n,) int64: index of the car (scene ground-truth object) or -1


def _primitives(kind, center, axes, half, refl, hit_prob=1.0, extra_sigma=0.0, owner=-1, vel=None) -> Primitives:
    center = np.asarray(center, np.float64).reshape(-1, 3)
    n = len(center)
    half = np.asarray(half, np.float64).reshape(n, 3)
    kind_a = np.full(n, kind, np.int64)
    bound = np.where(
        kind_a == KIND_BOX,
        np.linalg.norm(half, axis=1),
        np.where(kind_a == KIND_CYLINDER, np.hypot(half[:, 0], half[:, 2]), half[:, 0]),
    )
    return Primitives(
        kind=kind_a,
        center=center,
        vel=np.zeros((n, 3)) if vel is None else np.asarray(vel, np.float64).reshape(n, 3),
        axes=np.broadcast_to(np.asarray(axes, np.float64), (n, 3, 3)).copy(),
        half=half,
        bound=bound,
        refl=np.broadcast_to(np.asarray(refl, np.float64), (n,)).copy(),
        hit_prob=np.broadcast_to(np.asarray(hit_prob, np.float64), (n,)).copy(),
        extra_sigma=np.broadcast_to(np.asarray(extra_sigma, np.float64), (n,)).copy(),
        owner=np.broadcast_to(np.asarray(owner, np.int64), (n,)).copy(),
    )


@dataclass(frozen=True)
class Cars(_Table):
    """Car-shaped objects: bottom centre on the road, FRD axes (x forward, z down), size (length, width, height)."""

    ids: np.ndarray  # (n,) str
    role: np.ndarray  # (n,) str: lead, follower, parked, oncoming
    size_m: np.ndarray  # (n, 3)
    bottom: np.ndarray  # (n, 3) NED
    rot: np.ndarray  # (n, 3, 3) world <- car
    vel: np.ndarray  # (n, 3) NED m/s
    refl: np.ndarray  # (n,) paint reflectivity

    @property
    def center(self) -> np.ndarray:
        """Centres of the ground-truth boxes (NED)."""
        return self.bottom - self.rot[:, :, 2] * (self.size_m[:, 2:3] / 2)


def car_primitives(cars: Cars, owner: np.ndarray) -> Primitives:
    """Two boxes per car: the lower body (full length and width, from the clearance up) and the inset glass cabin."""
    n = len(cars)
    length, width, height = cars.size_m.T
    top = LOWER_BODY_FRACTION * height
    lower_local = np.stack([np.zeros(n), np.zeros(n), -(CAR_CLEARANCE_M + top) / 2], axis=1)
    lower_half = np.stack([length / 2, width / 2, (top - CAR_CLEARANCE_M) / 2], axis=1)
    cabin_local = np.stack([-0.04 * length, np.zeros(n), -(top + height) / 2], axis=1)
    cabin_half = np.stack([0.255 * length, width / 2 - 0.10, (height - top) / 2], axis=1)

    def place(local):
        return cars.bottom + np.einsum("nij,nj->ni", cars.rot, local)

    lower = _primitives(KIND_BOX, place(lower_local), cars.rot, lower_half, cars.refl, owner=owner, vel=cars.vel)
    cabin = _primitives(
        KIND_BOX,
        place(cabin_local),
        cars.rot,
        cabin_half,
        GLASS_REFLECTIVITY,
        hit_prob=GLASS_HIT_PROBABILITY,
        owner=owner,
        vel=cars.vel,
    )
    return Primitives.concat([lower, cabin])


def body_cars(p: np.ndarray, q: np.ndarray, v_ned: np.ndarray, ids, role, refl) -> Cars:
    """The scenario vehicles as cars: a Fusion whose body origin (rear axle centre) has the pose p, q."""
    rot = quat_to_matrix(q)
    n = len(p)
    length = lidar_rig.VEHICLE_SIZE_M[0]
    offset = np.array([lidar_rig.REAR_BUMPER_X_M + length / 2, 0.0, lidar_rig.BODY_ORIGIN_ABOVE_ROAD_M])
    return Cars(
        ids=np.asarray(ids, dtype=object),
        role=np.asarray(role, dtype=object),
        size_m=np.tile(np.array(lidar_rig.VEHICLE_SIZE_M), (n, 1)),
        bottom=p + rot @ offset,
        rot=rot,
        vel=v_ned,
        refl=np.broadcast_to(np.asarray(refl, np.float64), (n,)).copy(),
    )


def ego_primitives() -> Primitives:
    """The own vehicle's boxes in its FRD body frame (for the per-sensor occlusion table)."""
    cars = body_cars(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), np.zeros((1, 3)), ["ego"], ["ego"], 1.0)
    return car_primitives(cars, np.array([-1]))


def _split_boxes(center: np.ndarray, rot: np.ndarray, half: np.ndarray, refl: np.ndarray) -> Primitives:
    """Boxes cut into pieces of at most BUILDING_PIECE_M per side: the same solid, with tight bounding spheres
    (what the ray caster's culling works with)."""
    parts = [_primitives(KIND_BOX, np.zeros((0, 3)), np.eye(3), np.zeros((0, 3)), 0.0)]  # an empty table, for none
    for c, r, h, f in zip(center, rot, half, refl, strict=True):
        n = np.maximum(1, np.ceil(2 * h / BUILDING_PIECE_M).astype(int))
        ph = h / n
        grids = [(np.arange(k) * 2 + 1 - k) * q for k, q in zip(n, ph, strict=True)]
        local = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, 3)
        parts.append(_primitives(KIND_BOX, c + local @ r.T, r, np.tile(ph, (len(local), 1)), f))
    return Primitives.concat(parts)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of (..., 3) vectors with its arithmetic (the same bits), without its axis handling: the moving cars
    are placed every revolution and every ground-truth message, where np.cross's overhead was a sixth of the time."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _frame_rot(fwd: np.ndarray) -> np.ndarray:
    """(n, 3, 3) world <- FRD rotations whose x is the unit vector fwd and whose z is as close to down as can be."""
    x = fwd / np.linalg.norm(fwd, axis=1, keepdims=True)
    y = _cross(np.array([0.0, 0.0, 1.0]), x)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    z = _cross(x, y)
    return np.stack([x, y, z], axis=2)


@dataclass(frozen=True)
class Traffic:
    """Oncoming cars: arc length s(t) = s0 - v t (t in s after the scenario's t0) along the lead's path."""

    ids: np.ndarray
    size_m: np.ndarray
    s0_m: np.ndarray
    speed_mps: np.ndarray
    refl: np.ndarray


class Scene:
    """Ground, static primitives (buildings, poles, trees, parked cars) and the moving cars of a scenario."""

    def __init__(self, scenario: Scenario, seed: int | None = None, distractors: float = 1.0) -> None:
        """`distractors`: the density of parked and oncoming cars, a multiplier of the generator's (1: as drawn
        by default, the same draws; 0: none)."""
        check_distractors(distractors)
        self.scenario = scenario
        self.distractors = float(distractors)
        rng = np.random.default_rng([int(scenario.seed if seed is None else seed), 13])
        self.path = scenario.smart_motion.path
        self.s_max_m = float(self.path.pos.t[-1])
        self._centre, self._road_down, _ = self._along(np.arange(0.0, self.s_max_m, 0.5))
        self._tree = cKDTree(self._centre)
        self._tab_s = np.arange(0.0, self.s_max_m + PATH_TABLE_STEP_M, PATH_TABLE_STEP_M).clip(max=self.s_max_m)
        self._tab_pos = self.path.pos(self._tab_s)
        self._tab_d1 = self.path.pos(self._tab_s, 1)
        self.ground = self._ground()
        self.parked = self._parked_cars(rng)
        parked = car_primitives(self.parked, np.arange(len(self.parked)))
        self.static = Primitives.concat([self._buildings(rng), self._poles(rng), self._trees(rng), parked])
        self.traffic = self._traffic(rng)

    # ----------------------------------------------------------------- layout helpers

    def _along(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre-line point (x, y), road down and the right normal at arc lengths s."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.s_max_m)
        pos = self.path.pos(s)
        d1 = self.path.pos(s, 1)
        h = np.arctan2(d1[:, 1], d1[:, 0])
        right = np.stack([-np.sin(h), np.cos(h)], axis=1)
        return pos[:, :2] + CENTRE_OFFSET_M * right, pos[:, 2] + lidar_rig.BODY_ORIGIN_ABOVE_ROAD_M, right

    def road_distance(self, xy: np.ndarray) -> np.ndarray:
        """Horizontal distance of points to the nearest centre-line point (0.5 m sampling)."""
        d, _ = self._tree.query(np.asarray(xy, np.float64).reshape(-1, 2))
        return d

    def _ground(self) -> Ground:
        lo = self._centre.min(axis=0) - GRID_MARGIN_M
        hi = self._centre.max(axis=0) + GRID_MARGIN_M
        nx, ny = (np.ceil((hi - lo) / GRID_CELL_M).astype(int) + 1).tolist()
        gx = lo[0] + GRID_CELL_M * np.arange(nx)
        gy = lo[1] + GRID_CELL_M * np.arange(ny)
        # nearest centre-line sample of every cell: a distance transform from the cells the samples fall in,
        # refined to the exact nearest sample near the road (where the class boundaries are)
        ci = np.rint((self._centre - lo) / GRID_CELL_M).astype(np.int64)
        sample_of = np.full((ny, nx), -1, np.int64)
        sample_of[ci[:, 1], ci[:, 0]] = np.arange(len(ci))
        dist_cells, (jj, ii) = distance_transform_edt(sample_of < 0, return_indices=True)
        idx = sample_of[jj, ii]
        dist = dist_cells * GRID_CELL_M
        near = dist < SIDEWALK_OFFSET_M + 2 * GRID_CELL_M
        nj, ni = np.nonzero(near)
        d_near, i_near = self._tree.query(np.column_stack([gx[ni], gy[nj]]))
        dist[nj, ni] = d_near
        idx[nj, ni] = i_near
        down = self._road_down[idx]
        cls = np.where(
            dist < CURB_OFFSET_M, GROUND_ASPHALT, np.where(dist < SIDEWALK_OFFSET_M, GROUND_CONCRETE, GROUND_GRASS)
        )
        return Ground(down, cls.astype(np.uint8), float(lo[0]), float(lo[1]), GRID_CELL_M)

    def _clear(self, xy: np.ndarray, min_m: float) -> np.ndarray:
        """(n, k, 2) footprints -> (n,) whether every point is at least min_m from every centre line."""
        d = self.road_distance(xy.reshape(-1, 2)).reshape(xy.shape[:-1])
        return (d >= min_m).all(axis=-1)

    def _slots(self, rng, spacing: tuple[float, float], start: float = 0.0) -> np.ndarray:
        n = int(self.s_max_m / spacing[0]) + 2
        s = start + np.cumsum(rng.uniform(*spacing, size=n))
        return s[s < self.s_max_m - 1.0]

    def _footprint(self, c: np.ndarray, fwd: np.ndarray, right: np.ndarray, half_l, half_w) -> np.ndarray:
        pts = [c + a * half_l[:, None] * fwd + b * half_w[:, None] * right for a in (-1, 0, 1) for b in (-1, 1)]
        return np.stack(pts, axis=1)

    def _buildings(self, rng) -> Primitives:
        parts = []
        for side in (1.0, -1.0):
            length = rng.uniform(12.0, 40.0, size=400)
            gap = np.where(rng.random(400) < 0.25, rng.uniform(10.0, 30.0, 400), rng.uniform(2.0, 8.0, 400))
            start = rng.uniform(0.0, 10.0) + np.concatenate([[0.0], np.cumsum(length + gap)[:-1]])
            keep = start + length < self.s_max_m
            length, start = length[keep], start[keep]
            n = len(start)
            mid = start + length / 2
            c, _, right = self._along(mid)
            fwd = np.stack([right[:, 1], -right[:, 0]], axis=1)
            setback = rng.uniform(11.0, 16.0, n)
            depth = rng.uniform(10.0, 25.0, n)
            height = rng.uniform(4.0, 18.0, n)
            centre = c + side * (setback + depth / 2)[:, None] * right
            ok = self._clear(self._footprint(centre, fwd, right, length / 2, depth / 2), 10.5)
            base = self.ground.height(centre[:, 0], centre[:, 1])
            c3 = np.column_stack([centre, base - height / 2 + 0.5])
            rot = _frame_rot(np.column_stack([fwd, np.zeros(n)]))
            half = np.column_stack([length / 2, depth / 2, height / 2 + 0.5])
            refl = rng.uniform(30.0, 90.0, n)
            parts.append(_split_boxes(c3[ok], rot[ok], half[ok], refl[ok]))
        return Primitives.concat(parts)

    def _poles(self, rng) -> Primitives:
        parts = []
        for side in (1.0, -1.0):
            s = self._slots(rng, (30.0, 45.0), rng.uniform(0.0, 30.0))
            c, _, right = self._along(s)
            xy = c + side * 7.0 * right
            ok = self.road_distance(xy) >= 6.5
            base = self.ground.height(xy[:, 0], xy[:, 1])
            c3 = np.column_stack([xy, base - 4.0])[ok]
            parts.append(_primitives(KIND_CYLINDER, c3, np.eye(3), np.tile([0.12, 0.12, 4.0], (len(c3), 1)), 70.0))
        return Primitives.concat(parts)

    def _trees(self, rng) -> Primitives:
        parts = []
        for side in (1.0, -1.0):
            s = self._slots(rng, (10.0, 30.0), rng.uniform(0.0, 15.0))
            n = len(s)
            c, _, right = self._along(s)
            xy = c + side * rng.uniform(7.5, 10.0, n)[:, None] * right
            crown = rng.uniform(1.5, 3.0, n)
            trunk_r = rng.uniform(0.15, 0.3, n)
            ok = (self.road_distance(xy) >= 7.0) & (self.road_distance(xy) - crown >= 4.5)
            base = self.ground.height(xy[:, 0], xy[:, 1])
            trunk_c = np.column_stack([xy, base - 1.75])
            trunk_half = np.column_stack([trunk_r, trunk_r, np.full(n, 1.75)])
            crown_c = np.column_stack([xy, base - (3.0 + 0.7 * crown)])
            crown_half = np.column_stack([crown, crown, crown])
            parts.append(_primitives(KIND_CYLINDER, trunk_c[ok], np.eye(3), trunk_half[ok], 28.0))
            parts.append(
                _primitives(
                    KIND_SPHERE,
                    crown_c[ok],
                    np.eye(3),
                    crown_half[ok],
                    34.0,
                    hit_prob=FOLIAGE_HIT_PROBABILITY,
                    extra_sigma=FOLIAGE_EXTRA_SIGMA_M,
                )
            )
        return Primitives.concat(parts)

    def _car_sizes(self, rng, n: int) -> np.ndarray:
        """(n, 3) sizes of cars drawn from CAR_TYPES by their probabilities."""
        p = np.array([t[4] for t in CAR_TYPES])
        return np.array([t[1:4] for t in CAR_TYPES])[rng.choice(len(CAR_TYPES), size=n, p=p / p.sum())]

    def _parked_cars(self, rng) -> Cars:
        ids, sizes_all, bottoms, rots = [], [], [], []
        k = 0
        for side in (1.0, -1.0):
            s_list, size_list = [], []
            s = rng.uniform(0.0, 20.0)
            while s < self.s_max_m - 10.0:
                if rng.random() < PARKED_PROBABILITY * self.distractors:
                    size = self._car_sizes(rng, 1)
                    s_list.append(s + size[0, 0] / 2)
                    size_list.append(size[0])
                    s += size[0, 0] + rng.uniform(0.8, 3.0)
                else:
                    s += rng.uniform(5.0, 25.0)
            if not s_list:
                continue
            s_c = np.array(s_list)
            size = np.array(size_list)
            c, _, right = self._along(s_c)
            fwd = np.stack([right[:, 1], -right[:, 0]], axis=1) * side  # parked along that side's traffic
            xy = c + side * PARKING_OFFSET_M * right
            ok = self._clear(self._footprint(xy, fwd, right, size[:, 0] / 2, size[:, 1] / 2), 3.7)
            base = self.ground.height(xy[:, 0], xy[:, 1])
            n = int(ok.sum())
            ids += [f"parked_{k + i}" for i in range(n)]
            k += n
            sizes_all.append(size[ok])
            bottoms.append(np.column_stack([xy, base])[ok])
            rots.append(_frame_rot(np.column_stack([fwd, np.zeros(len(fwd))]))[ok])
        n = len(ids)
        return Cars(
            ids=np.array(ids, dtype=object),
            role=np.array(["parked"] * n, dtype=object),
            size_m=np.concatenate(sizes_all) if n else np.zeros((0, 3)),
            bottom=np.concatenate(bottoms) if n else np.zeros((0, 3)),
            rot=np.concatenate(rots) if n else np.zeros((0, 3, 3)),
            vel=np.zeros((n, 3)),
            refl=rng.uniform(15.0, 90.0, n),
        )

    def _traffic(self, rng) -> Traffic:
        horizon = self.s_max_m + 14.0 * (self.scenario.duration_s + 10.0)
        m = self.distractors
        gaps = rng.uniform(60.0, 250.0, size=int(horizon * m / 60.0) + 2)
        if m > 0.0 and m != 1.0:
            gaps = gaps / m  # m times as many cars on the road
        s0 = rng.uniform(0.0, 100.0) + np.cumsum(gaps)
        s0 = s0[s0 < horizon] if m > 0.0 else s0[:0]
        n = len(s0)
        size = self._car_sizes(rng, n)
        return Traffic(
            ids=np.array([f"oncoming_{i}" for i in range(n)], dtype=object),
            size_m=size,
            s0_m=s0,
            speed_mps=rng.uniform(8.5, 13.5, n),
            refl=rng.uniform(15.0, 90.0, n),
        )

    # ----------------------------------------------------------------- moving cars

    def oncoming_cars(self, t_ns: int, near_xy: np.ndarray | None = None, near_m: float = np.inf) -> Cars:
        """The oncoming traffic on the road at GPS time t_ns (optionally only within near_m of near_xy)."""
        tr = self.traffic
        t_s = (int(t_ns) - self.scenario.t0_gps_ns) * 1e-9
        s = tr.s0_m - tr.speed_mps * t_s
        live = (s >= 0.0) & (s <= self.s_max_m)
        idx = np.flatnonzero(live)
        s = s[idx]
        tab = self._tab_s
        if near_xy is not None:  # approximate (centre-line) positions first, to interpolate only the near ones
            x = np.interp(s, tab, self._tab_pos[:, 0])
            y = np.interp(s, tab, self._tab_pos[:, 1])
            near = np.hypot(x - near_xy[0], y - near_xy[1]) <= near_m + 10.0
            idx, s = idx[near], s[near]
        bottom, rot, vel = self._oncoming_pose(idx, s)
        if near_xy is not None:
            keep = np.hypot(*(bottom[:, :2] - near_xy).T) <= near_m
            idx, bottom, vel, rot = idx[keep], bottom[keep], vel[keep], rot[keep]
        return Cars(
            ids=tr.ids[idx],
            role=np.array(["oncoming"] * len(idx), dtype=object),
            size_m=tr.size_m[idx],
            bottom=bottom,
            rot=rot,
            vel=vel,
            refl=tr.refl[idx],
        )

    def _oncoming_pose(self, idx: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bottom centre, world <- car rotation and NED velocity of traffic cars idx at road distances s."""
        tab = self._tab_s
        pos = np.column_stack([np.interp(s, tab, self._tab_pos[:, k]) for k in range(3)])
        d1 = np.column_stack([np.interp(s, tab, self._tab_d1[:, k]) for k in range(3)])  # d(pos)/ds
        h = np.arctan2(d1[:, 1], d1[:, 0])
        right = np.column_stack([-np.sin(h), np.cos(h), np.zeros(len(s))])
        bottom = pos + (CENTRE_OFFSET_M + ONCOMING_OFFSET_M) * right
        bottom[:, 2] += lidar_rig.BODY_ORIGIN_ABOVE_ROAD_M
        vel = -self.traffic.speed_mps[idx, None] * d1
        return bottom, _frame_rot(-d1), vel

    @cached_property
    def _traffic_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.traffic.ids)}

    def moving_cars_at(self, ego: int, t_ns: np.ndarray, cars: Cars) -> Cars:
        """The same moving cars (matched by id) re-posed from their truth at each GPS time of t_ns: len(t_ns) *
        len(cars) rows, time-major (row i * len(cars) + c is car c at t_ns[i])."""
        t_ns = np.asarray(t_ns, np.int64)
        n_t, n = len(t_ns), len(cars)
        ids = np.asarray(cars.ids)
        bottom, rot, vel = np.empty((n_t, n, 3)), np.empty((n_t, n, 3, 3)), np.empty((n_t, n, 3))
        other = f"V{3 - ego}"
        rows = np.flatnonzero(ids == other)
        if len(rows):
            p, q, v_ned = self.truth_at_many(3 - ego, t_ns)
            car = body_cars(p, q, v_ned, [other] * n_t, ["-"] * n_t, 0.0)
            bottom[:, rows], rot[:, rows], vel[:, rows] = car.bottom[:, None], car.rot[:, None], car.vel[:, None]
        rows = np.flatnonzero(ids != other)
        if len(rows):
            tr = self.traffic
            idx = np.array([self._traffic_index[i] for i in ids[rows]], np.int64)
            t_s = (t_ns - self.scenario.t0_gps_ns) * 1e-9
            s = tr.s0_m[idx] - tr.speed_mps[idx] * t_s[:, None]
            b, r, v = self._oncoming_pose(np.tile(idx, n_t), s.reshape(-1))
            bottom[:, rows] = b.reshape(n_t, -1, 3)
            rot[:, rows] = r.reshape(n_t, -1, 3, 3)
            vel[:, rows] = v.reshape(n_t, -1, 3)
        return Cars(
            ids=np.tile(ids, n_t),
            role=np.tile(np.asarray(cars.role), n_t),
            size_m=np.tile(cars.size_m, (n_t, 1)),
            bottom=bottom.reshape(-1, 3),
            rot=rot.reshape(-1, 3, 3),
            vel=vel.reshape(-1, 3),
            refl=np.tile(cars.refl, n_t),
        )

    def truth_at_many(self, vehicle: int, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """truth_at at each of several times: positions, orientations and NED velocities, (n, 3), (n, 4), (n, 3)."""
        tr = self.scenario.truth(vehicle)
        f = (np.asarray(t_ns, np.int64) - int(tr.t_ns[0])) / (int(tr.t_ns[1]) - int(tr.t_ns[0]))
        i = np.clip(np.floor(f).astype(np.int64), 0, len(tr.t_ns) - 2)
        a = np.clip(f - i, 0.0, 1.0)[:, None]
        p = tr.p_ned[i] + a * (tr.p_ned[i + 1] - tr.p_ned[i])
        q0, q1 = tr.q_ned[i], tr.q_ned[i + 1]
        q1 = np.where((np.sum(q0 * q1, axis=1) >= 0)[:, None], q1, -q1)
        q = q0 + a * (q1 - q0)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        v_body = tr.v_body[i] + a * (tr.v_body[i + 1] - tr.v_body[i])
        return p, q, np.einsum("nij,nj->ni", quat_to_matrix(q), v_body)

    def vehicle_car(self, vehicle: int, t_ns: int) -> Cars:
        """Scenario vehicle 1 (lead) or 2 (follower) as a car at GPS time t_ns (its 200 Hz truth interpolated)."""
        p, q, v_ned = self.truth_at(vehicle, t_ns)
        name = {1: "lead", 2: "follower"}[vehicle]
        return body_cars(p[None], q[None], v_ned[None], [f"V{vehicle}"], [name], {1: 62.0, 2: 48.0}[vehicle])

    def truth_at(self, vehicle: int, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, orientation (normalized linear between the 5 ms samples) and NED velocity of a vehicle (scalar
        arithmetic: a third of truth_at_many's time for one stamp, and it runs for every ground-truth message)."""
        tr = self.scenario.truth(vehicle)
        f = (int(t_ns) - int(tr.t_ns[0])) / (int(tr.t_ns[1]) - int(tr.t_ns[0]))
        i = min(max(int(np.floor(f)), 0), len(tr.t_ns) - 2)
        a = min(max(f - i, 0.0), 1.0)
        p = tr.p_ned[i] + a * (tr.p_ned[i + 1] - tr.p_ned[i])
        q1 = tr.q_ned[i + 1] if np.dot(tr.q_ned[i], tr.q_ned[i + 1]) >= 0 else -tr.q_ned[i + 1]
        q = tr.q_ned[i] + a * (q1 - tr.q_ned[i])
        q = q / np.linalg.norm(q)
        v_body = tr.v_body[i] + a * (tr.v_body[i + 1] - tr.v_body[i])
        return p, q, quat_to_matrix(q) @ v_body

    def moving_cars(self, ego: int, t_ns: int, xy: np.ndarray, range_m: float) -> Cars:
        """The cars that move, as seen from `ego`: the other scenario vehicle and the oncoming traffic near xy."""
        return Cars.concat([self.vehicle_car(3 - ego, t_ns), self.oncoming_cars(t_ns, xy, range_m)])

    def cars_near(self, ego: int, t_ns: int, xy: np.ndarray, range_m: float) -> Cars:
        """Every car but the ego within range_m of xy at t_ns: the other vehicle, oncoming traffic, parked cars."""
        out = Cars.concat([self.moving_cars(ego, t_ns, xy, range_m), self.parked])
        return out.rows(np.hypot(*(out.bottom[:, :2] - xy).T) <= range_m)
