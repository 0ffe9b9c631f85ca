"""The ROS 1 (noetic) and ROS 2 (humble) typestores, with the message types rosbags lacks registered.

Registered in both: tf2_msgs/TFMessage (ROS 1 only; humble has it), velodyne_msgs/VelodynePacket and
VelodyneScan (the published definitions: ROS 1 md5s ae4f90a23256f44e82baa08dd45c3456 and
50804fc9533a0e579e6322c04ae70566), and the vision_msgs 3D detection types in their ROS 2 Humble form
(vision_msgs 4.x; registered in the ROS 1 store with the same fields, so a detection array has one shape
in both encodings).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

# tf2_msgs/TFMessage is missing from rosbags' ROS 1 typestore; its definition (md5 94810edda583a504dfda3829e70d7eec).
TFMESSAGE_MSGDEF = "geometry_msgs/TransformStamped[] transforms\n"

# type name -> (ROS 1 definition, ROS 2 definition)
EXTRA_MSGDEFS: dict[str, tuple[str, str]] = {
    "velodyne_msgs/msg/VelodynePacket": (
        "time stamp\nuint8[1206] data\n",
        "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    ),
    "velodyne_msgs/msg/VelodyneScan": (
        "Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
        "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
    ),
    "vision_msgs/msg/ObjectHypothesis": ("string class_id\nfloat64 score\n",) * 2,
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    )
    * 2,
    "vision_msgs/msg/BoundingBox3D": ("geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",) * 2,
    "vision_msgs/msg/Detection3D": (
        "Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\nstring id\n",
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\n"
        "string id\n",
    ),
    "vision_msgs/msg/Detection3DArray": (
        "Header header\nvision_msgs/Detection3D[] detections\n",
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
    ),
}


def _register(store: Any, ros1: bool) -> Any:
    from rosbags.typesys import get_types_from_msg

    if ros1:
        store.register(get_types_from_msg(TFMESSAGE_MSGDEF, "tf2_msgs/msg/TFMessage"))
    for name, defs in EXTRA_MSGDEFS.items():
        if name not in store.fielddefs:
            store.register(get_types_from_msg(defs[0 if ros1 else 1], name))
    return store


def new_ros1_typestore() -> Any:
    """A fresh ROS 1 (noetic) typestore with the extra types (for callers that register their own types)."""
    from rosbags.typesys import Stores, get_typestore

    return _register(get_typestore(Stores.ROS1_NOETIC), ros1=True)


def new_ros2_typestore() -> Any:
    """A fresh ROS 2 (humble) typestore with the extra types."""
    from rosbags.typesys import Stores, get_typestore

    return _register(get_typestore(Stores.ROS2_HUMBLE), ros1=False)


@lru_cache(maxsize=1)
def ros1_typestore() -> Any:
    """The shared ROS 1 typestore (do not register types into it; use new_ros1_typestore)."""
    return new_ros1_typestore()


@lru_cache(maxsize=1)
def ros2_typestore() -> Any:
    """The shared ROS 2 typestore, used for CDR (do not register types into it; use new_ros2_typestore)."""
    return new_ros2_typestore()


def typestore_for(encoding: str) -> Any:
    """The shared typestore of a wire encoding: "ros1" or "cdr"."""
    if encoding == "ros1":
        return ros1_typestore()
    if encoding == "cdr":
        return ros2_typestore()
    raise ValueError(f"unknown encoding {encoding!r}; use ros1 or cdr")


def norm_type(name: str) -> str:
    """`pkg/Type` or `pkg/msg/Type` -> `pkg/msg/Type` (the typestores' spelling)."""
    pkg, _, typ = name.partition("/")
    return name if "/msg/" in name or not typ else f"{pkg}/msg/{typ}"
