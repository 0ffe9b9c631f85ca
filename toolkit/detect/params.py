"""The detector's settings and the vehicle model, as frozen dataclasses (the app config maps its keys onto these)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class VehicleModel:
    """The lead vehicle's body as a box in its own body frame (x forward, y left, z up; Ford Fusion defaults).

    The toolkit's Ford body origin is the rear axle centre, 0.30 m above the road, with the rear bumper 1.00 m
    behind it (toolkit.ford.lidar_rig): the box centre is at x = -1.00 + 4.87 / 2 = 1.435 m, z = 1.48 / 2 -
    0.30 = 0.44 m from it. A fitted box centre c with yaw psi maps to the body origin c - R(psi) box_center_m.
    `length_sigma_m`, `width_sigma_m`: how far the body's extents may be off the model (used where only
    one end of an axis is seen and the centre is placed by the model). The defaults are a real body's (rounded
    corners, mirrors, another trim); the toolkit's synthetic Fusion is exactly this model: 0 here and in
    FitParams.corner_sigma_m, with FitParams.yaw_floor_deg = 0.05, give a relative-pose NEES of 3.0 over 535
    revolutions of it, each range bin inside its band (benchmarks/bench_detect_nees.py; the association's
    acquisition is tuned to the defaults)."""

    length_m: float = 4.87
    width_m: float = 1.85
    height_m: float = 1.48
    box_center_m: tuple[float, float, float] = (1.435, 0.0, 0.44)
    length_sigma_m: float = 0.05
    width_sigma_m: float = 0.03
    # the lower body spans the full length and width up to lower_body_top_m above the road; the cabin above
    # it is shorter and narrower (defaults: the toolkit's synthetic Fusion, toolkit.ford.scene: 0.64 of the
    # height, 0.51 of the length, 0.10 m in from each side, its centre 0.04 of the length behind the body's).
    # A car seen through its cabin only (no return below lower_body_top_m) is fitted as the cabin's box,
    # its extents off the model by up to cabin_sigma_m.
    lower_body_top_m: float = 0.95
    cabin_length_m: float = 2.48
    cabin_width_m: float = 1.65
    cabin_center_x_m: float = -0.195  # the cabin box's centre along the length from the body box's centre
    cabin_sigma_m: float = 0.25  # glass: porous, dark, few returns


@dataclass(frozen=True)
class GroundParams:
    """Polar-grid ground estimation for a roof-mounted sensor on a road (points in the body frame)."""

    center_xy_m: tuple[float, float] = (0.0, 0.0)  # polar grid origin (the sensor's x, y in the body frame)
    n_sectors: int = 256  # azimuth sectors (pseudo-angle, about 1.4 deg each)
    bin_m: float = 1.0  # range bin length
    ground_z0_m: float = -0.30  # the road under the follower in its body frame (rear axle 0.30 m above it)
    tolerance_m: float = 0.1  # a cell's lowest point within this of the predicted ground is ground
    first_tolerance_m: float = 0.4  # a sector's first ground cell: within this of ground_z0_m (grade, mounting)
    slope_change_per_m: float = 0.01  # the tolerance grows by this per metre past the last ground cell
    max_slope: float = 0.15  # road grade the ground line may follow (rise over run)
    slope_base_m: float = 4.0  # the slope is measured between ground cells at least this far apart
    max_cell_spread_m: float = 0.3  # a bin whose points span more height than this is no ground bin
    max_gap_m: float = 8.0  # past this beyond the last ground cell, the tolerance stops growing
    min_height_m: float = 0.15  # points lower than this above the ground are ground
    max_height_m: float = 2.6  # points higher than this above the ground are clutter (canopy, signs)
    structure_min_m: float = 2.2  # a bin with returns between these heights is a structure (facade, pole,
    structure_max_m: float = 3.5  # truck), none of its points an obstacle; car roofs stay below, canopies above
    min_range_m: float = 2.5
    max_range_m: float = 80.0


@dataclass(frozen=True)
class ClusterParams:
    """Connected components on an x, y occupancy grid of the non-ground points."""

    cell_m: float = 0.3
    reach_cells: int = 1  # neighbourhood radius in cells (1: 8-connected)
    merge_gap_m: float = 2.0  # clusters this close merge when together they fit the vehicle's diagonal


@dataclass(frozen=True)
class FitParams:
    """Which clusters are vehicle candidates, the rectangle search and the covariance model's constants."""

    min_points: int = 6
    max_extent_m: float = 7.0  # longest x, y span of a candidate
    min_extent_m: float = 0.8  # a candidate spans at least this in x or y
    min_top_m: float = 0.4  # a candidate's highest return is at least this above the road (not a kerb, a patch)
    max_bottom_m: float = 1.25  # a candidate reaches down to this above the road (not a roof fragment, a canopy)
    min_height_span_m: float = 0.0  # far cars show one ring: no height span
    coarse_step_deg: float = 3.0
    fine_step_deg: float = 0.5  # within +-coarse/2 of the coarse best; the face line fits refine further
    max_search_points: int = 200
    face_band_m: float = 0.2  # points this close to a rectangle edge support that face
    min_face_points: int = 4
    roof_band_m: float = 0.15  # points this close to a cluster's top are roof, not face (when it is 3x taller)
    extent_slack_m: float = 0.3  # a seen extent may exceed the model's by this (noise, mirrors)
    full_extent_fraction: float = 0.92  # an axis seen over this fraction of the model extent: both ends seen
    surface_sigma_m: float = 0.02  # spread of a face's points about its line (range noise, panel shape)
    azimuth_step_deg: float = 0.166  # HDL-32E at 600 rpm: the spacing of returns along a ring
    corner_sigma_m: float = 0.05  # a body is not a box: rounded corners, mirrors (the synthetic one is one: 0)
    yaw_floor_deg: float = 0.3
    time_sigma_s: float = 0.0  # how well a box's time (t_s) is known (the firing times are the packets' own)
    relative_speed_sigma_mps: float = 3.0  # prior on how fast a face moves relative to the sensor (its drift
    # between passes: a revolution's seam, the next sensor of a merged rig)


@dataclass(frozen=True)
class DetectParams:
    """Everything one revolution's detection needs."""

    ground: GroundParams = field(default_factory=GroundParams)
    cluster: ClusterParams = field(default_factory=ClusterParams)
    fit: FitParams = field(default_factory=FitParams)
    vehicle: VehicleModel = field(default_factory=VehicleModel)
