"""LiDAR perception of the lead vehicle, the one function `toolkit fuse` (perception.source = "lidar") and
`toolkit detect` call: the follower's revolutions (perceive.revolutions, the chosen sensors merged in the body
frame) -> boxes (toolkit.detect.revolution) -> association with the V2V-predicted smart vehicle (toolkit.detect.run)
-> the follower's perceived world pose T_W^C with covariance, and, where the ground truth is given, the score
(toolkit.evaluate.detection) per range bin.

Stamps: a detection is stamped when the lead vehicle's points were seen (the mean firing time of the associated
box's points, at which the fit places its pose: Boxes.t_s), not at the revolution's stamp: a revolution lasts
100 ms (and the merged sensors' are offset by up to one more), in which the smart vehicle moves ~1.5 m at 15 m/s.
The smart pose composed with it is the V2V prediction at that time.

Truth (when `smart_truth` and `follower_truth` are given): the lead's relative pose is T_C^S from the two
ground-truth body origins at the detection's stamp (at the revolution's middle where nothing was associated);
the lead is `visible` in a revolution when at least `visible_min_points` of its points lie inside the lead's
true box (the vehicle model's footprint, `visible_margin_m` larger, above the lowest of them by
`visible_above_ground_m`: no road points).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from toolkit import geometry as geo
from toolkit.detect.associate import AMBIGUOUS, ASSOCIATED, AssociateParams
from toolkit.detect.boxfit import Boxes
from toolkit.detect.params import DetectParams, VehicleModel
from toolkit.detect.revolution import detect_revolution
from toolkit.detect.run import SequenceAssociator
from toolkit.detect.v2v import V2VParams, receive
from toolkit.errors import InputError
from toolkit.evaluate.detection import DetectionBin, nees3, score_detections
from toolkit.evaluate.metric_names import DETECTION_NAMES
from toolkit.model import DetectionSeries
from toolkit.perceive.revolutions import (
    Revolution,
    iter_sensor_revolutions,
    lidar_topics,
    mcap_channels,
    merge_revolutions,
    recut_revolutions,
    select_sensors,
    single_revolutions,
)
from toolkit.sim.pairing import interpolate_at
from toolkit.trajectory import Trajectory

HALF_REVOLUTION_NS = 50_000_000
VISIBLE_GROUP = 16  # revolutions held for one truth interpolation of the visibility test


@dataclass(frozen=True)
class LidarPerceptionSettings:
    """Which sensors, the detector, the V2V link, the association and the scoring."""

    sensors: tuple[str, ...] = ()  # the follower's LiDARs by colour ("red", ...); (): all it has
    merge: str = "rig"  # "rig": the sensors' revolutions merged per rig revolution (~10 Hz); "sensor": each alone
    detect: DetectParams = field(default_factory=DetectParams)
    v2v: V2VParams = field(default_factory=V2VParams)
    associate: AssociateParams = field(default_factory=AssociateParams)
    z_sigma_m: float = 0.05  # std of the lead's body origin height over the road under its box
    range_bins_m: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 50.0, 80.0, 130.0)
    wrong_m: float = 2.0  # an association farther than this from the lead's true body origin is wrong
    visible_min_points: int = 10
    visible_margin_m: float = 0.2
    visible_above_ground_m: float = 0.3


@dataclass(frozen=True)
class LidarPerception:
    """What LiDAR perception made of a window: the perceived poses, every revolution's outcome, and the counts."""

    perceived: Trajectory  # T_W^C with (N, 6, 6) covariance, stamped when the lead's points were seen
    series: DetectionSeries  # per revolution (for the recorders and `toolkit detect`)
    bins: list[DetectionBin]  # per range bin against the ground truth; [] without it
    sensors: tuple[str, ...]  # the frames read, e.g. ("lidar_red", "lidar_blue")
    observed_t_ns: np.ndarray  # (R,) when each revolution's associated box was seen (revolution middle otherwise)
    n_revolutions: int
    n_associated: int
    n_ambiguous: int
    n_empty: int  # sensor revolutions (messages) without a point: a miss where they leave the lead unseen
    n_points: int
    n_wrong: int = 0  # with truth only
    n_missed: int = 0  # with truth only: visible, not associated
    n_visible: int = 0
    rel_nees_mean: float = float("nan")  # (x, y, yaw) NEES of the right associations against truth
    rel_rmse_xy_m: float = float("nan")
    seconds: float = 0.0

    def counts(self) -> dict[str, float]:
        """The counts a fuse run reports, toolkit.evaluate.metric_names.DETECTION_NAMES: `detection_<x>` is the
        field `n_<x>`, or `rel_<x>` itself."""
        keys = (name.removeprefix("detection_") for name in DETECTION_NAMES)
        return {f"detection_{k}": float(getattr(self, k if k.startswith("rel_") else f"n_{k}")) for k in keys}


def no_lidar_message(path: Path | str, follower_vehicle: int, channels: dict[str, str]) -> str:
    """The one-line error of an input without the follower's LiDAR, naming the topics it has."""
    mine = sorted(t for t in channels if t.startswith(f"/v{follower_vehicle}/"))
    have = ", ".join(mine) if mine else f"none of V{follower_vehicle} (topics: {', '.join(sorted(channels)) or 'none'})"
    return (
        f"{path}: no LiDAR of the follower V{follower_vehicle} (PointCloud2 or VelodyneScan topics); its topics: "
        f"{have}; synthesize with `toolkit synth --lidar ...` and convert, or use perception.source=simulated"
    )


def lidar_perception(
    mcap: Path | str,
    smart_vehicle: int,
    follower_vehicle: int,
    follower_estimate: Trajectory,
    smart_broadcast: Trajectory,
    t0_ns: int,
    t1_ns: int,
    settings: LidarPerceptionSettings,
    rng: np.random.Generator,
    smart_truth: Trajectory | None = None,
    follower_truth: Trajectory | None = None,
    calibration_dir: Path | str | None = None,
    progress: Callable[[float], None] | None = None,
) -> LidarPerception:
    """Detect, associate and perceive over the follower's revolutions stamped in [t0_ns, t1_ns] (module docstring).

    `follower_estimate`: the follower's own estimate the V2V prediction starts from (with covariance; fuse gives
    its baseline). `smart_broadcast`: the smart vehicle's poses it broadcasts (ground truth or its raw pose, with
    or without covariance), received through the V2V link of `settings.v2v` (losses drawn from `rng`).
    `progress`: called with the fraction of the window done. InputError: no LiDAR of the follower, an unknown
    sensor, missing extrinsics."""
    start = time.perf_counter()
    channels = mcap_channels(mcap)
    topics = lidar_topics(channels, follower_vehicle)
    if not topics:
        raise InputError(no_lidar_message(mcap, follower_vehicle, channels))
    select_sensors(topics, settings.sensors)  # an unknown sensor: the error before any reading
    v2v = receive(smart_broadcast, settings.v2v, rng)
    run = SequenceAssociator(follower_estimate, v2v, settings.v2v, settings.associate, settings.z_sigma_m)
    truth = smart_truth is not None and follower_truth is not None
    observed: list[int] = []
    visible: list[bool] = []
    truth_parts: list[np.ndarray] = []  # the truth's relative pose at each observation, in _visible_many's groups
    pending: list[tuple[Revolution, int]] = []
    n_points = 0
    frames: set[str] = set()
    empty = [0]

    def counted(revs):
        for r in revs:
            empty[0] += len(r.xyz_m) == 0
            yield r

    revs = iter_sensor_revolutions(mcap, follower_vehicle, t0_ns, t1_ns, settings.sensors, 1, calibration_dir)
    recut = recut_revolutions(counted(revs), joined=False)  # joined by the merge: the points copied once
    rig = merge_revolutions(recut) if settings.merge == "rig" else single_revolutions(recut)
    for rev in rig:
        frames.update(rev.frames)
        n_points += len(rev)
        # each point's firing time: the fit undoes the lead's motion across the revolution (the four sensors fire
        # ~55 ms apart), and a box's pose holds at its points' mean firing time (Boxes.t_s)
        a = run.step(rev.t_ns, lambda prior, rev=rev: detect_revolution(rev.xyz_m, settings.detect, prior, rev.t_rel_s))
        boxes = run.rows[-1][8]
        t_obs = rev.t_ns + HALF_REVOLUTION_NS
        if a.status == ASSOCIATED:
            t_obs = rev.t_ns + round(float(boxes.t_s[a.index]) * 1e9)
        observed.append(t_obs)
        if truth:  # tested in groups: one truth interpolation for VISIBLE_GROUP revolutions
            pending.append((rev, t_obs))
            if len(pending) == VISIBLE_GROUP:
                _visible_many(pending, smart_truth, follower_truth, settings, visible, truth_parts)
                pending = []
        if progress is not None and t1_ns > t0_ns:
            progress(min(1.0, (rev.t_ns - t0_ns) / (t1_ns - t0_ns)))
    if pending:
        _visible_many(pending, smart_truth, follower_truth, settings, visible, truth_parts)
    t_obs_arr = np.array(observed, dtype=np.int64)
    seq = run.result(t_obs_arr)
    n = len(seq.t_ns)
    truth_rel = np.full((n, 3), np.nan)
    vis = np.ones(n, dtype=bool)
    bins: list[DetectionBin] = []
    extra: dict[str, float] = {}
    if truth and n:
        truth_rel = np.concatenate(truth_parts)
        vis = np.array(visible, dtype=bool) & np.isfinite(truth_rel[:, 0])
        known = np.isfinite(truth_rel[:, 0])
        assoc = seq.associated & known
        est = np.where(seq.associated[:, None], seq.rel, 0.0)
        cov = np.where(seq.associated[:, None, None], seq.rel_cov, np.eye(3))
        tr = np.where(known[:, None], truth_rel, 0.0)
        edges = np.asarray(settings.range_bins_m, dtype=np.float64)
        bins = score_detections(tr, vis, assoc, est, cov, edges, settings.wrong_m)
        err = est - tr
        dist = np.hypot(err[:, 0], err[:, 1])
        right = assoc & (dist <= settings.wrong_m)
        nees = nees3(err[right], cov[right])
        extra = dict(
            n_wrong=int((assoc & (dist > settings.wrong_m)).sum()),
            n_missed=int((vis & ~seq.associated).sum()),
            n_visible=int(vis.sum()),
            rel_nees_mean=float(np.nanmean(nees)) if right.any() else float("nan"),
            rel_rmse_xy_m=float(np.sqrt(np.mean(dist[right] ** 2))) if right.any() else float("nan"),
        )
    series = detection_series(seq, truth_rel, vis, settings)
    return LidarPerception(
        perceived=seq.perceived,
        series=series,
        bins=bins,
        sensors=tuple(sorted(frames)),
        observed_t_ns=t_obs_arr,
        n_revolutions=n,
        n_associated=int(seq.associated.sum()),
        n_ambiguous=int((seq.status == AMBIGUOUS).sum()),
        n_empty=empty[0],
        n_points=n_points,
        seconds=time.perf_counter() - start,
        **extra,
    )


def detection_series(seq, truth_rel: np.ndarray, visible: np.ndarray, settings: LidarPerceptionSettings):
    """The recorders' DetectionSeries of a SequenceResult (boxes flattened; sizes from the seen extents and the
    model's height)."""
    h = settings.detect.vehicle.height_m
    boxes: list[Boxes] = seq.boxes

    def cat(name: str, width: int) -> np.ndarray:
        return np.concatenate([getattr(b, name).reshape(-1, width) for b in boxes] or [np.zeros((0, width))])

    top, yaw = cat("top_z_m", 1), cat("yaw_rad", 1)[:, 0]
    center = np.column_stack([cat("center_xy", 2), top - h / 2])
    size = np.column_stack([cat("extent_m", 2), np.full(len(top), h)])
    return DetectionSeries(
        t_ns=seq.t_ns,
        status=seq.status,
        counts=seq.n_boxes,
        associated_box=seq.index,
        rel=seq.rel,
        rel_cov=seq.rel_cov,
        predicted=seq.predicted,
        predicted_cov=seq.predicted_cov,
        truth_rel=truth_rel,
        visible=visible,
        box_center_m=center,
        box_size_m=size,
        box_yaw_rad=yaw,
        gate_d2=settings.associate.gate_d2,
    )


def true_relative(smart_truth: Trajectory, follower_truth: Trajectory, t_ns: np.ndarray) -> np.ndarray:
    """(N, 3) the smart vehicle's body origin (x, y, yaw) in the follower's body frame from the two ground truths
    interpolated at `t_ns` (NaN where either has no pose within 0.1 s)."""
    out = np.full((len(t_ns), 3), np.nan)
    s = interpolate_at(smart_truth, t_ns, 100_000_000)
    f = interpolate_at(follower_truth, t_ns, 100_000_000)
    both = np.intersect1d(s.query_idx, f.query_idx)
    if len(both) == 0:
        return out
    si, fi = np.searchsorted(s.query_idx, both), np.searchsorted(f.query_idx, both)
    p, q = geo.relative(f.p[fi], f.q[fi], s.p[si], s.q[si])  # T_C^S = (T_W^C)^-1 T_W^S
    out[both] = np.column_stack([p[:, 0], p[:, 1], geo.yaw_from_quat(q)])
    return out


def _in_box(xy: np.ndarray, origin: np.ndarray, yaw: float, v: VehicleModel, margin_m: float) -> np.ndarray:
    """Points (N, 2) inside the vehicle model's footprint at a body origin (x, y) and heading, `margin_m` larger."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - origin[:2]
    u = d[:, 0] * c + d[:, 1] * s - v.box_center_m[0]
    w = -d[:, 0] * s + d[:, 1] * c - v.box_center_m[1]
    return (np.abs(u) <= v.length_m / 2 + margin_m) & (np.abs(w) <= v.width_m / 2 + margin_m)


def _visible_many(
    group: list[tuple[Revolution, int]],
    smart_truth: Trajectory,
    follower_truth: Trajectory,
    s: LidarPerceptionSettings,
    visible: list[bool],
    truth_parts: list[np.ndarray],
) -> None:
    """Whether enough of each revolution's points lie in the lead vehicle's true box at its time (module
    docstring), for (revolution, t_ns) pairs, appended to `visible`; the truth, interpolated once for all of
    them, appended to `truth_parts` (the scoring uses it again)."""
    rels = true_relative(smart_truth, follower_truth, np.array([t for _r, t in group], dtype=np.int64))
    visible += [_visible(rev, rel, s) for (rev, _t), rel in zip(group, rels, strict=True)]
    truth_parts.append(rels)


def _visible(rev: Revolution, rel: np.ndarray, s: LidarPerceptionSettings) -> bool:
    """Whether enough of the revolution's points lie in the lead's true box at relative pose `rel` (x, y, yaw)."""
    if len(rev) == 0 or not np.isfinite(rel[0]):
        return False
    v = s.detect.vehicle
    # only the points near the box are tested: within its farthest corner's distance (+1 cm) in x and in y
    reach = np.hypot(abs(v.box_center_m[0]) + v.length_m / 2, abs(v.box_center_m[1]) + v.width_m / 2)
    near = _near(rev.xyz_m, np.float32(rel[0]), np.float32(rel[1]), np.float32(reach + s.visible_margin_m + 0.01))
    inside = _in_box(rev.xyz_m[near, :2].astype(np.float64), rel, float(rel[2]), v, s.visible_margin_m)
    if inside.sum() < s.visible_min_points:
        return False
    z = rev.xyz_m[near[inside], 2]
    return int((z > z.min() + s.visible_above_ground_m).sum()) >= s.visible_min_points


@numba.njit(cache=True, nogil=True)
def _near(xyz, x0, y0, reach):  # pragma: no cover - compiled
    """Indices of the points within `reach` of (x0, y0) in x and in y."""
    out = np.empty(xyz.shape[0], np.int64)
    m = 0
    for i in range(xyz.shape[0]):
        if abs(xyz[i, 0] - x0) <= reach and abs(xyz[i, 1] - y0) <= reach:
            out[m] = i
            m += 1
    return out[:m]
