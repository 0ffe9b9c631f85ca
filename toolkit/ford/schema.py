"""What is specific to the Ford Multi-AV Seasonal bags: topics, message types, rates, origin, file names."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

# Map origin of the Ford poses (a local NED linearization around it); no altitude datum is published.
ORIGIN_LAT_DEG = 42.294319
ORIGIN_LON_DEG = -83.223275

WORLD_FRAME = "map"
BODY_FRAME = "body"

# Where the IMU sits in the body (FRD) frame, m.
IMU_LEVER_ARM_FRD_M = (-0.10, 0.02, -0.40)


@dataclass(frozen=True)
class TopicSpec:
    """One topic of a Ford vehicle bag: its ROS 1 type and its nominal rate."""

    topic: str
    msgtype: str
    rate_hz: float


TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("/pose_ground_truth", "geometry_msgs/msg/PoseStamped", 200.0),
    TopicSpec("/pose_raw", "geometry_msgs/msg/PoseStamped", 200.0),
    TopicSpec("/pose_localized", "geometry_msgs/msg/PoseStamped", 20.0),
    TopicSpec("/tf", "tf2_msgs/msg/TFMessage", 200.0),
    TopicSpec("/velocity_raw", "geometry_msgs/msg/Vector3Stamped", 200.0),
    TopicSpec("/imu", "sensor_msgs/msg/Imu", 180.0),
    TopicSpec("/gps", "sensor_msgs/msg/NavSatFix", 180.0),
    TopicSpec("/gps_time", "sensor_msgs/msg/TimeReference", 180.0),
)
TOPIC_TYPES: dict[str, str] = {t.topic: t.msgtype for t in TOPICS}

_FILE_RE = re.compile(r"(?P<date>\d{4}-\d{2}-\d{2})-V(?P<vehicle>\d+)-Log(?P<log>\d+)", re.IGNORECASE)


@dataclass(frozen=True)
class FordLogName:
    """The parts of a Ford file name like `2017-07-24-V2-Log4.bag`."""

    date: str
    vehicle: int
    log: int


def parse_log_name(path: str | Path) -> FordLogName | None:
    """The Ford date, vehicle and log of a file name, or None if it is not named like one."""
    m = _FILE_RE.search(Path(path).name)
    if m is None:
        return None
    return FordLogName(m["date"], int(m["vehicle"]), int(m["log"]))
