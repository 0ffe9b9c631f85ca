"""`toolkit synth`: write the synthetic two-vehicle scenario as Ford-format ROS 1 bags."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import user_errors


@user_errors
def command(
    out_dir: Annotated[Path, typer.Argument(help="Directory to write the two bags into (created if missing).")],
    duration: Annotated[float, typer.Option("--duration", help="Scenario length, seconds.")] = 300.0,
    seed: Annotated[int, typer.Option("--seed", help="Random seed; the same seed gives the same bags.")] = 0,
    date: Annotated[str, typer.Option("--date", help="Log date YYYY-MM-DD (file names, GPS epoch).")] = "2017-07-24",
    log: Annotated[int, typer.Option("--log", help="Log number in the file names.")] = 1,
    compression: Annotated[str, typer.Option("--compression", help="Chunk compression: none, bz2 or lz4.")] = "none",
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing bags.")] = False,
    lidar: Annotated[
        str,
        typer.Option(
            "--lidar",
            help="Roof HDL-32E LiDARs to simulate: a comma list of red, blue, green, yellow, or all, or none.",
        ),
    ] = "none",
    distractors: Annotated[
        float,
        typer.Option(
            "--distractors",
            help="Density of the LiDAR scene's parked and oncoming cars: a multiplier (1: default, 0: none).",
        ),
    ] = 1.0,
) -> None:
    """Write a realistic two-vehicle scenario as two Ford Multi-AV ROS 1 bags (V1 smart lead, V2 follower)."""
    from toolkit.cli.progress import Progress
    from toolkit.ford.lidar_rig import parse_lidar_arg
    from toolkit.ford.synth import write_ford_bags

    colors = parse_lidar_arg(lidar)
    with Progress(enabled=bool(colors)) as bars:
        if colors:
            bars.stage("LiDAR revolutions")
        result = write_ford_bags(
            out_dir,
            duration_s=duration,
            seed=seed,
            date=date,
            log=log,
            force=force,
            compression=compression,
            lidar=colors,
            distractors=distractors,
            progress=bars.update if bars.enabled else None,
        )
    for vehicle, path in result.bags.items():
        offset_s = result.host_minus_gps_ns[vehicle] / 1e9
        size_mb = path.stat().st_size / 1e6
        typer.echo(f"V{vehicle}: {path} ({size_mb:.1f} MB, host clock {offset_s:+.3f} s from GPS time)")
    for path in result.lidar_files:
        typer.echo(f"LiDAR: {path}")
