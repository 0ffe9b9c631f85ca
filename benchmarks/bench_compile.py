"""What numba compiling costs a first `toolkit fuse`: per compiled function, and the fresh vs warm fuse time.

Each measurement runs in a fresh subprocess with its own NUMBA_CACHE_DIR (empty = a fresh clone) and its own
TOOLKIT_CACHE_DIR. Per-function figures come from numba's "numba:compile" events, timed in the compiling
thread's CPU time (robust to a loaded machine) and wall time; "self" excludes the nested compilations of the
functions it calls (which get rows of their own), so the self column adds up to the total.

    python benchmarks/bench_compile.py                     # on a 40 s synthetic scenario (quick)
    python benchmarks/bench_compile.py --default           # also the README's first command (300 s default)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _child(input_path: str | None, out: str) -> None:
    """In a fresh process: run fuse's stages in-process and record every numba compilation."""
    from numba.core import event as ev

    records: list[dict] = []
    stacks: dict[int, list[list]] = {}

    class Timer(ev.Listener):
        def on_start(self, event: ev.Event) -> None:
            stacks.setdefault(threading.get_ident(), []).append([time.thread_time(), time.perf_counter(), 0.0])

        def on_end(self, event: ev.Event) -> None:
            stack = stacks[threading.get_ident()]
            c0, w0, nested = stack.pop()
            cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
            if stack:
                stack[-1][2] += cpu
            d = event.data["dispatcher"]
            name = f"{d.py_func.__module__}.{d.py_func.__qualname__}"
            sig = ", ".join(str(a) for a in event.data["args"])
            records.append({"name": name, "sig": sig, "cpu": cpu, "self_cpu": cpu - nested, "wall": wall})

    ev.register("numba:compile", Timer())
    t0 = time.perf_counter()
    from toolkit.config import load_config
    from toolkit.fuse import prepare_input, run_fuse

    cfg = load_config(None, [])
    t1 = time.perf_counter()
    inp = prepare_input([Path(input_path)] if input_path else None, cfg, lambda stage: None)
    t2 = time.perf_counter()
    run_fuse(inp, cfg, lambda stage: None)
    t3 = time.perf_counter()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    doc = {
        "records": records,
        "import_s": t1 - t0,
        "prepare_s": t2 - t1,
        "fuse_s": t3 - t2,
        "cpu_s": ru.ru_utime + ru.ru_stime,
    }
    Path(out).write_text(json.dumps(doc))


def run_child(tree: Path, numba_dir: Path, cache_dir: Path, input_path: str | None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(numba_dir), TOOLKIT_CACHE_DIR=str(cache_dir))
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = f.name
    bench = str(ROOT / "benchmarks")
    code = f"import sys; sys.path.insert(0, {bench!r}); import bench_compile as b; b._child({input_path!r}, {out!r})"
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    doc = json.loads(Path(out).read_text())
    os.unlink(out)
    return doc


def run_cli(tree: Path, numba_dir: Path, cache_dir: Path, args: list[str], cwd: Path) -> tuple[float, float, str]:
    """Wall and CPU seconds of `python -m toolkit ARGS`, and its output."""
    env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(numba_dir), TOOLKIT_CACHE_DIR=str(cache_dir))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "toolkit", *args], env=env, cwd=cwd, capture_output=True, text=True, check=True
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.stdout + proc.stderr


def table(doc: dict) -> str:
    """Per function: specializations compiled, self CPU s, inclusive CPU s, wall s."""
    agg: dict[str, list] = {}
    for r in doc["records"]:
        a = agg.setdefault(r["name"], [0, 0.0, 0.0, 0.0])
        a[0] += 1
        a[1] += r["self_cpu"]
        a[2] += r["cpu"]
        a[3] += r["wall"]
    lines = [f"{'function':48s} {'specs':>5s} {'self cpu s':>10s} {'incl cpu s':>10s} {'wall s':>8s}"]
    for name, (n, s, c, w) in sorted(agg.items(), key=lambda kv: -kv[1][1]):
        lines.append(f"{name.removeprefix('toolkit.'):48s} {n:5d} {s:10.2f} {c:10.2f} {w:8.2f}")
    total = sum(a[1] for a in agg.values())
    lines.append(f"{'total':48s} {sum(a[0] for a in agg.values()):5d} {total:10.2f}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=ROOT, help="checkout to measure (default: this repo)")
    ap.add_argument("--input", help="converted MCAP to fuse (default: a 40 s synthetic scenario made here)")
    ap.add_argument("--default", action="store_true", help="also time the README's first command (300 s default)")
    ap.add_argument("--json", type=Path, help="write the raw figures here")
    args = ap.parse_args()
    tree = args.tree.resolve()
    work = Path(tempfile.mkdtemp(prefix="bench_compile_"))
    cache = work / "cache"
    inp = args.input
    if inp is None:
        warm_nb = work / "nb-prep"
        run_cli(tree, warm_nb, cache, ["synth", "sc", "--duration", "40", "--seed", "3"], work)
        run_cli(
            tree,
            warm_nb,
            cache,
            ["convert", "sc/2017-07-24-V1-Log1.bag", "sc/2017-07-24-V2-Log1.bag", "-o", "in.mcap"],
            work,
        )
        inp = str(work / "in.mcap")
    fresh = run_child(tree, work / "nb-fresh", cache, inp)
    warm = run_child(tree, work / "nb-fresh", cache, inp)
    print(f"tree {tree}\ncompilations of a first fuse ({inp}), fresh numba cache:")
    print(table(fresh))
    print(
        f"fuse stages: fresh {fresh['fuse_s']:.2f} s, warm {warm['fuse_s']:.2f} s "
        f"(process CPU {fresh['cpu_s']:.1f} s vs {warm['cpu_s']:.1f} s)"
    )
    result = {"tree": str(tree), "fresh": fresh, "warm": warm}
    if args.default:
        # the README's first command on a fresh clone: generates + caches the 300 s scenario, compiles, records
        nb = work / "nb-default"
        rows = []
        for label in ("fresh clone", "scenario cached, kernels cached"):
            w, c, out = run_cli(tree, nb, work / "cache-default", ["fuse", "--record", "demo.rrd", "--force"], work)
            rows.append((label, w, c))
            result[label] = {"wall": w, "cpu": c, "output": out}
        fresh_nb = work / "nb-default2"  # kernels fresh, scenario already cached: the compile alone
        w, c, out = run_cli(tree, fresh_nb, work / "cache-default", ["fuse", "--record", "demo.rrd", "--force"], work)
        rows.insert(1, ("scenario cached, kernels fresh", w, c))
        result["scenario cached, kernels fresh"] = {"wall": w, "cpu": c, "output": out}
        print("toolkit fuse --record demo.rrd (the README's first command):")
        for label, w, c in rows:
            print(f"  {label:34s} wall {w:7.2f} s   cpu {c:7.2f} s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
