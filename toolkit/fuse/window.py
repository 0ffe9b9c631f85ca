"""Cutting a fuse input to the time span both vehicles share (then the configured start and duration)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from toolkit.errors import ConfigError, InputError
from toolkit.fuse.load import FuseInput
from toolkit.model import GpsTrack
from toolkit.trajectory import Trajectory


@dataclass(frozen=True)
class Windowed:
    """The four input streams inside the run's window [t0_ns, t1_ns]."""

    smart_truth: Trajectory
    smart_raw: Trajectory
    follower_truth: Trajectory
    follower_raw: Trajectory
    t0_ns: int
    t1_ns: int
    notes: tuple[str, ...] = ()  # what the window noticed (said on the fuse summary)


# Beyond this distance a vehicle is no plausible perception target (a camera's or lidar's useful detection
# range for a car: the Ford vehicles' Velodyne HDL-32E reaches ~100 m, the driver's max_range 130 m).
PLAUSIBLE_PERCEPTION_RANGE_M = 100.0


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
    notes = []
    if duration_s > 0 and t0 + round(duration_s * 1e9) > hi:
        notes.append(
            f"input.duration_s = {duration_s:g} s is longer than the {(hi - t0) * 1e-9:.1f} s of data after "
            f"input.start_s = {start_s:g} s; using those {(t1 - t0) * 1e-9:.1f} s"
        )
    win = Windowed(st.window(t0, t1), sr.window(t0, t1), ft.window(t0, t1), fr.window(t0, t1), int(t0), int(t1))
    far = _too_far_apart(win, inp)
    return replace(win, notes=tuple(notes + ([far] if far else [])))


def _too_far_apart(win: Windowed, inp: FuseInput) -> str | None:
    """A warning when the vehicles are farther apart than any plausible perception range for most of the
    window (two different drives, or the wrong vehicle numbers), else None."""
    s, f = win.smart_truth, win.follower_truth
    if len(s) == 0 or len(f) == 0:
        return None
    i = np.clip(np.searchsorted(s.t_ns, f.t_ns), 0, len(s) - 1)
    dist = np.linalg.norm(s.p[i] - f.p, axis=1)
    share = float(np.mean(dist > PLAUSIBLE_PERCEPTION_RANGE_M))
    if share <= 0.5:
        return None
    return (
        f"{inp.source}: the vehicles V{inp.smart_vehicle} and V{inp.follower_vehicle} are {dist.min():.0f}-"
        f"{dist.max():.0f} m apart, farther than a plausible perception range ({PLAUSIBLE_PERCEPTION_RANGE_M:g} m) "
        f"for {share:.0%} of the run; are both logs of the same drive?"
    )


def window_track(g: GpsTrack, t0: int, t1: int) -> GpsTrack:
    """The GPS fixes of a track inside [t0, t1] (ns)."""
    m = (g.t_ns >= t0) & (g.t_ns <= t1)
    return GpsTrack(g.name, g.t_ns[m], g.lat_deg[m], g.lon_deg[m], g.alt_m[m])
