"""The `toolkit localize` application: an offline robot_localization EKF node over a ROS 1 bag or an MCAP."""

from toolkit.localize.run import LocalizeSummary, localize
from toolkit.localize.tf_arg import parse_tf_arg

__all__ = ["LocalizeSummary", "localize", "parse_tf_arg"]
