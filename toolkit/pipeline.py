"""`fuse`: the paper's perception simulator and two-node EKF pipeline, as plain functions over arrays.

Data flows one way: `prepare_input` (load both vehicles' ground truth, raw poses and GPS once; a
sweep reuses it across cells) -> `run_fuse`: window -> raw-pose noise -> perception simulator ->
rate decimation -> EKF node 1 -> EKF node 2 and the baseline (node 2 without perception) -> errors
and metrics. Every intermediate stream is returned in a FuseResult (toolkit/record/model.py), for
the recorders (.rrd, MCAP) and the evaluator.

Frames (paper, "Technical Approach"): the global frame `map` (ENU) holds every pose of the input.
The local (start) frame `odom` is the follower's start pose, known from ground truth (the paper
assumes the map and the start are known), so map -> odom is a static transform. Node 1 fuses the
follower's noisy raw poses expressed in `odom` and estimates odom -> base_link. Node 2 works in
`map`: it fuses the raw poses relatively (robot_localization's `pose0_relative`, their `odom`-frame
values mapped into `map` through the static transform) and the perceived poses absolutely; the
map -> odom transform it implies is map_T_base(node 2) * odom_T_base(node 1)^-1, as
robot_localization's map-frame node publishes it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from toolkit import geometry as geo
from toolkit.config import FuseConfig, config_to_dict
from toolkit.errors import ConfigError, InputError
from toolkit.record.model import ErrorSeries, FuseResult, GpsTrack, SensorDiagnostics
from toolkit.trajectory import Trajectory

WORLD_FRAME = "map"
LOCAL_FRAME = "odom"
BODY_FRAME = "base_link"
POSE_TOPICS = ("pose_ground_truth", "pose_raw")
GPS_TOPIC = "gps"
ERROR_STREAMS = ("follower/noisy_raw", "follower/perceived", "follower/node1", "follower/node2", "follower/baseline")

Progress = Callable[[str], None]


def _noop(_stage: str) -> None:
    pass


# --------------------------------------------------------------------------- input


@dataclass(frozen=True)
class FuseInput:
    """Everything `run_fuse` reads from the input, loaded once (a sweep shares it across cells)."""

    source: str
    smart_vehicle: int
    follower_vehicle: int
    smart_truth: Trajectory
    smart_raw: Trajectory
    follower_truth: Trajectory
    follower_raw: Trajectory
    gps: dict[str, GpsTrack] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    load_s: float = 0.0


def cache_dir() -> Path:
    """Where the embedded default scenario's MCAP is cached ($TOOLKIT_CACHE_DIR or outputs/.cache)."""
    return Path(os.environ.get("TOOLKIT_CACHE_DIR", "outputs/.cache"))


def generator_version() -> str:
    """A short hash of the scenario generator's and converter's sources: a cached default scenario made
    by other code is not reused."""
    from toolkit.sources import ROOT, source_hash

    io = ROOT / "io"
    return source_hash(
        [*sorted((ROOT / "ford").glob("*.py")), io / "convert.py", io / "frames.py", io / "clock.py"], 10
    )


def default_scenario_mcap(duration_s: float = 300.0, seed: int = 0, progress: Progress = _noop) -> Path:
    """The embedded default scenario as an MCAP: `synth` (seeded) -> `convert`, cached after the first run
    (keyed by seed, duration and the generator's source, so a changed generator regenerates it)."""
    out = cache_dir() / f"default-s{seed}-d{duration_s:g}-{generator_version()}.mcap"
    if out.is_file():
        return out
    import tempfile

    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags

    out.parent.mkdir(parents=True, exist_ok=True)
    progress("generate")
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".synth-") as tmp:
        res = write_ford_bags(Path(tmp), duration_s=duration_s, seed=seed, force=True)
        progress("convert")
        convert(sorted(res.bags.values()), out, ConvertOptions(force=True))
    return out


def converted_bags_mcap(bags: list[Path], progress: Progress = _noop) -> Path:
    """Ford bags converted to an MCAP in the cache (keyed by the bags' names, sizes and mtimes)."""
    import hashlib

    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.io.reader import check_input

    key = hashlib.sha256()
    for b in sorted(bags):
        st = check_input(b).stat()
        key.update(f"{Path(b).resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    out = cache_dir() / f"bags-{key.hexdigest()[:16]}.mcap"
    if not out.is_file():
        progress("convert")
        out.parent.mkdir(parents=True, exist_ok=True)
        convert(sorted(Path(b) for b in bags), out, ConvertOptions(force=True))
    return out


def prepare_input(input: Path | list[Path] | None, config: FuseConfig, progress: Progress = _noop) -> FuseInput:
    """Load the poses (and GPS) of the smart and follower vehicles of `config.input` from a converted
    MCAP, from Ford bags (converted on the fly, cached) or, with no input, from the embedded default
    scenario (generated and converted once, cached)."""
    t0 = time.perf_counter()
    if input is None:
        path = default_scenario_mcap(config.input.scenario_duration_s, config.input.scenario_seed, progress)
        source = f"default scenario (seed {config.input.scenario_seed}, {config.input.scenario_duration_s:g} s)"
    else:
        paths = [Path(p) for p in ([input] if isinstance(input, str | Path) else input)]
        if not paths:
            raise InputError("no input given")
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
    inp = _load_cached(path, config.input.smart_vehicle, config.input.follower_vehicle)
    return replace(inp, source=source, load_s=time.perf_counter() - t0)


def _loader_version() -> str:
    """A short hash of the sources that decode an MCAP into a FuseInput (and define what it holds)."""
    from toolkit.sources import ROOT, source_hash

    decode = [ROOT / "pipeline.py", ROOT / "trajectory.py", ROOT / "record" / "model.py"]
    return source_hash([*decode, *sorted((ROOT / "io").glob("*.py"))], 10)


def _load_cached(path: Path, smart_vehicle: int, follower_vehicle: int) -> FuseInput:
    """load_fuse_input, with the decoded arrays kept beside an MCAP of the toolkit's own cache (the default
    scenario, converted bags): loading them takes ~0.02 s instead of ~0.25 s. A user's MCAP is read as is."""
    import pickle

    from toolkit.io.atomic import atomic_output

    path = Path(path)
    try:
        ours = path.resolve().parent == cache_dir().resolve()
    except OSError:
        ours = False
    if not ours:
        return load_fuse_input(path, smart_vehicle, follower_vehicle)
    st = path.stat()
    key = f"{st.st_size}-{st.st_mtime_ns}-v{smart_vehicle}-v{follower_vehicle}-{_loader_version()}"
    cached = path.with_name(f"{path.stem}.input-{key}.pickle")
    if cached.is_file():
        try:
            with open(cached, "rb") as fh:
                inp = pickle.load(fh)
            if isinstance(inp, FuseInput):
                return inp
        except Exception:  # unreadable (truncated, older classes): decode the MCAP again below
            pass
    inp = load_fuse_input(path, smart_vehicle, follower_vehicle)
    for old in path.parent.glob(f"{path.stem}.input-*.pickle"):  # one decoded copy per MCAP
        old.unlink(missing_ok=True)
    with atomic_output(cached, force=True) as tmp, open(tmp, "wb") as fh:
        pickle.dump(inp, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return inp


def load_fuse_input(path: Path, smart_vehicle: int, follower_vehicle: int) -> FuseInput:
    """Both vehicles' /pose_ground_truth, /pose_raw (and /gps when present) from a converted MCAP."""
    from toolkit.io.mcap_poses import read_topics

    need = {f"/v{v}/{t}": (v, t) for v in (smart_vehicle, follower_vehicle) for t in POSE_TOPICS}
    gps = [f"/v{v}/{GPS_TOPIC}" for v in (smart_vehicle, follower_vehicle)]
    try:
        data = read_topics(path, list(need), optional=gps)
    except InputError as err:
        import re

        found = sorted({int(v) for v in re.findall(r"/v(\d+)/pose_ground_truth", str(err).partition("present:")[2])})
        if "missing the topic" in str(err) and found:
            raise InputError(
                f"{err}; vehicles with ground truth here: {', '.join(f'V{v}' for v in found)} "
                "(choose them with --set input.smart_vehicle=N --set input.follower_vehicle=M)"
            ) from None
        raise
    conv = data.metadata.get("toolkit.convert", {})
    if conv and (conv.get("frame") != "enu" or conv.get("header_stamps") not in (None, "gps")):
        raise InputError(
            f"{path}: converted with frame {conv.get('frame')!r} and header stamps {conv.get('header_stamps')!r}; "
            "fuse needs ENU poses stamped on the GPS timeline: convert with the defaults (--encoding ros2, ENU)"
        )
    traj = {need[k]: v for k, v in data.streams.items() if k in need}
    tracks: dict[str, GpsTrack] = {}
    for name, v in (("smart", smart_vehicle), ("follower", follower_vehicle)):
        fix = data.gps.get(f"/v{v}/{GPS_TOPIC}")
        if fix is not None:
            tracks[name] = GpsTrack(name, fix[0], fix[1][:, 0], fix[1][:, 1], fix[1][:, 2])
    return FuseInput(
        source=str(path),
        smart_vehicle=smart_vehicle,
        follower_vehicle=follower_vehicle,
        smart_truth=traj[(smart_vehicle, "pose_ground_truth")],
        smart_raw=traj[(smart_vehicle, "pose_raw")],
        follower_truth=traj[(follower_vehicle, "pose_ground_truth")],
        follower_raw=traj[(follower_vehicle, "pose_raw")],
        gps=tracks,
        metadata=data.metadata,
    )


# --------------------------------------------------------------------------- stages


@dataclass(frozen=True)
class Windowed:
    smart_truth: Trajectory
    smart_raw: Trajectory
    follower_truth: Trajectory
    follower_raw: Trajectory
    t0_ns: int
    t1_ns: int


def _span(t: Trajectory) -> str:
    return f"{t.t_ns[0] * 1e-9:.3f}..{t.t_ns[-1] * 1e-9:.3f} s" if len(t) else "empty"


def window_streams(inp: FuseInput, start_s: float = 0.0, duration_s: float = 0.0) -> Windowed:
    """The four streams cut to the vehicles' common time span (then `start_s`, `duration_s` into it).

    InputError when the vehicles' recordings do not overlap in time."""
    st, sr, ft, fr = inp.smart_truth, inp.smart_raw, inp.follower_truth, inp.follower_raw
    for name, t in (("smart ground truth", st), ("smart raw", sr), ("follower ground truth", ft), ("follower raw", fr)):
        if len(t) < 2:
            raise InputError(f"{inp.source}: the {name} poses hold {len(t)} message(s); need a trajectory")
    lo = max(st.t_ns[0], sr.t_ns[0], ft.t_ns[0], fr.t_ns[0])
    hi = min(st.t_ns[-1], sr.t_ns[-1], ft.t_ns[-1], fr.t_ns[-1])
    if hi <= lo:
        raise InputError(
            f"{inp.source}: no overlap in time between the smart vehicle V{inp.smart_vehicle} ({_span(st)}) "
            f"and the follower V{inp.follower_vehicle} ({_span(ft)}); were both logs converted together?"
        )
    t0 = lo + round(start_s * 1e9)
    t1 = hi if duration_s <= 0 else min(hi, t0 + round(duration_s * 1e9))
    if t1 - t0 < 1_000_000_000:
        raise ConfigError(
            f"input.start_s / input.duration_s leave {(t1 - t0) * 1e-9:.3f} s of the {(hi - lo) * 1e-9:.1f} s overlap; "
            "need at least 1 s"
        )
    return Windowed(st.window(t0, t1), sr.window(t0, t1), ft.window(t0, t1), fr.window(t0, t1), int(t0), int(t1))


def seed_streams(seed: int, n: int = 4) -> list[np.random.Generator]:
    """Independent generators per stage (raw noise, perception, ...) from one seed: a stage's draws
    do not change when another stage's settings do."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n)]


def start_transform(follower_truth: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """map -> odom: the follower's true start pose (the paper: the map and the start are known)."""
    return follower_truth.p[0].copy(), follower_truth.q[0].copy()


def to_frame(traj: Trajectory, p_wl: np.ndarray, q_wl: np.ndarray, frame: str) -> Trajectory:
    """World poses re-expressed in the frame whose world pose is (p_wl, q_wl)."""
    pi, qi = geo.invert(p_wl, q_wl)
    return traj.transformed(pi, qi, frame=frame)


def map_to_odom_series(node2: Trajectory, node1_odom: Trajectory) -> Trajectory:
    """map -> odom at node 2's stamps: map_T_base(node 2) * odom_T_base(node 1)^-1 (node 1 interpolated)."""
    from toolkit.sim.pairing import interpolate_poses

    valid, p1, q1 = interpolate_poses(node1_odom, node2.t_ns)
    pi, qi = geo.invert(p1, q1)
    p, q = geo.compose(node2.p, node2.q, pi, qi)
    return Trajectory(node2.t_ns[valid], p[valid], q[valid], frame=WORLD_FRAME, child_frame=LOCAL_FRAME)


def error_series(name: str, est: Trajectory, truth: Trajectory) -> ErrorSeries:
    """Translation and yaw error of `est` against `truth` interpolated at its stamps (inside truth's span)."""
    from toolkit.sim.pairing import interpolate_poses

    valid, p, q = interpolate_poses(truth, est.t_ns)
    d = est.p[valid] - p[valid]
    yaw = geo.wrap_angle(est.yaw()[valid] - geo.yaw_from_quat(q[valid]))
    return ErrorSeries(name, est.t_ns[valid], np.linalg.norm(d, axis=1), yaw)


# --------------------------------------------------------------------------- EKF nodes


@dataclass(frozen=True)
class NodeRun:
    """One EKF node's output: the trajectory (world frame of the node), twist, per-sensor diagnostics."""

    trajectory: Trajectory
    twist: np.ndarray  # (N, 6) body-frame linear and angular velocity
    twist_cov: np.ndarray  # (N, 6, 6)
    diagnostics: dict[str, SensorDiagnostics]
    fused: dict[str, int]
    rejected: dict[str, int]


def node_params(node_cfg, world_frame: str, sensors: list[dict]) -> dict:
    """robot_localization parameters (ekf.yaml keys) of one node: its table plus the pose inputs.

    Each sensor dict: name ("pose0"), topic, config, relative, differential, rejection_threshold."""
    params: dict = {
        "frequency": node_cfg.frequency,
        "two_d_mode": node_cfg.two_d_mode,
        "process_noise_covariance": list(node_cfg.process_noise_covariance),
        "initial_estimate_covariance": list(node_cfg.initial_estimate_covariance),
        "map_frame": WORLD_FRAME,
        "odom_frame": LOCAL_FRAME,
        "base_link_frame": BODY_FRAME,
        "world_frame": world_frame,
        "mode": node_cfg.mode,
    }
    if node_cfg.sensor_timeout > 0:
        params["sensor_timeout"] = node_cfg.sensor_timeout
    for s in sensors:
        n = s["name"]
        params[n] = s["topic"]
        params[f"{n}_config"] = list(s["config"])
        params[f"{n}_relative"] = bool(s.get("relative", False))
        params[f"{n}_differential"] = bool(s.get("differential", False))
        params[f"{n}_rejection_threshold"] = float(s.get("rejection_threshold", np.inf))
    return params


def run_node(params: dict, inputs: dict[str, Trajectory], names: dict[str, str], static: tuple = ()) -> NodeRun:
    """Run one EKF node (toolkit.filter) over pose inputs keyed by sensor name ("pose0", ...).

    `names` maps the filter's sensor names to the diagnostics names of the result ("node2/perception")."""
    from toolkit.filter.api import ekf_config_from_params, run_ekf

    cfg = ekf_config_from_params(params, static_transforms=tuple(static))
    res = run_ekf(cfg, inputs)
    diags = {names.get(k, k): replace(d, name=names.get(k, k)) for k, d in res.diagnostics.items()}
    return NodeRun(
        trajectory=res.trajectory,
        twist=np.asarray(res.state[:, 6:12], dtype=np.float64),
        twist_cov=np.asarray(res.twist_cov, dtype=np.float64),
        diagnostics=diags,
        fused={names.get(k, k): v for k, v in res.fused.items()},
        rejected={names.get(k, k): v for k, v in res.rejected.items()},
    )


def _static_map_odom(p_wl: np.ndarray, q_wl: np.ndarray):
    from toolkit.filter.api import StaticTransform

    return StaticTransform(WORLD_FRAME, LOCAL_FRAME, tuple(map(float, p_wl)), tuple(map(float, q_wl)))


def run_node1(cfg: FuseConfig, noisy_local: Trajectory) -> NodeRun:
    """Node 1: the follower's noisy raw poses, in the local (start) frame -> odom_T_base_link."""
    n1 = cfg.node1
    sensors = [
        {
            "name": "pose0",
            "topic": "/follower/noisy_raw",
            "config": n1.pose0_config,
            "relative": n1.pose0_relative,
            "differential": n1.pose0_differential,
            "rejection_threshold": n1.pose0_rejection_threshold,
        }
    ]
    return run_node(node_params(n1, LOCAL_FRAME, sensors), {"pose0": noisy_local}, {"pose0": "node1/raw"})


def run_node2(
    cfg: FuseConfig,
    noisy_world: Trajectory,
    noisy_local: Trajectory,
    p_wl: np.ndarray,
    q_wl: np.ndarray,
    perceived: Trajectory | None,
    label: str = "node2",
) -> NodeRun:
    """Node 2 in the global frame: raw poses (relative / absolute / differential) + perceived poses
    (absolute). With `perceived` None it is the baseline."""
    n2 = cfg.node2
    mode = n2.raw_fusion
    raw_input = noisy_local if mode == "relative" else noisy_world
    sensors = [
        {
            "name": "pose0",
            "topic": "/follower/noisy_raw",
            "config": n2.pose0_config,
            "relative": mode == "relative",
            "differential": mode == "differential",
            "rejection_threshold": n2.pose0_rejection_threshold,
        }
    ]
    inputs = {"pose0": raw_input}
    names = {"pose0": f"{label}/raw"}
    if perceived is not None:
        sensors.append(
            {
                "name": "pose1",
                "topic": "/follower/perceived",
                "config": n2.pose1_config,
                "rejection_threshold": n2.pose1_rejection_threshold,
            }
        )
        inputs["pose1"] = perceived
        names["pose1"] = f"{label}/perception"
    static = (_static_map_odom(p_wl, q_wl),)
    return run_node(node_params(n2, WORLD_FRAME, sensors), inputs, names, static)


def _fused_stream(run: NodeRun, frame_transform: tuple[np.ndarray, np.ndarray] | None = None) -> Trajectory:
    """A node's trajectory as a result stream in the global frame, twist (body frame) in its meta."""
    tr = run.trajectory
    if frame_transform is not None:
        tr = tr.transformed(frame_transform[0], frame_transform[1], frame=WORLD_FRAME)
    return replace(tr, meta={**tr.meta, "twist": run.twist, "twist_cov": run.twist_cov})


def run_nodes(
    jobs: dict[str, Callable[[], NodeRun]], first: tuple[str, ...] = (), threads: int | None = None
) -> tuple[dict[str, NodeRun], dict[str, float]]:
    """Run independent EKF nodes (node 1, node 2, the baseline), concurrently where the compiled kernel
    releases the GIL; returns their results (in the order of `jobs`) and each one's own wall time. The jobs
    named in `first` start first (the longest ones: fewer threads than jobs finish sooner so). `threads`
    (default: filter_threads()) caps the concurrent jobs. Results do not depend on any of these."""
    from concurrent.futures import ThreadPoolExecutor

    def timed(fn: Callable[[], NodeRun]) -> tuple[NodeRun, float]:
        t = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t

    from toolkit.filter.api import filter_threads

    n = min(threads or filter_threads(), len(jobs))
    if n <= 1:
        done = {k: timed(fn) for k, fn in jobs.items()}
    else:
        start = [k for k in first if k in jobs] + [k for k in jobs if k not in first]
        with ThreadPoolExecutor(max_workers=n) as pool:
            futures = {k: pool.submit(timed, jobs[k]) for k in start}
        done = {k: futures[k].result() for k in jobs}
    return {k: v[0] for k, v in done.items()}, {k: v[1] for k, v in done.items()}


def warm_up() -> None:
    """Import and load (from numba's cache) everything a fuse run uses, on a tiny made-up problem: a fresh
    process's first run is otherwise ~1 s slower. Sweep workers do it while the input is being prepared."""
    from toolkit.evaluate.api import evaluate
    from toolkit.sim import decimate, noise, pairing, perception  # noqa: F401

    n = 400  # 2 s at 200 Hz along a straight line
    t = np.arange(n, dtype=np.int64) * 5_000_000
    p = np.zeros((n, 3))
    p[:, 0] = 0.05 * np.arange(n)
    q = np.zeros((n, 4))
    q[:, 3] = 1.0
    cov = np.tile(np.eye(6) * 0.01, (n, 1, 1))
    tr = Trajectory(t, p, q, cov=cov, frame=WORLD_FRAME, child_frame=BODY_FRAME)
    cfg = FuseConfig()
    run = run_node2(cfg, tr, tr, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), tr)
    evaluate(tr, run.trajectory, max_diff_s=cfg.evaluate.max_diff_s, distances_m=[5.0], relative=True)


# --------------------------------------------------------------------------- metrics


def evaluate_estimate(cfg: FuseConfig, truth: Trajectory, est: Trajectory) -> dict[str, float]:
    """The evaluator's flat metrics (toolkit.evaluate) of one estimate against the ground truth."""
    from toolkit.evaluate.api import evaluate

    try:
        ev = evaluate(
            truth,
            est,
            max_diff_s=cfg.evaluate.max_diff_s,
            interpolate=cfg.evaluate.interpolate,
            align=cfg.evaluate.align,
            distances_m=list(cfg.evaluate.distances_m),
            relative=cfg.evaluate.relative and truth.path_length() > 1.0,  # a standing vehicle has no RE
        )
    except InputError as err:
        if "align" in str(err) and cfg.evaluate.align != "none":
            raise ConfigError(
                f"evaluate.align = {cfg.evaluate.align}: {str(err).split(';')[0]} (the follower hardly moves in "
                "this window); set evaluate.align=none or choose a longer input.duration_s"
            ) from None
        raise
    return ev.flat()


# --------------------------------------------------------------------------- the whole run


def run_fuse(
    inp: FuseInput,
    config: FuseConfig,
    progress: Progress = _noop,
    metrics_only: bool = False,
    node_threads: int | None = None,
) -> FuseResult:
    """Every stage of the paper's pipeline on a prepared input (see the module docstring).

    `metrics_only` computes what the metrics need and nothing a recording alone needs (node 1, the error
    series, the GPS tracks): the metrics are the same, the result holds only the streams they come from.
    A sweep's cells that do not record run so. `node_threads` (default: filter_threads()) caps the EKF
    nodes run at once; the results do not depend on it."""
    if (inp.smart_vehicle, inp.follower_vehicle) != (config.input.smart_vehicle, config.input.follower_vehicle):
        raise ConfigError(
            f"input.smart_vehicle / input.follower_vehicle = V{config.input.smart_vehicle} / "
            f"V{config.input.follower_vehicle}, but the input was prepared for V{inp.smart_vehicle} / "
            f"V{inp.follower_vehicle}"
        )
    timings: dict[str, float] = {"load": inp.load_s}
    clock = [time.perf_counter()]

    def lap(stage: str) -> None:
        now = time.perf_counter()
        timings[stage] = now - clock[0]
        clock[0] = now

    progress("window")
    win = window_streams(inp, config.input.start_s, config.input.duration_s)
    rng_raw, rng_perc, _r2, _r3 = seed_streams(config.seed)
    lap("window")

    progress("raw_noise")
    from toolkit.sim.noise import add_raw_noise

    noisy = add_raw_noise(win.follower_raw, config.raw_noise, rng_raw)
    lap("raw_noise")

    perceived = None
    perc = None
    if config.perception.enabled:
        progress("perception")
        from toolkit.sim.perception import simulate_perception

        smart_world = win.smart_raw if config.perception.smart_pose == "raw" else None
        perc = simulate_perception(win.smart_truth, win.follower_truth, config.perception, rng_perc, smart_world)
        if len(perc.perceived) == 0:
            raise InputError(_no_perception_message(inp, config, perc))
        perceived = perc.perceived
        lap("perception")

    progress("decimate")
    from toolkit.sim.decimate import keep_every

    noisy_dec = keep_every(noisy, config.decimate.raw_keep_every)
    if perceived is not None:
        perceived = keep_every(perceived, config.decimate.perception_keep_every)
        if len(perceived) == 0:
            raise ConfigError(
                f"decimate.perception_keep_every = {config.decimate.perception_keep_every} keeps none of the "
                f"{len(perc.perceived)} perceived poses"
            )
    if len(noisy_dec) < 2:
        raise ConfigError(f"decimate.raw_keep_every = {config.decimate.raw_keep_every} leaves fewer than 2 raw poses")
    lap("decimate")

    p_wl, q_wl = start_transform(win.follower_truth)
    noisy_local = to_frame(noisy_dec, p_wl, q_wl, LOCAL_FRAME)

    progress("filter")
    jobs: dict[str, Callable[[], NodeRun]] = {}
    if not metrics_only:
        jobs["node1"] = lambda: run_node1(config, noisy_local)
    jobs["baseline"] = lambda: run_node2(config, noisy_dec, noisy_local, p_wl, q_wl, None, label="baseline")
    if perceived is not None:
        jobs["node2"] = lambda: run_node2(config, noisy_dec, noisy_local, p_wl, q_wl, perceived)
    runs, node_s = run_nodes(jobs, ("node2", "baseline"), node_threads)  # node 1 has the fewest inputs
    node1, base, node2 = runs.get("node1"), runs["baseline"], runs.get("node2")
    lap("filter")
    timings.update(node_s)
    timings.setdefault("node2", 0.0)
    if node2 is None:
        node2 = replace(base, diagnostics={})

    progress("evaluate")
    streams: dict[str, Trajectory] = {
        "smart/ground_truth": win.smart_truth,
        "smart/raw": win.smart_raw,
        "follower/ground_truth": win.follower_truth,
        "follower/raw": win.follower_raw,
        "follower/noisy_raw": noisy_dec,
    }
    if perceived is not None:
        streams["follower/perceived"] = perceived
    if node1 is not None:
        node1_world = _fused_stream(node1, (p_wl, q_wl))
        node1_world.meta["map_to_odom_p"] = p_wl
        node1_world.meta["map_to_odom_q"] = q_wl
        streams["follower/node1"] = node1_world
    streams["follower/node2"] = _fused_stream(node2)
    streams["follower/baseline"] = _fused_stream(base)

    truth = win.follower_truth
    errors = {
        name.split("/", 1)[1]: error_series(name.split("/", 1)[1], streams[name], truth)
        for name in ERROR_STREAMS
        if name in streams and not metrics_only
    }
    metrics: dict[str, float] = {}
    for prefix, name in (("fused", "follower/node2"), ("baseline", "follower/baseline")):
        for k, v in evaluate_estimate(config, truth, streams[name]).items():
            metrics[f"{prefix}_{k}"] = v
    metrics.update(_count_metrics(noisy_dec, perc, perceived, node2, base))
    diagnostics = {**(node1.diagnostics if node1 else {}), **node2.diagnostics, **base.diagnostics}
    gps = {} if metrics_only else {k: _window_track(g, win.t0_ns, win.t1_ns) for k, g in inp.gps.items()}
    lap("evaluate")
    metrics["duration_s"] = (win.t1_ns - win.t0_ns) * 1e-9
    origin = np.round(truth.p[0], 0)
    return FuseResult(
        streams=streams,
        errors=errors,
        diagnostics=diagnostics,
        gps=gps,
        metrics=metrics,
        timings_s=timings,
        config=config_to_dict(config),
        origin_enu_m=origin,
    )


def _window_track(g: GpsTrack, t0: int, t1: int) -> GpsTrack:
    m = (g.t_ns >= t0) & (g.t_ns <= t1)
    return GpsTrack(g.name, g.t_ns[m], g.lat_deg[m], g.lon_deg[m], g.alt_m[m])


def _count_metrics(noisy, perc, perceived, node2: NodeRun, base: NodeRun) -> dict[str, float]:
    out = {"raw_count": float(len(noisy))}
    if perc is None:
        return out
    out.update(
        perception_candidates=float(perc.n_candidates),
        perception_unpaired=float(perc.n_unpaired),
        perception_out_of_range=float(perc.n_out_of_range),
        perception_out_of_fov=float(perc.n_out_of_fov),
        perception_outliers=float(perc.outlier.sum()),
        perceived_count=float(len(perceived)),
        perceived_fused=float(node2.fused.get("node2/perception", 0)),
        perceived_gated=float(node2.rejected.get("node2/perception", 0)),
        raw_gated=float(node2.rejected.get("node2/raw", 0)),
        baseline_raw_gated=float(base.rejected.get("baseline/raw", 0)),
    )
    return out


def _no_perception_message(inp: FuseInput, cfg: FuseConfig, perc) -> str:
    p = cfg.perception
    why = []
    if perc.n_unpaired:
        why.append(f"{perc.n_unpaired} without a smart-vehicle pose within {p.max_dt_s:g} s")
    if perc.n_out_of_range:
        why.append(f"{perc.n_out_of_range} farther than perception.max_range_m = {p.max_range_m:g} m")
    if perc.n_out_of_fov:
        why.append(f"{perc.n_out_of_fov} with the leader outside perception.fov_deg = {p.fov_deg:g}")
    return (
        f"{inp.source}: the follower V{inp.follower_vehicle} is never within perception of the smart vehicle "
        f"V{inp.smart_vehicle} (of {perc.n_candidates} follower poses: {'; '.join(why) or 'none usable'}); "
        "check the vehicles, the time window and the perception limits"
    )


# --------------------------------------------------------------------------- outputs


def config_path_for(output: Path) -> Path:
    """The resolved configuration written next to an output: `out.rrd` -> `out.config.toml`."""
    output = Path(output)
    return output.with_name(f"{output.stem}.config.toml")


def write_outputs(
    result: FuseResult,
    config: FuseConfig,
    rrd: Path | None = None,
    mcap: Path | None = None,
    force: bool = False,
    progress: Progress = _noop,
) -> list[Path]:
    """Write the .rrd and MCAP recordings (at the same time: the .rrd in a forked child process where that is
    safe, see `_can_fork_writer`, else in threads) and the resolved configuration next to each; returns the
    paths written.

    Each file is written atomically; when one recording fails, the other one of this call is removed too,
    so a failed run leaves no output behind."""
    from concurrent.futures import ThreadPoolExecutor

    from toolkit.config import write_config_toml
    from toolkit.io.atomic import check_writable

    outputs = [Path(p) for p in (rrd, mcap) if p is not None]
    configs = list(dict.fromkeys(config_path_for(p) for p in outputs))
    for p in [*outputs, *configs]:
        check_writable(p, force)

    def do_rrd() -> None:
        from toolkit.record.rrd import RrdOptions, write_rrd

        t = time.perf_counter()
        opts = RrdOptions(
            covariance_rate_hz=config.record.covariance_rate_hz, covariance_sigma=config.record.covariance_sigma
        )
        write_rrd(rrd, result, force=force, options=opts)
        result.timings_s["record_rrd"] = time.perf_counter() - t

    def do_mcap() -> None:
        from toolkit.record.mcap_out import write_fuse_mcap

        t = time.perf_counter()
        write_fuse_mcap(mcap, result, force=force)
        result.timings_s["record_mcap"] = time.perf_counter() - t

    jobs = [(fn, Path(p)) for fn, p in ((do_rrd, rrd), (do_mcap, mcap)) if p is not None]
    if not jobs:
        return []
    progress("record")
    t0 = time.perf_counter()
    if len(jobs) == 2 and _can_fork_writer():
        # the two writers hold the GIL most of the time (rerun's Python layer and imports; numpy copies):
        # threads would take turns; a forked child writes the .rrd on the other core while this process
        # writes the MCAP
        errors = _run_forked_and_here(do_rrd, do_mcap, result)
        futures = [(e, p) for e, (_fn, p) in zip(errors, jobs, strict=True)]
    else:
        with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
            done = [(pool.submit(fn), p) for fn, p in jobs]
        futures = [(f.exception(), p) for f, p in done]
    errors = [e for e, _p in futures if e is not None]
    if errors:
        for e, p in futures:
            if e is None and p.exists():
                p.unlink()  # its sibling failed: leave nothing of this run behind
        raise errors[0]
    for p in configs:
        write_config_toml(p, config, force=force)
    result.timings_s["record"] = time.perf_counter() - t0
    return [*outputs, *configs]


def _can_fork_writer() -> bool:
    """A forked .rrd writer is safe here: POSIX fork, 2+ cores, rerun not loaded in this process yet, no other
    Python thread, and no native thread of a runtime that names its threads (tokio, jemalloc, ...: a child
    forked beside running threads can inherit their locks held; OpenBLAS's unnamed workers have fork
    handlers). `toolkit fuse` passes at this point; a host process that recorded before (a test runner) gets
    the threaded writers. $TOOLKIT_RECORD_FORK=0 turns it off."""
    import sys
    import threading

    if not hasattr(os, "fork") or (os.cpu_count() or 1) < 2 or os.environ.get("TOOLKIT_RECORD_FORK", "1") == "0":
        return False
    if "rerun" in sys.modules or threading.active_count() > 1:
        return False
    try:
        tasks = Path("/proc/self/task")
        names = {(tasks / t / "comm").read_text().strip() for t in os.listdir(tasks)}
        return len(names) == 1  # every thread still carries the process's name
    except OSError:
        return False


def _run_forked_and_here(
    in_child: Callable[[], None], here: Callable[[], None], result: FuseResult
) -> list[BaseException | None]:
    """Run `in_child` in a forked child process and `here` in this one at the same time; returns each one's
    exception (None on success). The child reports its outcome and its `record_*` timings through a pipe."""
    import pickle
    import sys

    from toolkit.errors import ToolkitError

    sys.stdout.flush()
    sys.stderr.flush()
    r_fd, w_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: write, report, leave without running the parent's exit handlers
        code = 0
        try:
            os.close(r_fd)
            try:
                in_child()
                msg: tuple = (None, {k: v for k, v in result.timings_s.items() if k.startswith("record_")})
            except BaseException as err:  # handed to the parent, which raises it
                try:
                    pickle.loads(pickle.dumps(err))  # the parent must be able to rebuild it
                    msg = (err, {})
                except Exception:
                    msg = (ToolkitError(f"{type(err).__name__}: {err}"), {})
            with os.fdopen(w_fd, "wb") as fh:
                pickle.dump(msg, fh)
        except BaseException:  # whatever happens, the child must not return into the caller
            code = 1
        finally:
            os._exit(code)
    os.close(w_fd)
    here_err: BaseException | None = None
    try:
        here()
    except BaseException as err:  # raised by the caller once the child is done
        here_err = err
    with os.fdopen(r_fd, "rb") as fh:
        raw = fh.read()
    _, status = os.waitpid(pid, 0)
    try:
        child_err, timings = pickle.loads(raw)
        result.timings_s.update(timings)
    except Exception:
        child_err = ToolkitError(f"the .rrd writer process ended without a report (status {status})")
    return [child_err, here_err]
