"""The two EKF nodes of a fuse run (and the baseline): robot_localization parameters assembled from the
configuration, each node run through toolkit.filter, independent nodes run concurrently in threads."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from toolkit.config import FuseConfig
from toolkit.fuse.frames import BODY_FRAME, LOCAL_FRAME, WORLD_FRAME
from toolkit.model import SensorDiagnostics
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class NodeRun:
    """One EKF node's output: the trajectory (world frame of the node), twist, per-sensor diagnostics."""

    trajectory: Trajectory
    twist: np.ndarray  # (N, 6) body-frame linear and angular velocity
    twist_cov: np.ndarray  # (N, 6, 6)
    diagnostics: dict[str, SensorDiagnostics]
    fused: dict[str, int]
    rejected: dict[str, int]


def node_params(node_cfg, world_frame: str, sensors: list[dict]) -> dict:
    """robot_localization parameters (ekf.yaml keys) of one node: its table plus the pose inputs.

    Each sensor dict: name ("pose0"), topic, config, relative, differential, rejection_threshold."""
    params: dict = {
        "frequency": node_cfg.frequency,
        "two_d_mode": node_cfg.two_d_mode,
        "process_noise_covariance": list(node_cfg.process_noise_covariance),
        "initial_estimate_covariance": list(node_cfg.initial_estimate_covariance),
        "map_frame": WORLD_FRAME,
        "odom_frame": LOCAL_FRAME,
        "base_link_frame": BODY_FRAME,
        "world_frame": world_frame,
        "mode": node_cfg.mode,
    }
    if node_cfg.sensor_timeout > 0:
        params["sensor_timeout"] = node_cfg.sensor_timeout
    for s in sensors:
        n = s["name"]
        params[n] = s["topic"]
        params[f"{n}_config"] = list(s["config"])
        params[f"{n}_relative"] = bool(s.get("relative", False))
        params[f"{n}_differential"] = bool(s.get("differential", False))
        params[f"{n}_rejection_threshold"] = float(s.get("rejection_threshold", np.inf))
    return params


def run_node(params: dict, inputs: dict[str, Trajectory], names: dict[str, str], static: tuple = ()) -> NodeRun:
    """Run one EKF node (toolkit.filter) over pose inputs keyed by sensor name ("pose0", ...).

    `names` maps the filter's sensor names to the diagnostics names of the result ("node2/perception")."""
    from toolkit.filter.api import ekf_config_from_params, run_ekf  # lazy: numba

    cfg = ekf_config_from_params(params, static_transforms=tuple(static))
    res = run_ekf(cfg, inputs)
    diags = {names.get(k, k): replace(d, name=names.get(k, k)) for k, d in res.diagnostics.items()}
    return NodeRun(
        trajectory=res.trajectory,
        twist=np.asarray(res.state[:, 6:12], dtype=np.float64),
        twist_cov=np.asarray(res.twist_cov, dtype=np.float64),
        diagnostics=diags,
        fused={names.get(k, k): v for k, v in res.fused.items()},
        rejected={names.get(k, k): v for k, v in res.rejected.items()},
    )


def _static_map_odom(p_wl: np.ndarray, q_wl: np.ndarray):
    from toolkit.filter.api import StaticTransform  # lazy: numba

    return StaticTransform(WORLD_FRAME, LOCAL_FRAME, tuple(map(float, p_wl)), tuple(map(float, q_wl)))


def _sensor(name: str, topic: str, config: tuple, rejection_threshold: float) -> dict:
    """One pose input of node_params (absolute unless the caller adds relative / differential)."""
    return {"name": name, "topic": topic, "config": config, "rejection_threshold": rejection_threshold}


def run_node1(cfg: FuseConfig, noisy_local: Trajectory) -> NodeRun:
    """Node 1: the follower's noisy raw poses, in the local (start) frame -> odom_T_base_link."""
    n1 = cfg.node1
    raw = _sensor("pose0", "/follower/noisy_raw", n1.pose0_config, n1.pose0_rejection_threshold)
    sensors = [{**raw, "relative": n1.pose0_relative, "differential": n1.pose0_differential}]
    return run_node(node_params(n1, LOCAL_FRAME, sensors), {"pose0": noisy_local}, {"pose0": "node1/raw"})


def run_node2(
    cfg: FuseConfig,
    noisy_world: Trajectory,
    noisy_local: Trajectory,
    p_wl: np.ndarray,
    q_wl: np.ndarray,
    perceived: Trajectory | None,
    label: str = "node2",
) -> NodeRun:
    """Node 2 in the global frame: raw poses (relative / absolute / differential) + perceived poses
    (absolute). With `perceived` None it is the baseline."""
    n2 = cfg.node2
    mode = n2.raw_fusion
    raw_input = noisy_local if mode == "relative" else noisy_world
    raw = _sensor("pose0", "/follower/noisy_raw", n2.pose0_config, n2.pose0_rejection_threshold)
    sensors = [{**raw, "relative": mode == "relative", "differential": mode == "differential"}]
    inputs = {"pose0": raw_input}
    names = {"pose0": f"{label}/raw"}
    if perceived is not None:
        sensors.append(_sensor("pose1", "/follower/perceived", n2.pose1_config, n2.pose1_rejection_threshold))
        inputs["pose1"] = perceived
        names["pose1"] = f"{label}/perception"
    static = (_static_map_odom(p_wl, q_wl),)
    return run_node(node_params(n2, WORLD_FRAME, sensors), inputs, names, static)


def anchored_track_covariance(tr: Trajectory, anchor_p: np.ndarray, anchor_cov: np.ndarray) -> Trajectory:
    """A relatively fused track without any absolute input, its covariance made honest in the map frame.

    The track is the raw poses relative to the first one (the anchor), mapped through the known start: the
    anchor's error (position dp, small attitude rotation dth, world frame) stays in every pose for good, as
    p + dp + dth x (p - p_anchor), while the filter's own covariance only knows the noise since the start.
    So the anchor's covariance is added, its attitude part through the lever arm r = p - p_anchor:
    C_pp += C_dp + [r]x C_th [r]x^T, C_p,th += -[r]x C_th, C_th,th += C_th (the anchor's own cross terms kept)."""
    if tr.cov is None or len(tr) == 0:
        return tr
    c = np.asarray(anchor_cov, dtype=np.float64).reshape(6, 6)
    r = tr.p - np.asarray(anchor_p, dtype=np.float64)
    rx = np.zeros((len(tr), 3, 3))
    rx[:, 0, 1], rx[:, 0, 2], rx[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    rx[:, 1, 0], rx[:, 2, 0], rx[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
    c_th = c[3:, 3:]
    cross = -rx @ c_th
    add = np.zeros((len(tr), 6, 6))
    add[:, :3, :3] = c[:3, :3] + rx @ c_th @ np.swapaxes(rx, 1, 2) - rx @ c[3:, :3] - c[:3, 3:] @ np.swapaxes(rx, 1, 2)
    add[:, :3, 3:] = c[:3, 3:] + cross
    add[:, 3:, :3] = np.swapaxes(add[:, :3, 3:], 1, 2)
    add[:, 3:, 3:] = c_th
    return replace(tr, cov=tr.cov + add)


def fused_stream(run: NodeRun, frame_transform: tuple[np.ndarray, np.ndarray] | None = None) -> Trajectory:
    """A node's trajectory as a result stream in the global frame, with its twist (body frame)."""
    tr = run.trajectory
    if frame_transform is not None:
        tr = tr.transformed(frame_transform[0], frame_transform[1], frame=WORLD_FRAME)
    return replace(tr, twist=run.twist, twist_cov=run.twist_cov)


def run_nodes(
    jobs: dict[str, Callable[[], NodeRun]], first: tuple[str, ...] = (), threads: int | None = None
) -> tuple[dict[str, NodeRun], dict[str, float]]:
    """Run independent EKF nodes (node 1, node 2, the baseline), concurrently where the compiled kernel
    releases the GIL; returns their results (in the order of `jobs`) and each one's own wall time. The jobs
    named in `first` start first (the longest ones: fewer threads than jobs finish sooner so). `threads`
    (default: filter_threads()) caps the concurrent jobs. Results do not depend on any of these."""
    from toolkit.filter.api import filter_threads  # lazy: numba

    def timed(fn: Callable[[], NodeRun]) -> tuple[NodeRun, float]:
        t = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t

    n = min(threads or filter_threads(), len(jobs))
    if n <= 1:
        done = {k: timed(fn) for k, fn in jobs.items()}
    else:
        start = [k for k in first if k in jobs] + [k for k in jobs if k not in first]
        with ThreadPoolExecutor(max_workers=n) as pool:
            futures = {k: pool.submit(timed, jobs[k]) for k in start}
        done = {k: futures[k].result() for k in jobs}
    return {k: v[0] for k, v in done.items()}, {k: v[1] for k, v in done.items()}
