"""`fuse`: the paper's perception simulator and two-node EKF pipeline, as plain functions over arrays.

`prepare_input` (load both vehicles' ground truth, raw poses and GPS once; a sweep reuses it across
cells) -> `run_fuse` (toolkit.fuse.run) -> `write_outputs` (the .rrd and MCAP recordings). One module
per job: progress (the stage callback), load (reading the streams), cache (the default scenario, converted
bags and decoded inputs), prepare (which input), window, frames (map / odom / base_link and the /tf
series), nodes (EKF parameters and threads), metrics, run (the wiring), clouds (the follower's point clouds
for a recording), perception (the perceived poses of perception.source = lidar or topic), outputs (the
recordings).
"""

from toolkit.fuse.cache import default_scenario_mcap
from toolkit.fuse.clouds import add_follower_clouds
from toolkit.fuse.outputs import config_path_for, write_outputs
from toolkit.fuse.prepare import prepare_input
from toolkit.fuse.run import run_fuse, warm_up

__all__ = [
    "add_follower_clouds",
    "config_path_for",
    "default_scenario_mcap",
    "prepare_input",
    "run_fuse",
    "warm_up",
    "write_outputs",
]
