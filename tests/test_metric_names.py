"""The declared metric names (toolkit.evaluate.metric_names) are exactly what evaluate and fuse produce."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.config import load_config
from toolkit.evaluate import metric_names as mn
from toolkit.evaluate.api import evaluate
from toolkit.trajectory import Trajectory

T0 = 1_500_000_000_000_000_000


def _drive(n: int, seed: int, cov: bool) -> tuple[Trajectory, Trajectory]:
    """A curving ground truth over ~120 m and a noisy estimate of it (with a 6x6 covariance or none)."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 50_000_000
    yaw = np.linspace(0.0, 2.0, n)
    p = np.cumsum(np.c_[np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=0)
    gt = Trajectory(t, p, geo.quat_from_yaw(yaw))
    c = np.broadcast_to(np.eye(6) * 0.01, (n, 6, 6)).copy() if cov else None
    est = Trajectory(t, p + rng.normal(0, 0.1, (n, 3)), geo.quat_from_yaw(yaw + rng.normal(0, 0.01, n)), c)
    return gt, est


@pytest.mark.parametrize("cov", [False, True])
def test_evaluation_flat_names_are_the_declared_ones_in_order(cov: bool) -> None:
    gt, est = _drive(120, 1, cov)
    ev = evaluate(gt, est, align="posyaw", distances_m=[10.0, 12.5])
    assert list(ev.flat()) == list(mn.evaluation_names([10.0, 12.5], nees=cov))
    assert "re_12.5m_rot_per_m_max_deg" in ev.flat() and ("nees_pose_within95" in ev.flat()) == cov


def test_declared_tables_are_literal_full_names() -> None:
    for key, names in mn.ATE_NAMES.items():
        assert len(names) == len(mn.STAT_ORDER) and all(n.startswith(f"ate_{key}_") for n in names)
    assert mn.length_key(10) == "re_10m" and mn.length_key(12.5) == "re_12.5m"
    assert mn.baseline_of(mn.FUSED_ATE_TRANS_RMSE) == mn.BASELINE_ATE_TRANS_RMSE
    assert mn.baseline_of("raw_count") is None
    names = mn.fuse_metric_names([10.0])
    assert len(names) == len(set(names))
    for const in (mn.FUSED_ATE_TRANS_RMSE, mn.BASELINE_ATE_TRANS_RMSE, mn.FUSED_ATE_ROT_RMSE_DEG,
                  mn.BASELINE_ATE_ROT_RMSE_DEG, mn.FUSED_ATE_YAW_RMSE_DEG, mn.BASELINE_ATE_YAW_RMSE_DEG):  # fmt: skip
        assert const in names


@pytest.fixture(scope="module")
def fuse_input(tmp_path_factory: pytest.TempPathFactory):
    """The embedded scenario (20 s), generated into a private cache."""
    from toolkit.fuse import prepare_input

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TOOLKIT_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        cfg = load_config(None, ["input.scenario_duration_s=20"])
        yield prepare_input(None, cfg)


@pytest.mark.parametrize(
    "overrides, perception",
    [([], True), (["perception.enabled=false", "evaluate.distances_m=[5.0, 12.5]"], False)],
)
def test_fuse_metrics_are_the_declared_names_in_order(fuse_input, overrides: list[str], perception: bool) -> None:
    from toolkit.fuse import run_fuse

    cfg = load_config(None, ["input.scenario_duration_s=20", *overrides])
    metrics = run_fuse(fuse_input, cfg, metrics_only=True).metrics
    assert list(metrics) == list(mn.fuse_metric_names(cfg.evaluate.distances_m, perception=perception))
