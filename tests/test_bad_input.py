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
    """Exit 2, no traceback, and one `error: ...` line as the last (sweep's progress lines may precede it)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, (code, stderr)
    assert "Traceback" not in stderr, stderr
    assert lines and lines[-1].startswith("error: "), stderr
    assert sum(ln.startswith("error: ") for ln in lines) == 1, stderr
    assert match in lines[-1], lines[-1]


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
    rows = [
        f"{s} {x:.6f} {y:.6f} 0 0 0 0 1" for s, (x, y) in zip(stamps, rng.normal(size=(len(stamps), 2)), strict=True)
    ]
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


# --------------------------------------------------------------------------- §6 tracebacks -> one-line errors

EKF_YAML = """ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    world_frame: map
    map_frame: map
    base_link_frame: body
    pose0: /v2/pose_raw
    pose0_config: [true, true, true, false, false, true, false, false, false, false, false, false, false, false, false]
"""


def _decompressing_flip(data: bytes, records: int, ci) -> int:
    """A byte of the chunk's zstd data (from its middle on) whose flip still decompresses to the chunk's size:
    a corruption only the CRC catches."""
    import zstandard

    end = ci.chunk_start_offset + ci.chunk_length
    for at in range((records + end) // 2, end):
        trial = bytearray(data[records:end])
        trial[at - records] ^= 0x10
        try:
            out = zstandard.ZstdDecompressor().decompress(bytes(trial), max_output_size=ci.uncompressed_size)
        except zstandard.ZstdError:
            continue
        if len(out) == ci.uncompressed_size:
            return at
    raise AssertionError("no byte of the chunk flips into a decompressible corruption")


@pytest.fixture(scope="module")
def mcaps(tmp_path_factory, cache) -> dict[str, Path]:
    """A converted two-vehicle MCAP (the embedded scenario, 6 s), one with a flipped byte inside its chunk
    (decompresses, fails the CRC), one with the chunk's zstd frame header overwritten (ZstdError)."""
    from mcap.reader import make_reader

    from toolkit.fuse.cache import default_scenario_mcap

    d = tmp_path_factory.mktemp("mcaps")
    old = os.environ.get("TOOLKIT_CACHE_DIR")
    os.environ["TOOLKIT_CACHE_DIR"] = str(cache)
    try:
        good = default_scenario_mcap(6.0, 0)
    finally:
        os.environ.pop("TOOLKIT_CACHE_DIR") if old is None else os.environ.__setitem__("TOOLKIT_CACHE_DIR", old)
    data = good.read_bytes()
    with open(good, "rb") as f:
        (ci,) = make_reader(f).get_summary().chunk_indexes
    records = ci.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8
    flipped = bytearray(data)
    flipped[_decompressing_flip(data, records, ci)] ^= 0x10
    frame = bytearray(data)
    frame[records : records + 4] = b"\0\0\0\0"  # the zstd magic number
    out = {"good": d / "good.mcap", "crc": d / "crc.mcap", "zstd": d / "zstd.mcap", "ekf": d / "ekf.yaml"}
    out["good"].write_bytes(data)
    out["crc"].write_bytes(bytes(flipped))
    out["zstd"].write_bytes(bytes(frame))
    out["ekf"].write_text(EKF_YAML)
    return out


def _corrupt_cases(m: dict[str, Path], bad: Path, out: Path) -> dict[str, list[str]]:
    return {
        "fuse": ["fuse", str(bad), "--mcap", str(out / "f.mcap")],
        "evaluate": ["evaluate", "--gt", f"{bad}:/v2/pose_ground_truth", "--est", f"{m['good']}:/v2/pose_raw"],
        "localize": ["localize", str(bad), "--params", str(m["ekf"]), "-o", str(out / "l.mcap")],
        "sweep": ["sweep", str(ROOT / "recipes" / "outliers.toml"), "--input", str(bad), "--out", str(out / "sw")],
    }


@pytest.mark.parametrize("kind", ["crc", "zstd"])
@pytest.mark.parametrize("command", ["fuse", "evaluate", "localize", "sweep"])
def test_corrupt_mcap_chunk_is_a_one_line_error(mcaps, tmp_path, kind, command, monkeypatch):
    """A flipped byte was decoded into wrong values (no CRC check); a broken zstd frame gave a ZstdError traceback."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    args = _corrupt_cases(mcaps, mcaps[kind], out)[command]
    match = "fails its CRC check" if kind == "crc" else "does not decompress (ZstdError"
    cli_error(args, match)
    assert not list(out.iterdir())


def test_non_utf8_recipe(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    recipe = tmp_path / "r.toml"
    recipe.write_bytes(b"\xff\xfe[input]\nstart_s = 1\n")
    cli_error(["fuse", "--recipe", str(recipe)], "r.toml: not UTF-8 text")


def test_unwritable_outputs_are_one_line_errors(mcaps, tmp_path, monkeypatch):
    """A file where an output's folder should be: FileExistsError / NotADirectoryError tracebacks before."""
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "afile"
    blocker.write_text("keep")
    gt, est = f"{mcaps['good']}:/v2/pose_ground_truth", f"{mcaps['good']}:/v2/pose_raw"
    cli_error(["localize", str(mcaps["good"]), "--params", str(mcaps["ekf"]), "-o", "afile/l.mcap"], "afile")
    cli_error(["evaluate", "--gt", gt, "--est", est, "--distances", "5", "--out", "afile/res"], "afile/res")
    cli_error(["evaluate", "--gt", gt, "--est", est, "--distances", "5", "--out", "afile"], "afile")
    assert blocker.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def _efbig(limit_bytes: int):
    import resource

    def apply() -> None:  # in the child: writes beyond the limit fail with EFBIG, as on a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return apply


@pytest.mark.parametrize("command", ["localize", "evaluate"])
def test_file_too_large_is_a_one_line_error(mcaps, tmp_path, cache, command):
    args = {
        "localize": ["localize", str(mcaps["good"]), "--params", str(mcaps["ekf"]), "-o", "l.mcap"],
        "evaluate": [
            "evaluate",
            "--gt",
            f"{mcaps['good']}:/v2/pose_ground_truth",
            "--est",
            f"{mcaps['good']}:/v2/pose_raw",
            "--distances",
            "5",
            "--out",
            "res",
        ],
    }[command]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TOOLKIT_CACHE_DIR": str(cache)}
    proc = subprocess.run(
        [sys.executable, "-m", "toolkit", *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        preexec_fn=_efbig(20_000),
    )
    assert_one_line_error(proc.returncode, proc.stderr, "file too large")


@pytest.mark.parametrize("output", ["--record", "--mcap"])
def test_fuse_output_too_large_is_a_one_line_error(mcaps, tmp_path, cache, output):
    """fuse --record: rerun's "File-writer thread shut down prematurely" traceback when the disk is full."""
    suffix = ".rrd" if output == "--record" else ".mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TOOLKIT_CACHE_DIR": str(cache)}
    proc = subprocess.run(
        [sys.executable, "-m", "toolkit", "fuse", str(mcaps["good"]), output, f"out{suffix}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        preexec_fn=_efbig(100_000),
    )
    match = "the disk may be full or the file too large" if output == "--record" else "file too large"
    assert_one_line_error(proc.returncode, proc.stderr, match)


def test_malformed_scheduler_fails_at_once(tmp_path, monkeypatch):
    """`--scheduler 'not a url'`: the right error came after distributed's 10 s connect timeout and a traceback."""
    import time

    monkeypatch.chdir(tmp_path)
    t0 = time.perf_counter()
    recipe = str(ROOT / "recipes" / "outliers.toml")
    cli_error(["sweep", recipe, "--executor", "dask", "--scheduler", "not a url"], "is not a Dask scheduler address")
    assert time.perf_counter() - t0 < 5.0
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- §7 silent wrong results


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> tuple[Path, Path]:
    from toolkit.ford.synth import write_ford_bags

    d = tmp_path_factory.mktemp("bags")
    res = write_ford_bags(d, duration_s=3.0, seed=1, force=True)
    return res.bags[1], res.bags[2]


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--namespace", "{a}=/a", "--namespace", "{b}=/a"], "would both write /a/"),
        (["--namespace", "{a}=/a b"], "not a ROS namespace"),
        (["--topics", "/nothing*"], "--topics /nothing* matches no topic"),
        (["--vehicle", "other.bag=3"], "--vehicle other.bag=3: other.bag is not one of the bags given"),
        (["--namespace", "other.bag=/x"], "--namespace other.bag=/x: other.bag is not one of the bags given"),
    ],
)
def test_convert_refuses_what_would_silently_go_wrong(bags, tmp_path, extra, match):
    a, b = bags
    args = [x.format(a=a.name, b=b.name) for x in extra]
    cli_error(["convert", str(a), str(b), "-o", str(tmp_path / "c.mcap"), *args], match)
    assert not list(tmp_path.iterdir())


def test_convert_warns_of_a_topic_pattern_matching_nothing(bags, tmp_path):
    a, b = bags
    res = runner.invoke(app, ["convert", str(a), str(b), "-o", str(tmp_path / "c.mcap"), "--topics", "/pose_raw,/nope"])
    assert res.exit_code == 0, res.output
    assert "warning: --topics /nope matches no topic" in res.stderr
    assert (tmp_path / "c.mcap").is_file()


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_localize_tf_must_be_finite(mcaps, tmp_path, value, monkeypatch):
    """--tf with nan dropped every IMU acceleration and the nonfinite count said 0."""
    monkeypatch.chdir(tmp_path)
    tf = f"{value} 0.02 -0.4 0 0 0 body imu"
    args = ["localize", str(mcaps["good"]), "--params", str(mcaps["ekf"]), "-o", "l.mcap", "--tf", tf]
    cli_error(args, f"{value!r} is not a finite number")
    assert not list(tmp_path.iterdir())


def test_sweep_recipe_with_a_misspelt_table_metric(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = (ROOT / "recipes" / "paper_table1.toml").read_text()
    assert 'metric = "fused_ate_trans_rmse"' in text
    recipe = tmp_path / "typo.toml"
    recipe.write_text(text.replace('metric = "fused_ate_trans_rmse"', 'metric = "fused_ate_tran_rmse"'))
    cli_error(["sweep", str(recipe), "--out", str(tmp_path / "sw")], "did you mean 'fused_ate_trans_rmse'?")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["typo.toml"]


def test_fuse_says_when_duration_s_is_longer_than_the_data(mcaps, tmp_path, cache):
    """input.duration_s = 100 on 6 s of data silently used the 6 s."""
    proc = toolkit("fuse", str(mcaps["good"]), "--set", "input.duration_s=100", cwd=tmp_path, cache=cache)
    assert proc.returncode == 0, proc.stderr
    notes = [ln for ln in proc.stdout.splitlines() if ln.startswith("  note: ")]
    assert len(notes) == 1 and "input.duration_s = 100 s is longer than the" in notes[0], proc.stdout
    dur = float(proc.stdout.split("s of data")[0].rsplit(",", 1)[1])
    assert 4.0 < dur < 6.5  # what there is, said on the summary line too


def test_vehicles_never_within_perception_range_warn(mcaps):
    """Two drives of the same date fused with the vehicles 23-263 m apart gave no word."""
    from dataclasses import replace

    from toolkit.fuse.load import load_fuse_input
    from toolkit.fuse.window import PLAUSIBLE_PERCEPTION_RANGE_M, window_streams

    inp = load_fuse_input(mcaps["good"], 1, 2)
    assert window_streams(inp).notes == ()  # the scenario's vehicles are ~11 m apart
    ft = inp.follower_truth
    shifted = replace(ft, p=ft.p + np.array([0.0, 3 * PLAUSIBLE_PERCEPTION_RANGE_M, 0.0]))
    far = window_streams(replace(inp, follower_truth=shifted))
    (message,) = far.notes
    assert "farther than a plausible perception range (100 m) for 100% of the run" in message
    assert "are both logs of the same drive?" in message


@pytest.mark.parametrize(
    ("option", "match"),
    [
        ("--max-diff=1e300", "max_diff 1e+300 s is out of range"),
        ("--offset=-1e300", "offset -1e+300 s is out of range"),
    ],
)
def test_evaluate_time_options_do_not_overflow(mcaps, option, match):
    """round(1e300 * 1e9) as an int64 stamp offset: OverflowError traceback."""
    gt, est = f"{mcaps['good']}:/v2/pose_ground_truth", f"{mcaps['good']}:/v2/pose_raw"
    cli_error(["evaluate", "--gt", gt, "--est", est, "--distances", "5", option], match)


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("sensor_timeout: 1.0e+300", "sensor_timeout: 1e+300 s is out of range"),
        ("history_length: .inf", "history_length"),
    ],
)
def test_localize_time_parameters_do_not_overflow(mcaps, tmp_path, line, match, monkeypatch):
    monkeypatch.chdir(tmp_path)
    params = tmp_path / "ekf.yaml"
    params.write_text(EKF_YAML.replace("    frequency: 30.0\n", f"    frequency: 30.0\n    {line}\n"))
    cli_error(["localize", str(mcaps["good"]), "--params", str(params), "-o", "l.mcap"], match)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ekf.yaml"]
