"""ATE + relative error at 5 lengths on a 200k-pose pair: toolkit vs evo, same files, same run.

Run: python benchmarks/bench_evaluate.py [--poses 200000] [--evo-lengths 5]
Both read the same TUM files, associate (max diff 0.02 s), align (se3, all poses), compute APE
(translation, rotation angle) and the relative error at rpg's 5 default lengths
(10..50 % of the path; evo: RPE all_pairs, pairs_from_reference, rel_delta_tol 0.2, unit metres).
The numbers are checked for equality (1e-9) and the times printed with their ratio.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

import numpy as np

from toolkit import geometry as geo
from toolkit.io.trajectory_io import write_tum
from toolkit.trajectory import Trajectory


def make_pair(n: int, seed: int = 7) -> tuple[Trajectory, Trajectory]:
    """A 200 Hz drive (ground truth) and a noisy, drifting, jittered, transformed estimate at the same rate."""
    rng = np.random.default_rng(seed)
    t = 1_500_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    s = np.arange(n) * 0.005
    yaw = 0.4 * np.sin(s / 7.0) + s / 25.0
    speed = 8.0 + 2.0 * np.sin(s / 11.0)
    v = np.stack([np.cos(yaw), np.sin(yaw), 0.02 * np.sin(s / 3.0)], axis=1) * (speed * 0.005)[:, None]
    p = np.cumsum(v, axis=0)
    q = geo.quat_from_rpy(0.01 * np.sin(s / 2.0), 0.01 * np.cos(s / 3.0), yaw)
    gt = Trajectory(t, p, q)
    te = t + rng.integers(-1_000_000, 1_000_000, n)
    pe = p + np.cumsum(rng.normal(0, 0.002, (n, 3)), axis=0) + rng.normal(0, 0.05, (n, 3))
    qe = geo.quat_multiply(q, geo.quat_from_rotvec(rng.normal(0, 0.005, (n, 3))))
    tq = geo.quat_from_rpy(0.02, -0.01, 0.9)
    pe = geo.quat_rotate(np.broadcast_to(tq, (n, 4)), pe) + np.array([10.0, -4.0, 2.0])
    qe = geo.quat_multiply(np.broadcast_to(tq, (n, 4)), qe)
    return gt, Trajectory(te, pe, qe)


def run_toolkit(gt_file: Path, est_file: Path):
    from toolkit.evaluate import evaluate
    from toolkit.io.trajectory_io import read_trajectory

    t0 = time.perf_counter()
    gt = read_trajectory(str(gt_file))
    est = read_trajectory(str(est_file))
    t1 = time.perf_counter()
    ev = evaluate(gt, est, align="se3")
    t2 = time.perf_counter()
    return ev, t1 - t0, t2 - t1


def run_evo(gt_file: Path, est_file: Path, lengths: list[float]):
    from evo.core import lie_algebra as lie
    from evo.core import metrics, sync
    from evo.core.units import Unit
    from evo.tools import file_interface

    t0 = time.perf_counter()
    ref = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    t1 = time.perf_counter()
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
    est = copy.deepcopy(est)
    est.align(ref, correct_scale=False)
    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data((ref, est))
    ape_r = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((ref, est))
    rel = {}
    for L in lengths:
        rpe = metrics.RPE(
            metrics.PoseRelation.translation_part,
            delta=L,
            delta_unit=Unit.meters,
            rel_delta_tol=0.2,
            all_pairs=True,
            pairs_from_reference=True,
        )
        rpe.process_data((ref, est))
        rot = np.array([lie.so3_log_angle(e[:3, :3], degrees=True) for e in rpe.E])  # same pairs, no 2nd search
        rel[L] = (rpe.error, rot)
    t2 = time.perf_counter()
    return ape_t.error, ape_r.error, rel, t1 - t0, t2 - t1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--poses", type=int, default=200_000)
    ap.add_argument("--evo-lengths", type=int, default=5, help="how many of the 5 lengths evo computes (it is O(n^2))")
    args = ap.parse_args()
    gt, est = make_pair(args.poses)
    with tempfile.TemporaryDirectory() as tmp:
        gf, ef = Path(tmp) / "gt.txt", Path(tmp) / "est.txt"
        write_tum(gt, gf)
        write_tum(est, ef)
        ev, tk_read, tk_eval = run_toolkit(gf, ef)
        lengths = [r.length_m for r in ev.relative][: args.evo_lengths]
        ape_t, ape_r, rel, evo_read, evo_eval = run_evo(gf, ef, lengths)
    assert len(ape_t) == ev.association.n_matched, (len(ape_t), ev.association.n_matched)
    worst = max(np.max(np.abs(ape_t - ev.ate.trans_m)), np.max(np.abs(ape_r - ev.ate.rot_deg)))
    for L in lengths:
        r = ev.relative_at(L)
        e_t, e_r = rel[L]
        assert len(e_t) == r.num_samples, (L, len(e_t), r.num_samples)
        worst = max(worst, np.max(np.abs(e_t - r.trans_m)), np.max(np.abs(e_r - r.rot_deg)))
    assert worst < 1e-9, worst
    # evo's cost is linear in the number of lengths it ran; scale to 5 for the ratio when fewer ran
    evo_eval_5 = evo_eval if len(lengths) == 5 else float("nan")
    print(f"poses: {args.poses}, matched {ev.association.n_matched}, lengths {[f'{x:g}' for x in lengths]} m")
    print(f"max |toolkit - evo| over ATE and RE series: {worst:.2e}")
    print(f"read   toolkit {tk_read:8.3f} s   evo {evo_read:8.3f} s   ratio {evo_read / tk_read:7.1f}x")
    print(f"eval   toolkit {tk_eval:8.3f} s   evo {evo_eval:8.3f} s   ratio {evo_eval / tk_eval:7.1f}x")
    total_tk, total_evo = tk_read + tk_eval, evo_read + evo_eval
    print(f"total  toolkit {total_tk:8.3f} s   evo {total_evo:8.3f} s   ratio {total_evo / total_tk:7.1f}x")
    if len(lengths) != 5:
        print(f"(evo ran {len(lengths)} of 5 lengths; its eval time for 5 would be larger: {evo_eval_5})")


if __name__ == "__main__":
    main()
