"""Absurd and hostile values (issue 12 §5-§7): never a hang, an overflow, a traceback or a silent wrong result.

Each case runs the real command (`python -m toolkit ...` in a subprocess, or the CLI runner where the
command fails before any heavy work) and asserts a one-line `error: ...`, exit 2, no traceback and no
output written; or, for a silent wrong result, the warning that now says so.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from toolkit.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def toolkit(*args: str, cwd: Path, cache: Path, timeout: float = 240.0) -> subprocess.CompletedProcess:
    """`python -m toolkit ARGS` in a subprocess with this tree first on the path and a private cache."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TOOLKIT_CACHE_DIR": str(cache), "COLUMNS": "200"}
    return subprocess.run(
        [sys.executable, "-m", "toolkit", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def assert_one_line_error(code: int, stderr: str, match: str) -> None:
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("compiling")]
    assert code == 2, (code, stderr)
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert match in lines[0], lines[0]


def cli_error(args: list[str], match: str) -> None:
    res = runner.invoke(app, args)
    assert_one_line_error(res.exit_code, res.stderr, match)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


# --------------------------------------------------------------------------- §5 hang and overflows


def _wrap_reference(a: float) -> float:
    """robot_localization's clampRotation: repeated subtraction (the former kernel code)."""
    while a > np.pi:
        a -= 2.0 * np.pi
    while a < -np.pi:
        a += 2.0 * np.pi
    return a


def test_angle_wrap_is_bounded_and_bit_identical_for_normal_angles(tmp_path):
    """1e300 and inf once took ~1e299 steps (for ever); now one fmod. Normal angles: the loop's bits."""
    code = (
        "import numpy as np; from toolkit.filter.kernel import clamp_rotation as c; "
        "print(c(1e300), c(-1e300), c(np.inf), c(-np.inf), c(np.nan), c(1e12))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    vals = [float(v) for v in proc.stdout.split()]
    assert all(-np.pi <= v <= np.pi for v in vals[:2] + vals[5:])
    assert np.isnan(vals[2:5]).all()  # inf is no angle: nan, which the filter reports, not a hang
    assert vals[5] == pytest.approx(np.fmod(1e12, 2 * np.pi) - 2 * np.pi * (np.fmod(1e12, 2 * np.pi) > np.pi))
    from toolkit.filter.kernel import clamp_rotation

    angles = np.random.default_rng(3).uniform(-60.0, 60.0, 2000)
    assert all(clamp_rotation(a) == _wrap_reference(a) for a in angles)  # bit for bit within 16 pi


def test_huge_outlier_offset_finishes(tmp_path, cache):
    """perception.outlier_offset_m=1e6 ran for minutes inside run_ops_flat (a yaw of ~1e10 wrapped by steps)."""
    proc = toolkit(
        "fuse",
        "--set",
        "input.scenario_duration_s=20",
        "--set",
        "perception.outlier_fraction=0.5",
        "--set",
        "perception.outlier_offset_m=1e6",
        cwd=tmp_path,
        cache=cache,
        timeout=200,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "with perception (node 2)" in proc.stdout


@pytest.mark.parametrize(
    ("setting", "match"),
    [
        ("input.start_s=1e10", "input.start_s: 10000000000.0 is out of range (must be <= 1e+06)"),
        ("input.duration_s=1e20", "input.duration_s: 1e+20 is out of range"),
        ("input.duration_s=inf", "input.duration_s: inf is out of range"),
        ("perception.outlier_offset_m=1e10", "perception.outlier_offset_m: 10000000000.0 is out of range"),
        ("node2.process_noise_covariance=[" + ", ".join(["1e300"] * 15) + "]", "node2.process_noise_covariance"),
        ("node1.initial_estimate_covariance=[" + ", ".join(["inf"] * 15) + "]", "node1.initial_estimate_covariance"),
        ("raw_noise.floor_sigma_m=1e200", "raw_noise.floor_sigma_m: 1e+200 is out of range"),
        ("evaluate.distances_m=[10, 1e300]", "evaluate.distances_m[1]: 1e+300 is out of range"),
    ],
)
def test_absurd_config_values_are_refused(tmp_path, setting, match, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cli_error(["fuse", "--set", setting, "--mcap", str(tmp_path / "o.mcap")], match)
    assert not list(tmp_path.iterdir())


def _tum(path: Path, stamps: list[str], seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    rows = [f"{s} {x:.6f} {y:.6f} 0 0 0 0 1" for s, (x, y) in zip(stamps, rng.normal(size=(len(stamps), 2)), strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_tum_nanosecond_stamps_are_read_as_nanoseconds(tmp_path):
    """Integer-ns stamps overflowed int64 (`w * 1e9`): evaluate matched 304 of 500 with a different ATE."""
    t_ns = 1_500_000_000_123_456_789 + 10_000_000 * np.arange(500)
    secs = [f"{t // 10**9}.{t % 10**9:09d}" for t in t_ns.tolist()]
    gt = _tum(tmp_path / "gt.txt", secs)
    est_s = _tum(tmp_path / "est_s.txt", secs, seed=1)
    est_ns = _tum(tmp_path / "est_ns.txt", [str(t) for t in t_ns.tolist()], seed=1)
    ref = runner.invoke(app, ["evaluate", "--gt", str(gt), "--est", str(est_s), "--json"])
    res = runner.invoke(app, ["evaluate", "--gt", str(gt), "--est", str(est_ns), "--json"])
    assert ref.exit_code == 0 and res.exit_code == 0, res.output
    assert "read them as nanoseconds" in res.stderr

    metrics = json.loads(res.stdout)["metrics"]
    assert metrics == json.loads(ref.stdout)["metrics"]
    assert metrics["assoc_num_matched"] == 500 and metrics["ate_trans_rmse"] > 0.5


@pytest.mark.parametrize("stamp", ["99999999999999999999", "99999999999.5", "1e30", "-1e30"])
def test_tum_stamps_beyond_the_int64_clock_are_refused(tmp_path, stamp):
    gt = _tum(tmp_path / "gt.txt", [f"{i}.0" for i in range(10)])
    est = _tum(tmp_path / "est.txt", [f"{i}.0" for i in range(9)] + [stamp])
    cli_error(
        ["evaluate", "--gt", str(gt), "--est", str(est), "--out", str(tmp_path / "res")],
        "est.txt:10: timestamp",
    )
    assert not (tmp_path / "res").exists()
