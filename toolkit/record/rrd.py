"""Write one fuse run to a Rerun .rrd recording, for offline inspection in the Rerun viewer.

Every stream of a FuseResult goes in, bulk data columnar (`send_columns`, one chunk per entity and
component set: per-row logging is hundreds of times slower), on the timestamp timeline `gps_time`
(int64 ns), positions relative to `result.origin_enu_m` (Rerun stores float32: coordinates kilometres
from their origin would lose millimetres, UTM-sized ones centimetres). The entity layout is in
`rrd_paths`, the default layout of the viewer in `blueprint`. rerun is imported lazily: it is large
and slow to import.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError, ToolkitError, write_error
from toolkit.io.atomic import atomic_output, check_writable
from toolkit.model import ErrorSeries, FuseResult, GpsTrack, PointCloudSeries, SensorDiagnostics
from toolkit.record import rrd_paths as paths
from toolkit.record.flatten import scalar_config
from toolkit.record.live import LiveTarget
from toolkit.record.rrd_columns import log_scalars, time_column
from toolkit.record.rrd_detection import log_detections, vehicle_model_of
from toolkit.sim.pairing import interpolate_poses
from toolkit.trajectory import Trajectory

if TYPE_CHECKING:
    import rerun as rr

BOXED_STREAMS = ("smart/ground_truth", "follower/ground_truth", "follower/node2")
BOX_LABELS = {"smart/ground_truth": "smart", "follower/ground_truth": "follower", "follower/node2": "node 2"}
VEHICLE_HALF_SIZE_M = (2.4, 0.95, 0.75)  # a mid-size sedan, for the vehicle boxes in the 3D view
LIVE_FLUSH_TIMEOUT_S = 120.0  # streaming to a live viewer: longest wait for the whole recording to be sent


@dataclass(frozen=True)
class RrdOptions:
    """How a recording is laid out; defaults keep a 300 s, 200 Hz run in a few tens of MB."""

    covariance_rate_hz: float = 1.0  # ellipsoids per second per fused stream; 0: none
    covariance_sigma: float = 3.0  # ellipsoid half axes = sigma * sqrt(eigenvalue)
    cloud_color: str = "height"  # LiDAR points coloured by "height" (body z) or "intensity"
    recording_id: str | None = None  # None: a fresh random id (two runs never merge in the viewer)


def write_rrd(
    path: Path | str | None,
    result: FuseResult,
    force: bool = True,
    options: RrdOptions | None = None,
    live: LiveTarget | None = None,
    name: Path | str | None = None,
) -> None:
    """Write `result` to `path` (.rrd) atomically (a temporary name in the same folder, renamed on success) and
    stream the same recording, blueprint included, to the live viewers of `live` (rerun's tee of sinks); `path`
    None: stream only.

    Raises OutputExistsError when `path` exists and not `force`, InputError when `result` holds no
    stream, ToolkitError when the file cannot be written or a viewer does not take the whole recording.
    `name`: the file named in messages (default `path`; a caller writing a temporary name gives the final one).
    """
    opts = options or RrdOptions()
    urls = live.urls() if live is not None else ()
    if path is None and not urls:
        raise ValueError("write_rrd needs a path or a live target")
    target = Path(path) if path is not None else None
    shown = Path(name) if name is not None else target
    if target is not None:
        check_writable(target, force)
    if not any(len(tr) for tr in result.streams.values()):
        raise InputError("nothing to record: the fuse result holds no poses")
    origin = np.asarray(result.origin_enu_m, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise InputError(f"origin_enu_m must be 3 finite numbers, got {result.origin_enu_m!r}")
    # rerun's native logger would print its own lines about a failed write; the failure is raised below instead
    os.environ.setdefault("RUST_LOG", "off")
    import rerun as rr  # lazy: ~0.4 s and hundreds of MB

    from toolkit.record.blueprint import fuse_blueprint

    def record(tmp: Path | None) -> None:
        rec = rr.RecordingStream("toolkit_fuse", recording_id=opts.recording_id)
        try:
            if live is not None and live.spawn:
                rec.spawn(port=live.spawn_port, connect=False)  # reuses a viewer already on the port
            sinks = [rr.GrpcSink(url) for url in urls] + ([rr.FileSink(tmp)] if tmp is not None else [])
            rec.set_sinks(*sinks, default_blueprint=fuse_blueprint(result))
            _log_result(rec, rr, result, opts)
            # a finite timeout: with none, a gRPC sink whose viewer went away mid-run makes flush wait forever
            rec.flush(timeout_sec=LIVE_FLUSH_TIMEOUT_S) if urls else rec.flush()
        except RuntimeError as err:
            if urls:  # the gRPC client's: a viewer went away, or never came up
                raise ToolkitError(
                    f"cannot stream the recording to {', '.join(urls)}: {str(err).splitlines()[0]}"
                ) from err
            # rerun's file sink died (its thread hides the OS error: ENOSPC, EFBIG)
            raise ToolkitError(
                f"cannot write {shown}: the recording's file writer stopped ({err}); the disk may be full or "
                "the file too large: free some space or write elsewhere"
            ) from None
        finally:
            rec.disconnect()

    if target is None:
        record(None)
        return
    try:
        with atomic_output(target, force) as tmp:
            tmp.write_bytes(b"")  # fail here, with the OS's reason, rather than inside the rerun sink
            record(tmp)
            if tmp.stat().st_size == 0:
                raise ToolkitError(f"cannot write {shown}: the recording came out empty")
    except OSError as err:
        raise write_error(err, shown) from err
    except RuntimeError as err:  # rerun's file writer stopped (a full disk, a file-size limit): nothing published
        raise ToolkitError(
            f"cannot write {shown}: the recording's file writer failed ({err}); is the disk full?"
        ) from err


# --- pure array helpers (tested without rerun) ---------------------------------------------------------------


def local_positions(p: np.ndarray, origin_enu_m: np.ndarray) -> np.ndarray:
    """(N, 3) float32 positions relative to the local origin (subtracted in float64 first)."""
    return (np.asarray(p, np.float64) - np.asarray(origin_enu_m, np.float64).reshape(1, 3)).astype(np.float32)


def decimate_by_period(t_ns: np.ndarray, period_ns: int) -> np.ndarray:
    """Indices of the first sample in each `period_ns` (> 0) bucket counted from the first stamp (sorted input)."""
    t = np.asarray(t_ns, np.int64)
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    _, first = np.unique((t - t[0]) // int(period_ns), return_index=True)
    return first.astype(np.int64)


def ellipsoid_axes(cov3: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (N, 3) and rotations (N, 4, xyzw) of the `sigma` ellipsoids of (N, 3, 3) covariances.

    cov = R diag((h / sigma)^2) R^T with R the rotation of the returned quaternion.
    """
    c = np.asarray(cov3, np.float64)
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    w, v = np.linalg.eigh(c)
    flip = np.linalg.det(v) < 0  # eigenvector basis must be a rotation, not a reflection
    v[flip, :, 2] *= -1.0
    half = sigma * np.sqrt(np.clip(w, 0.0, None))
    return half, geo.matrix_to_quat(v)


def covariance_rows(traj: Trajectory, rate_hz: float) -> np.ndarray:
    """Rows of `traj` that get an ellipsoid: finite position covariance, decimated to `rate_hz` (0: none)."""
    if traj.cov is None or len(traj) == 0 or not rate_hz > 0:
        return np.zeros(0, dtype=np.int64)
    finite = np.flatnonzero(np.all(np.isfinite(traj.cov[:, :3, :3]), axis=(1, 2)))
    return finite[decimate_by_period(traj.t_ns[finite], max(1, round(1e9 / rate_hz)))]


# a perceptually ordered colour ramp (dark blue -> cyan -> green -> yellow -> red), for heights and intensities
RAMP = np.array([(48, 18, 59), (40, 120, 230), (30, 210, 200), (120, 250, 90), (245, 200, 40), (225, 60, 20)], float)


def ramp_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N, 3) uint8 colours of `values` on RAMP, lo -> its first colour, hi -> its last (clipped)."""
    v = np.asarray(values, np.float64)
    f = np.clip((v - lo) / (hi - lo) if hi > lo else np.zeros_like(v), 0.0, 1.0) * (len(RAMP) - 1)
    knots = np.arange(len(RAMP))
    return np.column_stack([np.interp(f, knots, RAMP[:, c]) for c in range(3)]).round().astype(np.uint8)


def cloud_colors(cloud: PointCloudSeries, by: str) -> np.ndarray:
    """Per-point colours of a series: by body-frame height or by intensity, over their 1-99 % range."""
    values = cloud.xyz_m[:, 2] if by == "height" else cloud.intensity
    if len(values) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(values, [1.0, 99.0])
    return ramp_colors(values, float(lo), float(hi))


def measurement_stream(sensor: str) -> str | None:
    """The FuseResult stream whose poses a sensor input of an EKF node consumed (for placing gated points)."""
    s = sensor.lower()
    if "percep" in s:
        return "follower/perceived"
    if "raw" in s or "odom" in s:
        return "follower/noisy_raw"
    return None


# --- logging ---------------------------------------------------------------------------------------------------


def _log_result(rec: rr.RecordingStream, rr: Any, result: FuseResult, opts: RrdOptions) -> None:
    starts = [int(tr.t_ns.min()) for tr in result.streams.values() if len(tr)]
    rec.send_recording_start_time_nanos(min(starts))
    rec.send_recording_name("toolkit fuse")
    rec.log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    origin = np.asarray(result.origin_enu_m, np.float64).reshape(3)
    ordered = [s for s in paths.STREAMS if s in result.streams]
    ordered += sorted(s for s in result.streams if s not in paths.STREAMS)
    for name in ordered:
        traj = result.streams[name]
        if len(traj) == 0:
            continue
        if not traj.is_sorted():
            traj = traj.sorted()
        _log_stream(rec, rr, name, traj, origin)
        if name in paths.FUSED_STREAMS:  # the estimates get covariance ellipsoids
            _log_covariance(rec, rr, name, traj, opts)
    for name, err in result.errors.items():
        _log_error(rec, rr, name, err)
    for name, diag in result.diagnostics.items():
        _log_diagnostics(rec, rr, name, diag, result, origin)
    for name, track in result.gps.items():
        _log_gps(rec, rr, name, track)
    for name, cloud in result.clouds.items():
        _log_cloud(rec, rr, name, cloud, opts.cloud_color, result)
    if result.detections is not None:
        log_placement(rec, rr, paths.DETECTION_3D, result, result.detections.t_ns)
        log_detections(rec, rr, result.detections, vehicle_model_of(result.config))
    _log_run_info(rec, rr, result)


def _log_stream(rec: rr.RecordingStream, rr: Any, name: str, traj: Trajectory, origin: np.ndarray) -> None:
    color = paths.stream_color(name)
    p = local_positions(traj.p, origin)
    measured = name in paths.MEASUREMENT_STREAMS
    width = 2.5 if name.endswith("ground_truth") else 0.75 if measured else 1.5
    line_color = (*color, 90) if measured else color  # noisy measurements: faint, the estimates read on top
    rec.log(
        paths.path_entity(name),
        rr.LineStrips3D([p], colors=[line_color], radii=rr.Radius.ui_points(width), labels=[name], show_labels=False),
        static=True,
    )
    time = time_column(rr, traj.t_ns)
    q = np.asarray(traj.q, np.float32)
    rec.send_columns(
        paths.pose_entity(name), indexes=[time], columns=rr.Transform3D.columns(translation=p, quaternion=q)
    )
    if measured:
        rec.send_columns(paths.points_entity(name), indexes=[time], columns=rr.Points3D.columns(positions=p))
        rec.log(
            paths.points_entity(name),
            rr.Points3D.from_fields(colors=[color], radii=rr.Radius.ui_points(2.5)),
            static=True,
        )
    rec.log(paths.pose_entity(name), rr.TransformAxes3D(1.0), static=True)
    if name in BOXED_STREAMS:
        truth = name.endswith("ground_truth")  # truths: wireframes; an estimate: a translucent body inside them
        rec.log(
            paths.body_entity(name),
            rr.Boxes3D(
                half_sizes=[VEHICLE_HALF_SIZE_M],
                centers=[[0.0, 0.0, VEHICLE_HALF_SIZE_M[2]]],
                colors=[color if truth else (*color, 150)],
                radii=rr.Radius.ui_points(2.0 if truth else 1.5),
                fill_mode=rr.components.FillMode.MajorWireframe
                if truth
                else rr.components.FillMode.TransparentFillMajorWireframe,
                labels=[BOX_LABELS.get(name, name)],
                show_labels=truth,
            ),
            static=True,
        )


def log_placement(rec: rr.RecordingStream, rr: Any, entity: str, result: FuseResult, t_ns: np.ndarray) -> None:
    """A Transform3D per stamp on `entity`: the pose then (interpolated; the nearest end outside its span) of the
    vehicle whose body frame the clouds and detections are in (rrd_paths.CLOUD_CARRIER), so body-frame data logged
    at the same stamps stays where it was seen while the carrier drives on (a 1 Hz cloud must not ride along for a
    second); nothing when the result has no such stream."""
    traj = result.streams.get(paths.CLOUD_CARRIER)
    if traj is None or len(traj) == 0:
        return
    _valid, p, q = interpolate_poses(traj if traj.is_sorted() else traj.sorted(), np.asarray(t_ns, np.int64))
    p = local_positions(p, result.origin_enu_m)
    placed = rr.Transform3D.columns(translation=p, quaternion=q.astype(np.float32))
    rec.send_columns(entity, indexes=[time_column(rr, t_ns)], columns=placed)


def _log_cloud(
    rec: rr.RecordingStream, rr: Any, name: str, cloud: PointCloudSeries, by: str, result: FuseResult
) -> None:
    """One row per revolution (columnar: Points3D partitioned by the revolutions' point counts), placed at the
    follower's pose at the revolution's stamp."""
    if len(cloud.t_ns) == 0:
        return
    entity = paths.cloud_entity(name)
    counts = np.asarray(cloud.counts, np.int64)
    log_placement(rec, rr, paths.cloud_frame_entity(name), result, cloud.t_ns)
    rec.send_columns(
        entity,
        indexes=[time_column(rr, cloud.t_ns)],
        columns=rr.Points3D.columns(
            positions=np.ascontiguousarray(cloud.xyz_m, np.float32), colors=cloud_colors(cloud, by)
        ).partition(counts),
    )
    rec.log(entity, rr.Points3D.from_fields(radii=rr.Radius.ui_points(1.5)), static=True)


def _log_covariance(rec: rr.RecordingStream, rr: Any, name: str, traj: Trajectory, opts: RrdOptions) -> None:
    rows = covariance_rows(traj, opts.covariance_rate_hz)
    if len(rows) == 0:
        return
    # Expressed in the estimate's own frame, so the ellipsoid rides with the vehicle between updates.
    r_body = geo.quat_to_matrix(traj.q[rows])
    cov_body = np.swapaxes(r_body, 1, 2) @ traj.cov[rows, :3, :3] @ r_body
    half, quat = ellipsoid_axes(cov_body, opts.covariance_sigma)
    entity = paths.covariance_entity(name)
    rec.send_columns(
        entity,
        indexes=[time_column(rr, traj.t_ns[rows])],
        columns=rr.Ellipsoids3D.columns(half_sizes=half.astype(np.float32), quaternions=quat.astype(np.float32)),
    )
    rec.log(
        entity,
        rr.Ellipsoids3D.from_fields(
            colors=[(*paths.stream_color(name), 110)],
            line_radii=rr.Radius.ui_points(1.0),
            fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
        ),
        static=True,
    )


def _log_error(rec: rr.RecordingStream, rr: Any, name: str, err: ErrorSeries) -> None:
    color = paths.stream_color(err.name or name)
    # the raw measurements' errors dwarf the estimates' ones: listed in the legend, hidden until clicked
    shown = [not any(s.endswith(f"/{name}") for s in paths.MEASUREMENT_STREAMS)]
    style = rr.SeriesLines(colors=[color], names=[name], widths=[1.5], visible_series=shown)
    log_scalars(rec, rr, paths.translation_error_entity(name), err.t_ns, err.trans_err_m, style)
    log_scalars(rec, rr, paths.yaw_error_entity(name), err.t_ns, np.degrees(err.yaw_err_rad), style)


def _log_diagnostics(
    rec: rr.RecordingStream, rr: Any, name: str, diag: SensorDiagnostics, result: FuseResult, origin: np.ndarray
) -> None:
    color = paths.stream_color(name)
    nis_style = rr.SeriesLines(colors=[color], names=[f"{name} NIS"])
    log_scalars(rec, rr, paths.nis_entity(name), diag.t_ns, diag.nis, nis_style)
    gated = np.asarray(diag.gated, bool).reshape(-1)
    if gated.any():
        style = rr.SeriesPoints(
            colors=[paths.GATED_COLOR], names=[f"{name} gated"], markers=["cross"], marker_sizes=[4.0]
        )
        log_scalars(rec, rr, paths.nis_gated_entity(name), diag.t_ns[gated], diag.nis[gated], style)
        _log_gated_points(rec, rr, name, diag.t_ns[gated], result, origin)
    innovation = np.asarray(diag.innovation, np.float64).reshape(len(diag.t_ns), -1)
    k = innovation.shape[1]  # one entity per sensor, k scalars per row: 6x fewer rows than an entity each
    names = [f"{name} {diag.labels[j] if j < len(diag.labels) else j}" for j in range(k)]
    colors = [INNOVATION_COLORS[j % len(INNOVATION_COLORS)] for j in range(k)]
    style = rr.SeriesLines(colors=colors, names=names, widths=[1.0] * k)
    log_scalars(rec, rr, paths.innovation_entity(name), diag.t_ns, innovation, style)


INNOVATION_COLORS = ((255, 110, 110), (110, 220, 110), (110, 160, 255), (255, 200, 80), (220, 120, 255), (80, 220, 220))


def _log_gated_points(
    rec: rr.RecordingStream, rr: Any, name: str, t_gated: np.ndarray, result: FuseResult, origin: np.ndarray
) -> None:
    """Gated measurements as static 3D points, where their poses can be found in the consumed stream."""
    source = measurement_stream(name)
    traj = result.streams.get(source) if source else None
    if traj is None or len(traj) == 0:
        return
    traj = traj if traj.is_sorted() else traj.sorted()
    i = np.clip(np.searchsorted(traj.t_ns, t_gated), 0, len(traj) - 1)
    hit = traj.t_ns[i] == t_gated
    if not hit.any():
        return
    rec.log(
        paths.gated_entity(name),
        rr.Points3D(
            local_positions(traj.p[i[hit]], origin), colors=[paths.GATED_COLOR], radii=rr.Radius.ui_points(2.5)
        ),
        static=True,
    )


def _log_gps(rec: rr.RecordingStream, rr: Any, name: str, track: GpsTrack) -> None:
    latlon = np.column_stack([track.lat_deg, track.lon_deg]).astype(np.float64)
    keep = np.isfinite(latlon).all(axis=1)
    if not keep.any():
        return
    latlon = latlon[keep]
    color = paths.stream_color(name)
    rec.log(
        paths.gps_track_entity(name),
        rr.GeoLineStrings(lat_lon=[latlon], colors=[color], radii=rr.Radius.ui_points(2.0)),
        static=True,
    )
    entity = paths.gps_position_entity(name)
    rec.send_columns(
        entity, indexes=[time_column(rr, np.asarray(track.t_ns)[keep])], columns=rr.GeoPoints.columns(positions=latlon)
    )
    rec.log(entity, rr.GeoPoints.from_fields(colors=[color], radii=rr.Radius.ui_points(7.0)), static=True)


def _log_run_info(rec: rr.RecordingStream, rr: Any, result: FuseResult) -> None:
    metrics = {k: float(v) for k, v in result.metrics.items()}
    if metrics:
        rec.send_property("metrics", rr.AnyValues(**metrics))
    flat = scalar_config(result.config)
    if flat:
        rec.send_property("config", rr.AnyValues(**flat))
    east, north, up = (float(v) for v in np.asarray(result.origin_enu_m, np.float64).reshape(3))
    rec.send_property("origin", rr.AnyValues(east_m=east, north_m=north, up_m=up))
    rec.log(paths.METRICS_DOC, rr.TextDocument(_metrics_markdown(result), media_type="text/markdown"), static=True)
    rec.log(paths.CONFIG_DOC, rr.TextDocument(_config_markdown(result.config), media_type="text/markdown"), static=True)


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "n/a"
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else f"{v:.4g}"


def _metrics_markdown(result: FuseResult) -> str:
    lines = ["# Metrics", "", "| metric | value |", "|---|---|"]
    headline = sorted(result.metrics, key=lambda k: ("rmse" not in k, "count" not in k and "gated" not in k))
    lines += [f"| {k} | {_fmt(float(result.metrics[k]))} |" for k in headline]
    if result.timings_s:
        lines += ["", "# Wall time (s)", "", "| stage | s |", "|---|---|"]
        lines += [f"| {k} | {_fmt(float(v))} |" for k, v in result.timings_s.items()]
    lines += ["", "# Streams", "", "| stream | poses | duration (s) |", "|---|---|---|"]
    lines += [f"| {k} | {len(tr)} | {tr.duration_s:.1f} |" for k, tr in result.streams.items()]
    lines += ["", f"Positions relative to the local origin ENU {np.round(result.origin_enu_m, 3).tolist()} m."]
    return "\n".join(lines) + "\n"


def _config_markdown(config: Mapping[str, Any]) -> str:
    try:
        import tomli_w

        text, lang = tomli_w.dumps(_plain(config)), "toml"
    except (TypeError, ValueError):
        text, lang = json.dumps(config, indent=2, default=str), "json"
    return f"# Resolved configuration\n\n```{lang}\n{text}```\n"


def _plain(value: Any) -> Any:
    """Config values as TOML-serializable Python types (numpy scalars and arrays, tuples, paths)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple | np.ndarray):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value
