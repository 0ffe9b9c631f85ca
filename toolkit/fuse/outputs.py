"""Writing a fuse run's recordings: the .rrd and the MCAP at the same time (the .rrd in a forked child process
where that is safe, else in threads), each file atomically, and the resolved configuration next to each."""

from __future__ import annotations

import contextlib
import ctypes
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from toolkit.config import FuseConfig, write_config_toml
from toolkit.errors import ToolkitError, write_error
from toolkit.fuse.progress import Progress, no_progress
from toolkit.io.atomic import output_group, remove_stale_temps
from toolkit.model import FuseResult
from toolkit.record.live import LiveTarget


def config_path_for(output: Path) -> Path:
    """The resolved configuration written next to an output: `out.rrd` -> `out.config.toml`."""
    output = Path(output)
    return output.with_name(f"{output.stem}.config.toml")


def write_outputs(
    result: FuseResult,
    config: FuseConfig,
    rrd: Path | None = None,
    mcap: Path | None = None,
    force: bool = False,
    progress: Progress = no_progress,
    live: LiveTarget | None = None,
) -> list[Path]:
    """Write the .rrd and MCAP recordings and the resolved configuration next to each (see the module docstring);
    returns the paths written. The .rrd writer also streams the recording to the live viewers of `live` (with no
    `rrd`: only streams it). When one recording fails, no file of the call is left behind."""
    outputs = [Path(p) for p in (rrd, mcap) if p is not None]
    configs = list(dict.fromkeys(config_path_for(p) for p in outputs))
    streaming = live is not None and live.active
    if not outputs and not streaming:
        return []
    # every file of the run is written under a temporary name and all are published together at the end,
    # exclusively unless --force: a run that fails, or loses a race for the names, leaves nothing behind
    with output_group([*outputs, *configs], force) as group:
        rrd_tmp = group.temp(rrd) if rrd is not None else None
        mcap_tmp = group.temp(mcap) if mcap is not None else None

        def do_rrd() -> None:
            from toolkit.record.rrd import RrdOptions, write_rrd  # lazy: the writers load only when asked for

            t = time.perf_counter()
            opts = RrdOptions(
                covariance_rate_hz=config.record.covariance_rate_hz,
                covariance_sigma=config.record.covariance_sigma,
                cloud_color=config.record.lidar_color,
            )
            write_rrd(rrd_tmp, result, force=True, options=opts, live=live, name=rrd)
            result.timings_s["record_rrd"] = time.perf_counter() - t

        def do_mcap() -> None:
            from toolkit.record.mcap_out import write_fuse_mcap

            t = time.perf_counter()
            write_fuse_mcap(mcap_tmp, result, force=True, name=mcap)
            result.timings_s["record_mcap"] = time.perf_counter() - t

        jobs = [fn for fn, want in ((do_rrd, rrd is not None or streaming), (do_mcap, mcap is not None)) if want]
        progress("record")
        t0 = time.perf_counter()
        if len(jobs) == 2 and _can_fork_writer():
            # the two writers hold the GIL most of the time (rerun's Python layer and imports; numpy copies):
            # threads would take turns; a forked child writes the .rrd on the other core while this process
            # writes the MCAP
            errors = [e for e in _run_forked_and_here(do_rrd, do_mcap, result) if e is not None]
        else:
            with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
                done = [pool.submit(fn) for fn in jobs]
            errors = [e for e in (f.exception() for f in done) if e is not None]
        if errors:
            for p in outputs:  # a killed writer's own temporaries (its PID is dead by now)
                remove_stale_temps(p.parent)
            # Ctrl-C or SIGTERM first: the writer that was stopped for it reports only that it ended
            raise next((e for e in errors if isinstance(e, KeyboardInterrupt)), errors[0])
        for p in configs:
            try:
                write_config_toml(group.temp(p), config, force=True)
            except OSError as err:
                raise write_error(err, p) from err
    result.timings_s["record"] = time.perf_counter() - t0
    return [*outputs, *configs]


def _can_fork_writer() -> bool:
    """A forked .rrd writer is safe here: POSIX fork, 2+ cores, rerun not loaded in this process yet, no other
    Python thread, and no native thread of a runtime that names its threads (tokio, jemalloc, ...: a child
    forked beside running threads can inherit their locks held; OpenBLAS's unnamed workers have fork
    handlers). `toolkit fuse` passes at this point; a host process that recorded before (a test runner) gets
    the threaded writers. $TOOLKIT_RECORD_FORK=0 turns it off."""
    if not hasattr(os, "fork") or (os.cpu_count() or 1) < 2 or os.environ.get("TOOLKIT_RECORD_FORK", "1") == "0":
        return False
    if "rerun" in sys.modules or threading.active_count() > 1:
        return False
    try:
        tasks = Path("/proc/self/task")
        names = {(tasks / t / "comm").read_text().strip() for t in os.listdir(tasks)}
        return len(names) == 1  # every thread still carries the process's name
    except OSError:
        return False


def _run_forked_and_here(
    in_child: Callable[[], None], here: Callable[[], None], result: FuseResult
) -> list[BaseException | None]:
    """Run `in_child` in a forked child process and `here` in this one at the same time; returns each one's
    exception (None on success). The child reports its outcome and its `record_*` timings through a pipe."""
    sys.stdout.flush()
    sys.stderr.flush()
    r_fd, w_fd = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child: write, report, leave without running the parent's exit handlers
        code = 0
        try:
            os.close(r_fd)
            try:
                _die_with_parent(parent)
                in_child()
                msg: tuple = (None, {k: v for k, v in result.timings_s.items() if k.startswith("record_")})
            except BaseException as err:  # handed to the parent, which raises it
                try:
                    pickle.loads(pickle.dumps(err))  # the parent must be able to rebuild it
                    msg = (err, {})
                except Exception:
                    msg = (ToolkitError(f"{type(err).__name__}: {err}"), {})
            with os.fdopen(w_fd, "wb") as fh:
                pickle.dump(msg, fh)
        except BaseException:  # whatever happens, the child must not return into the caller
            code = 1
        finally:
            os._exit(code)
    os.close(w_fd)
    here_err: BaseException | None = None
    try:
        here()
    except BaseException as err:  # raised by the caller once the child is done
        here_err = err
        if isinstance(err, KeyboardInterrupt):  # Ctrl-C or SIGTERM: the writer stops now (its temps are removed)
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    with os.fdopen(r_fd, "rb") as fh:
        raw = fh.read()
    _, status = os.waitpid(pid, 0)
    try:
        child_err, timings = pickle.loads(raw)
        result.timings_s.update(timings)
    except Exception:
        child_err = ToolkitError(f"the .rrd writer process ended without a report (status {status})")
    return [child_err, here_err]


def _die_with_parent(parent: int) -> None:
    """In the forked writer: be killed when the parent dies (Linux PR_SET_PDEATHSIG; SIGKILL, as a writer stuck in
    native code would never run a Python handler), so a killed run leaves no writer behind; the writer only ever
    writes the parent's temporary name, the parent publishes, and the next run removes what a dead one left."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:  # the parent died before the line above
        raise ToolkitError("the run that started this writer has ended")
