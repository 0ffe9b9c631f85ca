"""The toolkit's own cache of fuse inputs: the embedded default scenario and converted Ford bags as MCAPs,
and the decoded streams kept beside them (a pickle: ~0.02 s to load instead of ~0.25 s)."""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
import tempfile
from pathlib import Path

from toolkit.fuse.load import FuseInput, load_fuse_input
from toolkit.fuse.progress import Progress, no_progress
from toolkit.io.atomic import atomic_output
from toolkit.model import GpsTrack
from toolkit.sources import ROOT, source_hash
from toolkit.trajectory import Trajectory


def cache_dir() -> Path:
    """Where the embedded default scenario's MCAP is cached ($TOOLKIT_CACHE_DIR or outputs/.cache)."""
    return Path(os.environ.get("TOOLKIT_CACHE_DIR", "outputs/.cache"))


def generator_version() -> str:
    """A short hash of the scenario generator's and converter's sources: a cached default scenario made
    by other code is not reused."""
    io = ROOT / "io"
    writers = [io / "convert.py", io / "frames.py", io / "clock.py", io / "bag1_write.py", io / "mcap_writer.py"]
    return source_hash([*sorted((ROOT / "ford").glob("*.py")), *writers, *sorted((ROOT / "ros").glob("*.py"))], 10)


SCENARIO_LIDAR_FORM = "packets"  # convert --lidar of the cached LiDAR scenario (README: why packets, not points)


def scenario_name(
    duration_s: float, seed: int, lidar: tuple[str, ...] = (), distractors: float = 1.0, lidar_vehicle: int = 2
) -> str:
    """The cached scenario's file stem: `default-s<seed>-d<duration>` without LiDAR (as it always was), else
    `lidar-v<vehicle>-<form>-<sensors>-x<distractor density>-s<seed>-d<duration>` (each LiDAR variant its own
    file; only that vehicle, the follower, carries the LiDARs; form: how convert kept them, SCENARIO_LIDAR_FORM)."""
    base = f"s{seed}-d{duration_s:g}"
    if not lidar:
        return f"default-{base}"
    return f"lidar-v{lidar_vehicle}-{SCENARIO_LIDAR_FORM}-{'+'.join(lidar)}-x{distractors:g}-{base}"


def default_scenario_mcap(
    duration_s: float = 300.0,
    seed: int = 0,
    progress: Progress = no_progress,
    lidar: tuple[str, ...] = (),
    distractors: float = 1.0,
    lidar_vehicle: int = 2,
) -> Path:
    """The embedded scenario as an MCAP: `synth` (seeded) -> `convert`, cached after the first run (keyed by
    seed, duration, the LiDARs and distractor density, and the generator's source, so a changed generator
    regenerates it). With `lidar` (colours, toolkit.ford.lidar_rig) the bag of `lidar_vehicle` (the follower: the
    only one whose LiDAR fuse reads) carries those roof LiDARs and the MCAP their raw packets (convert --lidar
    packets: a quarter of the point clouds' bytes, decoded when read) and /tf_static; the other vehicle's bag is as
    without LiDAR. Without, it is the default scenario."""
    name = scenario_name(duration_s, seed, tuple(lidar), distractors, lidar_vehicle)
    out = cache_dir() / f"{name}-{generator_version()}.mcap"
    if out.is_file():
        return out
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags  # lazy: the generator and converter, only on a cache miss

    out.parent.mkdir(parents=True, exist_ok=True)
    progress("generate")
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".synth-") as tmp:
        extra = {"lidar": tuple(lidar), "distractors": distractors, "lidar_vehicles": (lidar_vehicle,)} if lidar else {}
        res = write_ford_bags(Path(tmp), duration_s=duration_s, seed=seed, force=True, **extra)
        progress("convert")
        lidar_form = SCENARIO_LIDAR_FORM if lidar else "points"  # (no LiDAR topics: the same either way)
        convert(sorted(res.bags.values()), out, ConvertOptions(force=True, lidar=lidar_form))
    return out


def converted_bags_mcap(bags: list[Path], progress: Progress = no_progress) -> Path:
    """Ford bags converted to an MCAP in the cache (keyed by the bags' names, sizes and mtimes)."""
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


def loader_version() -> str:
    """A short hash of the sources that decode an MCAP into a FuseInput (and define what it holds)."""
    defining = (FuseInput, Trajectory, GpsTrack)  # found by module: the hash follows a moved file
    decode = [Path(sys.modules[obj.__module__].__file__).resolve() for obj in defining] + [Path(__file__).resolve()]
    readers = [*sorted((ROOT / "io").glob("*.py")), *sorted((ROOT / "ros").glob("*.py"))]
    return source_hash([*dict.fromkeys(decode), *readers], 10)


def load_cached(path: Path, smart_vehicle: int, follower_vehicle: int) -> FuseInput:
    """load_fuse_input, with the decoded arrays kept beside an MCAP of the toolkit's own cache (the default
    scenario, converted bags): loading them takes ~0.02 s instead of ~0.25 s. A user's MCAP is read as is."""
    path = Path(path)
    try:
        ours = path.resolve().parent == cache_dir().resolve()
    except OSError:
        ours = False
    if not ours:
        return load_fuse_input(path, smart_vehicle, follower_vehicle)
    st = path.stat()
    key = f"{st.st_size}-{st.st_mtime_ns}-v{smart_vehicle}-v{follower_vehicle}-{loader_version()}"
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
