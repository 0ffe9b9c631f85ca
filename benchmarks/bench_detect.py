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

    cpu = {}

    def timed(fn):
        """Wall time of fn over the revolutions (after one warm-up); the process CPU time goes to `cpu`."""
        fn(revs[0][0])
        t0, c0 = time.perf_counter(), time.process_time()
        out = [fn(r[0]) for r in revs[1:]]
        cpu[fn] = time.process_time() - c0
        return time.perf_counter() - t0, out

    def module(p):
        return detect_revolution(p, params, yaw_prior_rad=0.0)

    t_gc, n_clusters = timed(ground_cluster)
    t_mod, dets = timed(module)
    found = 0
    for (_, _, lead), d in zip(revs[1:], dets, strict=True):
        b = d
        c, s = np.cos(lead.yaw), np.sin(lead.yaw)
        ox, oy = lead.x - 1.35 * c, lead.y - 1.35 * s
        found += bool(len(b)) and float(np.min(np.hypot(b.origin[:, 0] - ox, b.origin[:, 1] - oy))) < 0.2
    rows = [
        ("toolkit ground + clusters", t_gc, cpu[ground_cluster], f"{np.mean(n_clusters):.0f} clusters"),
        (
            "toolkit whole module",
            t_mod,
            cpu[module],
            f"{np.mean([len(d) for d in dets]):.1f} boxes, lead {found}/{len(dets)}",
        ),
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
        # clustering alone, on the same obstacle points (the toolkit's ground removal first, untimed)
        obstacles = [np.compress(remove_ground(r[0], params.ground)[0], r[0], axis=0) for r in revs]
        n_obst = sum(len(o) for o in obstacles[1:])

        def timed_obst(fn):
            fn(obstacles[0])
            t0 = time.perf_counter()
            out = [fn(o) for o in obstacles[1:]]
            return time.perf_counter() - t0, out

        def ours_cluster(o):
            labels, n = cluster_points(o, params.cluster)
            return merge_fragments(o, labels, n, 5.5, params.cluster.merge_gap_m)[1]

        def o3d_cluster(o):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(o.astype(np.float64)))
            return int(np.asarray(pc.cluster_dbscan(eps=0.5, min_points=5)).max()) + 1

        def scipy_cluster(o):
            """The library alternative to the grid: k-d tree pairs within 0.45 m, sparse connected components."""
            from scipy.sparse import coo_matrix
            from scipy.sparse.csgraph import connected_components
            from scipy.spatial import cKDTree

            pairs = cKDTree(o[:, :2]).query_pairs(0.45, output_type="ndarray")
            g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(o), len(o)))
            return connected_components(g, directed=False)[0]

        def o3d_plane(pts):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
            return len(pc.segment_plane(distance_threshold=0.2, ransac_n=3, num_iterations=100)[1])

        def ours_ground(pts):
            return int(remove_ground(pts, params.ground)[0].sum())

        t_og, _ = timed(ours_ground)
        t_pg, _ = timed(o3d_plane)
        print(
            f"ground alone: toolkit polar ground lines {1e3 * t_og / args.revolutions:.2f} ms, Open3D segment_plane "
            f"{1e3 * t_pg / args.revolutions:.2f} ms: ratio {t_pg / t_og:.0f}x"
        )
        t_sc, n_sc = timed_obst(scipy_cluster)
        print(
            f"scipy cKDTree.query_pairs + connected_components {1e3 * t_sc / args.revolutions:.2f} ms "
            f"({np.mean(n_sc):.0f} components, no merging)"
        )
        t_oc, n_oc = timed_obst(ours_cluster)
        t_dc, n_dc = timed_obst(o3d_cluster)
        print(
            f"clustering alone on the same {n_obst / args.revolutions:.0f} obstacle points per revolution: "
            f"toolkit grid components + merge {1e3 * t_oc / args.revolutions:.2f} ms ({np.mean(n_oc):.0f} clusters), "
            f"Open3D cluster_dbscan {1e3 * t_dc / args.revolutions:.2f} ms ({np.mean(n_dc):.0f} clusters): "
            f"ratio {t_dc / t_oc:.0f}x (scipy / toolkit {t_sc / t_oc:.1f}x)"
        )
        rows.append(
            (
                f"Open3D {o3d.__version__} segment_plane + cluster_dbscan",
                t_o3d,
                cpu[o3d_run],
                f"{np.mean(n_o3d):.0f} clusters",
            )
        )
    except ImportError as exc:
        t_o3d = None
        print(f"Open3D not available ({exc}); no peer figure")
    print(f"{'method':52s} {'ms/rev':>8s} {'cpu ms':>8s} {'Mpts/s':>8s} {'x real time':>12s}  result")
    for name, t, c, note in rows:
        rate = n_points / t
        print(
            f"{name:52s} {1e3 * t / args.revolutions:8.2f} {1e3 * c / args.revolutions:8.2f} {rate / 1e6:8.2f} "
            f"{rate / HDL32E_POINTS_PER_S:12.1f}  {note}"
        )
    print(
        f"(x real time from the wall time; on CPU time the module runs at {n_points / cpu[module] / 1e6:.1f} "
        f"M points/s, {n_points / cpu[module] / HDL32E_POINTS_PER_S:.0f}x; load average {os.getloadavg()[0]:.1f})"
    )
    if t_o3d is not None:
        print(f"ratio Open3D / toolkit: ground + clusters {t_o3d / t_gc:.1f}x, whole module {t_o3d / t_mod:.1f}x")


if __name__ == "__main__":
    main()
