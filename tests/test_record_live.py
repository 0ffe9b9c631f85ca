"""Live viewing for real: a `rerun` process on loopback saves what it receives (`--save`); that stream, read back
with rerun.chunk.RrdReader, must hold exactly what the `--record` file of the same run holds (entities, rows,
values, the blueprint), whether streamed with --connect, --spawn (a viewer already on the port) or alone."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from test_record_rrd import blueprint_views, sample_result

from toolkit.errors import ConfigError
from toolkit.io.rrd_read import read_entity, summarize_rrd
from toolkit.model import FuseResult
from toolkit.record import rrd_paths as paths
from toolkit.record.live import LiveTarget, check_live_target, parse_viewer_url, spawn_url
from toolkit.record.rrd import RrdOptions, write_rrd


def _rerun_binary() -> str | None:
    """The native `rerun` binary (not the Python wrapper script, whose pid is not the server's)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec and spec.origin:
        native = Path(spec.origin).parent / "rerun"
        if native.is_file():
            return str(native)
    return shutil.which("rerun")


RERUN = _rerun_binary()
pytestmark = pytest.mark.skipif(RERUN is None, reason="needs the rerun binary of rerun-sdk")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class SavingViewer:
    """A `rerun` gRPC server on loopback that writes everything it receives to `saved`."""

    proc: subprocess.Popen
    port: int
    saved: Path

    @property
    def url(self) -> str:
        return spawn_url(self.port)

    def stop(self, settle_s: float = 1.0, timeout_s: float = 60.0) -> Path:
        """Wait until the saved file stops growing (what was sent has arrived), then end the server."""
        deadline = time.monotonic() + timeout_s
        last, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            size = self.saved.stat().st_size if self.saved.exists() else -1
            if size != last:
                last, since = size, time.monotonic()
            elif size > 0 and time.monotonic() - since >= settle_s:
                break
            time.sleep(0.1)
        self.close()
        return self.saved

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module", autouse=True)
def no_analytics() -> None:
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60)


@pytest.fixture
def viewer(tmp_path: Path):
    port = _free_port()
    saved = tmp_path / "received.rrd"
    proc = subprocess.Popen(
        [RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    v = SavingViewer(proc, port, saved)
    deadline = time.monotonic() + 30.0
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                v.close()
                pytest.fail(f"the rerun server did not start listening on {port}")
            time.sleep(0.05)
    yield v
    v.close()


@pytest.fixture(scope="module")
def result() -> FuseResult:
    return sample_result(duration_s=8.0)


def _same_recording(received: Path, recorded: Path, same_run: bool = True) -> None:
    """The received stream holds the recorded file's entities with the same rows, values and blueprint (the
    same views, ids included, when both come from one run; view ids are drawn per blueprint otherwise)."""
    got, want = summarize_rrd(received), summarize_rrd(recorded)
    assert set(got) == set(want)
    assert got == want
    views_got, views_want = blueprint_views(received), blueprint_views(recorded)
    assert "3D" in views_want.values() and "Map" in views_want.values()
    if same_run:
        assert views_got == views_want
    else:
        assert sorted(views_got.values()) == sorted(views_want.values())
    for stream in ("follower/node2", "follower/ground_truth"):
        a, b = read_entity(received, paths.pose_entity(stream)), read_entity(recorded, paths.pose_entity(stream))
        np.testing.assert_array_equal(a.t, b.t)
        for comp in ("Transform3D:translation", "Transform3D:quaternion"):
            np.testing.assert_array_equal(a.components[comp].values, b.components[comp].values)


def _recording_ids(path: Path) -> list[str]:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [s.recording_id for s in RrdReader(path).recordings()]


# --------------------------------------------------------------------------- the writer


def test_connect_streams_what_the_file_holds(viewer: SavingViewer, result: FuseResult, tmp_path: Path) -> None:
    out = tmp_path / "run.rrd"
    opts = RrdOptions(recording_id="live-connect")
    write_rrd(out, result, options=opts, live=LiveTarget(connect_url=viewer.url))
    received = viewer.stop()
    assert _recording_ids(received) == ["live-connect"] == _recording_ids(out)
    _same_recording(received, out)
    assert summarize_rrd(out)["/world/pose/follower/node2"] == len(result.streams["follower/node2"])


def test_spawn_streams_to_the_viewer_already_on_its_port(
    viewer: SavingViewer, result: FuseResult, tmp_path: Path
) -> None:
    out = tmp_path / "run.rrd"
    live = LiveTarget(spawn=True, spawn_port=viewer.port)
    check_live_target(live)  # a viewer listens there: no display or executable needed
    write_rrd(out, result, options=RrdOptions(recording_id="live-spawn"), live=live)
    _same_recording(viewer.stop(), out)


def test_streaming_alone_writes_no_file(viewer: SavingViewer, result: FuseResult, tmp_path: Path) -> None:
    write_rrd(None, result, options=RrdOptions(recording_id="live-only"), live=LiveTarget(connect_url=viewer.url))
    reference = tmp_path / "reference.rrd"
    write_rrd(reference, result, options=RrdOptions(recording_id="live-only"))
    received = viewer.stop()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["received.rrd", "reference.rrd"]
    _same_recording(received, reference, same_run=False)


# --------------------------------------------------------------------------- targets and their checks


def test_viewer_urls_parse_with_their_default_ports() -> None:
    assert parse_viewer_url("rerun+http://127.0.0.1:9876/proxy") == ("127.0.0.1", 9876)
    assert parse_viewer_url("rerun+https://viewer.example.org/proxy") == ("viewer.example.org", 443)
    assert parse_viewer_url("rerun+http://host/proxy/") == ("host", 80)
    for bad, why in (
        ("http://127.0.0.1:9876/proxy", "must start with rerun"),
        ("rerun+http://127.0.0.1:9876/", "path must be /proxy"),
        ("rerun+http://127.0.0.1:99999/proxy", "port is not a number"),
        ("rerun+http://:9876/proxy", "names no host"),
    ):
        with pytest.raises(ConfigError, match=why):
            parse_viewer_url(bad)


def test_spawn_and_connect_to_the_same_viewer_stream_once() -> None:
    live = LiveTarget(spawn=True, spawn_port=9877, connect_url="rerun+http://localhost:9877/proxy")
    assert live.urls() == ("rerun+http://127.0.0.1:9877/proxy",)
    both = LiveTarget(spawn=True, spawn_port=9877, connect_url="rerun+http://10.0.0.2:9876/proxy")
    assert both.urls() == ("rerun+http://127.0.0.1:9877/proxy", "rerun+http://10.0.0.2:9876/proxy")
    assert not LiveTarget().active and LiveTarget().urls() == ()


def _fuse_cli(*args: str, env: dict[str, str] | None = None):
    from typer.testing import CliRunner

    from toolkit.cli import app

    return CliRunner().invoke(app, ["fuse", *args], env=env)


def test_bad_live_targets_fail_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))  # the default scenario would land here
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    closed = _free_port()
    cases = (
        (["--connect", "http://127.0.0.1:9876"], "--connect http://127.0.0.1:9876: the URL must start with"),
        (["--connect", spawn_url(closed)], f"no viewer or gRPC proxy is listening at 127.0.0.1:{closed}"),
        (["--spawn", "--spawn-port", str(closed)], "--spawn: no display to open a viewer on"),
    )
    for args, message in cases:
        r = _fuse_cli(*args, "--record", str(tmp_path / "out" / "run.rrd"))
        assert r.exit_code == 2, r.output
        assert message in r.output
        assert r.output.startswith("error: ") and r.output.count("\n") == 1, r.output
    assert list(tmp_path.iterdir()) == []  # no recording, no generated scenario


# --------------------------------------------------------------------------- the command, as users run it


@pytest.fixture(scope="module")
def mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags

    d = tmp_path_factory.mktemp("live")
    res = write_ford_bags(d / "bags", duration_s=12.0, seed=3)
    out = d / "in.mcap"
    convert(sorted(res.bags.values()), out, ConvertOptions())
    return out


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or not hasattr(os, "fork"), reason="the forked writer needs 2 cores")
def test_fuse_connect_from_a_fresh_process(viewer: SavingViewer, mcap: Path, tmp_path: Path) -> None:
    """The .rrd writer runs in a forked child here (--record and --mcap): it streams and writes the file."""
    env = {**os.environ, "TOOLKIT_RECORD_FORK": "1", "TOOLKIT_CACHE_DIR": str(tmp_path / "cache")}
    live = ("--connect", viewer.url)
    r = subprocess.run(
        [sys.executable, "-m", "toolkit", "fuse", str(mcap), "--record", "run.rrd", "--mcap", "run.mcap", *live],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert f"streamed to: {viewer.url}" in r.stdout
    _same_recording(viewer.stop(), tmp_path / "run.rrd")
    assert (tmp_path / "run.mcap").stat().st_size > 0
