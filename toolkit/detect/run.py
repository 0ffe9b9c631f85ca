"""A sequence of revolutions: detect, predict the smart vehicle from the follower's estimate and the V2V link,
associate and track, and turn the associated relative poses into the follower's perceived world poses."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from toolkit.detect import se2
from toolkit.detect.associate import ASSOCIATED, AssociateParams, Tracker
from toolkit.detect.boxfit import Boxes
from toolkit.detect.params import DetectParams
from toolkit.detect.perceived import perceived_poses
from toolkit.detect.revolution import detect_revolution
from toolkit.detect.v2v import V2VParams, V2VStream, predict
from toolkit.geometry import quat_from_yaw
from toolkit.sim.pairing import interpolate_at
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


def _follower_at(est: Trajectory, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ok, pose (N, 3), cov (N, 3, 3)) of the follower's estimate at `t_ns`: interpolated pose (within 0.2 s
    of a sample), the nearest sample's covariance."""
    it = interpolate_at(est, t_ns, 200_000_000)
    ok = np.zeros(len(t_ns), dtype=bool)
    ok[it.query_idx] = True
    pose = np.full((len(t_ns), 3), np.nan)
    pose[it.query_idx] = se2.pose2_of(it.p, it.q)
    j = np.clip(np.searchsorted(est.t_ns, t_ns), 0, len(est) - 1)
    jm = np.clip(j - 1, 0, None)
    j = np.where(np.abs(est.t_ns[jm] - t_ns) < np.abs(est.t_ns[j] - t_ns), jm, j)
    cov = se2.xy_yaw_block(est.cov[j]) if est.cov is not None else np.zeros((len(t_ns), 3, 3))
    return ok, pose, cov


def associate_sequence(
    t_ns: np.ndarray,
    boxes: Sequence[Boxes] | None,
    follower_estimate: Trajectory,
    v2v: V2VStream,
    v2v_params: V2VParams,
    assoc: AssociateParams,
    detect=None,
    z_sigma_m: float = 1.0,
) -> SequenceResult:
    """Associate revolution after revolution. `boxes`: each revolution's boxes; or None and `detect`, a
    callable (revolution index, yaw prior or None) -> Boxes, so the V2V heading resolves the 180 deg ambiguity."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = len(t_ns)
    f_ok, f_pose, f_cov = _follower_at(follower_estimate, t_ns)
    s_ok, s_pose, s_cov = predict(v2v, t_ns, v2v_params)
    ok = f_ok & s_ok
    pred = np.full((n, 3), np.nan)
    pred_cov = np.full((n, 3, 3), np.nan)
    if ok.any():
        pred[ok], pred_cov[ok] = se2.relative(f_pose[ok], f_cov[ok], s_pose[ok], s_cov[ok])
    tracker = Tracker(assoc)
    status = np.zeros(n, dtype=np.int8)
    index = np.full(n, -1)
    rel = np.full((n, 3), np.nan)
    rel_cov = np.full((n, 3, 3), np.nan)
    rel_z = np.zeros(n)
    all_boxes: list[Boxes] = []
    for i in range(n):
        v = (pred[i], pred_cov[i]) if ok[i] else None
        b = boxes[i] if boxes is not None else detect(i, tracker.yaw_prior(int(t_ns[i]), v))
        all_boxes.append(b)
        a = tracker.step(int(t_ns[i]), b, v)
        status[i], index[i] = a.status, a.index
        if a.status == ASSOCIATED:
            rel[i] = [b.origin[a.index, 0], b.origin[a.index, 1], b.yaw_rad[a.index]]
            rel_cov[i] = b.cov[a.index]
            rel_z[i] = b.origin[a.index, 2]
    m = (status == ASSOCIATED) & s_ok
    smart_cov6 = np.zeros((int(m.sum()), 6, 6))
    smart_cov6[:, [[0], [1], [5]], [[0, 1, 5]]] = s_cov[m]
    smart_p = np.column_stack([s_pose[m, :2], np.zeros(int(m.sum()))])
    perceived = perceived_poses(
        t_ns[m], smart_p, quat_from_yaw(s_pose[m, 2]), smart_cov6, rel[m], rel_z[m], rel_cov[m], z_sigma_m
    )
    return SequenceResult(
        t_ns=t_ns,
        status=status,
        index=index,
        n_boxes=np.array([len(b) for b in all_boxes]),
        rel=rel,
        rel_cov=rel_cov,
        predicted=pred,
        predicted_cov=pred_cov,
        boxes=all_boxes,
        perceived=perceived,
    )


def detect_sequence(
    revolutions: Iterable[tuple[int, np.ndarray]],
    follower_estimate: Trajectory,
    v2v: V2VStream,
    params: DetectParams,
    v2v_params: V2VParams,
    assoc: AssociateParams,
) -> SequenceResult:
    """The whole module on (t_ns, points (N, 3) in the follower's body frame) revolutions."""
    revs = list(revolutions)
    t_ns = np.array([t for t, _ in revs], dtype=np.int64)

    def detect(i: int, prior: float | None) -> Boxes:
        return detect_revolution(revs[i][1], params, prior).boxes

    return associate_sequence(t_ns, None, follower_estimate, v2v, v2v_params, assoc, detect=detect)
