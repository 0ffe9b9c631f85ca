"""`toolkit detect`: thin layer over toolkit.perceive (parse, call, print)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import echo_err, fast_exit, user_errors
from toolkit.cli.progress import Progress

STAGE_LABELS = {"detect": "detect, associate, perceive", "write": "write the detections MCAP"}


@user_errors
def command(
    input_path: Annotated[Path, typer.Argument(metavar="INPUT", help="A converted MCAP (toolkit convert).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The detections MCAP to write (ROS 2).")],
    lidar: Annotated[
        str | None,
        typer.Option("--lidar", help="The follower's sensors: a comma list (red,blue,...) or all (default)."),
    ] = None,
    follower_topic: Annotated[
        str | None,
        typer.Option(
            "--follower-topic",
            help="The follower's estimate for the V2V prediction (PoseStamped, PoseWithCovarianceStamped or "
            "Odometry); default /v<F>/pose_raw.",
        ),
    ] = None,
    recipe: Annotated[Path | None, typer.Option("--recipe", help="TOML configuration (see recipes/).")] = None,
    overrides: Annotated[
        list[str] | None, typer.Option("--set", help="section.key=value (TOML value syntax), repeatable.")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the V2V link's message loss.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the report as JSON here.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
) -> None:
    """Find the lead vehicle in the follower's LiDAR revolutions, associate it with the V2V broadcast and write
    every fitted box, the associated relative pose and the perceived pose (T_W^C, with covariance) to an MCAP;
    print the detection report (scored against the ground truth when the input has it)."""
    from toolkit.config import load_config
    from toolkit.perceive.report import report_text
    from toolkit.perceive.run import DetectOptions, check_outputs, run_detect

    cfg = load_config(recipe, [*(overrides or []), *([f"seed={seed}"] if seed is not None else [])])  # --set seed=N
    options = DetectOptions(lidar, follower_topic, force, json_path)
    check_outputs(output, options)  # before any work is done
    with Progress() as bars:

        def progress(stage: str, fraction: float) -> None:
            if fraction == 0.0:
                bars.stage(STAGE_LABELS.get(stage, stage))
            else:
                bars.fraction(fraction)

        run = run_detect(input_path, output, cfg, options, progress)
    for note in run.notes:
        echo_err(f"note: {note}")
    written = [run.output, *([json_path] if json_path is not None else [])]
    typer.echo(report_text(run.report))
    speed = run.duration_s / run.wall_s if run.wall_s > 0 else float("inf")
    typer.echo(f"  {run.duration_s:.1f} s of data in {run.wall_s:.2f} s ({speed:.1f}x real time)")
    typer.echo("  wrote: " + ", ".join(str(p) for p in written))
    fast_exit()
