"""Scoring of lead-vehicle detection against the scene's ground truth, per range bin: associations, wrong
associations, misses, relative-pose error and its NEES (3 DoF: x, y, yaw) with the chi-square band."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.evaluate.consistency import _quad_form, mean_nees_band


@dataclass(frozen=True)
class DetectionBin:
    """One range bin's counts and errors (associations judged right are the ones in the error figures)."""

    lo_m: float
    hi_m: float
    visible: int  # revolutions in which the lead vehicle was visible
    associated: int
    wrong: int  # associated with something farther than wrong_m from the lead vehicle
    missed: int  # visible, not associated
    rmse_xy_m: float
    rmse_yaw_deg: float
    nees_mean: float
    nees_lo: float
    nees_hi: float

    @property
    def consistent(self) -> bool:
        return bool(self.nees_lo <= self.nees_mean <= self.nees_hi)


def nees3(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e (N,) of (x, y, yaw) errors (yaw wrapped) against (N, 3, 3) covariances; NaN where P is singular."""
    e = np.array(err, dtype=np.float64, copy=True)
    e[:, 2] = geo.wrap_angle(e[:, 2])
    return _quad_form(cov, e)


def score_detections(
    truth_rel: np.ndarray,
    visible: np.ndarray,
    associated: np.ndarray,
    est_rel: np.ndarray,
    est_cov: np.ndarray,
    bins_m: np.ndarray,
    wrong_m: float = 2.0,
    confidence: float = 0.95,
) -> list[DetectionBin]:
    """Per range bin (edges `bins_m`, by the true distance): revolutions with the lead vehicle's true relative
    pose `truth_rel` (N, 3), whether it was `visible`, whether one box was `associated`, its (x, y, yaw)
    `est_rel` (N, 3) and covariance `est_cov` (N, 3, 3) (any value where not associated)."""
    rng = np.hypot(truth_rel[:, 0], truth_rel[:, 1])
    err = est_rel - truth_rel
    err[:, 2] = geo.wrap_angle(err[:, 2])
    dist = np.hypot(err[:, 0], err[:, 1])
    wrong = associated & (dist > wrong_m)
    right = associated & ~wrong
    out = []
    for lo, hi in itertools.pairwise(bins_m):
        b = (rng >= lo) & (rng < hi)
        r = b & right
        n = int(r.sum())
        nees = nees3(err[r], est_cov[r]) if n else np.zeros(0)
        ok = np.isfinite(nees)
        lo_b, hi_b = mean_nees_band(3, int(ok.sum()), confidence)
        out.append(
            DetectionBin(
                lo_m=float(lo),
                hi_m=float(hi),
                visible=int((b & visible).sum()),
                associated=int((b & associated).sum()),
                wrong=int((b & wrong).sum()),
                missed=int((b & visible & ~associated).sum()),
                rmse_xy_m=float(np.sqrt(np.mean(dist[r] ** 2))) if n else float("nan"),
                rmse_yaw_deg=float(np.degrees(np.sqrt(np.mean(err[r, 2] ** 2)))) if n else float("nan"),
                nees_mean=float(nees[ok].mean()) if ok.any() else float("nan"),
                nees_lo=lo_b,
                nees_hi=hi_b,
            )
        )
    return out
