"""Summary statistics of an error series, with rpg_trajectory_evaluation's names and definitions."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Stats:
    """rmse, mean, median, std (population, as rpg and evo), min, max of a series; NaN when empty."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    num_samples: int

    def to_dict(self) -> dict[str, float | int]:
        """rpg's YAML layout: {rmse, mean, median, std, min, max, num_samples}."""
        return asdict(self)


def compute_stats(values: np.ndarray) -> Stats:
    """Statistics of a 1-D series (non-finite entries are an error of the caller, not skipped)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    n = len(v)
    if n == 0:
        nan = float("nan")
        return Stats(nan, nan, nan, nan, nan, nan, 0)
    return Stats(
        rmse=float(np.sqrt(np.dot(v, v) / n)),
        mean=float(np.mean(v)),
        median=float(np.median(v)),
        std=float(np.std(v)),
        min=float(np.min(v)),
        max=float(np.max(v)),
        num_samples=n,
    )
