"""The configuration's perception keys (perception.lidar, perception.v2v_*, the [detect] section) as the LiDAR
perception's settings (toolkit.detect.params and friends): the one mapping, for `toolkit fuse` and `toolkit detect`."""

from __future__ import annotations

from toolkit.config import FuseConfig, lidar_sensors
from toolkit.detect.associate import AssociateParams
from toolkit.detect.params import ClusterParams, DetectParams, FitParams, GroundParams, VehicleModel
from toolkit.detect.v2v import V2VParams
from toolkit.perceive.lidar import LidarPerceptionSettings


def lidar_settings(config: FuseConfig) -> LidarPerceptionSettings:
    """LidarPerceptionSettings of a configuration (every key not in the config keeps toolkit.detect's default)."""
    p, d = config.perception, config.detect
    vehicle = VehicleModel(
        length_m=d.vehicle_length_m,
        width_m=d.vehicle_width_m,
        height_m=d.vehicle_height_m,
        box_center_m=tuple(d.vehicle_box_center_m),
        length_sigma_m=d.vehicle_length_sigma_m,
        width_sigma_m=d.vehicle_width_sigma_m,
    )
    ground = GroundParams(
        tolerance_m=d.ground_tolerance_m,
        max_slope=d.ground_max_slope,
        min_height_m=d.min_height_m,
        max_height_m=d.max_height_m,
        min_range_m=d.min_range_m,
        max_range_m=d.max_range_m,
    )
    cluster = ClusterParams(cell_m=d.cluster_cell_m, merge_gap_m=d.merge_gap_m)
    fit = FitParams(
        min_points=d.min_points,
        max_extent_m=d.max_extent_m,
        corner_sigma_m=d.corner_sigma_m,
        yaw_floor_deg=d.yaw_floor_deg,
        time_sigma_s=d.time_sigma_s,
    )
    return LidarPerceptionSettings(
        sensors=lidar_sensors(p.lidar),
        merge=p.lidar_merge,
        detect=DetectParams(ground=ground, cluster=cluster, fit=fit, vehicle=vehicle),
        v2v=V2VParams(latency_s=p.v2v_latency_s, loss_fraction=p.v2v_loss_fraction),
        associate=AssociateParams(
            gate_d2=d.gate_d2,
            max_coast_s=d.max_coast_s,
            confirm_revolutions=d.confirm_revolutions,
            acquire_jitter_m=d.acquire_jitter_m,
        ),
        range_bins_m=tuple(d.range_bins_m),
        wrong_m=d.wrong_m,
        visible_min_points=d.visible_min_points,
        z_sigma_m=d.height_sigma_m,
    )
