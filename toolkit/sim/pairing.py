"""Pair two message streams in time: nearest neighbour within max_dt, or interpolation.

Vectorized with searchsorted over sorted stamps; no per-message loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class Pairs:
    """Query rows that found a partner: query index, reference index, |dt| (ns) of each pair."""

    query_idx: np.ndarray  # (M,) int64
    ref_idx: np.ndarray  # (M,) int64
    dt_ns: np.ndarray  # (M,) int64, query stamp - reference stamp

    def __len__(self) -> int:
        return len(self.query_idx)


def nearest_pairs(t_query_ns: np.ndarray, t_ref_ns: np.ndarray, max_dt_ns: int) -> Pairs:
    """For each query stamp the nearest reference stamp; kept only if strictly closer than max_dt_ns.

    Both stamp arrays must be sorted ascending. Ties go to the earlier reference message.
    """
    tq = np.asarray(t_query_ns, dtype=np.int64)
    tr = np.asarray(t_ref_ns, dtype=np.int64)
    if len(tq) == 0 or len(tr) == 0:
        e = np.zeros(0, dtype=np.int64)
        return Pairs(e, e.copy(), e.copy())
    hi = np.searchsorted(tr, tq, side="left").clip(0, len(tr) - 1)
    lo = (hi - 1).clip(0, len(tr) - 1)
    d_hi = np.abs(tr[hi] - tq)
    d_lo = np.abs(tq - tr[lo])
    ref = np.where(d_lo <= d_hi, lo, hi)
    dt = tq - tr[ref]
    keep = np.abs(dt) < int(max_dt_ns)
    return Pairs(np.flatnonzero(keep).astype(np.int64), ref[keep].astype(np.int64), dt[keep])


@dataclass(frozen=True)
class Interpolated:
    """Poses of a trajectory interpolated at query stamps (rows where it was possible)."""

    query_idx: np.ndarray  # (M,) query rows that got a pose
    p: np.ndarray  # (M, 3)
    q: np.ndarray  # (M, 4)


def interpolate_at(traj: Trajectory, t_query_ns: np.ndarray, max_dt_ns: int) -> Interpolated:
    """Linear position / slerp orientation of `traj` at each query stamp inside its span whose nearer
    bracketing sample is strictly closer than max_dt_ns (the same closeness rule as `nearest_pairs`)."""
    tq = np.asarray(t_query_ns, dtype=np.int64)
    t = traj.t_ns
    if len(t) == 0 or len(tq) == 0:
        return Interpolated(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)))
    inside = (tq >= t[0]) & (tq <= t[-1])
    i1 = np.searchsorted(t, tq, side="left").clip(1, max(len(t) - 1, 1))
    i0 = i1 - 1
    if len(t) == 1:
        i0 = i1 = np.zeros_like(tq)
    exact = t[i1] == tq
    i0 = np.where(exact, i1, i0)
    gap = np.minimum(np.abs(tq - t[i0]), np.abs(t[i1] - tq))
    ok = inside & (gap < int(max_dt_ns))
    idx = np.flatnonzero(ok)
    p, q = geo.interpolate_pose(t, traj.p, traj.q, i0[idx], i1[idx], tq[idx])
    return Interpolated(idx.astype(np.int64), p, q)


def interpolate_poses(traj: Trajectory, t_query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(valid mask, p, q) of `traj` interpolated at every query stamp inside its span (no gap limit);
    rows outside the span hold the nearest end pose and valid = False."""
    tq = np.asarray(t_query_ns, dtype=np.int64)
    t = traj.t_ns
    valid = (tq >= t[0]) & (tq <= t[-1])
    tc = np.clip(tq, t[0], t[-1])
    res = interpolate_at(traj, tc, np.iinfo(np.int64).max)
    p = np.empty((len(tq), 3))
    q = np.empty((len(tq), 4))
    p[res.query_idx] = res.p
    q[res.query_idx] = res.q
    return valid, p, q
