"""End-to-end `toolkit fuse` on the default 300 s, 200 Hz scenario: wall time by stage, with and without
recording, as a speed-up over real time, in-process (warm) and as a user runs it (a fresh process).

Targets (issue 4): the filtering stages (EKF node 1, node 2, baseline) >= 300x real time; the whole
command with both recordings (.rrd and MCAP) >= 50x real time.

    python benchmarks/bench_fuse.py [--duration 300] [--repeat 3]

1. In-process, warm (the numba kernels and the recorders' modules loaded once): each stage of
   `run_fuse` (node 1, node 2 and the baseline run concurrently: their own wall times overlap, `filter`
   is the stage's wall time), each recorder alone, and `write_outputs` with both (in threads here: rerun is
   loaded in this process, so the forked .rrd writer the command uses is not safe).
2. Fresh processes: `python -m toolkit fuse` without and with both recordings, run with stderr on a
   pseudo-terminal so the command prints its per-stage wall times (the progress display a user sees);
   "start-up" is the interpreter and imports before the first stage, "exit" what follows the last one.
Medians of --repeat runs. Wall and CPU time are both shown: on a shared machine CPU time tells whether
a slow figure is this code or the neighbours. The scenario MCAP is generated and cached first (a one-off).
"""

from __future__ import annotations

import argparse
import os
import pty
import re
import resource
import select
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("load", "window", "raw_noise", "perception", "decimate", "node1", "node2", "baseline", "filter", "evaluate")
FRESH_STAGES = ("start-up", "load", "window", "raw_noise", "perception", "decimate", "filter", "evaluate", "record")


def _med(v: list[float]) -> float:
    return statistics.median(v) if v else float("nan")


def _row(label: str, wall: float, dur: float, cpu: float | None = None, note: str = "") -> str:
    speed = dur / wall if wall > 0 else float("inf")
    c = f"{cpu:8.3f}" if cpu is not None else " " * 8
    return f"  {label:<26} {wall:8.3f} {speed:10.0f}x {c}  {note}"


def in_process(mcap_in: Path, cfg, repeat: int, tmp: Path) -> tuple[dict[str, float], float, dict[str, float]]:
    """Warm in-process medians: stage -> wall s; the data's duration; cpu s of the totals."""
    from toolkit.fuse import prepare_input, run_fuse, write_outputs
    from toolkit.record.mcap_out import write_fuse_mcap
    from toolkit.record.rrd import RrdOptions, write_rrd

    opts = RrdOptions(covariance_rate_hz=cfg.record.covariance_rate_hz, covariance_sigma=cfg.record.covariance_sigma)
    res = run_fuse(prepare_input(mcap_in, cfg), cfg)  # warm-up: numba kernels, imports
    write_rrd(tmp / "w.rrd", res, force=True, options=opts)
    write_fuse_mcap(tmp / "w.mcap", res, force=True)
    rows: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}

    def add(key: str, wall: float, c: float | None = None) -> None:
        rows.setdefault(key, []).append(wall)
        if c is not None:
            cpu.setdefault(key, []).append(c)

    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_fuse(prepare_input(mcap_in, cfg), cfg)
        add("fuse (no recording)", time.perf_counter() - t0, time.process_time() - c0)
        for k in STAGES:
            add(k, res.timings_s.get(k, 0.0))
        t1, c1 = time.perf_counter(), time.process_time()
        write_rrd(tmp / "r.rrd", res, force=True, options=opts)
        add(".rrd alone", time.perf_counter() - t1, time.process_time() - c1)
        t2, c2 = time.perf_counter(), time.process_time()
        write_fuse_mcap(tmp / "r.mcap", res, force=True)
        add("MCAP alone", time.perf_counter() - t2, time.process_time() - c2)
        t3, c3 = time.perf_counter(), time.process_time()
        write_outputs(res, cfg, rrd=tmp / "b.rrd", mcap=tmp / "b.mcap", force=True)
        add("both, threads", time.perf_counter() - t3, time.process_time() - c3)
    med = {k: _med(v) for k, v in rows.items()}
    med["fuse + both recordings"] = med["fuse (no recording)"] + med["both, threads"]
    sizes = f".rrd {(tmp / 'b.rrd').stat().st_size / 1e6:.1f} MB, MCAP {(tmp / 'b.mcap').stat().st_size / 1e6:.1f} MB"
    med["_sizes"] = sizes  # type: ignore[assignment]
    return med, res.metrics["duration_s"], {k: _med(v) for k, v in cpu.items()}


# a finished stage of the progress display (toolkit/cli/progress.py), escape sequences removed:
# "  <label> <bar> [count] <seconds> s"
_LINE = re.compile(r"^\s*(?P<label>.+?)\s+[\u2501\u2578\u257a]+\s+(?:\S+\s+)?(?P<s>\d+\.\d+) s\s*$")
_ESCAPE = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def run_command(cmd: list[str]) -> tuple[float, float, dict[str, float]]:
    """One fresh `toolkit fuse` with stderr on a pseudo-terminal: (wall s, cpu s, stage -> wall s)."""
    from toolkit.cli.fuse import STAGE_LABELS

    by_label = {v: k for k, v in STAGE_LABELS.items()}
    master, slave = pty.openpty()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    chunks: list[bytes] = []
    first_stage_at = None
    while True:
        ready, _, _ = select.select([master], [], [], 0.05)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed its end
                break
            if not data:
                break
            if first_stage_at is None:
                first_stage_at = time.perf_counter() - t0  # the first progress line: start-up done
            chunks.append(data)
        elif proc.poll() is not None:
            break
    proc.communicate()
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    os.close(master)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{b''.join(chunks).decode(errors='replace')}")
    stages: dict[str, float] = {"start-up": first_stage_at or 0.0}
    text = _ESCAPE.sub("", b"".join(chunks).decode(errors="replace"))
    for line in re.split(r"[\r\n]+", text):
        m = _LINE.match(line)
        if m and m["label"] in by_label:
            stages[by_label[m["label"]]] = float(m["s"])
    stages["exit"] = max(0.0, wall - sum(stages.values()))
    return wall, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime, stages


def fresh(mcap_in: Path, duration: float, repeat: int, tmp: Path) -> dict[str, tuple[float, float, dict[str, float]]]:
    exe = [sys.executable, "-m", "toolkit", "fuse", str(mcap_in), "--set", f"input.scenario_duration_s={duration:g}"]
    variants = {
        "no recording": exe,
        ".rrd + MCAP": [*exe, "--record", str(tmp / "c.rrd"), "--mcap", str(tmp / "c.mcap"), "--force"],
    }
    runs: dict[str, list] = {k: [] for k in variants}
    for _ in range(repeat):  # interleaved, so a busy spell of the machine hits both alike
        for k, cmd in variants.items():
            runs[k].append(run_command(cmd))
    out = {}
    for k, rs in runs.items():
        stages = {s: _med([r[2].get(s, 0.0) for r in rs]) for s in (*FRESH_STAGES, "exit")}
        out[k] = (_med([r[0] for r in rs]), _med([r[1] for r in rs]), stages)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from toolkit.config import load_config
    from toolkit.fuse import default_scenario_mcap

    cfg = load_config(None, [f"input.scenario_duration_s={args.duration:g}"])
    t = time.perf_counter()
    mcap_in = default_scenario_mcap(cfg.input.scenario_duration_s, cfg.input.scenario_seed)
    print(f"scenario: {mcap_in} ({mcap_in.stat().st_size / 1e6:.1f} MB; ready in {time.perf_counter() - t:.1f} s)")
    print(f"machine: {os.cpu_count()} cores, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")

    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        cmd = fresh(mcap_in, args.duration, args.repeat, tmp)
        med, dur, cpu = in_process(mcap_in, cfg, args.repeat, tmp)

    head = f"  {'':<26} {'wall s':>8} {'x real':>11} {'cpu s':>8}"
    print(f"\nin-process, warm, median of {args.repeat} ({dur:.1f} s of data):")
    print(head)
    for k in (*STAGES, "fuse (no recording)", ".rrd alone", "MCAP alone", "both, threads"):
        note = "own wall time, concurrent with the other nodes" if k in ("node1", "node2", "baseline") else ""
        if k == "filter":
            note = "the stage: node 1, node 2, baseline"
        print(_row(k, med[k], dur, cpu.get(k), note))
    print(_row("fuse + both recordings", med["fuse + both recordings"], dur))
    print(f"  recordings: {med['_sizes']}")

    print(f"\n`toolkit fuse` in a fresh process, median of {args.repeat}:")
    print(f"  {'stage':<26} " + " ".join(f"{k:>22}" for k in cmd))
    for s in (*FRESH_STAGES, "exit"):
        cells = []
        for _wall, _cpu, stages in cmd.values():
            v = stages.get(s, 0.0)
            speed = dur / v if v > 0 else float("inf")
            cells.append(f"{v:8.2f} s {speed:9.0f}x" if s != "record" or v else "")
        print(f"  {s:<26} " + " ".join(f"{c:>22}" for c in cells))
    print(
        f"  {'whole command':<26} "
        + " ".join(f"{f'{w:8.2f} s {dur / w:9.0f}x':>22}" for w, _c, _s in cmd.values())
        + "\n"
        + f"  {'  (cpu s)':<26} "
        + " ".join(f"{f'{c:8.2f} s':>22}" for _w, c, _s in cmd.values())
    )

    filt = med["filter"]
    whole = cmd[".rrd + MCAP"][0]
    print("\ntargets:")
    checks = (
        ("filtering stages, in-process", dur / filt, 300),
        ("filtering stages, fresh", dur / cmd[".rrd + MCAP"][2]["filter"], 300),
        ("whole command, fresh", dur / whole, 50),
    )
    for label, speed, target in checks:
        verdict = "met" if speed >= target else "MISSED"
        print(f"  {label:<29} {speed:6.0f}x real time (target >= {target}x): {verdict}")


if __name__ == "__main__":
    main()
