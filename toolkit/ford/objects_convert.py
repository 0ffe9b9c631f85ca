"""`convert`'s policy for visualization_msgs/MarkerArray (synth's `/ground_truth/objects`): CDR, ENU, GPS time.

The scene's object truth (toolkit.ford.lidar_msgs: one CUBE marker per car, header.frame_id `map`, pose = the
box centre and its FRD car axes in NED) is converted like every other frame: positions p_enu = C p_ned,
orientations R' = C R D (the FLU car axes in ENU), header stamps shifted to the GPS timeline, frame_id kept
(`map` is then ENU). A marker whose frame_id names no world frame is in a body frame: p' = D p, R' = D R D.
Marker `points` are in the marker's own (FRD car) axes: p' = D p. Scale (length, width, height) is a size and
stays. The ROS 2 Marker has fields the ROS 1 one lacks (texture_resource, texture, uv_coordinates, mesh_file):
they are written empty. With --frame ned the markers keep NED/FRD and are only re-encoded. Frame ids get the
vehicle's tf prefix (toolkit.io.frames.prefixed_frame: `map` is shared and stays, a body frame becomes `v2/body`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import frd_to_flu_vector, ned_frd_to_enu_flu_quat, ned_to_enu_vector
from toolkit.io.frames import is_world_frame, prefixed_frame
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

MARKERS_MSGTYPE = "visualization_msgs/msg/MarkerArray"


@dataclass
class MarkersToCdr:
    """Turns a connection's MarkerArray ROS 1 payloads into CDR payloads (ENU/FLU when `to_enu`).

    rosbags' message objects, not the columns codec: a MarkerArray's shape changes with every message (the
    number of cars, their names), which sends the codec down its general walk, whose cost is per field and
    marker index, not per message: ~24 ms per call of ~10 arrays of ~12 markers (the transcoder's chunk group of
    a LiDAR bag) against ~1 ms per array here (measured on a 60 s `synth --lidar all` pair: 2.98 s against
    1.27 s for both bags). The frame math is vectorized over all markers of the call."""

    topic: str
    offset_ns: int | None = None  # subtracted from header stamps (GPS timeline)
    to_enu: bool = True
    frame_prefix: str = ""  # the vehicle's tf prefix of non-shared frame ids ("": as recorded)
    markers: int = 0

    msgtype = MARKERS_MSGTYPE

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, sizes) of the CDR MarkerArrays of the ROS 1 ones buf[off:off+length]."""
        s1, s2 = ros1_typestore(), ros2_typestore()
        try:
            msgs = [
                s1.deserialize_ros1(buf[o : o + n].tobytes(), MARKERS_MSGTYPE) for o, n in zip(off, length, strict=True)
            ]
        except Exception as err:  # rosbags' SerdeError, struct errors on corrupt bytes
            raise InputError(f"{self.topic}: a MarkerArray does not match its definition ({err})") from None
        flat = [m for msg in msgs for m in msg.markers]
        pos, quat, pts = _converted(flat, self.to_enu)
        stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in flat], np.int64)
        if self.offset_ns is not None:
            stamps = stamps - self.offset_ns
            if stamps.size and stamps.min() < 0:
                raise InputError(f"{self.topic}: a marker stamp falls before time zero on the GPS timeline")
        t = s2.types
        blobs, k, j = [], 0, 0
        for msg in msgs:
            out = []
            for m in msg.markers:
                sec, nsec = divmod(int(stamps[k]), 1_000_000_000)
                frame = prefixed_frame(m.header.frame_id, self.frame_prefix)
                header = t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](sec, nsec), frame)
                p, q = pos[k], quat[k]
                pose = t["geometry_msgs/msg/Pose"](
                    t["geometry_msgs/msg/Point"](*p), t["geometry_msgs/msg/Quaternion"](*q)
                )
                points = [t["geometry_msgs/msg/Point"](*pts[j + i]) for i in range(len(m.points))]
                j += len(m.points)
                color = lambda c: t["std_msgs/msg/ColorRGBA"](c.r, c.g, c.b, c.a)  # noqa: E731
                empty_header = t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](0, 0), "")
                out.append(
                    t["visualization_msgs/msg/Marker"](
                        header=header, ns=m.ns, id=m.id, type=m.type, action=m.action, pose=pose,
                        scale=t["geometry_msgs/msg/Vector3"](m.scale.x, m.scale.y, m.scale.z), color=color(m.color),
                        lifetime=t["builtin_interfaces/msg/Duration"](m.lifetime.sec, m.lifetime.nanosec),
                        frame_locked=m.frame_locked, points=points, colors=[color(c) for c in m.colors],
                        texture_resource="",
                        texture=t["sensor_msgs/msg/CompressedImage"](empty_header, "", np.zeros(0, np.uint8)),
                        uv_coordinates=[], text=m.text, mesh_resource=m.mesh_resource,
                        mesh_file=t["visualization_msgs/msg/MeshFile"]("", np.zeros(0, np.uint8)),
                        mesh_use_embedded_materials=m.mesh_use_embedded_materials,
                    )
                )  # fmt: skip
                k += 1
            blobs.append(np.frombuffer(bytes(s2.serialize_cdr(t[MARKERS_MSGTYPE](out), MARKERS_MSGTYPE)), np.uint8))
        self.markers += len(flat)
        sizes = np.array([b.size for b in blobs], np.int64)
        return (np.concatenate(blobs) if blobs else np.zeros(0, np.uint8)), sizes


def _converted(markers: list, to_enu: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (k, 3), orientations (k, 4) and all points (m, 3) of the markers, in ENU/FLU when to_enu."""
    p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in markers], float).reshape(-1, 3)
    q = np.array([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                  for m in markers], float).reshape(-1, 4)  # fmt: skip
    pts = np.array([[v.x, v.y, v.z] for m in markers for v in m.points], float).reshape(-1, 3)
    if not to_enu:
        return p, q, pts
    world = np.array([is_world_frame(m.header.frame_id) for m in markers], dtype=bool)
    p2 = np.where(world[:, None], ned_to_enu_vector(p), frd_to_flu_vector(p))
    body_q = q * np.array([1.0, -1.0, -1.0, 1.0])  # D R D: the vector part turned by D
    q2 = np.where(world[:, None], ned_frd_to_enu_flu_quat(q), body_q)
    return p2, q2, frd_to_flu_vector(pts)
