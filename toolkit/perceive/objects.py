"""Which scene object a wrong association went to: the follower's /ground_truth/objects (the CUBE markers `synth
--lidar` writes, toolkit.ford.lidar_msgs: one per car within 130 m, ns = role, text = name, pose = box centre,
10 Hz on GPS time) read from a converted MCAP: convert turns them into CDR in the ENU `map` frame on the GPS
timeline like every other frame (toolkit.ford.objects_convert); an MCAP converted with `--encoding ros1` keeps
them as ROS 1 bytes in Ford's NED `map` frame, turned into ENU here. The log time is the object's time."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit import geometry as geo
from toolkit.trajectory import Trajectory

OBJECTS = "ground_truth/objects"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
MAX_DT_NS = 60_000_000  # an object message is used for revolutions this close to it


@dataclass(frozen=True)
class SceneObjects:
    """The objects of every message (M messages, K markers in all, `counts` per message), centres in ENU."""

    t_ns: np.ndarray  # (M,) log times (GPS timeline)
    counts: np.ndarray  # (M,)
    name: np.ndarray  # (K,) str, e.g. "V1", "parked_17"
    role: np.ndarray  # (K,) str: lead, follower, oncoming, parked
    center_m: np.ndarray  # (K, 3) box centre, world ENU


def read_scene_objects(path: Path | str, follower_vehicle: int) -> SceneObjects | None:
    """The follower's /v<F>/ground_truth/objects of the MCAP at `path`, or None when it has none (or another type)."""
    from mcap.reader import make_reader

    from toolkit.ros import columns as rc
    from toolkit.ros.typestores import norm_type, ros1_typestore, ros2_typestore

    topic = f"/v{follower_vehicle}/{OBJECTS}"
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        chans = [c for c in (summary.channels.values() if summary else ()) if c.topic == topic]
        if not chans or norm_type(summary.schemas[chans[0].schema_id].name) != MARKER_ARRAY:
            return None
        encoding = "ros1" if chans[0].message_encoding == "ros1" else "cdr"
        t, data = [], []
        for _s, _c, m in reader.iter_messages(topics=[topic], log_time_order=True):
            t.append(m.log_time)
            data.append(m.data)
    if not data:
        return None
    length = np.array([len(d) for d in data], np.int64)
    off = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    store = ros1_typestore() if encoding == "ros1" else ros2_typestore()
    cols = rc.decode(np.frombuffer(b"".join(data), np.uint8), off, length, MARKER_ARRAY, encoding, store)
    p = np.column_stack([cols[f"markers[].pose.position.{a}"] for a in "xyz"])
    # ROS 1 bytes (--encoding ros1): Ford's NED map frame, untouched by convert
    center = geo.ned_to_enu_vector(p) if encoding == "ros1" else p
    return SceneObjects(
        t_ns=np.asarray(t, np.int64),
        counts=np.asarray(cols["markers#n"], np.int64),
        name=np.char.decode(cols["markers[].text"].astype("S"), "utf-8").astype(str),
        role=np.char.decode(cols["markers[].ns"].astype("S"), "utf-8").astype(str),
        center_m=center,
    )


def nearest_objects(
    objects: SceneObjects, follower_truth: Trajectory, t_ns: np.ndarray, rel: np.ndarray, vehicle_center_m
) -> list[tuple[str, str, float]]:
    """For each (stamp, associated relative pose (x, y, yaw) of a body origin) the scene object whose box centre is
    nearest to the associated box's centre in the world: (name, role, distance); ("?", "", nan) where unknown."""
    from toolkit.sim.pairing import interpolate_at

    out: list[tuple[str, str, float]] = [("?", "", float("nan"))] * len(t_ns)
    it = interpolate_at(follower_truth, np.asarray(t_ns, np.int64), 200_000_000)
    first = np.concatenate([[0], np.cumsum(objects.counts)[:-1]])
    dx, dy = vehicle_center_m[0], vehicle_center_m[1]
    for j, i in enumerate(it.query_idx):
        m = int(np.argmin(np.abs(objects.t_ns - t_ns[i])))
        if abs(int(objects.t_ns[m]) - int(t_ns[i])) > MAX_DT_NS or objects.counts[m] == 0:
            continue
        x, y, yaw = rel[i]
        cx, cy = x + np.cos(yaw) * dx - np.sin(yaw) * dy, y + np.sin(yaw) * dx + np.cos(yaw) * dy
        f_yaw = float(geo.yaw_from_quat(it.q[j : j + 1])[0])
        wx = it.p[j, 0] + np.cos(f_yaw) * cx - np.sin(f_yaw) * cy
        wy = it.p[j, 1] + np.sin(f_yaw) * cx + np.cos(f_yaw) * cy
        sl = slice(first[m], first[m] + objects.counts[m])
        d = np.hypot(objects.center_m[sl, 0] - wx, objects.center_m[sl, 1] - wy)
        k = int(np.argmin(d))
        out[i] = (str(objects.name[sl][k]), str(objects.role[sl][k]), float(d[k]))
    return out
