"""Rate decimation exactly like ROS 1 `topic_tools drop IN X Y`: drop X out of every Y messages.

topic_tools counts messages from 0 and forwards those whose count modulo Y is >= X, so
`drop IN n-1 n` (keep 1 of every n) forwards messages n-1, 2n-1, ... (0-based): the last of each
group of n, not the first.
"""

from __future__ import annotations

import numpy as np

from toolkit.errors import ConfigError
from toolkit.trajectory import Trajectory


def drop_mask(n_messages: int, x: int, y: int) -> np.ndarray:
    """(n_messages,) bool: the messages `topic_tools drop X Y` forwards."""
    if y < 1 or x < 0:
        raise ConfigError(f"drop {x} out of every {y}: need X >= 0 and Y >= 1")
    return (np.arange(n_messages) % y) >= x


def keep_every(traj: Trajectory, n: int) -> Trajectory:
    """Keep 1 of every n messages (`topic_tools drop IN n-1 n`); n = 1 keeps everything."""
    if n < 1:
        raise ConfigError(f"keep 1 of every {n}: n must be >= 1")
    if n == 1:
        return traj
    return traj.select(drop_mask(len(traj), n - 1, n))
