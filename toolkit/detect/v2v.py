"""The V2V link: the smart vehicle's broadcast poses as the follower receives them (latency, loss), and the
smart vehicle's pose predicted at a revolution's stamp from the last message received by then."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.detect.se2 import pose2_of, xy_yaw_block
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class V2VParams:
    """Latency and loss of the link, and how far a message may be extrapolated."""

    latency_s: float = 0.05
    loss_fraction: float = 0.0
    max_age_s: float = 1.0  # no prediction from a message older than this
    # what the constant-velocity extrapolation misses: the lead's acceleration (braking, and v^2 / R in a curve:
    # 1.7 m/s^2 at 13 m/s on a 100 m radius) and yaw acceleration (entering and leaving curves)
    accel_sigma_mps2: float = 1.5
    yaw_accel_sigma_rps2: float = 0.2
    speed_prior_sigma_mps: float = 20.0  # with one message received, no velocity: the pose held, this uncertain
    # the extrapolation's velocity is taken over at least this much of the link's history: between consecutive
    # 200 Hz messages (5 ms) a centimetre of pose noise (a raw pose) is metres per second of velocity
    velocity_baseline_s: float = 0.2


@dataclass(frozen=True)
class V2VStream:
    """The messages received: the smart pose (x, y, yaw) as sent, its covariance, sent and arrival stamps."""

    sent_ns: np.ndarray
    arrival_ns: np.ndarray
    pose: np.ndarray  # (M, 3)
    cov: np.ndarray  # (M, 3, 3)
    z_m: np.ndarray | None = None  # (M,) the smart vehicle's height as sent (the perceived pose's z comes from it)


def receive(smart: Trajectory, params: V2VParams, rng: np.random.Generator) -> V2VStream:
    """The smart vehicle's poses `smart` (ground truth or its raw pose, with or without covariance) as they
    arrive: a seeded fraction lost, the rest latency_s late."""
    kept = rng.random(len(smart)) >= params.loss_fraction
    cov = xy_yaw_block(smart.cov[kept]) if smart.cov is not None else np.zeros((int(kept.sum()), 3, 3))
    sent = smart.t_ns[kept]
    return V2VStream(
        sent, sent + round(params.latency_s * 1e9), pose2_of(smart.p[kept], smart.q[kept]), cov, smart.p[kept, 2].copy()
    )


def last_height(stream: V2VStream, t_ns: np.ndarray) -> np.ndarray:
    """(N,) the smart vehicle's height in the last message arrived by each stamp (0 without heights or message)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if stream.z_m is None or len(stream.z_m) == 0:
        return np.zeros(len(t_ns))
    i = np.searchsorted(stream.arrival_ns, t_ns, side="right") - 1
    return np.where(i >= 0, stream.z_m[np.clip(i, 0, None)], 0.0)


def predict(stream: V2VStream, t_ns: np.ndarray, params: V2VParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ok (N,), pose (N, 3), cov (N, 3, 3)) of the smart vehicle at stamps `t_ns` from the last message
    arrived by then, extrapolated at the velocity between it and the last message sent at least
    velocity_baseline_s before it (the one before it when there is none that old; vectorized)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    i = np.searchsorted(stream.arrival_ns, t_ns, side="right") - 1
    n = len(t_ns)
    pose = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    ic = np.clip(i, 0, None)
    dt = (t_ns - stream.sent_ns[ic]) * 1e-9 if len(stream.sent_ns) else np.full(n, np.inf)
    ok = (i >= 0) & (dt <= params.max_age_s)
    if not ok.any():
        return ok, pose, cov
    ii = i[ok]
    older = np.searchsorted(stream.sent_ns, stream.sent_ns[ii] - round(params.velocity_baseline_s * 1e9), "right") - 1
    prev = np.where(older >= 0, older, np.clip(ii - 1, 0, None))
    span = (stream.sent_ns[ii] - stream.sent_ns[prev]) * 1e-9
    has = (ii > 0) & (span > 0)
    safe = np.where(has, span, 1.0)
    vel = np.where(has[:, None], (stream.pose[ii] - stream.pose[prev]) / safe[:, None], 0.0)
    dyaw = np.mod(stream.pose[ii, 2] - stream.pose[prev, 2] + np.pi, 2 * np.pi) - np.pi
    vel[:, 2] = np.where(has, dyaw / safe, 0.0)
    d = dt[ok]
    pose[ok] = stream.pose[ii] + vel * d[:, None]
    # the secant velocity holds at the middle of its span: extrapolated d past its end under an acceleration a,
    # the pose is a d (span + d) / 2 off; the two messages' own errors enter as p_i (1 + d/span) - p_prev d/span
    # (independent: the larger, safe side for slowly varying errors)
    lever = np.where(has, d / safe, 0.0)
    drift = d * (np.where(has, span, 0.0) + d) / 2.0
    grow = np.zeros((len(ii), 3, 3))
    grow[:, 0, 0] = grow[:, 1, 1] = (params.accel_sigma_mps2 * drift) ** 2
    grow[:, 2, 2] = (params.yaw_accel_sigma_rps2 * drift) ** 2
    grow[~has, 0, 0] = grow[~has, 1, 1] = (params.speed_prior_sigma_mps * d[~has]) ** 2
    w_i, w_prev = (1.0 + lever) ** 2, lever**2
    cov[ok] = w_i[:, None, None] * stream.cov[ii] + w_prev[:, None, None] * stream.cov[prev] + grow
    return ok, pose, cov
