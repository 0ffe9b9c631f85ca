"""Library entry of the EKF, used by `toolkit fuse` and `toolkit localize`.

    config = ekf_config_from_params({"frequency": 30.0, "pose0": "/raw", "pose0_config": [...], ...})
    result = run_ekf(config, {"pose0": trajectory})

`SensorConfig` is one robot_localization input (pose0, odom1, imu0, ...); `EkfConfig` the node's
parameters with robot_localization's defaults (both in toolkit.filter.config); `run_ekf` preprocesses
every input (vectorized), builds the node's schedule (timer ticks or per message) and runs the whole
sequence in one compiled call.
`EkfResult.trajectory` holds the published poses with their 6x6 pose covariance in `world_frame`.
Per-stream counts and diagnostics are keyed by robot_localization's stream names: the sensor's name
for pose and twist inputs, NAME_pose / NAME_twist for odometry, and NAME_pose / NAME_twist /
NAME_acceleration for IMUs.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import ConfigError, InputError
from toolkit.filter import kernel as K
from toolkit.filter import node
from toolkit.filter.config import EkfConfig, SensorConfig
from toolkit.filter.params import parse_params
from toolkit.filter.sensors import (
    Frames,
    ImuSeries,
    OdometrySeries,
    StaticTransform,
    Stream,
    TransformTree,
    TwistSeries,
    build_streams,
)
from toolkit.model import SensorDiagnostics
from toolkit.trajectory import Trajectory

__all__ = [
    "EkfConfig",
    "EkfResult",
    "ImuSeries",
    "OdometrySeries",
    "SensorConfig",
    "StaticTransform",
    "TwistSeries",
    "ekf_config_from_params",
    "run_ekf",
]


@dataclass(frozen=True)
class EkfResult:
    """What one EKF run produced.

    trajectory: published poses (t_ns, p, q, cov (N, 6, 6) pose covariance), frame = world_frame.
    state: (N, 15) full published states; twist_cov: (N, 6, 6) velocity covariance (body frame).
    diagnostics / fused / rejected / dropped_nonfinite / old_stamp / ignored: per stream.
    """

    trajectory: Trajectory
    state: np.ndarray
    twist_cov: np.ndarray
    diagnostics: dict[str, SensorDiagnostics]
    fused: dict[str, int]
    rejected: dict[str, int]
    dropped_nonfinite: dict[str, int]
    old_stamp: dict[str, int] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)
    unprocessed: dict[str, int] = field(default_factory=dict)  # still queued when the input ended
    n_measurements: int = 0
    n_reverts: int = 0


def ekf_config_from_params(params: dict, **overrides) -> EkfConfig:
    """An EkfConfig from robot_localization-style keys (as in ekf.yaml: `pose0`, `pose0_config`, ...).

    Strict, for parameters assembled by code (the pipeline's nodes): whatever `parse_params` would warn
    about (an unknown or misspelled key, an option this node ignores) is a ConfigError naming it, so
    nothing is dropped silently. Wrong types or shapes raise ConfigError naming the key. A user's
    ekf.yaml goes through `toolkit.filter.params.parse_params`, which returns the warnings instead.
    """
    cfg, warnings = parse_params(params)
    if warnings:
        raise ConfigError("EKF node parameters must parse without a warning: " + "; ".join(warnings))
    return replace(cfg, **overrides) if overrides else cfg


def pack_streams(streams: list[Stream]) -> node.Packed:
    """Index the streams' measurements; `seq` orders ties like message delivery (arrival, input, part)."""
    if not streams:
        raise InputError("no measurements: no configured sensor has data")
    cat = np.concatenate
    lens = [len(s) for s in streams]
    sid = cat([np.full(n, i, np.int64) for i, n in enumerate(lens)])
    row = cat([np.arange(n, dtype=np.int64) for n in lens])
    inputs = {n: i for i, n in enumerate(dict.fromkeys(s.input_name for s in streams))}
    log_t = cat([s.log_t_ns for s in streams])
    inp = cat([np.full(len(s), inputs[s.input_name], np.int64) for s in streams])
    msg = cat([s.msg_index for s in streams])
    part = cat([np.full(len(s), s.part, np.int64) for s in streams])
    # (input, message, part) identifies a measurement: one int64 key for the ties of log_t. Each stream
    # is in arrival order, so a stable sort of log_t alone usually leaves the ties ordered already
    key = (inp * (np.int64(1) << 40) + msg) * 4 + part
    order = np.argsort(log_t, kind="stable")
    lt, kt = log_t[order], key[order]
    if np.any((lt[1:] == lt[:-1]) & (kt[1:] < kt[:-1])):
        order = np.lexsort((key, log_t))
    seq = np.empty(len(order), np.int64)
    seq[order] = np.arange(len(order))
    return node.Packed(
        t_ns=cat([s.t_ns for s in streams]),
        log_t_ns=log_t,
        seq=seq,
        stream=sid,
        row=row,
        z=[s.z for s in streams],
        mask=[s.mask for s in streams],
        cov6=[s.cov6 for s in streams],
        flags=[s.flags.astype(np.int64) for s in streams],
        off_s=np.array([s.off for s in streams], np.int64),
        dex_s=np.array([s.dex for s in streams], float).reshape(-1, 15),
        lever_s=np.array([s.lever for s in streams], float).reshape(-1, 3),
        thresh_s=np.array([s.threshold for s in streams], float),
    )


_OVERLAP_MIN = 50_000  # measurements from which flattening runs in a thread while the schedule is built


def filter_threads() -> int:
    """Threads the EKF may use ($TOOLKIT_FILTER_THREADS; default: up to 3, one per core). `fuse` runs its
    independent nodes on that many; a sweep worker, which is one core, gets 1."""
    env = os.environ.get("TOOLKIT_FILTER_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ConfigError(f"TOOLKIT_FILTER_THREADS={env!r}: expected a whole number of threads") from None
    return max(1, min(3, os.cpu_count() or 1))


def _in_thread(fn: Callable, *args) -> Callable:
    """Start fn(*args) in a thread; the returned function joins it and returns its result (or raises)."""
    box: dict = {}

    def run() -> None:
        try:
            box["result"] = fn(*args)
        except BaseException as err:  # re-raised in the caller's thread
            box["error"] = err

    th = threading.Thread(target=run, name=f"ekf-{getattr(fn, '__name__', 'helper')}", daemon=True)
    th.start()

    def join():
        th.join()
        if "error" in box:
            raise box["error"]
        return box["result"]

    return join


def _n_rows(data) -> int:
    t = getattr(data, "t_ns", None)
    return len(t) if t is not None else 0


def _build_streams(sensors: tuple[SensorConfig, ...], inputs: dict, frames: Frames) -> list[Stream]:
    """build_streams; with more than one EKF thread allowed and a long input, the first sensor's streams are
    built in a second thread (numpy releases the GIL in its loops) while the others are built here."""
    big = sum(_n_rows(inputs.get(s.name)) for s in sensors) >= _OVERLAP_MIN
    if len(sensors) < 2 or not big or filter_threads() <= 1:
        return build_streams(sensors, inputs, frames)
    first = _in_thread(build_streams, sensors[:1], inputs, frames)
    try:
        rest = build_streams(sensors[1:], inputs, frames)
    except BaseException:
        first()  # the first sensor's error, if it has one, is the one reported (as when built in order)
        raise
    return first() + rest


def run_ekf(
    config: EkfConfig,
    inputs: dict[str, Trajectory | TwistSeries | ImuSeries | OdometrySeries],
    timings: dict[str, float] | None = None,
    *,
    on_output: Callable[[node.NodeOutput], None] | None = None,
) -> EkfResult:
    """Run one EKF node over the inputs (keyed by SensorConfig.name); see the module docstring.

    `timings`, when given, receives the wall seconds of "prepare" (sensor preprocessing, packing,
    scheduling, the kernel's flat arrays) and "filter" (the compiled run and the result's assembly).
    `on_output`, when given, is called with the node's raw output (published states and covariances)
    as soon as the compiled run ends, before the result is assembled: `localize` starts writing there.
    Its wall time is not counted in "filter".
    """
    t0 = time.perf_counter()
    frames = Frames(
        world=config.world,
        base_link=config.base_link_frame,
        tree=TransformTree(config.static_transforms),
        two_d=config.two_d_mode,
        gravity=config.gravitational_acceleration,
        differential_covariance=config.differential_covariance,
        acceleration_lever_arm=config.acceleration_lever_arm,
    )
    if not config.sensors:
        raise ConfigError("no sensors configured (pose0, odom0, twist0 or imu0)")
    streams = _build_streams(config.sensors, inputs, frames)
    packed = pack_streams(streams)
    # the kernel's flat arrays and the schedule are independent: copying the one (numpy, GIL released)
    # overlaps building the other (compiled, nogil) on a second core
    flat_args = (packed.z, packed.mask, packed.cov6, packed.flags, packed.stream, packed.row)
    overlap = len(packed.t_ns) >= _OVERLAP_MIN and filter_threads() > 1
    flatten = _in_thread(K.flatten_streams, *flat_args) if overlap else None
    schedule = node.make_schedule(config, packed)
    flat = flatten() if flatten is not None else K.flatten_streams(*flat_args)
    t1 = time.perf_counter()
    out = node.execute(schedule, packed, config, flat)
    hook_s = 0.0
    if on_output is not None:
        th = time.perf_counter()
        on_output(out)
        hook_s = time.perf_counter() - th
    result = _result(config, streams, packed, out)
    if timings is not None:
        timings["prepare"] = timings.get("prepare", 0.0) + t1 - t0
        timings["filter"] = timings.get("filter", 0.0) + time.perf_counter() - t1 - hook_s
    return result


def _result(config: EkfConfig, streams: list[Stream], packed: node.Packed, out: node.NodeOutput) -> EkfResult:
    st = out.state
    q = geo.quat_from_rpy(st[:, 3], st[:, 4], st[:, 5]) if len(st) else np.zeros((0, 4))
    traj = Trajectory(
        t_ns=out.t_ns,
        p=st[:, :3],
        q=q,
        cov=out.pose_cov,
        frame=config.world,
        child_frame=config.child_frame,
        meta={"source": "ekf"},
    )
    diagnostics: dict[str, SensorDiagnostics] = {}
    fused, rejected, dropped, old, ignored, unprocessed = ({} for _ in range(6))  # stream name -> count
    ends = np.cumsum([len(s) for s in streams])  # pack_streams lays the streams out one after another
    for i, s in enumerate(streams):
        sel = slice(int(ends[i]) - len(s), int(ends[i]))
        status = out.status[sel]
        t = packed.t_ns[sel]
        is_gated = status == K.ST_GATED
        if len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):  # already in stamp order: a stable sort keeps it
            t_sorted, innov, nis, gated = t.copy(), out.innovation[sel], out.nis[sel].copy(), is_gated
        else:
            order = np.argsort(t, kind="stable")
            t_sorted, innov, nis = t[order], out.innovation[sel][order], out.nis[sel][order]
            gated = is_gated[order]
        cols = np.flatnonzero(K.columns_used(np.ascontiguousarray(s.mask, bool))) if len(s) else np.zeros(0, int)
        diagnostics[s.name] = SensorDiagnostics(
            name=s.name,
            t_ns=t_sorted,
            labels=tuple(K.STATE_NAMES[c] for c in cols),
            innovation=innov[:, cols],
            nis=nis,
            gated=gated,
        )
        counts = np.bincount(status.view(np.uint8), minlength=5)  # statuses are the small codes K.ST_*
        fused[s.name] = int(counts[K.ST_FUSED] + counts[K.ST_INIT])
        rejected[s.name] = int(counts[K.ST_GATED])
        dropped[s.name] = int(s.counts.get("nonfinite", 0))
        old[s.name] = int(s.counts.get("old_stamp", 0))
        ignored[s.name] = int(s.counts.get("ignored", 0))
        unprocessed[s.name] = int(counts[K.ST_UNPROCESSED])
    return EkfResult(
        trajectory=traj,
        state=st,
        twist_cov=out.twist_cov,
        diagnostics=diagnostics,
        fused=fused,
        rejected=rejected,
        dropped_nonfinite=dropped,
        old_stamp=old,
        ignored=ignored,
        unprocessed=unprocessed,
        n_measurements=len(packed.t_ns),
        n_reverts=out.n_reverts,
    )
