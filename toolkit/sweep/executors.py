"""Run independent tasks in parallel: a local process pool or a Dask distributed cluster.

`open_executor` starts the workers and yields a session; while they start up (and warm up: imports,
numba's cache) the caller can prepare what the tasks share. Local workers are forked from Python's fork
server, which imports the warm-up module once: the first pool of a process waits for it (1-1.5 s), every
later one starts warm at once. `session.run(fn, shared, tasks)` runs the
module-level function `fn(shared, payload)` per task. `shared` (the prepared input every cell reads)
travels to each worker once: through one temporary pickle file that every local worker loads on its
first task, through `Client.scatter(broadcast=True)` on Dask; never once per task. A task that raises
becomes a failed TaskOutcome carrying its error and traceback; the other tasks go on. Outcomes are
handed to `on_done` in completion order, in the calling process.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import importlib.util
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import pickle
import re
import signal
import sys
import tempfile
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from toolkit.errors import ToolkitError

EXECUTORS = ("local", "dask")
WARM_MODULE = "toolkit.sweep.worker_warm"  # what warms a worker up: imported before its first task
DASK_INSTALL_HINT = "pip install 'toolkit[cluster]'"
DEFAULT_CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Task:
    """One unit of work: `fn(shared, payload)`; `key` identifies it in the outcome."""

    key: str
    payload: Any


@dataclass(frozen=True)
class TaskOutcome:
    key: str
    ok: bool
    value: Any = None
    error: str | None = None
    traceback: str | None = None
    wall_s: float = 0.0
    worker: str = ""


class ExecutorError(ToolkitError):
    """The executor itself cannot run (missing extra, unreachable scheduler, bad option)."""


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def call_task(fn: Callable[[Any, Any], Any], shared: Any, key: str, payload: Any) -> TaskOutcome:
    """Run one task, turning an exception into a failed outcome (so one bad cell aborts nothing)."""
    t0 = time.perf_counter()
    worker = f"pid {os.getpid()}"
    try:
        value = fn(shared, payload)
    except Exception as err:
        return TaskOutcome(
            key=key,
            ok=False,
            error=f"{type(err).__name__}: {err}",
            traceback=traceback.format_exc(),
            wall_s=time.perf_counter() - t0,
            worker=worker,
        )
    return TaskOutcome(key=key, ok=True, value=value, wall_s=time.perf_counter() - t0, worker=worker)


def check_options(executor: str, workers: int | None, scheduler: str | None) -> None:
    """The executor options' own errors, before any work is done."""
    if executor not in EXECUTORS:
        raise ExecutorError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise ExecutorError(f"--workers must be at least 1, got {workers}")
    if scheduler and executor != "dask":
        raise ExecutorError("--scheduler needs --executor dask")
    if scheduler:
        check_scheduler_address(scheduler)


_ADDRESS = re.compile(
    r"^(?:(?P<scheme>[a-z][a-z0-9+]*)://)?(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+)(?::(?P<port>\d+))?$"
)


def check_scheduler_address(address: str) -> None:
    """ExecutorError unless `address` reads as a Dask address ([scheme://]host[:port]), before any connection:
    a malformed one would otherwise cost distributed's whole connect timeout and a traceback from its client."""
    m = _ADDRESS.match(address.strip())
    if m is None or (m["port"] is not None and not 0 < int(m["port"]) < 65536):
        raise ExecutorError(
            f"--scheduler {address!r} is not a Dask scheduler address; give [tcp://]host:port, e.g. tcp://10.0.0.5:8786"
        )
    if m["scheme"] not in (None, "tcp", "tls", "ws", "wss", "ucx", "inproc"):
        raise ExecutorError(
            f"--scheduler {address!r}: unknown protocol {m['scheme']!r}; use tcp://, tls://, ws://, wss:// or ucx://"
        )


class Session:
    """Workers ready to run tasks; made by open_executor."""

    n_workers: int = 1
    explicit: bool = True  # the worker count was the user's (--workers), not the default
    own_cores: bool = True  # the workers are processes on this machine's cores (not a remote cluster's)

    def last_round_threads(self) -> int | None:
        """EKF threads for each task of the last round (the final n_workers tasks), or None to keep the
        workers' own: as the other workers run out of tasks their cores fall idle, and the independent EKF
        nodes of the cells still running take them over (results do not depend on threads). Only on this
        machine's own cores, and never against a TOOLKIT_FILTER_THREADS the user exported."""
        if not self.own_cores or self.n_workers < 2 or "TOOLKIT_FILTER_THREADS" in os.environ:
            return None
        return self.n_workers * filter_threads_per_worker(self.n_workers, self.explicit)

    def run(
        self,
        fn: Callable[[Any, Any], Any],
        shared: Any,
        tasks: Sequence[Task],
        on_done: Callable[[TaskOutcome], None] | None = None,
    ) -> list[TaskOutcome]:
        """Run `tasks` and return their outcomes in task order; `on_done` sees each as it completes."""
        by_key: dict[str, TaskOutcome] = {}
        with contextlib.closing(self._outcomes(fn, shared, tasks)) as outcomes:  # closed now if on_done raises
            for outcome in outcomes:
                by_key[outcome.key] = outcome
                if on_done is not None:
                    on_done(outcome)
        return [by_key[t.key] for t in tasks]

    def _outcomes(self, fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Task]) -> Iterator[TaskOutcome]:
        """Every task's outcome, in completion order."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError


@contextlib.contextmanager
def open_executor(
    executor: str = "local",
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    n_tasks: int | None = None,
    warm: str | None = WARM_MODULE,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    on_start: Callable[[str], None] | None = None,
) -> Iterator[Session]:
    """Start the workers and yield a Session; on leaving, stop them (at once when an exception, such as an
    interrupt, leaves the block: what has not started is cancelled).

    `warm` names a module whose import warms a worker up (imports, numba's cache): the local fork server
    imports it once, a Dask worker (or a spawned one, where there is no fork server) on its own.

    executor "local": a pool of `workers` processes (default: the number of cores; never more than
    `n_tasks`). executor "dask": the cluster at `scheduler`, or a LocalCluster of `workers` single-threaded
    worker processes when no address is given.
    """
    check_options(executor, workers, scheduler)
    n = workers or default_workers()
    explicit = workers is not None
    if executor == "dask":
        session: Session = _DaskSession(n, explicit, scheduler, connect_timeout_s, warm, on_start)
    else:
        session = _PoolSession(min(n, n_tasks) if n_tasks else n, explicit, warm, on_start)
    try:
        yield session
    except BaseException:
        session.abort()
        raise
    session.close()


# ----------------------------------------------------------------------------------------- local pool

_WORKER_SHARED: tuple[str, Any] | None = None  # (file, value) of the shared input this worker loaded


def _init_worker(warm: str | None, toolkit_env: dict[str, str]) -> None:
    # a forked worker has the fork server's environment: the TOOLKIT_* variables are the caller's, as now
    for k in [k for k in os.environ if k.startswith("TOOLKIT_") and k not in toolkit_env]:
        del os.environ[k]
    os.environ.update(toolkit_env)
    atexit.register(_leave_now)  # registered last, so it runs first at exit
    _import_warm(warm)


def _import_warm(warm: str | None) -> None:
    if warm is not None:
        with contextlib.suppress(Exception):  # only a head start: a task meets the same failure and reports it
            importlib.import_module(warm)


def _leave_now() -> None:
    """A pool worker's exit, without the interpreter's teardown: freeing a worker that ran fuse cells
    (numba's and rerun's state, a large heap) took ~0.6 s, paid by every sweep when the pool shuts down.
    Safe here: results travel synchronously (a SimpleQueue), so nothing is left to flush but stdio."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


def _started() -> int:
    return os.getpid()


def _shared_value(path: str) -> Any:
    global _WORKER_SHARED
    if _WORKER_SHARED is None or _WORKER_SHARED[0] != path:
        with open(path, "rb") as fh:
            _WORKER_SHARED = (path, pickle.load(fh))
    return _WORKER_SHARED[1]


def _pool_call(fn: Callable[[Any, Any], Any], shared_path: str, key: str, payload: Any) -> TaskOutcome:
    try:
        shared = _shared_value(shared_path)
    except Exception as err:
        return TaskOutcome(key=key, ok=False, error=f"cannot load the shared input: {type(err).__name__}: {err}")
    return call_task(fn, shared, key, payload)


# The environment of the local fork server (read when a process starts: every worker forked from it has it)
# and of our Dask LocalCluster's workers; values the user exported win. Why:
# - one thread per BLAS/OpenMP library: N single-threaded workers on N cores (Dask's nanny does the same);
# - glibc malloc keeps large blocks on the heap instead of mmap/munmap per array and does not trim it:
#   a fuse cell allocates arrays of ~100 MB over and over; with glibc's defaults each is page-faulted and
#   zeroed afresh by the kernel, which is memory-bandwidth bound and made 2 concurrent workers barely
#   faster than 1 on a 2-core VM (measured per 300 s fuse run: 1 worker 1.58 s; 2 concurrent workers
#   2.65 s each by default, 1.8 s each with these settings). Workers keep their peak memory instead.
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "MALLOC_MMAP_THRESHOLD_": str(1 << 30),
    "MALLOC_TRIM_THRESHOLD_": str(1 << 32),
}


def filter_threads_per_worker(n_workers: int, explicit: bool) -> int:
    """EKF threads per worker: one when the user chose --workers (N workers = N cores, each cell on one);
    by default the cores shared out among the workers, so that spare cores (fewer cells than cores) run a
    cell's three EKF nodes in parallel and N workers on N cores never oversubscribe."""
    if explicit:
        return 1
    return max(1, default_workers() // max(1, n_workers))


def _toolkit_env(n_workers: int, explicit: bool) -> dict[str, str]:
    """The TOOLKIT_* variables of a pool's workers: the caller's, and the EKF threads of each worker."""
    env = {k: v for k, v in os.environ.items() if k.startswith("TOOLKIT_")}
    env.setdefault("TOOLKIT_FILTER_THREADS", str(filter_threads_per_worker(n_workers, explicit)))
    return env


@contextlib.contextmanager
def _process_environment() -> Iterator[None]:
    """Export WORKER_ENV (what is read when a process starts) while the fork server or spawned workers start."""
    added = {k: v for k, v in WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _shared_dir() -> str | None:
    """Where the shared input's pickle goes: RAM-backed /dev/shm when there is one."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


def _pool_context(warm: str | None) -> multiprocessing.context.BaseContext:
    """Python's fork server where there is one (a clean single-threaded process: no fork of a caller that
    may hold threads), importing `warm` once for every worker it forks; else spawn."""
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover - Windows
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    # read when the server starts (the first pool of this process); later pools reuse it as it is
    ctx.set_forkserver_preload(["__main__", *([warm] if warm else [])])
    with _process_environment(), _interrupts_ignored_by_children():
        multiprocessing.forkserver.ensure_running()  # starts it (and its imports) without waiting for them
    return ctx


@contextlib.contextmanager
def _interrupts_ignored_by_children():
    """Start the fork server with SIGINT ignored (an ignored signal stays ignored across exec, and Python then
    installs no KeyboardInterrupt handler): Ctrl-C reaches the whole process group, and the server, busy with
    its imports, and the workers it forks would each print a KeyboardInterrupt traceback; the caller handles
    the interrupt and stops them (`_abort_pool`)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class _PoolSession(Session):
    """A pool of `n` worker processes (also for n = 1: the same semantics whatever the worker count), all
    started at once, in a thread: while the fork server finishes its imports the caller prepares the input."""

    def __init__(self, n: int, explicit: bool, warm: str | None, on_start) -> None:
        ctx = _pool_context(warm)
        self.n_workers, self.explicit = n, explicit
        self._files: list[str] = []
        self.pool = ProcessPoolExecutor(
            max_workers=n, mp_context=ctx, initializer=_init_worker, initargs=(warm, _toolkit_env(n, explicit))
        )
        self._start_error: BaseException | None = None
        if ctx.get_start_method() == "forkserver":  # a fork waits for the server's imports: not this thread
            # a daemon: an interrupted sweep does not wait at exit for a fork server still busy with its imports
            self._starter: threading.Thread | None = threading.Thread(
                target=self._start, name="pool-start", daemon=True
            )
            self._starter.start()
        else:
            self._starter = None
            with _process_environment():  # a spawned worker copies the environment as it starts
                self._start()
        if on_start:
            on_start(f"local executor, {n} worker process{'es' if n > 1 else ''}")

    def _start(self) -> None:
        try:
            for _ in range(self.n_workers):  # a submit that finds no idle worker starts one: start them all now
                self.pool.submit(_started)
        except BaseException as err:  # raised in the caller's thread by _started_pool
            self._start_error = err

    def _join_starter(self, timeout_s: float | None = None) -> None:
        """Wait for the starting thread (at most the fork server's start-up; `timeout_s`: give up waiting then)."""
        if self._starter is not None:
            self._starter.join(timeout_s)
            if not self._starter.is_alive():
                self._starter = None

    def _started_pool(self) -> ProcessPoolExecutor:
        self._join_starter()
        if self._start_error is not None:
            raise ExecutorError(f"cannot start the local worker processes: {self._start_error}") from None
        return self.pool

    def _outcomes(self, fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Task]) -> Iterator[TaskOutcome]:
        fd, path = tempfile.mkstemp(prefix="toolkit-shared-", suffix=".pickle", dir=_shared_dir())
        self._files.append(path)
        with os.fdopen(fd, "wb") as fh:
            pickle.dump(shared, fh, protocol=pickle.HIGHEST_PROTOCOL)
        pool = self._started_pool()
        pending = {pool.submit(_pool_call, fn, path, t.key, t.payload): t for t in tasks}
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                yield _future_outcome(fut, pending.pop(fut))

    def close(self) -> None:
        try:
            self._join_starter()
            self.pool.shutdown(wait=True)  # also after a failed start: the workers that did start stop
        finally:
            self._remove_files()
        self._started_pool()  # a start-up failure that no task has reported yet

    def abort(self) -> None:
        try:
            self._join_starter(timeout_s=1.0)  # interrupted: a cold fork server may still be importing for seconds
            _abort_pool(self.pool)
        finally:
            self._remove_files()

    def _remove_files(self) -> None:
        for path in self._files:
            with contextlib.suppress(OSError):
                os.unlink(path)
        self._files.clear()


def _future_outcome(fut: Any, task: Task) -> TaskOutcome:
    """A future's outcome (a local or a Dask one); a failed one when the task could not run at all (its worker
    died, BrokenProcessPool, or the task could not be pickled)."""
    try:
        return fut.result()
    except Exception as err:
        return TaskOutcome(key=task.key, ok=False, error=f"{type(err).__name__}: {err}")


def _abort_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and stop the workers now (an interrupted sweep must not linger)."""
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5)


# ----------------------------------------------------------------------------------------------- dask


def require_dask() -> Any:
    """Import dask.distributed or say how to install it."""
    if importlib.util.find_spec("distributed") is None:
        raise ExecutorError(f"--executor dask needs Dask distributed, which is not installed: {DASK_INSTALL_HINT}")
    try:
        import distributed
    except ImportError as err:
        raise ExecutorError(f"--executor dask: cannot import Dask distributed ({err}); {DASK_INSTALL_HINT}") from err
    return distributed


def connect_dask(
    scheduler: str | None, workers: int, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S, explicit: bool = True
) -> tuple[Any, Any]:
    """(client, cluster-or-None): a client of the scheduler at `scheduler`, or of a new LocalCluster."""
    distributed = require_dask()
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as err:
            raise ExecutorError(
                f"cannot reach the Dask scheduler at {scheduler} within {timeout_s:g} s ({type(err).__name__}: {err});"
                " check the address (e.g. tcp://host:8786) and that `dask scheduler` is running"
            ) from None
        return client, None
    import dask

    # Dask's nanny exports MALLOC_TRIM_THRESHOLD_=65536 to its workers: glibc then returns memory to the
    # OS after almost every large free, which makes the pipeline's array-heavy cells ~2x slower (measured:
    # 1.75 s -> 3.30 s per fuse run). Our LocalCluster lives for one sweep only: it gets WORKER_ENV.
    wenv = {**WORKER_ENV, "TOOLKIT_FILTER_THREADS": str(filter_threads_per_worker(workers, explicit))}
    env = {f"distributed.nanny.pre-spawn-environ.{k}": os.environ.get(k, v) for k, v in wenv.items()}
    with dask.config.set(env):
        cluster = distributed.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.ERROR
        )
    try:
        client = distributed.Client(cluster, set_as_default=False)
    except BaseException:
        cluster.close()
        raise
    return client, cluster


def _dask_call(fn: Callable[[Any, Any], Any], shared: Any, key: str, payload: Any) -> TaskOutcome:
    outcome = call_task(fn, shared, key, payload)
    try:
        from distributed import get_worker

        worker = get_worker().address
    except Exception:
        return outcome
    return TaskOutcome(**{**outcome.__dict__, "worker": worker})


class _DaskSession(Session):
    """Tasks on a Dask cluster: the one at `scheduler`, or a LocalCluster of `n` workers started here."""

    def __init__(
        self, n: int, explicit: bool, scheduler: str | None, timeout_s: float, warm: str | None, on_start
    ) -> None:
        self._distributed = require_dask()
        self.client, self.cluster = connect_dask(scheduler, n, timeout_s, explicit)
        self.explicit, self.own_cores = explicit, self.cluster is not None
        try:
            addresses = list(self.client.scheduler_info().get("workers", {}))
            if warm is not None:  # one warm-up task pinned to each worker, queued ahead of the real ones
                self._warm = [
                    self.client.submit(_import_warm, warm, workers=[a], allow_other_workers=False, pure=False)
                    for a in addresses
                ]
        except BaseException:
            self.abort()  # a failed start: no results to protect, nothing to wait for
            raise
        self.n_workers = len(addresses)
        if on_start:
            on_start(f"dask executor on {scheduler or 'a LocalCluster'}, {self.n_workers} workers")

    def _outcomes(self, fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Task]) -> Iterator[TaskOutcome]:
        client = self.client
        shared_future = client.scatter(shared, broadcast=True, hash=False)
        run_id = uuid.uuid4().hex[:8]
        futures: dict[Any, Task] = {}
        try:
            for t in tasks:
                fut = client.submit(
                    _dask_call, fn, shared_future, t.key, t.payload, key=f"cell-{t.key}-{run_id}", pure=False
                )
                futures[fut] = t
            for fut in self._distributed.as_completed(list(futures), loop=client.loop):
                yield _future_outcome(fut, futures.pop(fut))
        finally:
            if futures:
                client.cancel(list(futures), force=True)

    def close(self) -> None:
        if self.cluster is not None:  # our own workers: their shutdown races their heartbeats (dask#7105)
            with contextlib.suppress(Exception):
                self.client.run(_quiet_logging, on_error="ignore")
        self.abort()

    def abort(self) -> None:
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def _quiet_logging() -> None:
    """On a worker that is about to stop: its results are in, so what it logs while the scheduler goes away
    (a heartbeat to a closed stream, logged as an error with a traceback) is noise."""
    logging.disable(logging.CRITICAL)
