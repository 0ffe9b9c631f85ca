"""`toolkit fuse`: thin layer over toolkit.fuse (parse, call, print)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.common import echo_err, fast_exit, user_errors
from toolkit.cli.progress import Progress

STAGE_LABELS = {
    "generate": "generate the default scenario",
    "convert": "convert bags to MCAP",
    "load": "load poses",
    "window": "window",
    "raw_noise": "raw-pose noise",
    "perception": "perception (simulator, LiDAR detection or topic)",
    "baseline": "EKF baseline (the LiDAR's V2V prediction starts from it)",
    "decimate": "decimate",
    "filter": "EKF node 1, node 2 and the baseline",
    "smoother": "factor-graph smoother (gtsam)",
    "evaluate": "errors and metrics",
    "clouds": "read the follower's point clouds",
    "record": "write the recordings",
}


@user_errors
def command(
    inputs: Annotated[
        list[Path] | None,
        typer.Argument(help="A converted MCAP, or the Ford bags (one per vehicle); none: the embedded scenario."),
    ] = None,
    recipe: Annotated[Path | None, typer.Option("--recipe", help="TOML configuration (see recipes/).")] = None,
    overrides: Annotated[
        list[str] | None, typer.Option("--set", help="section.key=value (TOML value syntax), repeatable.")
    ] = None,
    record: Annotated[Path | None, typer.Option("--record", help="Write every stream to this .rrd recording.")] = None,
    mcap: Annotated[
        Path | None, typer.Option("--mcap", help="Write every stream as ROS 2 messages to this MCAP.")
    ] = None,
    spawn: Annotated[
        bool, typer.Option("--spawn", help="Start a Rerun viewer (or use the one on --spawn-port) and stream to it.")
    ] = False,
    connect: Annotated[
        str | None,
        typer.Option(
            "--connect",
            metavar="URL",
            help="Stream to a running viewer or gRPC proxy (`rerun --serve-grpc`), "
            "e.g. rerun+http://127.0.0.1:9876/proxy.",
        ),
    ] = None,
    spawn_port: Annotated[int, typer.Option("--spawn-port", help="Port of the viewer --spawn starts.")] = 9876,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the simulator's random draws.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
) -> None:
    """Simulate perception of the lead vehicle and fuse it with the follower's noisy odometry (two EKF nodes,
    paper's pipeline), against a baseline without perception; record every stream to .rrd and MCAP, and stream
    the recording to a live Rerun viewer (--spawn, --connect)."""
    t_start = time.perf_counter()
    from toolkit.config import load_config
    from toolkit.errors import ConfigError
    from toolkit.filter.warmth import compile_notice
    from toolkit.fuse import add_follower_clouds, config_path_for, prepare_input, run_fuse, write_outputs
    from toolkit.io.atomic import check_not_input, check_writable
    from toolkit.record.live import LiveTarget, check_live_target

    cfg = load_config(recipe, [*(overrides or []), *([f"seed={seed}"] if seed is not None else [])])  # --set seed=N
    if cfg.smoother.enabled:  # an optional extra: say so before any work is done
        from toolkit.smooth.backend import require_gtsam

        require_gtsam()
    outputs = [p for p in (record, mcap) if p is not None]
    if record is not None and record.suffix != ".rrd":
        raise ConfigError(f"--record {record}: give a .rrd file name")
    if mcap is not None and mcap.suffix != ".mcap":
        raise ConfigError(f"--mcap {mcap}: give a .mcap file name")
    if record is not None and mcap is not None and record.resolve() == mcap.resolve():
        raise ConfigError("--record and --mcap name the same file")
    config_files = list(dict.fromkeys(config_path_for(p) for p in outputs))
    check_not_input([*outputs, *config_files], [*(inputs or []), *([recipe] if recipe else [])])
    for p in [*outputs, *config_files]:  # fail before any work is done
        check_writable(p, force)
        folder = p.parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        if not folder.is_dir():
            raise ConfigError(f"cannot write {p}: {folder} is a file, not a folder")

    live = LiveTarget(spawn=spawn, spawn_port=spawn_port, connect_url=connect)
    check_live_target(live)

    with Progress() as bars:

        def progress(stage: str) -> None:
            bars.stage(STAGE_LABELS.get(stage, stage))

        inp = prepare_input(list(inputs) if inputs else None, cfg, progress)
        if notice := compile_notice():  # a first run compiles the EKF kernels (numba), then they are cached
            echo_err(notice)
        result = run_fuse(inp, cfg, progress)
        if record is not None or live.active:
            progress("clouds")
            add_follower_clouds(result, inp, cfg)
        written = write_outputs(result, cfg, rrd=record, mcap=mcap, force=force, progress=progress, live=live)
    wall = time.perf_counter() - t_start
    typer.echo(summary_text(result, inp.source, wall, written, live.urls()))
    fast_exit()


def summary_text(result, source: str, wall_s: float, written: list[Path], streamed: tuple[str, ...] = ()) -> str:
    """The compact end-of-run table."""
    from toolkit.evaluate import metric_names as mn  # as the command's imports: not at `toolkit --help`

    m = result.metrics
    dur = m.get("duration_s", 0.0)

    def row(label: str, trans: str, yaw: str) -> str:
        return f"  {label:<30} {m.get(trans, float('nan')):>10.3f} m {m.get(yaw, float('nan')):>10.3f} deg"

    lines = [
        f"fuse: {source}, {dur:.1f} s of data",
        f"  {'':<30} {'trans RMSE':>12} {'yaw RMSE':>14}",
        row("with perception (node 2)", mn.FUSED_ATE_TRANS_RMSE, mn.FUSED_ATE_YAW_RMSE_DEG),
        row("without perception (baseline)", mn.BASELINE_ATE_TRANS_RMSE, mn.BASELINE_ATE_YAW_RMSE_DEG),
    ]
    if mn.SMOOTHER_ATE_TRANS_RMSE in m:
        lines.append(row("smoother (same measurements)", mn.SMOOTHER_ATE_TRANS_RMSE, mn.SMOOTHER_ATE_YAW_RMSE_DEG))
        lines.append(
            f"  node 2 / smoother trans RMSE: {m[mn.FUSED_OVER_SMOOTHER_ATE_TRANS_RMSE]:.2f} (what filtering costs); "
            f"smoother {m['smoother_wall_s']:.2f} s, {int(m['smoother_iterations'])} iteration(s)"
        )
    lines.extend(f"  note: {n}" for n in getattr(result, "notes", ()))
    if "perceived_count" in m:
        text = f"  perceived poses: {int(m['perceived_fused'])} used, {int(m['perceived_gated'])} gated "
        text += f"(of {int(m['perceived_count'])}"
        if "perception_unpaired" in m:  # the simulator's
            text += (
                f"; {int(m['perception_unpaired'])} unpaired, {int(m['perception_out_of_range'])} out of range, "
                f"{int(m['perception_out_of_fov'])} out of view"
            )
        lines.append(text + ")")
    else:
        lines.append("  perception disabled: node 2 is the baseline")
    if "detection_revolutions" in m:
        lines.append(
            f"  LiDAR detection: {int(m['detection_revolutions'])} revolutions, {int(m['detection_associated'])} "
            f"associated, {int(m['detection_wrong'])} wrong, {int(m['detection_missed'])} missed (of "
            f"{int(m['detection_visible'])} with the lead visible), {int(m['detection_ambiguous'])} ambiguous, "
            f"{int(m['detection_empty'])} without points; relative pose RMSE {m['detection_rel_rmse_xy_m']:.3f} m, "
            f"NEES {m['detection_rel_nees_mean']:.2f} (3 DoF: 3 is consistent)"
        )
    filt = result.timings_s.get("filter", 0.0)
    speed = dur / wall_s if wall_s > 0 else float("inf")
    fspeed = dur / filt if filt > 0 else float("inf")
    lines.append(
        f"  wall time {wall_s:.2f} s: {speed:.0f}x real time (filter stages {filt:.2f} s: {fspeed:.0f}x real time)"
    )
    if written:
        lines.append("  wrote: " + ", ".join(str(p) for p in written))
    if streamed:
        lines.append("  streamed to: " + ", ".join(streamed))
    return "\n".join(lines)
