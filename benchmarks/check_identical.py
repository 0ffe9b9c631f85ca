"""Hash every output of the toolkit's commands on fixed inputs, to prove a refactoring changed no output bit.

Runs synth (with and without LiDAR), convert (ros2, ros1 + ned, lz4 bags with topic filters, LiDAR points and
packets), detect, fuse (converted MCAP with both recordings, Ford bags, LiDAR perception, the smoother), localize
(timer and per-message modes), evaluate (--json, --out) and info, each as
`python -m toolkit ...` in a subprocess with PYTHONPATH=<tree>, a private TOOLKIT_CACHE_DIR and a temp cwd,
so the same script runs against any checkout. Hashes:
  - stdout of every command (wall times, speeds and other run-dependent figures masked), its exit code;
  - .bag / .toml / .json / .yaml / .png / .txt: the file bytes;
  - .mcap: every record's fields, except the file offsets of summary records and the `timing_s.*` / `*_wall_s`
    metadata values (fuse's stage timings), which vary from run to run; chunk data (compressed bytes) is included;
  - .rrd: the decoded content of every chunk (entity path, static flag, every column's values, rows sorted),
    excluding rerun's row ids, wall-clock `log_time`/`log_tick` columns, recording ids, chunk ids, the
    wall-clock RecordingInfo:start_time, and the blueprint's random view/container UUIDs.

    python benchmarks/check_identical.py --tree /work/base --out /work/baseline_hashes.json
    python benchmarks/check_identical.py --compare /work/baseline_hashes.json      # this checkout vs the baseline
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
DEFAULT_TREE = HERE.parent

# run-dependent figures in command output: (pattern, replacement)
MASKS: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"wall time [\d.,]+ s"), "wall time <t> s"),
    (re.compile(r"filter stages [\d.,]+ s"), "filter stages <t> s"),
    (re.compile(r"[\d.,]+x real time"), "<n>x real time"),
    (re.compile(r"in [\d.,]+ s \([\d.,]+ msg/s\)"), "in <t> s (<n> msg/s)"),
    (re.compile(r"in [\d.,]+ s wall"), "in <t> s wall"),
    (re.compile(r"of data in [\d.,]+ s"), "of data in <t> s"),
    (re.compile(r"smoother [\d.,]+ s"), "smoother <t> s"),
    (re.compile(r"recording_id:\s*\S+"), "recording_id: <id>"),
    (re.compile(r"(timing_s\.\w+):\s*\S+"), r"\1: <t>"),
    (re.compile(r"^(\s*size:\s*).*$", re.M), r"\1<size>"),
    (re.compile(r"^.*compiling the filter kernels.*\n?", re.M), ""),
]
# the "| stage | s |" table of fuse's stage timings in the recording's metrics document
STAGE_TABLE = re.compile(r"(\| stage \| s \|\n\|---\|---\|\n)((?:\|[^|\n]*\|[^|\n]*\|\n?)*)")
UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}", re.I)


def mask(text: str) -> str:
    """Command output with wall times, speeds, sizes and ids replaced by placeholders."""
    for pattern, repl in MASKS:
        text = pattern.sub(repl, text)
    return text


def sha(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def file_digest(path: Path) -> str:
    """Hash of one output file, by its kind (see the module docstring)."""
    if path.suffix == ".mcap":
        return mcap_digest(path)
    if path.suffix == ".rrd":
        return rrd_digest(path)
    return sha(path.read_bytes())


# --- MCAP --------------------------------------------------------------------------------------------------
# file positions in summary records (they move when a metadata value before them changes length)
_POSITIONS = {
    "ChunkIndex": {"chunk_start_offset", "message_index_offsets", "message_index_length"},
    "MetadataIndex": {"offset", "length"},
    "AttachmentIndex": {"offset", "length"},
    "SummaryOffset": {"group_start"},
    "Footer": {"summary_start", "summary_offset_start", "summary_crc"},
    "DataEnd": {"data_section_crc"},
}


def _mcap_fields(record: Any) -> dict[str, Any]:
    name = type(record).__name__
    fields = {k: v for k, v in vars(record).items() if k not in _POSITIONS.get(name, ())}
    if name == "Metadata":
        fields["metadata"] = {
            k: ("<t>" if k.startswith("timing_s.") or k.endswith("_wall_s") else v) for k, v in record.metadata.items()
        }
    return fields


def _canon(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return sha(bytes(value))
    if isinstance(value, dict):
        return {str(k): _canon(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canon(v) for v in value]
    return value


def mcap_digest(path: Path) -> str:
    """Every record (chunks included as written), minus summary offsets and stage-timing metadata values."""
    from mcap.stream_reader import StreamReader

    h = hashlib.sha256()
    with path.open("rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            h.update(type(record).__name__.encode())
            h.update(json.dumps(_canon(_mcap_fields(record)), sort_keys=True).encode())
    return h.hexdigest()


# --- Rerun .rrd --------------------------------------------------------------------------------------------
_DROP_COLUMNS = {"rerun.controls.RowId", "log_time", "log_tick"}


def _is_wall_clock_ns(v: Any) -> bool:
    now = time.time_ns()
    return isinstance(v, int) and abs(v - now) < 30 * 86400 * 10**9


def _mask_stage_table(match: re.Match[str]) -> str:
    rows = re.sub(r"^(\|[^|\n]*\|)[^|\n]*\|", r"\1 <t> |", match.group(2), flags=re.M)
    return match.group(1) + rows


def _scrub(value: Any, blueprint: bool) -> Any:
    """A decoded cell with stage timings and (in a blueprint) the random view/container UUIDs replaced."""
    if isinstance(value, str):
        value = STAGE_TABLE.sub(_mask_stage_table, value)
        return UUID.sub("<uuid>", value) if blueprint else value
    if isinstance(value, (bytes, bytearray)):
        return _scrub(bytes(value).decode("latin-1"), blueprint)
    if isinstance(value, dict):
        return {k: _scrub(v, blueprint) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if blueprint and len(value) == 16 and all(isinstance(x, int) and 0 <= x < 256 for x in value):
            return "<uuid>"  # a blueprint's uuid as 16 bytes
        return [_scrub(v, blueprint) for v in value]
    return value


def _store_digest(chunks: list[Any], blueprint: bool) -> str:
    """Per (entity, static, columns): the sorted multiset of rows, so chunk boundaries and order do not matter."""
    groups: dict[tuple[str, bool, tuple[str, ...]], list[str]] = {}
    for chunk in chunks:
        rb = chunk.to_record_batch()
        names = tuple(n for n in rb.schema.names if n not in _DROP_COLUMNS)
        cols = []
        for n in names:
            values = rb.column(n).to_pylist()
            if n == "RecordingInfo:start_time":
                values = [["<wall>" if _is_wall_clock_ns(x) else x for x in (v or [])] for v in values]
            cols.append(values)
        entity = UUID.sub("<uuid>", chunk.entity_path) if blueprint else chunk.entity_path
        key = (entity, bool(chunk.is_static), names)
        rows = groups.setdefault(key, [])
        for i in range(rb.num_rows):
            rows.append(repr(_scrub([c[i] for c in cols], blueprint)))
    h = hashlib.sha256()
    for key in sorted(groups):
        h.update(repr(key).encode())
        for row in sorted(groups[key]):
            h.update(row.encode())
            h.update(b"\n")
    return h.hexdigest()


def rrd_parts(path: Path) -> dict[str, str]:
    """Content hashes of the recording stores and the blueprint stores of one .rrd."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    parts: dict[str, str] = {}
    for kind, stores in (("recording", reader.recordings()), ("blueprint", reader.blueprints())):
        for i, store in enumerate(stores):
            parts[f"{kind}{i}:{store.application_id}"] = _store_digest(
                reader.stream(store=store).to_chunks(), kind == "blueprint"
            )
    return parts


def rrd_digest(path: Path) -> str:
    return sha(json.dumps(rrd_parts(path), sort_keys=True))


# --- the runs ----------------------------------------------------------------------------------------------
EKF_YAML = """ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    sensor_timeout: 0.1
    world_frame: map
    map_frame: map
    base_link_frame: body
    pose0: /v2/pose_raw
    pose0_config: [true, true, true, false, false, true, false, false, false, false, false, false, false, false, false]
    imu0: /v2/imu
    imu0_config: [false, false, false, true, true, false, false, false, false, false, false, true, true, true, false]
    imu0_remove_gravitational_acceleration: true
    print_diagnostics: true
"""
IMU_TF = "-0.1 0.02 -0.4 0 0 0 body imu"
V2 = "sc/2017-07-24-V2-Log1.bag"
BAGS = ["sc/2017-07-24-V1-Log1.bag", V2]
LIDAR_BAGS = ["li/2017-07-24-V1-Log1.bag", "li/2017-07-24-V2-Log1.bag"]

# (name, toolkit arguments, output files or folders written)
STEPS: list[tuple[str, list[str], list[str]]] = [
    ("synth", ["synth", "sc", "--duration", "40", "--seed", "3"], BAGS),
    (
        "synth_lz4",
        ["synth", "lz4", "--duration", "8", "--seed", "5", "--log", "2", "--compression", "lz4"],
        ["lz4/2017-07-24-V1-Log2.bag", "lz4/2017-07-24-V2-Log2.bag"],
    ),
    ("convert_ros2", ["convert", *BAGS, "-o", "ros2.mcap"], ["ros2.mcap"]),
    ("convert_ros1_ned", ["convert", *BAGS, "-o", "ros1.mcap", "--encoding", "ros1", "--frame", "ned"], ["ros1.mcap"]),
    (
        "convert_lz4_topics",
        [
            "convert",
            "lz4/2017-07-24-V1-Log2.bag",
            "lz4/2017-07-24-V2-Log2.bag",
            "-o",
            "lz4.mcap",
            "--topics",
            "/pose_*,/imu",
            "--exclude",
            "/pose_localized",
        ],
        ["lz4.mcap"],
    ),
    (
        "fuse_mcap",
        ["fuse", "ros2.mcap", "--record", "fuse.rrd", "--mcap", "fuse.mcap"],
        ["fuse.rrd", "fuse.mcap", "fuse.config.toml"],
    ),
    (
        "fuse_bags",
        ["fuse", *BAGS, "--seed", "7", "--set", "perception.sigma_m=0.6", "--mcap", "fuse_bags.mcap"],
        ["fuse_bags.mcap", "fuse_bags.config.toml", "cache/*.mcap"],
    ),
    (
        "localize_timer",
        ["localize", "ros2.mcap", "--params", "ekf.yaml", "-o", "loc.mcap", "--tf", IMU_TF],
        ["loc.mcap"],
    ),
    (
        "localize_per_message_ros1",
        ["localize", "ros1.mcap", "--params", "ekf.yaml", "-o", "loc1.mcap", "--mode", "per_message", "--tf", IMU_TF],
        ["loc1.mcap"],
    ),
    (
        "evaluate_json",
        [
            "evaluate",
            "--gt",
            "fuse.mcap:/follower/ground_truth",
            "--est",
            "fuse.mcap:/follower/node2",
            "--align",
            "posyaw",
            "--json",
        ],
        [],
    ),
    (
        "evaluate_out_rrd",
        [
            "evaluate",
            "--gt",
            "ros2.mcap:/v2/pose_ground_truth",
            "--est",
            "fuse.rrd:/follower/node2",
            "--interpolate",
            "--align",
            "posyaw",
            "--out",
            "ev",
        ],
        ["ev"],
    ),
    (
        "evaluate_bag_tf",
        ["evaluate", "--gt", f"{V2}:/tf:map->body", "--est", f"{V2}:/pose_raw", "--align", "none", "--json"],
        [],
    ),
    (
        "evaluate_odometry",
        [
            "evaluate",
            "--gt",
            "ros2.mcap:/v2/pose_ground_truth",
            "--est",
            "loc.mcap:/odometry/filtered",
            "--align",
            "se3",
            "--json",
        ],
        [],
    ),
    ("synth_lidar", ["synth", "li", "--duration", "10", "--seed", "2", "--lidar", "red,blue"], ["li"]),
    ("convert_lidar_points", ["convert", *LIDAR_BAGS, "-o", "li.mcap"], ["li.mcap"]),
    ("convert_lidar_packets", ["convert", *LIDAR_BAGS, "-o", "lip.mcap", "--lidar", "packets"], ["lip.mcap"]),
    ("detect", ["detect", "li.mcap", "-o", "det.mcap", "--json", "det.json"], ["det.mcap", "det.json"]),
    (
        "fuse_lidar",
        ["fuse", "li.mcap", "--set", "perception.source=lidar", "--record", "lif.rrd", "--mcap", "lif.mcap"],
        ["lif.rrd", "lif.mcap", "lif.config.toml"],
    ),
    (
        "fuse_smoother",
        ["fuse", "ros2.mcap", "--set", "smoother.enabled=true", "--mcap", "sm.mcap"],
        ["sm.mcap", "sm.config.toml"],
    ),
    ("info_bag", ["info", V2], []),
    ("info_mcap", ["info", "ros2.mcap"], []),
    ("info_mcap_ros1", ["info", "ros1.mcap"], []),
    ("info_fuse_mcap", ["info", "fuse.mcap"], []),
    ("info_rrd", ["info", "fuse.rrd"], []),
    ("info_loc", ["info", "loc.mcap"], []),
    ("info_lidar", ["info", "li.mcap"], []),
]


@dataclass
class Run:
    tree: Path
    work: Path
    hashes: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


def run_steps(tree: Path, work: Path, verbose: bool = True) -> Run:
    """Run every step in `work` with the toolkit of `tree`; hash stdout, exit codes and outputs."""
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(tree),
        TOOLKIT_CACHE_DIR=str(work / "cache"),
        COLUMNS="120",
        NO_COLOR="1",
        TERM="dumb",
        MPLBACKEND="Agg",
    )
    (work / "ekf.yaml").write_text(EKF_YAML)
    run = Run(tree=tree, work=work)
    for name, args, outputs in STEPS:
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "toolkit", *args], cwd=work, env=env, capture_output=True, text=True, check=False
        )
        run.seconds[name] = time.perf_counter() - t0
        (work / f"{name}.stdout").write_text(proc.stdout)
        (work / f"{name}.stderr").write_text(proc.stderr)
        run.hashes[f"{name}/exit"] = str(proc.returncode)
        run.hashes[f"{name}/stdout"] = sha(mask(proc.stdout))
        run.hashes[f"{name}/stderr"] = sha(mask(proc.stderr))
        for out in outputs:
            p = work / out
            if "*" in out:
                files = sorted(work.glob(out))
            else:
                files = sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p]
            if not files:
                run.hashes[f"{name}:{out}"] = "missing"
            for f in files:
                rel = out if "*" in out else f.relative_to(work).as_posix()
                run.hashes[f"{name}:{rel}"] = file_digest(f) if f.exists() else "missing"
                if f.suffix == ".rrd" and f.exists():
                    for part, digest in rrd_parts(f).items():
                        run.hashes[f"{name}:{rel}#{part}"] = digest
        if verbose:
            status = "ok" if proc.returncode == 0 else f"exit {proc.returncode}"
            print(f"  {name:28s} {run.seconds[name]:6.1f} s  {status}", file=sys.stderr)
            if proc.returncode != 0:
                print("    " + proc.stderr.strip().replace("\n", "\n    ")[-2000:], file=sys.stderr)
    return run


def git_commit(tree: Path) -> str:
    proc = subprocess.run(["git", "-C", str(tree), "rev-parse", "HEAD"], capture_output=True, text=True, check=False)
    dirty = subprocess.run(
        ["git", "-C", str(tree), "status", "--porcelain", "--", "toolkit"], capture_output=True, text=True
    )
    return proc.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def compare(hashes: dict[str, str], base: dict[str, str]) -> list[str]:
    """Lines naming every key that differs, is missing or is new."""
    lines = []
    for key in sorted(set(hashes) | set(base)):
        a, b = base.get(key), hashes.get(key)
        if a != b:
            lines.append(f"DIFF {key}: base {a} now {b}")
    return lines


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--tree", type=Path, default=DEFAULT_TREE, help="checkout whose toolkit is run (default: this repo)"
    )
    ap.add_argument("--out", type=Path, help="write the hashes here as JSON (and FILE.txt beside it as text)")
    ap.add_argument("--compare", type=Path, help="baseline JSON to compare against; exit 1 on any difference")
    ap.add_argument("--keep", type=Path, help="run in this folder and keep every output (default: a temp folder)")
    args = ap.parse_args()
    tree = args.tree.resolve()
    if not (tree / "toolkit" / "__init__.py").is_file():
        print(f"error: {tree} has no toolkit/ package", file=sys.stderr)
        return 2
    if args.keep:
        work = args.keep.resolve()
        if work.exists():
            shutil.rmtree(work)
        work.mkdir(parents=True)
    else:
        work = Path(tempfile.mkdtemp(prefix="check_identical_"))
    print(f"check_identical: tree {tree} ({git_commit(tree)}), work {work}", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        run = run_steps(tree, work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    total = time.perf_counter() - t0
    print(f"check_identical: {len(run.hashes)} hashes in {total:.1f} s", file=sys.stderr)
    doc = {"tree": str(tree), "commit": git_commit(tree), "hashes": run.hashes}
    text = "".join(f"{v}  {k}\n" for k, v in run.hashes.items())
    if args.out:
        write_atomic(args.out.with_suffix(".txt"), text)
        write_atomic(args.out, json.dumps(doc, indent=1) + "\n")
    if not args.out and not args.compare:
        sys.stdout.write(text)
    if args.compare:
        base = json.loads(args.compare.read_text())
        diffs = compare(run.hashes, base["hashes"])
        for line in diffs:
            print(line)
        n = len(base["hashes"])
        if diffs:
            print(f"NOT IDENTICAL: {len(diffs)} of {n} hashes differ from {args.compare} ({base.get('commit')})")
            return 1
        print(f"IDENTICAL: all {n} hashes match {args.compare} ({base.get('commit')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
