"""`toolkit fuse` as users run it, in a fresh process: there the .rrd is written by a forked child while
the parent writes the MCAP (toolkit.fuse.write_outputs); both must be complete, or neither left."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from toolkit.ford.convert import ConvertOptions, convert
from toolkit.ford.synth import write_ford_bags


@pytest.fixture(scope="module")
def mcap(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fresh")
    res = write_ford_bags(d / "bags", duration_s=20.0, seed=5)
    out = d / "in.mcap"
    convert(sorted(res.bags.values()), out, ConvertOptions())
    return out


def _fuse(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "TOOLKIT_RECORD_FORK": "1"}
    return subprocess.run(
        [sys.executable, "-m", "toolkit", "fuse", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not hasattr(os, "fork"), reason="the forked writer needs 2 cores")
def test_both_recordings_complete_from_a_fresh_process(mcap, tmp_path):
    from rosbags.highlevel import AnyReader

    from toolkit.io.rrd_read import summarize_rrd

    r = _fuse(str(mcap), "--record", "out/run.rrd", "--mcap", "out/run.mcap", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "with perception" in r.stdout  # the summary table was flushed before the fast exit
    rows = summarize_rrd(tmp_path / "out/run.rrd")
    assert 590 <= rows["/world/pose/follower/node2"] <= 602  # 20 s published at the 30 Hz timer
    verify = subprocess.run(["rerun", "rrd", "verify", str(tmp_path / "out/run.rrd")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    with AnyReader([tmp_path / "out/run.mcap"]) as reader:
        topics = {c.topic for c in reader.connections}
    assert "/follower/node2" in topics and "/tf" in topics
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["run.config.toml", "run.mcap", "run.rrd"]


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not hasattr(os, "fork"), reason="the forked writer needs 2 cores")
def test_a_failing_recording_removes_its_sibling(mcap, tmp_path):
    # the .rrd's folder is a dangling symlink: it passes the CLI's folder check (nothing exists there, and
    # its first existing ancestor is a folder), so the run goes through to write_outputs, whose forked .rrd
    # writer then fails creating the folder (even as root) while this process writes the MCAP, complete
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    r = _fuse(str(mcap), "--record", "dangling/run.rrd", "--mcap", "run.mcap", cwd=tmp_path)
    assert r.returncode == 2
    # the error is the .rrd writer's (write_rrd wraps the OS error), not one of the CLI's pre-checks
    assert r.stderr == (
        "error: cannot write dangling/run.rrd: file exists; "
        "a file is in the way of an output; remove it or write elsewhere\n"
    ), r.stderr
    assert "fuse:" not in r.stdout  # no summary: the run failed
    assert not (tmp_path / "run.mcap").exists()  # the MCAP was written, then removed with its failed sibling
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling"]
    assert not (tmp_path / "nowhere").exists()
