"""Orchestration of a sweep: cells x seeds -> cached or computed fuse runs -> a SweepResult.

Order of work: expand the recipe, derive the seeds, key every (cell, seed) task, take what the
cache already holds; when something is left to compute, start the executor's workers and, while
they start up, prepare the input once per distinct `[input]` section; run the rest on the workers,
store each success in the cache as it arrives, then write the report. Interrupting (Ctrl-C) keeps
every finished cell; the next run computes only the others.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from toolkit.config import config_to_dict, set_dotted
from toolkit.errors import ConfigError, InputError, OutputExistsError, ToolkitError
from toolkit.sweep.cache import CellCache, canonical_json, cell_key
from toolkit.sweep.executors import Task, TaskOutcome, check_options, open_executor, require_dask
from toolkit.sweep.recipe import Recipe
from toolkit.sweep.report import preload, write_report
from toolkit.sweep.result import MANIFEST, CellRun, SweepResult
from toolkit.sweep.stats import to_float

CELLS_DIR = "cells"
DEFAULT_OUTPUTS = Path("outputs")


@dataclass(frozen=True)
class CellPayload:
    """What a worker needs for one (cell, seed): the resolved config, which shared input, where to record."""

    config: Any  # FuseConfig with its seed set
    input_group: str
    record_path: str | None = None
    node_threads: int | None = None  # EKF nodes at once (None: the worker's own); not part of the cell's key


# ------------------------------------------------------------------------------------------ seeds, stats


def derive_seeds(base: int, n: int) -> list[int]:
    """N seeds from the recipe seed: the first is the recipe seed itself (so one seed = `toolkit fuse`),
    the others drawn from numpy's SeedSequence([base, i]), deterministic and well separated."""
    import numpy as np

    if n < 1:
        raise ConfigError(f"--seeds must be at least 1, got {n}")
    drawn = (np.random.SeedSequence([int(base), i]).generate_state(1, dtype=np.uint32)[0] for i in range(1, n))
    return [int(base), *(int(s) for s in drawn)]


# ---------------------------------------------------------------------------------------- input identity


def input_identity(input_path: Path | None) -> str:
    """A cheap, stable identity of the input: the embedded scenario (its parameters are in the config and
    its generator in the code hash), or a file's absolute path, size, mtime and a hash of its ends."""
    if input_path is None:
        return "embedded-default-scenario"
    p = Path(input_path)
    paths = sorted(p.rglob("*")) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in paths:
        if not f.is_file():
            continue
        st = f.stat()
        h.update(f"{f.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
        with open(f, "rb") as fh:
            h.update(fh.read(1 << 20))
            if st.st_size > 2 << 20:
                fh.seek(-(1 << 20), os.SEEK_END)
                h.update(fh.read())
    return "file:" + h.hexdigest()[:24]


# ------------------------------------------------------------------------------------------ the worker


def compute_cell(shared: Mapping[str, Any], payload: CellPayload) -> dict[str, Any]:
    """Worker side of one (cell, seed): fuse + evaluate on the shared input; optionally record the .rrd."""
    from toolkit.fuse import run_fuse

    inp = shared[payload.input_group]
    result = run_fuse(inp, payload.config, metrics_only=payload.record_path is None, node_threads=payload.node_threads)
    if payload.record_path is not None:
        from toolkit.record.rrd import write_rrd

        write_rrd(Path(payload.record_path), result, True)
    return {
        "metrics": {k: to_float(v) for k, v in result.metrics.items()},
        "timings_s": {k: to_float(v) for k, v in getattr(result, "timings_s", {}).items()},
    }


def prepare_shared(input_path: Path | None, configs: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    """One prepared input per distinct `[input]` section: (group id -> FuseInput, group id -> error).

    A group whose input cannot be prepared (a ToolkitError) is reported, not raised, so it fails only
    its own cells; when every group fails, the first error is raised (the whole sweep cannot run)."""
    from toolkit.fuse import prepare_input

    shared: dict[str, Any] = {}
    bad: dict[str, str] = {}
    first: ToolkitError | None = None
    for group, cfg in configs.items():
        try:
            shared[group] = prepare_input(input_path, cfg)
        except ToolkitError as err:
            bad[group] = f"{type(err).__name__}: {err}"
            first = first or err
    if first is not None and not shared:
        raise first
    return shared, bad


def _input_group(config_dict: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical_json(config_dict.get("input", {})).encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------------------------- sweep


def check_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse a folder that holds something other than a sweep's outputs, unless `force`."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f"{out_dir} exists and is not a folder; give another --out")
    ours = (out_dir / MANIFEST).exists() or (out_dir / CELLS_DIR).is_dir()  # a finished or interrupted sweep
    if out_dir.is_dir() and any(out_dir.iterdir()) and not ours and not force:
        raise OutputExistsError(f"{out_dir} is not empty and holds no sweep outputs; pass --force or another --out")


def run_sweep(
    recipe: Recipe,
    *,
    seeds: int | None = None,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    input_path: str | os.PathLike[str] | None = None,
    record: bool = False,
    force: bool = False,
    write: bool = True,
    connect_timeout_s: float = 5.0,
    on_message: Callable[[str], None] | None = None,
    on_cell: Callable[[CellRun, int, int], None] | None = None,
) -> SweepResult:
    """Run every cell of `recipe` with `seeds` seeds (default: the recipe's), reusing cached cells.

    `force` recomputes cached cells and allows a non-sweep --out folder. `write` writes the report
    (results.csv, table.md, heatmaps, sweep.json) into `out_dir` at the end.
    """
    t_start = time.perf_counter()
    say = on_message or (lambda _m: None)
    check_options(executor, workers, scheduler)
    if executor == "dask":
        require_dask()  # say how to install the extra before any work is done
    out = Path(out_dir) if out_dir is not None else DEFAULT_OUTPUTS / recipe.name
    check_out_dir(out, force)
    inp_path = Path(input_path) if input_path is not None else None
    if inp_path is not None and not inp_path.exists():
        raise InputError(f"input {inp_path} does not exist")
    seed_list = derive_seeds(recipe.seed, seeds if seeds is not None else recipe.seeds)
    input_id = input_identity(inp_path)
    cache = CellCache(out / CELLS_DIR)

    runs: dict[str, CellRun] = {}
    order: list[str] = []
    todo: list[Task] = []
    group_configs: dict[str, Any] = {}
    for cell in recipe.cells:
        for seed in seed_list:
            cfg = set_dotted(cell.config, "seed", seed)
            cfg_dict = config_to_dict(cfg)
            key = cell_key(cfg_dict, seed, input_id)
            order.append(key)
            rrd = out / "rrd" / f"cell{cell.index:03d}_seed{seed}.rrd" if record else None
            runs[key] = run = CellRun(cell=cell, seed=seed, key=key, ok=False, cached=False, rrd=rrd)
            hit = None if force else cache.get(key)
            if hit is not None and (rrd is None or rrd.exists()):
                run.ok = run.cached = True
                run.metrics = dict(hit.get("metrics", {}))
                run.timings_s = dict(hit.get("timings_s", {}))
                run.wall_s = float(hit.get("wall_s", 0.0))
                continue
            group = _input_group(cfg_dict)
            group_configs.setdefault(group, cfg)
            todo.append(Task(key=key, payload=CellPayload(cfg, group, None if rrd is None else str(rrd))))

    n_total = len(order)
    n_cached = n_total - len(todo)
    nc, ns = len(recipe.cells), len(seed_list)
    say(f"{recipe.name}: {nc} cell{'s' * (nc != 1)} x {ns} seed{'s' * (ns != 1)} = {n_total} runs, {n_cached} cached")
    done = [0]

    def finished(run: CellRun) -> None:
        done[0] += 1
        if on_cell is not None:
            on_cell(run, done[0], n_total)

    for key in order:
        if runs[key].cached:
            finished(runs[key])

    prepare_s = 0.0
    if todo:
        if record:
            (out / "rrd").mkdir(parents=True, exist_ok=True)

        def arrived(outcome: TaskOutcome) -> None:
            run = runs[outcome.key]
            run.wall_s = outcome.wall_s
            run.worker = outcome.worker
            if outcome.ok:
                run.ok = True
                run.metrics = dict(outcome.value["metrics"])
                run.timings_s = dict(outcome.value.get("timings_s", {}))
                cache.put(
                    outcome.key,
                    {
                        "cell": run.cell.label,
                        "seed": run.seed,
                        "metrics": run.metrics,
                        "timings_s": run.timings_s,
                        "wall_s": run.wall_s,
                    },
                )
            else:
                run.error = outcome.error
                run.traceback = outcome.traceback
            finished(run)

        # the workers start (and warm up) while this process prepares the input they share
        with open_executor(
            executor,
            workers=workers,
            scheduler=scheduler,
            n_tasks=len(todo),
            connect_timeout_s=connect_timeout_s,
            on_start=say,
        ) as session:
            if write:  # the report's imports (~0.5 s), in a thread while the workers start: a fresh process's
                # fork server warms up on one core, and a process that imported them before pays nothing
                threading.Thread(target=preload, name="report-imports", daemon=True).start()
            t0 = time.perf_counter()
            shared, bad = prepare_shared(inp_path, group_configs)
            prepare_s = time.perf_counter() - t0
            say(f"input prepared in {prepare_s:.1f} s")
            if bad:  # an [input] section that cannot be loaded fails its cells only
                for task in [t for t in todo if t.payload.input_group in bad]:
                    runs[task.key].error = bad[task.payload.input_group]
                    finished(runs[task.key])
            todo_run = [t for t in todo if t.payload.input_group not in bad]
            threads = session.last_round_threads()
            if threads is not None:  # the tasks start in order: the final n_workers ones are the last round
                for i in range(max(0, len(todo_run) - session.n_workers), len(todo_run)):
                    task = todo_run[i]
                    todo_run[i] = Task(task.key, replace(task.payload, node_threads=threads))
            if todo_run:
                session.run(compute_cell, shared, todo_run, arrived)

    all_runs = [runs[k] for k in order]
    result = SweepResult(
        recipe=recipe,
        seeds=seed_list,
        runs=all_runs,
        out_dir=out,
        executor=executor,
        workers=workers,
        computed=len(todo),
        cached=n_cached,
        failed=sum(1 for r in all_runs if not r.ok),
        wall_s=time.perf_counter() - t_start,
        prepare_s=prepare_s,
    )
    if write:
        write_report(result)
    return result
