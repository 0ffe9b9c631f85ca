"""`toolkit evaluate` end to end on real files: TUM, rpg folder, MCAP, ROS 1 bag; outputs and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from test_evaluate_core import drive, noisy, transform
from typer.testing import CliRunner

from toolkit import geometry as geo
from toolkit.cli import app
from toolkit.evaluate import evaluate
from toolkit.io.mcap_writer import McapWriter
from toolkit.io.trajectory_io import read_trajectory, write_tum
from toolkit.ros.typestores import ros2_typestore
from toolkit.trajectory import Trajectory

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, ["evaluate", *args])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    gt = drive(1200)
    est = transform(noisy(gt, 3), np.array([5.0, 2.0, 0.0]), geo.quat_from_yaw(0.4), scale=0.8)
    write_tum(gt, d / "gt.txt")
    write_tum(est, d / "est.txt")
    return d, gt, est


def one_line_error(res, match: str) -> None:
    assert res.exit_code == 2, (res.exit_code, res.output)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert match in lines[0], lines[0]
    assert "Traceback" not in res.output


def test_tum_table_yaml_json_plots(files, tmp_path):
    d, _, _ = files
    out = tmp_path / "res"
    res = run(
        "--gt",
        str(d / "gt.txt"),
        "--est",
        str(d / "est.txt"),
        "--align",
        "sim3",
        "--distances",
        "5",
        "10",
        "--out",
        str(out),
    )
    assert res.exit_code == 0, res.output
    assert "translation (m)" in res.stdout and "relative error" in res.stdout
    ref = evaluate(read_trajectory(d / "gt.txt"), read_trajectory(d / "est.txt"), align="sim3", distances_m=[5.0, 10.0])
    absy = yaml.safe_load((out / "absolute_err_statistics_sim3_-1.yaml").read_text())
    assert set(absy) >= {"trans", "rot", "scale"}
    assert set(absy["trans"]) == {"rmse", "mean", "median", "std", "min", "max", "num_samples"}
    assert absy["trans"]["rmse"] == pytest.approx(ref.ate.stats["trans"].rmse, rel=1e-12)
    rel = yaml.safe_load((out / "relative_error_statistics_5_0.yaml").read_text())
    assert set(rel) >= {"trans", "trans_perc", "yaw", "rot", "gravity"}
    assert rel["trans"]["mean"] == pytest.approx(ref.relative_at(5.0).stats["trans"].mean, rel=1e-12)
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["alignment"]["scale"] == pytest.approx(1.25, rel=0.02)
    assert doc["metrics"]["re_10m_trans_mean"] == pytest.approx(ref.flat()["re_10m_trans_mean"], rel=1e-12)
    for name in ("trajectory_top", "trajectory_side", "translation_error", "rotation_error", "relative_errors"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run refuses to overwrite, and writes nothing
    before = (out / "evaluation.json").stat().st_mtime_ns
    res = run(
        "--gt",
        str(d / "gt.txt"),
        "--est",
        str(d / "est.txt"),
        "--out",
        str(out),
        "--align",
        "sim3",
        "--distances",
        "5",
        "10",
    )
    one_line_error(res, "exists")
    assert (out / "evaluation.json").stat().st_mtime_ns == before


def test_json_stdout_and_no_plots(files, tmp_path):
    d, _, _ = files
    out = tmp_path / "res"
    res = run(
        "--gt",
        str(d / "gt.txt"),
        "--est",
        str(d / "est.txt"),
        "--json",
        "--no-plots",
        "--out",
        str(out),
        "--distances",
        "5,1e6",
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)  # the whole stdout is one JSON object
    assert doc["metrics"]["ate_trans_rmse"] > 0
    assert doc["metrics"]["re_1000000m_trans_mean"] is None  # NaN -> null
    assert "no sub-trajectory of 1e+06 m" in res.stderr
    assert not list(out.glob("*.png"))


def test_rpg_folder_posyaw_and_interpolate(files, tmp_path):
    _, gt, est = files
    folder = tmp_path / "rpg"
    folder.mkdir()
    write_tum(gt, folder / "stamped_groundtruth.txt")
    write_tum(est, folder / "stamped_traj_estimate.txt")
    res = run(
        "--gt", str(folder), "--est", str(folder), "--align", "posyaw", "--interpolate", "--json", "--no-relative"
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["association"]["interpolated"] is True and doc["relative"] == []
    assert doc["alignment"]["yaw_deg"] == pytest.approx(-np.degrees(0.4), abs=0.5)


def test_mcap_gt_and_estimate_with_covariance_and_record(tmp_path):
    gt = drive(600)
    rng = np.random.default_rng(8)
    sig = np.array([0.2, 0.2, 0.1, 0.01, 0.01, 0.02])
    store = ros2_typestore()
    T = store.types
    path = tmp_path / "run.mcap"
    with McapWriter(path, profile="ros2") as w:
        for k in range(len(gt)):
            t = int(gt.t_ns[k])
            hdr = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="map"
            )

            def pose(p, q):
                return T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                )

            w.write(
                "/gt",
                "geometry_msgs/msg/PoseStamped",
                t,
                T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose(gt.p[k], gt.q[k])),
            )
            rpy = geo.rpy_from_quat(gt.q[k]) + rng.normal(0, 1, 3) * sig[3:]
            pe = gt.p[k] + rng.normal(0, 1, 3) * sig[:3]
            msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=hdr,
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=pose(pe, geo.quat_from_rpy(*rpy)), covariance=np.diag(sig**2).ravel()
                ),
            )
            w.write("/est", "geometry_msgs/msg/PoseWithCovarianceStamped", t, msg)
    rrd = tmp_path / "eval.rrd"
    res = run(
        "--gt", f"{path}:/gt", "--est", f"{path}:/est", "--align", "none", "--record", str(rrd), "--distances", "10"
    )
    assert res.exit_code == 0, res.output
    assert "NEES position" in res.stdout and "consistent" in res.stdout
    from rerun.chunk import RrdReader

    chunks = {c.entity_path: c for c in RrdReader(rrd).stream().to_chunks()}
    assert "/world/estimate/path" in chunks and "/errors/nees/pos" in chunks
    rb = chunks["/errors/ate/trans_m"].to_record_batch()
    vals = np.concatenate([np.asarray(v) for v in rb.column("Scalars:scalars").to_pylist()])
    times = np.asarray(rb.column("time").cast("int64").to_numpy())
    np.testing.assert_array_equal(times, gt.t_ns)
    ref = evaluate(read_trajectory(f"{path}:/gt"), read_trajectory(f"{path}:/est"), align="none", distances_m=[10.0])
    np.testing.assert_allclose(vals, ref.ate.trans_m, rtol=1e-12)
    assert ref.nees.pos_bounds[0] < ref.nees.pos_mean < ref.nees.pos_bounds[1]


def test_bad_input_one_line_errors(files, tmp_path):
    d, gt, _ = files
    g = str(d / "gt.txt")
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    one_line_error(run("--gt", g, "--est", str(empty)), "empty")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n")
    one_line_error(run("--gt", g, "--est", str(bad)), "bad.txt:2: expected 8 values")
    nanf = tmp_path / "nan.txt"
    nanf.write_text("1 0 0 0 0 0 0 1\n2 inf 0 0 0 0 0 1\n")
    one_line_error(run("--gt", g, "--est", str(nanf)), "nan.txt:2: non-finite")
    far = tmp_path / "far.txt"
    write_tum(Trajectory(gt.t_ns + 10**12, gt.p, gt.q), far)
    one_line_error(run("--gt", g, "--est", str(far)), "ground truth spans")
    single = tmp_path / "single.txt"
    write_tum(gt.select(slice(5, 6)), single)
    one_line_error(run("--gt", g, "--est", str(single)), "need at least 2")
    still = tmp_path / "still.txt"
    write_tum(Trajectory(gt.t_ns, np.zeros_like(gt.p), gt.q), still)
    one_line_error(run("--gt", str(still), "--est", g, "--align", "none"), "does not move")
    one_line_error(run("--gt", g, "--est", g, "--align", "affine"), "--align must be one of")
    one_line_error(run("--gt", g, "--est", g, "--align", "sim3", "--align-frames", "1"), "sim3")
    one_line_error(run("--gt", g, "--est", g, "--distances", "ten"), "--distances")
    one_line_error(run("--gt", g, "--est", str(tmp_path / "missing.txt")), "no such file")
    one_line_error(run("--gt", g, "--est", str(tmp_path / "x.mcap")), "no such file")


def test_unsorted_estimate_warns(files, tmp_path):
    d, _, est = files
    order = np.random.default_rng(1).permutation(len(est))
    f = tmp_path / "shuffled.txt"
    write_tum(est.select(order), f)
    res = run("--gt", str(d / "gt.txt"), "--est", str(f), "--json")
    assert res.exit_code == 0, res.output
    assert "not in order" in res.stderr
    ref = run("--gt", str(d / "gt.txt"), "--est", str(d / "est.txt"), "--json")
    assert json.loads(res.stdout)["metrics"] == json.loads(ref.stdout)["metrics"]


def test_real_process_exit_code(files):
    d, _, _ = files
    proc = subprocess.run(
        [sys.executable, "-m", "toolkit", "evaluate", "--gt", str(d / "gt.txt"), "--est", str(d / "nope.txt")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: ") and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
