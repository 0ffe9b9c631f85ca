"""Pair estimate poses with ground-truth poses by time.

Nearest mode reproduces rpg_trajectory_evaluation's `associate`: every (estimate, ground truth)
pair closer than `max_diff` is a candidate, candidates are taken in order of increasing time
difference (ties: lower estimate index, then lower ground-truth index) and a pair is kept when
neither pose is used yet, so the matching is one-to-one. rpg builds all n*m pairs in Python; here
the candidates come from np.searchsorted windows (O(n log n) for bounded rates); when no two
estimates share their best candidate the greedy result is read off directly (vectorized), otherwise
a compiled (numba) loop makes the greedy pass. Differences are computed in int64 ns, so ties are exact where rpg's
float seconds may round either way.

The offset is added to the estimate's stamps (evo's `t_offset` convention; rpg adds its offset
to the ground truth, i.e. rpg offset = -offset_s).

Interpolate mode keeps every estimate stamp that lies inside the ground truth's time span with a
ground-truth stamp closer than `max_diff` (evo's rule) and interpolates the ground truth there:
linear position, slerp rotation.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class Association:
    """Matched poses: `gt[k]` belongs to `est[k]`; indices into the inputs (sorted by stamp)."""

    gt: Trajectory
    est: Trajectory
    est_index: np.ndarray
    gt_index: np.ndarray | None  # None when the ground truth was interpolated
    dt_ns: np.ndarray  # (est stamp + offset) - ground-truth stamp, per pair
    n_gt: int
    n_est: int
    max_diff_s: float
    offset_s: float
    interpolated: bool

    @property
    def n_matched(self) -> int:
        return len(self.est_index)

    def summary(self) -> dict:
        return {
            "num_gt": self.n_gt,
            "num_est": self.n_est,
            "num_matched": self.n_matched,
            "max_diff_s": self.max_diff_s,
            "offset_s": self.offset_s,
            "interpolated": self.interpolated,
            "max_abs_dt_s": float(np.max(np.abs(self.dt_ns)) * 1e-9) if self.n_matched else float("nan"),
        }


@functools.cache
def _greedy_kernel():
    import numba

    @numba.njit(cache=True, nogil=True)
    def greedy(order, ie, jg, n_est, n_gt, out_e, out_g):
        used_e = np.zeros(n_est, dtype=np.bool_)
        used_g = np.zeros(n_gt, dtype=np.bool_)
        m = 0
        for k in order:
            a = ie[k]
            b = jg[k]
            if not used_e[a] and not used_g[b]:
                used_e[a] = True
                used_g[b] = True
                out_e[m] = a
                out_g[m] = b
                m += 1
        return m

    return greedy


def greedy_match(t_est_ns: np.ndarray, t_gt_ns: np.ndarray, max_diff_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """rpg's one-to-one greedy matching of two sorted stamp arrays; pairs sorted by estimate index."""
    te = np.asarray(t_est_ns, dtype=np.int64)
    tg = np.asarray(t_gt_ns, dtype=np.int64)
    lo = np.searchsorted(tg, te - max_diff_ns, side="right")
    hi = np.searchsorted(tg, te + max_diff_ns, side="left")
    counts = np.maximum(hi - lo, 0)
    k = int(counts.sum())
    if k == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    ie = np.repeat(np.arange(len(te), dtype=np.int64), counts)
    start = np.cumsum(counts) - counts
    jg = lo[ie] + (np.arange(k, dtype=np.int64) - start[ie])
    diff = np.abs(te[ie] - tg[jg])
    # stable sort keeps (est index, gt index) order among equal differences: rpg's tie-break
    order = np.argsort(diff, kind="stable")
    # Each estimate's best candidate is its first pair in `order`. When no two estimates share a
    # best ground-truth pose, the greedy pass keeps exactly those pairs (each one precedes every
    # pair that could block it), so the compiled loop is needed only when best candidates collide.
    ie_sorted = ie[order]
    _, first = np.unique(ie_sorted, return_index=True)
    best_e, best_g = ie_sorted[first], jg[order[first]]
    if len(np.unique(best_g)) == len(best_g):
        e, g = best_e, best_g
    else:
        out_e = np.empty(min(len(te), len(tg)), np.int64)
        out_g = np.empty_like(out_e)
        m = _greedy_kernel()(order, ie, jg, len(te), len(tg), out_e, out_g)
        e, g = out_e[:m], out_g[:m]
    idx = np.lexsort((g, e))
    return e[idx], g[idx]


def _range_text(t_ns: np.ndarray) -> str:
    return f"{t_ns[0] * 1e-9:.3f}..{t_ns[-1] * 1e-9:.3f} s"


MAX_TIME_S = 1e9


def associate(
    gt: Trajectory, est: Trajectory, *, max_diff_s: float = 0.02, offset_s: float = 0.0, interpolate: bool = False
) -> Association:
    """Match `est` to `gt` by time (see module doc); an InputError when nothing matches."""
    if max_diff_s <= 0 or not np.isfinite(max_diff_s):
        raise InputError(f"max_diff must be a positive number of seconds, got {max_diff_s}")
    if not np.isfinite(offset_s):
        raise InputError(f"offset must be finite, got {offset_s}")
    for name, v in (("max_diff", max_diff_s), ("offset", offset_s)):
        if abs(v) > MAX_TIME_S:  # beyond this the int64 ns stamps would overflow
            raise InputError(f"{name} {v:g} s is out of range (at most {MAX_TIME_S:g} s, ~30 years)")
    if len(gt) == 0 or len(est) == 0:
        raise InputError(f"nothing to associate: ground truth has {len(gt)} poses, estimate {len(est)}")
    if not gt.is_sorted():
        gt = gt.sorted()
    if not est.is_sorted():
        est = est.sorted()
    md = round(max_diff_s * 1e9)
    off = round(offset_s * 1e9)
    te = est.t_ns + off
    tg = gt.t_ns
    if interpolate:
        if len(gt) < 2:
            raise InputError("interpolation needs at least 2 ground-truth poses")
        inside = (te >= tg[0]) & (te <= tg[-1])
        hi = np.clip(np.searchsorted(tg, te, side="right"), 1, len(tg) - 1)
        lo = hi - 1
        near = np.minimum(np.abs(te - tg[lo]), np.abs(tg[hi] - te)) < md
        e = np.flatnonzero(inside & near)
        g = None
        p, q = geo.interpolate_pose(tg, gt.p, gt.q, lo[e], hi[e], te[e])
        gt_m = replace(gt, t_ns=te[e], p=p, q=q, cov=None)
        dt = np.zeros(len(e), np.int64)
    else:
        e, g = greedy_match(te, tg, md)
        gt_m = gt.select(g)
        dt = te[e] - tg[g] if len(e) else np.empty(0, np.int64)
    if len(e) == 0:
        raise InputError(
            f"no estimate stamp within {max_diff_s:g} s of a ground-truth stamp: ground truth spans "
            f"{_range_text(tg)}, estimate spans {_range_text(te)}"
            + (f" (after offset {offset_s:g} s)" if off else "")
            + "; check the clocks, or pass --offset / a larger --max-diff"
        )
    return Association(
        gt=gt_m,
        est=est.select(e),
        est_index=e,
        gt_index=g,
        dt_ns=dt,
        n_gt=len(gt),
        n_est=len(est),
        max_diff_s=float(max_diff_s),
        offset_s=float(offset_s),
        interpolated=bool(interpolate),
    )
