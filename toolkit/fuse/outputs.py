"""Writing a fuse run's recordings: the .rrd and the MCAP at the same time (the .rrd in a forked child process
where that is safe, else in threads), each file atomically, and the resolved configuration next to each."""

from __future__ import annotations

import os
import pickle
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from toolkit.config import FuseConfig, write_config_toml
from toolkit.errors import ToolkitError
from toolkit.fuse.progress import Progress, no_progress
from toolkit.io.atomic import check_writable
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
    """Write the .rrd and MCAP recordings (at the same time: the .rrd in a forked child process where that is
    safe, see `_can_fork_writer`, else in threads) and the resolved configuration next to each; returns the
    paths written. The .rrd writer also streams the recording to the live viewers of `live` (with no `rrd`:
    only streams it).

    Each file is written atomically; when one recording fails, the other one of this call is removed too,
    so a failed run leaves no output behind."""
    outputs = [Path(p) for p in (rrd, mcap) if p is not None]
    configs = list(dict.fromkeys(config_path_for(p) for p in outputs))
    for p in [*outputs, *configs]:
        check_writable(p, force)

    def do_rrd() -> None:
        from toolkit.record.rrd import RrdOptions, write_rrd  # lazy: the writers load only when asked for

        t = time.perf_counter()
        opts = RrdOptions(
            covariance_rate_hz=config.record.covariance_rate_hz,
            covariance_sigma=config.record.covariance_sigma,
            cloud_color=config.record.lidar_color,
        )
        write_rrd(rrd, result, force=force, options=opts, live=live)
        result.timings_s["record_rrd"] = time.perf_counter() - t

    def do_mcap() -> None:
        from toolkit.record.mcap_out import write_fuse_mcap

        t = time.perf_counter()
        write_fuse_mcap(mcap, result, force=force)
        result.timings_s["record_mcap"] = time.perf_counter() - t

    streaming = live is not None and live.active
    wanted = ((do_rrd, rrd, rrd is not None or streaming), (do_mcap, mcap, mcap is not None))
    jobs = [(fn, Path(p) if p is not None else None) for fn, p, want in wanted if want]
    if not jobs:
        return []
    progress("record")
    t0 = time.perf_counter()
    if len(jobs) == 2 and _can_fork_writer():
        # the two writers hold the GIL most of the time (rerun's Python layer and imports; numpy copies):
        # threads would take turns; a forked child writes the .rrd on the other core while this process
        # writes the MCAP
        errors = _run_forked_and_here(do_rrd, do_mcap, result)
        futures = [(e, p) for e, (_fn, p) in zip(errors, jobs, strict=True)]
    else:
        with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
            done = [(pool.submit(fn), p) for fn, p in jobs]
        futures = [(f.exception(), p) for f, p in done]
    errors = [e for e, _p in futures if e is not None]
    if errors:
        for e, p in futures:
            if e is None and p is not None and p.exists():
                p.unlink()  # its sibling failed: leave nothing of this run behind
        raise errors[0]
    for p in configs:
        write_config_toml(p, config, force=force)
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
    pid = os.fork()
    if pid == 0:  # the child: write, report, leave without running the parent's exit handlers
        code = 0
        try:
            os.close(r_fd)
            try:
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
    with os.fdopen(r_fd, "rb") as fh:
        raw = fh.read()
    _, status = os.waitpid(pid, 0)
    try:
        child_err, timings = pickle.loads(raw)
        result.timings_s.update(timings)
    except Exception:
        child_err = ToolkitError(f"the .rrd writer process ended without a report (status {status})")
    return [child_err, here_err]
