"""LiDAR convert speed: the HDL-32E decoder beside velodyne-decoder, and whole `convert` beside rosbags-convert.

1. Decode: the same revolutions (packets of the V2 bag) decoded by toolkit.lidar.decode and by
   velodyne-decoder's ScanDecoder (C++), interleaved in one process, best of --repeat: points/s and the ratio.
2. Convert: for each scenario length, `synth --lidar LIDAR` writes the two bags (reused when the work
   directory has them); `toolkit convert` with --lidar points, --lidar packets and with the LiDAR topics
   excluded, the same commands on a --baseline tree ("before"), and `rosbags-convert --dst-storage mcap`, each
   in its own process: wall s, CPU s (user + system, all threads), input MB/s by wall and by CPU, peak RSS
   (flat in bag size?). On a shared machine the CPU figures are the ones to compare. With two scenarios the
   marginal CPU rate (extra MB / extra CPU s) is the steady-state speed, start-up costs taken out. The points
   path's time split per revolution (scan index, check + count, message bytes, decode into the messages) is
   measured in this process on the same scans.

    python benchmarks/bench_lidar_convert.py [--durations 10 30] [--lidar red] [--repeat 3]
    python benchmarks/bench_lidar_convert.py --durations 60 120 --lidar all --repeat 1 --baseline /work/main

3. The same conversions in a warm process: the CPU time of the `convert` call alone (imports and compiled
   kernels' loading from the cache excluded only as far as they happen at import), as the earlier figures were
   measured, for both trees.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_convert import run_measured_cpu

ROOT = Path(__file__).resolve().parents[1]
# in-process timings are CPU time of this thread (both decoders run in it): wall time on a shared machine
# would time the neighbours too
CLOCK = time.thread_time


def scans_of(bag: Path, topic: str = "/lidar_red_scan", limit: int = 100) -> list[tuple[bytes, np.ndarray, np.ndarray]]:
    """(ROS 1 payload, packets (n, 1206), stamps ns) of up to `limit` scans, read through the one codec."""
    from toolkit.io.bag1 import Bag1
    from toolkit.ros.columns import decode
    from toolkit.ros.typestores import ros1_typestore

    out = []
    with Bag1(bag) as b:
        ids = {c.id for c in b.connections if c.topic == topic}
        for info in b.chunks:
            if not any(i in ids for i in info.counts):
                continue
            cm = b.read_chunk(info, ids)
            cols = decode(cm.buf, cm.data_off, cm.data_len, "velodyne_msgs/msg/VelodyneScan", "ros1", ros1_typestore())
            n = cols["packets#n"].astype(np.int64)
            s = np.concatenate([[0], np.cumsum(n)])
            data = cols["packets[].data"].reshape(-1, 1206)
            t = cols["packets[].stamp.sec"].astype(np.int64) * 10**9 + cols["packets[].stamp.nanosec"]
            for i in range(len(n)):
                out.append((cm.payload(i), data[s[i] : s[i + 1]].copy(), t[s[i] : s[i + 1]].copy()))
                if len(out) >= limit:
                    return out
    return out


def bench_decode(scans, cal: Path, repeat: int) -> dict:
    import velodyne_decoder as vd

    from toolkit.lidar.decode import Decoder, read_calibration

    dec = Decoder(read_calibration(cal))
    cfg = vd.Config(model=vd.Model.HDL32E, min_range=3.0, max_range=130.0, calibration=vd.Calibration.read(str(cal)))
    vdec = vd.ScanDecoder(cfg)
    # velodyne-decoder's input: its own packet objects, built outside the timing
    vpk = [[vd.VelodynePacket(float(x) * 1e-9, p) for x, p in zip(t, pk, strict=True)] for _, pk, t in scans]
    dec.decode(scans[0][1], scans[0][2])  # compile / load the cache
    best = {"toolkit": np.inf, "velodyne-decoder": np.inf}
    points = {}
    for _ in range(repeat):
        t0 = CLOCK()
        points["toolkit"] = sum(len(dec.decode(pk, t)) for _, pk, t in scans)
        best["toolkit"] = min(best["toolkit"], CLOCK() - t0)
        t0 = CLOCK()
        points["velodyne-decoder"] = sum(len(vdec.decode(p)[1]) for p in vpk)
        best["velodyne-decoder"] = min(best["velodyne-decoder"], CLOCK() - t0)
    assert points["toolkit"] == points["velodyne-decoder"]
    return {k: {"s": best[k], "points": points[k], "points_per_s": points[k] / best[k]} for k in best}


def time_split(scans, cal: Path, repeat: int) -> dict:
    """Seconds per revolution of the points path's steps, on these scans."""
    from toolkit.ford.lidar_convert import cloud_messages, scan_index
    from toolkit.lidar.decode import Decoder, read_calibration

    dec = Decoder(read_calibration(cal))
    buf = np.frombuffer(b"".join(p for p, _, _ in scans), np.uint8)
    lens = np.array([len(p) for p, _, _ in scans], np.int64)
    off = np.concatenate([[0], np.cumsum(lens)[:-1]])
    steps = ("scan index (codec layouts)", "check + count", "message bytes", "decode into the messages")
    best = dict.fromkeys(steps, np.inf)
    for r in range(repeat + 1):  # the first round loads the compiled kernels and is not counted
        t0 = CLOCK()
        sc = scan_index(buf, off, lens)
        t1 = CLOCK()
        counts = dec.count(buf, sc.pk_data, sc.scan_start, ["scan"] * len(lens))
        t2 = CLOCK()
        pay, data_off = cloud_messages(sc.stamp_ns, sc.frame, counts, "cdr", sc.seq)
        t3 = CLOCK()
        dec.fill(buf, sc.pk_data, sc.scan_start, sc.pk_stamp_ns, pay.buf, data_off, counts)
        t4 = CLOCK()
        if r > 0:
            for k, v in zip(steps, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                best[k] = min(best[k], v / len(scans))
    return best


# run in a fresh process of the tree under test: the CPU time of the convert call alone (the modules imported
# first), and how it splits between the converting thread and the others (the chunk compression)
IN_PROCESS = """
import json, sys, time
from toolkit.ford.convert import ConvertOptions, convert
bags, out, lidar = sys.argv[1].split(","), sys.argv[2], sys.argv[3]
c0, m0 = time.process_time(), time.thread_time()
convert(bags, out, ConvertOptions(lidar=lidar, force=True))
print(json.dumps({"cpu_s": time.process_time() - c0, "main_s": time.thread_time() - m0}))
"""


def bench_in_process(d: Path, repeat: int, baseline: Path | None) -> dict:
    """CPU seconds of the convert call in a warm process (imports excluded), per tree and --lidar mode."""
    bags = ",".join(map(str, sorted(d.glob("*-V[12]-Log1.bag"))))
    trees = [("toolkit", ROOT)] + ([("before", baseline)] if baseline else [])
    rows = {}
    for who, tree in trees:
        for mode in ("packets", "points"):
            env = {**os.environ, "PYTHONPATH": str(tree)}
            best = None
            for _ in range(repeat):
                # cwd = the tree too: `python -c` / `-m` put the working directory first on the path
                r = subprocess.run([sys.executable, "-c", IN_PROCESS, bags, str(d / "ip.mcap"), mode], env=env,
                                   check=True, capture_output=True, text=True, cwd=tree)  # fmt: skip
                got = json.loads(r.stdout.strip().splitlines()[-1])
                best = got if best is None or got["cpu_s"] < best["cpu_s"] else best
            (d / "ip.mcap").unlink(missing_ok=True)
            rows[f"{who} --lidar {mode}"] = best
    return rows


def bench_convert(d: Path, repeat: int, baseline: Path | None) -> dict:
    bags = sorted(d.glob("*-V[12]-Log1.bag"))
    in_mb = sum(b.stat().st_size for b in bags) / 1e6
    modes = {
        "--lidar points": ["-o", str(d / "p.mcap")],
        "--lidar packets": ["-o", str(d / "k.mcap"), "--lidar", "packets"],
        "LiDAR excluded": ["-o", str(d / "x.mcap"), "--exclude", "*lidar*"],
    }
    trees = [("toolkit", ROOT)] + ([("before", baseline)] if baseline else [])
    runs = [(f"{who} {mode}", tree, args) for who, tree in trees for mode, args in modes.items()]
    runs.append(("rosbags-convert", None, None))
    cache = tempfile.mkdtemp(prefix="bench_lidar_cache_")
    rows = {}
    for name, tree, args in runs:
        best = None
        for _ in range(repeat):
            env = {**os.environ, "TOOLKIT_CACHE_DIR": cache}
            if args is None:
                out = d / "rosbags_out"
                shutil.rmtree(out, ignore_errors=True)
                cmd = [str(Path(sys.executable).parent / "rosbags-convert"), "--src", *map(str, bags), "--dst",
                       str(out), "--dst-storage", "mcap"]  # fmt: skip
            else:
                out = Path(args[args.index("-o") + 1])
                env["PYTHONPATH"] = str(tree)
                cmd = [sys.executable, "-m", "toolkit", "convert", *map(str, bags), *args, "--force"]
            wall, rss, cpu = run_measured_cpu(cmd, env, cwd=tree)
            size = out.stat().st_size if out.is_file() else sum(p.stat().st_size for p in out.rglob("*"))
            if best is None or cpu < best["cpu_s"]:
                best = {"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": rss / 1e6, "out_mb": size / 1e6}
            if out.is_file():
                out.unlink()
            else:
                shutil.rmtree(out, ignore_errors=True)
        best["in_mb_per_s"] = in_mb / best["wall_s"]
        best["in_mb_per_cpu_s"] = in_mb / best["cpu_s"]
        rows[name] = best
    shutil.rmtree(cache, ignore_errors=True)
    return {"input_mb": in_mb, **rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--durations", type=float, nargs="+", default=[10.0, 30.0])
    ap.add_argument("--lidar", default="red", help="synth --lidar (red, all, ...)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None, help="keeps (and reuses) the synthesized bags")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout: its convert runs as 'before'")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_lidar_convert_"))
    results = []
    try:
        for i, dur in enumerate(args.durations):
            d = work / f"d{int(dur)}"
            if len(list(d.glob("*-V[12]-Log1.bag"))) != 2:
                subprocess.run([sys.executable, "-m", "toolkit", "synth", str(d), "--duration", str(dur), "--lidar",
                                args.lidar, "--force"], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
            if i == 0:
                topic = next(f"/lidar_{c}_scan" for c in ("red", "blue", "green", "yellow")
                             if args.lidar in ("all", c) or c in args.lidar.split(","))  # fmt: skip
                scans = scans_of(d / "2017-07-24-V2-Log1.bag", topic)
                cal = d / "calibration_hdl32e.yaml"
                dec = bench_decode(scans, cal, args.repeat)
                print(f"decode, {len(scans)} revolutions of one HDL-32E, best of {args.repeat}:")
                for k, v in dec.items():
                    print(
                        f"  {k:<17} {v['points']:>10} points {v['s']:7.3f} s {v['points_per_s'] / 1e6:7.2f} M points/s"
                    )
                ratio = dec["toolkit"]["points_per_s"] / dec["velodyne-decoder"]["points_per_s"]
                print(f"  toolkit / velodyne-decoder: {ratio:.2f}x")
                split = time_split(scans, cal, args.repeat)
                print("points path per revolution: " + ", ".join(f"{k} {v * 1e3:.3f} ms" for k, v in split.items()))
            results.append((dur, bench_convert(d, args.repeat, args.baseline)))
            in_mb = results[-1][1]["input_mb"]
            print(f"{dur:.0f}s, {in_mb:.0f} MB: CPU of the convert call in a warm process (imports excluded):")
            for name, x in bench_in_process(d, args.repeat, args.baseline).items():
                print(
                    f"  {name:<26} {x['cpu_s']:6.2f} s CPU ({x['main_s']:5.2f} s converting thread, "
                    f"{x['cpu_s'] - x['main_s']:5.2f} s compression thread): {in_mb / x['cpu_s']:6.1f} MB/s"
                )
            if args.workdir is None:
                shutil.rmtree(d, ignore_errors=True)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'scenario':>9} {'in MB':>7} | {'tool':<32} {'wall s':>7} {'CPU s':>7} {'MB/s wall':>9} {'MB/s CPU':>9} "
          f"{'peak RSS MB':>11} {'out MB':>7}")  # fmt: skip
    for dur, r in results:
        for name, x in r.items():
            if name == "input_mb":
                continue
            print(f"{dur:>8.0f}s {r['input_mb']:>7.1f} | {name:<32} {x['wall_s']:>7.2f} {x['cpu_s']:>7.2f} "
                  f"{x['in_mb_per_s']:>9.1f} {x['in_mb_per_cpu_s']:>9.1f} {x['peak_rss_mb']:>11.0f} "
                  f"{x['out_mb']:>7.1f}")  # fmt: skip
    if len(results) > 1:
        (d0, a), (d1, b) = results[0], results[-1]
        print(f"from {d0:.0f}s to {d1:.0f}s ({b['input_mb'] / a['input_mb']:.1f}x input): marginal MB per CPU s, "
              "peak RSS growth")  # fmt: skip
        for name in a:
            if name != "input_mb":
                extra = b[name]["cpu_s"] - a[name]["cpu_s"]
                rate = f"{(b['input_mb'] - a['input_mb']) / extra:>9.1f}" if extra > 0 else f"{'n/a':>9}"
                growth = b[name]["peak_rss_mb"] / a[name]["peak_rss_mb"]
                print(f"  {name:<32} {rate} MB/s CPU   RSS {growth:.2f}x")


if __name__ == "__main__":
    main()
