"""Write a sweep's outputs: results.csv, summary.csv, table.md (paper layout), heatmaps, sweep.json.

- results.csv: one row per cell and seed: `cell`, every swept key under its dotted name, `seed`,
  `status`, every metric (fused_* and baseline_*), `wall_s`, `error`.
- summary.csv: one row per cell: Monte-Carlo mean, std and 95 % interval of every metric.
- table.md: each `[[sweep.tables]]` laid out like the paper's tables (rows gamma, columns sigma,
  plus the without-perception row from the baseline), our value beside the paper's.
- <table>.png: a heatmap per table (ours, and the paper's on the same colour scale).
Every file is written to a temporary name and renamed, so a failure leaves the previous one intact.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toolkit.evaluate import metric_names as mn
from toolkit.io.atomic import output_group, write_text
from toolkit.sweep.recipe import TableSpec, format_value
from toolkit.sweep.result import MANIFEST, SweepResult, manifest_json
from toolkit.sweep.stats import MetricStats, monte_carlo

# How the paper writes the keys it varies (symbol, unit).
KEY_LABELS: dict[str, tuple[str, str]] = {
    "perception.sigma_m": ("σ", " m"),
    "perception.gamma_deg": ("γ", "°"),
    "raw_noise.sigma_m": ("σ_raw", " m"),
    "raw_noise.gamma_deg": ("γ_raw", "°"),
    "perception.outlier_fraction": ("outlier fraction", ""),
    "perception.outlier_offset_m": ("outlier offset", " m"),
    "node2.pose1_rejection_threshold": ("perception gate", " σ"),
    "decimate.raw_keep_every": ("raw keep 1 of", ""),
    "decimate.perception_keep_every": ("perception keep 1 of", ""),
}
DEFAULT_METRICS = (
    mn.FUSED_ATE_TRANS_RMSE,
    mn.BASELINE_ATE_TRANS_RMSE,
    mn.FUSED_ATE_ROT_RMSE_DEG,
    mn.BASELINE_ATE_ROT_RMSE_DEG,
    mn.FUSED_MAP_ATE_TRANS_RMSE,
    mn.FUSED_NEES_POS_MEAN,
    "fused_map_nees_pos_mean",
)


def preload() -> None:
    """Import what the report needs (matplotlib, scipy.special: ~0.5 s), so that a sweep can do it while
    its workers start instead of after the last cell."""
    import scipy.special  # noqa: F401

    from toolkit.evaluate.plots import pyplot

    pyplot()


def write_report(result: SweepResult) -> dict[str, Path]:
    """Write every output of `result` into its out_dir; returns name -> path."""
    out = result.out_dir
    out.mkdir(parents=True, exist_ok=True)
    plots: list[tuple[str, Any, Grid]] = []  # file name, writer, grid
    for name, grid in table_grids(result):
        plots.append((name, write_heatmap, grid))
        if agreement(grid) is not None:
            plots.append((name.replace("_heatmap.png", "_agreement.png"), write_agreement_plot, grid))
    texts = {"results.csv": results_csv(result), "summary.csv": summary_csv(result), "table.md": table_markdown(result)}
    names = [*texts, *(name for name, _, _ in plots), MANIFEST]
    # written under temporary names and published together: a failed write leaves the previous report whole
    with output_group([out / n for n in names], force=True) as group:
        for name, text in texts.items():
            write_text(group.temp(out / name), text)
        for name, write, grid in plots:
            write(group.temp(out / name), grid)
        write_text(group.temp(out / MANIFEST), manifest_json(result) + "\n")
    return {n: out / n for n in names}


def _cell_value(v: Any) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (list, tuple)):
        return " ".join(_cell_value(x) for x in v)
    return str(v)


# ---------------------------------------------------------------------------------------------- csv


def results_csv(result: SweepResult) -> str:
    keys = list(result.recipe.swept_keys)
    metrics = result.metric_names()
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", *keys, "seed", "status", *metrics, "wall_s", "error"])
    for run in result.runs:
        w.writerow(
            [
                run.cell.index,
                *(_cell_value(run.cell.swept[k]) for k in keys),
                run.seed,
                "ok" if run.ok else "failed",
                *(_cell_value(run.metrics.get(m, math.nan)) for m in metrics),
                f"{run.wall_s:.3f}",
                (run.error or "").replace("\n", " "),
            ]
        )
    return buf.getvalue()


def summary_csv(result: SweepResult) -> str:
    keys = list(result.recipe.swept_keys)
    metrics = result.metric_names()
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    stat_cols = [f"{m}_{s}" for m in metrics for s in ("mean", "std", "ci95_lo", "ci95_hi")]
    w.writerow(["cell", *keys, "n_seeds", "n_failed", *stat_cols])
    for cell in result.recipe.cells:
        runs = result.runs_of(cell)
        st = result.stats(cell)
        row: list[Any] = [cell.index, *(_cell_value(cell.swept[k]) for k in keys)]
        row += [sum(r.ok for r in runs), sum(not r.ok for r in runs)]
        for m in metrics:
            s = st.get(m)
            row += [_cell_value(x) for x in ((s.mean, s.std, s.ci95_lo, s.ci95_hi) if s else (math.nan,) * 4)]
        w.writerow(row)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------- tables


def _symbol(key: str) -> str:
    return KEY_LABELS.get(key, (key, ""))[0]


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _md_head(cells: Sequence[str]) -> list[str]:
    """A markdown table's header row and rule."""
    return [_md_row(cells), "|" + "---|" * len(cells)]


def key_label(key: str, value: Any) -> str:
    sym, unit = KEY_LABELS.get(key, (key, ""))
    if isinstance(value, float):
        if math.isinf(value):
            return f"{sym} off"
        return f"{sym} = {value:g}{unit}"
    return f"{sym} = {value}{unit}"


def _fmt(s: MetricStats | None, fmt: str, interval: bool = True) -> str:
    """The mean (with the half-width of its 95 % interval), n/a where there is none."""
    if s is None or s.n == 0 or not math.isfinite(s.mean):
        return "n/a"
    text = format(s.mean, fmt)
    if interval and s.n > 1 and math.isfinite(s.half_width):
        text += f" ± {format(s.half_width, fmt)}"
    return text


@dataclass
class Grid:
    """One laid-out table: metric means over rows x columns, the baseline per column, the paper's values."""

    spec: TableSpec
    facet: dict[str, Any]
    rows: list[Any]
    cols: list[Any]
    base: dict[str, Any]  # facet keys at these values go unnamed in the title (the recipe's own)
    values: dict[tuple[int, int], MetricStats] = field(default_factory=dict)
    baseline: dict[int, MetricStats] = field(default_factory=dict)
    cell_stats: dict[tuple[int, int], dict[str, MetricStats]] = field(default_factory=dict)  # every metric of each cell

    @property
    def title(self) -> str:
        extra = ", ".join(
            key_label(k, v) for k, v in self.facet.items() if not (k in self.base and _same(self.base[k], v))
        )
        return f"{self.spec.title}" + (f" ({extra})" if extra else "")

    def paper(self, i: int, j: int) -> float | None:
        p = self.spec.paper
        return None if p is None else p.value(self.rows[i], self.cols[j])

    def matrix(self) -> list[list[float]]:
        return [
            [self.values[(i, j)].mean if (i, j) in self.values else math.nan for j in range(len(self.cols))]
            for i in range(len(self.rows))
        ]

    def paper_matrix(self) -> list[list[float]] | None:
        if self.spec.paper is None:
            return None
        return [
            [v if (v := self.paper(i, j)) is not None else math.nan for j in range(len(self.cols))]
            for i in range(len(self.rows))
        ]


def build_grids(result: SweepResult, spec: TableSpec) -> list[Grid]:
    """The table `spec` for every combination of the swept keys it does not lay out (one grid each)."""
    cells = list(result.recipe.cells)
    others = [k for k in result.recipe.swept_keys if k not in (spec.rows, spec.columns)]
    # a key that only extra cells set keeps the recipe's own value in the grid's cells (which come first): a
    # facet at that value goes unnamed in the title
    axes = {k for k, _ in result.recipe.axes}
    base = {k: cells[0].swept[k] for k in others if k not in axes} if axes and cells else {}
    facet_values = [_unique(c.swept[k] for c in cells) for k in others]
    grids: list[Grid] = []
    for combo in itertools.product(*facet_values):
        facet = dict(zip(others, combo, strict=True))
        members = [c for c in cells if all(_same(c.swept[k], v) for k, v in facet.items())]
        if not members:
            continue
        # the recipe's order (grid values as listed, then extra cells), not sorted: `[inf, 4.0]` reads "off, on"
        rows = _unique(c.value(spec.rows) for c in members)
        cols = _unique(c.value(spec.columns) for c in members)
        grid = Grid(spec, facet, rows, cols, base)
        # baseline per column and seed: the cells of a column share it (same seed, same raw noise), so
        # average over the cells first and take the Monte-Carlo statistics over the seeds only
        base_by_seed: dict[int, dict[int, list[float]]] = {}
        for c in members:
            i = _pos(rows, c.value(spec.rows))
            j = _pos(cols, c.value(spec.columns))
            st = result.stats(c)
            grid.cell_stats[(i, j)] = st
            if spec.metric in st:
                grid.values[(i, j)] = st[spec.metric]
            if spec.baseline:
                for r in result.runs_of(c):
                    if r.ok and spec.baseline in r.metrics:
                        base_by_seed.setdefault(j, {}).setdefault(r.seed, []).append(r.metrics[spec.baseline])
        if spec.baseline:
            for j, per_seed in base_by_seed.items():
                samples = [{spec.baseline: sum(v) / len(v)} for v in per_seed.values()]
                grid.baseline[j] = monte_carlo(samples)[spec.baseline]
        grids.append(grid)
    return grids


def table_grids(result: SweepResult) -> list[tuple[str, Grid]]:
    """(heatmap file name, grid) for every laid-out table of the recipe."""
    out = []
    for t, spec in enumerate(result.recipe.tables):
        grids = build_grids(result, spec)
        for g, grid in enumerate(grids):
            suffix = f"_{g + 1}" if len(grids) > 1 else ""
            out.append((f"table{t + 1}{suffix}_heatmap.png", grid))
    return out


def grid_markdown(grid: Grid) -> str:
    spec = grid.spec
    has_paper = spec.paper is not None
    header = [f"{_symbol(spec.rows)} \\ {_symbol(spec.columns)}"]
    for c in grid.cols:
        header.append(key_label(spec.columns, c))
        if has_paper:
            header += ["paper", "ours ÷ paper"]
    lines = _md_head(header)

    def cells(ours: MetricStats | None, paper: float | None) -> list[str]:
        """Our value, and beside it the paper's and the ratio of the two (when the table has the paper's)."""
        if not has_paper:
            return [_fmt(ours, spec.fmt)]
        return [_fmt(ours, spec.fmt), "" if paper is None else format(paper, spec.fmt), _ratio(ours, paper)]

    cols = range(len(grid.cols))
    if spec.baseline:
        pb = spec.paper.baseline if spec.paper else None
        lines.append(_md_row(["w/o perception", *(c for j in cols for c in cells(grid.baseline.get(j), pb))]))
    for i, r in enumerate(grid.rows):
        row = [c for j in cols for c in cells(grid.values.get((i, j)), grid.paper(i, j))]
        lines.append(_md_row([key_label(spec.rows, r), *row]))
    lines.append("")
    lines.extend(_ratio_lines(grid))
    lines.extend(_agreement_lines(grid))
    lines.extend(_consistency_lines(grid))
    return "\n".join(lines)


def _ratio(ours: MetricStats | None, paper: float | None) -> str:
    if ours is None or paper is None or paper == 0 or not math.isfinite(ours.mean):
        return ""
    return f"{ours.mean / paper:.2f}"


def agreement(grid: Grid) -> tuple[float, str, int, int] | None:
    """How closely the grid agrees with the paper: the largest relative difference |ours - paper| / paper over
    every cell with a published value (the baseline row included) and where it is, and in how many of the cells
    perception lowers the metric in both (the paper's ordering of with and without) out of how many."""
    spec = grid.spec
    if spec.paper is None:
        return None
    pairs: list[tuple[float, float, str]] = []
    pb = spec.paper.baseline
    for j, c in enumerate(grid.cols):
        b = grid.baseline.get(j)
        if b is not None and pb and math.isfinite(b.mean):
            pairs.append((b.mean, pb, f"w/o perception, {key_label(spec.columns, c)}"))
    same = total = 0
    for (i, j), st in grid.values.items():
        p = grid.paper(i, j)
        if p is None or not p or not math.isfinite(st.mean):
            continue
        pairs.append((st.mean, p, f"{key_label(spec.rows, grid.rows[i])}, {key_label(spec.columns, grid.cols[j])}"))
        b = grid.baseline.get(j)
        if b is not None and pb:
            total += 1
            same += (st.mean < b.mean) == (p < pb)
    if not pairs:
        return None
    worst = max(pairs, key=lambda x: abs(x[0] - x[1]) / x[1])
    return abs(worst[0] - worst[1]) / worst[1], worst[2], same, total


def _agreement_lines(grid: Grid) -> list[str]:
    a = agreement(grid)
    if a is None:
        return []
    worst, where, same, total = a
    text = f"Agreement with the paper: largest relative difference {100 * worst:.0f} % ({where})"
    if total:
        text += f"; perception lowers the error as in the paper in {same} of {total} cells"
    return [text + ".", ""]


# the consistency of each cell: node 2's (and, in the baseline row, the baseline's) map-frame error and NEES
CONSISTENCY = (
    ("map-frame RMSE", "{p}_map_ate_trans_rmse", ".3f"),
    ("NEES", "{p}_nees_pos_mean", ".1f"),
    ("map-frame NEES", "{p}_map_nees_pos_mean", ".1f"),
)


def _consistency_lines(grid: Grid) -> list[str]:
    """The same layout with, per cell, the map-frame (unaligned) translation RMSE and the position NEES after
    alignment and in the map frame (3 DoF: 3 when the covariance is honest), node 2's and the baseline's."""
    spec = grid.spec
    if not spec.metric.startswith("fused_") or not grid.cell_stats:
        return []
    names = {s for st in grid.cell_stats.values() for s in st}
    if mn.FUSED_MAP_ATE_TRANS_RMSE not in names:
        return []

    def cell(st: Mapping[str, MetricStats], prefix: str) -> str:
        return " / ".join(_fmt(st.get(tpl.format(p=prefix)), fmt, interval=False) for _, tpl, fmt in CONSISTENCY)

    head = " / ".join(label for label, _, _ in CONSISTENCY)
    header = [f"{_symbol(spec.rows)} \\ {_symbol(spec.columns)}", *(key_label(spec.columns, c) for c in grid.cols)]
    lines = [f"Consistency ({head}; position NEES, 3 when honest):", "", *_md_head(header)]
    cols = range(len(grid.cols))
    if spec.baseline:  # a column's baseline: that of its first cell
        firsts = [next((st for (_, jj), st in sorted(grid.cell_stats.items()) if jj == j), {}) for j in cols]
        lines.append(_md_row(["w/o perception", *(cell(st, "baseline") for st in firsts)]))
    for i, r in enumerate(grid.rows):
        lines.append(
            _md_row([key_label(spec.rows, r), *(cell(grid.cell_stats.get((i, j), {}), "fused") for j in cols)])
        )
    return [*lines, ""]


def _ratio_lines(grid: Grid) -> list[str]:
    """How many times lower the metric is with perception than without, ours and the paper's."""
    spec = grid.spec
    if not spec.baseline or not grid.baseline:
        return []
    ours = [
        grid.baseline[j].mean / s.mean
        for (i, j), s in grid.values.items()
        if j in grid.baseline and s.mean > 0 and math.isfinite(s.mean)
    ]
    if not ours:
        return []
    text = f"Without ÷ with perception: {min(ours):.1f}x to {max(ours):.1f}x (ours)"
    if spec.paper is not None and spec.paper.baseline:
        paper = [spec.paper.baseline / v for row in spec.paper.values for v in row if v > 0]
        text += f", {min(paper):.1f}x to {max(paper):.1f}x (paper)"
    return [text + ".", ""]


def table_markdown(result: SweepResult) -> str:
    r = result.recipe
    lines = [f"# {r.name}", ""]
    if r.description:
        lines += [r.description, ""]
    n = len(result.seeds)
    seeds_text = f"{n} seed{'s' if n > 1 else ''} ({', '.join(map(str, result.seeds))})"
    lines.append(
        f"{len(r.cells)} cells x {seeds_text}; values are means"
        + (" ± the half-width of the 95 % interval of the mean" if n > 1 else "")
        + "."
    )
    if result.failed:
        lines.append(f"**{result.failed} run(s) failed**; see results.csv (column `error`).")
    lines.append("")
    for grid in (g for _, g in table_grids(result)):
        lines += [f"## {grid.title}", "", grid_markdown(grid)]
    lines += cells_markdown(result)
    return "\n".join(lines).rstrip() + "\n"


def cells_markdown(result: SweepResult) -> list[str]:
    """Every cell with the headline metrics (fused vs baseline) and the recipe's scalar reference values."""
    r = result.recipe
    present = set(result.metric_names())
    heads = [*DEFAULT_METRICS, *(t.metric for t in r.tables), *r.reference]
    wanted = list(dict.fromkeys(n for m in heads for n in (m, mn.baseline_of(m)) if n and n in present))
    if not wanted:
        return []
    keys = list(r.swept_keys)
    lines = ["## All cells", "", *_md_head(["cell", *(_symbol(k) for k in keys), *wanted])]
    for cell in r.cells:
        st = result.stats(cell)
        row = [str(cell.index), *(format_value(cell.swept[k]) for k in keys), *(_fmt(st.get(m), ".3f") for m in wanted)]
        lines.append(_md_row(row))
    if r.reference:
        paper = [format(r.reference[m], ".3f") if m in r.reference else "" for m in wanted]
        lines.append(_md_row(["paper", *[""] * len(keys), *paper]))
    lines.append("")
    return lines


def _unique(values: Any) -> list[Any]:
    out: list[Any] = []
    for v in values:
        if not any(_same(v, u) for u in out):
            out.append(v)
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or (math.isfinite(a) and math.isfinite(b) and abs(a - b) <= 1e-12 * max(1.0, abs(a)))
    return a == b


def _pos(values: Sequence[Any], v: Any) -> int:
    return next(i for i, u in enumerate(values) if _same(u, v))


# ------------------------------------------------------------------------------------------ heatmaps


def write_heatmap(path: Path, grid: Grid) -> Path:
    """A heatmap of the table (and of the paper's values beside it, on the same colour scale)."""
    import numpy as np

    from toolkit.evaluate.plots import pyplot, save_png

    plt = pyplot()

    ours = np.array(grid.matrix(), dtype=float)
    paper = grid.paper_matrix()
    panels = [("ours", ours)] + ([("paper", np.array(paper, dtype=float))] if paper is not None else [])
    finite = np.concatenate([p[np.isfinite(p)] for _, p in panels])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if vmax <= vmin:
        vmax = vmin + 1e-9
    title = textwrap.wrap(grid.title, 40 * len(panels) + 10)
    # a fixed layout (margins in inches for the labels, the title and the colour bar): bbox_inches="tight"
    # or a layout engine draws the figure twice, and the heatmap is on the path of every sweep's end
    w_in, h_in = 4.2 * len(panels) + 1.0, 3.4 + 0.15 * len(title)
    fig, axes = plt.subplots(1, len(panels), figsize=(w_in, h_in), squeeze=False)
    top_in = 0.4 + 0.15 * len(title)
    fig.subplots_adjust(left=0.85 / w_in, right=1 - 0.95 / w_in, bottom=0.6 / h_in, top=1 - top_in / h_in, wspace=0.35)
    image = None
    for ax, (name, m) in zip(axes[0], panels, strict=True):
        image = ax.imshow(m, cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(grid.cols)), [format_value(c) for c in grid.cols])
        ax.set_yticks(range(len(grid.rows)), [format_value(r) for r in grid.rows])
        ax.set_xlabel(grid.spec.columns)
        ax.set_ylabel(grid.spec.rows)
        ax.set_title(name)
        mid = (vmin + vmax) / 2
        for (i, j), v in np.ndenumerate(m):
            if np.isfinite(v):
                ax.text(j, i, format(v, grid.spec.fmt), ha="center", va="center", color="w" if v < mid else "k")
    if image is not None:
        fig.colorbar(image, ax=axes[0].tolist(), label=grid.spec.metric, fraction=0.05, pad=0.03)
    fig.suptitle("\n".join(title), fontsize=9)
    save_png(fig, path, tight=False)
    return path


def write_agreement_plot(path: Path, grid: Grid) -> Path:
    """Ours against the paper's value for every published cell (the baseline row too), with the 95 %
    intervals and the line of equality: the agreement of a table at a glance."""
    from toolkit.evaluate.plots import pyplot, save_png

    plt = pyplot()

    spec = grid.spec
    points: list[tuple[float, float, float, str]] = []  # paper, ours, half-width, label
    pb = spec.paper.baseline if spec.paper else None
    for j in range(len(grid.cols)):
        b = grid.baseline.get(j)
        if b is not None and pb:
            points.append((pb, b.mean, b.half_width if b.n > 1 else 0.0, "w/o perception"))
    for (i, j), st in sorted(grid.values.items()):
        p = grid.paper(i, j)
        if p is not None:
            points.append((p, st.mean, st.half_width if st.n > 1 else 0.0, key_label(spec.rows, grid.rows[i])))
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    fig.subplots_adjust(left=0.17, right=0.96, bottom=0.13, top=0.86)
    labels = list(dict.fromkeys(lab for *_, lab in points))
    for k, lab in enumerate(labels):
        pts = [x for x in points if x[3] == lab]
        ax.errorbar(
            [x[0] for x in pts], [x[1] for x in pts], yerr=[x[2] for x in pts], fmt="os^v"[k % 4], capsize=3, label=lab
        )
    values = [v for x in points for v in (x[0], x[1] + x[2], max(x[1] - x[2], 1e-6))]
    lo, hi = min(values) / 1.3, max(values) * 1.3
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="ours = paper")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel(f"paper: {spec.metric}")
    ax.set_ylabel(f"ours: {spec.metric}")
    ax.legend(fontsize=7, loc="upper left")
    worst, _, same, total = agreement(grid) or (math.nan, "", 0, 0)
    title = textwrap.wrap(grid.title, 60)[0]
    note = f"largest difference {100 * worst:.0f} %; ordering as the paper's in {same} of {total}"
    ax.set_title(f"{title}\n{note}", fontsize=8)
    save_png(fig, path, tight=False)
    return path
