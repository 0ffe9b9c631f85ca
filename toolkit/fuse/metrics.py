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


def stream_metrics(cfg: FuseConfig, truth: Trajectory, est: Trajectory) -> dict[str, float]:
    """The evaluator's flat metrics (toolkit.evaluate) of one estimate against the ground truth, then its map-frame
    (unaligned) ATE and NEES, named `map_` + the evaluator's name."""
    e = cfg.evaluate
    try:
        ev = evaluate(
            truth,
            est,
            max_diff_s=e.max_diff_s,
            interpolate=e.interpolate,
            align=e.align,
            distances_m=list(e.distances_m),
            relative=e.relative and truth.path_length() > 1.0,  # a standing vehicle has no RE
        )
    except AlignmentError as err:
        if e.align != "none":
            raise ConfigError(
                f"evaluate.align = {e.align}: {str(err).split(';')[0]} (the follower hardly moves in "
                "this window); set evaluate.align=none or choose a longer input.duration_s"
            ) from None
        raise
    unaligned = (  # the map frame's metrics: `ev` itself when it was not aligned
        ev
        if e.align == "none"
        else evaluate(truth, est, max_diff_s=e.max_diff_s, interpolate=e.interpolate, align="none", relative=False)
    )
    flat = unaligned.flat()
    names = (*mn.MAP_FRAME_ATE_NAMES, *(mn.MAP_FRAME_NEES_NAMES if unaligned.nees is not None else ()))
    return {**ev.flat(), **{n: flat[n.removeprefix("map_")] for n in names}}


def count_metrics(
    noisy: Trajectory, perc, perceived: Trajectory | None, node2: NodeRun, base: NodeRun, detection=None
) -> dict[str, float]:
    """The counts of a run: raw poses, and with perception its candidates (the simulator's; `perc` None for
    perceived poses from LiDAR or a topic), rejections and gated poses, and the LiDAR `detection`'s counts
    (a toolkit.perceive.lidar.LidarPerception) after them."""
    out = {mn.RAW_COUNT: float(len(noisy))}
    if perceived is None:
        return out
    if perc is not None:  # the simulator's counts, then the fusion's
        sim = (perc.n_candidates, perc.n_unpaired, perc.n_out_of_range, perc.n_out_of_fov, perc.outlier.sum())
        out.update(zip(mn.SIMULATED_COUNT_NAMES, map(float, sim), strict=True))
    fusion = (
        len(perceived),
        node2.fused.get("node2/perception", 0),
        node2.rejected.get("node2/perception", 0),
        node2.rejected.get("node2/raw", 0),
        base.rejected.get("baseline/raw", 0),
    )
    out.update(zip(mn.PERCEIVED_COUNT_NAMES, map(float, fusion), strict=True))
    if detection is not None:
        out.update(detection.counts())
    return out
