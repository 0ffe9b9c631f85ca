"""`convert`'s policy for visualization_msgs/MarkerArray (synth's `/ground_truth/objects`): CDR, ENU, GPS time.

The scene's object truth (toolkit.ford.lidar_msgs: one CUBE marker per car, header.frame_id `map`, pose = the
box centre and its FRD car axes in NED) is converted like every other frame: positions p_enu = C p_ned,
orientations R' = C R D (the FLU car axes in ENU), header stamps shifted to the GPS timeline, frame_id kept
(`map` is then ENU). A marker whose frame_id names no world frame is in a body frame: p' = D p, R' = D R D.
Marker `points` are in the marker's own (FRD car) axes: p' = D p. Scale (length, width, height) is a size and
stays. The ROS 2 Marker has fields the ROS 1 one lacks (texture_resource, texture, uv_coordinates, mesh_file):
they are written empty. With --frame ned the markers keep NED/FRD and are only re-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import frd_to_flu_vector, ned_frd_to_enu_flu_quat, ned_to_enu_vector
from toolkit.io.frames import is_world_frame
from toolkit.ros.columns import Columns, decode, encode
from toolkit.ros.layout import list_fields
from toolkit.ros.typestores import ros1_typestore, ros2_typestore

MARKERS_MSGTYPE = "visualization_msgs/msg/MarkerArray"


@dataclass
class MarkersToCdr:
    """Turns a connection's MarkerArray ROS 1 payloads into CDR payloads (ENU/FLU when `to_enu`)."""

    topic: str
    offset_ns: int | None = None  # subtracted from header stamps (GPS timeline)
    to_enu: bool = True
    markers: int = 0

    msgtype = MARKERS_MSGTYPE

    def __call__(self, buf: np.ndarray, off: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pool, sizes) of the CDR MarkerArrays of the ROS 1 ones buf[off:off+length]."""
        cols = decode(buf, off, length, MARKERS_MSGTYPE, "ros1", ros1_typestore())
        out = markers_to_cdr_columns(cols, self.offset_ns, self.to_enu, self.topic)
        self.markers += len(out["markers[].id"])
        pay = encode(out, MARKERS_MSGTYPE, "cdr", n=len(off), store=ros2_typestore())
        return pay.buf, pay.length


def markers_to_cdr_columns(cols: Columns, offset_ns: int | None, to_enu: bool, what: str = "markers") -> Columns:
    """The ROS 2 columns of decoded ROS 1 MarkerArray columns: frames changed, stamps shifted, new fields empty."""
    out = {k: v for k, v in cols.items() if k != "markers[].header.seq"}
    m = "markers[]."
    if offset_ns is not None:
        t = out[m + "header.stamp.sec"].astype(np.int64) * 1_000_000_000 + out[m + "header.stamp.nanosec"]
        t = t - offset_ns
        if t.size and t.min() < 0:
            raise InputError(f"{what}: a marker stamp falls before time zero on the GPS timeline; wrong /gps_time?")
        out[m + "header.stamp.sec"] = (t // 1_000_000_000).astype(np.int32)
        out[m + "header.stamp.nanosec"] = (t % 1_000_000_000).astype(np.uint32)
    if to_enu:
        p = _stack(out, m + "pose.position", "xyz")
        q = _stack(out, m + "pose.orientation", "xyzw")
        frames = out[m + "header.frame_id"]
        world = np.array([is_world_frame(f.decode("utf-8", "replace")) for f in frames], dtype=bool)
        p2 = np.where(world[:, None], ned_to_enu_vector(p), frd_to_flu_vector(p))
        body_q = q * np.array([1.0, -1.0, -1.0, 1.0])  # D R D: the vector part turned by D
        q2 = np.where(world[:, None], ned_frd_to_enu_flu_quat(q), body_q)
        _unstack(out, m + "pose.position", "xyz", p2)
        _unstack(out, m + "pose.orientation", "xyzw", q2)
        pts = _stack(out, m + "points[]", "xyz")
        _unstack(out, m + "points[]", "xyz", frd_to_flu_vector(pts))
    _fill_missing(out, MARKERS_MSGTYPE, len(cols["markers#n"]))
    return out


def _stack(cols: Columns, path: str, comps: str) -> np.ndarray:
    return np.stack([cols[f"{path}.{c}"].astype(np.float64) for c in comps], axis=-1).reshape(-1, len(comps))


def _unstack(cols: Columns, path: str, comps: str, values: np.ndarray) -> None:
    for j, c in enumerate(comps):
        cols[f"{path}.{c}"] = np.ascontiguousarray(values[:, j])


def _fill_missing(cols: Columns, msgtype: str, n: int) -> None:
    """Empty / zero columns for the fields of the ROS 2 type that the ROS 1 columns lack."""
    items = {"": n}
    for f in list_fields(msgtype, "cdr", ros2_typestore()):
        count = items.get(f.within, 0)
        if f.kind == "sequence":
            cols.setdefault(f.path + "#n", np.zeros(count, np.int64))
            items[f.path] = int(cols[f.path + "#n"].sum())
            if f.dtype is not None:
                cols.setdefault(f.path, np.zeros(0, f.dtype))
            elif f.ros_type == "string":
                cols.setdefault(f.path, np.zeros(0, "S1"))
        elif f.kind == "string":
            cols.setdefault(f.path, np.zeros(count, "S1"))
        elif f.kind == "array":
            cols.setdefault(f.path, np.zeros((count, f.count), f.dtype))
        elif f.kind == "primitive":
            cols.setdefault(f.path, np.zeros(count, f.dtype))
