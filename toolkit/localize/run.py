"""`localize`: read the configured topics, run `run_ekf`, write `/odometry/filtered` and `/tf` to an MCAP.

The inputs are decoded straight from the serialized bytes (toolkit.io.topics); the output is
nav_msgs/Odometry (full pose and twist covariance) and tf2_msgs/TFMessage (world_frame -> base_link)
with ROS 2 encoding, written atomically.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import ConfigError, InputError, MissingTopicError
from toolkit.filter.api import EkfConfig, EkfResult, run_ekf
from toolkit.filter.sensors import StaticTransform
from toolkit.io.atomic import check_not_input, check_writable
from toolkit.io.mcap_writer import McapWriter
from toolkit.io.reader import check_input
from toolkit.io.topics import norm_topic, open_topics
from toolkit.localize import inputs as li
from toolkit.localize.output import write_output


@dataclass(frozen=True)
class LocalizeSummary:
    """What `localize` did, for printing."""

    result: EkfResult
    input_duration_s: float
    wall_s: float
    n_messages: int
    output: Path
    warnings: tuple[str, ...] = ()

    @property
    def speedup(self) -> float:
        return self.input_duration_s / self.wall_s if self.wall_s > 0 else math.inf

    def lines(self) -> list[str]:
        r = self.result
        out = []
        names = list(r.fused)
        w = max([len(n) for n in names] + [6])
        out.append(f"{'stream':<{w}}  {'fused':>8} {'rejected':>8} {'nonfinite':>9} {'old stamp':>9}")
        for n in names:
            out.append(
                f"{n:<{w}}  {r.fused[n]:>8} {r.rejected[n]:>8} {r.dropped_nonfinite[n]:>9} {r.old_stamp.get(n, 0):>9}"
            )
        if len(r.state):
            x = r.state[-1]
            sig = np.sqrt(np.clip(np.diagonal(r.trajectory.cov[-1]), 0.0, None))
            out.append(
                f"final pose @ {r.trajectory.t_ns[-1] * 1e-9:.3f} s: "
                f"x {x[0]:.3f} ± {sig[0]:.3f} m, y {x[1]:.3f} ± {sig[1]:.3f} m, z {x[2]:.3f} ± {sig[2]:.3f} m, "
                f"roll {math.degrees(x[3]):.2f} ± {math.degrees(sig[3]):.2f}°, "
                f"pitch {math.degrees(x[4]):.2f} ± {math.degrees(sig[4]):.2f}°, "
                f"yaw {math.degrees(x[5]):.2f} ± {math.degrees(sig[5]):.2f}°"
            )
        out.append(
            f"{len(r.state)} states published to {self.output} from {self.n_messages} messages; "
            f"{self.input_duration_s:.1f} s of data in {self.wall_s:.3f} s wall ({self.speedup:,.0f}x real time)"
        )
        return out


def read_inputs(
    path: Path,
    config: EkfConfig,
    progress: Callable[[float], None] | None = None,
    extra_transforms: tuple[StaticTransform, ...] = (),
) -> tuple[dict, tuple[StaticTransform, ...], int, int]:
    """The sensors' input series (by sensor name), the file's /tf_static transforms and its time range; the
    inputs' frame ids resolved against the frames the params, /tf_static and `extra_transforms` (--tf) name."""
    wanted: dict[str, str] = {}
    for s in config.sensors:
        wanted.setdefault(norm_topic(s.topic), s.name)
    skip = {t: li.skipped_fields([s for s in config.sensors if norm_topic(s.topic) == t]) for t in wanted}
    with open_topics(path) as src:
        try:
            src.require(wanted)
        except MissingTopicError as err:
            present = ", ".join(sorted(err.present)) or "none"
            listed = ", ".join(f"{t} ({wanted[t]})" for t in err.missing)
            raise MissingTopicError(
                f"{path}: params reference topics missing from the input: {listed}; topics present: {present}",
                err.missing,
                err.present,
            ) from None
        li.check_types(src.topics, list(config.sensors), norm_topic)
        statics = [li.TF_STATIC] if src.topics.get(li.TF_STATIC) == li.TF_TYPE else []
        data = src.read([*wanted, *statics], skip, progress)
        start_ns, end_ns = src.start_ns, src.end_ns
    empty = [f"{norm_topic(s.topic)} ({s.name})" for s in config.sensors if norm_topic(s.topic) not in data]
    if empty:
        raise InputError(f"{path}: no messages on {', '.join(empty)}")
    file_tf = tuple(li.static_transforms(data.get(li.TF_STATIC)))
    known = li.known_frames(config, file_tf + tuple(extra_transforms))
    series = {s.name: li.sensor_series(s, data[norm_topic(s.topic)], known) for s in config.sensors}
    return series, file_tf, start_ns, end_ns


def localize(
    input_path: str | Path,
    config: EkfConfig,
    output: str | Path,
    force: bool = False,
    extra_transforms: tuple[StaticTransform, ...] = (),
    topic_out: str = "/odometry/filtered",
    progress: Callable[[float], None] | None = None,
    warnings: tuple[str, ...] = (),
    timings: dict[str, float] | None = None,
) -> LocalizeSummary:
    """Run the EKF over `input_path` and write the estimate to `output` (MCAP, ROS 2). Atomic.

    `timings`, when given, receives the wall seconds of "read" (decoding the input), "prepare",
    "filter" (see run_ekf) and "write" (encoding and writing the MCAP).
    """
    t_start = time.perf_counter()
    path = check_input(input_path)
    out = Path(output)
    check_writable(out, force)
    check_not_input([out], [path])
    if not config.sensors:
        raise ConfigError("the parameters configure no sensor (odom0, pose0, twist0, imu0)")
    inputs, statics, start_ns, end_ns = read_inputs(path, config, progress, tuple(extra_transforms))
    ranges = {s.name: (int(inputs[s.name].t_ns.min()), int(inputs[s.name].t_ns.max())) for s in config.sensors}
    lo = max(r[0] for r in ranges.values())
    hi = min(r[1] for r in ranges.values())
    if lo > hi:
        detail = ", ".join(f"{k} {a * 1e-9:.3f}-{b * 1e-9:.3f} s" for k, (a, b) in ranges.items())
        raise InputError(f"{path}: the inputs do not overlap in time ({detail}); nothing to fuse together")
    cfg = replace(config, static_transforms=tuple(config.static_transforms) + statics + tuple(extra_transforms))
    stages: dict[str, float] = {"read": time.perf_counter() - t_start}
    writer: list = []  # the open McapWriter, once the filter's output is there
    hook: dict[str, float] = {}

    def start_writing(o) -> None:
        # called as soon as the compiled run ends: the output's zstd compression (worker thread, GIL
        # released) then runs while run_ekf assembles its result
        th = time.perf_counter()
        if len(o.state) == 0:
            raise InputError(f"{path}: the filter published no state (no usable measurement)")
        st = o.state
        q = geo.quat_from_rpy(st[:, 3], st[:, 4], st[:, 5])  # as EkfResult.trajectory.q
        w = McapWriter(out, force=force, batched=True, checksum_in_caller=True)
        w.__enter__()
        writer.append(w)
        write_output(w, o.t_ns, st, q, o.pose_cov, o.twist_cov, cfg.world, cfg.child_frame, cfg.publish_tf, topic_out)
        w.metadata(
            "toolkit.localize",
            {"input": str(path), "world_frame": cfg.world, "base_link_frame": cfg.child_frame, "mode": cfg.mode},
        )
        hook["s"] = time.perf_counter() - th

    try:
        result = run_ekf(cfg, inputs, stages, on_output=start_writing)
    except BaseException as err:
        if writer:  # the partial output is deleted
            writer[0].__exit__(type(err), err, err.__traceback__)
        raise
    t_write = time.perf_counter()
    writer[0].__exit__(None, None, None)
    n_msgs = sum(len(v) for v in inputs.values())
    wall = time.perf_counter() - t_start
    stages["write"] = time.perf_counter() - t_write + hook.get("s", 0.0)
    if timings is not None:
        timings.update(stages)
    dur = max(end_ns - start_ns, 0) * 1e-9
    return LocalizeSummary(result, dur, wall, n_msgs, out, tuple(warnings))
