"""Which box is the smart vehicle: gate by Mahalanobis distance around the V2V prediction and the track,
refuse ambiguous cases, and track across revolutions so short occlusions are bridged.

Per revolution: the V2V prediction of the smart vehicle's relative pose (the follower's estimate and the
smart vehicle's broadcast, see v2v and se2.relative), and, while the track is alive (last association
within max_coast_s), the track's constant-velocity prediction. A box is a candidate when its body origin
lies inside every available gate: d^2 = e^T (P + R)^-1 e <= gate_d2 over (x, y), P the prediction's and R
the box's covariance, and its heading within yaw_gate_deg of the prediction's. One candidate: associated,
the track updated. None: a miss (the track coasts). Two or more: ambiguous, refused (counted, the track coasts).

Acquisition (no live track) with a loose V2V gate (the follower's own estimate may be metres off): the
prediction's error is common to all boxes and drifts slowly, so the lead vehicle's offset from the
prediction (its bias) stays put from revolution to revolution while a parked car's moves with the
follower's own motion. Every box in the V2V gate starts or extends a hypothesis whose bias must stay
within the gate of its last and of its first value (drift allowed: bias_drift_mps per second); the
track starts only when exactly one hypothesis has lasted confirm_revolutions and, when the smart
vehicle's broadcast position is given, the smart vehicle has moved at least min_lead_motion_m plus the
allowed drift (bias_drift_mps over the hypothesis's age) since the hypothesis began: a parked car's offset
from the prediction changes by the lead's own motion, so only then would a parked car's hypothesis have
broken. Standing still (both vehicles waiting next to parked cars), nothing is confirmed, even when the
lead's own box drops out for a revolution and leaves a parked car's hypothesis the only one: refused, never
guessed. Except where the hypothesis's box was the only box in the V2V gate at every one of its revolutions:
a gate that holds one box and nothing else is no ambiguity, moving or not (with the follower's own
localization at ~0.3 m the gate is about a metre across, and no parked car can stand where the lead is)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.detect.boxfit import Boxes

ASSOCIATED, NO_CANDIDATE, AMBIGUOUS, NO_PREDICTION, ACQUIRING = 0, 1, 2, 3, 4
STATUS_NAMES = ("associated", "no candidate", "ambiguous", "no prediction", "acquiring")


@dataclass(frozen=True)
class AssociateParams:
    """The gate and the track."""

    gate_d2: float = 13.82  # chi-square(2) 99.9 % quantile
    max_coast_s: float = 1.0  # the track predicts this long past its last association
    rel_speed_sigma_mps: float = 1.0  # the track's relative-velocity uncertainty growth
    rel_yaw_rate_sigma_rps: float = 0.1
    velocity_smoothing: float = 0.5  # weight of the newest finite-difference velocity
    confirm_revolutions: int = 4  # an acquisition hypothesis lasts this many revolutions before the track starts
    bias_drift_mps: float = 0.3  # how fast the V2V prediction's error may drift (the follower estimate's error)
    acquire_jitter_m: float = 0.0  # how far a hypothesis's bias may jump between revolutions (estimate jitter)
    min_lead_motion_m: float = 1.0  # the smart vehicle moves this far (plus the drift) before a hypothesis counts
    # a box heading farther than this from the prediction's is no candidate: the V2V heading is good to a degree,
    # while a box fitted to a merged cluster (the lead and a passing car) or turned by 90 deg is degrees off with a
    # small covariance, and through the lever arm of the range it would move the perceived pose by metres
    yaw_gate_deg: float = 6.0


@dataclass(frozen=True)
class Association:
    """One revolution's outcome."""

    status: int  # ASSOCIATED, NO_CANDIDATE, AMBIGUOUS, NO_PREDICTION or ACQUIRING (hypotheses not confirmed yet)
    index: int  # the box associated, -1 otherwise
    n_candidates: int
    d2: np.ndarray  # (K,) squared Mahalanobis distance of each box to the decisive prediction


@dataclass
class _Hypothesis:
    """A box seen at a steady offset from the V2V prediction, revolution after revolution."""

    first_bias: np.ndarray
    first_cov: np.ndarray
    first_t_ns: int
    bias: np.ndarray
    cov: np.ndarray
    t_ns: int
    count: int = 1
    first_smart_xy: np.ndarray | None = None  # the smart vehicle's broadcast position when it began
    exclusive: bool = True  # the only box in the V2V gate at every revolution so far


def _d2(e: np.ndarray, s: np.ndarray) -> float:
    return float(e @ np.linalg.solve(s, e))


def gate_d2(boxes: Boxes, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances (K,) of the boxes' body origins (x, y) to a predicted pose `mean` (3,)."""
    e = boxes.origin[:, :2] - mean[:2]
    s = boxes.cov[:, :2, :2] + cov[:2, :2]
    return np.einsum("ki,kij,kj->k", e, np.linalg.inv(s), e)


class Tracker:
    """The smart vehicle's relative pose across revolutions (stateful; one per follower and smart vehicle pair)."""

    def __init__(self, params: AssociateParams) -> None:
        self.params = params
        self.t_ns: int | None = None
        self.mean = np.zeros(3)
        self.cov = np.zeros((3, 3))
        self.vel = np.zeros(3)
        self.has_vel = False
        self.v2v_at_update: np.ndarray | None = None  # the V2V prediction at the last association
        self.hypotheses: list[_Hypothesis] = []

    def predict(
        self, t_ns: int, v2v: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The track's relative pose and covariance at `t_ns`, or None when it is dead (or never began). With the
        V2V prediction `v2v` now and at the last association, the track moves as the V2V prediction moved (its
        error is a slow bias: the relative motion is the follower's and the smart vehicle's own, well known);
        else at the finite-difference velocity of its associations (which a poor box or two can throw off)."""
        if self.t_ns is None:
            return None
        dt = (t_ns - self.t_ns) * 1e-9
        if dt > self.params.max_coast_s or dt < 0:
            return None
        if v2v is not None and self.v2v_at_update is not None:
            step = v2v[0] - self.v2v_at_update
            step[2] = (step[2] + np.pi) % (2 * np.pi) - np.pi
            mean = self.mean + step
        else:
            mean = self.mean + (self.vel * dt if self.has_vel else 0.0)
        cov = self.cov.copy()
        cov[[0, 1], [0, 1]] += (self.params.rel_speed_sigma_mps * dt) ** 2
        cov[2, 2] += (self.params.rel_yaw_rate_sigma_rps * dt) ** 2
        return mean, cov

    def yaw_prior(self, t_ns: int, v2v: tuple[np.ndarray, np.ndarray] | None) -> float | None:
        """The heading to resolve the boxes' 180 deg ambiguity: the V2V prediction's, else the track's."""
        if v2v is not None:
            return float(v2v[0][2])
        track = self.predict(t_ns)
        return None if track is None else float(track[0][2])

    def step(
        self,
        t_ns: int,
        boxes: Boxes,
        v2v: tuple[np.ndarray, np.ndarray] | None,
        smart_xy: np.ndarray | None = None,
    ) -> Association:
        """Associate one revolution's boxes with the V2V prediction `v2v` (mean (3,), cov (3, 3)) or None;
        `smart_xy`: the smart vehicle's world position by its broadcast (acquisition waits for its motion)."""
        track = self.predict(t_ns, v2v)
        gates = [g for g in (v2v, track) if g is not None]
        if not gates:
            return Association(NO_PREDICTION, -1, 0, np.zeros(len(boxes)))
        inside = np.ones(len(boxes), dtype=bool)
        d2 = np.zeros(len(boxes))
        yaw_gate = np.radians(self.params.yaw_gate_deg)
        for mean, cov in gates:
            d2 = gate_d2(boxes, mean, cov)  # the last gate (the track's when alive: the tighter) is reported
            inside &= d2 <= self.params.gate_d2
            inside &= np.abs(np.angle(np.exp(1j * (boxes.yaw_rad - mean[2])))) <= yaw_gate
        n = int(inside.sum())
        if track is None:
            return self._acquire(t_ns, boxes, v2v, inside, d2, smart_xy)
        if n == 0:
            return Association(NO_CANDIDATE, -1, 0, d2)
        if n > 1:
            return Association(AMBIGUOUS, -1, n, d2)
        return self._associate(t_ns, boxes, int(np.flatnonzero(inside)[0]), v2v, d2)

    def _acquire(
        self, t_ns: int, boxes: Boxes, v2v, inside: np.ndarray, d2: np.ndarray, smart_xy: np.ndarray | None = None
    ) -> Association:
        """No live track: extend or start a hypothesis per box in the V2V gate; start the track when exactly
        one hypothesis is confirmed."""
        mean = v2v[0]
        old = self.hypotheses
        used = np.zeros(len(old), dtype=bool)
        new: list[_Hypothesis] = []
        confirmed: list[tuple[int, _Hypothesis]] = []
        drift = self.params.bias_drift_mps
        alone = int(inside.sum()) == 1
        for k in np.flatnonzero(inside):
            bias = boxes.origin[k, :2] - mean[:2]
            cov = boxes.cov[k, :2, :2]
            best, best_d2 = -1, np.inf
            for j, h in enumerate(old):
                if used[j]:
                    continue
                jitter = self.params.acquire_jitter_m**2
                q_last = np.eye(2) * ((drift * (t_ns - h.t_ns) * 1e-9) ** 2 + jitter)
                q_first = np.eye(2) * ((drift * (t_ns - h.first_t_ns) * 1e-9) ** 2 + jitter)
                d_last = _d2(bias - h.bias, cov + h.cov + q_last)
                d_first = _d2(bias - h.first_bias, cov + h.first_cov + q_first)
                if d_last <= self.params.gate_d2 and d_first <= self.params.gate_d2 and d_last < best_d2:
                    best, best_d2 = j, d_last
            if best >= 0:
                used[best] = True
                h = old[best]
                h.bias, h.cov, h.t_ns, h.count = bias, cov, t_ns, h.count + 1
                h.exclusive = h.exclusive and alone
            else:
                first_xy = None if smart_xy is None else np.asarray(smart_xy, dtype=np.float64)[:2].copy()
                h = _Hypothesis(bias, cov, t_ns, bias, cov, t_ns, first_smart_xy=first_xy, exclusive=alone)
            new.append(h)
            if h.count >= self.params.confirm_revolutions and (h.exclusive or self._lead_moved(h, t_ns, smart_xy)):
                confirmed.append((int(k), h))
        self.hypotheses = new
        n = int(inside.sum())
        if n == 0:
            return Association(NO_CANDIDATE, -1, 0, d2)
        if len(confirmed) > 1:
            return Association(AMBIGUOUS, -1, len(confirmed), d2)
        if not confirmed:
            return Association(ACQUIRING, -1, n, d2)
        self.hypotheses = []
        return self._associate(t_ns, boxes, confirmed[0][0], v2v, d2)

    def _lead_moved(self, h: _Hypothesis, t_ns: int, smart_xy: np.ndarray | None) -> bool:
        """Whether the smart vehicle moved far enough during the hypothesis for a parked car's to have broken
        (always true without broadcast positions)."""
        if smart_xy is None or h.first_smart_xy is None:
            return True
        moved = float(np.hypot(*(np.asarray(smart_xy, dtype=np.float64)[:2] - h.first_smart_xy)))
        return moved >= self.params.min_lead_motion_m + self.params.bias_drift_mps * (t_ns - h.first_t_ns) * 1e-9

    def _associate(self, t_ns: int, boxes: Boxes, k: int, v2v, d2: np.ndarray) -> Association:
        """Box k associated: the track updated to its pose (and velocity), the V2V prediction at it kept."""
        mean, cov = np.array([*boxes.origin[k, :2], boxes.yaw_rad[k]]), boxes.cov[k]
        self.v2v_at_update = None if v2v is None else np.array(v2v[0], dtype=np.float64)
        if self.t_ns is not None and 0 < (t_ns - self.t_ns) * 1e-9 <= self.params.max_coast_s:
            dt = (t_ns - self.t_ns) * 1e-9
            d = mean - self.mean
            d[2] = (d[2] + np.pi) % (2 * np.pi) - np.pi
            v = d / dt
            a = self.params.velocity_smoothing
            self.vel = a * v + (1 - a) * self.vel if self.has_vel else v
            self.has_vel = True
        else:
            self.has_vel = False
            self.vel = np.zeros(3)
        self.t_ns, self.mean, self.cov = t_ns, mean, cov
        return Association(ASSOCIATED, k, 1, d2)
