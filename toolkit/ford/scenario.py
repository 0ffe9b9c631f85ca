"""A realistic two-vehicle urban drive: the ground truth behind `toolkit synth`.

The route is a chain of path pieces with linearly varying curvature (straights, clothoid
transitions, arcs: gentle bends on the roads and ~90 degree turns at intersections) over a
rolling terrain with a slight road bank. The smart (lead) vehicle follows a jerk-limited speed
plan in time: smooth quintic ramps (continuous acceleration and jerk) between cruise speeds of
8.5-14.5 m/s, slowing to 5-6.5 m/s through turns and stopping at some intersections, within
comfortable acceleration, jerk and lateral acceleration limits. The follower drives the same road
with a time headway plus a standstill gap (10-40 m behind) and a small lateral lane-keeping wander.

Each vehicle is a smooth path G(s) (quintic splines of NED position and road bank over its
horizontal arc length s; heading and pitch are the tangent's, exactly), a time law s(t) with
analytic derivatives, and a suspension: body roll and pitch relative to the road that follow the
lateral and longitudinal accelerations with a lag (rolling outward in turns, pitching under braking
and acceleration) plus a little road roughness, as quintic splines of time. Position, orientation,
body velocity, body rate, body acceleration and angular acceleration all follow analytically
(chain rule, spline derivatives) and are mutually consistent. World frame NED, body frame FRD
(x forward; no side slip, so the velocity leaves body x only by the suspension pitch),
orientation R = R_road R_susp, R_road = Rz(yaw) Ry(pitch) Rx(bank), R_susp = Ry(pitch_s) Rx(roll_s).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from toolkit.errors import ConfigError
from toolkit.geometry import quat_conjugate, quat_from_rpy, quat_multiply, quat_rotate, rpy_from_quat

# Comfort limits the plan respects (and the tests check).
MAX_ACCEL_MPS2 = 1.6
MAX_DECEL_MPS2 = 2.0
MAX_JERK_MPS3 = 1.5
MAX_LAT_ACCEL_MPS2 = 2.3
MAX_LAT_JERK_MPS3 = 1.5
CRUISE_SPEED_MPS = (8.5, 14.5)
TURN_SPEED_MPS = (5.2, 6.5)

# Suspension: body roll and pitch relative to the road follow the accelerations (a mid-size sedan).
ROLL_GRADIENT_RAD_PER_MPS2 = np.radians(0.45)  # ~4.4 deg/g, outward in turns
PITCH_GRADIENT_RAD_PER_MPS2 = np.radians(0.25)  # nose dips under braking, squats under acceleration
SUSPENSION_LAG_S = 0.12  # two first-order lags
ROUGHNESS_RAD = np.radians(0.02)  # road-induced attitude jitter at ~10 m/s, none at rest
ROUGHNESS_LAG_S = 0.15  # its bandwidth, ~1 Hz (body modes): three first-order lags, smooth to the 2nd derivative
SUSPENSION_STEP_S = 0.01

PATH_STEP_M = 0.2  # s-grid of the path splines
LEAD_IN_M = 30.0  # straight road behind the smart vehicle's start, where the follower starts
MIN_DURATION_S = 1.0  # so that every topic, down to the 20 Hz one, has messages
MAX_DURATION_S = 3600.0


# --------------------------------------------------------------------------- signals


def ar1_filter(u: np.ndarray, phi: float) -> np.ndarray:
    """x[k] = phi x[k-1] + u[k], x[0] = u[0], vectorized in blocks (scipy.signal.lfilter's result).

    Within a block of length B, x = phi^i (carry * phi + cumsum(u_j phi^-j)); B keeps phi^-B moderate.
    """
    u = np.asarray(u, dtype=np.float64)
    n = len(u)
    if n == 0 or phi == 0.0:
        return u.copy()
    block = int(max(1, min(n, 4096, np.floor(20.0 / -np.log(phi)))))
    nb = -(-n // block)
    padded = np.zeros(nb * block)
    padded[:n] = u
    ub = padded.reshape(nb, block)
    pw = phi ** np.arange(block)
    local = pw * np.cumsum(ub / pw, axis=1)  # each block's response from a zero initial state
    carry = np.empty(nb)
    c = 0.0
    phi_b = phi**block
    for b in range(nb):  # one step per block (a few hundred at most)
        carry[b] = c
        c = c * phi_b + local[b, -1]
    x = local + carry[:, None] * (pw * phi)[None, :]
    return x.ravel()[:n]


def _lag(x: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """First-order low-pass (unit DC gain) of a signal that starts at rest."""
    phi = np.exp(-dt_s / tau_s)
    return ar1_filter((1.0 - phi) * x, phi)


# --------------------------------------------------------------------------- time law s(t)


@dataclass(frozen=True)
class SpeedPlan:
    """Piecewise speed law: segment k ramps speed v_a -> v_b over dur (a quintic smoothstep).

    Before the first segment the vehicle rests at s_start[0]; after the last it keeps v_b.
    """

    t_start: np.ndarray
    dur: np.ndarray
    v_a: np.ndarray
    v_b: np.ndarray
    s_start: np.ndarray

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ds/dt, d2s/dt2) at times t (s)."""
        t = np.asarray(t, dtype=np.float64)
        k = np.clip(np.searchsorted(self.t_start, t, side="right") - 1, 0, len(self.t_start) - 1)
        T = self.dur[k]
        u_raw = (t - self.t_start[k]) / T
        u = np.clip(u_raw, 0.0, 1.0)
        va, dv = self.v_a[k], self.v_b[k] - self.v_a[k]
        u2, u3 = u * u, u * u * u
        h = u3 * (10.0 - 15.0 * u + 6.0 * u2)
        hint = u2 * u2 * (2.5 - 3.0 * u + u2)
        h1 = 30.0 * u2 * (1.0 - u) ** 2
        s = self.s_start[k] + va * T * u + dv * T * hint
        v = va + dv * h
        a = dv * h1 / T
        before = t < self.t_start[0]
        after = u_raw > 1.0
        # Beyond the plan: constant final speed; before it: at rest.
        s = np.where(after, s + self.v_b[k] * (u_raw - 1.0) * T, s)
        s = np.where(before, self.s_start[0], s)
        v = np.where(before, self.v_a[0] * 0.0, v)
        a = np.where(before | after, 0.0, a)
        return s, v, a


def _ramp_duration(va: float, vb: float, accel: float, decel: float) -> float:
    """Shortest quintic-ramp duration within the acceleration and jerk limits."""
    dv = abs(vb - va)
    if dv == 0.0:
        return 0.0
    lim = accel if vb > va else decel
    return max(1.875 * dv / lim, np.sqrt(5.7735 * dv / MAX_JERK_MPS3), 1.0)


# --------------------------------------------------------------------------- route plan


@dataclass
class _Plan:
    rng: np.random.Generator
    speed: list[tuple[float, float, float]] = field(default_factory=list)  # (dur, v_a, v_b)
    path: list[tuple[float, float, float]] = field(default_factory=list)  # (length, kappa_a, kappa_b)
    t: float = 0.0
    v: float = 0.0

    def hold(self, dur: float, v: float) -> float:
        self.speed.append((dur, v, v))
        self.t += dur
        return v * dur

    def ramp(self, vb: float, accel: float, decel: float) -> float:
        dur = _ramp_duration(self.v, vb, accel, decel)
        if dur == 0.0:
            return 0.0
        self.speed.append((dur, self.v, vb))
        self.t += dur
        d = 0.5 * (self.v + vb) * dur
        self.v = vb
        return d

    def straight(self, length: float) -> None:
        if length > 0:
            self.path.append((length, 0.0, 0.0))

    def curve(self, angle_rad: float, radius_m: float, clothoid_m: float) -> float:
        """Clothoid in, arc, clothoid out turning by angle (signed, + = right in NED/FRD); its length."""
        k = np.sign(angle_rad) / radius_m
        clothoid_m = min(clothoid_m, 0.9 * abs(angle_rad) * radius_m)
        arc = abs(angle_rad) * radius_m - clothoid_m  # two clothoids turn by clothoid_m / radius
        self.path.append((clothoid_m, 0.0, k))
        self.path.append((arc, k, k))
        self.path.append((clothoid_m, k, 0.0))
        return 2 * clothoid_m + arc

    def road(self, v_end: float, accel: float, decel: float) -> None:
        """Accelerate to a cruise speed, cruise (with an optional gentle bend), slow to v_end."""
        rng = self.rng
        v_c = rng.uniform(*CRUISE_SPEED_MPS)
        d1 = self.ramp(v_c, accel, decel)
        cruise = rng.uniform(60.0, 260.0)
        self.hold(cruise / v_c, v_c)
        d3 = self.ramp(v_end, accel, decel)
        self.straight(d1)
        if cruise > 120.0 and rng.random() < 0.6:
            radius = rng.uniform(max(160.0, v_c**2 / 1.2), 450.0)
            angle = rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(8.0, 30.0))
            clothoid = min(max(v_c**3 / (MAX_LAT_JERK_MPS3 * radius), 25.0), 0.9 * abs(angle) * radius)
            bend_len = abs(angle) * radius + clothoid
            if bend_len < cruise - 20.0:
                before = rng.uniform(10.0, cruise - bend_len - 10.0)
                self.straight(before)
                used = self.curve(angle, radius, clothoid)
                self.straight(cruise - before - used)
            else:
                self.straight(cruise)
        else:
            self.straight(cruise)
        self.straight(d3)

    def turn(self) -> None:
        """An intersection turn of about 90 degrees at constant turn speed."""
        rng = self.rng
        radius = max(rng.uniform(14.0, 25.0), self.v**2 / MAX_LAT_ACCEL_MPS2)
        angle = rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(80.0, 100.0))
        clothoid = max(self.v**3 / (MAX_LAT_JERK_MPS3 * radius), 6.0)
        margin = 4.0
        self.straight(margin)
        length = self.curve(angle, radius, clothoid)
        self.straight(margin)
        self.hold((length + 2 * margin) / self.v, self.v)


def _plan_route(rng: np.random.Generator, horizon_s: float) -> _Plan:
    plan = _Plan(rng)
    plan.straight(LEAD_IN_M)
    plan.hold(rng.uniform(4.0, 6.0), 0.0)  # both vehicles wait at the start
    accel = rng.uniform(1.1, MAX_ACCEL_MPS2 - 0.1)  # this driver's comfortable limits
    decel = rng.uniform(1.3, MAX_DECEL_MPS2 - 0.1)
    since_turn = 0
    while plan.t < horizon_s:
        event = rng.choice(["turn", "stop", "none"], p=[0.5, 0.3, 0.2])
        if since_turn >= 2 and event == "none":
            event = "turn"  # an urban route turns every few blocks
        since_turn += 1
        if event == "turn":
            plan.road(rng.uniform(*TURN_SPEED_MPS), accel, decel)
            plan.turn()
            since_turn = 0
        elif event == "stop":
            plan.road(0.0, accel, decel)
            plan.hold(rng.uniform(3.0, 12.0), 0.0)
            if rng.random() < 0.5 or since_turn >= 2:  # turn after the stop line
                d = plan.ramp(rng.uniform(*TURN_SPEED_MPS), accel, decel)
                plan.straight(d)
                plan.turn()
                since_turn = 0
        else:
            plan.road(rng.uniform(*CRUISE_SPEED_MPS), accel, decel)
    # Run-out: keep the last speed (continuous) long enough to cover anything sampled past the horizon.
    plan.hold(30.0, plan.v)
    plan.straight(30.0 * plan.v + 200.0)
    return plan


# --------------------------------------------------------------------------- smooth paths G(s)


@dataclass(frozen=True)
class VehiclePath:
    """Quintic splines over the road arc length s: NED position and roll (road bank).

    Yaw and pitch are those of the path tangent, computed exactly from the position spline's
    derivatives, so the body x axis is exactly along the velocity.
    """

    pos: BSpline  # (3,) values
    roll: BSpline

    def angles(
        self, s: np.ndarray, d1: np.ndarray | None = None, d2: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(roll, pitch, yaw) and their first and second derivatives with respect to s, each (N, 3).

        d1, d2: the position's first two derivatives at s, if already evaluated.
        """
        d1 = self.pos(s, 1) if d1 is None else d1
        d2 = self.pos(s, 2) if d2 is None else d2
        d3 = self.pos(s, 3)
        yaw = _atan2_derivatives(d1[:, 1], d2[:, 1], d3[:, 1], d1[:, 0], d2[:, 0], d3[:, 0])
        h = np.hypot(d1[:, 0], d1[:, 1])
        h1 = (d1[:, 0] * d2[:, 0] + d1[:, 1] * d2[:, 1]) / h
        h2 = (d2[:, 0] ** 2 + d1[:, 0] * d3[:, 0] + d2[:, 1] ** 2 + d1[:, 1] * d3[:, 1] - h1 * h1) / h
        pitch = _atan2_derivatives(-d1[:, 2], -d2[:, 2], -d3[:, 2], h, h1, h2)
        roll = (self.roll(s), self.roll(s, 1), self.roll(s, 2))
        return tuple(np.stack([roll[k], pitch[k], yaw[k]], axis=1) for k in range(3))


def _atan2_derivatives(a, a1, a2, b, b1, b2):
    """atan2(a, b) and its first two derivatives, given those of a and b."""
    r2 = a * a + b * b
    num = b * a1 - a * b1
    f1 = num / r2
    f2 = ((b * a2 - a * b2) * r2 - num * 2.0 * (a * a1 + b * b1)) / (r2 * r2)
    return np.arctan2(a, b), f1, f2


def _heading_integral(
    s: np.ndarray, pieces: list[tuple[float, float, float]], yaw0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Heading (rad) and planar position at arc lengths s for piecewise-linear curvature pieces."""
    lengths = np.array([p[0] for p in pieces])
    ka = np.array([p[1] for p in pieces])
    kb = np.array([p[2] for p in pieces])
    s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    dk = (kb - ka) / lengths
    yaw_start = yaw0 + np.concatenate([[0.0], np.cumsum(ka * lengths + 0.5 * dk * lengths**2)[:-1]])

    def heading(x: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(s0, x, side="right") - 1, 0, len(s0) - 1)
        d = x - s0[k]
        return yaw_start[k] + ka[k] * d + 0.5 * dk[k] * d * d

    # Position: 3-point Gauss-Legendre per grid interval on the exact heading, then cumulative sums.
    pts, gl_w, half = _gauss_legendre(s)
    hd = heading(pts)
    dn = np.sum(gl_w * np.cos(hd), axis=1) * half
    de = np.sum(gl_w * np.sin(hd), axis=1) * half
    north = np.concatenate([[0.0], np.cumsum(dn)])
    east = np.concatenate([[0.0], np.cumsum(de)])
    return heading(s), np.stack([north, east], axis=1)


def _gauss_legendre(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3-point Gauss-Legendre nodes in each interval of the grid s, (n - 1, 3); the weights; the half widths."""
    half = 0.5 * np.diff(s)
    gl_x = np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
    return 0.5 * (s[1:] + s[:-1])[:, None] + half[:, None] * gl_x[None, :], np.array([5.0, 8.0, 5.0]) / 9.0, half


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, n: int, amp: tuple[float, float], wl: tuple[float, float]):
    """A sum of n sinusoids of s with random amplitudes, wavelengths (m) and phases."""
    a = rng.uniform(*amp, size=n)
    lam = rng.uniform(*wl, size=n)
    ph = rng.uniform(0, 2 * np.pi, size=n)
    return np.sum(a[:, None] * np.sin(2 * np.pi * s[None, :] / lam[:, None] + ph[:, None]), axis=0)


def _horizontal_arc_length(s: np.ndarray, pos: BSpline) -> np.ndarray:
    """Arc length of the horizontal projection of pos(s) at the grid s (3-point Gauss-Legendre per interval)."""
    pts, gl_w, half = _gauss_legendre(s)
    d1 = pos(pts.ravel(), 1)
    speed = np.hypot(d1[:, 0], d1[:, 1]).reshape(-1, 3)
    return s[0] + np.concatenate([[0.0], np.cumsum(np.sum(gl_w * speed, axis=1) * half)])


def _fit_path(s: np.ndarray, ned: np.ndarray, roll: np.ndarray, reparametrize: bool = False) -> VehiclePath:
    """Quintic splines through the grid; with `reparametrize`, over the path's own horizontal arc length.

    The follower's offset path is re-parametrized so its speed is exactly its time law's rate: the
    road's curvature kinks then do not leak into its longitudinal acceleration.
    """
    pos = make_interp_spline(s, ned, k=5)
    if reparametrize:
        s = _horizontal_arc_length(s, pos)
        pos = make_interp_spline(s, ned, k=5)
    return VehiclePath(pos, make_interp_spline(s, roll, k=5))


# --------------------------------------------------------------------------- kinematics


@dataclass(frozen=True)
class VehicleTruth:
    """Ground-truth kinematics on the GPS timeline (int64 ns), NED world / FRD body.

    q_ned: orientation of the FRD body in NED (x, y, z, w). v_body, w_body, a_body: FRD body
    velocity (m/s), angular rate (rad/s) and acceleration R^T d2p/dt2 (m/s^2, gravity excluded).
    dw_body: angular acceleration (rad/s^2); speed_mps; s_m the road arc length.
    """

    t_ns: np.ndarray
    p_ned: np.ndarray
    q_ned: np.ndarray
    v_body: np.ndarray
    w_body: np.ndarray
    a_body: np.ndarray
    dw_body: np.ndarray | None = None
    speed_mps: np.ndarray | None = None
    s_m: np.ndarray | None = None
    rpy: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class Suspension:
    """Body roll and pitch (rad) relative to the road, quintic splines of the vehicle's plan time."""

    roll: BSpline
    pitch: BSpline


@dataclass(frozen=True)
class VehicleMotion:
    """One vehicle: its smooth path, its time law s(t) = plan(t - delay) - gap, its suspension.

    Orientation R = R_road(s) R_susp(t): the road frame (tangent yaw and pitch, bank roll) times
    the body's roll and pitch on its suspension.
    """

    path: VehiclePath
    plan: SpeedPlan
    delay_s: float = 0.0
    gap_m: float = 0.0
    suspension: Suspension | None = None

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """(s, p, q, v_body, w_body, a_body, dw_body, speed, rpy) at plan-relative times t_s (s)."""
        t_s = np.asarray(t_s, np.float64)
        s, p, q, v_b, w, a_b, dw, speed, rpy = self._sample_road(t_s)
        if self.suspension is None:
            return s, p, q, v_b, w, a_b, dw, speed, rpy
        sp = self.suspension
        ph, ph1, ph2 = (sp.roll(t_s, k) for k in range(3))
        th, th1, th2 = (sp.pitch(t_s, k) for k in range(3))
        cf, sf = np.cos(ph), np.sin(ph)
        w_s = np.stack([ph1, th1 * cf, -th1 * sf], axis=1)  # body rate of R_susp = Ry(pitch) Rx(roll)
        dw_s = np.stack([ph2, th2 * cf - th1 * ph1 * sf, -th2 * sf - th1 * ph1 * cf], axis=1)
        q_s = quat_from_rpy(ph, th, np.zeros_like(ph))
        q_si = quat_conjugate(q_s)
        w_road = quat_rotate(q_si, w)
        w_body = w_road + w_s
        dw_body = quat_rotate(q_si, dw) - np.cross(w_s, w_road) + dw_s
        q_body = quat_multiply(q, q_s)
        return (
            s,
            p,
            q_body,
            quat_rotate(q_si, v_b),
            w_body,
            quat_rotate(q_si, a_b),
            dw_body,
            speed,
            rpy_from_quat(q_body),
        )

    def _sample_road(self, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """The same, for a body fixed to the road frame (no suspension)."""
        s, sd, sdd = self.plan.evaluate(t_s - self.delay_s)
        s = s - self.gap_m
        g1 = self.path.pos(s, 1)
        g2 = self.path.pos(s, 2)
        p = self.path.pos(s)
        v_w = g1 * sd[:, None]
        a_w = g2 * (sd * sd)[:, None] + g1 * sdd[:, None]
        e0, e1, e2 = self.path.angles(s, g1, g2)
        rate = e1 * sd[:, None]  # d(roll, pitch, yaw)/dt
        racc = e2 * (sd * sd)[:, None] + e1 * sdd[:, None]
        phi, th = e0[:, 0], e0[:, 1]
        cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
        dphi, dth, dpsi = rate.T
        ddphi, ddth, ddpsi = racc.T
        w = np.stack([dphi - dpsi * st, dth * cf + dpsi * sf * ct, -dth * sf + dpsi * cf * ct], axis=1)
        dw = np.stack(
            [
                ddphi - ddpsi * st - dpsi * dth * ct,
                ddth * cf - dth * dphi * sf + ddpsi * ct * sf - dpsi * dth * st * sf + dpsi * dphi * ct * cf,
                -ddth * sf - dth * dphi * cf + ddpsi * ct * cf - dpsi * dth * st * cf - dpsi * dphi * ct * sf,
            ],
            axis=1,
        )
        q = quat_from_rpy(e0[:, 0], e0[:, 1], e0[:, 2])
        qi = quat_conjugate(q)
        v_b = quat_rotate(qi, v_w)
        a_b = quat_rotate(qi, a_w)
        speed = np.linalg.norm(v_w, axis=1)
        return s, p, q, v_b, w, a_b, dw, speed, e0


@dataclass(frozen=True)
class Scenario:
    """The two vehicles' ground truth on the nominal 200 Hz grid, and their motions to sample anywhere.

    `t0_gps_ns` is the GPS (Unix, UTC) time of plan time 0; truth times are t0_gps_ns + k * 5 ms.
    """

    smart: VehicleTruth
    follower: VehicleTruth
    seed: int
    duration_s: float
    t0_gps_ns: int
    smart_motion: VehicleMotion
    follower_motion: VehicleMotion

    def motion(self, vehicle: int) -> VehicleMotion:
        """Vehicle 1 is the smart lead vehicle, 2 the follower."""
        return {1: self.smart_motion, 2: self.follower_motion}[vehicle]

    def truth(self, vehicle: int) -> VehicleTruth:
        return {1: self.smart, 2: self.follower}[vehicle]

    def sample(self, vehicle: int, t_ns: np.ndarray) -> VehicleTruth:
        """Ground truth of `vehicle` at arbitrary GPS times t_ns (int64 ns)."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        return _truth(self.motion(vehicle), t_ns, self.t0_gps_ns)


def _suspension(motion: VehicleMotion, rng: np.random.Generator, duration_s: float) -> Suspension:
    """Roll and pitch on the suspension: lagged response to the road-frame accelerations plus roughness."""
    dt = SUSPENSION_STEP_S
    t = np.arange(-2.0, duration_s + 2.0 + dt, dt)
    _, _, _, _, _, a_road, _, speed, _ = motion._sample_road(t)
    rough_scale = ROUGHNESS_RAD * np.clip(speed / 10.0, 0.0, 1.5)
    out = []
    for target in (-ROLL_GRADIENT_RAD_PER_MPS2 * a_road[:, 1], PITCH_GRADIENT_RAD_PER_MPS2 * a_road[:, 0]):
        rough = rng.standard_normal(len(t))
        for _ in range(3):
            rough = _lag(rough, dt, ROUGHNESS_LAG_S)
        rough /= rough.std()
        x = _lag(_lag(target, dt, SUSPENSION_LAG_S), dt, SUSPENSION_LAG_S) + rough * rough_scale
        out.append(make_interp_spline(t, x, k=5))
    return Suspension(roll=out[0], pitch=out[1])


def _truth(motion: VehicleMotion, t_ns: np.ndarray, t0_gps_ns: int) -> VehicleTruth:
    s, p, q, v, w, a, dw, speed, rpy = motion.sample((t_ns - t0_gps_ns) * 1e-9)
    return VehicleTruth(t_ns, p, q, v, w, a, dw, speed, s, rpy)


def default_t0_gps_ns(date: str = "2017-07-24") -> int:
    """A realistic GPS epoch for a Ford log date: that date at 14:00 UTC, as Unix ns."""
    import datetime as dt

    try:
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", date):
            raise ValueError(date)
        d = dt.date.fromisoformat(date)
    except (TypeError, ValueError):
        raise ConfigError(f"bad date {date!r}; give it as YYYY-MM-DD, like 2017-07-24") from None
    if not 1971 <= d.year <= 2105:
        raise ConfigError(f"date {date!r} is outside the ROS 1 time range (1971-2105)")
    t = dt.datetime(d.year, d.month, d.day, 14, 0, 0, tzinfo=dt.UTC)
    return int(t.timestamp()) * 1_000_000_000


RATE_HZ = 200.0
PERIOD_NS = 5_000_000


def check_scenario_args(duration_s: float, seed: int) -> None:
    """ConfigError unless MIN_DURATION_S <= duration_s <= MAX_DURATION_S and seed is a non-negative integer."""
    try:
        duration_s = float(duration_s)
    except (TypeError, ValueError):
        raise ConfigError(f"duration must be a number of seconds, got {duration_s!r}") from None
    if not np.isfinite(duration_s) or duration_s <= 0:
        raise ConfigError(f"duration must be a positive number of seconds, got {duration_s}")
    if duration_s < MIN_DURATION_S:
        raise ConfigError(f"duration {duration_s} s is too short; give at least {MIN_DURATION_S:g} s")
    if duration_s > MAX_DURATION_S:
        raise ConfigError(f"duration {duration_s} s is too long; at most {MAX_DURATION_S:.0f} s")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")


def generate_scenario(duration_s: float = 300.0, seed: int = 0, date: str = "2017-07-24") -> Scenario:
    """The deterministic two-vehicle drive of `duration_s` seconds for `seed` (numpy Generator only)."""
    check_scenario_args(duration_s, seed)
    t0 = default_t0_gps_ns(date)
    rng = np.random.default_rng(int(seed))
    headway = rng.uniform(1.3, 1.7)
    gap0 = rng.uniform(10.5, 12.5)
    plan = _plan_route(rng, duration_s + 5.0)
    dur, va, vb = (np.array(x) for x in zip(*plan.speed, strict=True))
    t_start = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    d = 0.5 * (va + vb) * dur
    s_start = LEAD_IN_M + np.concatenate([[0.0], np.cumsum(d)[:-1]])
    speed_plan = SpeedPlan(t_start, dur, va, vb, s_start)

    pieces = plan.path
    total = sum(p[0] for p in pieces)
    n = int(np.ceil(total / PATH_STEP_M)) + 1
    s = np.linspace(0.0, (n - 1) * PATH_STEP_M, n)
    yaw0 = np.radians(90.0 * rng.integers(0, 4) + rng.normal(0.0, 3.0))
    heading, ne = _heading_integral(s, pieces, yaw0)
    ne = ne + rng.uniform(-300.0, 300.0, size=2)
    down = -_smooth_noise(rng, s, 3, (0.5, 2.0), (300.0, 1200.0))  # rolling terrain, grades of 1-3 %
    roll = np.radians(_smooth_noise(rng, s, 2, (0.2, 0.6), (120.0, 400.0)))  # road bank / crown
    lead = _fit_path(s, np.column_stack([ne, down]), roll)
    # Follower: lateral offset along the road's right normal (FRD y), lane-keeping wander.
    wander = rng.normal(0.0, 0.05) + _smooth_noise(rng, s, 3, (0.04, 0.12), (60.0, 250.0))
    right = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    fol = _fit_path(s, np.column_stack([ne + wander[:, None] * right, down]), roll, reparametrize=True)

    smart_m = VehicleMotion(lead, speed_plan)
    follower_m = VehicleMotion(fol, speed_plan, delay_s=headway, gap_m=gap0)
    smart_m = replace(smart_m, suspension=_suspension(smart_m, rng, duration_s))
    follower_m = replace(follower_m, suspension=_suspension(follower_m, rng, duration_s))
    n_t = round(duration_s * RATE_HZ)
    t_ns = t0 + np.arange(n_t, dtype=np.int64) * PERIOD_NS
    return Scenario(
        smart=_truth(smart_m, t_ns, t0),
        follower=_truth(follower_m, t_ns, t0),
        seed=int(seed),
        duration_s=float(duration_s),
        t0_gps_ns=t0,
        smart_motion=smart_m,
        follower_motion=follower_m,
    )
