"""The frames of a fuse run and the transforms between them.

Frames (paper, "Technical Approach"): the global frame `map` (ENU) holds every pose of the input.
The local (start) frame `odom` is the follower's start pose, known from ground truth (the paper
assumes the map and the start are known), so map -> odom is a static transform. Node 1 fuses the
follower's noisy raw poses expressed in `odom` and estimates odom -> base_link. Node 2 works in
`map`: it fuses the raw poses relatively (robot_localization's `pose0_relative`, their `odom`-frame
values mapped into `map` through the static transform) and the perceived poses absolutely; the
map -> odom transform it implies is map_T_base(node 2) * odom_T_base(node 1)^-1, as
robot_localization's map-frame node publishes it.
"""

from __future__ import annotations

import numpy as np

from toolkit import geometry as geo
from toolkit.sim.pairing import interpolate_poses
from toolkit.trajectory import Trajectory

WORLD_FRAME = "map"
LOCAL_FRAME = "odom"
BODY_FRAME = "base_link"


def start_transform(follower_truth: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """map -> odom: the follower's true start pose (the paper: the map and the start are known)."""
    return follower_truth.p[0].copy(), follower_truth.q[0].copy()


def to_frame(traj: Trajectory, p_wl: np.ndarray, q_wl: np.ndarray, frame: str) -> Trajectory:
    """World poses re-expressed in the frame whose world pose is (p_wl, q_wl)."""
    pi, qi = geo.invert(p_wl, q_wl)
    return traj.transformed(pi, qi, frame=frame)


def map_to_odom_series(node2: Trajectory, node1_odom: Trajectory) -> Trajectory:
    """map -> odom at node 2's stamps: map_T_base(node 2) * odom_T_base(node 1)^-1 (node 1 interpolated)."""
    valid, p1, q1 = interpolate_poses(node1_odom, node2.t_ns)
    pi, qi = geo.invert(p1, q1)
    p, q = geo.compose(node2.p, node2.q, pi, qi)
    return Trajectory(node2.t_ns[valid], p[valid], q[valid], frame=WORLD_FRAME, child_frame=LOCAL_FRAME)


def transform_tree(
    node1_world: Trajectory, node2: Trajectory | None, p_wl: np.ndarray, q_wl: np.ndarray
) -> tuple[Trajectory, ...]:
    """The /tf series of a run: map -> odom implied by node 2 (when it has poses), then odom -> base_link
    (node 1's world poses mapped back through the static map -> odom (p_wl, q_wl))."""
    pi, qi = geo.invert(np.asarray(p_wl, dtype=np.float64), np.asarray(q_wl, dtype=np.float64))
    shape_p, shape_q = node1_world.p.shape, node1_world.q.shape
    p1, q1 = geo.compose(np.broadcast_to(pi, shape_p), np.broadcast_to(qi, shape_q), node1_world.p, node1_world.q)
    odom_base = Trajectory(node1_world.t_ns, p1, q1, frame=LOCAL_FRAME, child_frame=BODY_FRAME)
    if node2 is None or not len(node2):
        return (odom_base,)
    return (map_to_odom_series(node2, odom_base), odom_base)
