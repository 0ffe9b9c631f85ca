"""Benchmark: `toolkit sweep recipes/paper_table1.toml --seeds 3` (6 cells x 3 seeds = 18 fuse runs on the
embedded default scenario), wall time with 1 local worker, 2 local worker processes and a two-worker Dask
LocalCluster, in one run, as speed-ups over 1 worker. Target (issue 6): 2 workers >= 1.7x faster than 1.
A worker is one core (`--workers N` runs N cells at a time, each single-threaded); for reference one row is
one worker whose cells also run their three EKF nodes on both cores (TOOLKIT_FILTER_THREADS=2), which is
what a lone `toolkit fuse` does.

The sweeps run in this process (`run_sweep`), as from a script or a notebook: the local workers fork from
the fork server this process started (before the rounds), already warm. The last two rows are the same
sweep as a fresh `toolkit sweep` command each time (a new interpreter, whose fork server first warms up:
~0.6 s before the first cell), which is what a one-off command costs.

Each configuration runs into a fresh output folder (no cache hits); the scenario MCAP is generated once
beforehand (outputs/.cache), so every configuration pays the same input preparation. The numbers of
every run are checked to be identical. The configurations run in rounds, one after the other, and each
keeps its fastest round (--repeat, default 5), like the other benchmarks: interference from the other
processes of this shared machine only ever adds time. The 1- and 2-worker sweeps of a round run back to
back (in alternating order), so their ratio round by round compares them under the same load; its
median is printed beside the ratio of the fastest rounds, and so is the machine's own two-process
scaling in every round (a round in which a neighbour holds a core cannot show two cores' worth).

    python benchmarks/bench_sweep.py [--seeds 3] [--repeat 5] [--recipe recipes/paper_table1.toml] [--duration 300]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from toolkit.sweep.recipe import load_recipe
from toolkit.sweep.run import run_sweep

REPO = Path(__file__).resolve().parents[1]


def _spin(_: int) -> float:
    t0 = time.perf_counter()
    s = 0
    for i in range(4_000_000):
        s += i * i
    return time.perf_counter() - t0


def _stream(_: int) -> float:
    import numpy as np

    t0 = time.perf_counter()
    for _ in range(20):
        a = np.full(12_500_000, 1.0)  # 100 MB, allocated and written afresh like a fuse cell's arrays
        a *= 1.0001
    return time.perf_counter() - t0


def machine_scaling() -> tuple[float, float]:
    """Throughput of 2 concurrent processes over 1 for a CPU-bound and a memory-bound kernel (ideal: 2x)."""
    import multiprocessing

    out = []
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        for fn in (_spin, _stream):
            pool.map(fn, [0, 0])
            t0 = time.perf_counter()
            pool.map(fn, [0])
            one = time.perf_counter() - t0
            t0 = time.perf_counter()
            pool.map(fn, [0, 1])
            two = time.perf_counter() - t0
            out.append(2 * one / two)
    return out[0], out[1]


def _command(args: argparse.Namespace, workers: int, out: Path) -> float:
    """Wall time of a fresh `toolkit sweep` command (python -m toolkit, so the venv's own interpreter)."""
    cmd = [sys.executable, "-m", "toolkit", "sweep", str(args.recipe), "--seeds", str(args.seeds)]
    cmd += ["--workers", str(workers), "--out", str(out), "--force"]
    if args.duration:
        cmd += ["--set", f"input.scenario_duration_s={args.duration}"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", type=Path, default=REPO / "recipes" / "paper_table1.toml")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=None, help="scenario length (s); default: the recipe's")
    ap.add_argument("--repeat", type=int, default=5, help="rounds of every configuration; the fastest is kept")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON here")
    args = ap.parse_args()
    overrides = [f"input.scenario_duration_s={args.duration}"] if args.duration else []
    recipe = load_recipe(args.recipe, overrides)

    from toolkit.fuse import prepare_input, run_fuse

    t0 = time.perf_counter()
    inp = prepare_input(None, recipe.cells[0].config)  # generate + convert the scenario once (cached)
    print(f"scenario ready in {time.perf_counter() - t0:.1f} s ({os.cpu_count()} cores)")
    t0 = time.perf_counter()
    run_fuse(inp, recipe.cells[0].config)  # numba's on-disk cache up to date: workers load, never compile
    print(f"warm-up fuse run in this process: {time.perf_counter() - t0:.1f} s")
    from toolkit.sweep.executors import Task, open_executor

    t0 = time.perf_counter()
    with open_executor(workers=1) as session:  # every in-process round then meets a warm fork server
        session.run(divmod, 7, [Task("start", 2)])
    print(f"this process's fork server started and warmed up in {time.perf_counter() - t0:.1f} s")
    print(
        "this machine's own 2-process scaling right now: pure Python {:.2f}x, memory-bound numpy {:.2f}x".format(
            *machine_scaling()
        )
    )

    configs = [
        ("local, 1 worker", "local", 1, None),
        ("local, 2 workers", "local", 2, None),
        ("dask LocalCluster, 2", "dask", 2, None),
        # not a sweep setting: one worker whose cells also run their 3 EKF nodes on both cores, for reference
        ("local, 1 worker, 2 EKF threads", "local", 1, "2"),
        ("command, 1 worker", "command", 1, None),
        ("command, 2 workers", "command", 2, None),
    ]
    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    walls: dict[str, list[float]] = {name: [] for name, *_ in configs}
    best: dict[str, dict] = {}
    numbers = []
    machine: list[float] = []  # the machine's own 2-process scaling (pure Python), measured in every round
    try:
        for rnd in range(args.repeat):  # rounds of every configuration in turn: drift hits them alike
            # 1 and 2 workers back to back, in alternating order (1 2 | 2 1 | 1 2 ...): a trend in the
            # neighbours' load favours neither
            order = configs if rnd % 2 == 0 else [configs[1], configs[0], *configs[2:]]
            for name, executor, workers, threads in order:
                out = tmp / f"{name.replace(' ', '_').replace(',', '')}_{rnd}"
                if threads:
                    os.environ["TOOLKIT_FILTER_THREADS"] = threads  # exported values win over the sweep's
                t0 = time.perf_counter()
                try:
                    if executor == "command":
                        wall = _command(args, workers, out)
                        res = run_sweep(recipe, seeds=args.seeds, out_dir=out, write=False)  # its cached numbers
                    else:
                        res = run_sweep(
                            recipe, seeds=args.seeds, executor=executor, workers=workers, out_dir=out, force=True
                        )
                        wall = time.perf_counter() - t0
                finally:
                    os.environ.pop("TOOLKIT_FILTER_THREADS", None)
                assert res.failed == 0, [r.error for r in res.runs if not r.ok]
                nan_safe = {(r.cell.index, r.seed): {k: str(v) for k, v in r.metrics.items()} for r in res.runs}
                numbers.append(nan_safe)
                cells = sum(r.wall_s for r in res.runs)
                walls[name].append(wall)
                if name not in best or wall < best[name]["wall_s"]:
                    best[name] = {"config": name, "runs": len(res.runs), "wall_s": wall, "cell_s_sum": cells}
                print(f"round {rnd + 1}  {name:32s} {len(res.runs)} runs  wall {wall:6.2f} s  (cells {cells:6.2f} s)")
            machine.append(machine_scaling()[0])
            print(f"round {rnd + 1}  this machine's own 2-process scaling: {machine[-1]:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = [best[name] for name, *_ in configs]
    base = rows[0]["wall_s"]
    print(f"\nfastest of {args.repeat} rounds (interference from other processes only ever adds time):")
    print(f"{'configuration':32s} {'wall (s)':>9s} {'s per cell':>11s} {'speed-up vs 1 worker':>22s}  all rounds")
    for r in rows:
        r["speedup"] = (rows[4]["wall_s"] if r["config"].startswith("command") else base) / r["wall_s"]
        r["rounds_s"] = walls[r["config"]]
        per_cell = r["cell_s_sum"] / r["runs"]
        rounds = " ".join(f"{w:.2f}" for w in walls[r["config"]])
        print(f"{r['config']:32s} {r['wall_s']:9.2f} {per_cell:11.2f} {r['speedup']:21.2f}x  {rounds}")
    paired: dict[str, list[float]] = {}
    for one, two in ((configs[0][0], configs[1][0]), (configs[4][0], configs[5][0])):
        paired[two] = [a / b for a, b in zip(walls[one], walls[two], strict=True)]
        print(
            f"{two} vs 1, round by round: "
            + " ".join(f"{x:.2f}x" for x in paired[two])
            + f"  (median {statistics.median(paired[two]):.2f}x)"
        )
    print("this machine's own 2-process scaling, round by round: " + " ".join(f"{x:.2f}x" for x in machine))
    cmd_ratio = rows[4]["wall_s"] / rows[5]["wall_s"]
    print(
        "this machine's own 2-process scaling after the runs: pure Python {:.2f}x, memory-bound numpy {:.2f}x".format(
            *machine_scaling()
        )
    )
    identical = all(n == numbers[0] for n in numbers[1:])
    print(f"\nsame numbers from every executor: {identical}")
    local_median = statistics.median(paired[configs[1][0]])
    for label, ratio in (("fastest rounds", rows[1]["speedup"]), ("median of the round-by-round ratios", local_median)):
        print(f"target 2 local workers >= 1.7x, {label}: {'met' if ratio >= 1.7 else 'NOT met'} ({ratio:.2f}x)")
    print(
        f"as fresh commands: 2 workers {cmd_ratio:.2f}x faster than 1"
        f" (median of the round-by-round ratios {statistics.median(paired[configs[5][0]]):.2f}x)"
    )
    if args.json:
        figures = {"rows": rows, "identical": identical, "paired": paired, "machine_scaling": machine}
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
