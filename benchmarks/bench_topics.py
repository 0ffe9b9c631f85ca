"""The one topic reader (toolkit.io.topics, decoding with toolkit.ros.columns) beside rosbags, on the same file.

`synth` writes a scenario's two bags and `convert` the MCAP (ROS 2); then every topic of the V1 bag and of
the MCAP is read whole, by `open_topics(...).read(...)` and by rosbags' AnyReader (deserialize every
message), interleaved in one process, CPU time best of --repeat: messages/s and the ratio. The first read
of a fresh process is shown too (no numba: nothing is compiled).

    python benchmarks/bench_topics.py [--duration 60] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent  # the tree measured: this checkout, or $PYTHONPATH's


def toolkit_read(path: Path) -> int:
    from toolkit.io.topics import open_topics

    with open_topics(path) as src:  # messages, not rows: a TFMessage has a row per transform
        return sum(
            len(td) if td.message is None else len(np.unique(td.message)) for td in src.read(list(src.topics)).values()
        )


def rosbags_read(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    from toolkit.ros.typestores import ros1_typestore

    n = 0
    with AnyReader([path], default_typestore=ros1_typestore()) as reader:
        for conn, _t, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def best_cpu(fn, path: Path, repeat: int) -> tuple[float, int]:
    best, n = float("inf"), 0
    for _ in range(repeat):
        t0 = time.process_time()
        n = fn(path)
        best = min(best, time.process_time() - t0)
    return best, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT))}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        env["TOOLKIT_CACHE_DIR"] = str(work / "cache")
        run = {"cwd": work, "env": env, "check": True, "capture_output": True}
        subprocess.run([sys.executable, "-m", "toolkit", "synth", "sc", "--duration", str(args.duration)], **run)
        bags = sorted((work / "sc").glob("*.bag"))
        subprocess.run([sys.executable, "-m", "toolkit", "convert", *map(str, bags), "-o", "s.mcap"], **run)
        first = subprocess.run(
            [
                sys.executable,
                "-c",
                f"import time; from bench_topics import toolkit_read; t = time.process_time(); "
                f"toolkit_read({str(work / 's.mcap')!r}); print(time.process_time() - t)",
            ],
            cwd=Path(__file__).parent,  # bench_topics importable; the toolkit from PYTHONPATH
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
        print(f"{args.duration:.0f} s scenario; CPU s, best of {args.repeat}")
        print(f"  first read in a fresh process (MCAP, imports excluded): {float(first.stdout):.3f} s")
        print(f"  {'file':<10} {'messages':>9} {'toolkit s':>10} {'rosbags s':>10} {'toolkit msg/s':>14} {'ratio':>7}")
        for label, path in (("bag (V1)", bags[0]), ("MCAP", work / "s.mcap")):
            ours, n = best_cpu(toolkit_read, path, args.repeat)
            peer, m = best_cpu(rosbags_read, path, args.repeat)
            assert n == m, (n, m)
            print(f"  {label:<10} {n:>9} {ours:>10.3f} {peer:>10.3f} {n / ours:>14,.0f} {peer / ours:>6.0f}x")


if __name__ == "__main__":
    main()
