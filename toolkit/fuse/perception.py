"""The perceived poses of perception.source = "lidar" or "topic" (the simulator's are toolkit.sim.perception's).

"lidar" runs the LiDAR perception (toolkit.perceive.lidar) with the baseline as the follower's own estimate
that the V2V prediction starts from: node 2 without perception, which is causal (each estimate uses only the
raw poses up to then) and independent of perception, so the prediction that gates a detection never contains
that detection or any before it (no feedback loop: a wrong association cannot pull the prediction towards
itself). Its map-frame covariance is the honest one (the relatively fused track's anchored covariance), so the
gate is as wide as the estimate's real error. "topic" reads perception.topic through the one topic reader.
"""

from __future__ import annotations

import numpy as np

from toolkit.config import FuseConfig
from toolkit.errors import InputError
from toolkit.fuse.load import FuseInput
from toolkit.fuse.nodes import NodeRun, anchored_track_covariance, fused_stream
from toolkit.perceive.lidar import LidarPerception, lidar_perception
from toolkit.perceive.settings import lidar_settings
from toolkit.perceive.topic import read_perceived_topic
from toolkit.trajectory import Trajectory


def follower_estimate(config: FuseConfig, baseline: NodeRun, noisy: Trajectory) -> Trajectory:
    """The baseline as the V2V prediction's follower estimate, with its honest map-frame covariance."""
    tr = fused_stream(baseline)
    if config.node2.raw_fusion == "relative":
        tr = anchored_track_covariance(tr, noisy.p[0], noisy.cov[0])
    return tr


def sourced_perception(
    inp: FuseInput,
    config: FuseConfig,
    win,
    estimate: Trajectory | None,
    rng: np.random.Generator,
) -> tuple[Trajectory, LidarPerception | None]:
    """(perceived T_W^C with covariance, the LiDAR perception or None) of the window `win` (fuse.window)."""
    p = config.perception
    frame, child = win.follower_truth.frame, win.follower_truth.child_frame
    if not inp.mcap:
        raise InputError(f"{inp.source}: perception.source = {p.source!r} reads the input MCAP; give a converted MCAP")
    if p.source == "topic":
        return read_perceived_topic(inp.mcap, p.topic, win.t0_ns, win.t1_ns, frame, child), None
    smart = win.smart_raw if p.smart_pose == "raw" else win.smart_truth
    out = lidar_perception(
        inp.mcap,
        inp.smart_vehicle,
        inp.follower_vehicle,
        estimate,
        smart,
        win.t0_ns,
        win.t1_ns,
        lidar_settings(config),
        rng,
        smart_truth=win.smart_truth,
        follower_truth=win.follower_truth,
        calibration_dir=inp.calibration_dir or None,
    )
    if len(out.perceived) == 0:
        raise InputError(
            f"{inp.source}: the follower V{inp.follower_vehicle}'s LiDAR never found the smart vehicle "
            f"V{inp.smart_vehicle} ({out.n_revolutions} revolutions of {', '.join(out.sensors) or 'no sensor'}: "
            f"{out.n_ambiguous} ambiguous, {out.n_empty} without points, none associated); check the time window "
            "(a follower standing still next to parked cars is refused) and the [detect] keys"
        )
    perceived = Trajectory(
        out.perceived.t_ns, out.perceived.p, out.perceived.q, out.perceived.cov, frame=frame, child_frame=child
    )
    return perceived, out
