"""`fuse`: the paper's perception simulator and two-node EKF pipeline, as plain functions over arrays.

`prepare_input` (load both vehicles' ground truth, raw poses and GPS once; a sweep reuses it across cells) ->
`run_fuse` (toolkit.fuse.run) -> `write_outputs` (the .rrd and MCAP recordings); one module per job.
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
