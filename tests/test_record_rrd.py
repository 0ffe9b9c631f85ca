"""The .rrd recording of a fuse run: written with real rerun, read back with rerun.chunk.RrdReader, verified
by the `rerun rrd verify` binary; every stream present with the right rows and values."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.errors import InputError, OutputExistsError, ToolkitError
from toolkit.ford.schema import ORIGIN_LAT_DEG, ORIGIN_LON_DEG
from toolkit.io.rrd_read import (
    inspect_rrd,
    read_entity,
    read_properties,
    summarize_rrd,
)
from toolkit.model import ErrorSeries, FuseResult, GpsTrack, SensorDiagnostics
from toolkit.record import rrd_paths as paths
from toolkit.record.flatten import scalar_config
from toolkit.record.rrd import (
    RrdOptions,
    covariance_rows,
    decimate_by_period,
    ellipsoid_axes,
    write_rrd,
)
from toolkit.trajectory import Trajectory

T0_NS = 1_500_000_000_123_456_789  # 2017-07-14, GPS-timeline-like absolute stamps
OFFSET_M = np.array([1234.5, -5678.25, 180.0])  # far from the map origin: float32 would lose cm without a local origin


def blueprint_views(path: Path | str) -> dict[str, str]:
    """View id -> view class ("3D", "TimeSeries", "Map", ...) of the recording's default blueprint (rerun's reader)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():  # a stream saved as it arrived has no footer: read by a scan, fine here
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(Path(path))
    views: dict[str, str] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            cls = rb.column("ViewBlueprint:class_identifier").to_pylist()[-1]
            views[chunk.entity_path] = cls[0] if isinstance(cls, list) else cls
    return views


def _road(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth planar road by arc length s (m): positions (N, 3) and heading (rad)."""
    ds = 0.5
    grid = np.arange(0.0, s.max() + 60.0, ds)
    heading_grid = 0.6 * np.sin(grid / 90.0) + grid / 500.0
    xy = np.column_stack([np.cumsum(np.cos(heading_grid)) * ds, np.cumsum(np.sin(heading_grid)) * ds])
    x = np.interp(s, grid, xy[:, 0])
    y = np.interp(s, grid, xy[:, 1])
    z = 0.02 * s
    return np.column_stack([x, y, z]) + OFFSET_M, np.interp(s, grid, heading_grid)


def _traj(t_ns: np.ndarray, p: np.ndarray, yaw: np.ndarray, cov: np.ndarray | None = None) -> Trajectory:
    return Trajectory(t_ns=t_ns, p=p, q=geo.quat_from_yaw(yaw), cov=cov)


def _pose_cov(yaw: np.ndarray, sx: np.ndarray, sy: np.ndarray) -> np.ndarray:
    """6x6 covariances whose position block is anisotropic and turned with the heading."""
    n = len(yaw)
    cov = np.zeros((n, 6, 6))
    r = geo.quat_to_matrix(geo.quat_from_yaw(yaw))
    d = np.zeros((n, 3, 3))
    d[:, 0, 0], d[:, 1, 1], d[:, 2, 2] = sx**2, sy**2, 0.05**2
    cov[:, :3, :3] = r @ d @ np.swapaxes(r, 1, 2)
    cov[:, 3:, 3:] = np.eye(3) * 0.01**2
    return cov


def sample_result(duration_s: float = 20.0, rate_hz: float = 200.0, seed: int = 7) -> FuseResult:
    """A FuseResult of two vehicles on a smooth road with noisy streams, covariances, diagnostics and GPS."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    dt_ns = int(1e9 / rate_hz)
    t_f = T0_NS + np.arange(n, dtype=np.int64) * dt_ns + rng.integers(-20_000, 20_000, n)
    t_s = T0_NS + 1_700_000 + np.arange(n, dtype=np.int64) * dt_ns + rng.integers(-20_000, 20_000, n)
    speed = 12.0 + 2.0 * np.sin(np.arange(n) / rate_hz / 7.0)
    s_f = np.cumsum(speed) / rate_hz
    p_f, yaw_f = _road(s_f)
    p_s, yaw_s = _road(s_f + 20.0)
    walk = np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0) * np.array([1.0, 1.0, 0.0])
    noisy = p_f + walk + rng.normal(0.0, 0.8, (n, 3)) * np.array([1.0, 1.0, 0.0])
    k = np.arange(0, n, max(1, int(rate_hz // 5)))  # perception at ~5 Hz
    perceived = p_f[k] + rng.normal(0.0, 0.3, (len(k), 3)) * np.array([1.0, 1.0, 0.0])
    yaw_noisy = yaw_f + rng.normal(0.0, 0.03, n)
    wave = 0.3 + 0.1 * np.sin(np.arange(n) / rate_hz)
    streams = {
        "smart/ground_truth": _traj(t_s, p_s, yaw_s),
        "smart/raw": _traj(t_s, p_s + rng.normal(0.0, 0.05, (n, 3)), yaw_s + rng.normal(0.0, 0.005, n)),
        "follower/ground_truth": _traj(t_f, p_f, yaw_f),
        "follower/raw": _traj(t_f, p_f + rng.normal(0.0, 0.05, (n, 3)), yaw_f),
        "follower/noisy_raw": _traj(t_f, noisy, yaw_noisy),
        "follower/perceived": _traj(t_f[k], perceived, yaw_f[k] + rng.normal(0.0, 0.02, len(k))),
        "follower/node1": _traj(t_f, p_f + walk, yaw_f + 0.01, _pose_cov(yaw_f, 0.2 + 0.05 * s_f / 100, 0.1 + 0 * s_f)),
        "follower/node2": _traj(t_f, p_f + 0.2 * walk, yaw_f - 0.005, _pose_cov(yaw_f, wave, 0.15 + 0 * wave)),
        "follower/baseline": _traj(
            t_f, p_f + walk * 1.1, yaw_f + 0.02, _pose_cov(yaw_f, 0.25 + 0 * wave, 0.2 + 0 * wave)
        ),
    }
    errors = {}
    for name in ("node1", "node2", "baseline"):
        est = streams[f"follower/{name}"]
        errors[name] = ErrorSeries(
            name=name,
            t_ns=est.t_ns,
            trans_err_m=np.linalg.norm(est.p - p_f, axis=1),
            yaw_err_rad=geo.wrap_angle(est.yaw() - yaw_f),
        )
    innov_p = rng.normal(0.0, 0.4, (len(k), 3))
    innov_p[::7, 2] = np.nan  # a component left out of some updates
    nis_p = np.nansum(innov_p**2, axis=1) / 0.16
    innov_r = rng.normal(0.0, 0.1, (n, 2))
    innov_r[0] = np.nan  # the first raw pose only initializes the filter: no innovation at all
    nis_r = np.nansum(innov_r**2, axis=1) / 0.01
    diagnostics = {
        "node2/perception": SensorDiagnostics(
            "node2/perception", t_f[k], ("x", "y", "yaw"), innov_p, nis_p, nis_p > 7.81
        ),
        "node2/raw": SensorDiagnostics("node2/raw", t_f, ("x", "y"), innov_r, nis_r, nis_r > 9.21),
    }
    gps = {}
    for name, t, p in (("smart", t_s, p_s), ("follower", t_f, p_f)):
        g = geo.enu_to_geodetic(p[::2], ORIGIN_LAT_DEG, ORIGIN_LON_DEG)
        gps[name] = GpsTrack(name, t[::2], g[:, 0], g[:, 1], g[:, 2])
    return FuseResult(
        streams=streams,
        errors=errors,
        diagnostics=diagnostics,
        gps=gps,
        metrics={"node2_trans_rmse_m": 0.31, "baseline_trans_rmse_m": 0.87, "perceived_used": float(len(k))},
        timings_s={"filter": 0.12},
        config={"seed": seed, "noise": {"sigma_raw_m": 0.8, "gamma_raw_rad": 0.03}, "rates": [200, 5]},
        origin_enu_m=p_f[0].copy(),
    )


def pipeline_result(cache: Path) -> FuseResult:
    """A real `fuse` run (toolkit.fuse) on a short generated scenario, with outliers that the gate rejects."""
    import os

    from toolkit import fuse
    from toolkit.config import load_config

    cfg = load_config(
        overrides=[
            "input.scenario_duration_s=20",
            "perception.outlier_fraction=0.05",
            "node2.pose1_rejection_threshold=5",
            "decimate.perception_keep_every=4",
        ]
    )
    old = os.environ.get("TOOLKIT_CACHE_DIR")
    os.environ["TOOLKIT_CACHE_DIR"] = str(cache)
    try:
        return fuse.run_fuse(fuse.prepare_input(None, cfg), cfg)
    finally:
        if old is None:
            del os.environ["TOOLKIT_CACHE_DIR"]
        else:
            os.environ["TOOLKIT_CACHE_DIR"] = old


@pytest.fixture(scope="module", params=["synthetic", "pipeline"])
def result(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> FuseResult:
    if request.param == "synthetic":
        return sample_result()
    return pipeline_result(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, result: FuseResult) -> Path:
    out = tmp_path_factory.mktemp("rrd") / "run.rrd"
    write_rrd(out, result, force=False)
    return out


@pytest.fixture(scope="module")
def synthetic() -> FuseResult:
    return sample_result(duration_s=5.0)


def _local(p: np.ndarray, result: FuseResult) -> np.ndarray:
    return np.asarray(p, np.float64) - np.asarray(result.origin_enu_m, np.float64)


def _close_f32(actual: np.ndarray, expected: np.ndarray) -> None:
    """Equal within float32 rounding of the expected float64 values."""
    assert actual.dtype == np.float32
    np.testing.assert_allclose(actual.astype(np.float64), expected, rtol=2e-7, atol=1e-6)


# --- pure helpers --------------------------------------------------------------------------------------------


def test_ellipsoid_axes_reconstruct_the_covariance() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2) + 1e-3 * np.eye(3)
    half, quat = ellipsoid_axes(cov, sigma=3.0)
    r = geo.quat_to_matrix(quat)
    assert np.allclose(np.linalg.det(r), 1.0)
    back = r @ (np.eye(3) * (half / 3.0)[:, None, :] ** 2) @ np.swapaxes(r, 1, 2)
    assert np.allclose(back, cov, atol=1e-10)
    # an axis-aligned case by hand: sigma_x = 2, sigma_y = 0.5 -> half axes 6 and 1.5 (sigma 3)
    h, _ = ellipsoid_axes(np.diag([4.0, 0.25, 1.0])[None], 3.0)
    assert np.allclose(np.sort(h[0]), [1.5, 3.0, 6.0])


def test_decimate_by_period_keeps_first_of_each_bucket() -> None:
    t = np.array([0, 10, 990, 1000, 1500, 2999, 3000, 7000], dtype=np.int64)
    assert decimate_by_period(t, 1000).tolist() == [0, 3, 5, 6, 7]
    assert decimate_by_period(t[:0], 1000).tolist() == []


def test_scalar_config_names_nested_keys() -> None:
    flat = scalar_config({"a": {"b": 1, "c": {"d": "x"}}, "e": [1, 2], "f": np.float64(0.5), "g": None})
    assert flat == {"a.b": 1, "a.c.d": "x", "e": "[1, 2]", "f": 0.5}


# --- the recording read back (a synthetic result and a real pipeline run) ----------------------------------------


def test_every_stream_has_its_poses_and_path(recording: Path, result: FuseResult) -> None:
    from toolkit.evaluate.metric_names import OPTIONAL_STREAM_PREFIXES

    optional = set(OPTIONAL_STREAM_PREFIXES.values())  # the smoother's stream: only with [smoother] on
    assert set(paths.STREAMS) - optional <= set(result.streams) <= set(paths.STREAMS)
    counts = summarize_rrd(recording)
    for name in result.streams:
        traj = result.streams[name]
        pose = read_entity(recording, paths.pose_entity(name))
        assert counts["/" + paths.pose_entity(name)] == len(traj) > 0
        assert np.array_equal(pose.t, traj.t_ns)  # int64 ns kept exactly on the gps_time timeline
        _close_f32(pose.components["Transform3D:translation"].values, _local(traj.p, result))
        np.testing.assert_allclose(pose.components["Transform3D:quaternion"].values, traj.q, atol=1e-6)
        strip = read_entity(recording, paths.path_entity(name), static=True).components["LineStrips3D:strips"]
        assert strip.lengths.tolist() == [1]
        _close_f32(strip.values, _local(traj.p, result))
    for name in paths.MEASUREMENT_STREAMS:
        pts = read_entity(recording, paths.points_entity(name))
        assert np.array_equal(pts.t, result.streams[name].t_ns)
        _close_f32(pts.components["Points3D:positions"].values, _local(result.streams[name].p, result))


def test_positions_are_relative_to_the_local_origin(recording: Path, result: FuseResult) -> None:
    traj = result.streams["follower/ground_truth"]
    pose = read_entity(recording, paths.pose_entity("follower/ground_truth"))
    p = pose.components["Transform3D:translation"].values.astype(np.float64)
    np.testing.assert_allclose(p + result.origin_enu_m, traj.p, rtol=0, atol=1e-3)
    if np.abs(result.origin_enu_m).max() > 1000:  # the synthetic road lies kilometres from the map origin
        # in float32, the absolute coordinates would lose more than the local ones
        assert np.abs(traj.p.astype(np.float32) - traj.p).max() > 10 * np.abs(p - _local(traj.p, result)).max()


def test_covariance_ellipsoids_are_decimated_and_exact(recording: Path, result: FuseResult) -> None:
    for name in ("follower/node1", "follower/node2", "follower/baseline"):
        traj = result.streams[name]
        ell = read_entity(recording, paths.covariance_entity(name))
        # independent count: one ellipsoid per started second of the stream (default 1 Hz)
        seconds = (traj.t_ns - traj.t_ns[0]) // 1_000_000_000
        assert len(ell.t) == len(np.unique(seconds)) == len(covariance_rows(traj, 1.0))
        rows = np.searchsorted(traj.t_ns, ell.t)
        assert np.array_equal(traj.t_ns[rows], ell.t)
        assert np.array_equal(np.unique(seconds[rows]), np.unique(seconds))
        assert "Ellipsoids3D:centers" not in ell.components  # centred on the estimate: a child of its moving frame
        half = ell.components["Ellipsoids3D:half_sizes"].values.astype(np.float64)
        r_ell = geo.quat_to_matrix(ell.components["Ellipsoids3D:quaternions"].values.astype(np.float64))
        r = geo.quat_to_matrix(traj.q[rows]) @ r_ell  # ellipsoid axes -> body, then body -> world
        back = r @ (np.eye(3) * (half / 3.0)[:, None, :] ** 2) @ np.swapaxes(r, 1, 2)
        cov = traj.cov[rows, :3, :3]
        np.testing.assert_allclose(back, cov, rtol=1e-5, atol=1e-6 * np.abs(cov).max())
    assert "/" + paths.covariance_entity("follower/raw") not in summarize_rrd(recording)


def test_error_series_in_metres_and_degrees(recording: Path, result: FuseResult) -> None:
    assert {"node1", "node2", "baseline"} <= set(result.errors)
    for name, err in result.errors.items():
        te = read_entity(recording, paths.translation_error_entity(name))
        ye = read_entity(recording, paths.yaw_error_entity(name))
        finite = np.isfinite(err.trans_err_m)
        assert np.array_equal(te.t, err.t_ns[finite]) and len(te.t) > 0
        np.testing.assert_allclose(te.components["Scalars:scalars"].values, err.trans_err_m[finite], rtol=1e-12)
        finite = np.isfinite(err.yaw_err_rad)
        assert np.array_equal(ye.t, err.t_ns[finite])
        np.testing.assert_allclose(
            ye.components["Scalars:scalars"].values, np.degrees(err.yaw_err_rad[finite]), rtol=1e-12
        )
        style = read_entity(recording, paths.translation_error_entity(name), static=True)
        assert style.components["SeriesLines:names"].values.tolist() == [name]
        shown = style.components["SeriesLines:visible_series"].values.tolist()
        assert shown == [name not in ("noisy_raw", "perceived")]


def test_nis_innovations_and_gated_marks(recording: Path, result: FuseResult) -> None:
    assert result.diagnostics
    for sensor, diag in result.diagnostics.items():
        nis = read_entity(recording, paths.nis_entity(sensor))
        finite = np.isfinite(diag.nis)
        assert np.array_equal(nis.t, diag.t_ns[finite])
        np.testing.assert_allclose(nis.components["Scalars:scalars"].values, diag.nis[finite])
        if diag.gated.any():
            gated = read_entity(recording, paths.nis_gated_entity(sensor))
            assert np.array_equal(gated.t, diag.t_ns[diag.gated & finite])
            np.testing.assert_allclose(gated.components["Scalars:scalars"].values, diag.nis[diag.gated & finite])
            marker = read_entity(recording, paths.nis_gated_entity(sensor), static=True)
            assert "SeriesPoints:markers" in marker.components
        else:
            assert "/" + paths.nis_gated_entity(sensor) not in summarize_rrd(recording)
        inn = read_entity(recording, paths.innovation_entity(sensor))
        k = len(diag.labels)
        used = np.isfinite(diag.innovation).any(axis=1)  # rows without any innovation are left out
        assert np.array_equal(inn.t, diag.t_ns[used])  # one row per measurement, one scalar per component
        assert inn.components["Scalars:scalars"].lengths.tolist() == [k] * int(used.sum())
        np.testing.assert_allclose(
            inn.components["Scalars:scalars"].values.reshape(-1, k), diag.innovation[used], equal_nan=True
        )
        style = read_entity(recording, paths.innovation_entity(sensor), static=True)
        assert style.components["SeriesLines:names"].values.tolist() == [f"{sensor} {lb}" for lb in diag.labels]
    # gated perception measurements also appear in 3D, at the perceived poses of those stamps
    diag = result.diagnostics["node2/perception"]
    assert diag.gated.sum() > 0
    pts = read_entity(recording, paths.gated_entity("node2/perception"), static=True)
    perceived = result.streams["follower/perceived"]
    expected = perceived.p[np.isin(perceived.t_ns, diag.t_ns[diag.gated])]
    assert len(expected) == diag.gated.sum()
    _close_f32(pts.components["Points3D:positions"].values, _local(expected, result))


def test_gps_tracks_and_positions(recording: Path, result: FuseResult) -> None:
    assert set(result.gps) == {"smart", "follower"}
    for name, track in result.gps.items():
        pos = read_entity(recording, paths.gps_position_entity(name))
        assert np.array_equal(pos.t, track.t_ns) and len(pos.t) > 0
        np.testing.assert_allclose(
            pos.components["GeoPoints:positions"].values, np.column_stack([track.lat_deg, track.lon_deg]), rtol=1e-15
        )
        line = read_entity(recording, paths.gps_track_entity(name), static=True)
        assert line.components["GeoLineStrings:line_strings"].values.shape == (len(track.t_ns), 2)


def test_config_metrics_and_blueprint(recording: Path, result: FuseResult) -> None:
    assert read_properties(recording, "metrics") == pytest.approx(result.metrics, nan_ok=True)
    config = read_properties(recording, "config")
    assert config == pytest.approx(scalar_config(result.config))
    assert config["seed"] == result.config["seed"]
    doc = read_entity(recording, paths.CONFIG_DOC, static=True).components["TextDocument:text"].values[0]
    assert doc.startswith("# Resolved configuration") and f"seed = {result.config['seed']}" in doc
    metrics_doc = read_entity(recording, paths.METRICS_DOC, static=True).components["TextDocument:text"].values[0]
    assert all(f"| {k} |" in metrics_doc for k in result.metrics)
    views = sorted(blueprint_views(recording).values())
    assert views.count("TimeSeries") == 2 + 2 * len(result.diagnostics)
    assert views.count("3D") == 2 and views.count("Map") == 1 and views.count("TextDocument") == 2
    stats = inspect_rrd(recording)
    gt = stats["/" + paths.pose_entity("follower/ground_truth")]
    t = result.streams["follower/ground_truth"].t_ns
    assert gt.timelines == {paths.TIMELINE} and gt.ranges == {paths.TIMELINE: (int(t.min()), int(t.max()))}


def test_rerun_rrd_verify_accepts_it(recording: Path) -> None:
    rerun_bin = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    subprocess.run([rerun_bin, "analytics", "disable"], capture_output=True, check=False, timeout=60)
    proc = subprocess.run([rerun_bin, "rrd", "verify", str(recording)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


# --- synthetic-only cases ------------------------------------------------------------------------------------


def test_unused_innovation_components_stay_gaps(tmp_path: Path, synthetic: FuseResult) -> None:
    out = tmp_path / "run.rrd"
    write_rrd(out, synthetic)
    raw = synthetic.diagnostics["node2/raw"]
    assert not np.isfinite(raw.innovation[0]).any()  # the first raw pose only initializes the filter
    inn = read_entity(out, paths.innovation_entity("node2/raw"))
    assert np.array_equal(inn.t, raw.t_ns[1:])
    perception = read_entity(out, paths.innovation_entity("node2/perception")).components["Scalars:scalars"]
    assert np.isnan(perception.values).sum() == np.isnan(synthetic.diagnostics["node2/perception"].innovation).sum()
    assert np.isnan(perception.values).sum() > 0


# --- bad output ----------------------------------------------------------------------------------------------


def test_existing_file_without_force_is_refused_untouched(tmp_path: Path, synthetic: FuseResult) -> None:
    out = tmp_path / "run.rrd"
    out.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError) as exc:
        write_rrd(out, synthetic, force=False)
    assert "\n" not in str(exc.value) and str(out) in str(exc.value)
    assert out.read_bytes() == b"keep me"
    write_rrd(out, synthetic, force=True, options=RrdOptions(covariance_rate_hz=0.5))
    assert out.stat().st_size > 1000
    assert list(tmp_path.iterdir()) == [out]
    ell = read_entity(out, paths.covariance_entity("follower/node2"))
    assert len(ell.t) == 3  # 5 s at 0.5 Hz: seconds 0, 2, 4
    write_rrd(out, synthetic, options=RrdOptions(covariance_rate_hz=0.0))
    assert not any(e.endswith("/covariance") for e in summarize_rrd(out))


def test_bad_output_paths_give_one_line_errors(tmp_path: Path, synthetic: FuseResult) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for bad in (blocker / "run.rrd", tmp_path):
        with pytest.raises(ToolkitError) as exc:
            write_rrd(bad, synthetic)
        assert "\n" not in str(exc.value) and str(bad) in str(exc.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
    empty = FuseResult(
        streams={"follower/ground_truth": synthetic.streams["follower/ground_truth"].select(slice(0, 0))}
    )
    with pytest.raises(InputError):
        write_rrd(tmp_path / "empty.rrd", empty)
    assert not (tmp_path / "empty.rrd").exists()


def test_reading_a_non_recording_is_an_input_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"garbage" * 20)
    with pytest.raises(InputError):
        summarize_rrd(bad)
    with pytest.raises(InputError):
        summarize_rrd(tmp_path / "missing.rrd")


def test_a_stream_reads_back_as_an_evaluation_source(recording: Path, result: FuseResult) -> None:
    """`toolkit evaluate --est rec.rrd:/follower/node2`: world positions restored from the stored origin."""
    from toolkit.evaluate import evaluate
    from toolkit.io.trajectory_io import read_trajectory

    est = result.streams["follower/node2"]
    back = read_trajectory(f"{recording}:/follower/node2")
    np.testing.assert_array_equal(back.t_ns, est.t_ns)
    # float32 relative to the origin: sub-millimetre here, even though the origin is kilometres away
    np.testing.assert_allclose(back.p, est.p, atol=2e-3, rtol=0)
    assert np.max(np.abs(np.sum(back.q * est.q, axis=1))) == pytest.approx(1.0, abs=1e-6)
    gt = result.streams["follower/ground_truth"]
    direct = evaluate(gt, est, align="none", relative=False).flat()["ate_trans_rmse"]
    via_rrd = evaluate(gt, back, align="none", relative=False).flat()["ate_trans_rmse"]
    assert via_rrd == pytest.approx(direct, abs=2e-3)
    with pytest.raises(InputError, match=r"no stream follower/nope \(streams: .*follower/node2"):
        read_trajectory(f"{recording}:/follower/nope")
    with pytest.raises(InputError, match="name the stream"):
        read_trajectory(str(recording))
