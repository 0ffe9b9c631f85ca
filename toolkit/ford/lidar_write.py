"""A vehicle's bag with LiDAR: the Ford topics, `/lidar_<color>_scan` per sensor and `/ground_truth/objects`,
streamed window by window (memory flat in duration), plus the calibration and extrinsics files.

Timing: a scan's packets are stamped with the host clock at their first firing (GPS time + the vehicle's
host-clock offset); the scan is recorded 1-3 ms after its last packet ends. The ground truth is a 10 Hz
grid of GPS times, stamped on the host clock, recorded 1-3 ms later (toolkit.ford.lidar_msgs).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.ford import lidar_msgs, lidar_rig
from toolkit.ford.lidar_synth import LidarSimulator
from toolkit.ford.scene import Scene
from toolkit.geometry import matrix_to_quat
from toolkit.io.bag1_write import BagStreamWriter, Connection, RawTopic
from toolkit.lidar import hdl32e
from toolkit.lidar.extrinsics import write_extrinsics

WINDOW_NS = 1_000_000_000
OBJECTS_PERIOD_NS = 100_000_000
OBJECTS_RANGE_M = hdl32e.MAX_RANGE_M
PACKET_NS = 552_960


@dataclass(frozen=True)
class LidarSchedule:
    """The revolutions of one sensor: (number, first packet, end packet) and their record times."""

    sim: LidarSimulator
    bounds: list[tuple[int, int, int]]
    record_ns: np.ndarray


def _schedule(sim: LidarSimulator, host_offset_ns: int, rng: np.random.Generator) -> LidarSchedule:
    truth = sim.truth
    bounds = sim.revolution_bounds(int(truth.t_ns[0]), int(truth.t_ns[-1]))
    last = np.array([sim.t0_ns + (k1 - 1) * PACKET_NS for _, _, k1 in bounds], dtype=np.int64)
    latency = rng.integers(1_000_000, 3_000_000, size=len(bounds))
    return LidarSchedule(sim, bounds, last + PACKET_NS + host_offset_ns + latency)


def objects_message(scene: Scene, vehicle: int, seq: int, t_gps_ns: int, host_offset_ns: int) -> bytes:
    """The ground-truth MarkerArray of the cars around `vehicle` at GPS time t."""
    p, _, _ = scene.truth_at(vehicle, t_gps_ns)
    cars = scene.cars_near(vehicle, t_gps_ns, p[:2], OBJECTS_RANGE_M)
    names = [str(n) for n in cars.ids]
    roles = [str(r) for r in cars.role]
    numbers = np.array([lidar_msgs.object_number(n, r) for n, r in zip(names, roles, strict=True)], np.int64)
    quat = matrix_to_quat(cars.rot) if len(cars) else np.zeros((0, 4))
    return lidar_msgs.encode_objects(seq, t_gps_ns + host_offset_ns, names, roles, numbers, cars.center, quat,
                                     cars.size_m)  # fmt: skip


def write_lidar_bag(
    path: str | Path,
    topics: Sequence[RawTopic],
    scene: Scene,
    vehicle: int,
    colors: Sequence[str],
    host_offset_ns: int,
    seed: int,
    *,
    compression: str = "none",
    callerid: str | None = None,
    progress: Callable[[float, float], None] | None = None,
    split: bool = False,
) -> dict[str, int]:
    """Write the bag; returns the number of scans per LiDAR topic. `split`: cast the second half of the sensors in a
    forked process when the machine has a second core (the same bytes: each sensor's draws are its own)."""
    conns = [Connection(t.topic, t.msgtype, t.msgdef, t.md5sum, t.callerid, t.latching) for t in topics]
    conns += [lidar_msgs.connection(lidar_rig.MOUNTS[c].topic, lidar_msgs.SCAN_MSGTYPE, callerid) for c in colors]
    conns.append(lidar_msgs.connection(lidar_msgs.OBJECTS_TOPIC, lidar_msgs.OBJECTS_MSGTYPE, callerid))  # ground truth
    rng = np.random.default_rng([int(seed), 20, int(vehicle)])
    scheds = []
    for i, color in enumerate(colors):
        sim = LidarSimulator(scene, vehicle, color, np.random.default_rng([int(seed), 21, int(vehicle), i]))
        scheds.append(_schedule(sim, host_offset_ns, rng))
    truth = scene.scenario.truth(vehicle)
    gt_gps = np.arange(int(truth.t_ns[0]), int(truth.t_ns[-1]) + 1, OBJECTS_PERIOD_NS, dtype=np.int64)
    gt_rec = gt_gps + host_offset_ns + rng.integers(1_000_000, 3_000_000, size=len(gt_gps))
    n_fixed = len(topics)
    gt_conn = n_fixed + len(colors)
    times = [np.asarray(r) for r in [*(t.record_ns for t in topics), *(s.record_ns for s in scheds), gt_rec] if len(r)]
    t_lo, t_hi = min(int(r.min()) for r in times), max(int(r.max()) for r in times)
    total = sum(len(s.bounds) for s in scheds)
    done = 0
    windows = [(w0, w0 + WINDOW_NS) for w0 in range(t_lo, t_hi + 1, WINDOW_NS)]
    sensors = list(range(len(colors)))
    remote = sensors[len(sensors) // 2 :] if split and len(sensors) >= 2 and can_fork() else []
    local = [i for i in sensors if i not in remote]
    with (
        BagStreamWriter(path, conns, compression=compression) as writer,
        _ScanWorker(scheds, remote, colors, host_offset_ns, windows) as worker,
    ):
        for w0, w1 in windows:
            batches = []
            for i, t in enumerate(topics):
                rec = np.asarray(t.record_ns)
                a, b = np.searchsorted(rec, [w0, w1])
                batches.append((i, rec[a:b], t.data[a:b]))
            scans = [*_window_scans(scheds, local, colors, host_offset_ns, w0, w1), *worker.next()]
            for i, rec, msgs in sorted(scans, key=lambda x: x[0]):
                done += len(msgs)
                batches.append((n_fixed + i, rec, msgs))
            a, b = np.searchsorted(gt_rec, [w0, w1])
            gt = [objects_message(scene, vehicle, j, int(gt_gps[j]), host_offset_ns) for j in range(a, b)]
            batches.append((gt_conn, gt_rec[a:b], gt))
            writer.write(batches)
            if progress is not None:
                progress(done, total)
    return {lidar_rig.MOUNTS[c].topic: len(s.bounds) for c, s in zip(colors, scheds, strict=True)}


def _window_scans(scheds, sensors, colors, host_offset_ns: int, w0: int, w1: int) -> list:
    """[(sensor index, record times, encoded VelodyneScans)] of `sensors`' revolutions recorded in [w0, w1)."""
    out = []
    for i in sensors:
        s = scheds[i]
        a, b = np.searchsorted(s.record_ns, [w0, w1])
        frame = lidar_rig.MOUNTS[colors[i]].frame
        msgs = []
        for j in range(a, b):
            rev = s.sim.revolution(*s.bounds[j])
            msgs.append(lidar_msgs.encode_scan(j, frame, rev.t_first_ns + host_offset_ns, rev.packets))
        out.append((i, s.record_ns[a:b], msgs))
    return out


def can_fork() -> bool:
    """A second core and the fork start method: worth a worker process."""
    import multiprocessing
    import os

    return (os.cpu_count() or 1) >= 2 and "fork" in multiprocessing.get_all_start_methods()


class _ScanWorker:
    """Some sensors' scans cast in a forked process, window by window, handed over through a bounded queue (a few
    windows ahead: memory stays flat); no process (and no scans) without sensors."""

    def __init__(self, scheds, sensors, colors, host_offset_ns: int, windows) -> None:
        import multiprocessing

        self.proc = None
        if not sensors:
            return
        ctx = multiprocessing.get_context("fork")
        self.queue = ctx.Queue(maxsize=3)
        args = (self.queue, scheds, sensors, colors, host_offset_ns, windows)
        self.proc = ctx.Process(target=_scan_worker_main, args=args, daemon=True)
        self.proc.start()

    def __enter__(self) -> _ScanWorker:
        return self

    def next(self) -> list:
        """The worker's scans of the next window (waits for it; a dead worker is an error, not a hang)."""
        import queue

        if self.proc is None:
            return []
        while True:
            try:
                item = self.queue.get(timeout=5.0)
                break
            except queue.Empty:
                if not self.proc.is_alive():
                    raise RuntimeError(f"the LiDAR worker process died (exit code {self.proc.exitcode})") from None
        if isinstance(item, BaseException):
            raise item
        return item

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.terminate()
            self.proc.join()
            self.queue.close()


def _scan_worker_main(q, scheds, sensors, colors, host_offset_ns: int, windows) -> None:
    try:
        for w0, w1 in windows:
            q.put(_window_scans(scheds, sensors, colors, host_offset_ns, w0, w1))
    except BaseException as err:  # handed to the parent, which raises it
        q.put(err)


def lidar_file_paths(out_dir: str | Path, colors: Sequence[str]) -> list[Path]:
    """Where the calibration YAML and the sensors' extrinsics YAML files go: beside the bags."""
    out = Path(out_dir)
    return [out / lidar_rig.CALIBRATION_FILE, *(out / lidar_rig.MOUNTS[c].extrinsics_file for c in colors)]


def write_lidar_files(out_dir: str | Path, colors: Sequence[str]) -> list[Path]:
    """The calibration YAML and one extrinsics YAML per sensor (atomic each)."""
    paths = lidar_file_paths(out_dir, colors)
    hdl32e.write_calibration(paths[0])
    for c, path in zip(colors, paths[1:], strict=True):
        write_extrinsics(path, lidar_rig.MOUNTS[c].extrinsics())
    return paths
