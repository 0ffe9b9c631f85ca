"""`run_fuse`: the paper's perception simulator and two-node EKF pipeline on a prepared input.

With perception.source = "lidar" or "topic" the perceived poses come from the follower's LiDAR (the V2V
prediction starts from the follower's own localization, its raw poses fused absolutely) or from a topic of the
input (toolkit.fuse.perception) instead of the simulator; everything after them is the same.

Data flows one way: window -> raw-pose noise -> perception simulator -> rate decimation -> EKF node 1
-> EKF node 2 and the baseline (node 2 without perception) -> errors and metrics. Every intermediate
stream is returned in a FuseResult (toolkit/model.py), for the recorders (.rrd, MCAP) and the
evaluator. The frames are described in toolkit.fuse.frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from toolkit.config import FuseConfig, config_to_dict
from toolkit.errors import ConfigError, InputError
from toolkit.evaluate.api import evaluate
from toolkit.evaluate.metric_names import (
    DURATION_S,
    FUSED_ATE_TRANS_RMSE,
    FUSED_OVER_SMOOTHER_ATE_TRANS_RMSE,
    SMOOTHER_ATE_TRANS_RMSE,
    SMOOTHER_PREFIX,
    SMOOTHER_STREAM,
    STREAM_PREFIXES,
    stream_metric,
)
from toolkit.fuse.frames import BODY_FRAME, LOCAL_FRAME, WORLD_FRAME, start_transform, to_frame, transform_tree
from toolkit.fuse.load import FuseInput
from toolkit.fuse.metrics import ERROR_STREAMS, count_metrics, error_series, stream_metrics
from toolkit.fuse.nodes import NodeRun, anchored_track_covariance, fused_stream, run_node1, run_node2, run_nodes
from toolkit.fuse.progress import Progress, no_progress
from toolkit.fuse.window import window_streams, window_track
from toolkit.model import FuseResult
from toolkit.sim.decimate import keep_every
from toolkit.sim.noise import add_raw_noise, raw_covariance
from toolkit.sim.perception import simulate_perception
from toolkit.trajectory import Trajectory


def seed_streams(seed: int, n: int = 4) -> list[np.random.Generator]:
    """Independent generators per stage (raw noise, perception, ...) from one seed: a stage's draws
    do not change when another stage's settings do."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


def run_fuse(
    inp: FuseInput,
    config: FuseConfig,
    progress: Progress = no_progress,
    metrics_only: bool = False,
    node_threads: int | None = None,
) -> FuseResult:
    """Every stage of the paper's pipeline on a prepared input (see the module docstring).

    `metrics_only` computes what the metrics need and nothing a recording alone needs (node 1, the error
    series, the GPS tracks, the /tf series): the metrics are the same, the result holds only the streams
    they come from. A sweep's cells that do not record run so. `node_threads` (default: filter_threads())
    caps the EKF nodes run at once; the results do not depend on it."""
    if (inp.smart_vehicle, inp.follower_vehicle) != (config.input.smart_vehicle, config.input.follower_vehicle):
        raise ConfigError(
            f"input.smart_vehicle / input.follower_vehicle = V{config.input.smart_vehicle} / "
            f"V{config.input.follower_vehicle}, but the input was prepared for V{inp.smart_vehicle} / "
            f"V{inp.follower_vehicle}"
        )
    timings: dict[str, float] = {"load": inp.load_s}
    clock = [time.perf_counter()]

    def lap(stage: str) -> None:
        now = time.perf_counter()
        timings[stage] = now - clock[0]
        clock[0] = now

    progress("window")
    win = window_streams(inp, config.input.start_s, config.input.duration_s)
    rng_raw, rng_perc, _r2, _r3 = seed_streams(config.seed)
    lap("window")

    progress("raw_noise")
    noisy = add_raw_noise(win.follower_raw, config.raw_noise, rng_raw)
    lap("raw_noise")

    perceived = None
    perc = None
    sourced = config.perception.enabled and config.perception.source != "simulated"
    if config.perception.enabled and not sourced:
        progress("perception")
        smart_world = win.smart_raw if config.perception.smart_pose == "raw" else None
        perc = simulate_perception(win.smart_truth, win.follower_truth, config.perception, rng_perc, smart_world)
        if len(perc.perceived) == 0:
            raise InputError(_no_perception_message(inp, config, perc))
        perceived = perc.perceived
        lap("perception")

    progress("decimate")
    noisy_dec = keep_every(noisy, config.decimate.raw_keep_every)
    if config.raw_noise.correlation_time_s > 0 and config.decimate.raw_keep_every > 1:
        noisy_dec = replace(noisy_dec, cov=raw_covariance(noisy_dec, config.raw_noise))  # inflation at the new rate
    if perceived is not None:
        perceived = _decimated_perception(perceived, config)
    if len(noisy_dec) < 2:
        raise ConfigError(f"decimate.raw_keep_every = {config.decimate.raw_keep_every} leaves fewer than 2 raw poses")
    lap("decimate")

    p_wl, q_wl = start_transform(win.follower_truth)
    noisy_local = to_frame(noisy_dec, p_wl, q_wl, LOCAL_FRAME)

    detection = None
    if sourced:  # LiDAR or a topic (LiDAR's V2V prediction starts from the follower's own localization)
        from toolkit.fuse.perception import follower_estimate, sourced_perception

        estimate = None
        if config.perception.source == "lidar":
            progress("own localization")
            estimate = follower_estimate(config, noisy_dec, noisy_local, p_wl, q_wl)
            lap("own_localization")
        progress("perception")
        perceived, detection = sourced_perception(inp, config, win, estimate, rng_perc)
        perceived = _decimated_perception(perceived, config)
        lap("perception")

    progress("filter")
    jobs: dict[str, Callable[[], NodeRun]] = {}
    if not metrics_only:
        jobs["node1"] = lambda: run_node1(config, noisy_local)
    jobs["baseline"] = lambda: run_node2(config, noisy_dec, noisy_local, p_wl, q_wl, None, label="baseline")
    if perceived is not None:
        jobs["node2"] = lambda: run_node2(config, noisy_dec, noisy_local, p_wl, q_wl, perceived)
    runs, node_s = run_nodes(jobs, ("node2", "baseline"), node_threads)  # node 1 has the fewest inputs
    node1, base, node2 = runs.get("node1"), runs["baseline"], runs.get("node2")
    lap("filter")
    timings.update(node_s)
    timings.setdefault("node2", 0.0)
    if node2 is None:
        node2 = replace(base, diagnostics={})

    smoother = None
    if config.smoother.enabled:
        progress("smoother")
        from toolkit.fuse.smoother import run_smoother  # gtsam is an optional extra: imported when asked for

        smoother = run_smoother(config, noisy_dec, perceived, int(win.follower_truth.t_ns[0]), p_wl, q_wl)
        lap("smoother")

    progress("evaluate")
    streams: dict[str, Trajectory] = {
        "smart/ground_truth": win.smart_truth,
        "smart/raw": win.smart_raw,
        "follower/ground_truth": win.follower_truth,
        "follower/raw": win.follower_raw,
        "follower/noisy_raw": noisy_dec,
    }
    if perceived is not None:
        streams["follower/perceived"] = perceived
    if node1 is not None:
        streams["follower/node1"] = fused_stream(node1, (p_wl, q_wl))
    streams["follower/node2"] = fused_stream(node2)
    streams["follower/baseline"] = fused_stream(base)
    if config.node2.raw_fusion == "relative" and config.node2.baseline_covariance == "anchored":
        # the baseline has no absolute input: its map-frame uncertainty keeps the first raw pose's for good
        b = streams["follower/baseline"]
        streams["follower/baseline"] = anchored_track_covariance(b, noisy_dec.p[0], noisy_dec.cov[0])
    if smoother is not None:
        streams[SMOOTHER_STREAM] = smoother.trajectory
    transforms = (
        () if node1 is None else transform_tree(streams["follower/node1"], streams["follower/node2"], p_wl, q_wl)
    )

    truth = win.follower_truth
    errors = {
        name.split("/", 1)[1]: error_series(name.split("/", 1)[1], streams[name], truth)
        for name in ERROR_STREAMS
        if name in streams and not metrics_only
    }
    metrics: dict[str, float] = {}
    evaluated = {**STREAM_PREFIXES, **({SMOOTHER_PREFIX: SMOOTHER_STREAM} if smoother is not None else {})}
    for prefix, name in evaluated.items():
        values = stream_metrics(config, truth, streams[name])
        metrics.update({stream_metric(prefix, k): v for k, v in values.items()})
    metrics.update(count_metrics(noisy_dec, perc, perceived, node2, base, detection))
    if smoother is not None:
        from toolkit.fuse.smoother import smoother_run_metrics

        metrics.update(smoother_run_metrics(smoother))
        metrics[FUSED_OVER_SMOOTHER_ATE_TRANS_RMSE] = metrics[FUSED_ATE_TRANS_RMSE] / metrics[SMOOTHER_ATE_TRANS_RMSE]
    diagnostics = {**(node1.diagnostics if node1 else {}), **node2.diagnostics, **base.diagnostics}
    gps = {} if metrics_only else {k: window_track(g, win.t0_ns, win.t1_ns) for k, g in inp.gps.items()}
    lap("evaluate")
    metrics[DURATION_S] = (win.t1_ns - win.t0_ns) * 1e-9
    origin = np.round(truth.p[0], 0)
    return FuseResult(
        streams=streams,
        errors=errors,
        diagnostics=diagnostics,
        gps=gps,
        metrics=metrics,
        timings_s=timings,
        config=config_to_dict(config),
        origin_enu_m=origin,
        transforms=transforms,
        detections=None if detection is None else detection.series,
        notes=(
            *win.notes,
            *(() if smoother is None or smoother.solution.converged else (smoother.solution.message(),)),
        ),
    )


def _decimated_perception(perceived: Trajectory, config: FuseConfig) -> Trajectory:
    """The perceived poses at decimate.perception_keep_every (ConfigError when it keeps none)."""
    kept = keep_every(perceived, config.decimate.perception_keep_every)
    if len(kept) == 0:
        raise ConfigError(
            f"decimate.perception_keep_every = {config.decimate.perception_keep_every} keeps none of the "
            f"{len(perceived)} perceived poses"
        )
    return kept


def _no_perception_message(inp: FuseInput, cfg: FuseConfig, perc) -> str:
    p = cfg.perception
    why = []
    if perc.n_unpaired:
        why.append(f"{perc.n_unpaired} without a smart-vehicle pose within {p.max_dt_s:g} s")
    if perc.n_out_of_range:
        why.append(f"{perc.n_out_of_range} farther than perception.max_range_m = {p.max_range_m:g} m")
    if perc.n_out_of_fov:
        why.append(f"{perc.n_out_of_fov} with the leader outside perception.fov_deg = {p.fov_deg:g}")
    return (
        f"{inp.source}: the follower V{inp.follower_vehicle} is never within perception of the smart vehicle "
        f"V{inp.smart_vehicle} (of {perc.n_candidates} follower poses: {'; '.join(why) or 'none usable'}); "
        "check the vehicles, the time window and the perception limits"
    )


def warm_up() -> None:
    """Import and load (from numba's cache) everything a fuse run uses, on a tiny made-up problem: a fresh
    process's first run is otherwise ~1 s slower. Sweep workers do it while the input is being prepared."""
    n = 400  # 2 s at 200 Hz along a straight line
    t = np.arange(n, dtype=np.int64) * 5_000_000
    p = np.zeros((n, 3))
    p[:, 0] = 0.05 * np.arange(n)
    q = np.zeros((n, 4))
    q[:, 3] = 1.0
    cov = np.tile(np.eye(6) * 0.01, (n, 1, 1))
    tr = Trajectory(t, p, q, cov=cov, frame=WORLD_FRAME, child_frame=BODY_FRAME)
    cfg = FuseConfig()
    run = run_node2(cfg, tr, tr, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), tr)
    evaluate(tr, run.trajectory, max_diff_s=cfg.evaluate.max_diff_s, distances_m=[5.0], relative=True)
