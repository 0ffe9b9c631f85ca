"""The factor-graph smoother (toolkit.smooth) on the default 300 s, 200 Hz scenario at 30 Hz keyframes, beside
the EKF of the same run: batch wall time and factors/s, fixed-lag real-time factor, and the three ways of
building the graph (vectorized linear factors, one CustomFactor per keyframe, one per measurement: the Python
loop) on a shorter slice.

Targets (issue 15): batch under 10 s; fixed-lag at least 10x faster than real time.

    python benchmarks/bench_smoother.py [--duration 300] [--paths-duration 20] [--lag 2.0] [--repeat 1]

In-process, warm (gtsam imported, the EKF kernels loaded, the graph's pieces built once before timing). Wall
and CPU time are both shown: on a shared machine CPU time tells whether a slow figure is this code or the
neighbours. The EKF row is node 2 (run_node2) on the same measurements. The scenario MCAP is generated and
cached first (a one-off).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--paths-duration", type=float, default=20.0, help="slice for the graph-building comparison")
    ap.add_argument("--lag", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)

    from toolkit.config import load_config
    from toolkit.fuse import prepare_input
    from toolkit.fuse.frames import LOCAL_FRAME, start_transform, to_frame
    from toolkit.fuse.nodes import run_node2
    from toolkit.fuse.run import seed_streams
    from toolkit.fuse.smoother import settings_of, smoother_problem
    from toolkit.fuse.window import window_streams
    from toolkit.sim.noise import add_raw_noise
    from toolkit.sim.perception import simulate_perception
    from toolkit.smooth.model import PoseMeasurements, Problem
    from toolkit.smooth.solve import smooth

    cfg = load_config(None, [f"input.scenario_duration_s={args.duration:g}", "smoother.enabled=true"])
    inp = prepare_input(None, cfg)
    win = window_streams(inp, 0.0, 0.0)
    rng_raw, rng_perc, _a, _b = seed_streams(cfg.seed)
    noisy = add_raw_noise(win.follower_raw, cfg.raw_noise, rng_raw)
    perceived = simulate_perception(win.smart_truth, win.follower_truth, cfg.perception, rng_perc).perceived
    p_wl, q_wl = start_transform(win.follower_truth)
    noisy_local = to_frame(noisy, p_wl, q_wl, LOCAL_FRAME)
    dur = (win.t1_ns - win.t0_ns) * 1e-9
    settings = settings_of(cfg)
    problem = smoother_problem(cfg, settings, noisy, perceived, int(win.follower_truth.t_ns[0]), p_wl, q_wl)
    n_meas = sum(len(m) for m in problem.measurements)
    n_k = len(problem.keyframe_t_ns)
    print(
        f"bench_smoother: default scenario, {dur:.1f} s; {n_k} keyframes at {settings.keyframe_hz:g} Hz, "
        f"{n_meas} measurements ({len(noisy)} raw, {len(perceived)} perceived)"
    )
    run_node2(cfg, noisy, noisy_local, p_wl, q_wl, perceived)  # warm-up: numba kernels
    smooth(dataclasses.replace(problem), dataclasses.replace(settings, covariance_rate_hz=0.0))  # gtsam loaded

    rows: dict[str, list[tuple[float, float]]] = {}
    sols = {}
    for _ in range(args.repeat):
        _r, w, c = _timed(lambda: run_node2(cfg, noisy, noisy_local, p_wl, q_wl, perceived))
        rows.setdefault("EKF node 2", []).append((w, c))
        sols["batch"], w, c = _timed(lambda: smooth(problem, settings))
        rows.setdefault("smoother batch (LM)", []).append((w, c))
        fl = dataclasses.replace(settings, solver="fixed_lag", lag_s=args.lag)
        sols["fixed_lag"], w, c = _timed(lambda fl=fl: smooth(problem, fl))
        rows.setdefault(f"smoother fixed-lag {args.lag:g} s (iSAM2)", []).append((w, c))
    n_factors = sols["batch"].num_factors
    print(f"  {'':<34} {'wall s':>8} {'cpu s':>8} {'x real time':>12} {'factors/s':>12}")
    for label, v in rows.items():
        w = statistics.median(x[0] for x in v)
        c = statistics.median(x[1] for x in v)
        fps = f"{n_factors / w:12.0f}" if label.startswith("smoother") else " " * 12
        print(f"  {label:<34} {w:8.2f} {c:8.2f} {dur / w:11.0f}x {fps}")
    b = sols["batch"]
    print(f"  batch: {b.message()}; stages {', '.join(f'{k} {v:.2f} s' for k, v in b.timings_s.items())}")

    # the graph-building paths on a slice (the per-measurement Python loop is slow: keep it short)
    t_end = problem.keyframe_t_ns[0] + round(args.paths_duration * 1e9)
    keep_k = problem.keyframe_t_ns[problem.keyframe_t_ns <= t_end]
    meas = tuple(
        PoseMeasurements(m.name, m.t_ns[k], m.z[k], m.cov[k], m.mask, m.biased)
        for m in problem.measurements
        for k in [m.t_ns <= keep_k[-1]]
    )
    part = Problem(keep_k, meas, problem.prior_mean, problem.prior_cov)
    n_part = len(keep_k) + sum(len(m) for m in meas)
    print(f"\n  graph building on the first {args.paths_duration:g} s ({n_part} factors), batch LM:")
    ref = None
    for path in ("linear", "custom", "per_measurement"):
        sol, w, c = _timed(lambda path=path: smooth(part, settings, path=path))
        diff = 0.0 if ref is None else float(abs(sol.state[:, :6] - ref.state[:, :6]).max())
        ref = ref or sol
        print(
            f"  {path:<18} wall {w:7.2f} s  cpu {c:7.2f} s  {n_part / w:9.0f} factors/s  "
            f"(build {sol.timings_s.get('build', 0):.2f} s; max |pose - linear's| {diff:.1e})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
