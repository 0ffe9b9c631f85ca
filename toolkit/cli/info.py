"""`toolkit info`: what a .bag, .mcap or .rrd file holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import user_errors


@user_errors
def command(
    file: Annotated[Path, typer.Argument(help="A .bag, .mcap or .rrd file.")],
    metadata: Annotated[bool, typer.Option("--metadata/--no-metadata", help="Show MCAP metadata records.")] = True,
) -> None:
    """Topics, types, message counts, rates, start/end and duration of a .bag/.mcap (entities and rows of a .rrd);
    LiDAR topics with revolutions, packets and points per revolution."""
    from toolkit.ford.lidar_info import format_lidar, lidar_topics
    from toolkit.io.info import file_info, format_info

    info = file_info(file)
    typer.echo(format_info(info, show_metadata=metadata) + format_lidar(lidar_topics(file)))
