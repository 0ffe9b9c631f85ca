"""Resolving a fuse run's input (a converted MCAP, Ford bags, or the embedded default scenario) and loading it."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from toolkit.config import FuseConfig
from toolkit.errors import InputError
from toolkit.fuse.cache import converted_bags_mcap, default_scenario_mcap, load_cached
from toolkit.fuse.load import FuseInput
from toolkit.fuse.progress import Progress, no_progress


def prepare_input(input: Path | list[Path] | None, config: FuseConfig, progress: Progress = no_progress) -> FuseInput:
    """Load the poses (and GPS) of the smart and follower vehicles of `config.input` from a converted
    MCAP, from Ford bags (converted on the fly, cached) or, with no input, from the embedded default
    scenario (generated and converted once, cached)."""
    t0 = time.perf_counter()
    calibration_dir = ""
    if input is None:
        ic = config.input
        lidar: tuple[str, ...] = ()
        if ic.scenario_lidar.strip().lower() not in ("", "none"):
            from toolkit.ford.lidar_rig import parse_lidar_arg  # lazy: only for a LiDAR scenario

            lidar = parse_lidar_arg(ic.scenario_lidar, "input.scenario_lidar")
        path = default_scenario_mcap(ic.scenario_duration_s, ic.scenario_seed, progress, lidar,
                                     ic.scenario_distractors, ic.follower_vehicle)  # fmt: skip
        source = f"default scenario (seed {ic.scenario_seed}, {ic.scenario_duration_s:g} s)"
        if lidar:
            source = (f"LiDAR scenario (seed {ic.scenario_seed}, {ic.scenario_duration_s:g} s, --lidar "
                      f"{','.join(lidar)}, distractors x{ic.scenario_distractors:g})")  # fmt: skip
    else:
        paths = [Path(p) for p in ([input] if isinstance(input, str | Path) else input)]
        if not paths:
            raise InputError("no input given")
        calibration_dir = str(paths[0].parent)
        if all(p.suffix == ".bag" for p in paths):
            path = converted_bags_mcap(paths, progress)
            source = ", ".join(str(p) for p in paths)
        elif len(paths) == 1 and paths[0].suffix == ".mcap":
            path = paths[0]
            source = str(path)
        else:
            raise InputError(
                f"give one converted .mcap or the Ford .bag files (one per vehicle), not {', '.join(map(str, paths))}"
            )
    progress("load")
    inp = load_cached(path, config.input.smart_vehicle, config.input.follower_vehicle)
    return replace(inp, source=source, load_s=time.perf_counter() - t0, mcap=str(path), calibration_dir=calibration_dir)
