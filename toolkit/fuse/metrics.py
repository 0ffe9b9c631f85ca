"""A fuse run's errors and metrics: error series against ground truth, the evaluator's metrics of the
fused estimate and the baseline, and the counts of the perception simulator and the gates."""

from __future__ import annotations

import numpy as np

from toolkit import geometry as geo
from toolkit.config import FuseConfig
from toolkit.errors import AlignmentError, ConfigError
from toolkit.evaluate import metric_names as mn
from toolkit.evaluate.api import evaluate
from toolkit.fuse.nodes import NodeRun
from toolkit.model import ErrorSeries
from toolkit.sim.pairing import interpolate_poses
from toolkit.trajectory import Trajectory

ERROR_STREAMS = (
    "follower/noisy_raw", "follower/perceived", "follower/node1", "follower/node2", "follower/baseline",
    "follower/smoother",
)  # fmt: skip


def error_series(name: str, est: Trajectory, truth: Trajectory) -> ErrorSeries:
    """Translation and yaw error of `est` against `truth` interpolated at its stamps (inside truth's span)."""
    valid, p, q = interpolate_poses(truth, est.t_ns)
    d = est.p[valid] - p[valid]
    yaw = geo.wrap_angle(est.yaw()[valid] - geo.yaw_from_quat(q[valid]))
    return ErrorSeries(name, est.t_ns[valid], np.linalg.norm(d, axis=1), yaw)


def evaluate_estimate(cfg: FuseConfig, truth: Trajectory, est: Trajectory) -> dict[str, float]:
    """The evaluator's flat metrics (toolkit.evaluate) of one estimate against the ground truth."""
    try:
        ev = evaluate(
            truth,
            est,
            max_diff_s=cfg.evaluate.max_diff_s,
            interpolate=cfg.evaluate.interpolate,
            align=cfg.evaluate.align,
            distances_m=list(cfg.evaluate.distances_m),
            relative=cfg.evaluate.relative and truth.path_length() > 1.0,  # a standing vehicle has no RE
        )
    except AlignmentError as err:
        if cfg.evaluate.align != "none":
            raise ConfigError(
                f"evaluate.align = {cfg.evaluate.align}: {str(err).split(';')[0]} (the follower hardly moves in "
                "this window); set evaluate.align=none or choose a longer input.duration_s"
            ) from None
        raise
    return ev.flat()


def map_frame_metrics(cfg: FuseConfig, truth: Trajectory, est: Trajectory) -> dict[str, float]:
    """The map-frame (unaligned) ATE and NEES of one estimate, named `map_` + the evaluator's name."""
    e = cfg.evaluate
    ev = evaluate(truth, est, max_diff_s=e.max_diff_s, interpolate=e.interpolate, align="none", relative=False)
    flat = ev.flat()
    names = (*mn.MAP_FRAME_ATE_NAMES, *(mn.MAP_FRAME_NEES_NAMES if ev.nees is not None else ()))
    return {n: flat[n.removeprefix("map_")] for n in names}


def count_metrics(
    noisy: Trajectory, perc, perceived: Trajectory | None, node2: NodeRun, base: NodeRun, detection=None
) -> dict[str, float]:
    """The counts of a run: raw poses, and with perception its candidates (the simulator's; `perc` None for
    perceived poses from LiDAR or a topic), rejections and gated poses, and the LiDAR `detection`'s counts
    (a toolkit.perceive.lidar.LidarPerception) after them."""
    out = {"raw_count": float(len(noisy))}
    if perceived is None:
        return out
    if perc is not None:
        out.update(
            perception_candidates=float(perc.n_candidates),
            perception_unpaired=float(perc.n_unpaired),
            perception_out_of_range=float(perc.n_out_of_range),
            perception_out_of_fov=float(perc.n_out_of_fov),
            perception_outliers=float(perc.outlier.sum()),
        )
    out.update(
        perceived_count=float(len(perceived)),
        perceived_fused=float(node2.fused.get("node2/perception", 0)),
        perceived_gated=float(node2.rejected.get("node2/perception", 0)),
        raw_gated=float(node2.rejected.get("node2/raw", 0)),
        baseline_raw_gated=float(base.rejected.get("baseline/raw", 0)),
    )
    if detection is not None:
        out.update(detection.counts())
    return out
