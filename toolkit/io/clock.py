"""Host clock -> GPS time offset of a vehicle's log, estimated robustly from /gps_time pairs.

Each sensor_msgs/TimeReference carries the host clock (header.stamp) and the GPS time (time_ref). The
offset host - GPS is a constant per log; single pairs jitter (tens of us) and a few can be far off (a
delayed message, a GPS glitch). The estimate is the median of the differences after rejecting those more
than `k` robust standard deviations (1.4826 MAD) from the first median; its spread is the MAD-based
standard deviation of the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError

MAD_TO_SIGMA = 1.482602218505602
MIN_SPREAD_NS = 1_000  # a floor for the rejection threshold, so identical samples do not reject everything


@dataclass(frozen=True)
class ClockOffset:
    """host_minus_gps_ns: subtract it from a host time to get GPS time; spread_ns: robust std of one pair."""

    host_minus_gps_ns: int
    spread_ns: float
    n_samples: int
    n_outliers: int

    def as_metadata(self) -> dict[str, str]:
        return {
            "host_minus_gps_ns": str(self.host_minus_gps_ns),
            "host_minus_gps_s": f"{self.host_minus_gps_ns / 1e9:.9f}",
            "spread_ns": f"{self.spread_ns:.1f}",
            "samples": str(self.n_samples),
            "outliers": str(self.n_outliers),
        }


def estimate_offset(host_ns: np.ndarray, gps_ns: np.ndarray, k: float = 5.0, name: str = "log") -> ClockOffset:
    """Robust host - GPS offset from paired stamps (int64 ns arrays of equal length)."""
    host_ns = np.asarray(host_ns, dtype=np.int64)
    gps_ns = np.asarray(gps_ns, dtype=np.int64)
    if host_ns.shape != gps_ns.shape or host_ns.ndim != 1:
        raise ValueError("host_ns and gps_ns must be 1-D arrays of equal length")
    if host_ns.size == 0:
        raise InputError(f"{name}: no /gps_time messages; the host-to-GPS clock offset cannot be estimated")
    d = host_ns - gps_ns
    base = int(np.median(d[: min(d.size, 1001)]).round())
    r = (d - base).astype(np.float64)  # small numbers: exact in float64 even when |d| ~ 1e18
    med = float(np.median(r))
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(r - med)))
    keep = np.abs(r - med) <= max(k * sigma, MIN_SPREAD_NS)
    inl = r[keep]
    med = float(np.median(inl))
    spread = MAD_TO_SIGMA * float(np.median(np.abs(inl - med)))
    return ClockOffset(base + round(med), spread, int(d.size), int(d.size - inl.size))
