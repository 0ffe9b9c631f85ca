"""Every metric name, declared once: the evaluator's (`Evaluation.flat()`) and a fuse run's (`FuseResult.metrics`).

The evaluator's names are literal tables below, the producer (`Evaluation.flat`) fills them in this
order. The only names built from pieces are those with a parameter in them: the relative errors of a
sub-trajectory length (`re_<len>m_` + a RELATIVE_NAMES suffix) and a fuse run's per-stream metrics
(`fused_` / `baseline_` + an evaluator name, see `stream_metric`). The headline names that readers use
(the fuse summary, the sweep's tables) are literal constants here too. Kept free of imports: the CLI
reads it at start-up.
"""

from __future__ import annotations

from collections.abc import Iterable

# ------------------------------------------------------------------------------------------ the evaluator

ASSOCIATION_NAMES = ("assoc_num_gt", "assoc_num_est", "assoc_num_matched")
ALIGNMENT_NAMES = ("align_scale", "align_yaw_deg", "align_tx", "align_ty", "align_tz")
ATE_NUM_SAMPLES = "ate_num_samples"
# AbsoluteErrors.stats key -> its names, one per statistic in STAT_ORDER
STAT_ORDER = ("rmse", "mean", "median", "std", "min", "max")
ATE_NAMES: dict[str, tuple[str, ...]] = {
    "trans": (
        "ate_trans_rmse", "ate_trans_mean", "ate_trans_median", "ate_trans_std", "ate_trans_min", "ate_trans_max",
    ),
    "rot": (
        "ate_rot_rmse_deg", "ate_rot_mean_deg", "ate_rot_median_deg", "ate_rot_std_deg", "ate_rot_min_deg",
        "ate_rot_max_deg",
    ),
    "yaw": (
        "ate_yaw_rmse_deg", "ate_yaw_mean_deg", "ate_yaw_median_deg", "ate_yaw_std_deg", "ate_yaw_min_deg",
        "ate_yaw_max_deg",
    ),
    "roll": (
        "ate_roll_rmse_deg", "ate_roll_mean_deg", "ate_roll_median_deg", "ate_roll_std_deg", "ate_roll_min_deg",
        "ate_roll_max_deg",
    ),
    "pitch": (
        "ate_pitch_rmse_deg", "ate_pitch_mean_deg", "ate_pitch_median_deg", "ate_pitch_std_deg",
        "ate_pitch_min_deg", "ate_pitch_max_deg",
    ),
    "x": ("ate_x_rmse", "ate_x_mean", "ate_x_median", "ate_x_std", "ate_x_min", "ate_x_max"),
    "y": ("ate_y_rmse", "ate_y_mean", "ate_y_median", "ate_y_std", "ate_y_min", "ate_y_max"),
    "z": ("ate_z_rmse", "ate_z_mean", "ate_z_median", "ate_z_std", "ate_z_min", "ate_z_max"),
    "scale": (
        "ate_scale_rmse_perc", "ate_scale_mean_perc", "ate_scale_median_perc", "ate_scale_std_perc",
        "ate_scale_min_perc", "ate_scale_max_perc",
    ),
}  # fmt: skip
# RelativeErrors.stats key -> the suffixes after `re_<len>m_`, one per statistic in STAT_ORDER
RELATIVE_NUM_SAMPLES = "num_samples"
RELATIVE_NAMES: dict[str, tuple[str, ...]] = {
    "trans": ("trans_rmse", "trans_mean", "trans_median", "trans_std", "trans_min", "trans_max"),
    "trans_perc": (
        "trans_perc_rmse", "trans_perc_mean", "trans_perc_median", "trans_perc_std", "trans_perc_min",
        "trans_perc_max",
    ),
    "rot": ("rot_rmse_deg", "rot_mean_deg", "rot_median_deg", "rot_std_deg", "rot_min_deg", "rot_max_deg"),
    "yaw": ("yaw_rmse_deg", "yaw_mean_deg", "yaw_median_deg", "yaw_std_deg", "yaw_min_deg", "yaw_max_deg"),
    "gravity": (
        "gravity_rmse_deg", "gravity_mean_deg", "gravity_median_deg", "gravity_std_deg", "gravity_min_deg",
        "gravity_max_deg",
    ),
    "rot_deg_per_m": (
        "rot_per_m_rmse_deg", "rot_per_m_mean_deg", "rot_per_m_median_deg", "rot_per_m_std_deg",
        "rot_per_m_min_deg", "rot_per_m_max_deg",
    ),
}  # fmt: skip
NEES_NAMES = (
    "nees_pos_mean", "nees_pos_lo", "nees_pos_hi", "nees_pos_within95",
    "nees_pose_mean", "nees_pose_lo", "nees_pose_hi", "nees_pose_within95", "nees_num_samples",
)  # fmt: skip


def length_key(length_m: float) -> str:
    """`re_<len>m` prefix: 10 -> re_10m, 12.5 -> re_12.5m."""
    s = f"{float(length_m):.6f}".rstrip("0").rstrip(".")
    return f"re_{s}m"


def relative_names(length_m: float) -> tuple[str, ...]:
    """The relative-error names of one sub-trajectory length, in `Evaluation.flat()` order."""
    key = length_key(length_m)
    suffixes = (RELATIVE_NUM_SAMPLES, *(n for names in RELATIVE_NAMES.values() for n in names))
    return tuple(f"{key}_{s}" for s in suffixes)


def evaluation_names(lengths_m: Iterable[float] = (), nees: bool = False) -> tuple[str, ...]:
    """Every name `Evaluation.flat()` gives, in its order, for these relative lengths (with NEES or not)."""
    names = [*ASSOCIATION_NAMES, *ALIGNMENT_NAMES, ATE_NUM_SAMPLES, *(n for t in ATE_NAMES.values() for n in t)]
    for length in lengths_m:
        names += relative_names(length)
    return (*names, *(NEES_NAMES if nees else ()))


# ------------------------------------------------------------------------------------------- a fuse run

# metric prefix -> the evaluated stream of FuseResult.streams
STREAM_PREFIXES = {"fused": "follower/node2", "baseline": "follower/baseline"}
FUSED_ATE_TRANS_RMSE = "fused_ate_trans_rmse"
BASELINE_ATE_TRANS_RMSE = "baseline_ate_trans_rmse"
FUSED_ATE_ROT_RMSE_DEG = "fused_ate_rot_rmse_deg"
BASELINE_ATE_ROT_RMSE_DEG = "baseline_ate_rot_rmse_deg"
FUSED_ATE_YAW_RMSE_DEG = "fused_ate_yaw_rmse_deg"
BASELINE_ATE_YAW_RMSE_DEG = "baseline_ate_yaw_rmse_deg"
RAW_COUNT = "raw_count"
# with perception enabled only
PERCEPTION_COUNT_NAMES = (
    "perception_candidates", "perception_unpaired", "perception_out_of_range", "perception_out_of_fov",
    "perception_outliers", "perceived_count", "perceived_fused", "perceived_gated", "raw_gated",
    "baseline_raw_gated",
)  # fmt: skip
# with perception from LiDAR or a topic (perception.source = "lidar" | "topic"): the simulator's own counts
# (candidates, unpaired, out of range / view, outliers) do not exist, the fusion's do
SIMULATED_COUNT_NAMES = PERCEPTION_COUNT_NAMES[:5]  # the simulator's own counts
PERCEIVED_COUNT_NAMES = PERCEPTION_COUNT_NAMES[5:]  # the fusion's, for any perception source
# with perception.source = "lidar": what detection made of the follower's revolutions (toolkit.perceive.lidar);
# wrong / missed / visible and the relative-pose NEES and RMSE (x, y, yaw against the ground truth) need truth
DETECTION_NAMES = (
    "detection_revolutions", "detection_associated", "detection_wrong", "detection_missed", "detection_ambiguous",
    "detection_empty", "detection_visible", "detection_rel_nees_mean", "detection_rel_rmse_xy_m",
)  # fmt: skip
DURATION_S = "duration_s"
# each stream's error in the map frame (no alignment) beside the aligned metrics: relative raw-pose fusion
# inherits the first noisy raw pose as a constant offset that alignment removes, and the NEES shows whether
# the covariance covers it; `map_` + an evaluator name
MAP_FRAME_ATE_NAMES = ("map_ate_trans_rmse", "map_ate_trans_mean", "map_ate_yaw_rmse_deg")
MAP_FRAME_NEES_NAMES = ("map_nees_pos_mean", "map_nees_pose_mean")
FUSED_NEES_POS_MEAN = "fused_nees_pos_mean"
FUSED_MAP_ATE_TRANS_RMSE = "fused_map_ate_trans_rmse"
# the smoother (toolkit.smooth, [smoother] enabled): its stream's evaluator metrics, then how its solve went
SMOOTHER_PREFIX = "smoother"
SMOOTHER_STREAM = "follower/smoother"
SMOOTHER_ATE_TRANS_RMSE = "smoother_ate_trans_rmse"
SMOOTHER_ATE_YAW_RMSE_DEG = "smoother_ate_yaw_rmse_deg"
FUSED_OVER_SMOOTHER_ATE_TRANS_RMSE = "fused_over_smoother_ate_trans_rmse"  # what filtering costs (>= 1 expected)
SMOOTHER_RUN_NAMES = (
    "smoother_converged", "smoother_iterations", "smoother_initial_error", "smoother_final_error",
    "smoother_num_factors", "smoother_num_measurements", "smoother_wall_s", FUSED_OVER_SMOOTHER_ATE_TRANS_RMSE,
)  # fmt: skip
# prefix -> stream of the metrics that are there only when the stage that makes the stream runs
OPTIONAL_STREAM_PREFIXES = {SMOOTHER_PREFIX: SMOOTHER_STREAM}


def stream_metric(prefix: str, name: str) -> str:
    """A fuse run's name of one evaluator metric of one stream: ("fused", "ate_trans_rmse") -> fused_ate_trans_rmse."""
    return f"{prefix}_{name}"


def baseline_of(metric: str) -> str | None:
    """The baseline's counterpart of a fused metric (fused_X -> baseline_X); None for any other name."""
    head = "fused_"
    return stream_metric("baseline", metric[len(head) :]) if metric.startswith(head) else None


def perception_count_names(perception: bool = True, source: str = "simulated") -> tuple[str, ...]:
    """The count metrics of a run's perception (none without it), by perception.source."""
    if not perception:
        return ()
    if source == "simulated":
        return PERCEPTION_COUNT_NAMES
    return (*PERCEIVED_COUNT_NAMES, *(DETECTION_NAMES if source == "lidar" else ()))


def fuse_metric_names(
    lengths_m: Iterable[float] = (),
    perception: bool = True,
    nees: bool = True,
    smoother: bool = False,
    source: str = "simulated",
) -> tuple[str, ...]:
    """Every name of a fuse run's metrics, in `FuseResult.metrics` order (`source`: perception.source)."""
    map_frame = (*MAP_FRAME_ATE_NAMES, *(MAP_FRAME_NEES_NAMES if nees else ()))
    per_stream = (*evaluation_names(tuple(lengths_m), nees), *map_frame)
    prefixes = [*STREAM_PREFIXES, *((SMOOTHER_PREFIX,) if smoother else ())]
    names = [stream_metric(prefix, n) for prefix in prefixes for n in per_stream]
    counts = (RAW_COUNT, *perception_count_names(perception, source))
    return (*names, *counts, *(SMOOTHER_RUN_NAMES if smoother else ()), DURATION_S)


def is_fuse_metric(name: str) -> bool:
    """Whether `name` is one of a fuse run's metrics, for any sub-trajectory length (re_<len>m_...)."""
    if name in fuse_metric_names((), perception=True, nees=True, smoother=True) or name in DETECTION_NAMES:
        return True
    rel = relative_names(1.0)
    head = rel[0][: -len(RELATIVE_NUM_SAMPLES)]  # "re_1m_"
    suffixes = {r[len(head) :] for r in rel}
    for prefix in (*STREAM_PREFIXES, SMOOTHER_PREFIX):
        start = f"{prefix}_re_"
        if name.startswith(start):
            length, sep, suffix = name[len(start) :].partition("m_")
            try:
                ok = sep and float(length) > 0
            except ValueError:
                ok = False
            return bool(ok) and suffix in suffixes
    return False
