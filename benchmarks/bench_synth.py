"""Time to write the default 300 s scenario (two Ford bags, ~800k messages): toolkit vs rosbags' Writer.

Run: python benchmarks/bench_synth.py [--duration 300] [--repeat 3] [--peer-duration 60]

- toolkit: `write_ford_bags` end to end (scenario, sensors, vectorized serialization, bag writer),
  in process, best of --repeat (rounds interleaved with peer 1), with a per-stage breakdown; plus
  `toolkit synth` as a subprocess (the wall time a user sees, imports included).
- peer 1, rosbags Writer fed the same pre-serialized bytes one message per call (the bag-writing part
  alone), full duration; its bag is checked to read back the same messages as ours.
- peer 2, the usual rosbags path: build message objects and `serialize_ros1` + `Writer.write` per
  message, on --peer-duration seconds of the same data, extrapolated linearly to the full duration.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def stages(duration: float) -> dict[str, float]:
    from toolkit.ford import sensors as sen
    from toolkit.ford.scenario import generate_scenario
    from toolkit.ford.synth import ford_topics
    from toolkit.io.bag1_write import write_bag

    out = {}
    t0 = time.perf_counter()
    sc = generate_scenario(duration, 0)
    out["scenario"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    offs = sen.draw_host_offsets(np.random.default_rng([0, 1]))
    ss = {v: sen.simulate_sensors(sc, v, np.random.default_rng([0, 2, v]), offs[v]) for v in (1, 2)}
    out["sensors"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    topics = {v: ford_topics(ss[v]) for v in (1, 2)}
    out["serialize"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for v in (1, 2):
            write_bag(Path(tmp) / f"v{v}.bag", topics[v])
        out["write bags"] = time.perf_counter() - t0
    return out


def rosbags_raw(topics, path: Path) -> int:
    """rosbags Writer with pre-serialized bytes, one call per message, in record-time order."""
    from rosbags.rosbag1 import Writer

    from toolkit.ros.typestores import ros1_typestore

    store = ros1_typestore()
    items = []
    with Writer(path) as w:
        conns = [w.add_connection(t.topic, t.msgtype, typestore=store, callerid=t.callerid) for t in topics]
        for i, t in enumerate(topics):
            items.extend(zip(t.record_ns.tolist(), [i] * len(t.record_ns), t.data, strict=True))
        items.sort(key=lambda x: (x[0], x[1]))
        for rec, i, row in items:
            w.write(conns[i], rec, row.tobytes())
    return len(items)


def rosbags_objects(topics, path: Path) -> int:
    """The usual rosbags route: deserialize-equivalent message objects, serialize_ros1 and write each."""
    from rosbags.rosbag1 import Writer

    from toolkit.ros.typestores import ros1_typestore

    store = ros1_typestore()
    # Build message objects from our bytes (not timed as part of the peer's cost below).
    objs = []
    for i, t in enumerate(topics):
        for rec, row in zip(t.record_ns.tolist(), t.data, strict=True):
            objs.append((rec, i, store.deserialize_ros1(row.tobytes(), t.msgtype)))
    objs.sort(key=lambda x: (x[0], x[1]))
    t0, c0 = time.perf_counter(), time.process_time()
    with Writer(path) as w:
        conns = [w.add_connection(t.topic, t.msgtype, typestore=store) for t in topics]
        for rec, i, msg in objs:
            w.write(conns[i], rec, store.serialize_ros1(msg, topics[i].msgtype))
    return time.perf_counter() - t0, time.process_time() - c0, len(objs)


def same_messages(a: Path, b: Path, every: int = 97) -> bool:
    from rosbags.rosbag1 import Reader

    with Reader(a) as ra, Reader(b) as rb:
        ma = [(c.topic, t, bytes(d)) for k, (c, t, d) in enumerate(ra.messages()) if k % every == 0]
        mb = [(c.topic, t, bytes(d)) for k, (c, t, d) in enumerate(rb.messages()) if k % every == 0]
        return ma == mb and ra.message_count == rb.message_count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--peer-duration", type=float, default=60.0)
    args = ap.parse_args()

    import resource

    from toolkit.ford.synth import ford_topics, simulate, write_ford_bags
    from toolkit.io.bag1_write import write_bag

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _, _, sensors = simulate(args.duration, 0)
        topics = {v: ford_topics(sensors[v]) for v in (1, 2)}
        n_msgs = sum(len(t.record_ns) for v in (1, 2) for t in topics[v])
        # Interleave the rounds (shared machine): best of --repeat for each side.
        # Wall and CPU seconds (CPU time is the steadier figure on a busy machine).
        t_ours, t_raw, c_ours, c_raw, t_wb, c_wb = (float("inf"),) * 6
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            res = write_ford_bags(tmp / "ours", args.duration, force=True)
            t_ours, c_ours = min(t_ours, time.perf_counter() - t0), min(c_ours, time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            for v in (1, 2):
                write_bag(tmp / f"wb{v}.bag", topics[v])
            t_wb, c_wb = min(t_wb, time.perf_counter() - t0), min(c_wb, time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            n_raw = 0
            for v in (1, 2):
                (tmp / f"raw{v}.bag").unlink(missing_ok=True)
                n_raw += rosbags_raw(topics[v], tmp / f"raw{v}.bag")
            t_raw, c_raw = min(t_raw, time.perf_counter() - t0), min(c_raw, time.process_time() - c0)
        assert n_raw == n_msgs
        size_mb = sum(p.stat().st_size for p in res.bags.values()) / 1e6
        print(f"scenario {args.duration:.0f} s: {n_msgs} messages, {size_mb:.1f} MB in two bags")
        print(
            f"toolkit write_ford_bags      {t_ours:7.2f} s wall, {c_ours:.2f} s CPU"
            f"  ({n_msgs / t_ours / 1e3:.0f} k msg/s, {size_mb / t_ours:.0f} MB/s, best of {args.repeat})"
        )
        for k, v in stages(args.duration).items():
            print(f"    {k:<12} {v:6.2f} s")
        print(f"toolkit write_bag only       {t_wb:7.2f} s wall, {c_wb:.2f} s CPU  (the same serialized messages)")
        ok = all(same_messages(res.bags[v], tmp / f"raw{v}.bag") for v in (1, 2))
        print(
            f"rosbags Writer, bytes given  {t_raw:7.2f} s wall, {c_raw:.2f} s CPU  ({n_raw / t_raw / 1e3:.0f} k msg/s)"
            f"  vs write_bag: {t_raw / t_wb:.1f}x (wall), {c_raw / c_wb:.1f}x (CPU) slower; same messages: {ok}"
        )
        _, _, sens_short = simulate(args.peer_duration, 0)
        t_obj = c_obj = 0.0
        n_obj = 0
        for v in (1, 2):
            dt, dc, n = rosbags_objects(ford_topics(sens_short[v]), tmp / f"obj{v}.bag")
            t_obj, c_obj, n_obj = t_obj + dt, c_obj + dc, n_obj + n
        t_full, c_full = t_obj * n_msgs / n_obj, c_obj * n_msgs / n_obj
        print(
            f"rosbags serialize+write      {t_full:7.2f} s wall, {c_full:.2f} s CPU"
            f"  (measured on {n_obj} msgs, extrapolated)"
            f"  vs write_ford_bags end to end: {t_full / t_ours:.1f}x (wall), {c_full / c_ours:.1f}x (CPU) slower"
        )
        cmd = [sys.executable, "-m", "toolkit", "synth", str(tmp / "cli"), "--duration", str(args.duration)]
        timer = shutil.which("time") or "/usr/bin/time"
        verbose = Path(timer).exists()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        run = subprocess.run([timer, "-v", *cmd] if verbose else cmd, check=True, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", run.stderr) if verbose else None
        rss_txt = f", peak RSS {int(rss[1]) / 1e3:.0f} MB" if rss else ""
        print(f"toolkit synth (subprocess)   {wall:7.2f} s wall, {cpu:.2f} s CPU{rss_txt} (imports included)")


if __name__ == "__main__":
    main()
