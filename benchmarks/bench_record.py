"""Writing a fuse run to .rrd: columnar `send_columns` vs per-row `rr.log`, same data, same run, as a ratio.

Both paths write the same poses (Transform3D: translation + quaternion) and the same scalar series (Scalars) of
a real fuse run (the default scenario through `toolkit.fuse.run_fuse`) to a file sink on the `gps_time`
timestamp timeline, flush included. The per-row path is timed once on the first `--row-limit` rows of each series
(it is far too slow for all of them), the columnar path best of 3, on those rows and on all rows; compared as
rows per second. Then the whole `write_rrd` of the run
is timed and the file size reported.

    python benchmarks/bench_record.py [--duration 300] [--row-limit 5000]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def fuse_result(duration_s: float):
    from toolkit import fuse
    from toolkit.config import FuseConfig

    cfg = FuseConfig()
    cfg = replace(cfg, input=replace(cfg.input, scenario_duration_s=max(duration_s, 1.0), duration_s=duration_s))
    return fuse.run_fuse(fuse.prepare_input(None, cfg), cfg)


def _timestamps(t_ns: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(t_ns, dtype=np.int64).view("datetime64[ns]")


def write_columnar(path: Path, poses: dict, scalars: dict) -> float:
    """Seconds to send every series with one send_columns call each, flushed to the file."""
    import rerun as rr

    t0 = time.perf_counter()
    rec = rr.RecordingStream("bench_record_columnar")
    rec.save(path)
    for name, (t, p, q) in poses.items():
        rec.send_columns(
            f"pose/{name}",
            indexes=[rr.TimeColumn("gps_time", timestamp=_timestamps(t))],
            columns=rr.Transform3D.columns(translation=p, quaternion=q),
        )
    for name, (t, v) in scalars.items():
        rec.send_columns(
            f"scalar/{name}",
            indexes=[rr.TimeColumn("gps_time", timestamp=_timestamps(t))],
            columns=rr.Scalars.columns(scalars=v),
        )
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - t0


def write_per_row(path: Path, poses: dict, scalars: dict) -> float:
    """Seconds to log every row with set_time + log (the row-oriented API), flushed to the file."""
    import rerun as rr

    t0 = time.perf_counter()
    rec = rr.RecordingStream("bench_record_per_row")
    rec.save(path)
    for name, (t, p, q) in poses.items():
        stamps = _timestamps(t)
        for i in range(len(t)):
            rec.set_time("gps_time", timestamp=stamps[i])
            rec.log(f"pose/{name}", rr.Transform3D(translation=p[i], quaternion=q[i]))
    for name, (t, v) in scalars.items():
        stamps = _timestamps(t)
        for i in range(len(t)):
            rec.set_time("gps_time", timestamp=stamps[i])
            rec.log(f"scalar/{name}", rr.Scalars(v[i]))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - t0


def series_of(result, origin: np.ndarray, limit: int | None) -> tuple[dict, dict, int]:
    """The run's poses and error / NIS series as plain arrays (float32 local positions), first `limit` rows."""
    cut = slice(None) if limit is None else slice(0, limit)
    poses = {
        name: (tr.t_ns[cut], (tr.p[cut] - origin).astype(np.float32), tr.q[cut].astype(np.float32))
        for name, tr in result.streams.items()
    }
    scalars = {f"trans/{k}": (e.t_ns[cut], e.trans_err_m[cut]) for k, e in result.errors.items()}
    scalars |= {f"nis/{k}": (d.t_ns[cut], d.nis[cut]) for k, d in result.diagnostics.items()}
    rows = sum(len(t) for t, *_ in poses.values()) + sum(len(t) for t, _ in scalars.values())
    return poses, scalars, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0, help="seconds of the default scenario")
    ap.add_argument("--row-limit", type=int, default=5000, help="rows per series for the per-row path")
    args = ap.parse_args()

    import rerun as rr  # noqa: F401  (import cost kept out of the timings)

    from toolkit.record.rrd import write_rrd

    t = time.perf_counter()
    result = fuse_result(args.duration)
    print(f"fuse run ({args.duration:g} s scenario): {time.perf_counter() - t:.1f} s")
    origin = np.asarray(result.origin_enu_m, np.float64)

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        poses, scalars, rows = series_of(result, origin, None)
        poses_l, scalars_l, rows_l = series_of(result, origin, args.row_limit)
        write_columnar(work / "warmup.rrd", poses_l, scalars_l)  # first sink of the process pays a start-up
        col_s = min(write_columnar(work / f"columnar{i}.rrd", poses, scalars) for i in range(3))
        col_l_s = min(write_columnar(work / f"columnar_limited{i}.rrd", poses_l, scalars_l) for i in range(3))
        row_s = write_per_row(work / "per_row.rrd", poses_l, scalars_l)

        col_rate, col_l_rate, row_rate = rows / col_s, rows_l / col_l_s, rows_l / row_s
        print(f"send_columns, all {rows} rows:         {col_s:8.3f} s  {col_rate:12,.0f} rows/s")
        print(f"send_columns, same {rows_l} rows as below: {col_l_s:8.3f} s  {col_l_rate:12,.0f} rows/s")
        print(f"rr.log per row, {rows_l} rows:        {row_s:8.3f} s  {row_rate:12,.0f} rows/s")
        print(f"ratio (rows/s, send_columns on all rows / rr.log): {col_rate / row_rate:,.0f}x")
        print(f"ratio (rows/s, same rows):                         {col_l_rate / row_rate:,.0f}x")

        out = work / "run.rrd"
        t = time.perf_counter()
        write_rrd(out, result)
        wall = time.perf_counter() - t
        size_mb = os.path.getsize(out) / 1e6
        print(
            f"write_rrd of the whole run: {wall:.2f} s, {size_mb:.1f} MB "
            f"({result.metrics.get('duration_s', args.duration):g} s of data: "
            f"{result.metrics.get('duration_s', args.duration) / wall:.0f}x real time)"
        )


if __name__ == "__main__":
    main()
