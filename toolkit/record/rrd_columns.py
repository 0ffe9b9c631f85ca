"""Columnar writing shared by the fuse recording's sections (rrd, rrd_detection): stamps and scalar series."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from toolkit.record import rrd_paths as paths

if TYPE_CHECKING:
    import rerun as rr


def time_column(rr: Any, t_ns: np.ndarray) -> rr.TimeColumn:
    """The recording's timeline column of int64 ns stamps."""
    return rr.TimeColumn(paths.TIMELINE, timestamp=np.ascontiguousarray(t_ns, dtype=np.int64).view("datetime64[ns]"))


def log_scalars(
    rec: rr.RecordingStream, rr: Any, entity: str, t_ns: np.ndarray, values: np.ndarray, style: Any
) -> None:
    """Rows of k scalars each (one series per column; 1-D values: one series), rows without any finite value
    dropped (a gap, not a spike), and the series' `style`."""
    v = np.asarray(values, np.float64)
    v = v[:, None] if v.ndim == 1 else v
    keep = np.isfinite(v).any(axis=1)
    if not keep.any():
        return
    rec.send_columns(
        entity,
        indexes=[time_column(rr, np.asarray(t_ns, np.int64)[keep])],
        columns=rr.Scalars.columns(scalars=v[keep].reshape(-1)).partition(np.full(int(keep.sum()), v.shape[1])),
    )
    rec.log(entity, style, static=True)
