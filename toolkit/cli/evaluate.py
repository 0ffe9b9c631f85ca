"""`toolkit evaluate`: thin CLI over toolkit.evaluate (parse, call the library, print)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import user_errors, warn
from toolkit.errors import write_error


def _parse_distances(first: list[str] | None, extra: list[str] | None) -> list[float] | None:
    from toolkit.errors import ConfigError

    toks: list[str] = []
    for s in (first or []) + (extra or []):
        toks += [t for t in s.replace(",", " ").split() if t]
    if extra and not first:
        raise ConfigError(f"unexpected arguments {' '.join(extra)}; did you mean --distances {' '.join(extra)}?")
    if not toks:
        return None
    out = []
    for t in toks:
        try:
            out.append(float(t))
        except ValueError:
            raise ConfigError(f"--distances takes lengths in metres, got {t!r}") from None
    return out


@user_errors
def command(
    gt: Annotated[
        str, typer.Option("--gt", help="ground truth: TUM file, rpg folder, file.mcap:/topic, file.bag:/tf:a->b")
    ],
    est: Annotated[str, typer.Option("--est", help="estimate: same forms as --gt")],
    max_diff: Annotated[float, typer.Option("--max-diff", help="max stamp difference for a match (s)")] = 0.02,
    offset: Annotated[float, typer.Option("--offset", help="time offset added to the estimate's stamps (s)")] = 0.0,
    interpolate: Annotated[
        bool, typer.Option("--interpolate", help="interpolate the ground truth at the estimate's stamps")
    ] = False,
    align: Annotated[str, typer.Option("--align", help="none | se3 | sim3 | posyaw")] = "se3",
    align_frames: Annotated[
        int, typer.Option("--align-frames", help="align on the first N matched poses (-1: all)")
    ] = -1,
    distances: Annotated[
        list[str] | None,
        typer.Option("--distances", help="relative-error lengths (m), e.g. --distances 100 400 800 (default: rpg's)"),
    ] = None,
    relative: Annotated[bool, typer.Option("--relative/--no-relative", help="compute relative errors")] = True,
    out: Annotated[
        Path | None, typer.Option("--out", help="write rpg YAML statistics, evaluation.json and plots here")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the results as one JSON object on stdout")] = False,
    plots: Annotated[
        bool | None, typer.Option("--plots/--no-plots", help="PNG plots into --out (default: on with --out)")
    ] = None,
    record: Annotated[
        Path | None, typer.Option("--record", help="log aligned trajectories and errors to this .rrd")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite existing outputs")] = False,
    extra: Annotated[list[str] | None, typer.Argument(hidden=True)] = None,
) -> None:
    """Trajectory metrics as rpg_trajectory_evaluation computes them (ATE, relative errors), plus NEES."""
    from toolkit.errors import ConfigError
    from toolkit.evaluate import evaluate
    from toolkit.evaluate.align import METHODS
    from toolkit.io.atomic import atomic_folder, check_not_input, check_writable
    from toolkit.io.trajectory_io import read_trajectory

    if align not in METHODS:
        raise ConfigError(f"--align must be one of {', '.join(METHODS)}, got {align!r}")
    dists = _parse_distances(distances, extra)
    if plots and out is None:
        raise ConfigError("--plots writes PNG files into --out DIR; give --out")
    if record is not None:
        if record.suffix != ".rrd":
            raise ConfigError(f"--record wants a .rrd file name, got {record}")
        check_writable(record, force)
        check_not_input([record], [_file_of(gt), _file_of(est)])
    g = read_trajectory(gt, role="gt")
    e = read_trajectory(est, role="est")
    ev = evaluate(
        g,
        e,
        max_diff_s=max_diff,
        offset_s=offset,
        interpolate=interpolate,
        align=align,
        align_frames=align_frames,
        distances_m=dists,
        relative=relative,
    )
    for w in ev.warnings:
        warn(w)
    from toolkit.evaluate import report

    if out is not None:
        from toolkit.evaluate.plots import plot_names, write_plots

        plots = plots is not False  # default: on with --out
        names = report.output_names(ev) + (plot_names(ev) if plots else [])
        report.check_outputs(out, names, force)
        check_not_input([out / n for n in names], [_file_of(gt), _file_of(est)])
        # the folder's files are written into a staging folder and published together (a new folder whole)
        try:
            with atomic_folder(out, names, force=force) as stage:
                report.write_outputs(ev, stage, force=True)
                if plots:
                    write_plots(ev, stage, force=True)
        except OSError as err:
            raise write_error(err, f"into {out}/") from err
    if record is not None:
        from toolkit.evaluate.record import write_recording

        write_recording(ev, record, force=force)
    if json_out:
        typer.echo(report.to_json(ev))
    else:
        typer.echo(report.format_table(ev))
        if out is not None:
            typer.echo(f"\nwrote {out}/")
        if record is not None:
            typer.echo(f"recorded {record}")


def _file_of(spec: str) -> str:
    """The file of a trajectory argument (`file.mcap:/topic`, `file.bag:/tf:a->b`, a TUM file, an rpg folder)."""
    return spec if Path(spec).exists() or ":/" not in spec else spec.split(":/", 1)[0]
