"""`toolkit sweep RECIPE`: thin layer over toolkit.sweep (parse, call, print)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import echo_err, fast_exit, user_errors, warn
from toolkit.cli.progress import Progress


@user_errors
def command(
    recipe: Annotated[Path, typer.Argument(help="recipe TOML (see recipes/): fuse configuration + grid")],
    seeds: Annotated[
        int | None, typer.Option("--seeds", help="Monte-Carlo seeds per cell (default: the recipe's)")
    ] = None,
    executor: Annotated[str, typer.Option("--executor", help="local (process pool) or dask")] = "local",
    scheduler: Annotated[
        str | None, typer.Option("--scheduler", help="Dask scheduler address (default: start a LocalCluster)")
    ] = None,
    workers: Annotated[
        int | None, typer.Option("--workers", help="cells run at a time, one core each (default: number of cores)")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="output folder (default: outputs/<recipe name>/)")] = None,
    input_path: Annotated[
        Path | None, typer.Option("--input", help="converted MCAP to run on (default: the embedded scenario)")
    ] = None,
    overrides: Annotated[
        list[str] | None, typer.Option("--set", help="section.key=value applied to every cell (repeatable)")
    ] = None,
    record: Annotated[bool, typer.Option("--record", help="also write each cell's .rrd recording")] = False,
    force: Annotated[
        bool, typer.Option("--force", help="recompute cached cells; allow a non-sweep --out folder")
    ] = False,
) -> None:
    """Run a recipe's grid of fuse + evaluate cells (Monte-Carlo seeds), locally or on a Dask cluster."""
    from toolkit.sweep.recipe import load_recipe
    from toolkit.sweep.run import CellRun, run_sweep

    rec = load_recipe(recipe, overrides or [])
    with Progress() as bars:
        bars.stage("sweep", unit="cells")

        def on_cell(run: CellRun, done: int, total: int) -> None:
            if not run.ok:
                warn(f"cell {run.cell.index} ({run.cell.label}) seed {run.seed} failed: {run.error}")
            bars.update(done, total)

        result = run_sweep(
            rec,
            seeds=seeds,
            executor=executor,
            workers=workers,
            scheduler=scheduler,
            out_dir=out,
            input_path=input_path,
            record=record,
            force=force,
            on_message=echo_err,
            on_cell=on_cell,
        )
    typer.echo((result.out_dir / "table.md").read_text(encoding="utf-8"))
    typer.echo(
        f"{result.computed} computed, {result.cached} cached, {result.failed} failed in {result.wall_s:.1f} s;"
        f" outputs in {result.out_dir}/ (results.csv, summary.csv, table.md, heatmaps)"
    )
    fast_exit(1 if result.failed else 0)
    if result.failed:
        raise typer.Exit(1)
