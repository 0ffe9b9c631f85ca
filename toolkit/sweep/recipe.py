"""Recipes: the fuse configuration (TOML) plus a grid, expanded into cells.

A recipe is a fuse configuration file in which any scalar key may be given a list of values
(`sigma_m = [0.3, 0.6, 0.9]` under `[perception]`); the cells are the Cartesian product of those
lists, in file order, plus explicit extra cells. Everything specific to the sweep lives under
`[sweep]`:

    [sweep]
    name = "paper_table1"          # default: the file name without .toml
    description = "..."
    seeds = 1                      # default Monte-Carlo repetitions (--seeds overrides)
    grid = { "node2.some_list" = [[...], [...]] }   # axes for list-valued keys (dotted names)
    [[sweep.cells]]                # extra cells: dotted keys (or nested tables) -> one value each
    "perception.sigma_m" = 5.0
    [[sweep.tables]]               # how report.py lays out a table (rows x columns) ...
    metric = "fused_ate_trans_rmse"
    baseline = "baseline_ate_trans_rmse"
    rows = "perception.gamma_deg"
    columns = "perception.sigma_m"
    [sweep.tables.paper]           # ... and the paper's published values beside ours
    rows = [10.0, 15.0]
    columns = [0.3, 0.6, 0.9]
    values = [[0.095, 0.155, 0.183], [0.097, 0.144, 0.185]]
    baseline = 0.846
    [sweep.reference]              # scalar published values, metric name -> value
    fused_ate_trans_mean = 0.127

`toolkit fuse --recipe` reads the same sections, so a single-cell recipe is also a fuse config.
"""

from __future__ import annotations

import copy
import difflib
import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toolkit import config as config_api
from toolkit.errors import ConfigError
from toolkit.record.flatten import flatten

SWEEP_KEYS = frozenset({"name", "description", "seeds", "grid", "cells", "tables", "reference"})
TABLE_KEYS = frozenset({"title", "metric", "baseline", "rows", "columns", "paper", "format"})
PAPER_KEYS = frozenset({"rows", "columns", "values", "baseline", "source"})


@dataclass(frozen=True)
class PaperTable:
    """A table of published values: `values[i][j]` at row value `rows[i]`, column value `columns[j]`."""

    rows: tuple[float, ...]
    columns: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]
    baseline: float | None = None
    source: str = ""

    def value(self, row: Any, column: Any) -> float | None:
        """The published value at (row, column), matched with a float tolerance; None when absent."""
        i = _index_of(self.rows, row)
        j = _index_of(self.columns, column)
        if i is None or j is None:
            return None
        return self.values[i][j]


@dataclass(frozen=True)
class TableSpec:
    """One paper-style table: `metric` over rows x columns (dotted keys), the baseline as an extra row."""

    title: str
    metric: str
    rows: str
    columns: str
    baseline: str | None = None
    paper: PaperTable | None = None
    fmt: str = ".3f"


@dataclass(frozen=True)
class Cell:
    """One point of the grid: the swept values it sets and its resolved configuration (recipe seed)."""

    index: int
    swept: Mapping[str, Any]
    config: Any  # toolkit.config.FuseConfig
    config_dict: Mapping[str, Any]

    def value(self, key: str) -> Any:
        """The cell's resolved value of a dotted configuration key."""
        return self.swept[key] if key in self.swept else get_dotted(self.config_dict, key)

    @property
    def label(self) -> str:
        return _label(self.swept)


@dataclass(frozen=True)
class Recipe:
    """A parsed, validated recipe: every cell already built (so a bad value fails before any work)."""

    name: str
    path: Path | None
    description: str
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    swept_keys: tuple[str, ...]
    cells: tuple[Cell, ...]
    seed: int
    seeds: int
    tables: tuple[TableSpec, ...]
    reference: Mapping[str, float] = field(default_factory=dict)
    source_text: str = ""


# --------------------------------------------------------------------------------------------- config


def get_dotted(data: Mapping[str, Any], key: str) -> Any:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


def has_dotted(data: Mapping[str, Any], key: str) -> bool:
    try:
        get_dotted(data, key)
    except KeyError:
        return False
    return True


def _resolve(where: str, base: Mapping[str, Any], setting: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The validated FuseConfig of `base` (a config dict) with the dotted keys of `setting` set, and its dict."""
    data = copy.deepcopy(dict(base))
    for key, value in setting.items():
        *sections, leaf = key.split(".")
        node = data
        for part in sections:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"configuration key '{key}': '{part}' is not a section")
        node[leaf] = value
    try:
        cfg = config_api.config_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err
    return cfg, config_api.config_to_dict(cfg)


# --------------------------------------------------------------------------------------------- parsing


def load_recipe(path: str | Path, overrides: Sequence[str] = ()) -> Recipe:
    """Read, validate and expand a recipe file; `overrides` (`key=value`) replace base values or axes."""
    data, text = config_api.load_toml(path)
    return parse_recipe(data, name=Path(path).stem, path=Path(path), overrides=overrides, source_text=text)


def parse_recipe(
    data: Mapping[str, Any],
    name: str = "recipe",
    path: Path | None = None,
    overrides: Sequence[str] = (),
    source_text: str = "",
) -> Recipe:
    """Validate and expand a parsed recipe (a dict as tomllib returns it)."""
    where = f"recipe {path}" if path else f"recipe '{name}'"
    data = copy.deepcopy(dict(data))
    sweep = _check_table(where, "sweep", data.pop("sweep", {}), SWEEP_KEYS)

    defaults = config_api.config_to_dict(config_api.FuseConfig())
    flat = flatten(data, defaults)
    grid_table = sweep.get("grid", {})
    if not isinstance(grid_table, Mapping):
        raise ConfigError(f"{where}: 'sweep.grid' must be a table of key = [values]")
    grid_flat = flatten(grid_table, defaults)
    for key, raw in (config_api.parse_override(o) for o in overrides):
        grid_flat.pop(key, None)
        flat[key] = raw

    # Split the configuration leaves into base values and grid axes.
    base: dict[str, Any] = {}
    axes: list[tuple[str, tuple[Any, ...]]] = []
    for key, value in flat.items():
        if not has_dotted(defaults, key):
            raise ConfigError(f"{where}: unknown configuration key '{key}'")
        if _is_axis(value, get_dotted(defaults, key)):
            axes.append((key, _axis_values(where, key, value)))
        else:
            base[key] = value
    for key, value in grid_flat.items():
        if not has_dotted(defaults, key):
            raise ConfigError(f"{where}: unknown configuration key 'sweep.grid.{key}'")
        if not isinstance(value, list):
            raise ConfigError(f"{where}: 'sweep.grid.{key}' must be a list of values")
        axes.append((key, _axis_values(where, key, value)))

    base_config, base_dict = _resolve(where, defaults, base)

    extras = _extra_cells(where, sweep.get("cells", []), defaults)
    swept_keys = tuple(dict.fromkeys([k for k, _ in axes] + [k for e in extras for k in e]))
    cells = _expand(where, base_dict, axes, extras, swept_keys)

    seeds = sweep.get("seeds", 1)
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise ConfigError(f"{where}: 'sweep.seeds' must be a positive integer, got {seeds!r}")
    tables = tuple(_table(where, i, t, swept_keys, defaults) for i, t in enumerate(_as_list(where, "tables", sweep)))
    reference = sweep.get("reference", {})
    if not isinstance(reference, Mapping) or not all(_is_number(v) for v in reference.values()):
        raise ConfigError(f"{where}: 'sweep.reference' must map metric names to numbers")
    rname = sweep.get("name", name)
    if not isinstance(rname, str) or not rname or "/" in rname:
        raise ConfigError(f"{where}: 'sweep.name' must be a non-empty name without '/'")
    return Recipe(
        name=rname,
        path=path,
        description=str(sweep.get("description", "")),
        axes=tuple(axes),
        swept_keys=swept_keys,
        cells=cells,
        seed=base_config.seed,
        seeds=seeds,
        tables=tables,
        reference={k: float(v) for k, v in reference.items()},
        source_text=source_text,
    )


def _is_axis(value: Any, default: Any) -> bool:
    """A list is a grid axis when the key's default is not itself a list (or when it is a list of lists)."""
    if not isinstance(value, list):
        return False
    if isinstance(default, (list, tuple)):
        return bool(value) and all(isinstance(v, list) for v in value)
    return True


def _axis_values(where: str, key: str, value: list[Any]) -> tuple[Any, ...]:
    if len(value) == 0:
        raise ConfigError(f"{where}: empty grid for '{key}': give at least one value")
    out: list[Any] = []
    for v in value:
        if v not in out:
            out.append(v)
    return tuple(out)


def _extra_cells(where: str, cells: Any, defaults: Mapping[str, Any]) -> list[dict[str, Any]]:
    if not isinstance(cells, list):
        raise ConfigError(f"{where}: 'sweep.cells' must be an array of tables ([[sweep.cells]])")
    out = []
    for i, cell in enumerate(cells):
        if not isinstance(cell, Mapping) or not cell:
            raise ConfigError(f"{where}: sweep.cells[{i}] must be a non-empty table of key = value")
        flat = flatten(cell, defaults)
        for key in flat:
            if not has_dotted(defaults, key):
                raise ConfigError(f"{where}: unknown configuration key '{key}' in sweep.cells[{i}]")
        out.append(flat)
    return out


def _expand(
    where: str,
    base_dict: dict[str, Any],
    axes: list[tuple[str, tuple[Any, ...]]],
    extras: list[dict[str, Any]],
    swept_keys: tuple[str, ...],
) -> tuple[Cell, ...]:
    keys = [k for k, _ in axes]
    settings = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in axes))] + extras
    cells: list[Cell] = []
    seen: set[str] = set()
    for setting in settings:
        cfg, resolved = _resolve(f"{where}: cell {_label(setting)}", base_dict, setting)
        ident = repr(sorted(flatten(resolved).items()))
        if ident in seen:
            continue
        seen.add(ident)
        swept = {k: get_dotted(resolved, k) for k in swept_keys}
        cells.append(Cell(index=len(cells), swept=swept, config=cfg, config_dict=resolved))
    return tuple(cells)


def _as_list(where: str, key: str, sweep: Mapping[str, Any]) -> list[Any]:
    value = sweep.get(key, [])
    if isinstance(value, Mapping):
        value = [value]
    if not isinstance(value, list):
        raise ConfigError(f"{where}: 'sweep.{key}' must be an array of tables ([[sweep.{key}]])")
    return value


def _table(where: str, i: int, t: Any, swept_keys: tuple[str, ...], defaults: Mapping[str, Any]) -> TableSpec:
    name = f"sweep.tables[{i}]"
    _check_table(where, name, t, TABLE_KEYS)
    for k in ("metric", "rows", "columns"):
        if not isinstance(t.get(k), str):
            raise ConfigError(f"{where}: {name}.{k} is required (a string)")
    for k in ("rows", "columns"):
        if t[k] not in swept_keys and not has_dotted(defaults, t[k]):
            raise ConfigError(
                f"{where}: {name}.{k} = '{t[k]}' is not a configuration key (swept: {', '.join(swept_keys) or 'none'})"
            )
    for k in ("metric", "baseline"):
        if k in t:
            _check_metric(where, f"{name}.{k}", t[k])
    paper = _paper(where, f"{name}.paper", t["paper"]) if "paper" in t else None
    return TableSpec(
        title=str(t.get("title", t["metric"])),
        metric=t["metric"],
        rows=t["rows"],
        columns=t["columns"],
        baseline=t.get("baseline"),
        paper=paper,
        fmt=str(t.get("format", ".3f")),
    )


def _check_metric(where: str, key: str, metric: Any) -> None:
    """ConfigError unless `metric` names a fuse run's metric (a misspelt one would give a column of n/a)."""
    from toolkit.evaluate import metric_names as mn

    if not isinstance(metric, str) or not mn.is_fuse_metric(metric):
        near = difflib.get_close_matches(str(metric), mn.fuse_metric_names((10.0,)), n=1)
        hint = f"; did you mean {near[0]!r}?" if near else " (see toolkit.evaluate.metric_names)"
        raise ConfigError(f"{where}: {key} = {metric!r} is not a metric of a fuse run{hint}")


def _paper(where: str, name: str, p: Any) -> PaperTable:
    _check_table(where, name, p, PAPER_KEYS)
    rows, cols, values = p.get("rows"), p.get("columns"), p.get("values")
    if not (_numbers(rows) and _numbers(cols) and isinstance(values, list)):
        raise ConfigError(f"{where}: {name} needs rows, columns (number lists) and values (a list of rows)")
    if len(values) != len(rows) or any(not _numbers(r) or len(r) != len(cols) for r in values):
        raise ConfigError(f"{where}: {name}.values must be {len(rows)} rows of {len(cols)} numbers")
    baseline = p.get("baseline")
    if baseline is not None and not _is_number(baseline):
        raise ConfigError(f"{where}: {name}.baseline must be a number")
    return PaperTable(
        rows=tuple(float(r) for r in rows),
        columns=tuple(float(c) for c in cols),
        values=tuple(tuple(float(v) for v in r) for r in values),
        baseline=None if baseline is None else float(baseline),
        source=str(p.get("source", "")),
    )


def _check_table(where: str, name: str, table: Any, known: frozenset[str]) -> Mapping[str, Any]:
    """`table` itself, or a ConfigError unless it is a table of the `known` keys only."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: '{name}' must be a table")
    for k in table:
        if k not in known:
            raise ConfigError(f"{where}: unknown recipe key '{name}.{k}' (known: {', '.join(sorted(known))})")
    return table


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _numbers(v: Any) -> bool:
    return isinstance(v, list) and all(_is_number(x) for x in v)


def _index_of(values: Iterable[float], x: Any) -> int | None:
    if not _is_number(x):
        return None
    for i, v in enumerate(values):
        if abs(float(v) - float(x)) <= 1e-9 * max(1.0, abs(float(x))):
            return i
    return None


STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "vroll", "vpitch", "vyaw", "ax", "ay", "az")


def _label(setting: Mapping[str, Any]) -> str:
    """A cell's name: the values it sets (`base` for none)."""
    return ",".join(f"{k}={_fmt_value(v)}" for k, v in setting.items()) or "base"


def _fmt_value(v: Any) -> str:
    """Short text of a value: floats with %g, a 15-bool update vector as the state names it selects."""
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)) and len(v) == 15 and all(isinstance(b, bool) for b in v):
        return "+".join(n for n, b in zip(STATE_NAMES, v, strict=True) if b) or "none"
    if isinstance(v, (list, tuple)):
        return "[" + " ".join(_fmt_value(x) for x in v) + "]"
    return str(v)


def format_value(v: Any) -> str:
    """Short text of a configuration value (for labels and tables)."""
    return "off" if isinstance(v, float) and math.isinf(v) else _fmt_value(v)
