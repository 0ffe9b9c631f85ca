"""The ROS 1 (noetic) and ROS 2 (humble) typestores, with the message types rosbags lacks registered.

ROS 1: tf2_msgs/TFMessage, velodyne_msgs/VelodynePacket and VelodyneScan (the published definitions: md5s
ae4f90a23256f44e82baa08dd45c3456 and 50804fc9533a0e579e6322c04ae70566). ROS 2: the velodyne_msgs types
and the vision_msgs 3D detection types (vision_msgs 4.x, as in Humble). The vision types are not in the
shared ROS 1 store: ROS 1 vision_msgs (0.x) differ, and bags carrying them must keep their own definitions;
`new_ros1_typestore(vision=True)` gives a ROS 1 store with the Humble fields (a detection array has one
shape in both encodings).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

# tf2_msgs/TFMessage is missing from rosbags' ROS 1 typestore; its definition (md5 94810edda583a504dfda3829e70d7eec).
TFMESSAGE_MSGDEF = "geometry_msgs/TransformStamped[] transforms\n"

# type name -> (ROS 1 definition, ROS 2 definition)
VELODYNE_MSGDEFS: dict[str, tuple[str, str]] = {
    "velodyne_msgs/msg/VelodynePacket": (
        "time stamp\nuint8[1206] data\n",
        "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    ),
    "velodyne_msgs/msg/VelodyneScan": (
        "Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
        "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
    ),
}
VISION_MSGDEFS: dict[str, tuple[str, str]] = {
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

EXTRA_MSGDEFS: dict[str, tuple[str, str]] = {**VELODYNE_MSGDEFS, **VISION_MSGDEFS}


def _register(store: Any, defs: dict[str, tuple[str, str]], ros1: bool) -> None:
    from rosbags.typesys import get_types_from_msg

    for name, (text1, text2) in defs.items():
        if name not in store.fielddefs:
            store.register(get_types_from_msg(text1 if ros1 else text2, name))


def new_ros1_typestore(extras: bool = True, vision: bool = False) -> Any:
    """A fresh ROS 1 (noetic) typestore with tf2_msgs/TFMessage; `extras`: the velodyne types; `vision`: the
    Humble vision_msgs detection types too. For callers that register their own types."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(TFMESSAGE_MSGDEF, "tf2_msgs/msg/TFMessage"))
    if extras:
        _register(store, VELODYNE_MSGDEFS, ros1=True)
    if vision:
        _register(store, VISION_MSGDEFS, ros1=True)
    return store


def new_ros2_typestore(extras: bool = True) -> Any:
    """A fresh ROS 2 (humble) typestore; `extras`: with the velodyne and vision types."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    if extras:
        _register(store, EXTRA_MSGDEFS, ros1=False)
    return store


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
