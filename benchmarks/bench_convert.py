"""`toolkit convert` side by side with `rosbags-convert --dst-storage mcap`, same input, same run.

For each scenario length (default 300 s, the default scenario, and 1200 s to show that memory does not grow
with the bag), writes the two Ford bags with `toolkit.ford.synth`, then converts them with both tools, each in
its own subprocess, and reports wall time, messages/s, input MB/s and the peak RSS of that process (wait4).

    python benchmarks/bench_convert.py [--durations 300 1200] [--workdir DIR] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GNU_TIME = Path("/usr/bin/time")


def run_measured(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, int]:
    """(wall seconds, peak RSS bytes) of one subprocess (see run_measured_cpu)."""
    wall, rss, _cpu = run_measured_cpu(cmd, env)
    return wall, rss


def run_measured_cpu(
    cmd: list[str], env: dict[str, str] | None = None, cwd: Path | None = None
) -> tuple[float, int, float]:
    """(wall seconds, peak RSS bytes, CPU seconds user + system of all its threads) of one subprocess.

    The peak RSS comes from GNU time when present (its child is forked from a tiny process; a child forked
    from this Python process would count our own pages too), else from wait4; the CPU time from wait4 (it
    counts the children GNU time waited for). CPU time is the figure to compare on a shared machine, where
    wall time measures the neighbours too.
    """
    rss_file = None
    if GNU_TIME.exists():
        fd, rss_file = tempfile.mkstemp(suffix=".rss")
        os.close(fd)
        cmd = [str(GNU_TIME), "-f", "%M", "-o", rss_file, *cmd]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    cpu = usage.ru_utime + usage.ru_stime
    err = proc.stderr.read().decode() if proc.stderr else ""
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({code}): {err[-2000:]}")
    if rss_file is not None:
        rss = int(Path(rss_file).read_text().split()[-1]) * 1024
        os.unlink(rss_file)
        return wall, rss, cpu
    return wall, usage.ru_maxrss * 1024, cpu


def message_count(bags: list[Path]) -> int:
    from toolkit.io.bag1 import Bag1

    n = 0
    for b in bags:
        with Bag1(b) as bag:
            n += bag.message_count
    return n


def bench(duration_s: float, workdir: Path, repeat: int) -> dict:
    d = workdir / f"d{int(duration_s)}"
    venv_bin = Path(sys.executable).parent
    # the bags are written by `toolkit synth` in its own process, so this process stays small
    subprocess.run(
        [str(venv_bin / "toolkit"), "synth", str(d), "--duration", str(duration_s), "--force"],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    bags = sorted(d.glob("*-V[12]-Log1.bag"))
    n_msgs = message_count(bags)
    in_mb = sum(b.stat().st_size for b in bags) / 1e6
    rows = {}
    for name in ("toolkit", "rosbags-convert"):
        best = None
        for _ in range(repeat):
            if name == "toolkit":
                out = d / "toolkit.mcap"
                cmd = [str(venv_bin / "toolkit"), "convert", *map(str, bags), "-o", str(out), "--force"]
            else:
                out = d / "rosbags_out"
                shutil.rmtree(out, ignore_errors=True)
                cmd = [str(venv_bin / "rosbags-convert"), "--src", *map(str, bags), "--dst", str(out)]
                cmd += ["--dst-storage", "mcap"]
            wall, rss = run_measured(cmd)
            size = out.stat().st_size if out.is_file() else sum(p.stat().st_size for p in out.rglob("*"))
            if best is None or wall < best["wall_s"]:
                best = {"wall_s": wall, "peak_rss_mb": rss / 1e6, "out_mb": size / 1e6}
        best["msg_per_s"] = n_msgs / best["wall_s"]
        best["in_mb_per_s"] = in_mb / best["wall_s"]
        rows[name] = best
    shutil.rmtree(d, ignore_errors=True)
    return {"duration_s": duration_s, "messages": n_msgs, "input_mb": in_mb, **rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--durations", type=float, nargs="+", default=[300.0, 1200.0])
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=1, help="runs per tool; the fastest is reported")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_convert_"))
    work.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        # one short conversion first: compiles (once per install) and caches the numba kernels, which
        # would otherwise be timed as part of the first scenario
        warm = work / "warm"
        venv_bin = Path(sys.executable).parent
        subprocess.run(
            [str(venv_bin / "toolkit"), "synth", str(warm), "--duration", "5", "--force"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        subprocess.run(
            [
                str(venv_bin / "toolkit"),
                "convert",
                *map(str, sorted(warm.glob("*.bag"))),
                "-o",
                str(warm / "w.mcap"),
                "--force",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        shutil.rmtree(warm, ignore_errors=True)
        for dur in args.durations:
            results.append(bench(dur, work, args.repeat))
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    head = f"{'scenario':>9} {'messages':>9} {'in MB':>7} | {'tool':<16} {'wall s':>7} {'msg/s':>9} {'MB/s':>7}"
    print(head + f" {'peak RSS MB':>11} {'out MB':>7}")
    for r in results:
        for name in ("toolkit", "rosbags-convert"):
            x = r[name]
            print(
                f"{r['duration_s']:>8.0f}s {r['messages']:>9} {r['input_mb']:>7.1f} | {name:<16} {x['wall_s']:>7.2f} "
                f"{x['msg_per_s']:>9.0f} {x['in_mb_per_s']:>7.1f} {x['peak_rss_mb']:>11.0f} {x['out_mb']:>7.1f}"
            )
        ratio = r["toolkit"]["msg_per_s"] / r["rosbags-convert"]["msg_per_s"]
        print(f"{'':>28} | toolkit / rosbags-convert message rate: {ratio:.2f}x")
    if len(results) > 1:
        a, b = results[0], results[-1]
        for name in ("toolkit", "rosbags-convert"):
            g = b[name]["peak_rss_mb"] / a[name]["peak_rss_mb"]
            print(
                f"peak RSS growth {name} ({a['duration_s']:.0f}s -> {b['duration_s']:.0f}s bags, "
                f"{b['input_mb'] / a['input_mb']:.1f}x input): {g:.2f}x"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
