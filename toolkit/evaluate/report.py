"""Present an Evaluation: a terminal table, rpg-compatible YAML files, JSON.

`write_outputs(ev, DIR)` writes, each file atomically:
- `absolute_err_statistics_<align>_<frames>.yaml` with rpg's keys `trans`, `rot`, `scale` (each
  {rmse, mean, median, std, min, max, num_samples}) plus `yaw`, `roll`, `pitch`, `x`, `y`, `z`;
- `relative_error_statistics_<len>.yaml` per length (`<len>` as rpg: "{:3.1f}" with '.' -> '_')
  with rpg's keys `trans`, `trans_perc`, `yaw`, `rot`, `gravity` plus `rot_deg_per_m`;
- `evaluation.json`: `Evaluation.to_dict()` (NaN written as null).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import yaml

from toolkit.evaluate.api import Evaluation
from toolkit.io.atomic import check_writable, write_text

# the statistics of each YAML file: rpg's keys, then the ones rpg does not have
ABSOLUTE_KEYS = ("trans", "rot", "scale", "yaw", "roll", "pitch", "x", "y", "z")
RELATIVE_KEYS = ("trans", "trans_perc", "yaw", "rot", "gravity", "rot_deg_per_m")


def strict_json(obj: object) -> object:
    """NaN/inf -> None, so the JSON is strict."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict_json(v) for v in obj]
    return obj


def to_json(ev: Evaluation, indent: int | None = None) -> str:
    return json.dumps(strict_json(ev.to_dict()), indent=indent, allow_nan=False)


def rpg_absolute_name(ev: Evaluation) -> str:
    return f"absolute_err_statistics_{ev.alignment.method}_{ev.alignment.requested_frames}.yaml"


def rpg_relative_name(length_m: float) -> str:
    return "relative_error_statistics_" + f"{length_m:3.1f}".replace(".", "_") + ".yaml"


def output_names(ev: Evaluation) -> list[str]:
    return [rpg_absolute_name(ev)] + [rpg_relative_name(r.length_m) for r in ev.relative] + ["evaluation.json"]


def check_outputs(out_dir: Path, names: list[str], force: bool) -> None:
    """Fail before any work if an output exists and `force` is off."""
    for n in names:
        check_writable(out_dir / n, force)


def write_outputs(ev: Evaluation, out_dir: str | Path, *, force: bool = False) -> list[Path]:
    """rpg YAML statistics and evaluation.json under `out_dir` (created); returns the paths."""
    out = Path(out_dir)
    check_outputs(out, output_names(ev), force)
    docs = [(rpg_absolute_name(ev), ev.ate.stats, ABSOLUTE_KEYS)]
    docs += [(rpg_relative_name(r.length_m), r.stats, RELATIVE_KEYS) for r in ev.relative]
    written = []
    for name, stats, keys in docs:
        doc = {k: strict_json(stats[k].to_dict()) for k in keys}
        write_text(out / name, yaml.safe_dump(doc, default_flow_style=False), force)
        written.append(out / name)
    p = out / "evaluation.json"
    write_text(p, to_json(ev, indent=2) + "\n", force)
    return [*written, p]


def _f(x: float, nd: int = 4) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.{nd}f}"


def format_table(ev: Evaluation) -> str:
    """Human-readable summary for the terminal."""
    asc, al = ev.association, ev.alignment
    lines = [
        f"matched {asc.n_matched} of {asc.n_est} estimate poses to {asc.n_gt} ground-truth poses"
        + (" (ground truth interpolated)" if asc.interpolated else f" (max diff {asc.max_diff_s:g} s)"),
        f"alignment {al.method} on {al.num_frames} poses: scale {al.scale:.6f}, yaw {al.yaw_deg:.3f} deg, "
        f"t ({al.translation[0]:.3f}, {al.translation[1]:.3f}, {al.translation[2]:.3f}) m",
        "",
        f"{'ATE':<22}{'rmse':>10}{'mean':>10}{'median':>10}{'std':>10}{'min':>10}{'max':>10}",
    ]
    labels = [
        ("trans", "translation (m)"),
        ("rot", "rotation (deg)"),
        ("yaw", "yaw (deg)"),
        ("roll", "roll (deg)"),
        ("pitch", "pitch (deg)"),
        ("x", "x (m)"),
        ("y", "y (m)"),
        ("z", "z (m)"),
    ]
    for k, label in labels:
        s = ev.ate.stats[k]
        lines.append(
            f"{label:<22}{_f(s.rmse):>10}{_f(s.mean):>10}{_f(s.median):>10}{_f(s.std):>10}{_f(s.min):>10}{_f(s.max):>10}"
        )
    if ev.relative:
        lines += [
            "",
            f"{'relative error':<16}{'pairs':>7}{'trans m':>10}{'trans %':>10}{'rot deg':>10}"
            f"{'yaw deg':>10}{'grav deg':>10}{'deg/m':>10}   (means)",
        ]
        for r in ev.relative:
            st = r.stats
            lines.append(
                f"{f'{r.length_m:g} m':<16}{r.num_samples:>7}{_f(st['trans'].mean):>10}"
                f"{_f(st['trans_perc'].mean, 3):>10}"
                f"{_f(st['rot'].mean):>10}{_f(st['yaw'].mean):>10}{_f(st['gravity'].mean):>10}"
                f"{_f(st['rot_deg_per_m'].mean, 5):>10}"
            )
    if ev.nees is not None:
        n = ev.nees
        ok_p = n.pos_bounds[0] <= n.pos_mean <= n.pos_bounds[1]
        ok_q = n.pose_bounds[0] <= n.pose_mean <= n.pose_bounds[1]
        lines += [
            "",
            f"NEES position: mean {_f(n.pos_mean, 3)} (3 DoF; {n.confidence:.0%} band "
            f"{_f(n.pos_bounds[0], 3)}..{_f(n.pos_bounds[1], 3)}: {'consistent' if ok_p else 'inconsistent'}), "
            f"{n.pos_within_95:.1%} of samples under chi2(3) 95 %",
            f"NEES pose:     mean {_f(n.pose_mean, 3)} (6 DoF; band {_f(n.pose_bounds[0], 3)}.."
            f"{_f(n.pose_bounds[1], 3)}: {'consistent' if ok_q else 'inconsistent'})",
        ]
    return "\n".join(lines)
