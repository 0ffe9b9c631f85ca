"""One revolution's detection: ground removal, clustering and fragment merging, vehicle boxes (compiled stages)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from toolkit.detect.boxfit import Boxes, fit_boxes
from toolkit.detect.cluster import cluster_points, merge_fragments
from toolkit.detect.ground import ground_height_at, remove_ground
from toolkit.detect.params import DetectParams
from toolkit.errors import InputError


def detect_revolution(
    xyz: np.ndarray, params: DetectParams, yaw_prior_rad: float | None = None, t_rel_s: np.ndarray | None = None
) -> Boxes:
    """Vehicle boxes in one revolution's points `xyz` (N, 3) in the follower's body frame.

    `yaw_prior_rad`: the expected heading of the vehicles in the body frame (the V2V-predicted heading of
    the smart vehicle) to resolve the 180 deg ambiguity; None: the heading within +-90 deg of the follower's.
    `t_rel_s` (N,): each point's firing time after the revolution's stamp (toolkit.perceive's Revolution.t_rel_s);
    each box's pose then holds at its `t_s` (the mean firing time of its points), a face seen on both sides of
    the revolution's seam (or by two sensors of a merged rig) fitted as moving. None: all points at the stamp."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise InputError(f"a revolution's points must be an (N, 3) array, got shape {xyz.shape}")
    if t_rel_s is not None and np.shape(t_rel_s) != (len(xyz),):
        raise InputError(
            f"a revolution's firing times must be one per point ({len(xyz)}), got shape {np.shape(t_rel_s)}"
        )
    keep, height, ground_z = remove_ground(xyz, params.ground)
    obstacle = np.compress(keep, xyz, axis=0)  # 5x faster than xyz[keep] on (N, 3)
    labels, n_clusters = cluster_points(obstacle, params.cluster)
    v = params.vehicle
    diagonal = float(np.hypot(v.length_m, v.width_m)) + params.fit.extent_slack_m
    labels, n_clusters = merge_fragments(obstacle, labels, n_clusters, diagonal, params.cluster.merge_gap_m)
    boxes = fit_boxes(
        obstacle,
        height[keep],
        labels,
        n_clusters,
        params.ground.center_xy_m,
        params.fit,
        params.vehicle,
        yaw_prior_rad,
        None if t_rel_s is None else np.compress(keep, np.asarray(t_rel_s), axis=0),
    )
    return _ground_origin_z(boxes, ground_z, params)


def _ground_origin_z(boxes: Boxes, ground_z: np.ndarray, params: DetectParams) -> Boxes:
    """Each box's body origin height from the road under the origin (the ground line extrapolated under the car)
    plus the vehicle model's origin height above it: the roof's top return sits up to a ring spacing below the
    roof (0.7 m at 30 m), the road's line is fitted to thousands of returns. Boxes outside the ground's range
    keep the roof's estimate."""
    if not len(boxes):
        return boxes
    v = params.vehicle
    road = ground_height_at(boxes.origin[:, :2], ground_z, params.ground)
    origin = boxes.origin.copy()
    ok = np.isfinite(road)
    origin[ok, 2] = road[ok] + (v.height_m / 2 - v.box_center_m[2])  # the box's bottom on the road
    return replace(boxes, origin=origin)
