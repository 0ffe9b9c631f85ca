"""A sequence of revolutions: detect, predict the smart vehicle from the follower's estimate and the V2V link,
associate and track, and turn the associated relative poses into the follower's perceived world poses."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.detect import se2
from toolkit.detect.associate import ASSOCIATED, AssociateParams, Association, Tracker
from toolkit.detect.boxfit import Boxes
from toolkit.detect.params import DetectParams
from toolkit.detect.perceived import perceived_poses
from toolkit.detect.revolution import detect_revolution
from toolkit.detect.v2v import V2VParams, V2VStream, last_height, predict
from toolkit.geometry import quat_from_yaw
from toolkit.sim.pairing import interpolate_at, nearest_pairs
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class SequenceResult:
    """Per revolution (N rows): what association made of it; and the perceived poses of the associated ones."""

    t_ns: np.ndarray  # (N,)
    status: np.ndarray  # (N,) int8 associate.ASSOCIATED, ...
    index: np.ndarray  # (N,) the associated box, -1 otherwise
    n_boxes: np.ndarray  # (N,)
    rel: np.ndarray  # (N, 3) the smart vehicle's (x, y, yaw) in the follower's frame, NaN where not associated
    rel_cov: np.ndarray  # (N, 3, 3)
    predicted: np.ndarray  # (N, 3) the V2V prediction of it, NaN where none
    predicted_cov: np.ndarray  # (N, 3, 3)
    boxes: list[Boxes]
    perceived: Trajectory  # T_W^C at the associated revolutions, with covariance

    @property
    def associated(self) -> np.ndarray:
        return self.status == ASSOCIATED


def _nearest_sample(est: Trajectory, t_ns: np.ndarray) -> np.ndarray:
    """(N,) index of the estimate's sample nearest each stamp (its covariance is the one that holds there)."""
    return nearest_pairs(t_ns, est.t_ns, np.iinfo(np.int64).max).ref_idx


def _follower_at(est: Trajectory, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ok, pose (N, 3), cov (N, 3, 3)) of the follower's estimate at `t_ns`: interpolated pose (within 0.2 s
    of a sample), the nearest sample's covariance."""
    it = interpolate_at(est, t_ns, 200_000_000)
    ok = np.zeros(len(t_ns), dtype=bool)
    ok[it.query_idx] = True
    pose = np.full((len(t_ns), 3), np.nan)
    pose[it.query_idx] = se2.pose2_of(it.p, it.q)
    cov = se2.xy_yaw_block(est.cov[_nearest_sample(est, t_ns)]) if est.cov is not None else np.zeros((len(t_ns), 3, 3))
    return ok, pose, cov


def _tilt_at(est: Trajectory, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) roll, pitch, (N, 2) their variances) of the follower's estimate at `t_ns` (level, variance 0
    where it has no pose within 0.2 s); the nearest sample's covariance."""
    it = interpolate_at(est, t_ns, 200_000_000)
    tilt = np.zeros((len(t_ns), 2))
    tilt[it.query_idx] = geo.rpy_from_quat(it.q)[:, :2]
    var = np.zeros((len(t_ns), 2))
    if est.cov is not None and len(it.query_idx):
        j = _nearest_sample(est, t_ns[it.query_idx])
        var[it.query_idx] = est.cov[j][:, [3, 4], [3, 4]]
    return tilt, var


class SequenceAssociator:
    """Association revolution after revolution, streaming (one revolution's points in memory at a time): `step`
    per revolution, `result` at the end. `associate_sequence` is this over a known sequence."""

    def __init__(
        self,
        follower_estimate: Trajectory,
        v2v: V2VStream,
        v2v_params: V2VParams,
        assoc: AssociateParams,
        z_sigma_m: float = 1.0,
    ) -> None:
        self.follower_estimate, self.v2v, self.v2v_params = follower_estimate, v2v, v2v_params
        self.z_sigma_m = z_sigma_m
        self.tracker = Tracker(assoc)
        self.rows: list[tuple] = []  # (t_ns, status, index, rel, rel_cov, rel_z, pred, pred_cov, boxes)

    def step(self, t_ns: int, detect: Callable[[float | None], Boxes]) -> Association:
        """One revolution stamped `t_ns`: predict, detect (`detect(yaw prior or None)` -> its boxes; the V2V
        heading resolves the 180 deg ambiguity), associate."""
        t = np.array([t_ns], dtype=np.int64)
        f_ok, f_pose, f_cov = _follower_at(self.follower_estimate, t)
        s_ok, s_pose, s_cov = predict(self.v2v, t, self.v2v_params)
        v = None
        pred, pred_cov = np.full(3, np.nan), np.full((3, 3), np.nan)
        if f_ok[0] and s_ok[0]:
            r, rc = se2.relative(f_pose, f_cov, s_pose, s_cov)
            pred, pred_cov = r[0], rc[0]
            v = (pred, pred_cov)
        b = detect(self.tracker.yaw_prior(int(t_ns), v))
        a = self.tracker.step(int(t_ns), b, v, s_pose[0, :2] if s_ok[0] else None)
        rel, rel_cov, rel_z = np.full(3, np.nan), np.full((3, 3), np.nan), 0.0
        if a.status == ASSOCIATED:
            rel = np.array([b.origin[a.index, 0], b.origin[a.index, 1], b.yaw_rad[a.index]])
            rel_cov, rel_z = b.cov[a.index], float(b.origin[a.index, 2])
        self.rows.append((int(t_ns), a.status, a.index, rel, rel_cov, rel_z, pred, pred_cov, b))
        return a

    def result(self, observed_t_ns: np.ndarray | None = None) -> SequenceResult:
        """Every revolution's outcome and the perceived poses of the associated ones, stamped `observed_t_ns`
        (N,) when given (when the associated box's points were seen; the smart pose predicted then), else at the
        revolutions' stamps."""
        n = len(self.rows)
        t_ns = np.array([r[0] for r in self.rows], dtype=np.int64)
        status = np.array([r[1] for r in self.rows], dtype=np.int8)
        rel = np.array([r[3] for r in self.rows]).reshape(n, 3)
        rel_cov = np.array([r[4] for r in self.rows]).reshape(n, 3, 3)
        rel_z = np.array([r[5] for r in self.rows], dtype=np.float64)
        t_obs = t_ns if observed_t_ns is None else np.asarray(observed_t_ns, dtype=np.int64)
        s_ok, s_pose, s_cov = predict(self.v2v, t_obs, self.v2v_params)
        m = (status == ASSOCIATED) & s_ok
        smart_cov6 = np.zeros((int(m.sum()), 6, 6))
        smart_cov6[:, [[0], [1], [5]], [[0, 1, 5]]] = s_cov[m]
        smart_p = np.column_stack([s_pose[m, :2], last_height(self.v2v, t_obs[m])])
        perceived = perceived_poses(
            t_obs[m], smart_p, quat_from_yaw(s_pose[m, 2]), smart_cov6, rel[m], rel_z[m], rel_cov[m], self.z_sigma_m,
            follower_tilt=_tilt_at(self.follower_estimate, t_obs[m]),
        )  # fmt: skip
        boxes = [r[8] for r in self.rows]
        return SequenceResult(
            t_ns=t_ns,
            status=status,
            index=np.array([r[2] for r in self.rows], dtype=np.int64),
            n_boxes=np.array([len(b) for b in boxes], dtype=np.int64),
            rel=rel,
            rel_cov=rel_cov,
            predicted=np.array([r[6] for r in self.rows]).reshape(n, 3),
            predicted_cov=np.array([r[7] for r in self.rows]).reshape(n, 3, 3),
            boxes=boxes,
            perceived=perceived,
        )


def associate_sequence(
    t_ns: np.ndarray,
    boxes: Sequence[Boxes],
    follower_estimate: Trajectory,
    v2v: V2VStream,
    v2v_params: V2VParams,
    assoc: AssociateParams,
) -> SequenceResult:
    """Associate revolution after revolution, each revolution's `boxes` given."""
    run = SequenceAssociator(follower_estimate, v2v, v2v_params, assoc)
    for t, b in zip(np.asarray(t_ns, dtype=np.int64), boxes, strict=True):
        run.step(int(t), lambda _prior, b=b: b)
    return run.result()


def detect_sequence(
    revolutions: Iterable[tuple[int, np.ndarray]],
    follower_estimate: Trajectory,
    v2v: V2VStream,
    params: DetectParams,
    v2v_params: V2VParams,
    assoc: AssociateParams,
) -> SequenceResult:
    """The whole module on (t_ns, points (N, 3) in the follower's body frame) revolutions: each detected with
    the V2V heading as its yaw prior (the 180 deg ambiguity resolved)."""
    run = SequenceAssociator(follower_estimate, v2v, v2v_params, assoc)
    for t, xyz in revolutions:
        run.step(int(t), lambda prior, xyz=xyz: detect_revolution(xyz, params, prior))
    return run.result()
