"""The factor graph in gtsam and its two solvers: batch Levenberg-Marquardt and fixed-lag iSAM2.

Three ways to put the measurements into the graph, with the same optimum:
- "linear" (the default): every factor is linear in the state (yaw put on the state's branch beforehand),
  so each keyframe's motion step and all its measurements are summed, vectorized over all rows at once
  (factors.keyframe_information), into one gtsam HessianFactor held by a LinearContainerFactor: gtsam's
  optimizers then run without a Python callback. A robust loss is iteratively reweighted (IRLS) around
  it: weights from the residuals, solve the weighted linear system (the HessianFactors in a
  GaussianFactorGraph, eliminated directly: no optimizer around a system that is linear), repeat until the
  weights settle; the fixed point is the robust optimum, the same one gtsam's noiseModel.Robust reaches
  (tests/test_smoother.py checks it).
- "custom": one gtsam CustomFactor per keyframe computing its rows' residuals and Jacobian with numpy
  (robust losses as per-row IRLS weights, as gtsam's mEstimators weigh); a Python callback per keyframe
  and linearization. The fixed-lag smoother with a robust loss uses it (the weights follow the estimate).
- "per_measurement": one CustomFactor per measurement (robust losses through gtsam's own noiseModel.Robust)
  plus one per motion step: the plain Python loop over every factor, kept to measure against and to
  cross-check the weights with gtsam's.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from toolkit.smooth.backend import require_gtsam
from toolkit.smooth.factors import (
    MeasurementRows,
    inverse_sqrt,
    keyframe_information,
    measurement_rows,
    motion_model,
    robust_cost,
    robust_weights,
    whitened_residuals,
)
from toolkit.smooth.model import POSE, RATE, STATE_DIM, Problem, SmootherSettings, Solution

PATHS = ("linear", "custom", "per_measurement")
IRLS_STEP_TOL = 1e-7  # IRLS rounds stop when no state coordinate moves more than this (m, rad, m/s, ...)


class _Graph:
    """The problem's whitened pieces (prior, motion step, measurement rows) and the gtsam factors made of them."""

    def __init__(self, problem: Problem, settings: SmootherSettings) -> None:
        self.problem = problem
        self.settings = settings
        t = problem.keyframe_t_ns
        steps = np.diff(t)
        if np.any(steps <= 0):
            raise ValueError("keyframe stamps must increase")
        self.dt_s = float(np.median(steps)) * 1e-9
        self.uniform = bool(np.all(steps == steps[0]))
        self.motion = {}
        self.prior_w = inverse_sqrt(problem.prior_cov)
        self.rows: MeasurementRows = measurement_rows(t, problem.measurements, float(problem.prior_mean[5]))

    def motion_step(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(W_Q, W_Q F) of the step k-1 -> k (cached per step length)."""
        dt_ns = int(self.problem.keyframe_t_ns[k] - self.problem.keyframe_t_ns[k - 1])
        hit = self.motion.get(dt_ns)
        if hit is None:
            f, q = motion_model(self.settings, dt_ns * 1e-9)
            w = inverse_sqrt(q)
            hit = self.motion[dt_ns] = (w, w @ f)
        return hit

    # ------------------------------------------------------------------ costs (independent of gtsam)

    def head_residual(self, k: int, state: np.ndarray) -> np.ndarray:
        """The prior's (k = 0) or the motion step's (k > 0) whitened residual."""
        if k == 0:
            return self.prior_w @ (state[0] - self.problem.prior_mean)
        w, wf = self.motion_step(k)
        return w @ state[k] - wf @ state[k - 1]

    def cost(self, state: np.ndarray) -> float:
        """The objective at `state` (K, 18): 0.5 |r|^2 of the prior and motion steps, plus rho(|r_j|) of every
        measurement (the robust loss where one is set)."""
        r0 = self.head_residual(0, state)
        total = 0.5 * float(r0 @ r0)
        if self.uniform:
            w, wf = self.motion_step(1)
            rm = state[1:] @ w.T - state[:-1] @ wf.T
            total += 0.5 * float(np.sum(rm * rm))
        else:
            for k in range(1, len(state)):
                r = self.head_residual(k, state)
                total += 0.5 * float(r @ r)
        return total + float(robust_cost(self.norms(state), self.settings.robust, self.settings.robust_k).sum())

    def norms(self, state: np.ndarray) -> np.ndarray:
        """(M,) whitened residual norm of every measurement row."""
        return np.linalg.norm(whitened_residuals(state, self.rows), axis=1)

    # ------------------------------------------------------------------ linear factors (the default path)

    def information(self, weights: np.ndarray | None = None) -> None:
        """Sum the measurements per keyframe into information form (after which linear_factor(k) is cheap)."""
        self.info = keyframe_information(self.rows, len(self.problem.keyframe_t_ns), weights)

    def hessian_factor(self, gtsam, k: int):
        """Keyframe k's prior (k = 0) or motion step, plus its measurements, as one gtsam HessianFactor in the
        state itself (information form of the summed squares: 0.5 x^T G x - x^T g + 0.5 f)."""
        big_g, small_g, f = self.info[0][k], self.info[1][k], self.info[2][k]
        if k == 0:
            w0, m0 = self.prior_w, self.problem.prior_mean
            l0 = w0.T @ w0
            return gtsam.HessianFactor(0, l0 + big_g, l0 @ m0 + small_g, float(m0 @ l0 @ m0 + f))
        w, wf = self.motion_step(k)
        g11 = wf.T @ wf
        g12 = -wf.T @ w
        g22 = w.T @ w + big_g
        return gtsam.HessianFactor(k - 1, k, g11, g12, np.zeros(STATE_DIM), g22, small_g, float(f))

    def linear_factor(self, gtsam, k: int):
        """hessian_factor(k) in a LinearContainerFactor linearized at zero (its variables are plain vectors, so
        x - 0 = x): what the nonlinear optimizers take."""
        zero = gtsam.Values()
        for key in (0,) if k == 0 else (k - 1, k):
            zero.insert(key, np.zeros(STATE_DIM))
        return gtsam.LinearContainerFactor(self.hessian_factor(gtsam, k), zero)

    def gaussian_graph(self, gtsam):
        """Every keyframe's hessian_factor in one GaussianFactorGraph: the linear system itself, which an IRLS
        round solves directly (one elimination, no optimizer around it)."""
        graph = gtsam.GaussianFactorGraph()
        for k in range(len(self.problem.keyframe_t_ns)):
            graph.push_back(self.hessian_factor(gtsam, k))
        return graph

    # ------------------------------------------------------------------ gtsam factors

    def keyframe_factor(self, gtsam, k: int, measurements: bool = True):
        """One CustomFactor: the prior (k = 0) or the motion step into k, and every measurement of keyframe k
        (none with measurements=False)."""
        rows, sl = self.rows, (self.rows.rows(k) if measurements else slice(0, 0))
        jac = rows.jacobian[sl].reshape(-1, STATE_DIM)
        loss, kk = self.settings.robust, self.settings.robust_k
        m = sl.stop - sl.start
        if k == 0:
            keys = [0]
            w0, mean = self.prior_w, self.problem.prior_mean

            def head(values, h):
                s = values.atVector(0)
                return w0 @ (s - mean), s, ([w0] if h is not None else None)
        else:
            keys = [k - 1, k]
            w, wf = self.motion_step(k)

            def head(values, h):
                sp, s = values.atVector(k - 1), values.atVector(k)
                return w @ s - wf @ sp, s, ([-wf, w] if h is not None else None)

        def error(_factor, values, h):
            r_head, s, jh = head(values, h)
            if m == 0:
                if h is not None:
                    for i, j in enumerate(jh):
                        h[i] = j
                return r_head
            r = whitened_residuals(s, rows, sl)
            jm = jac
            if loss != "none":
                sw = np.sqrt(robust_weights(np.linalg.norm(r, axis=1), loss, kk))
                r = r * sw[:, None]
                if h is not None:
                    jm = jac * np.repeat(sw, 6)[:, None]
            if h is not None:
                if k == 0:
                    h[0] = np.vstack([jh[0], jm])
                else:
                    h[0] = np.vstack([jh[0], np.zeros((6 * m, STATE_DIM))])
                    h[1] = np.vstack([jh[1], jm])
            return np.concatenate([r_head, r.ravel()])

        noise = gtsam.noiseModel.Unit.Create(STATE_DIM + 6 * m)
        return gtsam.CustomFactor(noise, keys, error)

    def per_measurement_factors(self, gtsam, k: int) -> list:
        """The Python-loop path: the prior or motion step into k, then one CustomFactor per measurement."""
        out = [self.keyframe_factor(gtsam, k, measurements=False)]
        rows = self.rows
        noise = unit = gtsam.noiseModel.Unit.Create(6)
        if self.settings.robust != "none":  # gtsam's mEstimator.Huber or .Cauchy
            estimator = getattr(gtsam.noiseModel.mEstimator, self.settings.robust.capitalize())
            noise = gtsam.noiseModel.Robust.Create(estimator.Create(self.settings.robust_k), unit)
        for j in range(rows.start[k], rows.start[k + 1]):
            sl = slice(j, j + 1)
            jj = rows.jacobian[j]

            def meas(_f, values, h, sl=sl, jj=jj):
                if h is not None:
                    h[0] = jj
                return whitened_residuals(values.atVector(k), rows, sl)[0]

            out.append(gtsam.CustomFactor(noise, [k], meas))
        return out

    def factors(self, gtsam, k: int, path: str) -> list:
        if path == "linear":
            return [self.linear_factor(gtsam, k)]
        return [self.keyframe_factor(gtsam, k)] if path == "custom" else self.per_measurement_factors(gtsam, k)

    # ------------------------------------------------------------------ initial values

    def initial_state(self) -> np.ndarray:
        """A starting point: per keyframe the information-weighted mean of its measurements (interpolated over
        keyframes without any), rates from its differences, zero raw-pose error; the prior at keyframe 0."""
        num_k = len(self.problem.keyframe_t_ns)
        out = np.zeros((num_k, STATE_DIM))
        out[:] = self.problem.prior_mean
        rows = self.rows
        if len(rows.key):
            info = np.einsum("jab,jab->jb", rows.whiten, rows.whiten)  # diag of W^T W
            wsum = np.zeros((num_k, 6))
            zsum = np.zeros((num_k, 6))
            np.add.at(wsum, rows.key, info)
            np.add.at(zsum, rows.key, info * rows.z)
            kt = self.problem.keyframe_t_ns.astype(np.float64)
            for c in range(6):
                have = wsum[:, c] > 0
                if have.sum() >= 2:
                    out[:, c] = np.interp(kt, kt[have], zsum[have, c] / wsum[have, c])
            out[0, POSE] = self.problem.prior_mean[POSE]
            out[:, RATE] = np.gradient(out[:, POSE], kt * 1e-9, axis=0)
        return out


def covariance_rows(keyframe_t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """Keyframes that get a marginal covariance: about `rate_hz` per second (0: none; the last one always)."""
    n = len(keyframe_t_ns)
    if not rate_hz > 0 or n == 0:
        return np.zeros(0, dtype=int)
    span = max((keyframe_t_ns[-1] - keyframe_t_ns[0]) * 1e-9, 1e-9)
    every = max(1, round((n - 1) / span / rate_hz)) if n > 1 else 1
    idx = np.arange(0, n, every)
    return idx if idx[-1] == n - 1 else np.append(idx, n - 1)


def smooth(
    problem: Problem,
    settings: SmootherSettings,
    path: str | None = None,
    progress: Callable[[float], None] | None = None,
) -> Solution:
    """Solve the problem with the settings' solver (batch LM or fixed-lag iSAM2); see the module docstring for
    `path` (default "linear"; "custom" for the fixed-lag smoother with a robust loss)."""
    if path is None:
        path = "custom" if settings.solver == "fixed_lag" and settings.robust != "none" else "linear"
    if path not in PATHS:
        raise ValueError(f"path {path!r}: one of {PATHS}")
    gtsam = require_gtsam()
    t0 = time.perf_counter()
    g = _Graph(problem, settings)
    if settings.solver == "fixed_lag":
        if path == "linear" and settings.robust != "none":
            raise ValueError("the fixed-lag smoother takes a robust loss on the 'custom' path only")
        return _fixed_lag(gtsam, g, path, t0, progress)
    return _batch(gtsam, g, path, t0)


def _lm(gtsam, graph, values, max_iterations: int, step_tol: float = 1e-6):
    """Levenberg-Marquardt, one iteration at a time, until the Gauss-Newton step at the estimate is below
    `step_tol` in every coordinate (the converged test; a linear problem needs one iteration). gtsam's own
    stopping rule at an optimum tries a dozen damped steps that cannot lower the error any more; this ends
    there. Returns (estimate, iterations, converged)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(1)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    params.setlambdaInitial(1e-12)
    params.setlambdaLowerBound(0.0)
    for it in range(1, max_iterations + 1):
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        step = graph.linearize(values).optimize()
        if float(np.max(np.abs(step.vector()), initial=0.0)) < step_tol:
            return values, it, True
    return values, max_iterations, False


def _graph_of(gtsam, g: _Graph, path: str, keyframes: range):
    """The factors of `keyframes` (each keyframe's prior or motion step into it, and its measurements)."""
    graph = gtsam.NonlinearFactorGraph()
    for k in keyframes:
        for f in g.factors(gtsam, k, path):
            graph.add(f)
    return graph


def _values_of(gtsam, state: np.ndarray):
    values = gtsam.Values()
    for k in range(len(state)):
        values.insert(k, state[k])
    return values


def _batch(gtsam, g: _Graph, path: str, t0: float) -> Solution:
    num_k = len(g.problem.keyframe_t_ns)
    guess = g.initial_state()
    settings = g.settings
    robust_irls = path == "linear" and settings.robust != "none"
    weights = None
    if path == "linear":
        g.information()
    graph = _graph_of(gtsam, g, path, range(num_k))
    t_build = time.perf_counter()
    result, iterations, converged = _lm(gtsam, graph, _values_of(gtsam, guess), settings.max_iterations)
    state = np.stack([result.atVector(k) for k in range(num_k)])
    marginal_of = (graph, result)
    if robust_irls:  # reweight until the weights settle (each round the weighted linear system, solved directly)
        converged = False
        rounds = 0
        weights = np.ones(len(g.rows.key))
        while rounds < 4 * settings.max_iterations:  # IRLS converges linearly: rounds are cheap, allow more
            rounds += 1
            weights = robust_weights(g.norms(state), settings.robust, settings.robust_k)
            g.information(weights)
            linear = g.gaussian_graph(gtsam)
            solved = linear.optimize()
            marginal_of = (linear, solved)
            new = np.stack([solved.at(k) for k in range(num_k)])
            change = float(np.max(np.abs(new - state)))
            state = new
            if change < IRLS_STEP_TOL:
                converged = True
                break
        iterations = rounds
    t_solve = time.perf_counter()
    rows = covariance_rows(g.problem.keyframe_t_ns, g.settings.covariance_rate_hz)
    cov = np.zeros((len(rows), STATE_DIM, STATE_DIM))
    if len(rows):
        try:
            marginals = gtsam.Marginals(*marginal_of)
            for i, k in enumerate(rows):
                cov[i] = marginals.marginalCovariance(int(k))
        except RuntimeError:  # gtsam's IndeterminateLinearSystemException: a coordinate nothing observes
            cov[:] = np.nan
    timings = {"build": t_build - t0, "solve": t_solve - t_build, "marginals": time.perf_counter() - t_solve}
    return _solution(g, "batch", state, rows, cov, converged, iterations, guess, timings)


def _fixed_lag(gtsam, g: _Graph, path: str, t0: float, progress) -> Solution:
    settings = g.settings
    t_ns = g.problem.keyframe_t_ns
    t_s = (t_ns - t_ns[0]).astype(np.float64) * 1e-9
    num_k = len(t_ns)
    params = gtsam.ISAM2Params()
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(0.0)  # back-substitute every update fully: the estimates read are exact, not stale
    params.setOptimizationParams(gn)
    if settings.robust != "none":  # the IRLS weights follow the estimate only when factors are relinearized
        params.setRelinearizeSkip(1)
    smoother = gtsam.IncrementalFixedLagSmoother(settings.lag_s, params)
    state = np.zeros((num_k, STATE_DIM))
    guess0 = g.initial_state()
    rows = covariance_rows(t_ns, settings.covariance_rate_hz)
    want = set(int(k) for k in rows)
    cov = np.zeros((len(rows), STATE_DIM, STATE_DIM))
    cov_at = {int(k): i for i, k in enumerate(rows)}
    emitted = 0
    if path == "linear":
        g.information()
    last = g.problem.prior_mean
    for k in range(num_k):
        if k == 0:
            guess = guess0[0]
        else:
            _w, wf = g.motion_step(k)
            guess = np.linalg.solve(_w, wf @ last)  # F s_{k-1}
        values = gtsam.Values()
        values.insert(k, guess)
        smoother.update(_graph_of(gtsam, g, path, range(k, k + 1)), values, {k: float(t_s[k])})
        last = smoother.calculateEstimateVector(k)
        next_t = t_s[k + 1] if k + 1 < num_k else np.inf
        # keyframes older than the lag at the next update are marginalized then: read them now
        while emitted <= k and t_s[emitted] < next_t - settings.lag_s:
            state[emitted] = smoother.calculateEstimateVector(emitted)
            if emitted in want:
                cov[cov_at[emitted]] = smoother.marginalCovariance(emitted)
            emitted += 1
        if progress is not None and k % 256 == 0:
            progress(k / num_k)
    for j in range(emitted, num_k):
        state[j] = smoother.calculateEstimateVector(j)
        if j in want:
            cov[cov_at[j]] = smoother.marginalCovariance(j)
    return _solution(g, "fixed_lag", state, rows, cov, True, num_k, guess0, {"solve": time.perf_counter() - t0})


def _solution(g: _Graph, solver: str, state, rows, cov, converged: bool, iterations: int, guess, timings) -> Solution:
    """The Solution of a solve: the estimate and marginals, with the objective at the initial guess and at the end."""
    return Solution(
        t_ns=g.problem.keyframe_t_ns.copy(),
        state=state,
        covariance_rows=rows,
        covariance=cov,
        solver=solver,
        converged=converged,
        iterations=iterations,
        initial_error=g.cost(guess),
        final_error=g.cost(state),
        num_factors=len(g.problem.keyframe_t_ns) + len(g.rows.key),
        num_measurements=len(g.rows.key),
        timings_s=timings,
    )
