"""LiDAR convert speed: the HDL-32E decoder beside velodyne-decoder, and whole `convert` beside rosbags-convert.

1. Decode: the same revolutions (packets of a `synth --lidar red` bag) decoded by toolkit.lidar.decode and by
   velodyne-decoder's ScanDecoder (C++), interleaved in one process, best of --repeat: points/s and the ratio.
2. Convert: for each scenario length, `synth --lidar red` writes the two bags; `toolkit convert` with
   --lidar points, --lidar packets and with the LiDAR topics excluded, and `rosbags-convert --dst-storage mcap`,
   each in its own process: wall s, input MB/s, peak RSS (flat in bag size?). The points run's time split
   (codec decode of the scans, decoder, codec encode of the clouds) is measured in this process on the
   same scans.

    python benchmarks/bench_lidar_convert.py [--durations 10 30] [--repeat 3]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_convert import run_measured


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
        t0 = time.perf_counter()
        points["toolkit"] = sum(len(dec.decode(pk, t)) for _, pk, t in scans)
        best["toolkit"] = min(best["toolkit"], time.perf_counter() - t0)
        t0 = time.perf_counter()
        points["velodyne-decoder"] = sum(len(vdec.decode(p)[1]) for p in vpk)
        best["velodyne-decoder"] = min(best["velodyne-decoder"], time.perf_counter() - t0)
    assert points["toolkit"] == points["velodyne-decoder"]
    return {k: {"s": best[k], "points": points[k], "points_per_s": points[k] / best[k]} for k in best}


def time_split(scans, cal: Path, repeat: int) -> dict:
    """Seconds per scan of the points path's three steps, on these scans."""
    from toolkit.ford.lidar_convert import encode_clouds
    from toolkit.lidar.decode import Decoder, read_calibration
    from toolkit.ros.columns import decode
    from toolkit.ros.typestores import ros1_typestore

    dec = Decoder(read_calibration(cal))
    buf = np.frombuffer(b"".join(p for p, _, _ in scans), np.uint8)
    lens = np.array([len(p) for p, _, _ in scans], np.int64)
    off = np.concatenate([[0], np.cumsum(lens)[:-1]])
    best = {"codec decode (scans)": np.inf, "decoder (points)": np.inf, "codec encode (clouds)": np.inf}
    for _ in range(repeat):
        t0 = time.perf_counter()
        decode(buf, off, lens, "velodyne_msgs/msg/VelodyneScan", "ros1", ros1_typestore())
        t1 = time.perf_counter()
        clouds = [dec.decode(pk, t) for _, pk, t in scans]
        t2 = time.perf_counter()
        encode_clouds(np.zeros(len(clouds), np.int64), np.array([b"lidar_red"] * len(clouds)), clouds, "cdr")
        t3 = time.perf_counter()
        for k, v in zip(best, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            best[k] = min(best[k], v / len(scans))
    return best


def bench_convert(d: Path, repeat: int) -> dict:
    venv_bin = Path(sys.executable).parent
    bags = sorted(d.glob("*-V[12]-Log1.bag"))
    in_mb = sum(b.stat().st_size for b in bags) / 1e6
    runs = {
        "toolkit --lidar points": ["convert", *map(str, bags), "-o", str(d / "p.mcap"), "--force"],
        "toolkit --lidar packets": ["convert", *map(str, bags), "-o", str(d / "k.mcap"), "--force", "--lidar",
                                    "packets"],
        "toolkit, LiDAR excluded": ["convert", *map(str, bags), "-o", str(d / "x.mcap"), "--force", "--exclude",
                                    "*lidar*"],
    }  # fmt: skip
    rows = {}
    for name, args in [*runs.items(), ("rosbags-convert", None)]:
        best = None
        for _ in range(repeat):
            if args is None:
                out = d / "rosbags_out"
                shutil.rmtree(out, ignore_errors=True)
                cmd = [str(venv_bin / "rosbags-convert"), "--src", *map(str, bags), "--dst", str(out),
                       "--dst-storage", "mcap"]  # fmt: skip
            else:
                out = Path(args[args.index("-o") + 1])
                cmd = [str(venv_bin / "toolkit"), *args]
            wall, rss = run_measured(cmd)
            size = out.stat().st_size if out.is_file() else sum(p.stat().st_size for p in out.rglob("*"))
            if best is None or wall < best["wall_s"]:
                best = {"wall_s": wall, "peak_rss_mb": rss / 1e6, "out_mb": size / 1e6}
        best["in_mb_per_s"] = in_mb / best["wall_s"]
        rows[name] = best
    return {"input_mb": in_mb, **rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--durations", type=float, nargs="+", default=[10.0, 30.0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_lidar_convert_"))
    venv_bin = Path(sys.executable).parent
    results = []
    try:
        for i, dur in enumerate(args.durations):
            d = work / f"d{int(dur)}"
            subprocess.run([str(venv_bin / "toolkit"), "synth", str(d), "--duration", str(dur), "--lidar", "red",
                            "--force"], check=True, stdout=subprocess.DEVNULL)  # fmt: skip
            if i == 0:
                scans = scans_of(d / "2017-07-24-V2-Log1.bag")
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
                print("points path per revolution: " + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in split.items()))
            r = bench_convert(d, args.repeat)
            results.append((dur, r))
            shutil.rmtree(d, ignore_errors=True)
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'scenario':>9} {'in MB':>7} | {'tool':<24} {'wall s':>7} {'in MB/s':>8} {'peak RSS MB':>11} {'out MB':>7}")
    for dur, r in results:
        for name, x in r.items():
            if name == "input_mb":
                continue
            print(f"{dur:>8.0f}s {r['input_mb']:>7.1f} | {name:<24} {x['wall_s']:>7.2f} {x['in_mb_per_s']:>8.1f} "
                  f"{x['peak_rss_mb']:>11.0f} {x['out_mb']:>7.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
