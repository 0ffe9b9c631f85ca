"""Clustering of obstacle points: connected components of their x, y occupancy grid (compiled flood fill).

Cells of cell_m; two occupied cells are connected when they are within reach_cells of each other in x
and y. The grid spans the points' own bounding box, so memory follows the scene, not a fixed range.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from toolkit.detect.params import ClusterParams


@nb.njit(cache=True)
def _grid_components(x: np.ndarray, y: np.ndarray, cell_m: float, reach: int, labels: np.ndarray) -> int:
    n = x.shape[0]
    if n == 0:
        return 0
    x0 = x[0]
    x1 = x[0]
    y0 = y[0]
    y1 = y[0]
    for i in range(n):
        x0 = min(x0, x[i])
        x1 = max(x1, x[i])
        y0 = min(y0, y[i])
        y1 = max(y1, y[i])
    inv = 1.0 / cell_m
    nx = int((x1 - x0) * inv) + 1
    ny = int((y1 - y0) * inv) + 1
    grid = np.full(nx * ny, -1, dtype=np.int32)  # occupied-cell index or -1
    occ = np.empty(n, dtype=np.int64)  # grid key of each occupied cell
    pcell = np.empty(n, dtype=np.int32)
    n_occ = 0
    for i in range(n):
        k = int((x[i] - x0) * inv) * ny + int((y[i] - y0) * inv)
        if grid[k] < 0:
            grid[k] = n_occ
            occ[n_occ] = k
            n_occ += 1
        pcell[i] = grid[k]
    lab = np.full(n_occ, -1, dtype=np.int32)
    stack = np.empty(n_occ, dtype=np.int32)
    n_lab = 0
    for start in range(n_occ):
        if lab[start] >= 0:
            continue
        lab[start] = n_lab
        top = 0
        stack[top] = start
        top += 1
        while top > 0:
            top -= 1
            c = stack[top]
            k = occ[c]
            ix = k // ny
            iy = k % ny
            for jx in range(max(ix - reach, 0), min(ix + reach + 1, nx)):
                for jy in range(max(iy - reach, 0), min(iy + reach + 1, ny)):
                    o = grid[jx * ny + jy]
                    if o >= 0 and lab[o] < 0:
                        lab[o] = n_lab
                        stack[top] = o
                        top += 1
        n_lab += 1
    for i in range(n):
        labels[i] = lab[pcell[i]]
    return n_lab


def cluster_points(xy: np.ndarray, params: ClusterParams) -> tuple[np.ndarray, int]:
    """(labels (N,) int32 in [0, n_clusters), n_clusters) of obstacle points `xy` (N, 2+)."""
    x = np.ascontiguousarray(xy[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(xy[:, 1], dtype=np.float64)
    labels = np.empty(len(x), dtype=np.int32)
    n = _grid_components(x, y, float(params.cell_m), int(params.reach_cells), labels)
    return labels, n


N_DIRECTIONS = 8  # support directions over 180 deg: a set's width within cos(11.25 deg) = 2 % of its diameter


@nb.njit(cache=True)
def _merge_fragments(x, y, labels, n_clusters, max_diameter, max_gap, out):
    """Union of clusters that are less than max_gap apart and together no wider than max_diameter, measured
    by their support (min, max projection) in N_DIRECTIONS directions; writes compact labels, returns their count."""
    lo = np.full((n_clusters, N_DIRECTIONS), np.inf)
    hi = np.full((n_clusters, N_DIRECTIONS), -np.inf)
    cs = np.empty(N_DIRECTIONS)
    sn = np.empty(N_DIRECTIONS)
    for k in range(N_DIRECTIONS):
        cs[k] = np.cos(np.pi * k / N_DIRECTIONS)
        sn[k] = np.sin(np.pi * k / N_DIRECTIONS)
    for i in range(x.shape[0]):
        c = labels[i]
        for k in range(N_DIRECTIONS):
            p = x[i] * cs[k] + y[i] * sn[k]
            if p < lo[c, k]:
                lo[c, k] = p
            if p > hi[c, k]:
                hi[c, k] = p
    parent = np.arange(n_clusters)
    small = np.empty(n_clusters, dtype=np.bool_)
    for c in range(n_clusters):
        w = 0.0
        for k in range(N_DIRECTIONS):
            w = max(w, hi[c, k] - lo[c, k])
        small[c] = w <= max_diameter
    # candidates sorted by their first support direction: only neighbours within max_gap along it can merge
    order = np.argsort(lo[:, 0])
    for ia in range(n_clusters):
        a = order[ia]
        if not small[a]:
            continue
        for ib in range(ia + 1, n_clusters):
            b = order[ib]
            if lo[b, 0] > hi[a, 0] + max_gap:
                if lo[b, 0] > lo[a, 0] + max_diameter:
                    break
                continue
            if not small[b]:
                continue
            ra = a
            while parent[ra] != ra:
                ra = parent[ra]
            rb = b
            while parent[rb] != rb:
                rb = parent[rb]
            if ra == rb:
                continue
            gap = -np.inf
            width = 0.0
            for k in range(N_DIRECTIONS):
                gap = max(gap, max(lo[b, k] - hi[a, k], lo[a, k] - hi[b, k]))
                width = max(width, max(hi[ra, k], hi[rb, k]) - min(lo[ra, k], lo[rb, k]))
            if gap <= max_gap and width <= max_diameter:
                parent[rb] = ra
                for k in range(N_DIRECTIONS):
                    lo[ra, k] = min(lo[ra, k], lo[rb, k])
                    hi[ra, k] = max(hi[ra, k], hi[rb, k])
    new = np.full(n_clusters, -1, dtype=np.int32)
    n_new = 0
    for c in range(n_clusters):
        r = c
        while parent[r] != r:
            r = parent[r]
        if new[r] < 0:
            new[r] = n_new
            n_new += 1
        new[c] = new[r]
    for i in range(x.shape[0]):
        out[i] = new[labels[i]]
    return n_new


def merge_fragments(
    xy: np.ndarray, labels: np.ndarray, n_clusters: int, max_diameter_m: float, max_gap_m: float
) -> tuple[np.ndarray, int]:
    """Clusters joined where one body was cut into several (a sparse roof, a grazing side's returns metres
    apart): neighbours less than max_gap_m apart whose union is no wider than max_diameter_m (a vehicle's
    diagonal). Returns (labels, n_clusters) like cluster_points."""
    x = np.ascontiguousarray(xy[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(xy[:, 1], dtype=np.float64)
    out = np.empty(len(x), dtype=np.int32)
    if n_clusters == 0:
        return out, 0
    n = _merge_fragments(x, y, labels, int(n_clusters), float(max_diameter_m), float(max_gap_m), out)
    return out, n
