"""LiDAR synthesis speed: the compiled ray caster (rays/s on one core) beside Open3D's Embree ray caster, and the
wall time and memory of `toolkit synth --lidar red`.

Run: NUMBA_NUM_THREADS=1 python benchmarks/bench_lidar.py [--revolutions 60] [--duration 300] [--skip-synth]

- ray casting: the kernel alone (toolkit.ford.raycast.cast_blocks) on --revolutions revolutions of the follower's
  red sensor (a 60 s scenario), CPU time of this process (best of 3 rounds), and the whole revolution (poses,
  culling, casting, noise, packet encoding); peer: Open3D's RaycastingScene (Embree, nthreads=1) on the same rays
  against the same scene as triangles (ideal snapshots: no motion, no noise), CPU time, BVH built beforehand.
  CPU time, not wall: on a shared machine the wall time mostly measures the other processes.
- synth: `toolkit synth OUT --duration D --lidar red` as a subprocess (imports, both vehicles' bags; the second
  vehicle's bag is written by a forked worker when there are two cores), wall time and the peak RSS of the
  largest process, at D and D/5 (memory must not grow with the duration); plain `toolkit synth` for reference.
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


def ray_casting(n_revs: int) -> dict[str, float]:
    import open3d as o3d

    import toolkit.ford.lidar_synth as ls
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.scene import Scene
    from toolkit.ford.scene_mesh import ground_triangles, primitive_triangles
    from toolkit.lidar import hdl32e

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
    best = np.inf
    for _ in range(3):
        t = time.process_time()
        for args in captured:
            kernel(*args)
        best = min(best, time.process_time() - t)
    # peer: Embree on ideal snapshots of the same revolutions (a fresh scene per revolution, BVH built before timing)
    peer_cpu, peer_rays = 0.0, 0
    for b in pick[:: max(1, len(pick) // 10)]:
        rev = sim.revolution(*b, ideal=True)
        v, f, _ = primitive_triangles(rev.primitives)
        gv, gf = ground_triangles(scene.ground, rev.block_origin[0, :2], 150.0)
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(
            o3d.core.Tensor(np.concatenate([v, gv]).astype(np.float32)),
            o3d.core.Tensor(np.concatenate([f, gf + len(v)]).astype(np.uint32)),
        )
        az = rev.packets.reshape(-1).view(hdl32e.PACKET_DTYPE)["blocks"]["azimuth"].reshape(-1)
        d = np.einsum("bij,bkj->bki", rev.block_rot, hdl32e.laser_directions(az))
        rays = np.concatenate([np.broadcast_to(rev.block_origin[:, None], d.shape), d], axis=-1).reshape(-1, 6)
        tensor = o3d.core.Tensor(rays.astype(np.float32))
        rs.cast_rays(tensor[:1], nthreads=1)  # build the BVH
        t = time.process_time()
        rs.cast_rays(tensor, nthreads=1)
        peer_cpu += time.process_time() - t
        peer_rays += len(rays)
    return {
        "rays": n_rays,
        "kernel_rays_per_s": n_rays / best,
        "revolution_rays_per_s": n_rays / whole_cpu,
        "embree_rays_per_s": peer_rays / peer_cpu,
    }


def synth(duration: float, lidar: str) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (user + system, all its processes) and peak RSS (MB, largest process) of
    `toolkit synth` in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TOOLKIT_CACHE_DIR=str(Path(tmp) / "cache"))
        cmd = [sys.executable, "-m", "toolkit", "synth", str(Path(tmp) / "out"), "--duration", str(duration)]
        if lidar != "none":
            cmd += ["--lidar", lidar]
        code = (
            "import resource, subprocess, sys, time; t = time.perf_counter(); subprocess.run(sys.argv[1:], check=True);"
            " r = resource.getrusage(resource.RUSAGE_CHILDREN);"
            " print(time.perf_counter() - t, r.ru_utime + r.ru_stime, r.ru_maxrss)"
        )
        out = subprocess.run([sys.executable, "-c", code, *cmd], env=env, capture_output=True, text=True, check=True)
        wall, cpu, rss_kb = out.stdout.split()[-3:]
        return float(wall), float(cpu), float(rss_kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--revolutions", type=int, default=60)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--skip-synth", action="store_true")
    args = ap.parse_args()
    print(f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', '(unset)')}, load average {os.getloadavg()}")
    r = ray_casting(args.revolutions)
    target = 20e6
    print(f"ray casting, {r['rays']} rays ({args.revolutions} revolutions, one core, CPU time):")
    k = r["kernel_rays_per_s"]
    print(f"  toolkit kernel        {k / 1e6:6.1f} M rays/s  ({k / target:.2f} x the 20 M target)")
    print(
        f"  toolkit revolution    {r['revolution_rays_per_s'] / 1e6:6.1f} M rays/s  "
        "(poses, culling, casting, noise, packets)"
    )
    print(f"  Open3D Embree (peer)  {r['embree_rays_per_s'] / 1e6:6.1f} M rays/s  -> toolkit kernel / Embree = "
          f"{r['kernel_rays_per_s'] / r['embree_rays_per_s']:.2f}")  # fmt: skip
    if args.skip_synth:
        return
    d = args.duration
    for dur, lidar in ((d, "none"), (d / 5, "red"), (d, "red")):
        wall, cpu, rss = synth(dur, lidar)
        print(f"toolkit synth --duration {dur:g} --lidar {lidar:5s}: {wall:6.1f} s wall, {cpu:6.1f} s CPU, "
              f"peak RSS {rss:6.0f} MB")  # fmt: skip


if __name__ == "__main__":
    main()
