"""The perceived poses of perception.source = "lidar" or "topic" (the simulator's are toolkit.sim.perception's).

"lidar" runs the LiDAR perception (toolkit.perceive.lidar) with the follower's own localization as the estimate
that the V2V prediction starts from: an EKF fusing the follower's noisy raw poses absolutely (node 2's settings,
raw_fusion = "absolute", no perception), which is what a follower's own localization stack would publish. It is
causal (each estimate uses only the raw poses up to then) and independent of perception, so the prediction that
gates a detection never contains that detection or any before it (no feedback loop: a wrong association cannot
pull the prediction towards itself). The baseline (relative raw fusion, the paper's) is no such estimate: it
keeps its first raw pose's error for good (2.5 m in Table I's noise), so its honest gate would hold every parked
car near the lead and acquisition would wait for motion; fused absolutely, the same raw poses give ~0.3 m.
"topic" reads perception.topic through the one topic reader.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from toolkit.config import FuseConfig
from toolkit.errors import InputError
from toolkit.ford.sensors import noise_model
from toolkit.fuse.load import FuseInput
from toolkit.fuse.nodes import fused_stream, run_node2
from toolkit.perceive.lidar import LidarPerception, lidar_perception
from toolkit.perceive.settings import lidar_settings
from toolkit.perceive.topic import read_perceived_topic
from toolkit.trajectory import Trajectory


def follower_estimate(
    config: FuseConfig, noisy: Trajectory, noisy_local: Trajectory, p_wl: np.ndarray, q_wl: np.ndarray
) -> Trajectory:
    """The follower's own localization for the V2V prediction: its noisy raw poses fused absolutely by an EKF
    with node 2's settings and no perception (see the module docstring), with the filter's covariance."""
    own = replace(config, node2=replace(config.node2, raw_fusion="absolute"))
    return fused_stream(run_node2(own, noisy, noisy_local, p_wl, q_wl, None, label="own"))


def _with_raw_covariance(raw: Trajectory, vehicle: int) -> Trajectory:
    """The smart vehicle's raw poses with a covariance: their own, or (a Ford /pose_raw carries none) the
    stationary covariance of the synthetic vehicle's raw-pose error (toolkit.ford.sensors.noise_model, calibrated
    to the paper's basic experiment: 0.1 m per horizontal axis), so the V2V prediction and the perceived pose
    claim the smart pose's error instead of none."""
    if raw.cov is not None or len(raw) == 0:
        return raw
    n = noise_model(vehicle)
    var = np.square(n.raw_gm_sigma) + np.square(n.raw_white_sigma)
    return replace(raw, cov=np.broadcast_to(np.diag(var), (len(raw), 6, 6)).copy())


def sourced_perception(
    inp: FuseInput, config: FuseConfig, win, estimate: Trajectory | None, rng: np.random.Generator
) -> tuple[Trajectory, LidarPerception | None]:
    """(perceived T_W^C with covariance, the LiDAR perception or None) of the window `win` (fuse.window)."""
    p = config.perception
    frame, child = win.follower_truth.frame, win.follower_truth.child_frame
    if not inp.mcap:
        raise InputError(f"{inp.source}: perception.source = {p.source!r} reads the input MCAP; give a converted MCAP")
    if p.source == "topic":
        return read_perceived_topic(inp.mcap, p.topic, win.t0_ns, win.t1_ns, frame, child), None
    smart = _with_raw_covariance(win.smart_raw, inp.smart_vehicle) if p.smart_pose == "raw" else win.smart_truth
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
