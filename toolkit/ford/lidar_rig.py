"""The four roof HDL-32Es of a Ford vehicle: names, topics, frames, file names and mounting (extrinsics).

Ford publishes per-sensor extrinsics but the synthetic rig is ours: a roof rack 0.37 m above the
Fusion's roof (sensor centres 1.85 m above the road), two sensors at the front corners and two at the
rear corners, each rolled 10 deg outward (its outer side looks down, covering the ground beside the car)
and the front pair pitched 4 deg nose-down. Positions are in the FRD body frame (origin at the rear axle
centre, 0.30 m above the road); the lidar frames are the sensors' own (x forward at azimuth 0, y left,
z up along the spin axis), so body <- lidar carries the FRD <- FLU flip (180 deg about x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from toolkit.errors import ConfigError
from toolkit.ford.schema import BODY_FRAME
from toolkit.geometry import quat_from_rpy, quat_multiply
from toolkit.lidar.extrinsics import Extrinsics

COLORS: tuple[str, ...] = ("red", "blue", "green", "yellow")
CALIBRATION_FILE = "calibration_hdl32e.yaml"
BODY_ORIGIN_ABOVE_ROAD_M = 0.30  # rear axle centre
# the vehicle body (a Ford Fusion) in the FRD body frame: length x width x height, rear bumper x
VEHICLE_SIZE_M = (4.87, 1.85, 1.48)
REAR_BUMPER_X_M = -1.00
_Q_FRD_FLU = np.array([1.0, 0.0, 0.0, 0.0])  # 180 deg about x


@dataclass(frozen=True)
class LidarMount:
    """One roof sensor: colour, position in the FRD body frame, tilt (FLU roll, pitch, yaw, deg)."""

    color: str
    translation_frd_m: tuple[float, float, float]
    tilt_rpy_deg: tuple[float, float, float]

    @property
    def topic(self) -> str:
        return f"/lidar_{self.color}_scan"

    @property
    def frame(self) -> str:
        return f"lidar_{self.color}"

    @property
    def extrinsics_file(self) -> str:
        return f"extrinsics_lidar_{self.color}.yaml"

    def extrinsics(self) -> Extrinsics:
        """body (FRD) <- lidar_<color>."""
        r, p, y = (math.radians(a) for a in self.tilt_rpy_deg)
        q = quat_multiply(_Q_FRD_FLU, quat_from_rpy(r, p, y))
        return Extrinsics(BODY_FRAME, self.frame, np.array(self.translation_frd_m, dtype=np.float64), q)


_H = -(1.85 - BODY_ORIGIN_ABOVE_ROAD_M)  # sensor centre height in FRD z: -1.55
MOUNTS: dict[str, LidarMount] = {
    "red": LidarMount("red", (1.45, -0.55, _H), (10.0, 4.0, 0.0)),  # front left
    "blue": LidarMount("blue", (1.45, 0.55, _H), (-10.0, 4.0, 0.0)),  # front right
    "green": LidarMount("green", (0.05, -0.55, _H), (10.0, 0.0, 0.0)),  # rear left
    "yellow": LidarMount("yellow", (0.05, 0.55, _H), (-10.0, 0.0, 0.0)),  # rear right
}


def parse_lidar_arg(value: str | None, what: str = "--lidar") -> tuple[str, ...]:
    """'red,blue' | 'all' | 'none' (or empty) -> the colours, in COLORS order; `what` names the option in errors."""
    text = (value or "none").strip().lower()
    if text == "none" or not text:
        return ()
    if text == "all":
        return COLORS
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in COLORS]
    if bad:
        raise ConfigError(f"{what}: unknown sensor {bad[0]!r}; use a comma list of {', '.join(COLORS)}, all or none")
    return tuple(c for c in COLORS if c in names)
