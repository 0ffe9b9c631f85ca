"""Relative-pose NEES of the detector on a synthetic LiDAR drive, per range bin (is the covariance honest?).

Run:
    python -m toolkit synth OUT --duration 60 --lidar all
    python -m toolkit convert OUT/*-V1-*.bag OUT/*-V2-*.bag -o OUT.mcap --calibration OUT
    python benchmarks/bench_detect_nees.py OUT.mcap [--lidar all] [--cache wedges.npz]

The follower's revolutions (re-cut with the seam behind, all chosen sensors merged in its body frame, as
toolkit.perceive.lidar reads them with toolkit.perceive.revolutions) are cut to
an azimuth wedge around the lead vehicle's true bearing (the polar ground grid works per sector, so the wedge
detects as the whole revolution does; `--cache` keeps the wedges for the next run), detect_revolution runs on
each with a V2V-like heading prior (truth + 0.1 rad) and the points' firing times, and the box nearest the lead's
true pose (Mahalanobis, under its covariance plus a V2V-like prediction's, inside a 99.9 % gate as association
would need) is scored against the truth: the lead's body origin and heading in the follower's body frame from the two
/pose_ground_truth streams, at the box's time (the mean firing time of its points; `--at-stamp`: at the
revolution stamp; `--no-times`: the detector not told the firing times, as before). NEES of (x, y, yaw), mean
per range bin against the 95 % band, and per kind of view (faces, cabin only); then per range bin the three terms
it is made of, in the box's frame (box_components): the anchor's error along the length u and the width v with the
yaw's lever taken out, and the yaw's (rms, median claimed std, mean NEES term). `--dump`: the scored boxes as npz.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

BINS_M = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 60.0, 100.0])
WEDGE_DEG = 25.0
PREDICTION_COV = np.diag([1.0, 1.0, np.radians(3.0) ** 2])
GATE_D2 = 16.27  # chi-square 3 DoF, 99.9 %
WRONG_M = 2.0  # toolkit.evaluate.detection's default


def _truth(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from toolkit.io.topics import open_topics, pose_columns

    out = {}
    with open_topics(path) as src:
        arrays = src.read(["/v1/pose_ground_truth", "/v2/pose_ground_truth"])
    for v in (1, 2):
        t, p, q, _ = pose_columns(arrays[f"/v{v}/pose_ground_truth"])
        out[v] = (t, p, q)
    return out


def _pose_at(tr, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from toolkit import geometry as geo

    t, p, q = tr
    i = np.clip(np.searchsorted(t, t_ns) - 1, 0, len(t) - 2)
    return geo.interpolate_pose(t, p, q, i, i + 1, t_ns)


def relative_truth(truth, t_ns: np.ndarray) -> np.ndarray:
    """(N, 3) the lead's body origin (x, y) and heading in the follower's body frame at times t_ns."""
    from toolkit import geometry as geo

    pf, qf = _pose_at(truth[2], t_ns)
    ps, qs = _pose_at(truth[1], t_ns)
    p_rel, q_rel = geo.relative(pf, qf, ps, qs)
    return np.column_stack([p_rel[:, :2], geo.yaw_from_quat(q_rel)])


def _wedges(path: Path, sensors: str, truth, max_revs: int | None):
    """Per revolution: stamp, wedge points, their firing times after the stamp."""
    from toolkit.perceive.revolutions import iter_sensor_revolutions, merge_revolutions, recut_revolutions

    t0 = int(max(truth[1][0][0], truth[2][0][0]))
    t1 = int(min(truth[1][0][-1], truth[2][0][-1]))
    stamps, pts, times = [], [], []
    sensor_revs = iter_sensor_revolutions(path, 2, t0, t1, sensors.split(","), calibration_dir=path.parent)
    revs = merge_revolutions(recut_revolutions(sensor_revs))  # as toolkit.perceive.lidar reads them
    for rev in revs:
        rel = relative_truth(truth, np.array([rev.t_ns]))[0]
        bearing = np.arctan2(rel[1], rel[0])
        az = np.arctan2(rev.xyz_m[:, 1], rev.xyz_m[:, 0])
        keep = np.abs((az - bearing + np.pi) % (2 * np.pi) - np.pi) < np.radians(WEDGE_DEG)
        stamps.append(rev.t_ns)
        pts.append(rev.xyz_m[keep])
        times.append(rev.t_rel_s[keep])
        if max_revs and len(stamps) >= max_revs:
            break
    return np.array(stamps, np.int64), pts, times


def box_components(err: np.ndarray, cov: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 2) per box: (error, variance) of the anchor along the box's length u and width v with the yaw's lever
    taken out, and of the yaw; the three NEES terms err^2 / var sum to the box's NEES (the detector's covariance is
    R diag(var_u, var_v) R^T + j j^T var_yaw)."""
    var_yaw = cov[:, 2, 2]
    j = cov[:, :2, 2] / var_yaw[:, None]
    p = cov[:, :2, :2] - j[:, :, None] * j[:, None, :] * var_yaw[:, None, None]
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    r = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # columns u, v
    p_box = np.einsum("nji,njk,nkl->nil", r, p, r)
    d = np.einsum("nji,nj->ni", r, err[:, :2] - j * err[:, 2:3])
    out = np.empty((len(err), 3, 2))
    out[:, 0] = np.column_stack([d[:, 0], p_box[:, 0, 0]])
    out[:, 1] = np.column_stack([d[:, 1], p_box[:, 1, 1]])
    out[:, 2] = np.column_stack([err[:, 2], var_yaw])
    return out


def component_line(name: str, comp: np.ndarray) -> str:
    """rms, median sd and mean NEES term of u, v, yaw (mm, mm, deg)."""
    parts = []
    for i, (label, scale) in enumerate((("u", 1e3), ("v", 1e3), ("yaw", np.degrees(1.0)))):
        e, var = comp[:, i, 0], comp[:, i, 1]
        rms, sd = scale * np.sqrt(np.mean(e**2)), scale * np.median(np.sqrt(var))
        parts.append(f"{label} {rms:6.2f} {sd:6.2f} {np.mean(e**2 / var):5.2f}")
    return f"{name:18s} {len(comp):5d}  " + "   ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mcap", type=Path)
    ap.add_argument("--lidar", default="all")
    ap.add_argument("--cache", type=Path, help="npz of the wedges: written if absent, read if present")
    ap.add_argument("--max-revolutions", type=int, default=None)
    ap.add_argument("--at-stamp", action="store_true", help="truth at the revolution stamp, not the box's time")
    ap.add_argument("--no-times", action="store_true", help="detect without the points' firing times")
    ap.add_argument("--worst", type=int, default=0, help="print the revolutions of the N largest NEES")
    ap.add_argument("--set", action="append", default=[], help="FitParams/VehicleModel override, e.g. fit.x=1")
    ap.add_argument(
        "--dump", type=Path, help="npz of the scored boxes (range, error, covariance, yaw, points, extents)"
    )
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from dataclasses import replace

    from scipy.stats import chi2

    from toolkit.detect.params import DetectParams
    from toolkit.detect.revolution import detect_revolution
    from toolkit.evaluate.detection import nees3

    truth = _truth(args.mcap)
    t_start = time.perf_counter()
    if args.cache and args.cache.exists():
        z = np.load(args.cache)
        stamps, counts = z["stamps"], z["counts"]
        split = np.cumsum(counts)[:-1]
        pts, times = np.split(z["xyz"], split), np.split(z["t_rel"], split)
    else:
        stamps, pts, times = _wedges(args.mcap, args.lidar, truth, args.max_revolutions)
        if args.cache:
            np.savez(
                args.cache,
                stamps=stamps,
                counts=np.array([len(p) for p in pts]),
                xyz=np.concatenate(pts),
                t_rel=np.concatenate(times),
            )
    print(f"{len(stamps)} revolutions read in {time.perf_counter() - t_start:.0f} s")
    params = DetectParams()
    for kv in args.set:
        key, val = kv.split("=", 1)
        part, name = key.split(".")
        sub = getattr(params, part)
        params = replace(params, **{part: replace(sub, **{name: type(getattr(sub, name))(float(val))})})
    rng = np.random.default_rng(0)
    rel0 = relative_truth(truth, stamps)
    rows = []  # range, err (3), cov (3, 3), n_points, n_faces, cabin_only, dt
    missed = wrong = 0
    for i, (t_ns, p, tr) in enumerate(zip(stamps, pts, times, strict=True)):
        prior = float(rel0[i, 2] + rng.normal(0.0, 0.1))
        det = detect_revolution(p, params, prior) if args.no_times else detect_revolution(p, params, prior, tr)
        b = det
        if not len(b):
            missed += 1
            continue
        # the box nearest the truth in the association's sense: Mahalanobis under the box's covariance plus a
        # V2V-like prediction's (1 m, 1 m, 3 deg), within its 99.9 % gate (a box 90 deg off is no candidate)
        e_all = np.column_stack([b.origin[:, :2] - rel0[i, :2], (b.yaw_rad - rel0[i, 2] + np.pi) % (2 * np.pi) - np.pi])
        d2 = nees3(e_all, b.cov + PREDICTION_COV)
        k = int(np.nanargmin(d2)) if np.isfinite(d2).any() else 0
        if not d2[k] <= GATE_D2:
            missed += 1
            continue
        dt = float(b.t_s[k]) if getattr(b, "t_s", None) is not None else 0.0
        ref = rel0[i] if args.at_stamp else relative_truth(truth, np.array([t_ns + int(dt * 1e9)]))[0]
        e = np.array([b.origin[k, 0] - ref[0], b.origin[k, 1] - ref[1], b.yaw_rad[k] - ref[2]])
        if np.hypot(e[0], e[1]) > WRONG_M:  # another object (evaluate.detection's wrong association)
            wrong += 1
            continue
        cabin = bool(b.cabin_only[k]) if getattr(b, "cabin_only", None) is not None else False
        rows.append((np.hypot(*ref[:2]), e, b.cov[k], int(b.n_points[k]), int(b.n_faces[k]), cabin, dt, i, b, k))
    rng_m = np.array([r[0] for r in rows])
    err = np.array([r[1] for r in rows])
    cov = np.array([r[2] for r in rows])
    npts = np.array([r[3] for r in rows])
    faces = np.array([r[4] for r in rows])
    cabin = np.array([r[5] for r in rows])
    nees = nees3(err, cov)
    err[:, 2] = (err[:, 2] + np.pi) % (2 * np.pi) - np.pi

    def line(name: str, sel: np.ndarray) -> str:
        n = int(sel.sum())
        if n == 0:
            return f"{name:18s} {0:5d}"
        lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
        e = err[sel]
        sd = np.sqrt(cov[sel][:, [0, 1, 2], [0, 1, 2]].mean(axis=0))
        nx = np.mean(e[:, 0] ** 2 / cov[sel][:, 0, 0])
        ny = np.mean(e[:, 1] ** 2 / cov[sel][:, 1, 1])
        nyaw = np.mean(e[:, 2] ** 2 / cov[sel][:, 2, 2])
        flag = "ok" if lo <= nees[sel].mean() <= hi else "OUT"
        return (
            f"{name:18s} {n:5d} {nees[sel].mean():7.2f} [{lo:4.2f},{hi:4.2f}] {flag:3s}  "
            f"bias x {e[:, 0].mean():+6.3f} y {e[:, 1].mean():+6.3f} yaw {np.degrees(e[:, 2].mean()):+5.2f}d  "
            f"rms {np.sqrt((e[:, 0] ** 2).mean()):5.3f} {np.sqrt((e[:, 1] ** 2).mean()):5.3f} "
            f"{np.degrees(np.sqrt((e[:, 2] ** 2).mean())):5.2f}d  "
            f"sd {sd[0]:5.3f} {sd[1]:5.3f} {np.degrees(sd[2]):5.2f}d"
            f"  nees x {nx:5.2f} y {ny:5.2f} yaw {nyaw:5.2f}  pts {np.median(npts[sel]):.0f}"
        )

    when = "the stamp" if args.at_stamp else "the box's time"
    print(f"missed {missed}, wrong (> {WRONG_M} m) {wrong} of {len(stamps)}; truth at {when}")
    print(f"{'bin':18s} {'n':>5s} {'NEES':>7s} {'95% band':11s}")
    print(line("all", np.ones(len(rows), bool)))
    for lo, hi in itertools.pairwise(BINS_M):
        print(line(f"{lo:.0f}-{hi:.0f} m", (rng_m >= lo) & (rng_m < hi)))
    for f in (1, 2):
        print(line(f"{f} face(s)", faces == f))
    print(line("cabin only", cabin))
    print(line("body seen", ~cabin))
    print("components in the box frame (u: length, v: width; the yaw's lever taken out): rms / median sd / NEES")
    comp = box_components(err, cov, np.array([r[8].yaw_rad[r[9]] for r in rows]))
    for lo, hi in itertools.pairwise(BINS_M):
        sel = (rng_m >= lo) & (rng_m < hi)
        if sel.any():
            print(component_line(f"{lo:.0f}-{hi:.0f} m", comp[sel]))
    if args.dump:
        np.savez(
            args.dump,
            range_m=rng_m,
            err=err,
            cov=cov,
            n_points=npts,
            n_faces=faces,
            cabin=cabin,
            yaw=np.array([r[8].yaw_rad[r[9]] for r in rows]),
            extent=np.array([r[8].extent_m[r[9]] for r in rows]),
            rev=np.array([r[7] for r in rows]),
        )
    for j in np.argsort(-nees)[: args.worst]:
        r = rows[j]
        b, k = r[8], r[9]
        sd = np.sqrt(np.diag(r[2]))
        print(
            f"rev {r[7]:4d} range {r[0]:5.1f} NEES {nees[j]:8.1f} err {r[1][0]:+.3f} {r[1][1]:+.3f} "
            f"{np.degrees(r[1][2]):+6.2f}d sd {sd[0]:.3f} {sd[1]:.3f} {np.degrees(sd[2]):.2f}d pts {r[3]} faces {r[4]} "
            f"extent {b.extent_m[k, 0]:.2f} x {b.extent_m[k, 1]:.2f} cabin {r[5]} t {r[6]:+.3f}"
        )


if __name__ == "__main__":
    main()
