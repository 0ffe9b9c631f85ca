"""Monte-Carlo statistics of a sweep's metrics: mean, std and the 95 % Student-t interval of the mean."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class MetricStats:
    """Monte-Carlo statistics of one metric over the seeds of a cell (95 % Student-t interval of the mean)."""

    n: int
    mean: float
    std: float
    ci95_lo: float
    ci95_hi: float

    @property
    def half_width(self) -> float:
        return (self.ci95_hi - self.ci95_lo) / 2.0


def to_float(v: Any) -> float:
    """A metric value as a float; what is not a number becomes NaN."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


@functools.cache
def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t with `df` degrees of freedom (scipy.special: scipy.stats costs ~1 s
    to import, and a sweep's report asks for the same few quantiles thousands of times)."""
    from scipy.special import stdtrit

    return float(stdtrit(df, 0.975))


def monte_carlo(samples: Sequence[Mapping[str, float]]) -> dict[str, MetricStats]:
    """Mean, sample std and the 95 % confidence interval of the mean (Student t) of every metric."""
    import numpy as np

    names = dict.fromkeys(name for s in samples for name in s)
    if not names:
        return {}
    # one (metric, sample) matrix, reduced along its contiguous rows: the sums are numpy's pairwise sums of
    # each metric's values, as x.mean() / x.std() of the metric alone would give (a sweep has ~400 metrics)
    nan = math.nan
    x = np.array([[to_float(s.get(name)) for s in samples] for name in names], dtype=float)  # None -> NaN
    ok = np.isfinite(x)
    n = ok.sum(axis=1)
    x = np.where(ok, x, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = x.sum(axis=1) / n
        dev = np.where(ok, x - mean[:, None], 0.0)
        std = np.sqrt((dev * dev).sum(axis=1) / (n - 1))
    out: dict[str, MetricStats] = {}
    for name, k, m, sd in zip(names, n.tolist(), mean.tolist(), std.tolist(), strict=True):
        if k == 0:
            out[name] = MetricStats(0, nan, nan, nan, nan)
        elif k == 1:
            out[name] = MetricStats(1, m, nan, nan, nan)
        else:
            half = t_quantile_975(k - 1) * sd / math.sqrt(k)
            out[name] = MetricStats(k, m, sd, m - half, m + half)
    return out
