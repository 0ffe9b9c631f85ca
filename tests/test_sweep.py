"""Sweeps: recipe grids, the per-cell cache, local and Dask executors, reports (issue 6).

Real parts throughout: a short generated scenario (synth -> convert -> MCAP, 25 s), the real
fuse pipeline in every cell, real process pools, a real Dask LocalCluster with two workers.
"""

from __future__ import annotations

import csv
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from toolkit.errors import ConfigError, OutputExistsError
from toolkit.sweep import executors
from toolkit.sweep.cache import CellCache, cell_key
from toolkit.sweep.executors import ExecutorError, Task, default_workers, filter_threads_per_worker, open_executor
from toolkit.sweep.recipe import load_recipe, parse_recipe
from toolkit.sweep.run import derive_seeds, run_sweep
from toolkit.sweep.stats import monte_carlo

REPO = Path(__file__).resolve().parents[1]
SCENARIO_S = 20.0

# Table I's noise on a short scenario: two perception settings, two seeds -> 4 runs.
SHORT_RECIPE = f"""
seed = 7

[sweep]
description = "test sweep"

[[sweep.tables]]
title = "short table"
metric = "fused_ate_trans_rmse"
baseline = "baseline_ate_trans_rmse"
rows = "perception.gamma_deg"
columns = "perception.sigma_m"

[sweep.tables.paper]
rows = [10.0]
columns = [0.3, 0.9]
values = [[0.095, 0.183]]
baseline = 0.846

[input]
scenario_duration_s = {SCENARIO_S}

[raw_noise]
sigma_m = 2.5
gamma_deg = 0.0

[perception]
sigma_m = [0.3, 0.9]
gamma_deg = 10.0
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A module-wide cache of the generated scenario and the short recipe."""
    root = tmp_path_factory.mktemp("sweep")
    old = os.environ.get("TOOLKIT_CACHE_DIR")
    os.environ["TOOLKIT_CACHE_DIR"] = str(root / "scenario-cache")
    recipe = _write(root / "short.toml", SHORT_RECIPE)
    yield {"root": root, "recipe": recipe}
    if old is None:
        os.environ.pop("TOOLKIT_CACHE_DIR", None)
    else:
        os.environ["TOOLKIT_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def reference(env: dict[str, Path]):
    """The short recipe with 2 seeds on 2 local worker processes."""
    return run_sweep(load_recipe(env["recipe"]), seeds=2, workers=2, out_dir=env["root"] / "local2")


def _numbers(result) -> dict[tuple[int, int], dict[str, float | str]]:
    """(cell, seed) -> metrics, NaN spelled "nan" so that equal results compare equal (NaN != NaN)."""
    return {(r.cell.index, r.seed): {k: "nan" if v != v else v for k, v in r.metrics.items()} for r in result.runs}


# ------------------------------------------------------------------------------------------ recipes


def test_grid_expansion_product_extra_cells_and_dedup() -> None:
    r = parse_recipe(
        {
            "seed": 3,
            "raw_noise": {"sigma_m": 1.0},
            "perception": {"sigma_m": [0.3, 0.6, 0.9], "gamma_deg": [10, 15]},
            "sweep": {
                "grid": {"decimate.perception_keep_every": [1, 40]},
                "cells": [
                    {"perception": {"sigma_m": 5.0, "gamma_deg": 5.0}},
                    {"perception.sigma_m": 0.3, "perception.gamma_deg": 10.0, "decimate.perception_keep_every": 1},
                ],
            },
        },
        name="t",
    )
    # 3 x 2 x 2 product in file order (last axis fastest), then one new extra cell (the second duplicates cell 0)
    assert len(r.cells) == 13
    assert r.swept_keys == ("perception.sigma_m", "perception.gamma_deg", "decimate.perception_keep_every")
    assert [c.swept["perception.sigma_m"] for c in r.cells[:4]] == [0.3, 0.3, 0.3, 0.3]
    assert [c.swept["perception.gamma_deg"] for c in r.cells[:4]] == [10.0, 10.0, 15.0, 15.0]
    assert [c.swept["decimate.perception_keep_every"] for c in r.cells[:4]] == [1, 40, 1, 40]
    extra = r.cells[-1]
    assert extra.config.perception.sigma_m == 5.0 and extra.config.perception.gamma_deg == 5.0
    assert extra.config.decimate.perception_keep_every == 1  # not set by the extra cell: the default
    # base values reach every cell; the typed config holds the swept value
    assert all(c.config.raw_noise.sigma_m == 1.0 and c.config.seed == 3 for c in r.cells)
    assert r.cells[5].config.perception.sigma_m == 0.6 and r.cells[5].config.decimate.perception_keep_every == 40
    assert r.cells[0].label == "perception.sigma_m=0.3,perception.gamma_deg=10,decimate.perception_keep_every=1"
    assert r.seed == 3 and [c.index for c in r.cells] == list(range(13))


def test_list_valued_keys_need_a_list_of_lists() -> None:
    cfg15 = [True, True, False] + [False] * 12
    # a plain list for a list-valued key is a value, not an axis
    r = parse_recipe({"node2": {"pose1_config": [True, True, False, False, False, True] + [False] * 9}})
    assert len(r.cells) == 1 and r.swept_keys == ()
    r = parse_recipe({"sweep": {"grid": {"node2.pose1_config": [cfg15, [True] * 15]}}})
    assert len(r.cells) == 2 and r.cells[0].config.node2.pose1_config == tuple(cfg15)


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"perception": {"sigma_mm": [0.3]}}, "perception.sigma_mm"),
        ({"perceptoin": {"sigma_m": 1.0}}, "perceptoin.sigma_m"),
        ({"perception": {"sigma_m": []}}, "empty grid for 'perception.sigma_m'"),
        ({"sweep": {"grid": {"raw_noise.gamma_deg": []}}}, "empty grid for 'raw_noise.gamma_deg'"),
        ({"sweep": {"grid": {"raw_noise.gama_deg": [1]}}}, "raw_noise.gama_deg"),
        ({"sweep": {"cells": [{"perception.sigmaa": 1}]}}, "perception.sigmaa"),
        ({"sweep": {"colour": 1}}, "sweep.colour"),
        ({"perception": {"sigma_m": [0.3, -1.0]}}, "perception.sigma_m"),
        ({"perception": {"sigma_m": [0.3, "big"]}}, "perception.sigma_m"),
        (
            {"perception": {"sigma_m": [0.3]}, "sweep": {"tables": [{"metric": "m", "rows": "x.y", "columns": "z"}]}},
            "x.y",
        ),
        ({"sweep": {"seeds": 0}}, "sweep.seeds"),
    ],
)
def test_recipe_errors_name_the_key(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=None) as err:
        parse_recipe(data, name="bad")
    assert needle in str(err.value)


def test_shipped_recipes_carry_the_paper_values() -> None:
    expected = {
        "paper_table1": (0.846, 0.0, [[0.095, 0.155, 0.183], [0.097, 0.144, 0.185]], (1, 1)),
        "paper_table2": (1.311, 1.0, [[0.111, 0.230, 0.217], [0.123, 0.235, 0.250]], (1, 1)),
        "paper_table3": (1.061, 0.5, [[0.318, 0.825, 0.560], [0.446, 0.641, 0.499]], (2, 40)),
    }
    for name, (baseline, gamma_raw, values, keep) in expected.items():
        r = load_recipe(REPO / "recipes" / f"{name}.toml")
        assert r.name == name and len(r.cells) == 6
        t, *smoother_tables = r.tables  # the paper's table, then the smoother's and the node 2 / smoother ratio
        assert [x.metric for x in smoother_tables] == ["smoother_ate_trans_rmse", "fused_over_smoother_ate_trans_rmse"]
        assert all(c.config.smoother.enabled for c in r.cells)
        assert t.paper is not None and t.paper.baseline == baseline and [list(v) for v in t.paper.values] == values
        assert t.paper.rows == (10.0, 15.0) and t.paper.columns == (0.3, 0.6, 0.9)
        assert t.paper.value(15, 0.6) == values[1][1]
        for c in r.cells:
            assert c.config.raw_noise.sigma_m == 2.5 and c.config.raw_noise.gamma_deg == gamma_raw
            assert (c.config.decimate.raw_keep_every, c.config.decimate.perception_keep_every) == keep
        assert {(c.config.perception.sigma_m, c.config.perception.gamma_deg) for c in r.cells} == {
            (s, g) for s in (0.3, 0.6, 0.9) for g in (10.0, 15.0)
        }
    basic = load_recipe(REPO / "recipes" / "paper_basic.toml")
    (cell,) = basic.cells
    assert cell.config.raw_noise.sigma_m == 0.0 and cell.config.raw_noise.gamma_deg == 0.0
    assert cell.config.perception.sigma_m == 5.0 and cell.config.perception.gamma_deg == 5.0
    assert basic.reference == {"fused_ate_trans_mean": 0.127, "fused_ate_rot_mean_deg": 1.080}
    outl = load_recipe(REPO / "recipes" / "outliers.toml")
    gates = {c.config.node2.pose1_rejection_threshold for c in outl.cells}
    assert math.inf in gates and len(gates) == 2
    assert max(c.config.perception.outlier_fraction for c in outl.cells) > 0


# ----------------------------------------------------------------------------------- seeds, stats, cache


def test_seeds_are_deterministic_and_distinct() -> None:
    s = derive_seeds(7, 5)
    assert s == derive_seeds(7, 5) and s[0] == 7 and len(set(s)) == 5
    assert derive_seeds(7, 2) == s[:2]  # more seeds extend, never reshuffle (the cache stays valid)
    assert derive_seeds(8, 3)[1:] != s[1:3]


def test_monte_carlo_statistics() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(2.0, 0.5, size=7)
    st = monte_carlo([{"m": v, "only_some": 1.0} if i else {"m": v} for i, v in enumerate(x)])["m"]
    # independent: t_{0.975, 6} = 2.446911851 (tables)
    half = 2.446911851 * x.std(ddof=1) / math.sqrt(7)
    assert st.n == 7 and st.mean == pytest.approx(x.mean(), rel=1e-12)
    assert st.std == pytest.approx(x.std(ddof=1), rel=1e-12)
    assert (st.ci95_lo, st.ci95_hi) == pytest.approx((x.mean() - half, x.mean() + half), rel=1e-8)
    one = monte_carlo([{"m": 3.0}])["m"]
    assert one.mean == 3.0 and math.isnan(one.std) and math.isnan(one.ci95_lo)
    # failed or undefined values (NaN, inf, None, missing) are left out of each metric's own statistics
    mixed = monte_carlo([{"m": 1.0, "k": math.nan}, {"m": math.nan}, {"m": 4.0, "k": None}, {"m": math.inf}, {}])
    assert (mixed["m"].n, mixed["m"].mean, mixed["m"].std) == (2, 2.5, pytest.approx(math.sqrt(4.5), rel=1e-15))
    assert mixed["k"].n == 0 and math.isnan(mixed["k"].mean)
    assert monte_carlo([]) == {}


def test_cache_key_covers_config_seed_input_and_code(tmp_path: Path) -> None:
    cfg = {"perception": {"sigma_m": 0.3}, "node2": {"pose1_rejection_threshold": math.inf}}
    k = cell_key(cfg, 1, "in", "code")
    assert k == cell_key(
        {"node2": {"pose1_rejection_threshold": math.inf}, "perception": {"sigma_m": 0.3}}, 1, "in", "code"
    )
    others = [
        cell_key({**cfg, "perception": {"sigma_m": 0.31}}, 1, "in", "code"),
        cell_key(cfg, 2, "in", "code"),
        cell_key(cfg, 1, "other-input", "code"),
        cell_key(cfg, 1, "in", "other-code"),
    ]
    assert len({k, *others}) == 5
    cache = CellCache(tmp_path / "cells")
    assert cache.get(k) is None
    cache.put(k, {"metrics": {"a": 1.5, "gate": math.inf}})
    assert cache.get(k)["metrics"] == {"a": 1.5, "gate": math.inf}
    assert [p.name for p in cache.path(k).parent.iterdir()] == [f"{k}.json"]  # no temporary left behind
    cache.path(k).write_text("{truncated", encoding="utf-8")  # a damaged entry is a miss, not a crash
    assert cache.get(k) is None


# ------------------------------------------------------------------------------------- real sweeps


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_local_sweep_outputs_and_paper_qualitative_result(reference, env) -> None:
    res = reference
    assert res.failed == 0 and res.computed == 4 and res.cached == 0 and len(res.seeds) == 2
    assert 1 <= len({r.worker for r in res.runs}) <= 2  # the first worker up may take every short cell
    rows = _rows(res.out_dir / "results.csv")
    assert len(rows) == 4
    for col in ("cell", "perception.sigma_m", "seed", "fused_ate_trans_rmse", "baseline_ate_trans_rmse"):
        assert col in rows[0]
    assert "fused_ate_rot_rmse_deg" in rows[0]
    assert "fused_re_10m_trans_rmse" in rows[0]  # relative errors too
    for row, run in zip(rows, res.runs, strict=True):
        assert float(row["perception.sigma_m"]) == run.cell.config.perception.sigma_m
        assert int(row["seed"]) == run.seed
        assert float(row["fused_ate_trans_rmse"]) == run.metrics["fused_ate_trans_rmse"]  # repr: exact round trip
        # the paper's result: with perception the error is several times lower than without
        assert run.metrics["fused_ate_trans_rmse"] * 2 < run.metrics["baseline_ate_trans_rmse"]
    # different seeds give different numbers; same seed -> same baseline for both perception settings
    by = _numbers(res)
    s0, s1 = res.seeds
    assert by[(0, s0)]["baseline_ate_trans_rmse"] != by[(0, s1)]["baseline_ate_trans_rmse"]
    assert by[(0, s0)]["baseline_ate_trans_rmse"] == by[(1, s0)]["baseline_ate_trans_rmse"]
    # summary statistics agree with an independent computation over results.csv
    summary = _rows(res.out_dir / "summary.csv")
    vals = [float(r["fused_ate_trans_rmse"]) for r in rows if r["cell"] == "1"]
    assert float(summary[1]["fused_ate_trans_rmse_mean"]) == pytest.approx(np.mean(vals), rel=1e-12)
    assert float(summary[1]["fused_ate_trans_rmse_std"]) == pytest.approx(np.std(vals, ddof=1), rel=1e-12)
    table = (res.out_dir / "table.md").read_text(encoding="utf-8")
    assert "| w/o perception |" in table and "| γ = 10° |" in table and "σ = 0.9 m" in table
    assert "0.183" in table and "0.846" in table  # the paper's values beside ours
    # ours / paper beside each published value, the agreement line and the consistency table
    fused = {float(r["perception.sigma_m"]): float(r["fused_ate_trans_rmse_mean"]) for r in summary}
    base = float(summary[0]["baseline_ate_trans_rmse_mean"])
    assert f"| 0.095 | {fused[0.3] / 0.095:.2f} |" in table and f"| 0.846 | {base / 0.846:.2f} |" in table
    worst = max(abs(fused[0.3] / 0.095 - 1), abs(fused[0.9] / 0.183 - 1), abs(base / 0.846 - 1))
    assert f"largest relative difference {100 * worst:.0f} %" in table
    assert "perception lowers the error as in the paper in 2 of 2 cells" in table
    map_nees = np.mean([by[(0, s)]["fused_map_nees_pos_mean"] for s in res.seeds])
    assert "Consistency (" in table and f" / {map_nees:.1f} |" in table
    mean0 = np.mean([by[(0, s)]["fused_ate_trans_rmse"] for s in res.seeds])
    assert f"{mean0:.3f} ± " in table
    import matplotlib.image

    img = matplotlib.image.imread(res.out_dir / "table1_heatmap.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 300
    img = matplotlib.image.imread(res.out_dir / "table1_agreement.png")  # ours against the paper's, per cell
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 300


def _shared_pickles() -> set[Path]:
    return set(Path(executors._shared_dir() or tempfile.gettempdir()).glob("toolkit-shared-*"))


def test_interrupt_resume_and_instant_rerun_same_numbers_any_worker_count(reference, env) -> None:
    recipe = load_recipe(env["recipe"])
    out = env["root"] / "resume"
    seen: list[int] = []

    def interrupt_after_one(run, done, total) -> None:
        seen.append(done)
        if len(seen) == 1:
            raise KeyboardInterrupt

    before = _shared_pickles()
    with pytest.raises(KeyboardInterrupt):
        run_sweep(recipe, seeds=2, workers=1, out_dir=out, on_cell=interrupt_after_one)
    assert len(list((out / "cells").rglob("*.json"))) == 1
    assert _shared_pickles() == before  # the shared input's temporary file is gone, interrupted or not
    second = run_sweep(recipe, seeds=2, workers=2, out_dir=out)
    assert _shared_pickles() == before
    assert (second.computed, second.cached, second.failed) == (3, 1, 0)
    third = run_sweep(recipe, seeds=2, workers=2, out_dir=out)
    assert (third.computed, third.cached) == (0, 4)  # nothing recomputed (not timed: the machine may be loaded)
    # 1 worker process, then resumed on 2, and the 2-worker reference: bit-identical numbers
    assert _numbers(second) == _numbers(reference) == _numbers(third)
    # a third seed only computes the new seed's runs
    more = run_sweep(recipe, seeds=3, workers=1, out_dir=out)
    assert (more.computed, more.cached) == (2, 4)


def test_dask_local_cluster_two_workers_same_numbers(reference, env) -> None:
    """A real two-worker LocalCluster reached through its scheduler address (as a remote cluster would be)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        messages: list[str] = []
        res = run_sweep(
            load_recipe(env["recipe"]),
            seeds=2,
            executor="dask",
            scheduler=cluster.scheduler_address,
            out_dir=env["root"] / "dask",
            on_message=messages.append,
        )
        workers = set(cluster.scheduler_info["workers"])
    assert res.failed == 0 and res.computed == 4
    assert any("2 workers" in m for m in messages)
    assert _numbers(res) == _numbers(reference)
    # every cell ran on one of the cluster's two workers (which ones is the scheduler's choice: a loaded machine
    # may hand all four to the worker that started first)
    assert len(workers) == 2 and {r.worker for r in res.runs} <= workers


def test_dask_without_address_starts_a_local_cluster() -> None:
    seen = []
    out = run_tasks(divmod, 7, [Task("a", 2), Task("b", 0)], executor="dask", workers=1, on_start=seen.append)
    assert out[0].ok and out[0].value == (3, 1) and out[0].worker.startswith("tcp://")
    assert not out[1].ok and "ZeroDivisionError" in out[1].error and "Traceback" in out[1].traceback
    assert "LocalCluster, 1 workers" in seen[0]


def run_tasks(fn, shared, tasks: list[Task], **options) -> list[executors.TaskOutcome]:
    """The tasks on a fresh executor (open_executor), their outcomes in task order."""
    with open_executor(n_tasks=len(tasks), **options) as session:
        return session.run(fn, shared, tasks)


def _filter_threads(_shared, _payload) -> str:
    return os.environ["TOOLKIT_FILTER_THREADS"]


def _pid_after(_shared, seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def test_local_workers_run_tasks_at_the_same_time() -> None:
    out = run_tasks(_pid_after, None, [Task("a", 1.0), Task("b", 1.0)], workers=2)
    assert all(o.ok for o in out) and len({o.value for o in out}) == 2 and os.getpid() not in {o.value for o in out}


def test_a_worker_is_one_core_and_spare_cores_go_to_the_cells(monkeypatch) -> None:
    monkeypatch.delenv("TOOLKIT_FILTER_THREADS", raising=False)
    cores = default_workers()
    one = run_tasks(_filter_threads, None, [Task("a", 0), Task("b", 0)], workers=1)
    assert [o.value for o in one] == ["1", "1"]  # --workers 1: one core, whatever the machine has
    lone = run_tasks(_filter_threads, None, [Task("a", 0)])  # default: a lone cell gets every core
    assert lone[0].value == str(cores)
    assert filter_threads_per_worker(2, explicit=False) == max(1, cores // 2)
    monkeypatch.setenv("TOOLKIT_FILTER_THREADS", "3")  # what the user exported wins
    assert run_tasks(_filter_threads, None, [Task("a", 0)], workers=1)[0].value == "3"


def _worker_facts(_shared, _payload) -> tuple[int, int, str | None]:
    from toolkit.sweep import worker_warm

    return os.getppid(), worker_warm.WARMED_IN_PID, os.environ.get("TOOLKIT_PROBE")


def test_local_workers_fork_warm_from_one_server_with_the_callers_toolkit_env(monkeypatch) -> None:
    tasks = [Task("a", 0), Task("b", 0)]
    monkeypatch.setenv("TOOLKIT_PROBE", "first")
    first = run_tasks(_worker_facts, None, tasks, workers=2)
    monkeypatch.setenv("TOOLKIT_PROBE", "second")
    second = run_tasks(_worker_facts, None, tasks, workers=2)
    monkeypatch.delenv("TOOLKIT_PROBE")
    third = run_tasks(_worker_facts, None, tasks, workers=1)
    facts = [o.value for o in first + second + third]
    servers = {parent for parent, _, _ in facts}
    assert len(servers) == 1 and os.getpid() not in servers  # every pool forks from one long-lived server...
    assert all(warmed == parent for parent, warmed, _ in facts)  # ...which did the warm-up, once for all
    # a worker sees the caller's TOOLKIT_* variables as they are now, not as when the server started
    assert [f[2] for f in facts] == ["first", "first", "second", "second", None, None]


def test_the_last_round_takes_the_idle_cores_with_the_same_numbers(env, monkeypatch) -> None:
    monkeypatch.delenv("TOOLKIT_FILTER_THREADS", raising=False)
    with executors.open_executor("local", workers=2) as two, executors.open_executor("local", workers=1) as one:
        assert two.last_round_threads() == 2  # 2 one-core workers: a last cell may take both cores
        assert one.last_round_threads() is None  # --workers 1 is one core, to the end
        monkeypatch.setenv("TOOLKIT_FILTER_THREADS", "1")
        assert two.last_round_threads() is None  # what the user exported wins
    remote = executors.Session()
    remote.n_workers, remote.own_cores = 4, False
    assert remote.last_round_threads() is None  # a remote cluster's cores are not ours to count
    # the EKF nodes on 1 or 2 threads: bit-identical metrics
    from toolkit.fuse import prepare_input, run_fuse

    cfg = load_recipe(env["recipe"]).cells[0].config
    inp = prepare_input(None, cfg)
    a = run_fuse(inp, cfg, metrics_only=True, node_threads=1).metrics
    b = run_fuse(inp, cfg, metrics_only=True, node_threads=2).metrics
    assert a and {k: str(v) for k, v in a.items()} == {k: str(v) for k, v in b.items()}


def test_failed_cell_is_reported_and_others_finish(env) -> None:
    recipe = _write(
        env["root"] / "failing.toml",
        SHORT_RECIPE.replace("sigma_m = [0.3, 0.9]", "sigma_m = [0.3]")
        + '\n[[sweep.cells]]\n"perception.max_range_m" = 0.5\n',
    )
    res = run_sweep(load_recipe(recipe), seeds=1, workers=2, out_dir=env["root"] / "failing")
    assert res.failed == 1 and res.computed == 2
    bad = [r for r in res.runs if not r.ok]
    good = [r for r in res.runs if r.ok]
    assert len(good) == 1 and good[0].metrics["fused_ate_trans_rmse"] > 0
    assert bad[0].cell.config.perception.max_range_m == 0.5 and bad[0].error and bad[0].traceback
    rows = _rows(res.out_dir / "results.csv")
    assert [r["status"] for r in rows] == ["ok", "failed"] and rows[1]["error"] == bad[0].error
    assert "1 run(s) failed" in (res.out_dir / "table.md").read_text(encoding="utf-8")
    # failures are not cached: the next run retries only the failed cell
    again = run_sweep(load_recipe(recipe), seeds=1, workers=1, out_dir=env["root"] / "failing")
    assert (again.computed, again.cached, again.failed) == (1, 1, 1)


def test_record_writes_one_rrd_per_run_and_a_missing_one_is_recomputed(env) -> None:
    recipe = load_recipe(env["recipe"], ["perception.sigma_m=0.3"])
    out = env["root"] / "record"
    res = run_sweep(recipe, seeds=1, workers=1, out_dir=out, record=True)
    (run,) = res.runs
    assert run.ok and run.rrd is not None and run.rrd.parent == out / "rrd"
    assert run.rrd.read_bytes()[:4] == b"RRF2"  # a Rerun recording
    again = run_sweep(recipe, seeds=1, workers=1, out_dir=out, record=True)
    assert (again.computed, again.cached) == (0, 1)
    run.rrd.unlink()
    third = run_sweep(recipe, seeds=1, workers=1, out_dir=out, record=True)
    assert (third.computed, third.cached) == (1, 0) and run.rrd.is_file()
    assert _numbers(third) == _numbers(res)


# ------------------------------------------------------------------------------------------ bad input


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_errors_quickly() -> None:
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    with pytest.raises(ExecutorError, match="cannot reach the Dask scheduler"):
        run_tasks(divmod, None, [Task("a", 1)], executor="dask", scheduler=address, connect_timeout_s=2.0)
    assert time.perf_counter() - t0 < 10.0


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"scheduler": "tcp://127.0.0.1:1"}, "--scheduler needs --executor dask"),
        ({"workers": 0}, "--workers must be at least 1"),
        ({"executor": "slurm"}, "unknown executor 'slurm'"),
        ({"seeds": 0}, "--seeds must be at least 1"),
    ],
)
def test_bad_executor_options_fail_before_any_work(env, tmp_path: Path, kwargs: dict, needle: str) -> None:
    with pytest.raises((ExecutorError, ConfigError), match=re.escape(needle)):
        run_sweep(load_recipe(env["recipe"]), out_dir=tmp_path / "o", **kwargs)
    assert not (tmp_path / "o").exists()


def test_cli_errors_are_one_line(env, tmp_path: Path) -> None:
    bad = _write(tmp_path / "bad.toml", "[perception]\nsigma_mm = [1.0]\n")
    exe = [sys.executable, "-m", "toolkit", "sweep"]
    p = subprocess.run([*exe, str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and "perception.sigma_mm" in p.stderr
    empty = _write(tmp_path / "empty.toml", "[perception]\nsigma_m = []\n")
    p = subprocess.run([*exe, str(empty)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "empty grid for 'perception.sigma_m'" in p.stderr
    # without the cluster extra, --executor dask says how to install it (distributed made unimportable)
    code = (
        "import sys; sys.modules['distributed'] = None\n"
        "from toolkit.cli import main; sys.argv = ['toolkit', 'sweep', sys.argv[1], '--executor', 'dask',"
        " '--out', sys.argv[2]]; main()"
    )
    p = subprocess.run(
        [sys.executable, "-c", code, str(env["recipe"]), str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ},
    )
    assert p.returncode == 2 and "pip install 'toolkit[cluster]'" in p.stderr, p.stderr
    # an out folder holding something else is refused
    (tmp_path / "occupied").mkdir()
    (tmp_path / "occupied" / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        run_sweep(load_recipe(env["recipe"]), out_dir=tmp_path / "occupied")


def test_cli_rerun_prints_the_table(reference, env) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "toolkit", "sweep", str(env["recipe"]), "--seeds", "2", "--out", str(reference.out_dir)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ},
    )
    assert p.returncode == 0, p.stderr
    # normally all 4 come from the cache; a concurrent edit of the toolkit's sources (a new code hash) recomputes
    m = re.search(r"(\d+) computed, (\d+) cached, 0 failed", p.stdout)
    assert m and int(m[1]) + int(m[2]) == 4 and "| w/o perception |" in p.stdout
    assert "4 runs" in p.stderr and "[" not in p.stderr  # no progress bar when stderr is not a terminal
