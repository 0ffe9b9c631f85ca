"""Cross-checks against evo (an independent implementation) on noisy, drifting, jittered trajectories.

evo's RPE with delta_unit=meters, all_pairs=True, pairs_from_reference=True, rel_delta_tol=0.2 picks,
for every reference pose i, the pose j > i whose travelled reference distance is closest to delta
(within 20 %) and reports E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j): the same pairs and the same translation
norm / rotation angle as rpg's relative error (rpg rotates E into world axes, which changes neither).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit
from test_evaluate_core import drive, noisy, transform

from toolkit import geometry as geo
from toolkit.evaluate import evaluate
from toolkit.trajectory import Trajectory

TOL = 1e-9


def to_evo(tr: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(
        positions_xyz=tr.p.copy(), orientations_quat_wxyz=tr.q[:, [3, 0, 1, 2]].copy(), timestamps=tr.t_ns * 1e-9
    )


def evo_run(gt: Trajectory, est: Trajectory, mode: str, frames: int, lengths: list[float]):
    ref, e = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    e = copy.deepcopy(e)
    if mode != "none":
        if frames == 1:
            e.align_origin(ref)
        else:
            e.align(ref, correct_scale=mode == "sim3", n=frames)
    out = {}
    for name, rel in (
        ("trans", metrics.PoseRelation.translation_part),
        ("rot", metrics.PoseRelation.rotation_angle_deg),
    ):
        ape = metrics.APE(rel)
        ape.process_data((ref, e))
        out[f"ape_{name}"] = ape
        for L in lengths:
            rpe = metrics.RPE(
                rel, delta=L, delta_unit=Unit.meters, rel_delta_tol=0.2, all_pairs=True, pairs_from_reference=True
            )
            rpe.process_data((ref, e))
            out[f"rpe_{name}_{L}"] = rpe
    return ref, out


@pytest.fixture(scope="module")
def pair():
    gt = drive(1600, seed=0)
    est = noisy(gt, seed=11)
    # the estimate lives in another world frame, with another scale
    est = transform(est, np.array([20.0, -30.0, 4.0]), geo.quat_from_rpy(0.05, -0.03, 2.0), scale=1.25)
    return gt, est


CASES = [("none", -1), ("se3", -1), ("sim3", -1), ("se3", 120), ("sim3", 120), ("se3", 1)]
LENGTHS = [3.0, 8.0, 20.0]


@pytest.mark.parametrize(("mode", "frames"), CASES)
def test_ate_and_relative_match_evo(pair, mode, frames):
    gt, est = pair
    ev = evaluate(gt, est, align=mode, align_frames=frames, distances_m=LENGTHS)
    ref, evo = evo_run(gt, est, mode, frames, LENGTHS)
    assert ev.association.n_matched == ref.num_poses == 800
    np.testing.assert_allclose(ev.gt.t_ns * 1e-9, ref.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ev.ate.trans_m, evo["ape_trans"].error, rtol=0, atol=TOL)
    np.testing.assert_allclose(ev.ate.rot_deg, evo["ape_rot"].error, rtol=0, atol=TOL)
    evo_stats = evo["ape_trans"].get_all_statistics()
    for k in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ev.ate.stats["trans"], k) == pytest.approx(evo_stats[k], abs=TOL)
    for L in LENGTHS:
        r = ev.relative_at(L)
        rpe_t, rpe_r = evo[f"rpe_trans_{L}"], evo[f"rpe_rot_{L}"]
        assert r.num_samples == len(rpe_t.error) > 100
        np.testing.assert_array_equal(r.end_index, rpe_t.delta_ids)
        np.testing.assert_allclose(r.trans_m, rpe_t.error, rtol=0, atol=TOL)
        np.testing.assert_allclose(r.rot_deg, rpe_r.error, rtol=0, atol=TOL)
        np.testing.assert_allclose(r.trans_perc, rpe_t.error / L * 100.0, rtol=0, atol=1e-7)
        st = rpe_t.get_all_statistics()
        assert r.stats["trans"].rmse == pytest.approx(st["rmse"], abs=TOL)
        assert r.stats["trans"].median == pytest.approx(st["median"], abs=TOL)


def test_estimate_denser_than_ground_truth(pair):
    gt, _ = pair
    sparse_gt = gt.select(slice(0, None, 4))  # 25 Hz truth, 100 Hz estimate
    est = noisy(gt, seed=5, every=1, jitter_ns=1_000_000)
    ev = evaluate(sparse_gt, est, align="se3", distances_m=[10.0])
    ref, evo = evo_run(sparse_gt, est, "se3", -1, [10.0])
    assert ev.association.n_matched == ref.num_poses == len(sparse_gt)
    np.testing.assert_allclose(ev.ate.trans_m, evo["ape_trans"].error, rtol=0, atol=TOL)
    np.testing.assert_allclose(ev.relative[0].trans_m, evo["rpe_trans_10.0"].error, rtol=0, atol=TOL)


def test_where_evo_association_differs():
    """evo maps each pose of the shorter trajectory to its nearest neighbour (not one-to-one);
    rpg's greedy matching (ours) uses every ground-truth pose at most once."""
    t_gt = 1_000_000_000 + np.array([0, 100, 200], dtype=np.int64) * 1_000_000
    gt = Trajectory(t_gt, np.c_[[0.0, 1.0, 2.0], [0, 0, 0], [0, 0, 0]], np.tile([0, 0, 0, 1.0], (3, 1)))
    t_est = 1_000_000_000 + np.array([95, 99], dtype=np.int64) * 1_000_000  # both nearest to gt[1]
    est = Trajectory(t_est, np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    ref, _ = sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.02)
    assert list(ref.timestamps) == [1.1, 1.1]  # evo: gt[1] used twice
    from toolkit.evaluate.associate import associate

    a = associate(gt, est, max_diff_s=0.02)
    assert a.est_index.tolist() == [1] and a.gt_index.tolist() == [1]  # est[1] is closer; est[0] has no free gt
