"""LiDAR detection in a fuse recording: the fitted boxes, the V2V prediction and its gate, error and NEES series.

The 3D parts are children of rrd_paths.DETECTION_3D, which the .rrd writer places at the follower's (ground-truth)
pose at each revolution's stamp, as it places the point clouds: a DetectionSeries is in the follower's body frame
(FLU) at each revolution's stamp. Every entity gets one row per revolution (an empty row where there is nothing
to draw, so a box never outlives its revolution), written columnar. The pure helpers (no rerun) are what the
tests check the recording against.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from toolkit import geometry as geo
from toolkit.detect.associate import STATUS_NAMES
from toolkit.detect.params import VehicleModel
from toolkit.evaluate.consistency import mean_nees_band
from toolkit.evaluate.detection import nees3
from toolkit.ford.lidar_rig import BODY_ORIGIN_ABOVE_ROAD_M
from toolkit.model import DetectionSeries
from toolkit.record import rrd_paths as paths
from toolkit.record.detection_msgs import box_rows
from toolkit.record.rrd_columns import log_scalars, time_column

if TYPE_CHECKING:
    import rerun as rr

GATE_POINTS = 64  # vertices of a gate ellipse (closed: the first repeated at the end)
ROAD_Z_M = -BODY_ORIGIN_ABOVE_ROAD_M + 0.03  # the road in the follower's body frame, the gate just above it


# --- pure helpers --------------------------------------------------------------------------------------------


def vehicle_model_of(config: Mapping[str, Any]) -> VehicleModel:
    """The vehicle model the run's detection used: VehicleModel's defaults, overridden by the resolved config's
    [detect] vehicle_* keys (vehicle_length_m, vehicle_box_center_m, ...; toolkit.perceive.settings' mapping)."""
    detect = config.get("detect")
    if not isinstance(detect, Mapping):
        return VehicleModel()
    values: dict[str, Any] = {}
    for f in fields(VehicleModel):
        v = detect.get(f"vehicle_{f.name}")
        if v is not None:
            values[f.name] = tuple(float(x) for x in v) if isinstance(v, list | tuple) else float(v)
    return replace(VehicleModel(), **values)


def relative_error(series: DetectionSeries) -> np.ndarray:
    """(R, 3) associated relative pose minus truth (x, y m, yaw rad wrapped); NaN where either is unknown."""
    err = np.asarray(series.rel, np.float64) - np.asarray(series.truth_rel, np.float64)
    err[:, 2] = geo.wrap_angle(err[:, 2])
    return err


def relative_nees(series: DetectionSeries) -> np.ndarray:
    """(R,) NEES of the associated relative poses against the truth (3 DoF); NaN where not associated."""
    return nees3(relative_error(series), np.asarray(series.rel_cov, np.float64))


def nees_band(confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided per-sample chi-square interval a consistent NEES (3 DoF) falls in with `confidence`."""
    return mean_nees_band(3, 1, confidence)


def predicted_box_centers(predicted: np.ndarray, model: VehicleModel) -> np.ndarray:
    """(N, 3) centres of the vehicle model's box at predicted body-origin poses (x, y, yaw), on the road height."""
    pred = np.asarray(predicted, np.float64).reshape(-1, 3)
    cx, cy, cz = model.box_center_m
    c, s = np.cos(pred[:, 2]), np.sin(pred[:, 2])
    # the prediction's body origin is taken at the follower's own height: both on the same road
    return np.column_stack([pred[:, 0] + c * cx - s * cy, pred[:, 1] + s * cx + c * cy, np.full(len(pred), cz)])


def gate_ellipses(mean_xy: np.ndarray, cov_xy: np.ndarray, gate_d2: float, n: int = GATE_POINTS) -> np.ndarray:
    """(N, n + 1, 2) closed outlines of {p : (p - m)^T C^-1 (p - m) = gate_d2} for means (N, 2), covariances
    (N, 2, 2): the unit circle mapped by sqrt(gate_d2) * L, L L^T = C (any square root draws the same set)."""
    c = np.asarray(cov_xy, np.float64)
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    w, v = np.linalg.eigh(c)
    root = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]  # V diag(sqrt w): root @ root^T = C
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    a[-1] = 0.0  # closed exactly
    circle = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (n + 1, 2)
    return np.asarray(mean_xy, np.float64)[:, None, :] + np.sqrt(gate_d2) * np.einsum("nij,kj->nki", root, circle)


# --- logging ---------------------------------------------------------------------------------------------------


def log_detections(
    rec: rr.RecordingStream, rr: Any, series: DetectionSeries, model: VehicleModel | None = None
) -> None:
    """Every entity of rrd_paths' detection section, from one DetectionSeries (columnar, one call each)."""
    t = np.asarray(series.t_ns, np.int64)
    if len(t) == 0:
        return
    model = model or VehicleModel()
    time = time_column(rr, t)
    _log_boxes(rec, rr, series, time)
    _log_prediction(rec, rr, series, model, time)
    _log_series(rec, rr, series)


def _log_boxes(rec: rr.RecordingStream, rr: Any, series: DetectionSeries, time: Any) -> None:
    counts = np.asarray(series.counts, np.int64)
    _rev, _index, lead = box_rows(series)
    # the associated box of each revolution in the perceived stream's colour, the other candidates grey
    colors = np.where(lead[:, None], np.uint8((*paths.ASSOCIATED_COLOR, 255)), np.uint8((*paths.CANDIDATE_COLOR, 200)))
    rec.send_columns(
        paths.DETECTION_BOXES,
        indexes=[time],
        columns=rr.Boxes3D.columns(
            centers=np.asarray(series.box_center_m, np.float32).reshape(-1, 3),
            half_sizes=(0.5 * np.asarray(series.box_size_m, np.float32)).reshape(-1, 3),
            quaternions=geo.quat_from_yaw(series.box_yaw_rad).astype(np.float32),
            colors=colors,
            labels=np.where(lead, "lead (associated)", "").tolist(),
        ).partition(counts),
    )
    rec.log(
        paths.DETECTION_BOXES,
        rr.Boxes3D.from_fields(
            radii=rr.Radius.ui_points(1.5), fill_mode=rr.components.FillMode.MajorWireframe, show_labels=True
        ),
        static=True,
    )


def _log_prediction(rec: rr.RecordingStream, rr: Any, series: DetectionSeries, model: VehicleModel, time: Any) -> None:
    pred = np.asarray(series.predicted, np.float64).reshape(-1, 3)
    cov = np.asarray(series.predicted_cov, np.float64).reshape(-1, 3, 3)
    have = np.isfinite(pred).all(axis=1) & np.isfinite(cov[:, :2, :2]).all(axis=(1, 2))
    rows = have.astype(np.int64)  # one box and one gate per revolution with a prediction, an empty row elsewhere
    n = int(have.sum())
    half = 0.5 * np.array([model.length_m, model.width_m, model.height_m], np.float32)
    rec.send_columns(
        paths.DETECTION_PREDICTED,
        indexes=[time],
        columns=rr.Boxes3D.columns(
            centers=predicted_box_centers(pred[have], model).astype(np.float32),
            quaternions=geo.quat_from_yaw(pred[have, 2]).astype(np.float32),
        ).partition(rows),
    )
    rec.log(
        paths.DETECTION_PREDICTED,
        rr.Boxes3D.from_fields(
            half_sizes=[half],
            colors=[(*paths.PREDICTED_COLOR, 255)],
            radii=rr.Radius.ui_points(1.0),
            fill_mode=rr.components.FillMode.MajorWireframe,
            labels=["V2V prediction"],
            show_labels=False,
        ),
        static=True,
    )
    ring = gate_ellipses(pred[have, :2], cov[have, :2, :2], float(series.gate_d2))
    strips = np.concatenate([ring, np.full((n, ring.shape[1], 1), ROAD_Z_M)], axis=2).astype(np.float32)
    rec.send_columns(
        paths.DETECTION_GATE, indexes=[time], columns=rr.LineStrips3D.columns(strips=list(strips)).partition(rows)
    )
    rec.log(
        paths.DETECTION_GATE,
        rr.LineStrips3D.from_fields(
            colors=[(*paths.PREDICTED_COLOR, 220)],
            radii=rr.Radius.ui_points(1.5),
            labels=[f"gate d2 = {series.gate_d2:.4g}"],
            show_labels=False,
        ),
        static=True,
    )


def _log_series(rec: rr.RecordingStream, rr: Any, series: DetectionSeries) -> None:
    t = np.asarray(series.t_ns, np.int64)
    err = relative_error(series)
    lo, hi = nees_band()
    counts = np.column_stack(
        [
            np.asarray(series.counts, np.float64),
            (np.asarray(series.associated_box) >= 0).astype(np.float64),
            np.asarray(series.visible, bool).astype(np.float64),
        ]
    )
    legend = ", ".join(f"{i} {name}" for i, name in enumerate(STATUS_NAMES))
    xy = rr.SeriesLines(colors=[(255, 110, 110), (110, 220, 110)], names=["x error (m)", "y error (m)"])
    yaw = rr.SeriesLines(colors=[(110, 160, 255)], names=["yaw error (deg)"])
    nees = rr.SeriesPoints(colors=[paths.ASSOCIATED_COLOR], names=["NEES (x, y, yaw)"], marker_sizes=[2.0])
    band = [rr.SeriesLines(colors=[paths.NEES_BAND_COLOR], names=[f"chi2(3) {q} %"], widths=[1.0]) for q in (2.5, 97.5)]
    boxes = rr.SeriesLines(
        colors=[paths.CANDIDATE_COLOR, paths.ASSOCIATED_COLOR, (80, 150, 255)],
        names=["boxes", "associated", "lead visible (truth)"],
        widths=[1.0, 1.5, 1.0],
    )
    status = rr.SeriesPoints(colors=[paths.PREDICTED_COLOR], names=[f"status ({legend})"], marker_sizes=[2.0])
    plots = (  # (entity, stamps, values: one series per column, style)
        (paths.DETECTION_ERROR_XY, t, err[:, :2], xy),
        (paths.DETECTION_ERROR_YAW, t, np.degrees(err[:, 2]), yaw),
        (paths.DETECTION_NEES, t, relative_nees(series), nees),
        (paths.DETECTION_NEES_LO, t[[0, -1]], np.full(2, lo), band[0]),
        (paths.DETECTION_NEES_HI, t[[0, -1]], np.full(2, hi), band[1]),
        (paths.DETECTION_COUNTS, t, counts, boxes),
        (paths.DETECTION_STATUS, t, np.asarray(series.status, np.float64), status),
    )
    for entity, stamps, values, style in plots:
        log_scalars(rec, rr, entity, stamps, values, style)
