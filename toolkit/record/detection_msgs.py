"""ROS 2 messages of a DetectionSeries (toolkit.model): what LiDAR detection made of each of the follower's
revolutions, for the detections MCAP of `toolkit detect` (toolkit.perceive.write) and the fuse MCAP
(toolkit.record.mcap_out). One message per revolution, stamped at its revolution's stamp.

Topics (`/v<F>` the follower's namespace; frame `base_link` = the follower's body, FLU):
- /v<F>/detections: vision_msgs/msg/Detection3DArray, one per revolution (empty when it had no box): every
  fitted vehicle box (bbox: centre, yaw, full extents) with one hypothesis: class_id `lead` (the box associated
  with the smart vehicle, score 1) or `vehicle` (score 0), its pose the vehicle's body origin by the vehicle
  model with the (x, y, yaw) covariance of the fit (z, roll, pitch: RELATIVE_EXTRA_SIGMA); without per-box
  origins the box centre and a covariance of -1 (ROS's "unknown"); Detection3D.id the box's index within
  its revolution.
- /v<F>/detections/markers: visualization_msgs/msg/MarkerArray, the same boxes: a DELETEALL marker first (the
  previous revolution's boxes go), then one CUBE per box (ns `lead` green for the associated one, `vehicle`
  grey for the others, id = the box's index) and, where the V2V link predicted the smart vehicle, a flat
  CYLINDER (ns `v2v_gate`) at the prediction whose ellipse is the association gate of the prediction alone
  ({e : e^T P^-1 e <= gate_d2}, P the prediction's (x, y) covariance).
- /v<F>/lead/relative_pose: geometry_msgs/msg/PoseWithCovarianceStamped: the smart vehicle's body origin in
  the follower's body frame at the associated revolutions (z: the box's body-origin height).
- /v<F>/lead/predicted_relative_pose: the same type: the V2V prediction of it (what the gate is drawn from).
Serialized through the one codec: toolkit.ros.columns for the arrays, toolkit.ros.records for the poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit import geometry as geo
from toolkit.model import DetectionSeries
from toolkit.ros import columns as rc
from toolkit.ros.layout import list_fields
from toolkit.ros.records import records_for, rows, set_stamps, set_vector
from toolkit.trajectory import Trajectory

DETECTION_ARRAY = "vision_msgs/msg/Detection3DArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF = "tf2_msgs/msg/TFMessage"
BODY_FRAME = "base_link"
WORLD_FRAME = "map"
LEAD_CLASS, OTHER_CLASS = "lead", "vehicle"
GATE_NS = "v2v_gate"
# (std) of what a box fit does not measure in a relative pose: height, roll, pitch (as toolkit.detect.perceived)
RELATIVE_EXTRA_SIGMA = (1.0, float(np.radians(5.0)), float(np.radians(5.0)))
LEAD_RGBA = (0.1, 0.9, 0.2, 0.9)
OTHER_RGBA = (0.6, 0.6, 0.6, 0.6)
GATE_RGBA = (0.2, 0.6, 1.0, 0.3)
GATE_HEIGHT_M = 0.05
MARKER_CUBE, MARKER_CYLINDER = 1, 3
MARKER_ADD, MARKER_DELETEALL = 0, 3


@dataclass(frozen=True)
class DetectionTopics:
    """The topic names of one follower's detections MCAP."""

    detections: str
    markers: str
    relative: str
    predicted: str
    perceived: str
    tf: str = "/tf"


def topics_for(follower_vehicle: int) -> DetectionTopics:
    """The topics under the follower's namespace `/v<N>`."""
    ns = f"/v{follower_vehicle}"
    return DetectionTopics(
        detections=f"{ns}/detections",
        markers=f"{ns}/detections/markers",
        relative=f"{ns}/lead/relative_pose",
        predicted=f"{ns}/lead/predicted_relative_pose",
        perceived=f"{ns}/perceived_pose",
    )


@dataclass(frozen=True)
class Encoded:
    """One topic's serialized messages: the payloads and their stamps (log times)."""

    topic: str
    msgtype: str
    t_ns: np.ndarray
    payloads: rc.Payloads


# --------------------------------------------------------------------------- columns of the array types


def with_defaults(cols: dict[str, np.ndarray], msgtype: str, n: int) -> dict[str, np.ndarray]:
    """`cols` completed with zeros, empty strings and empty sequences for every field of `msgtype` it lacks
    (toolkit.ros.columns.encode wants them all), outer sequences before inner ones."""
    out = dict(cols)
    for f in list_fields(msgtype, "cdr"):
        m = int(np.asarray(out[f.within + "#n"]).sum()) if f.within else n  # items over the topic
        if f.kind == "sequence":
            out.setdefault(f.path + "#n", np.zeros(m, np.int64))
            if f.dtype is not None or f.ros_type == "string":
                total = int(np.asarray(out[f.path + "#n"]).sum())
                out.setdefault(f.path, np.zeros(total, f.dtype) if f.dtype else np.zeros(total, "S1"))
        elif f.kind == "string":
            out.setdefault(f.path, np.zeros(m, "S1"))
        elif f.kind == "array":
            out.setdefault(f.path, np.zeros((m, f.count), f.dtype))
        elif f.kind == "primitive":
            out.setdefault(f.path, np.zeros(m, f.dtype))
    return out


def _stamp_columns(prefix: str, t_ns: np.ndarray, frame: str) -> dict[str, np.ndarray]:
    t = np.asarray(t_ns, np.int64)
    return {
        f"{prefix}header.stamp.sec": t // 1_000_000_000,
        f"{prefix}header.stamp.nanosec": t % 1_000_000_000,
        f"{prefix}header.frame_id": np.full(len(t), frame.encode(), dtype=f"S{max(len(frame), 1)}"),
    }


def box_rows(series: DetectionSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per box (B,): its revolution, its index within it, whether it is the associated one."""
    rev = np.repeat(np.arange(len(series.t_ns)), series.counts)
    first = np.concatenate([[0], np.cumsum(series.counts)[:-1]]).astype(np.int64)
    index = np.arange(len(rev)) - first[rev] if len(rev) else np.zeros(0, np.int64)
    lead = index == series.associated_box[rev] if len(rev) else np.zeros(0, bool)
    return rev, index, lead


def cov6(cov3: np.ndarray, extra_sigma: tuple[float, float, float] = RELATIVE_EXTRA_SIGMA) -> np.ndarray:
    """(N, 6, 6) ROS-order covariances from (x, y, yaw) blocks (N, 3, 3), z/roll/pitch variances `extra_sigma`^2."""
    n = len(cov3)
    out = np.zeros((n, 6, 6))
    idx = np.array([0, 1, 5])
    out[:, idx[:, None], idx[None, :]] = cov3
    for j, s in zip((2, 3, 4), extra_sigma, strict=True):
        out[:, j, j] = s * s
    return out


def detection_array_columns(
    series: DetectionSeries, box_origin_m: np.ndarray, box_cov: np.ndarray, frame: str = BODY_FRAME
) -> dict[str, np.ndarray]:
    """Columns of one Detection3DArray per revolution (see the module docstring)."""
    rev, index, lead = box_rows(series)
    b = len(rev)
    q = geo.quat_from_yaw(series.box_yaw_rad) if b else np.zeros((0, 4))
    cols = _stamp_columns("", series.t_ns, frame)
    cols["detections#n"] = np.asarray(series.counts, np.int64)
    cols.update(_stamp_columns("detections[].", series.t_ns[rev], frame))
    cols["detections[].results#n"] = np.ones(b, np.int64)
    h = "detections[].results[]."
    cols[h + "hypothesis.class_id"] = np.where(lead, LEAD_CLASS.encode(), OTHER_CLASS.encode())
    cols[h + "hypothesis.score"] = lead.astype(np.float64)
    for i, a in enumerate("xyz"):
        cols[f"{h}pose.pose.position.{a}"] = box_origin_m[:, i]
        cols[f"detections[].bbox.center.position.{a}"] = series.box_center_m[:, i]
        cols[f"detections[].bbox.size.{a}"] = series.box_size_m[:, i]
    for i, a in enumerate("xyzw"):
        cols[f"{h}pose.pose.orientation.{a}"] = q[:, i]
        cols[f"detections[].bbox.center.orientation.{a}"] = q[:, i]
    cols[h + "pose.covariance"] = cov6(box_cov).reshape(b, 36)
    cols["detections[].id"] = np.char.encode(index.astype(str), "ascii") if b else np.zeros(0, "S1")
    return with_defaults(cols, DETECTION_ARRAY, len(series.t_ns))


def _gate_ellipses(mean: np.ndarray, cov: np.ndarray, gate_d2: float) -> tuple[np.ndarray, np.ndarray]:
    """(diameters (N, 2), yaw (N,)) of the ellipses {e : e^T P^-1 e <= gate_d2} of the (x, y) blocks of `cov`."""
    w, v = np.linalg.eigh(cov[:, :2, :2])  # ascending eigenvalues
    diam = 2.0 * np.sqrt(np.clip(w[:, ::-1], 0.0, None) * gate_d2)
    yaw = np.arctan2(v[:, 1, 1], v[:, 0, 1])  # the major axis
    return diam, yaw


def marker_array_columns(series: DetectionSeries, frame: str = BODY_FRAME) -> dict[str, np.ndarray]:
    """Columns of one MarkerArray per revolution: DELETEALL, the boxes' CUBEs, the V2V gate (module docstring)."""
    r = len(series.t_ns)
    rev, index, lead = box_rows(series)
    gate = np.flatnonzero(
        np.isfinite(series.predicted).all(axis=1) & np.isfinite(series.predicted_cov).all(axis=(1, 2))
    )
    # marker rows: per revolution, the DELETEALL, its boxes, its gate (if any), in that order
    kind = np.concatenate([np.zeros(r, np.int64), np.ones(len(rev), np.int64), np.full(len(gate), 2, np.int64)])
    owner = np.concatenate([np.arange(r), rev, gate])
    order = np.lexsort((kind, owner))
    k, own = kind[order], owner[order]
    m = len(order)
    pos = np.zeros((m, 3))
    yaw = np.zeros(m)
    scale = np.zeros((m, 3))
    rgba = np.zeros((m, 4), np.float32)
    ids = np.zeros(m, np.int32)
    ns = np.full(m, b"", dtype="S16")
    mtype = np.zeros(m, np.int32)
    action = np.full(m, MARKER_ADD, np.int32)
    action[k == 0] = MARKER_DELETEALL
    boxed = np.flatnonzero(k == 1)
    j = order[boxed] - r  # the box behind each box marker
    pos[boxed] = series.box_center_m[j]
    yaw[boxed] = series.box_yaw_rad[j]
    scale[boxed] = series.box_size_m[j]
    mtype[boxed] = MARKER_CUBE
    ids[boxed] = index[j]
    ns[boxed] = np.where(lead[j], LEAD_CLASS.encode(), OTHER_CLASS.encode())
    rgba[boxed] = np.where(lead[j][:, None], LEAD_RGBA, OTHER_RGBA)
    gate_rows = np.flatnonzero(k == 2)
    g = own[gate_rows]
    if len(g):
        diam, g_yaw = _gate_ellipses(series.predicted[g], series.predicted_cov[g], float(series.gate_d2))
        pos[gate_rows, :2] = series.predicted[g, :2]
        yaw[gate_rows] = g_yaw
        scale[gate_rows, :2] = diam
        scale[gate_rows, 2] = GATE_HEIGHT_M
    mtype[gate_rows] = MARKER_CYLINDER
    ns[gate_rows] = GATE_NS.encode()
    rgba[gate_rows] = GATE_RGBA
    cols = {"markers#n": np.bincount(own, minlength=r).astype(np.int64)}
    cols.update(_stamp_columns("markers[].", series.t_ns[own], frame))
    q = geo.quat_from_yaw(yaw) if m else np.zeros((0, 4))
    for i, a in enumerate("xyz"):
        cols[f"markers[].pose.position.{a}"] = pos[:, i]
        cols[f"markers[].scale.{a}"] = scale[:, i]
    for i, a in enumerate("xyzw"):
        cols[f"markers[].pose.orientation.{a}"] = q[:, i]
    for i, a in enumerate("rgba"):
        cols[f"markers[].color.{a}"] = rgba[:, i]
    cols["markers[].ns"] = np.char.rstrip(ns, b"\x00") if m else np.zeros(0, "S1")
    cols["markers[].id"] = ids
    cols["markers[].type"] = mtype
    cols["markers[].action"] = action
    return with_defaults(cols, MARKER_ARRAY, r)


# --------------------------------------------------------------------------- fixed-shape topics (records)


def pose_cov_payloads(t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, cov6: np.ndarray, frame: str) -> rc.Payloads:
    """PoseWithCovarianceStamped messages (records of one layout)."""
    rec, lay = records_for(POSE_COV, "cdr", len(t_ns), {"header.frame_id": frame})
    set_stamps(rec, np.asarray(t_ns, np.int64))
    set_vector(rec, "pose.pose.position", p)
    set_vector(rec, "pose.pose.orientation", q)
    rec["pose.covariance"] = np.asarray(cov6, np.float64).reshape(-1, 36)
    return _payloads(rec, lay.size)


def tf_payloads(traj: Trajectory, parent: str, child: str) -> rc.Payloads:
    """One-transform TFMessages parent -> child of a trajectory."""
    strings = {"transforms": 1, "transforms.0.header.frame_id": parent, "transforms.0.child_frame_id": child}
    rec, lay = records_for(TF, "cdr", len(traj), strings)
    set_stamps(rec, traj.t_ns, header="transforms.0.header")
    set_vector(rec, "transforms.0.transform.translation", traj.p)
    set_vector(rec, "transforms.0.transform.rotation", traj.q)
    return _payloads(rec, lay.size)


def _payloads(rec: np.ndarray, size: int) -> rc.Payloads:
    n = len(rec)
    return rc.Payloads(rows(rec).reshape(-1), np.arange(n, dtype=np.int64) * size, np.full(n, size, np.int64))


def encode_series(
    series: DetectionSeries,
    topics: DetectionTopics,
    box_origin_m: np.ndarray | None = None,
    box_cov: np.ndarray | None = None,
    observed_t_ns: np.ndarray | None = None,
) -> list[Encoded]:
    """The detections, markers, relative and predicted relative poses of `series`, serialized. `box_origin_m`
    (B, 3) and `box_cov` (B, 3, 3): each box's body origin and (x, y, yaw) covariance (None: the box centre and
    a covariance of -1, ROS's "unknown"); `observed_t_ns` (R,): when each revolution's associated box was seen,
    the relative poses' stamps (None: the revolution stamps)."""
    r, b = len(series.t_ns), len(series.box_yaw_rad)
    origin = series.box_center_m if box_origin_m is None else np.asarray(box_origin_m, np.float64)
    cov3 = np.full((b, 3, 3), -1.0) if box_cov is None else np.asarray(box_cov, np.float64)
    det = detection_array_columns(series, origin, cov3)
    out = [
        Encoded(topics.detections, DETECTION_ARRAY, series.t_ns, _encode(det, DETECTION_ARRAY, r)),
        Encoded(topics.markers, MARKER_ARRAY, series.t_ns, _encode(marker_array_columns(series), MARKER_ARRAY, r)),
    ]
    _, _, lead = box_rows(series)
    rel_z = np.zeros(r)  # the associated box's body-origin height
    rel_z[np.repeat(np.arange(r), series.counts)[lead]] = origin[lead, 2]
    t_seen = series.t_ns if observed_t_ns is None else np.asarray(observed_t_ns, np.int64)
    for topic, rel, cov, z, t in (
        (topics.relative, series.rel, series.rel_cov, rel_z, t_seen),
        (topics.predicted, series.predicted, series.predicted_cov, np.zeros(r), series.t_ns),
    ):
        ok = np.isfinite(rel).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
        p = np.column_stack([rel[ok, :2], z[ok]])
        q = geo.quat_from_yaw(rel[ok, 2])
        payloads = pose_cov_payloads(t[ok], p, q, cov6(cov[ok]), BODY_FRAME)
        out.append(Encoded(topic, POSE_COV, t[ok], payloads))
    return out


def _encode(cols: dict[str, np.ndarray], msgtype: str, n: int) -> rc.Payloads:
    if n == 0:
        return rc.Payloads(np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64))
    return rc.encode(cols, msgtype, "cdr", n=n)
