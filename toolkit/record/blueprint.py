"""Default viewer layout of a fuse recording, so it opens ready to read.

Left: a 3D view riding with the follower (its ground-truth frame is the view's origin, so the camera
follows it through the run; its LiDAR point clouds and detected boxes, when recorded, show where it saw them) with a
tab for the whole run, above the map of the GPS tracks. Right: translation and yaw error over time, then tabs
with LiDAR detection (when the run detected), NIS and innovations per sensor and the run's metrics and config.
The time cursor opens at the end of the run (converged filters, every plot drawn).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from toolkit.model import DetectionSeries, FuseResult
from toolkit.record import rrd_paths as paths

if TYPE_CHECKING:
    import rerun.blueprint as rrb

FOLLOW_STREAM = "follower/ground_truth"  # the 3D view rides along with this vehicle's frame
EYE_IN_BODY_M = (-10.0, -7.0, 8.0)  # initial eye: behind, right of and above the follower (FLU)
LOOK_IN_BODY_M = (6.0, 0.0, 0.0)  # between the follower and a leader some 20 m ahead
# with LiDAR detection: higher and looking further ahead, the lead's boxes and gate in the middle of the view
EYE_DETECTION_M = (-12.0, -12.0, 13.0)
LOOK_DETECTION_M = (14.0, -11.0, 0.0)
# measurement points of the last seconds stay visible in the 3D view (a trail)
TRAIL_S = {"follower/noisy_raw": 1.0, "follower/perceived": 3.0}


def fuse_blueprint(result: FuseResult) -> rrb.Blueprint:
    """The blueprint for a recording of `result` (views only for what the result holds)."""
    import rerun.blueprint as rrb

    trails = {
        paths.points_entity(stream): rrb.VisibleTimeRanges(
            rrb.VisibleTimeRange(
                paths.TIMELINE,
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )
        )
        for stream, seconds in TRAIL_S.items()
        if stream in result.streams
    }
    follow = FOLLOW_STREAM if FOLLOW_STREAM in result.streams else next(iter(result.streams), None)
    detecting = result.detections is not None
    eye, look = (EYE_DETECTION_M, LOOK_DETECTION_M) if detecting else (EYE_IN_BODY_M, LOOK_IN_BODY_M)
    view3d = rrb.Spatial3DView(
        origin=paths.pose_entity(follow) if follow else paths.WORLD,
        # the noisy raw poses as a line are a zigzag hiding the rest: here only their trail of points
        contents=[f"/{paths.WORLD}/**", f"- /{paths.path_entity('follower/noisy_raw')}"],
        name=f"3D, riding with {follow} (ENU, local origin)",
        eye_controls=rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, position=eye, look_target=look, eye_up=(0.0, 0.0, 1.0)
        ),
        line_grid=rrb.LineGrid3D(visible=True, spacing=10.0, color=(90, 90, 90, 90)),
        overrides=trails,
    )
    overview = rrb.Spatial3DView(
        origin=paths.WORLD,
        # the point clouds and boxes belong to the close-up riding with the follower; from afar they hide the paths
        contents=[f"/{paths.WORLD}/**", f"- /{paths.CLOUDS}/**", f"- /{paths.DETECTION_3D}/**"],
        name="3D, whole run",
        line_grid=rrb.LineGrid3D(visible=True, spacing=50.0, color=(90, 90, 90, 90)),
    )
    left: list = [rrb.Tabs(view3d, overview, active_tab=0)]
    if result.gps:
        left.append(rrb.MapView(origin=paths.MAP, name="GPS tracks", zoom=16.0))
    left_col = rrb.Vertical(*left, row_shares=[5, 2]) if len(left) > 1 else left[0]

    legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=True)
    right: list = []
    if result.errors:
        right.append(
            rrb.TimeSeriesView(origin=paths.TRANSLATION_ERROR, name="Translation error (m)", plot_legend=legend)
        )
        right.append(rrb.TimeSeriesView(origin=paths.YAW_ERROR, name="Yaw error (deg)", plot_legend=legend))
    tabs: list = [detection_tab(result.detections, legend)] if result.detections is not None else []
    sensors = sorted(result.diagnostics, key=_sensor_rank)
    for entity, title in ((paths.nis_entity, "NIS"), (paths.innovation_entity, "Innovation")):
        tabs += [rrb.TimeSeriesView(origin=entity(s), name=f"{title} {s}", plot_legend=legend) for s in sensors]
    tabs.append(rrb.TextDocumentView(origin=paths.METRICS_DOC, name="Metrics"))
    tabs.append(rrb.TextDocumentView(origin=paths.CONFIG_DOC, name="Config"))
    right.append(rrb.Tabs(*tabs, active_tab=0))
    # with detection, its three plots share the tabs' row: a larger one
    last = 2.4 if result.detections is not None else 1.2
    right_col = rrb.Vertical(*right, row_shares=[1] * (len(right) - 1) + [last])

    return rrb.Blueprint(
        rrb.Horizontal(left_col, right_col, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=paths.TIMELINE, play_state="following"),
        collapse_panels=False,
    )


def detection_tab(series: DetectionSeries, legend: rrb.PlotLegend) -> rrb.Vertical:
    """LiDAR detection over time: the associated relative pose's error against the truth, its NEES inside the
    chi-square band, and what each revolution gave (boxes, association, the lead's visibility, the status).
    The y ranges are set from the data (the viewer's own fit of a small plot can miss most of it)."""
    import rerun.blueprint as rrb

    from toolkit.record.rrd_detection import nees_band, relative_error, relative_nees

    err = relative_error(series)
    err = np.column_stack([err[:, :2], np.degrees(err[:, 2])])
    err = np.abs(err[np.isfinite(err)])
    err_max = 1.15 * max(0.25, float(err.max(initial=0.0)))
    nees = relative_nees(series)
    nees = nees[np.isfinite(nees)]
    nees_max = 1.15 * max(nees_band()[1], float(np.percentile(nees, 98.0)) if len(nees) else 0.0)
    boxes_max = float(np.max(series.counts, initial=0))
    error = [f"/{paths.DETECTION_ERROR_XY}", f"/{paths.DETECTION_ERROR_YAW}"]
    counts = [f"/{paths.DETECTION_COUNTS}", f"/{paths.DETECTION_STATUS}"]
    views = (  # (contents, title, y range)
        (error, "Relative pose error (m, deg)", (-err_max, err_max)),
        ([f"/{paths.DETECTION}/nees/**"], "Relative pose NEES (3 DoF), chi2(3) 95 % band", (0.0, nees_max)),
        (counts, "Per revolution: boxes, associated, lead visible, status", (-0.5, max(4.5, boxes_max + 1.0))),
    )
    plots = [
        rrb.TimeSeriesView(
            origin=paths.DETECTION, contents=c, name=n, plot_legend=legend, axis_y=rrb.ScalarAxis(range=y)
        )
        for c, n, y in views
    ]
    return rrb.Vertical(*plots, name="Detection")


def _sensor_rank(sensor: str) -> tuple[int, str]:
    """Tabs order: the perception input (the paper's point), then node 2, node 1, the baseline, the rest."""
    for rank, key in enumerate(("perception", "node2", "node1", "baseline")):
        if key in sensor:
            return rank, sensor
    return 9, sensor
