"""The LiDAR stage of `toolkit fuse` (perception.source = "lidar") and `toolkit detect`, whole and per stage, and
its reading side by side with the usual Python way, on the same revolutions in one run (one core: every thread
pool at 1, process CPU time).

Run:
    TOOLKIT_CACHE_DIR=... python benchmarks/bench_perceive.py [INPUT.mcap] [--duration 60] [--peer-duration 60]

INPUT: a converted MCAP (packets or point clouds); default the cached scenario of recipes/lidar.toml (60 s, the
follower's four HDL-32Es as raw packets, generated on the first run). The stage is toolkit.perceive.lidar's
`lidar_perception` as `toolkit detect` calls it (recipes/lidar.toml's settings, scored against the ground truth):
read (the chunks, decompressed, the packets decoded or the clouds viewed, moved to the body frame), the re-cut
with the seam behind, the merge of the rig, detection (toolkit.detect, the module's own figure), the truth
scoring (which revolutions show the lead) and association with the rest. The peer reads the same revolutions the
usual way: mcap's reader, rosbags' message objects, the numpy reference decoder (toolkit.lidar.hdl32e) or a
PointCloud2 field view, numpy's float32 `p @ R.T + t`; the two must agree bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "lidar.toml"


def usual_revolutions(path: Path, topics: list[str], t0_ns: int, t1_ns: int):
    """(frame, stamp, body xyz, intensity, t_rel) of the LiDAR messages stamped in [t0, t1], the usual way."""
    from mcap.reader import make_reader

    from toolkit import geometry as geo
    from toolkit.lidar import hdl32e
    from toolkit.ros.typestores import ros2_typestore

    store = ros2_typestore()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        ext = {}
        for _s, _c, m in reader.iter_messages(["/v2/tf_static", "/tf_static"]):
            for t in store.deserialize_cdr(m.data, "tf2_msgs/msg/TFMessage").transforms:
                tr, q = t.transform.translation, t.transform.rotation
                rot = geo.quat_to_matrix(np.array([q.x, q.y, q.z, q.w]))
                ext[t.child_frame_id] = (rot.astype(np.float32), np.array([tr.x, tr.y, tr.z]).astype(np.float32))
        for _s, ch, m in reader.iter_messages(topics, log_time_order=True):
            msg = store.deserialize_cdr(m.data, types[ch.topic])
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if not t0_ns <= stamp <= t1_ns:
                continue
            if types[ch.topic].endswith("VelodyneScan"):
                pts = hdl32e.packet_points(hdl32e.decode_packets(np.stack([p.data for p in msg.packets])))
                pk_ns = np.array([p.stamp.sec * 1_000_000_000 + p.stamp.nanosec for p in msg.packets])
                t_rel = ((pk_ns[pts.packet] - pk_ns[-1]) * 1e-9 + pts.time_offset_us * 1e-6).astype(np.float32)
                xyz, inten = pts.xyz_m.astype(np.float32), pts.intensity.astype(np.float32)
            else:
                f = {x.name: x for x in msg.fields}
                names = [n for n in ("x", "y", "z", "intensity", "time") if n in f]
                dtype = np.dtype({"names": names, "formats": ["<f4"] * len(names),
                                  "offsets": [f[n].offset for n in names], "itemsize": msg.point_step})  # fmt: skip
                rec = msg.data.view(dtype)
                xyz = np.column_stack([rec["x"], rec["y"], rec["z"]])
                inten, t_rel = rec["intensity"].copy(), rec["time"] - rec["time"].max()
            rot, trans = ext[msg.header.frame_id]
            yield msg.header.frame_id.rsplit("/", 1)[-1], stamp, xyz @ rot.T + trans, inten, t_rel  # `v2/lidar_red`


def digest(frame: str, stamp: int, *arrays: np.ndarray) -> str:
    h = hashlib.sha1(f"{frame}{stamp}".encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mcap", nargs="?", type=Path)
    ap.add_argument("--duration", type=float, default=0.0, help="seconds of the input (0: all)")
    ap.add_argument("--peer-duration", type=float, default=None, help="seconds read the usual way (default: all)")
    args = ap.parse_args()

    from toolkit.config import load_config
    from toolkit.perceive import lidar as pl
    from toolkit.perceive.revolutions import iter_sensor_revolutions, lidar_topics, mcap_channels
    from toolkit.perceive.run import DetectOptions, read_detect_input
    from toolkit.perceive.settings import lidar_settings

    overrides = [f"input.duration_s={args.duration}"] if args.duration > 0 else []
    cfg = load_config(RECIPE, overrides)
    path = args.mcap
    if path is None:
        from toolkit.ford.lidar_rig import parse_lidar_arg
        from toolkit.fuse.cache import default_scenario_mcap

        ic = cfg.input
        lidar = parse_lidar_arg(ic.scenario_lidar, "input.scenario_lidar")
        keys = dict(lidar=lidar, distractors=ic.scenario_distractors, lidar_vehicle=ic.follower_vehicle)
        path = default_scenario_mcap(ic.scenario_duration_s, ic.scenario_seed, **keys)
    inp = read_detect_input(path, cfg, DetectOptions())
    settings = lidar_settings(cfg)
    topics = lidar_topics(mcap_channels(path), cfg.input.follower_vehicle)
    data_s = (inp.t1_ns - inp.t0_ns) * 1e-9
    print(f"{path.name}: {', '.join(topics)}; {data_s:.1f} s of data; {os.cpu_count()} cores, load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} at the start")  # fmt: skip

    def perceive(t1_ns: int):
        return pl.lidar_perception(
            inp.path, cfg.input.smart_vehicle, cfg.input.follower_vehicle, inp.follower_estimate,
            inp.smart_broadcast, inp.t0_ns, t1_ns, settings, np.random.default_rng(cfg.seed),
            smart_truth=inp.smart_truth, follower_truth=inp.follower_truth, calibration_dir=inp.calibration_dir,
        )  # fmt: skip

    perceive(inp.t0_ns + 1_000_000_000)  # compiled code loaded (numba's cache), once

    # the whole stage, its parts timed where lidar_perception calls them (CPU time of this process)
    cpu: dict[str, float] = {}

    def timed_gen(name, gen):
        it = iter(gen)
        while True:
            c = time.process_time()
            try:
                x = next(it)
            except StopIteration:
                cpu[name] = cpu.get(name, 0.0) + time.process_time() - c
                return
            cpu[name] = cpu.get(name, 0.0) + time.process_time() - c
            yield x

    def timed_fn(name, fn):
        def wrapped(*a, **k):
            c = time.process_time()
            out = fn(*a, **k)
            cpu[name] = cpu.get(name, 0.0) + time.process_time() - c
            return out

        return wrapped

    real = {k: getattr(pl, k) for k in ("iter_sensor_revolutions", "recut_revolutions", "merge_revolutions",
                                         "single_revolutions", "detect_revolution", "_visible_many")}  # fmt: skip
    pl.iter_sensor_revolutions = lambda *a, **k: timed_gen("read", real["iter_sensor_revolutions"](*a, **k))
    pl.recut_revolutions = lambda g, **k: timed_gen("recut+", real["recut_revolutions"](g, **k))
    pl.merge_revolutions = lambda g: timed_gen("merge+", real["merge_revolutions"](g))
    pl.single_revolutions = lambda g: timed_gen("merge+", real["single_revolutions"](g))
    pl.detect_revolution = timed_fn("detect", real["detect_revolution"])
    pl._visible_many = timed_fn("truth", real["_visible_many"])
    c0, w0 = time.process_time(), time.perf_counter()
    res = perceive(inp.t1_ns)
    total, wall = time.process_time() - c0, time.perf_counter() - w0
    for k, v in real.items():
        setattr(pl, k, v)
    parts = {
        "read (chunks, decode, body frame)": cpu["read"],
        "re-cut (seam behind)": cpu["recut+"] - cpu["read"],
        "merge of the rig": cpu["merge+"] - cpu["recut+"],
        "detection (toolkit.detect)": cpu["detect"],
        "truth scoring (lead visible?)": cpu["truth"],
        "association and the rest": total - cpu["merge+"] - cpu["detect"] - cpu["truth"],
    }
    n_rev, n_pts = res.n_revolutions, res.n_points
    print(f"\nthe LiDAR stage: {n_rev} revolutions of the rig, {n_pts / 1e6:.1f} M points, {res.n_associated} "
          f"associated, {res.n_wrong} wrong")  # fmt: skip
    print(f"  {'part':36s} {'CPU s':>7s} {'share':>6s} {'x real time':>12s}")
    for name, s in parts.items():
        print(f"  {name:36s} {s:7.2f} {100 * s / total:5.1f}% {data_s / max(s, 1e-9):11.1f}x")
    print(f"  {'whole stage':36s} {total:7.2f} {100:5.1f}% {data_s / total:11.1f}x   (wall {wall:.2f} s)")
    print(f"  whole stage: {n_rev / total:.0f} revolutions/s, {n_pts / total / 1e6:.1f} M points/s, "
          f"{data_s / total:.1f}x real time; detection alone: {n_pts / cpu['detect'] / 1e6:.1f} M points/s, "
          f"{data_s / cpu['detect']:.1f}x real time")  # fmt: skip

    # reading side by side: the same revolutions, this toolkit's way and the usual one, bit for bit
    peer_s = data_s if args.peer_duration is None else min(args.peer_duration, data_s)
    t1 = inp.t0_ns + round(peer_s * 1e9)
    c = time.process_time()
    ours = [digest(r.frame, r.t_ns, r.xyz_m, r.intensity, r.t_rel_s)
            for r in iter_sensor_revolutions(path, cfg.input.follower_vehicle, inp.t0_ns, t1)]  # fmt: skip
    ours_s = time.process_time() - c
    c = time.process_time()
    theirs = [digest(*r) for r in usual_revolutions(path, topics, inp.t0_ns, t1)]
    theirs_s = time.process_time() - c
    same = ours == theirs
    print(f"\nreading {len(ours)} sensor revolutions ({peer_s:.1f} s of data; CPU s, each incl. hashing the points)")
    print(f"  toolkit (chunk bytes, compiled decoder)        {ours_s:7.2f}  {peer_s / ours_s:6.1f}x real time")
    print(f"  usual (mcap reader, rosbags, numpy reference)  {theirs_s:7.2f}  {peer_s / theirs_s:6.1f}x real time")
    print(f"  ratio {theirs_s / ours_s:.1f}x; bit-identical: {same}{'' if same else '  <-- MISMATCH'}")
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
