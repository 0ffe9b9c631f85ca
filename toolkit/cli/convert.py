"""`toolkit convert`: Ford ROS 1 bags (one per vehicle) to one MCAP file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import user_errors, warn
from toolkit.cli.progress import Progress


def _pairs(values: list[str], what: str) -> dict[str, str]:
    from toolkit.errors import ConfigError

    out = {}
    for v in values:
        bag, sep, val = v.rpartition("=")
        if not sep or not bag or not val:
            raise ConfigError(f"--{what} takes BAG={what.upper()}, got {v!r}")
        out[bag] = val
    return out


def _split(values: list[str]) -> tuple[str, ...]:
    return tuple(t for v in values for t in v.split(",") if t)


@user_errors
def command(
    bags: Annotated[list[Path], typer.Argument(help="ROS 1 bags, one per vehicle (e.g. 2017-07-24-V1-Log1.bag).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="MCAP file to write.")],
    frame: Annotated[
        str | None, typer.Option("--frame", help="enu: convert NED/FRD to ENU/FLU (default); ned: keep as recorded.")
    ] = None,
    encoding: Annotated[
        str, typer.Option("--encoding", help="ros2: cdr + ros2msg (default); ros1: copy the ROS 1 bytes losslessly.")
    ] = "ros2",
    topics: Annotated[
        list[str], typer.Option("--topics", help="Only these topics (names or globs, repeat or comma-separate).")
    ] = [],  # noqa: B006 - typer needs a literal default
    exclude: Annotated[list[str], typer.Option("--exclude", help="Leave out these topics (names or globs).")] = [],  # noqa: B006
    vehicle: Annotated[
        list[str], typer.Option("--vehicle", help="Vehicle number of a bag, BAG=N (default: from the Ford file name).")
    ] = [],  # noqa: B006
    namespace: Annotated[
        list[str], typer.Option("--namespace", help="Topic prefix of a bag, BAG=/ns (default: /vN).")
    ] = [],  # noqa: B006
    clock_sync: Annotated[
        bool | None,
        typer.Option("--clock-sync/--no-clock-sync", help="Put Ford bags on GPS time from /gps_time (default: on)."),
    ] = None,
    lidar: Annotated[
        str,
        typer.Option(
            "--lidar", help="VelodyneScan topics: points (PointCloud2, default), packets (copied as is) or both."
        ),
    ] = "points",
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration", help="Directory of the LiDAR calibration and extrinsics files (default: beside the bags)."
        ),
    ] = None,
    frame_prefix: Annotated[
        list[str],
        typer.Option(
            "--frame-prefix",
            help="tf prefix of the frame ids: BAG=PREFIX for one bag, PREFIX for all; empty ('' or BAG=) keeps the "
            "bare Ford names (default: a Ford bag's namespace, v2/body; map stays shared).",
        ),
    ] = [],  # noqa: B006
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output file.")] = False,
) -> None:
    """Convert Ford ROS 1 bags to one MCAP: namespaced per vehicle, clock-synced to GPS time, NED to ENU."""
    from toolkit.errors import ConfigError
    from toolkit.ford.convert import ConvertOptions, convert

    vehicles = {}
    for bag, val in _pairs(vehicle, "vehicle").items():
        try:
            vehicles[bag] = int(val.lstrip("vV"))
        except ValueError:
            raise ConfigError(f"--vehicle {bag}={val}: the vehicle must be a number") from None
    every, per_bag = None, {}
    for v in frame_prefix:
        bag, sep, val = v.rpartition("=")
        if sep and bag:
            per_bag[bag] = val
        else:
            every = v
    options = ConvertOptions(
        encoding=encoding,
        frame=frame,
        clock_sync=clock_sync,
        topics=_split(topics),
        exclude=_split(exclude),
        vehicles=vehicles,
        namespaces=_pairs(namespace, "namespace"),
        force=force,
        lidar=lidar,
        calibration=calibration,
        frame_prefix=every,
        frame_prefixes=per_bag,
    )
    with Progress() as bars:
        bars.stage("converting")
        result = convert(bags, output, options, progress=bars.update if bars.enabled else None)
    for w in result.warnings:
        warn(w)
    for b in result.bags:
        clock = ""
        if b.clock is not None:
            clock = (
                f", host - GPS {b.clock.host_minus_gps_ns / 1e9:+.6f} s (spread {b.clock.spread_ns / 1e3:.1f} us, "
                f"{b.clock.n_samples} samples, {b.clock.n_outliers} outliers)"
            )
        ns = b.namespace or "(no namespace)"
        typer.echo(f"{b.path.name}: {b.kind}, {ns}, {b.messages} messages, frames {b.frame}{clock}")
    rate = result.messages / result.seconds if result.seconds > 0 else 0.0
    typer.echo(
        f"wrote {result.output} ({result.output_bytes / 1e6:.1f} MB, {result.messages} messages, "
        f"{len(result.topic_counts)} topics, {result.encoding}) in {result.seconds:.1f} s ({rate:,.0f} msg/s)"
    )
