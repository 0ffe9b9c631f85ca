"""The ROS 1 messages `synth --lidar` writes: velodyne_msgs/VelodyneScan and the scene's ground truth.

- `/lidar_<color>_scan`, velodyne_msgs/VelodyneScan (md5 50804fc9533a0e579e6322c04ae70566) of
  velodyne_msgs/VelodynePacket (ae4f90a23256f44e82baa08dd45c3456), the published definitions: one per
  revolution, header.seq the revolution count, header.frame_id `lidar_<color>`, header.stamp the last
  packet's stamp (the driver's default); each packet's stamp is the host-clock time of its first firing.
- `/ground_truth/objects`, visualization_msgs/MarkerArray (a stock ROS 1 type, md5 d155b9ce5188fbaf89745847fd5882d7):
  10 Hz, every car within 130 m of the vehicle: one CUBE marker per car, header.frame_id `map` (NED, as
  /pose_ground_truth), header.stamp host clock, ns = its role (lead, follower, oncoming, parked),
  id = a stable integer (1, 2 = the scenario vehicles V1, V2; 1000 + k oncoming_k; 100000 + k parked_k),
  pose = the box centre and orientation (FRD car axes: x forward, z down), scale = length, width, height (m),
  text = the object's name (V1, oncoming_3, parked_17), lifetime 0.2 s.
"""

from __future__ import annotations

import struct

import numpy as np

from toolkit.io.bag1_write import Connection
from toolkit.lidar import hdl32e
from toolkit.ros.typestores import ros1_typestore

SCAN_MSGTYPE = "velodyne_msgs/msg/VelodyneScan"
OBJECTS_TOPIC = "/ground_truth/objects"
OBJECTS_MSGTYPE = "visualization_msgs/msg/MarkerArray"
OBJECTS_FRAME = "map"
OBJECTS_LIFETIME_NS = 200_000_000
ROLE_IDS = {"lead": 0, "follower": 0, "oncoming": 1000, "parked": 100000}
ROLE_COLORS = {
    "lead": (1.0, 0.2, 0.2, 0.8),
    "follower": (0.2, 0.4, 1.0, 0.8),
    "oncoming": (1.0, 0.8, 0.1, 0.6),
    "parked": (0.6, 0.6, 0.6, 0.5),
}
_MARKER_CUBE = 1
_MARKER_ADD = 0


def connection(topic: str, msgtype: str, callerid: str | None = None) -> Connection:
    """A bag connection with the type's ROS 1 definition and md5 from the store."""
    msgdef, md5 = ros1_typestore().generate_msgdef(msgtype)
    return Connection(topic, msgtype, msgdef, md5, callerid=callerid)


_PACKET_DTYPE = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("data", "u1", (hdl32e.PACKET_BYTES,))])


def encode_scan(seq: int, frame: str, packet_stamps_ns: np.ndarray, packets: np.ndarray) -> bytes:
    """velodyne_msgs/VelodyneScan (ROS 1 bytes) of n packets; header.stamp = the last packet's stamp."""
    n = len(packets)
    stamp = int(packet_stamps_ns[-1])
    name = frame.encode()
    head = struct.pack("<IIII", seq, stamp // 1_000_000_000, stamp % 1_000_000_000, len(name)) + name
    body = np.empty(n, _PACKET_DTYPE)
    body["sec"] = packet_stamps_ns // 1_000_000_000
    body["nsec"] = packet_stamps_ns % 1_000_000_000
    body["data"] = packets
    return head + struct.pack("<I", n) + body.tobytes()


def _string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def encode_objects(
    seq: int,
    stamp_ns: int,
    names: list[str],
    roles: list[str],
    numbers: np.ndarray,
    center: np.ndarray,
    quat_xyzw: np.ndarray,
    size_m: np.ndarray,
) -> bytes:
    """visualization_msgs/MarkerArray (ROS 1 bytes) of CUBE markers, one per object (see the module doc)."""
    sec, nsec = stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000
    header = struct.pack("<III", seq, sec, nsec) + _string(OBJECTS_FRAME)
    # lifetime, frame_locked 0, no points, no colors
    life = struct.pack("<iiBII", OBJECTS_LIFETIME_NS // 1_000_000_000, OBJECTS_LIFETIME_NS % 1_000_000_000, 0, 0, 0)
    parts = [struct.pack("<I", len(names))]
    for i, (name, role) in enumerate(zip(names, roles, strict=True)):
        # id, type, action, pose (position, orientation), scale, color
        body = struct.pack("<iii10d4f", int(numbers[i]), _MARKER_CUBE, _MARKER_ADD, *center[i], *quat_xyzw[i],
                           *size_m[i], *ROLE_COLORS[role])  # fmt: skip
        # header, ns, id .. color, lifetime .. colors, text, mesh_resource, mesh_use_embedded_materials
        parts += [header, _string(role), body, life, _string(name), _string(""), b"\x00"]
    return b"".join(parts)


def object_number(name: str, role: str) -> int:
    """The marker id of an object: 1, 2 for V1, V2; 1000 + k for oncoming_k; 100000 + k for parked_k."""
    if role in ("lead", "follower"):
        return int(name.lstrip("V"))
    return ROLE_IDS[role] + int(name.rsplit("_", 1)[1])
