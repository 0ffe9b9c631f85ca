"""End-to-end `toolkit fuse` on the default 300 s, 200 Hz scenario: wall time by stage, with and without
recording, as a speed-up over real time.

Targets (issue 4): the filtering stages (EKF node 1, node 2, baseline) >= 300x real time; the whole
command with both recordings (.rrd and MCAP) >= 50x real time.

    python benchmarks/bench_fuse.py [--duration 300] [--repeat 3]

Wall and CPU time are both shown: on a shared machine the CPU time is the better estimate of an idle
machine's wall time (the pipeline is single-threaded). In-process figures (warm: the numba kernels
loaded once) per stage, then the command as a user runs
it (a fresh `toolkit fuse` process: interpreter start, imports, numba cache load included), without
and with both recordings. The scenario MCAP is generated and cached first (not timed: a one-off).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("load", "window", "raw_noise", "perception", "decimate", "node1", "node2", "baseline", "evaluate")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from toolkit.config import load_config
    from toolkit.pipeline import default_scenario_mcap, prepare_input, run_fuse
    from toolkit.record.mcap_out import write_fuse_mcap
    from toolkit.record.rrd import RrdOptions, write_rrd

    cfg = load_config(None, [f"input.scenario_duration_s={args.duration:g}"])
    t = time.perf_counter()
    mcap_in = default_scenario_mcap(cfg.input.scenario_duration_s, cfg.input.scenario_seed)
    print(f"scenario: {mcap_in} ({mcap_in.stat().st_size / 1e6:.1f} MB; ready in {time.perf_counter() - t:.1f} s)")

    run_fuse(prepare_input(mcap_in, cfg), cfg)  # warm-up: numba kernels, imports
    rows: dict[str, list[float]] = {k: [] for k in (*STAGES, "filter", "fuse_total", "record_rrd", "record_mcap")}
    dur = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        cpu: dict[str, list[float]] = {"fuse_total": [], "record_rrd": [], "record_mcap": []}
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            inp = prepare_input(mcap_in, cfg)
            res = run_fuse(inp, cfg)
            rows["fuse_total"].append(time.perf_counter() - t0)
            cpu["fuse_total"].append(time.process_time() - c0)
            for k in (*STAGES, "filter"):
                rows[k].append(res.timings_s[k])
            t1, c1 = time.perf_counter(), time.process_time()
            opts = RrdOptions(
                covariance_rate_hz=cfg.record.covariance_rate_hz, covariance_sigma=cfg.record.covariance_sigma
            )
            write_rrd(Path(tmp) / "r.rrd", res, force=True, options=opts)
            t2, c2 = time.perf_counter(), time.process_time()
            write_fuse_mcap(Path(tmp) / "r.mcap", res, force=True)
            t3, c3 = time.perf_counter(), time.process_time()
            cpu["record_rrd"].append(c2 - c1)
            cpu["record_mcap"].append(c3 - c2)
            rows["record_rrd"].append(t2 - t1)
            rows["record_mcap"].append(t3 - t2)
            dur = res.metrics["duration_s"]
            sizes = ((Path(tmp) / "r.rrd").stat().st_size / 1e6, (Path(tmp) / "r.mcap").stat().st_size / 1e6)
        n_msgs = {k: len(v) for k, v in res.streams.items()}

        print(f"\nin-process, warm, median of {args.repeat} ({dur:.1f} s of data, {sum(n_msgs.values())} poses):")
        print(f"  {'stage':<14} {'wall s':>8} {'x real time':>12} {'cpu s':>8}")
        for k, v in rows.items():
            med = statistics.median(v)
            c = f"{statistics.median(cpu[k]):8.3f}" if k in cpu else ""
            print(f"  {k:<14} {med:8.3f} {dur / med if med > 0 else float('inf'):12.0f} {c}")
        both = (
            statistics.median(rows["fuse_total"])
            + statistics.median(rows["record_rrd"])
            + statistics.median(rows["record_mcap"])
        )
        print(f"  {'fuse+records':<14} {both:8.3f} {dur / both:12.0f}")
        print(f"  recordings: .rrd {sizes[0]:.1f} MB, MCAP {sizes[1]:.1f} MB")

        # the command as a user runs it: a fresh process each time
        exe = [
            sys.executable,
            "-m",
            "toolkit",
            "fuse",
            str(mcap_in),
            "--set",
            f"input.scenario_duration_s={args.duration:g}",
        ]
        env = dict(os.environ)
        cmd_rows, cmd_cpu = {}, {}
        for label, extra in (
            ("command, no recording", []),
            ("command, .rrd + MCAP", ["--record", f"{tmp}/c.rrd", "--mcap", f"{tmp}/c.mcap", "--force"]),
        ):
            walls, cpus = [], []
            for _ in range(args.repeat):
                t, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
                subprocess.run([*exe, *extra], check=True, capture_output=True, env=env)
                r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                walls.append(time.perf_counter() - t)
                cpus.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
            cmd_rows[label] = statistics.median(walls)
            cmd_cpu[label] = statistics.median(cpus)
        print(f"\n`toolkit fuse` in a fresh process (median of {args.repeat}):")
        for label, w in cmd_rows.items():
            print(f"  {label:<24} {w:7.2f} s {dur / w:8.0f}x real time   (cpu {cmd_cpu[label]:.2f} s)")

    filt = statistics.median(rows["filter"])
    whole = cmd_rows["command, .rrd + MCAP"]
    print("\ntargets:")
    for label, speed, target in (("filtering stages", dur / filt, 300), ("whole command", dur / whole, 50)):
        verdict = "met" if speed >= target else "MISSED"
        print(f"  {label:<17} {speed:6.0f}x real time (target >= {target}x): {verdict}")


if __name__ == "__main__":
    main()
