"""The fuse run's smoother stage: node 2's measurements into the factor-graph smoother (toolkit.smooth).

The same inputs as node 2: the follower's noisy raw poses in the map frame (that is, its odom-frame raw
poses through the static map -> odom transform) and the perceived poses, each with its message covariance
and node 2's update vector (pose0_config, pose1_config) saying which coordinates it measures. The prior:
the known start pose (map -> odom) at the window's first ground-truth stamp, as node 2 knows it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.config import FuseConfig
from toolkit.evaluate.metric_names import SMOOTHER_RUN_NAMES
from toolkit.fuse.frames import BODY_FRAME, WORLD_FRAME
from toolkit.smooth.model import (
    BIAS,
    POSE,
    RATE,
    RAW_BIAS_SIGMA,
    RAW_BIAS_TAU_S,
    STATE_DIM,
    PoseMeasurements,
    Problem,
    SmootherSettings,
    Solution,
)
from toolkit.smooth.solve import smooth
from toolkit.trajectory import Trajectory

RATE_PRIOR_SIGMA = (30.0, 30.0, 5.0, 1.0, 1.0, 2.0)  # m/s and rad/s: the start velocity is not known


@dataclass(frozen=True)
class SmootherRun:
    """The smoother's stream (keyframe poses, marginal covariance at the ellipsoid rate) and its solution."""

    trajectory: Trajectory
    solution: Solution
    wall_s: float


def settings_of(cfg: FuseConfig) -> SmootherSettings:
    """toolkit.smooth's settings from the [smoother] section (degrees to radians; the keyframe rate and an empty
    raw_bias_sigma / raw_bias_tau_s defaulted: node 2's rate, the synthetic follower's raw-pose error)."""
    s = cfg.smoother
    deg = np.pi / 180.0
    sigma = tuple(float(v) * (deg if i >= 3 else 1.0) for i, v in enumerate(s.raw_bias_sigma)) or RAW_BIAS_SIGMA
    tau = tuple(float(v) for v in s.raw_bias_tau_s) or RAW_BIAS_TAU_S
    return SmootherSettings(
        solver=s.solver,
        lag_s=s.lag_s,
        keyframe_hz=s.keyframe_hz if s.keyframe_hz > 0 else cfg.node2.frequency,
        robust=s.robust,
        robust_k=s.robust_k,
        accel_psd=tuple(float(v) for v in s.accel_psd),
        raw_bias_sigma=sigma,
        raw_bias_tau_s=tau,
        max_iterations=s.max_iterations,
        covariance_rate_hz=cfg.record.covariance_rate_hz,
    )


def keyframe_stamps(t0_ns: int, t1_ns: int, rate_hz: float) -> np.ndarray:
    """Keyframes every 1/rate_hz from t0_ns up to t1_ns (the last one at t1_ns when the grid falls short)."""
    step = round(1e9 / rate_hz)
    t = np.arange(int(t0_ns), int(t1_ns) + 1, step, dtype=np.int64)
    return t if t[-1] == t1_ns else np.append(t, np.int64(t1_ns))


def smoother_problem(
    cfg: FuseConfig,
    settings: SmootherSettings,
    noisy_world: Trajectory,
    perceived: Trajectory | None,
    start_t_ns: int,
    p_wl: np.ndarray,
    q_wl: np.ndarray,
) -> Problem:
    """The factor graph's inputs of one fuse run (see the module docstring)."""
    s = cfg.smoother
    meas = [PoseMeasurements.from_trajectory("raw", noisy_world, cfg.node2.pose0_config[:6], biased=True)]
    if perceived is not None and len(perceived):
        meas.append(PoseMeasurements.from_trajectory("perception", perceived, cfg.node2.pose1_config[:6]))
    last = max(int(m.t_ns[-1]) for m in meas if len(m))
    t_k = keyframe_stamps(start_t_ns, max(last, start_t_ns + 1), settings.keyframe_hz)
    mean = np.zeros(STATE_DIM)
    mean[0:3] = p_wl
    mean[3:6] = geo.rpy_from_quat(q_wl)
    sig = np.zeros(STATE_DIM)
    sig[POSE] = [s.start_sigma_m] * 3 + [np.radians(s.start_sigma_deg)] * 3
    sig[RATE] = RATE_PRIOR_SIGMA
    sig[BIAS] = settings.raw_bias_sigma
    sig = np.maximum(sig, 1e-6)
    return Problem(t_k, tuple(meas), mean, np.diag(sig**2))


def run_smoother(
    cfg: FuseConfig,
    noisy_world: Trajectory,
    perceived: Trajectory | None,
    start_t_ns: int,
    p_wl: np.ndarray,
    q_wl: np.ndarray,
) -> SmootherRun:
    """Smooth node 2's measurements (batch or fixed-lag, as configured); the stream is /follower/smoother."""
    import time

    t0 = time.perf_counter()
    settings = settings_of(cfg)
    sol = smooth(smoother_problem(cfg, settings, noisy_world, perceived, start_t_ns, p_wl, q_wl), settings)
    traj = sol.trajectory(frame=WORLD_FRAME, child_frame=BODY_FRAME)
    return SmootherRun(traj, sol, time.perf_counter() - t0)


def smoother_run_metrics(run: SmootherRun) -> dict[str, float]:
    """How the solve went, under the names metric_names.SMOOTHER_RUN_NAMES declares (their order; the last one,
    the node 2 / smoother ratio, is the run's to add once both are evaluated)."""
    sol = run.solution
    values = (
        float(sol.converged),
        float(sol.iterations),
        float(sol.initial_error),
        float(sol.final_error),
        float(sol.num_factors),
        float(sol.num_measurements),
        float(run.wall_s),
    )
    return dict(zip(SMOOTHER_RUN_NAMES[: len(values)], values, strict=True))
