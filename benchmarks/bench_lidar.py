"""LiDAR synthesis speed: the compiled ray caster (rays/s on one core) beside Open3D's Embree ray caster, and the
wall time and memory of `toolkit synth --lidar red`.

Run: NUMBA_NUM_THREADS=1 python benchmarks/bench_lidar.py [--revolutions 60] [--duration 300] [--skip-synth]

- ray casting: the kernel alone (toolkit.ford.raycast.cast_blocks) on --revolutions revolutions of the follower's
  red sensor (a 60 s scenario), CPU time of this process (median of 5 rounds), and the whole revolution (poses,
  culling, casting, noise, packet encoding); peer: Open3D's RaycastingScene (Embree, nthreads=1) on the same rays
  against the same scene as triangles (ideal snapshots: no motion, no noise), CPU time (median of 5 rounds), BVH
  built beforehand. CPU time, not wall: on a shared machine the wall time mostly measures the other processes.
- where the kernel's time goes: the kernel on the same rays with parts of the scene taken away (all but the own
  vehicle; all primitives; each class of primitives), the rays' outcomes and the culling candidates per ray. Runs
  against any tree: PYTHONPATH=<tree> python benchmarks/bench_lidar.py (the kernel's signature is read by name).
- where a revolution's time goes: the CPU time of each part of consecutive revolutions (casting, binning, poses,
  the moving cars, packet encoding, the ground-truth objects message), as synth runs them.
- synth: `toolkit synth OUT --duration D --lidar red` as a subprocess (imports, both vehicles' bags; the second
  vehicle's bag is written by a forked worker when there are two cores), wall time, CPU time (all processes and
  the busiest one: the wall time on an idle 2-core machine) and the peak RSS of the largest process, at D and
  D/5 (memory must not grow with the duration); plain `toolkit synth` for reference.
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


def _median_cpu(run, repeats: int = 5) -> float:
    """Median CPU seconds of `repeats` calls of run()."""
    spent = []
    for _ in range(repeats):
        t = time.process_time()
        run()
        spent.append(time.process_time() - t)
    return float(np.median(spent))


def ray_casting(n_revs: int) -> tuple[dict[str, float], list[tuple], list]:
    """Rays/s of the kernel (median of 5 rounds over the captured calls), of whole revolutions, and of Embree on
    the same rays (median of 5 rounds); also the captured kernel calls and their revolutions, for the profile."""
    import open3d as o3d

    import toolkit.ford.lidar_synth as ls
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene
    from toolkit.ford.scene_mesh import revolution_mesh, revolution_rays

    sc = generate_scenario(60.0, seed=0)
    scene = Scene(sc)
    sim = ls.LidarSimulator(scene, 2, "red", np.random.default_rng(0))
    bounds = sim.revolution_bounds(sc.t0_gps_ns, sc.t0_gps_ns + 60_000_000_000)
    pick = [bounds[i] for i in np.linspace(2, len(bounds) - 2, n_revs).astype(int)]
    captured = []
    kernel = ls.cast_blocks

    def capture(*args):
        out = kernel(*args)
        reused = (id(sim._bin_start), id(sim._bin_items))  # the simulator refills these every revolution
        captured.append(tuple(a.copy() if id(a) in reused else a for a in args))
        return out

    ls.cast_blocks = capture
    try:
        for b in pick[:2]:
            sim.revolution(*b)  # compile / load the cache
        captured.clear()
        t = time.process_time()
        revs = [sim.revolution(*b) for b in pick]
        whole_cpu = time.process_time() - t
    finally:
        ls.cast_blocks = kernel
    n_rays = sum(r.hit.size for r in revs)
    kernel_cpu = _median_cpu(lambda: [kernel(*args) for args in captured])
    # peer: Embree on ideal snapshots of the same revolutions (a fresh scene per revolution, BVH built before timing)
    peers, peer_rays = [], 0
    for b in pick[:: max(1, len(pick) // 10)]:
        rev = sim.revolution(*b, ideal=True)
        v, f = revolution_mesh(rev, scene.ground)
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        rays = o3d.core.Tensor(revolution_rays(rev))
        rs.cast_rays(rays[:1], nthreads=1)  # build the BVH
        peers.append((rs, rays))
        peer_rays += len(rays)
    peer_cpu = _median_cpu(lambda: [rs.cast_rays(rays, nthreads=1) for rs, rays in peers])
    stats = {
        "rays": n_rays,
        "kernel_rays_per_s": n_rays / kernel_cpu,
        "revolution_rays_per_s": n_rays / whole_cpu,
        "embree_rays_per_s": peer_rays / peer_cpu,
    }
    return stats, captured, revs


def kernel_profile(captured: list[tuple], revs: list) -> tuple[dict[str, float], dict[str, float], float]:
    """Where the kernel's time goes, measured with the kernel itself on the same rays: CPU ns per ray of the kernel
    with parts of the scene taken away (nothing but the own vehicle; plus the ground; everything; everything but
    one class of primitives: the difference is that class's cost), the rays' outcomes, and the cell entries
    (culling candidates) per ray that does not hit the own vehicle."""
    import inspect

    import toolkit.ford.lidar_synth as ls
    from toolkit.ford.raycast import HIT_EGO, HIT_GROUND, HIT_NONE, KIND_BOX, KIND_CYLINDER

    kernel = ls.cast_blocks
    at = {name: i for i, name in enumerate(inspect.signature(kernel.py_func).parameters)}
    n_rays = sum(r.hit.size for r in revs)

    def classes(rev) -> dict[str, np.ndarray]:
        p = rev.primitives
        car = p.owner >= 0
        return {
            "facades": (p.kind == KIND_BOX) & ~car,
            "cars": car,
            "poles, trunks": p.kind == KIND_CYLINDER,
            "tree crowns": ~car & (p.kind != KIND_BOX) & (p.kind != KIND_CYLINDER),
        }

    lifted: dict[int, np.ndarray] = {}

    def without(args, drop: np.ndarray | None, ground: bool = True) -> tuple:
        a = list(args)
        if drop is not None:  # the cells' entries of the dropped primitives removed, the order kept
            start, items = a[at["bin_start"]], a[at["bin_items"]]
            n = int(start[-1])
            cell = np.repeat(np.arange(len(start) - 1), np.diff(start))
            keep = ~drop[items[:n]]
            counts = np.bincount(cell[keep], minlength=len(start) - 1)
            a[at["bin_start"]] = np.concatenate([[0], np.cumsum(counts)]).astype(start.dtype)
            a[at["bin_items"]] = np.ascontiguousarray(items[:n][keep])
        if not ground:  # the ground 10 km up (NED): the first Newton step of every ray leaves it behind
            down = a[at["down"]]
            a[at["down"]] = lifted.setdefault(id(down), down - 1e4)
        return tuple(a)

    def ns_per_ray(variant: list[tuple]) -> float:
        kernel(*variant[0])
        return _median_cpu(lambda: [kernel(*a) for a in variant]) / n_rays * 1e9

    # first the outcomes: the revolutions' hit arrays are the kernel's output arrays, which the variants overwrite
    outcome = {"own vehicle (< 3 m)": 0, "ground": 0, **{name: 0 for name in classes(revs[0])}, "no return": 0}
    entries, searched = 0, 0
    for r in revs:
        hit = r.hit.reshape(-1)
        outcome["own vehicle (< 3 m)"] += int((hit == HIT_EGO).sum())
        outcome["ground"] += int((hit == HIT_GROUND).sum())
        outcome["no return"] += int((hit == HIT_NONE).sum())
        for name, member in classes(r).items():
            outcome[name] += int(member[hit[hit >= 0]].sum())
    # one kernel call per revolution (its sub-batches' moving cars swapped in inside the kernel)
    for a in captured:
        start, n_bands = a[at["bin_start"]], a[at["n_bands"]]
        n_bins = (len(start) - 1) // n_bands
        cell = (a[at["block_az"]][:, None] * n_bins // 36000) * n_bands + a[at["laser_band"]][None, :]
        open_ = np.isinf(a[at["ego_range"]][a[at["block_az"]]])
        entries += int((start[cell + 1] - start[cell])[open_].sum())
        searched += int(open_.sum())
    every = [np.ones(len(r.primitives), bool) for r in revs]
    times = {
        "own vehicle only": ns_per_ray([without(a, d, ground=False) for a, d in zip(captured, every, strict=True)]),
        "+ ground": ns_per_ray([without(a, d) for a, d in zip(captured, every, strict=True)]),
    }
    for name in classes(revs[0]):
        times[f"full without {name}"] = ns_per_ray(
            [without(a, classes(r)[name]) for a, r in zip(captured, revs, strict=True)]
        )
    times["full scene"] = ns_per_ray(captured)  # last: leaves the outputs as they were
    return times, {k: v / n_rays for k, v in outcome.items()}, entries / searched


def revolution_stages(n_revs: int) -> tuple[dict[str, float], int]:
    """CPU seconds of each part of `n_revs` consecutive revolutions of the follower's red sensor (as synth runs
    them, 10 Hz) and of the ground-truth objects message written beside each: where synth --lidar's time goes."""
    import toolkit.ford.lidar_synth as ls
    from toolkit.ford import lidar_write
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene
    from toolkit.lidar import hdl32e

    sc = generate_scenario(n_revs / 10.0 + 4.0, seed=0)
    scene = Scene(sc)
    sim = ls.LidarSimulator(scene, 2, "red", np.random.default_rng(0))
    bounds = sim.revolution_bounds(sc.t0_gps_ns, sc.t0_gps_ns + int((n_revs / 10.0 + 4.0) * 1e9))[10 : 10 + n_revs]
    spent: dict[str, float] = {}

    def timed(name, f):
        def run(*a, **k):
            t = time.process_time()
            out = f(*a, **k)
            spent[name] = spent.get(name, 0.0) + time.process_time() - t
            return out

        return run

    patched = [(ls, n) for n in ("cast_blocks", "bin_primitives", "block_poses", "car_primitives")]
    patched += [(hdl32e, "encode_packets"), (hdl32e, "firing_schedule")]
    saved = [(m, n, getattr(m, n)) for m, n in patched]
    for m, n, f in saved:
        setattr(m, n, timed(n, f))
    scene.moving_cars = timed("moving cars", scene.moving_cars)
    try:
        sim.revolution(*bounds[0])  # compile / load the cache
        spent.clear()
        t = time.process_time()
        for b in bounds:
            sim.revolution(*b)
        total = time.process_time() - t
        del scene.moving_cars  # the objects message's own calls count as its time
        t = time.process_time()
        for i, b in enumerate(bounds):
            lidar_write.objects_message(scene, 2, i, sim.t0_ns + b[1] * 552_960, 0)
        spent["objects message"] = time.process_time() - t
    finally:
        for m, n, f in saved:
            setattr(m, n, f)
    spent["rest of revolution"] = total - sum(v for k, v in spent.items() if k != "objects message")
    return spent, sum(12 * 32 * (k1 - k0) for _, k0, k1 in bounds)


def synth(duration: float, lidar: str) -> tuple[float, float, float, float]:
    """Wall seconds, CPU seconds (user + system, all its processes), the CPU seconds of its busiest process (the
    synth process itself or the forked worker writing the second vehicle's bag: on an idle 2-core machine the
    wall time is about this) and peak RSS (MB, largest process) of `toolkit synth` in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TOOLKIT_CACHE_DIR=str(Path(tmp) / "cache"))
        args = ["synth", str(Path(tmp) / "out"), "--duration", str(duration)]
        if lidar != "none":
            args += ["--lidar", lidar]
        inner = (
            "import atexit, resource, sys\n"
            "def report():\n"
            "    s, c = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))\n"
            "    print('cpu', s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime, file=sys.stderr)\n"
            "atexit.register(report)\n"
            "sys.argv = ['toolkit', *sys.argv[1:]]\n"
            "from toolkit.cli import main\n"
            "main()\n"
        )
        code = (
            "import resource, subprocess, sys, time; t = time.perf_counter();"
            " p = subprocess.run(sys.argv[1:], check=True, capture_output=True, text=True);"
            " r = resource.getrusage(resource.RUSAGE_CHILDREN);"
            " own = [float(x) for x in p.stderr.split('cpu')[-1].split()[:2]];"
            " print(time.perf_counter() - t, r.ru_utime + r.ru_stime, max(own), r.ru_maxrss)"
        )
        cmd = [sys.executable, "-c", inner, *args]
        out = subprocess.run([sys.executable, "-c", code, *cmd], env=env, capture_output=True, text=True, check=True)
        wall, cpu, busiest, rss_kb = out.stdout.split()[-4:]
        return float(wall), float(cpu), float(busiest), float(rss_kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--revolutions", type=int, default=60)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--skip-synth", action="store_true")
    args = ap.parse_args()
    print(f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', '(unset)')}, load average {os.getloadavg()}")
    r, captured, revs = ray_casting(args.revolutions)
    target = 20e6
    print(f"ray casting, {r['rays']} rays ({args.revolutions} revolutions, one core, CPU time, median of 5):")
    k = r["kernel_rays_per_s"]
    print(f"  toolkit kernel        {k / 1e6:6.1f} M rays/s  ({k / target:.2f} x the 20 M target)")
    print(
        f"  toolkit revolution    {r['revolution_rays_per_s'] / 1e6:6.1f} M rays/s  "
        "(poses, culling, casting, noise, packets)"
    )
    print(f"  Open3D Embree (peer)  {r['embree_rays_per_s'] / 1e6:6.1f} M rays/s  -> toolkit kernel / Embree = "
          f"{r['kernel_rays_per_s'] / r['embree_rays_per_s']:.2f}")  # fmt: skip
    times, outcome, entries = kernel_profile(captured, revs)
    del captured, revs
    print("where the kernel's time goes (the kernel on the same rays with parts of the scene taken away; CPU ns/ray):")
    full = times["full scene"]
    base, ground = times["own vehicle only"], times["+ ground"]
    print(f"  rays, own vehicle, noise, encoding   {base:5.1f} ns  {100 * base / full:5.1f} %")
    print(f"  ground (Newton on the height grid)   {ground - base:5.1f} ns  {100 * (ground - base) / full:5.1f} %")
    print(f"  primitives                           {full - ground:5.1f} ns  {100 * (full - ground) / full:5.1f} %  "
          f"({entries:.1f} cell entries per ray past the own vehicle)")  # fmt: skip
    for name in ("facades", "cars", "poles, trunks", "tree crowns"):
        d = full - times[f"full without {name}"]
        print(f"    of which {name:14s}            {d:5.1f} ns  {100 * d / full:5.1f} %  (the kernel without them)")
    print(f"  full kernel                          {full:5.1f} ns  -> {1e3 / full:.1f} M rays/s")
    print("  what the rays hit: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in outcome.items()))
    stages, n_rays = revolution_stages(args.revolutions)
    total = sum(stages.values())
    print(f"where a revolution's time goes ({args.revolutions} consecutive revolutions of one sensor and their "
          f"ground-truth messages, {total / args.revolutions * 1e3:.1f} ms CPU each, "
          f"{n_rays / total / 1e6:.1f} M rays/s):")  # fmt: skip
    for name, sec in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"  {name:20s} {sec / args.revolutions * 1e3:6.2f} ms  {100 * sec / total:5.1f} %")
    if args.skip_synth:
        return
    d = args.duration
    for dur, lidar in ((d, "none"), (d / 5, "red"), (d, "red")):
        wall, cpu, busiest, rss = synth(dur, lidar)
        print(f"toolkit synth --duration {dur:g} --lidar {lidar:5s}: {wall:6.1f} s wall, {cpu:6.1f} s CPU "
              f"(busiest process {busiest:5.1f} s), peak RSS {rss:6.0f} MB")  # fmt: skip


if __name__ == "__main__":
    main()
