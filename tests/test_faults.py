"""Fault injection (issue 12 §1-§4): the real commands in subprocesses under real faults never lose a file.

Write failures come from RLIMIT_FSIZE set in the child (Python ignores SIGXFSZ, so a write past the limit
fails with EFBIG exactly where a full disk would fail it); kills are real SIGKILL/SIGTERM/SIGINT at points
of the write found by watching the output folder; races are two real runs at once. After every fault: no
file under the final name unless complete, the old file byte-identical under --force, no temporary file
left (or removed by the next run that writes there), a one-line `error:` and no traceback."""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE, prctl: Linux")

TEMP = re.compile(r"\.partial-\d+")
SCENARIO_S = 10
LOCALIZE_PARAMS = """ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    pose0: /follower/raw
    pose0_config: [true, true, false, false, false, true, false, false, false, false, false, false, false, false, false]
"""
SWEEP_RECIPE = """[sweep]
name = "faults"
seeds = 1
description = "fault test"

[[sweep.tables]]
title = "t"
metric = "fused_ate_trans_rmse"
rows = "perception.gamma_deg"
columns = "perception.sigma_m"

[perception]
sigma_m = [0.3]
gamma_deg = 10.0
"""


def toolkit(args: list[str], cwd: Path, fsize: int | None = None, **kw) -> subprocess.CompletedProcess:
    """Run `python -m toolkit ARGS` in `cwd`, with writes limited to `fsize` bytes a file when given."""
    return subprocess.run(
        [sys.executable, "-m", "toolkit", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        preexec_fn=_limit(fsize),
        timeout=240,  # a hung writer fails the test instead of hanging it
        **kw,
    )


def start(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "toolkit", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
        **kw,
    )


def _default_sigint() -> None:
    # a test runner started in the background ignores SIGINT, and an ignored signal stays ignored in children
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _limit(fsize: int | None):
    if fsize is None:
        return None
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))


def temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if TEMP.search(p.name)]


def one_line_error(stderr: str, *needles: str) -> None:
    """Exactly one `error:` line, the last one (a command's progress lines may come before it), no traceback."""
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert [ln for ln in lines if ln.startswith("error: ")] == lines[-1:], stderr
    for n in needles:
        assert n in lines[-1], (n, lines[-1])


def snapshot(*paths: Path) -> dict[Path, bytes]:
    out = {}
    for p in paths:
        for f in [p] if p.is_file() else sorted(x for x in p.rglob("*") if x.is_file()):
            out[f] = f.read_bytes()
    return out


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 10 s synthetic drive, made once: its bags, their MCAP, a fuse run's MCAP/.rrd, localize parameters."""
    root = tmp_path_factory.mktemp("faults")
    old = os.environ.get("TOOLKIT_CACHE_DIR")
    os.environ["TOOLKIT_CACHE_DIR"] = str(root / "cache")
    try:
        r = toolkit(["synth", "bags", "--duration", str(SCENARIO_S)], root)
        assert r.returncode == 0, r.stderr
        bags = sorted((root / "bags").glob("*.bag"))
        r = toolkit(["convert", *map(str, bags), "-o", "c.mcap"], root)
        assert r.returncode == 0, r.stderr
        r = toolkit(["fuse", "c.mcap", "--mcap", "f.mcap", "--record", "f.rrd"], root)
        assert r.returncode == 0, r.stderr
        (root / "p.yaml").write_text(LOCALIZE_PARAMS)
        (root / "sweep.toml").write_text(SWEEP_RECIPE)
        yield {"root": root, "bags": bags}
    finally:
        if old is None:
            os.environ.pop("TOOLKIT_CACHE_DIR", None)
        else:
            os.environ["TOOLKIT_CACHE_DIR"] = old


def _work(env, name: str) -> Path:
    d = env["root"] / name
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    return d


LOC_TF = ["--tf", "0 0 0 0 0 0 odom map"]
EVAL_SAME = ["evaluate", "--gt", "est.mcap:/follower/ground_truth", "--est", "est.mcap:/follower/node2"]
EVAL = ["evaluate", "--gt", "../f.mcap:/follower/ground_truth", "--est", "../f.mcap:/follower/node2"]


def command(env, name: str, d: Path) -> tuple[list[str], list[str]]:
    """The command line of `name` writing into `d`, and its outputs (relative to `d`)."""
    root = env["root"]
    if name == "convert":
        return ["convert", *map(str, env["bags"]), "-o", "out.mcap"], ["out.mcap"]
    if name == "fuse":
        return ["fuse", str(root / "c.mcap"), "--mcap", "x.mcap", "--record", "x.rrd"], [
            "x.mcap",
            "x.rrd",
            "x.config.toml",
        ]
    if name == "localize":
        return ["localize", str(root / "f.mcap"), "--params", str(root / "p.yaml"), "-o", "l.mcap", *LOC_TF], ["l.mcap"]
    if name == "evaluate":
        return [*EVAL, "--out", "ev"], ["ev"]
    if name == "synth":
        return ["synth", "bags", "--duration", str(SCENARIO_S)], [f"bags/{b.name}" for b in env["bags"]]
    if name == "sweep":
        return ["sweep", str(root / "sweep.toml"), "--input", str(root / "c.mcap"), "--workers", "1", "--out", "sw"], [
            "sw/results.csv",
            "sw/table.md",
        ]
    raise AssertionError(name)


# ------------------------------------------------------------------------------------ §1 failed writes

# (command, file-size limit in bytes, --force over an existing complete output)
WRITE_FAULTS = [
    ("convert", 1_000_000, True),
    ("fuse", 4096, True),
    ("fuse", 1_000_000, False),
    ("localize", 20_000, False),
    ("evaluate", 20_000, False),
    ("evaluate", 20_000, True),
    ("synth", 500_000, False),
    ("sweep", 2_000, False),
]


@pytest.mark.parametrize(("name", "fsize", "force"), WRITE_FAULTS, ids=[f"{n}-{s}-{f}" for n, s, f in WRITE_FAULTS])
def test_a_failed_write_never_replaces_the_good_file(env, name: str, fsize: int, force: bool) -> None:
    d = _work(env, f"efbig-{name}-{fsize}-{force}")
    args, outs = command(env, name, d)
    if name == "evaluate" and not force:
        args.append("--no-plots")
    if force:
        r = toolkit(args, d)  # a complete output first
        assert r.returncode == 0, r.stderr
        args = [*args, "--force"]
    before = snapshot(*(d / o for o in outs if (d / o).exists()))
    r = toolkit(args, d, fsize=fsize)
    one_line_error(r.stderr, "cannot write")
    assert r.returncode == 2
    assert temps(d) == [], temps(d)
    if force:
        assert snapshot(*(d / o for o in outs)) == before  # the old outputs, byte for byte
    else:
        assert [o for o in outs if (d / o).exists()] == []


# ------------------------------------------------------------------------------------ §2 kills and signals


def _wait_for(pred, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    t0 = time.monotonic()
    while not pred():
        assert proc.poll() is None, f"ended before the point: {proc.returncode} {proc.stderr.read()}"
        assert time.monotonic() - t0 < timeout_s
        time.sleep(0.005)


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _point(d: Path, where: str):
    """A moment of the run: `write` as soon as a temporary output exists, `mid` when one holds 64 KiB."""
    if where == "write":
        return lambda: bool(temps(d))
    return lambda: any(p.is_file() and p.stat().st_size >= 65536 for p in temps(d))


KILLS = [
    ("fuse", signal.SIGKILL, "mid"),
    ("fuse", signal.SIGTERM, "write"),
    ("convert", signal.SIGKILL, "mid"),
    ("convert", signal.SIGTERM, "write"),
    ("localize", signal.SIGTERM, "write"),
]


@pytest.mark.parametrize(("name", "sig", "where"), KILLS, ids=[f"{n}-{s.name}-{w}" for n, s, w in KILLS])
def test_a_killed_run_leaves_nothing_and_no_writer(env, name: str, sig: signal.Signals, where: str) -> None:
    d = _work(env, f"kill-{name}-{sig.name}-{where}")
    args, outs = command(env, name, d)
    p = start(args, d)
    _wait_for(_point(d, where), p)
    kids = _children(p.pid)
    p.send_signal(sig)
    _out, err = p.communicate(timeout=60)
    if sig == signal.SIGTERM:
        assert p.returncode == 143, err
        one_line_error(err, "terminated")
        assert temps(d) == []
    else:
        assert p.returncode == -signal.SIGKILL
    time.sleep(2.5)  # the forked .rrd writer published ~2 s after its parent died
    assert [o for o in outs if (d / o).exists()] == []
    deadline = time.monotonic() + 10
    while any(_alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(k) for k in kids), "a writer outlived its run"
    if sig == signal.SIGKILL and temps(d):  # the next run that writes there removes the dead run's temporaries
        r = toolkit(args, d)
        assert r.returncode == 0, r.stderr
        assert temps(d) == []
        assert all((d / o).exists() for o in outs)


def test_sigint_on_a_cold_sweep_prints_one_line(env) -> None:
    d = _work(env, "sigint-sweep")
    args, _outs = command(env, "sweep", d)
    envv = {**os.environ, "TOOLKIT_CACHE_DIR": str(d / "cold-cache")}  # cold: the fork server is still importing
    p = start([*args, "--workers", "2"], d, env=envv, start_new_session=True)
    _wait_for(lambda: "forkserver" in " ".join(_cmdlines(p.pid)), p, timeout_s=30)
    time.sleep(0.3)
    os.killpg(p.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
    _out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    one_line_error(err, "interrupted")


def _cmdlines(pid: int) -> list[str]:
    out = []
    for k in _children(pid):
        try:
            out.append(Path(f"/proc/{k}/cmdline").read_bytes().replace(b"\0", b" ").decode())
        except OSError:
            pass
    return out


# ------------------------------------------------------------------------------------ §3 two runs, one output


@pytest.mark.parametrize("name", ["fuse", "localize"])
def test_two_runs_one_output_one_wins_the_other_touches_nothing(env, name: str) -> None:
    d = _work(env, f"race-{name}")
    args, outs = command(env, name, d)
    if name == "fuse":  # different seeds: the config on disk must belong to the MCAP beside it
        runs = [start([*args, "--seed", str(s)], d) for s in (1, 2)]
    else:
        runs = [start([*args, "--topic", t], d) for t in ("/a/odom", "/b/odom")]
    results = [(p.wait(timeout=120), p.stdout.read(), p.stderr.read()) for p in runs]
    codes = sorted(c for c, _o, _e in results)
    assert codes == [0, 2], results
    winner = next(i for i, (c, _o, _e) in enumerate(results) if c == 0)
    loser_err = next(e for c, _o, e in results if c != 0)
    one_line_error(loser_err)
    assert temps(d) == []
    from mcap.reader import make_reader

    with open(d / outs[0], "rb") as fh:
        reader = make_reader(fh)
        if name == "fuse":
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            toml_seed = tomllib.loads((d / "x.config.toml").read_text())["seed"]
            assert int(meta["fuse_config"]["seed"]) == toml_seed == winner + 1
        else:
            topics = {c.topic for c in reader.get_summary().channels.values()}
            assert ("/a/odom", "/b/odom")[winner] in topics and ("/a/odom", "/b/odom")[1 - winner] not in topics


# ------------------------------------------------------------------------------------ §4 output = input


def test_no_command_writes_over_its_input(env) -> None:
    root = env["root"]
    d = _work(env, "same")
    shutil.copy(root / "c.mcap", d / "in.mcap")
    shutil.copy(root / "f.mcap", d / "est.mcap")
    os.link(env["bags"][0], d / "bag-link.mcap")  # the same file under another name: caught by inode
    os.makedirs(d / "ev")
    (d / "ev" / "evaluation.json").symlink_to(d / "est.mcap")  # an output name that leads to the input
    before = snapshot(d, *env["bags"])
    cases = [
        ["fuse", "in.mcap", "--mcap", "in.mcap", "--force"],
        ["localize", "est.mcap", "--params", str(root / "p.yaml"), "-o", "est.mcap", "--force", *LOC_TF],
        ["convert", *map(str, env["bags"]), "-o", "bag-link.mcap", "--force"],
        [*EVAL_SAME, "--out", "ev", "--force", "--no-plots"],
    ]
    for args in cases:
        r = toolkit(args, d)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        one_line_error(r.stderr, "input")
    assert snapshot(d, *env["bags"]) == before
