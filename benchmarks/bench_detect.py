"""Detection speed: toolkit.detect vs Open3D (segment_plane + cluster_dbscan) on the same revolutions, one run.

Run: python benchmarks/bench_detect.py [--revolutions 20] [--threads 1]
Revolutions of a street (tests/pointsets.py: an HDL-32E-like ray caster; the lead car, rows of parked cars,
an oncoming car, facades, poles) are generated first, then each method runs on all of them after one
warm-up revolution. Open3D is the usual Python way: RANSAC plane (0.2 m, 3 points, 100 iterations), its
inliers dropped, DBSCAN (eps 0.5 m, 5 points) on the rest; it fits no boxes. The toolkit's figure is
given for its ground + clustering stages (what Open3D does) and for the whole module (boxes with
covariance too). Target: the module at >= 20x real time for one HDL-32E, ~0.7 M points/s in.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HDL32E_POINTS_PER_S = 0.7e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--revolutions", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="OpenMP / numba threads for both (1: one core each)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import numpy as np
    from pointsets import scan, street

    from toolkit.detect.cluster import cluster_points, merge_fragments
    from toolkit.detect.ground import remove_ground
    from toolkit.detect.params import DetectParams, GroundParams, VehicleModel
    from toolkit.detect.revolution import detect_revolution

    rng = np.random.default_rng(1)
    revs = []
    for i in range(args.revolutions + 1):
        boxes, lead = street(rng, lead_x=12.0 + 0.5 * i)
        pts, _, hit = scan(boxes, rng, slope=0.02)
        revs.append((pts, hit, boxes[lead]))
    n_points = sum(len(r[0]) for r in revs[1:])
    print(f"{args.revolutions} revolutions, {n_points / args.revolutions:.0f} points each, threads {args.threads}")
    # the generator's body frame: origin on the road, box centre 1.35 m ahead and 0.74 m up (pointsets.car_box)
    params = DetectParams(ground=GroundParams(ground_z0_m=0.0), vehicle=VehicleModel(box_center_m=(1.35, 0.0, 0.74)))

    def ground_cluster(pts):
        keep, _, _ = remove_ground(pts, params.ground)
        obstacle = pts[keep]
        labels, n = cluster_points(obstacle, params.cluster)
        return merge_fragments(obstacle, labels, n, 5.5, params.cluster.merge_gap_m)[1]

    def timed(fn):
        fn(revs[0][0])
        t0 = time.perf_counter()
        out = [fn(r[0]) for r in revs[1:]]
        return time.perf_counter() - t0, out

    t_gc, n_clusters = timed(ground_cluster)
    t_mod, dets = timed(lambda p: detect_revolution(p, params, yaw_prior_rad=0.0))
    found = 0
    for (_, _, lead), d in zip(revs[1:], dets, strict=True):
        b = d.boxes
        c, s = np.cos(lead.yaw), np.sin(lead.yaw)
        ox, oy = lead.x - 1.35 * c, lead.y - 1.35 * s
        found += bool(len(b)) and float(np.min(np.hypot(b.origin[:, 0] - ox, b.origin[:, 1] - oy))) < 0.2
    rows = [
        ("toolkit ground + clusters", t_gc, f"{np.mean(n_clusters):.0f} clusters"),
        ("toolkit whole module", t_mod, f"{np.mean([len(d.boxes) for d in dets]):.1f} boxes, lead {found}/{len(dets)}"),
    ]
    try:
        import open3d as o3d

        def o3d_run(pts):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
            _, inliers = pc.segment_plane(distance_threshold=0.2, ransac_n=3, num_iterations=100)
            rest = pc.select_by_index(inliers, invert=True)
            labels = np.asarray(rest.cluster_dbscan(eps=0.5, min_points=5))
            return int(labels.max()) + 1

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        t_o3d, n_o3d = timed(o3d_run)
        rows.append(
            (f"Open3D {o3d.__version__} segment_plane + cluster_dbscan", t_o3d, f"{np.mean(n_o3d):.0f} clusters")
        )
    except ImportError as exc:
        t_o3d = None
        print(f"Open3D not available ({exc}); no peer figure")
    print(f"{'method':52s} {'ms/rev':>8s} {'Mpts/s':>8s} {'x real time':>12s}  result")
    for name, t, note in rows:
        rate = n_points / t
        print(
            f"{name:52s} {1e3 * t / args.revolutions:8.2f} {rate / 1e6:8.2f} {rate / HDL32E_POINTS_PER_S:12.1f}  {note}"
        )
    if t_o3d is not None:
        print(f"ratio Open3D / toolkit: ground + clusters {t_o3d / t_gc:.1f}x, whole module {t_o3d / t_mod:.1f}x")


if __name__ == "__main__":
    main()
