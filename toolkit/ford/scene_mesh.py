"""The ray-cast scene as a triangle mesh: for independent ray casters (Open3D's Embree scene in the tests and
benchmarks) and for viewers. Boxes are exact (12 triangles); cylinders and spheres are tessellated; the ground
is its height grid (two triangles per 2 m cell) around a point.
"""

from __future__ import annotations

import numpy as np

from toolkit.ford.raycast import KIND_BOX, KIND_CYLINDER
from toolkit.ford.scene import Ground, Primitives

_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_BOX_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
     [1, 5, 7], [1, 7, 3]]
)  # fmt: skip


def _cylinder(n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    a = 2 * np.pi * np.arange(n) / n
    ring = np.column_stack([np.cos(a), np.sin(a)])
    v = np.concatenate([np.column_stack([ring, -np.ones(n)]), np.column_stack([ring, np.ones(n)])])
    i = np.arange(n)
    j = (i + 1) % n
    f = np.concatenate([np.column_stack([i, j, n + j]), np.column_stack([i, n + j, n + i])])
    return v, f


def _sphere(n_lat: int = 16, n_lon: int = 32) -> tuple[np.ndarray, np.ndarray]:
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lon = 2 * np.pi * np.arange(n_lon) / n_lon
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    v = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1).reshape(-1, 3)
    idx = np.arange((n_lat + 1) * n_lon).reshape(n_lat + 1, n_lon)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f


def primitive_triangles(prims: Primitives, t_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (T, 3) int, primitive index of each triangle) with centres at time t_s."""
    cyl, sph = _cylinder(), _sphere()
    verts, tris, owner = [], [], []
    base = 0
    for k in range(len(prims)):
        c = prims.center[k] + prims.vel[k] * t_s
        h = prims.half[k]
        if prims.kind[k] == KIND_BOX:
            v = c + (_BOX_CORNERS * h) @ prims.axes[k].T
            f = _BOX_FACES
        elif prims.kind[k] == KIND_CYLINDER:
            v = c + cyl[0] * np.array([h[0], h[0], h[2]])
            f = cyl[1]
        else:
            v = c + sph[0] * h[0]
            f = sph[1]
        verts.append(v)
        tris.append(f + base)
        owner.append(np.full(len(f), k))
        base += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(owner)


def ground_triangles(ground: Ground, xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The ground grid's cells within radius_m (a square) of xy as triangles (grid nodes = vertices)."""
    ny, nx = ground.down_m.shape
    i0 = max(int((xy[0] - radius_m - ground.x0_m) / ground.cell_m), 0)
    i1 = min(int((xy[0] + radius_m - ground.x0_m) / ground.cell_m) + 2, nx)
    j0 = max(int((xy[1] - radius_m - ground.y0_m) / ground.cell_m), 0)
    j1 = min(int((xy[1] + radius_m - ground.y0_m) / ground.cell_m) + 2, ny)
    ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1))
    v = np.column_stack([
        ground.x0_m + ii.ravel() * ground.cell_m,
        ground.y0_m + jj.ravel() * ground.cell_m,
        ground.down_m[jj, ii].ravel(),
    ])  # fmt: skip
    w = i1 - i0
    idx = np.arange(v.shape[0]).reshape(j1 - j0, w)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f


def revolution_mesh(rev, ground: Ground, radius_m: float = 150.0) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float32, faces (m, 3) uint32): a synthetic revolution's primitives and the ground within
    `radius_m` of its first block, one mesh, as Open3D's RaycastingScene.add_triangles takes it."""
    v, f, _ = primitive_triangles(rev.primitives)
    gv, gf = ground_triangles(ground, rev.block_origin[0, :2], radius_m)
    return np.concatenate([v, gv]).astype(np.float32), np.concatenate([f, gf + len(v)]).astype(np.uint32)


def revolution_rays(rev) -> np.ndarray:
    """(blocks * 32, 6) float32 origin and world direction of every firing of a synthetic revolution: the rays its
    ray caster cast (the block azimuth for all 32 lasers, as toolkit.lidar.hdl32e)."""
    from toolkit.lidar import hdl32e

    az = rev.packets.reshape(-1).view(hdl32e.PACKET_DTYPE)["blocks"]["azimuth"].reshape(-1)
    d = np.einsum("bij,bkj->bki", rev.block_rot, hdl32e.laser_directions(az))
    return (
        np.concatenate([np.broadcast_to(rev.block_origin[:, None], d.shape), d], axis=-1)
        .reshape(-1, 6)
        .astype(np.float32)
    )
