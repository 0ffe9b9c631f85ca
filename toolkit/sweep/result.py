"""What a sweep produced: one CellRun per (cell, seed), the SweepResult and its sweep.json manifest."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from toolkit.evaluate.metric_names import STREAM_PREFIXES, stream_metric
from toolkit.sweep.recipe import Cell, Recipe
from toolkit.sweep.stats import MetricStats, monte_carlo

MANIFEST = "sweep.json"


@dataclass
class CellRun:
    """The outcome of one (cell, seed)."""

    cell: Cell
    seed: int
    key: str
    ok: bool
    cached: bool
    metrics: dict[str, float] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None
    wall_s: float = 0.0
    rrd: Path | None = None
    worker: str = ""  # where it ran: "pid N" locally, the worker's address on Dask


@dataclass
class SweepResult:
    """Every run of a sweep with what it took; per-cell statistics computed on demand."""

    recipe: Recipe
    seeds: list[int]
    runs: list[CellRun]
    out_dir: Path
    executor: str
    workers: int | None
    computed: int
    cached: int
    failed: int
    wall_s: float
    prepare_s: float = 0.0
    _stats: dict[int, dict[str, MetricStats]] = field(default_factory=dict, init=False, repr=False, compare=False)

    def runs_of(self, cell: Cell) -> list[CellRun]:
        return [r for r in self.runs if r.cell.index == cell.index]

    def stats(self, cell: Cell) -> dict[str, MetricStats]:
        """Metric name -> statistics over the successful seeds of `cell` (computed once per cell)."""
        if cell.index not in self._stats:
            self._stats[cell.index] = monte_carlo([r.metrics for r in self.runs_of(cell) if r.ok])
        return self._stats[cell.index]

    def metric_names(self) -> list[str]:
        return sorted({name for r in self.runs for name in r.metrics}, key=_metric_order)


def _metric_order(name: str) -> tuple[int, str]:
    """fused_* first, then baseline_*, then the rest; by name within each."""
    heads = [stream_metric(prefix, "") for prefix in STREAM_PREFIXES]
    return next((i for i, h in enumerate(heads) if name.startswith(h)), len(heads)), name


def manifest_json(result: SweepResult) -> str:
    """The text of sweep.json: what the run was (enough to know what produced the folder)."""
    r = result.recipe
    manifest = {
        "recipe": r.name,
        "recipe_path": str(r.path) if r.path else None,
        "description": r.description,
        "cells": len(r.cells),
        "swept_keys": list(r.swept_keys),
        "seeds": result.seeds,
        "executor": result.executor,
        "workers": result.workers,
        "computed": result.computed,
        "cached": result.cached,
        "failed": result.failed,
        "wall_s": round(result.wall_s, 3),
        "failures": [
            {"cell": run.cell.label, "seed": run.seed, "error": run.error} for run in result.runs if not run.ok
        ],
        "recipe_text": r.source_text,
    }
    return json.dumps(manifest, indent=1, default=str)
