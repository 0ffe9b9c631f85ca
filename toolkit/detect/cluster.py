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
