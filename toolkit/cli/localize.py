"""`toolkit localize`: thin CLI over toolkit.localize (parse, call the library, print)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import user_errors, warn
from toolkit.cli.progress import Progress


@user_errors
def command(
    input_path: Annotated[Path, typer.Argument(metavar="INPUT", help="ROS 1 bag or MCAP (ROS 1 or ROS 2 encoding).")],
    params: Annotated[Path, typer.Option("--params", help="robot_localization parameter YAML (ROS 2 or ROS 1).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output MCAP (ROS 2 encoding).")],
    node: Annotated[str | None, typer.Option("--node", help="Node name in the YAML when it holds several.")] = None,
    tf: Annotated[
        list[str],
        typer.Option("--tf", help="Static transform 'x y z yaw pitch roll PARENT CHILD' (radians); repeatable."),
    ] = [],  # noqa: B006 - typer needs a literal default
    mode: Annotated[str | None, typer.Option("--mode", help="timer (as the ROS node; default) or per_message.")] = None,
    topic: Annotated[str, typer.Option("--topic", help="Output odometry topic.")] = "/odometry/filtered",
    force: Annotated[bool, typer.Option("--force", help="Overwrite OUTPUT.")] = False,
) -> None:
    """Offline robot_localization EKF over a bag or MCAP: writes /odometry/filtered and /tf to an MCAP."""
    from dataclasses import replace

    from toolkit.errors import ConfigError
    from toolkit.filter.params import load_params, parse_params
    from toolkit.localize import localize, parse_tf_arg

    if output.suffix != ".mcap":
        raise ConfigError(f"-o wants an .mcap file name, got {output}")
    config, warnings = parse_params(load_params(params, node))
    if mode is not None:
        if mode not in ("timer", "per_message"):
            raise ConfigError(f"--mode must be timer or per_message, got {mode!r}")
        config = replace(config, mode=mode)
    extra = tuple(parse_tf_arg(t) for t in (tf or []))
    for w in warnings:
        warn(w)
    big = input_path.is_file() and input_path.stat().st_size > 20_000_000
    with Progress(enabled=big) as bars:
        bars.stage("reading")
        bar = bars.fraction if bars.enabled else None
        summary = localize(
            input_path, config, output, force=force, extra_transforms=extra, topic_out=topic, progress=bar
        )
    for line in summary.lines():
        typer.echo(line)
