"""toolkit.detect against hand-built and ray-cast point sets (tests/pointsets.py: an independent HDL-32E-like
ray caster onto a sloped road and boxes): ground removal, box fit with one and two sides and far away, the
180 deg ambiguity, association with a distractor inside and outside the gate, tracking through an
occlusion, the V2V link, the perceived pose's covariance against Monte Carlo, and NEES against truth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pointsets import Box, car_box, scan, window_around
from scipy.stats import chi2

from toolkit import geometry as geo
from toolkit.detect import se2
from toolkit.detect.associate import (
    AMBIGUOUS,
    ASSOCIATED,
    NO_CANDIDATE,
    NO_PREDICTION,
    AssociateParams,
    Tracker,
    gate_d2,
)
from toolkit.detect.boxfit import Boxes
from toolkit.detect.ground import remove_ground
from toolkit.detect.params import DetectParams, GroundParams, VehicleModel
from toolkit.detect.perceived import perceived_poses
from toolkit.detect.revolution import detect_revolution
from toolkit.detect.v2v import V2VParams, predict, receive
from toolkit.errors import InputError
from toolkit.evaluate.detection import score_detections
from toolkit.trajectory import Trajectory

# the generator's body frame: origin on the road (not 0.30 m above it as the toolkit's Ford frame), box centre
# 1.35 m ahead of it and 0.74 m up (tests/pointsets.car_box)
PARAMS = DetectParams(ground=GroundParams(ground_z0_m=0.0), vehicle=VehicleModel(box_center_m=(1.35, 0.0, 0.74)))
# the generator's bodies are exact boxes of the model's size (no inset cabin): model-extent and corner
# uncertainties near zero (3 mm: the L-shape's two lines share the corner's returns), the surface spread about
# the range noise seen across a face
EXACT = replace(
    PARAMS,
    fit=replace(PARAMS.fit, corner_sigma_m=0.003, yaw_floor_deg=0.02, surface_sigma_m=0.02),
    vehicle=replace(
        PARAMS.vehicle,
        length_sigma_m=0.003,
        width_sigma_m=0.003,
        cabin_length_m=4.87,
        cabin_width_m=1.85,
        cabin_center_x_m=0.0,
        cabin_sigma_m=0.004,
    ),  # one box, no inset cabin
)


def _detect_one(origin_x, origin_y, yaw, prior=None, rng_seed=0, params=PARAMS, slope=0.0):
    """Ray-cast one car (body origin, heading) and return the detected box nearest to it (and the box count)."""
    rng = np.random.default_rng(rng_seed)
    box = car_box(origin_x, origin_y, yaw, ground_z=slope * origin_x)
    pts, _, _ = scan([box], rng, slope=slope, window_deg=window_around(box))
    b = detect_revolution(pts, params, yaw_prior_rad=prior)
    assert len(b) >= 1, "the car was not detected"
    k = int(np.argmin(np.hypot(b.origin[:, 0] - origin_x, b.origin[:, 1] - origin_y)))
    return b, k


def _err(b: Boxes, k: int, x: float, y: float, yaw: float) -> tuple[float, float]:
    return float(np.hypot(b.origin[k, 0] - x, b.origin[k, 1] - y)), float(abs(geo.wrap_angle(b.yaw_rad[k] - yaw)))


# --------------------------------------------------------------------------- ground removal


@pytest.mark.parametrize("slope", [0.06, -0.06, 0.0])
def test_ground_removal_on_a_sloped_road_keeps_the_car_and_drops_the_road(slope: float) -> None:
    rng = np.random.default_rng(3)
    boxes = [car_box(22.0, 3.0, 0.2, ground_z=slope * 22.0), car_box(-15.0, -4.0, 2.0, ground_z=slope * -15.0)]
    pts, _, hit = scan(boxes, rng, slope=slope)
    keep, _, _ = remove_ground(pts, PARAMS.ground)
    road = hit == -1
    car_high = (hit >= 0) & (pts[:, 2] - slope * pts[:, 0] > 0.3)  # car returns clearly above the road
    assert road.sum() > 20000
    assert keep[road].mean() < 0.002, f"{keep[road].sum()} road points kept"
    assert keep[car_high].mean() > 0.97
    # a flat-ground assumption would keep the uphill road 22 m ahead (1.3 m above the body origin's plane)
    flat = replace(PARAMS.ground, max_slope=0.0)
    keep_flat, _, _ = remove_ground(pts, flat)
    if slope > 0:
        assert keep_flat[road & (pts[:, 0] > 20)].mean() > 0.5


def test_ground_removal_drops_points_outside_the_range_and_height_band() -> None:
    p = GroundParams(min_range_m=3.0, max_range_m=40.0, max_height_m=2.5)
    ring = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    road = np.column_stack([10 * np.cos(ring), 10 * np.sin(ring), np.zeros_like(ring)])
    pts = np.vstack(
        [road, [[10.0, 0.0, 1.0], [10.0, 0.0, 4.0], [50.0, 0.0, 1.0], [2.0, 0.0, 1.0]]]  # keep, canopy, far, near
    ).astype(np.float32)
    keep, _, _ = remove_ground(pts, p)
    assert not keep[:400].any()
    assert keep[400:].tolist() == [True, False, False, False]


# --------------------------------------------------------------------------- box fit


def test_box_fit_two_visible_sides() -> None:
    b, k = _detect_one(9.0, 5.0, 0.7, prior=0.7 + 0.1)
    d, dyaw = _err(b, k, 9.0, 5.0, 0.7)
    assert b.n_faces[k] == 2
    assert d < 0.05 and np.degrees(dyaw) < 0.5
    # the seen extents: most of both sides, never more than the body
    assert 0.8 * 4.87 < b.extent_m[k, 0] < 4.87 + 0.1 and 0.8 * 1.85 < b.extent_m[k, 1] < 1.85 + 0.1


@pytest.mark.parametrize(
    ("x", "y", "yaw", "seen"),
    [(14.0, 0.0, 0.0, "rear"), (1.0, 6.5, 0.0, "left side"), (-13.0, 0.3, 0.0, "front")],
)
def test_box_fit_one_visible_side_places_the_body_by_the_vehicle_model(x, y, yaw, seen) -> None:
    b, k = _detect_one(x, y, yaw, prior=0.05)
    d, dyaw = _err(b, k, x, y, yaw)
    assert b.n_faces[k] == 1, seen
    # the hidden extent comes from the model: the body origin still lands within a few cm
    assert d < 0.08, (seen, d)
    assert np.degrees(dyaw) < 1.0, seen


def test_box_fit_sparse_far_car() -> None:
    b, k = _detect_one(55.0, -6.0, 0.3, prior=0.3)
    d, dyaw = _err(b, k, 55.0, -6.0, 0.3)
    assert b.n_points[k] < 60  # one or two rings
    assert d < 0.4 and np.degrees(dyaw) < 3.0
    # the covariance says it is far and sparse (model floors aside): less certain than a near car's
    bf, kf = _detect_one(55.0, -6.0, 0.3, prior=0.3, params=EXACT)
    bn, kn = _detect_one(12.0, -3.0, 0.3, prior=0.3, params=EXACT)
    assert bf.cov[kf][2, 2] > 3 * bn.cov[kn][2, 2]
    assert np.trace(bf.cov[kf][:2, :2]) > 1.5 * np.trace(bn.cov[kn][:2, :2])


def test_the_180_degree_ambiguity_is_resolved_by_the_predicted_heading() -> None:
    # an oncoming car seen end-on: its front face looks exactly like a rear face
    x, y, yaw = 24.0, -3.5, np.pi - 0.05
    b0, k0 = _detect_one(x, y, yaw, prior=None)  # no prior: the follower's own heading is assumed
    d0, dyaw0 = _err(b0, k0, x, y, yaw)
    assert np.degrees(dyaw0) > 170.0
    assert d0 > 2.0  # the body origin is put at the wrong end
    b1, k1 = _detect_one(x, y, yaw, prior=np.pi + 0.4)  # a V2V heading 23 deg off still picks the right end
    d1, dyaw1 = _err(b1, k1, x, y, yaw)
    assert np.degrees(dyaw1) < 1.0 and d1 < 0.1


def test_a_revolution_without_points_gives_no_boxes_and_a_malformed_one_a_clear_error() -> None:
    det = detect_revolution(np.zeros((0, 3), np.float32), PARAMS)
    assert len(det) == 0
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        detect_revolution(np.zeros((5, 2)), PARAMS)


def test_walls_facades_poles_and_kerbs_are_not_vehicles_and_a_car_under_a_tree_is() -> None:
    rng = np.random.default_rng(5)
    wall = Box(20.0, 12.0, 2.0, 30.0, 0.3, 4.0, 0.0)
    pole = Box(10.0, -5.0, 2.5, 0.2, 0.2, 5.0, 0.0)
    kerb = Box(15.0, -7.0, 0.06, 20.0, 0.3, 0.12, 0.0)
    car = car_box(18.0, -2.0, 0.1)
    facade_piece = Box(-20.0, 8.0, 3.0, 4.5, 0.4, 6.0, 0.3)  # a car-long piece of a building: a car's side?
    canopy = Box(-12.0, -6.0, 5.0, 6.0, 6.0, 1.5, 0.0)  # a tree crown 4.25-5.75 m up, over a parked car
    parked = car_box(-14.0, -6.0, 0.0)
    pts, _, _ = scan([wall, pole, kerb, car, facade_piece, canopy, parked], rng)
    b = detect_revolution(pts, PARAMS, yaw_prior_rad=0.0)
    assert len(b) == 2
    k = int(np.argmin(b.range_m))
    assert _err(b, 1 - k, 18.0, -2.0, 0.1)[0] < 0.08
    assert _err(b, k, -14.0, -6.0, 0.0)[0] < 0.1  # under the canopy


# --------------------------------------------------------------------------- NEES


def test_relative_pose_nees_is_consistent_against_truth() -> None:
    """Random cars 6-60 m around, random headings, a V2V heading prior 0.2 rad off; the model: EXACT."""
    rng = np.random.default_rng(11)
    params = EXACT
    n = 200
    nees, ranges, faces = [], [], []
    for _ in range(n):
        r, bearing, yaw = rng.uniform(6, 60), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)
        x, y = r * np.cos(bearing), r * np.sin(bearing)
        box = car_box(x, y, yaw)
        pts, _, _ = scan([box], rng, window_deg=window_around(box))
        b = detect_revolution(pts, params, yaw_prior_rad=yaw + rng.normal(0.0, 0.2))
        assert len(b) == 1
        e = np.array([b.origin[0, 0] - x, b.origin[0, 1] - y, (b.yaw_rad[0] - yaw + np.pi) % (2 * np.pi) - np.pi])
        nees.append(float(e @ np.linalg.solve(b.cov[0], e)))
        ranges.append(r)
        faces.append(int(b.n_faces[0]))
    nees = np.array(nees)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert lo <= nees.mean() <= hi, (nees.mean(), lo, hi)
    # per range bin and per number of visible sides: no bin far off (each holds 30-90 samples)
    ranges, faces = np.array(ranges), np.array(faces)
    for sel in [ranges < 30, ranges >= 30, faces == 1, faces == 2]:
        assert 1.5 < nees[sel].mean() < 5.0
    assert np.mean(nees <= chi2.ppf(0.95, 3)) > 0.88


# four roof sensors as the Ford rig's: x, y, roll outward and pitch (the front pair nose-down) in deg
NO_FLOORS = replace(EXACT, fit=replace(EXACT.fit, corner_sigma_m=0.0))  # the ends alone place the width's middle
RIG = ((0.6, 0.55, -10.0, 4.0), (0.6, -0.55, 10.0, 4.0), (-0.6, 0.55, -10.0, 0.0), (-0.6, -0.55, 10.0, 0.0))


def _lateral_terms(x: float, rng: np.random.Generator) -> tuple[float, float]:
    """A car `x` ahead, its rear face seen by the four tilted sensors of RIG, each head at its own random phase (their
    returns merged): the squared lateral error of its body origin and that error's variance, both given the yaw
    error (the yaw's lever out)."""
    y = rng.uniform(-0.3, 0.3)
    box = car_box(x, y, 0.0)
    pts = np.vstack([scan([box], rng, sensor=(sx, sy, 1.9), window_deg=window_around(box, (sx, sy)),
                          azimuth0_deg=rng.uniform(0.0, 360.0), tilt_deg=(roll, pitch))[0]
                     for sx, sy, roll, pitch in RIG])  # fmt: skip
    b = detect_revolution(pts, NO_FLOORS, yaw_prior_rad=0.0)
    k = int(np.argmin(np.hypot(b.origin[:, 0] - x, b.origin[:, 1] - y)))
    c = b.cov[k]
    e_y = b.origin[k, 1] - y - c[1, 2] / c[2, 2] * b.yaw_rad[k]
    return e_y**2, c[1, 1] - c[1, 2] ** 2 / c[2, 2]


def test_a_rear_faces_lateral_error_grows_with_range_as_its_ends_scan_lines_say() -> None:
    """Across the rear face the body is placed by where the returns stop at both ends; four sensors' scan lines
    reach each end with independent phases, so the outermost return is the nearest of four gaps of one ring's
    spacing (which grows with range): its variance is m s^2 / ((m + 1)^2 (m + 2)), not the (s / m)^2 / 12 of evenly
    interleaved lines. The lateral NEES (given the yaw) is chi-square(1) at 12 m and at 40 m, and the claimed std
    grows with range as the error does."""
    rng = np.random.default_rng(5)
    n = 60
    lo, hi = chi2.ppf([0.005, 0.995], n) / n
    sd = {}
    for x in (12.0, 40.0):
        e2, var = np.array([_lateral_terms(x, rng) for _ in range(n)]).T
        assert lo <= np.mean(e2 / var) <= hi, (x, np.mean(e2 / var), lo, hi)
        sd[x] = (np.sqrt(e2.mean()), np.sqrt(var.mean()))
    assert sd[40.0][0] > 2.0 * sd[12.0][0] and sd[40.0][1] > 2.0 * sd[12.0][1], sd


def _seam_scan(x: float, rng: np.random.Generator, closing_mps: float, params=EXACT):
    """A car straight ahead whose rear face is swept in two passes 0.1 s apart (a revolution's seam, or two sensors
    of a rig): the left half at t = 0, the right half at t = 0.1 s, the car `closing_mps` nearer by then. Returns
    (points, firing times, true body origin x at t = 0)."""
    box0 = car_box(x, 0.0, 0.0)
    box1 = car_box(x - 0.1 * closing_mps, 0.0, 0.0)
    p0, _, _ = scan([box0], rng, window_deg=window_around(box0))
    p1, _, _ = scan([box1], rng, window_deg=window_around(box1))
    left, right = p0[p0[:, 1] >= 0.0], p1[p1[:, 1] < 0.0]  # the ground too: both halves of the wedge
    pts = np.vstack([left, right])
    t = np.concatenate([np.zeros(len(left)), np.full(len(right), 0.1)]).astype(np.float32)
    return pts, t


def test_a_face_seen_in_two_passes_is_fitted_as_moving_with_the_firing_times() -> None:
    """Without the times the two halves of the rear face, 0.17 m apart, read as a turned face; with them the
    fit finds the drift and places the body at the cluster's mean firing time (Boxes.t_s), its NEES in chi2(3)."""
    x, v = 20.0, 1.7
    rng = np.random.default_rng(21)
    pts, t = _seam_scan(x, rng, v)
    b0 = detect_revolution(pts, EXACT, yaw_prior_rad=0.0)
    b1 = detect_revolution(pts, EXACT, yaw_prior_rad=0.0, t_rel_s=t)
    assert len(b0) == 1 and len(b1) == 1
    assert np.degrees(abs(b0.yaw_rad[0])) > 3.0  # the shear, read as yaw
    assert np.degrees(abs(b1.yaw_rad[0])) < 0.5
    t_s = float(b1.t_s[0])
    assert 0.02 < t_s < 0.08  # between the passes, weighted by their points
    assert b1.origin[0, 0] == pytest.approx(x - v * t_s, abs=0.03)  # where the car was at t_s
    # NEES against the truth at t_s over seeds, computed here
    nees = []
    for seed in range(30):
        pts, t = _seam_scan(x, np.random.default_rng(100 + seed), v)
        b = detect_revolution(pts, EXACT, yaw_prior_rad=0.0, t_rel_s=t)
        e = np.array([b.origin[0, 0] - (x - v * float(b.t_s[0])), b.origin[0, 1], b.yaw_rad[0]])
        nees.append(float(e @ np.linalg.solve(b.cov[0], e)))
    assert 1.0 < np.mean(nees) < 6.0, np.mean(nees)
    with pytest.raises(InputError, match="one per point"):
        detect_revolution(pts, EXACT, t_rel_s=t[:-1])


def test_a_car_seen_through_its_cabin_only_is_fitted_as_the_cabin() -> None:
    """The lower body hidden (behind a wall as high as the windows): only the cabin box answers. The fit uses the
    model's cabin (shorter, narrower, its centre behind the body's) and flags the box; the body origin lands
    where the truth is, within the cabin's uncertainty."""
    v = PARAMS.vehicle
    x = 14.0
    rng = np.random.default_rng(31)
    c = car_box(x, 0.0, 0.0)
    cabin = Box(c.x + v.cabin_center_x_m, 0.0, 1.2, v.cabin_length_m, v.cabin_width_m, 0.5, 0.0)
    wall = Box(x - 3.0, 0.0, 0.45, 0.2, 6.0, 0.9, 0.0)  # hides everything below 0.9 m of the car
    pts, _, hit = scan([cabin, wall], rng, window_deg=window_around(c))
    pts = pts[hit != 1]  # the wall itself is not what this test is about
    b = detect_revolution(pts, PARAMS, yaw_prior_rad=0.0)
    assert len(b) == 1 and bool(b.cabin_only[0])
    e = np.array([b.origin[0, 0] - x, b.origin[0, 1], b.yaw_rad[0]])
    sd = np.sqrt(np.diag(b.cov[0]))
    assert abs(e[0]) < 3 * sd[0] and abs(e[0]) < 0.3  # not the 1 m of a body fitted to the cabin's rear face
    assert sd[0] > 0.05  # the cabin's model uncertainty is in the covariance


def test_two_cars_merged_into_one_cluster_give_no_box_rather_than_one_between_them() -> None:
    """The lead and a car of its size 2.6 m to its side, 30 m ahead: the clustering merges their returns into one
    cluster wider than any car; no box comes of it (a miss), not a box a metre and a half off."""
    rng = np.random.default_rng(41)
    lead, side = car_box(30.0, 0.0, 0.0), car_box(30.5, -2.6, 0.0)
    pts, _, _ = scan([lead, side], rng, window_deg=window_around(lead, margin_deg=12.0))
    b = detect_revolution(pts, PARAMS, yaw_prior_rad=0.0)
    wide = b.extent_m[:, 1] > PARAMS.vehicle.width_m + PARAMS.fit.extent_slack_m if len(b) else np.zeros(0, bool)
    assert not wide.any()
    for k in range(len(b)):  # whatever boxes there are sit on one of the two cars
        d = min(np.hypot(b.origin[k, 0] - 30.0, b.origin[k, 1]), np.hypot(b.origin[k, 0] - 30.5, b.origin[k, 1] + 2.6))
        assert d < 0.2


# --------------------------------------------------------------------------- association


def _boxes(origins: list[tuple[float, float, float]], sigma_m: float = 0.05, sigma_yaw: float = 0.01) -> Boxes:
    """Hand-built boxes at body origins (x, y, yaw) with a diagonal covariance."""
    k = len(origins)
    o = np.array(origins, dtype=np.float64).reshape(k, 3)
    cov = np.tile(np.diag([sigma_m**2, sigma_m**2, sigma_yaw**2]), (k, 1, 1))
    return Boxes(
        cluster=np.arange(k, dtype=np.int32),
        n_points=np.full(k, 100, dtype=np.int32),
        n_faces=np.full(k, 2, dtype=np.int32),
        range_m=np.hypot(o[:, 0], o[:, 1]),
        center_xy=o[:, :2].copy(),
        yaw_rad=o[:, 2].copy(),
        extent_m=np.tile([4.87, 1.85], (k, 1)),
        top_z_m=np.full(k, 1.48),
        origin=np.column_stack([o[:, :2], np.zeros(k)]),
        cov=cov,
        t_s=np.zeros(k),
        cabin_only=np.zeros(k, dtype=bool),
    )


def _pred(x: float, y: float, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x, y, 0.0]), np.diag([sigma_m**2, sigma_m**2, 0.05**2])


def test_association_with_a_distractor_outside_and_inside_the_gate() -> None:
    params = AssociateParams(confirm_revolutions=1)  # one revolution: no acquisition history
    # the lead at (15, 0), V2V prediction 0.8 m off with sigma 1 m; a same-size distractor in the next lane
    lead, far = (15.0, 0.0, 0.0), (15.0, 7.0, 0.0)
    a = Tracker(params).step(0, _boxes([far, lead]), _pred(15.5, 0.6, 1.0))
    assert a.status == ASSOCIATED and a.index == 1
    assert a.d2[0] > params.gate_d2 >= a.d2[1]
    # the distractor 2.5 m away: inside the 1 m-sigma gate too -> refused, not guessed
    near = (15.0, 2.5, 0.0)
    a = Tracker(params).step(0, _boxes([lead, near]), _pred(15.5, 0.6, 1.0))
    assert a.status == AMBIGUOUS and a.index == -1 and a.n_candidates == 2
    # nothing in the gate
    a = Tracker(params).step(0, _boxes([far]), _pred(15.5, 0.6, 1.0))
    assert a.status == NO_CANDIDATE
    assert Tracker(params).step(0, _boxes([lead]), None).status == NO_PREDICTION


def test_the_track_resolves_an_ambiguity_and_bridges_an_occlusion() -> None:
    params = AssociateParams(max_coast_s=1.0, confirm_revolutions=1)
    tr = Tracker(params)
    dt = 100_000_000  # 10 Hz
    # lead 15 m ahead closing at 1 m/s; associated twice alone (the track gets a velocity)
    for i in range(2):
        a = tr.step(i * dt, _boxes([(15.0 - 0.1 * i, 0.0, 0.0)]), _pred(15.5, 0.6, 1.0))
        assert a.status == ASSOCIATED
    # a distractor 2.5 m away joins the (loose) V2V gate: the track's gate (cm) keeps only the lead
    a = tr.step(2 * dt, _boxes([(15.0, 2.5, 0.0), (14.8, 0.0, 0.0)]), _pred(15.5, 0.6, 1.0))
    assert a.status == ASSOCIATED and a.index == 1
    # occluded for 5 revolutions (no V2V either): misses, the track coasts
    for i in range(3, 8):
        assert tr.step(i * dt, _boxes([]), None).status == NO_CANDIDATE
    # back, with V2V lost: the track alone associates it where the constant velocity put it
    a = tr.step(8 * dt, _boxes([(14.2, 0.0, 0.0), (14.2, 3.0, 0.0)]), None)
    assert a.status == ASSOCIATED and a.index == 0
    # after more than max_coast_s without the lead and without V2V: no prediction left
    assert tr.step(8 * dt + 1_100_000_000, _boxes([(14.2, 0.0, 0.0)]), None).status == NO_PREDICTION


def test_yaw_prior_comes_from_v2v_then_from_the_track() -> None:
    tr = Tracker(AssociateParams(confirm_revolutions=1))
    assert tr.yaw_prior(0, None) is None
    assert tr.yaw_prior(0, (np.array([1.0, 2.0, 0.3]), np.eye(3))) == 0.3
    tr.step(0, _boxes([(10.0, 0.0, 2.9)]), (np.array([10.0, 0.0, 2.8]), np.eye(3)))
    assert tr.yaw_prior(100_000_000, None) == pytest.approx(2.9)


# --------------------------------------------------------------------------- V2V, relative and perceived poses


def _trajectory(t_s: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, cov=None) -> Trajectory:
    p = np.column_stack([x, y, np.zeros_like(x)])
    return Trajectory((t_s * 1e9).astype(np.int64), p, geo.quat_from_yaw(yaw), cov)


def test_v2v_latency_loss_and_extrapolation() -> None:
    t = np.arange(0, 10, 0.2)  # 5 Hz broadcast, 10 m/s along x
    smart = _trajectory(t, 10.0 * t, np.zeros_like(t), np.zeros_like(t))
    link = V2VParams(latency_s=0.15, loss_fraction=0.3, max_age_s=1.0)
    stream = receive(smart, link, np.random.default_rng(0))
    assert 0.6 * len(t) < len(stream.sent_ns) < 0.8 * len(t)
    assert np.all(stream.arrival_ns - stream.sent_ns == 150_000_000)
    q = np.array([5.05, 7.33]) * 1e9
    ok, pose, cov = predict(stream, q.astype(np.int64), link)
    assert ok.all()
    assert pose[:, 0] == pytest.approx(10.0 * q * 1e-9, abs=1e-6)  # constant velocity: exact
    assert np.all(cov[:, 0, 0] > 0)  # grows with the extrapolated time
    ok, _, _ = predict(stream, np.array([0, 20_000_000_000]), link)  # before the first arrival, far past the last
    assert not ok.any()


def test_v2v_extrapolation_error_is_what_its_covariance_says_under_acceleration() -> None:
    # the lead brakes at exactly accel_sigma_mps2 from 15 m/s, broadcasting at 100 Hz, 0.1 s of latency: the
    # secant velocity over the 0.2 s baseline holds 0.1 s before the last message, so the extrapolation is
    # a d (0.2 + d) / 2 ahead of the truth, which is the claimed std along x (the message itself exact)
    a = 1.5
    t = np.arange(0, 5, 0.01)
    smart = _trajectory(t, 15.0 * t - 0.5 * a * t**2, np.zeros_like(t), np.zeros_like(t))
    link = V2VParams(latency_s=0.1, accel_sigma_mps2=a)
    stream = receive(smart, link, np.random.default_rng(0))
    q = np.array([1.003, 2.5, 3.71])
    ok, pose, cov = predict(stream, (q * 1e9).astype(np.int64), link)
    assert ok.all()
    err = pose[:, 0] - (15.0 * q - 0.5 * a * q**2)
    np.testing.assert_allclose(err, np.sqrt(cov[:, 0, 0]), rtol=0.02)
    # a message's own covariance enters through the extrapolation's lever: p_i (1 + d/span) - p_prev d/span
    noisy = replace(smart, cov=np.tile(np.diag([0.04, 0.01, 0.0, 0.0, 0.0, 1e-4]), (len(t), 1, 1)))
    _ok, _p, cov_n = predict(receive(noisy, link, np.random.default_rng(0)), (q * 1e9).astype(np.int64), link)
    d = q - (np.floor(q * 100 + 1e-9) / 100 - 0.1)  # the last message arrived: sent 0.1 s before
    lever = d / 0.2
    np.testing.assert_allclose(cov_n[:, 0, 0] - cov[:, 0, 0], 0.04 * ((1 + lever) ** 2 + lever**2), rtol=1e-6)


@pytest.mark.parametrize("slope", [0.0, 0.04, -0.04])
def test_the_body_origin_height_comes_from_the_road_under_the_car(slope: float) -> None:
    # the generator's body origin is on the road (PARAMS: box bottom at the origin); the road under a car 40 m
    # ahead is 1.6 m off the follower's plane on a 4 % grade; its roof's highest return is a ring spacing (0.7 m
    # at 40 m) or less below the roof, so the roof would place the origin up to that far off
    for x in (12.0, 25.0, 40.0):
        b, k = _detect_one(x, 2.0, 0.1, slope=slope)
        assert b.origin[k, 2] == pytest.approx(slope * x, abs=0.05), (x, b.origin[k, 2])
    assert b.top_z_m[k] < slope * 40.0 + 1.48 - 0.2  # the roof's estimate at 40 m


def test_a_tilted_follower_is_perceived_at_its_height_through_its_own_tilt() -> None:
    from scipy.spatial.transform import Rotation

    # the follower pitched 1 deg nose-down and rolled 0.5 deg (the road's grade and camber), the lead 30 m ahead
    # and 1 m left in its body frame, 0.2 m lower (a body-frame measurement), turned 10 deg
    roll, pitch, yaw = np.radians([0.5, 1.0, 25.0])
    r_c = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    p_c = np.array([100.0, 50.0, 3.0])
    p_cs = np.array([30.0, 1.0, -0.2])
    rel_yaw = np.radians(10.0)
    p_s = p_c + r_c.apply(p_cs)
    r_s = r_c * Rotation.from_euler("z", rel_yaw)
    yaw_s = r_s.as_euler("ZYX")[0]
    rel = np.array([[p_cs[0], p_cs[1], rel_yaw]])
    rel_cov = np.diag([0.05**2, 0.08**2, np.radians(0.3) ** 2])[None]
    tilt_var = np.radians([[0.1, 0.2]]) ** 2
    args = (np.array([7]), p_s[None], geo.quat_from_yaw(np.array([yaw_s])), None, rel, np.array([p_cs[2]]), rel_cov)
    out = perceived_poses(*args, z_sigma_m=0.01, follower_tilt=(np.array([[roll, pitch]]), tilt_var))
    np.testing.assert_allclose(out.p[0], p_c, atol=0.005)  # small-angle yaw coupling: ~1e-4 rad x 30 m
    np.testing.assert_allclose(geo.rpy_from_quat(out.q)[0], [roll, pitch, yaw], atol=2e-4)
    assert out.cov[0, 2, 2] == pytest.approx(0.01**2 + 30.0**2 * tilt_var[0, 1] + 1.0**2 * tilt_var[0, 0])
    level = perceived_poses(*args, z_sigma_m=0.01)  # both vehicles taken as level: z off by 30 m x sin(1 deg)
    assert level.p[0, 2] - p_c[2] == pytest.approx(-30.0 * np.sin(pitch), abs=0.02)


def test_relative_and_perceived_pose_invert_each_other_and_match_monte_carlo() -> None:
    rng = np.random.default_rng(2)
    follower = np.array([[100.0, 50.0, 0.4]])
    smart = np.array([[112.0, 57.0, 0.6]])
    cov_c = np.diag([2.5**2, 2.5**2, np.radians(3) ** 2])[None]
    cov_s = np.diag([0.3**2, 0.2**2, np.radians(2) ** 2])[None]
    rel, _ = se2.relative(follower, cov_c, smart, cov_s)
    back, _ = se2.follower_from_relative(smart, np.zeros((1, 3, 3)), rel, np.zeros((1, 3, 3)))
    assert back[0] == pytest.approx(follower[0])
    # Monte Carlo of the perceived pose from a noisy relative pose and a noisy smart pose
    rel_cov = np.diag([0.05**2, 0.08**2, np.radians(1.0) ** 2])[None]
    n = 40000
    rs = rel + rng.multivariate_normal(np.zeros(3), rel_cov[0], n)
    ss = smart + rng.multivariate_normal(np.zeros(3), cov_s[0], n)
    samples, _ = se2.follower_from_relative(ss, np.zeros((n, 3, 3)), rs, np.zeros((n, 3, 3)))
    _, cov_lin = se2.follower_from_relative(smart, cov_s, rel, rel_cov)
    d = samples - follower
    d[:, 2] = geo.wrap_angle(d[:, 2])
    np.testing.assert_allclose(np.cov(d.T), cov_lin[0], rtol=0.05, atol=1e-6)
    # the 3-D perceived pose (PoseWithCovarianceStamped-shaped): same x, y, yaw, covariance in ROS order
    p_s = np.array([[112.0, 57.0, 3.0]])
    q_s = geo.quat_from_yaw(np.array([0.6]))
    cov6 = np.zeros((1, 6, 6))
    cov6[0][np.ix_([0, 1, 5], [0, 1, 5])] = cov_s[0]
    out = perceived_poses(np.array([7]), p_s, q_s, cov6, rel, np.array([0.0]), rel_cov)
    assert out.p[0, :2] == pytest.approx(follower[0, :2])
    assert geo.yaw_from_quat(out.q)[0] == pytest.approx(0.4)
    assert out.p[0, 2] == pytest.approx(3.0)
    np.testing.assert_allclose(out.cov[0][np.ix_([0, 1, 5], [0, 1, 5])], cov_lin[0])
    assert out.cov[0, 2, 2] == pytest.approx(1.0)  # z: the box fit does not see it


# --------------------------------------------------------------------------- scoring


def test_detection_scoring_counts_wrong_associations_misses_and_nees_per_range_bin() -> None:
    truth = np.array([[10.0, 0, 0], [12, 0, 0], [30, 0, 0], [31, 0, 0], [33, 0, 0]])
    est = truth + np.array([[0.1, 0, 0], [0, 0, 0], [5.0, 0, 0], [0, 0, 0], [0, -0.2, 0]])
    cov = np.tile(np.diag([0.01, 0.01, 0.01]), (5, 1, 1))
    visible = np.array([True, True, True, True, False])
    associated = np.array([True, False, True, False, True])
    near, far = score_detections(truth, visible, associated, est, cov, np.array([0.0, 20.0, 40.0]))
    assert (near.visible, near.associated, near.wrong, near.missed) == (2, 1, 0, 1)
    assert (far.visible, far.associated, far.wrong, far.missed) == (2, 2, 1, 1)
    assert near.rmse_xy_m == pytest.approx(0.1) and near.nees_mean == pytest.approx(1.0)
    assert far.rmse_xy_m == pytest.approx(0.2) and far.nees_mean == pytest.approx(4.0)


# --------------------------------------------------------------------------- a sequence: acquisition, occlusion


def _drive(
    moving: bool, n_rev: int = 80, occluded=range(40, 45), seed: int = 4
) -> tuple[np.ndarray, list[Boxes], Trajectory, Trajectory, np.ndarray, np.ndarray]:
    """A follower behind the lead (15 m, same speed) past rows of parked cars of the lead's size and an
    oncoming car; boxes as a detector would give them (truth + noise, each with its covariance). The follower's
    estimate is metres off (a slowly drifting bias) with a 2.5 m sigma. Returns (t_ns, boxes per revolution,
    follower estimate, smart truth, true relative pose of the lead (N, 3), lead visible (N,))."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_rev) * 0.1
    speed = 10.0 if moving else 0.0
    fx = speed * t
    parked = [(x, side * 5.5) for x in np.arange(-60.0, 140.0, 6.5) for side in (-1, 1)]
    boxes, truth_rel, visible = [], [], []
    sigma = 0.05
    for i, ti in enumerate(t):
        objects = [(fx[i] + 15.0 - 0.5 * ti, 0.0, 0.0)]  # the lead, closing at 0.5 m/s
        objects += [(x, y, 0.0) for x, y in parked] + [(120.0 - 10.0 * ti, -3.0, np.pi)]
        rel = [(x - fx[i], y, yaw) for x, y, yaw in objects]
        truth_rel.append(rel[0])
        vis = [k for k, (x, y, _) in enumerate(rel) if np.hypot(x, y) < 50.0 and not (k == 0 and i in occluded)]
        visible.append(0 in vis)
        noisy = [
            (x + rng.normal(0, sigma), y + rng.normal(0, sigma), yaw + rng.normal(0, 0.01))
            for x, y, yaw in (rel[k] for k in vis)
        ]
        boxes.append(_boxes(noisy, sigma, 0.01))
    t_ns = (t * 1e9).astype(np.int64) + 1_000_000_000
    bias = np.column_stack([2.0 + 0.1 * t, -1.5 + 0.05 * t])
    cov = np.tile(np.diag([2.5**2, 2.5**2, 0.0, 0.0, 0.0, np.radians(1.0) ** 2]), (n_rev, 1, 1))
    fp = np.column_stack([fx + bias[:, 0], bias[:, 1], np.zeros(n_rev)])
    follower_est = Trajectory(t_ns, fp, geo.quat_from_yaw(np.zeros(n_rev)), cov)
    st = np.arange(-5, n_rev + 5) * 0.1  # the smart vehicle broadcasts at 10 Hz from before the first revolution
    sx = speed * st + 15.0 - 0.5 * st
    smart = Trajectory(
        (st * 1e9).astype(np.int64) + 1_000_000_000, np.column_stack([sx, 0 * st, 0 * st]), geo.quat_from_yaw(0 * st)
    )
    return t_ns, boxes, follower_est, smart, np.array(truth_rel), np.array(visible)


def test_sequence_acquires_the_lead_among_parked_cars_never_a_wrong_one_and_bridges_an_occlusion() -> None:
    from toolkit.detect.run import associate_sequence

    t_ns, boxes, est, smart, truth_rel, visible = _drive(moving=True)
    # the smart vehicle drives at constant velocity: extrapolating its broadcast is exact (no error growth)
    link = V2VParams(latency_s=0.05, loss_fraction=0.2, accel_sigma_mps2=1e-3, yaw_accel_sigma_rps2=1e-4)
    stream = receive(smart, link, np.random.default_rng(1))
    out = associate_sequence(t_ns, boxes, est, stream, link, AssociateParams())
    assoc = out.associated
    err = np.hypot(*(out.rel[assoc, :2] - truth_rel[assoc, :2]).T)
    assert np.all(err < 0.5), "a wrong association"  # the parked cars are 5.5 m off
    # parked cars share the loose V2V gate with the lead: the gate alone would refuse every revolution
    in_gate = [int((gate_d2(b, out.predicted[i], out.predicted_cov[i]) <= 13.82).sum()) for i, b in enumerate(boxes)]
    assert min(in_gate[:40]) >= 2
    first = int(np.flatnonzero(assoc)[0])
    assert first <= AssociateParams().confirm_revolutions + 1  # acquired after the confirmation revolutions
    assert assoc[first:].sum() == visible[first:].sum()  # then every visible revolution, through the occlusion
    assert assoc[45] and not assoc[40:45].any()
    # the perceived follower poses against the follower's truth: T_W^C from the smart pose and the detection
    fx_true = 10.0 * (out.perceived.t_ns - 1_000_000_000) * 1e-9
    e = np.column_stack(
        [out.perceived.p[:, 0] - fx_true, out.perceived.p[:, 1], geo.wrap_angle(geo.yaw_from_quat(out.perceived.q))]
    )
    c = out.perceived.cov[:, [[0], [1], [5]], [[0, 1, 5]]]
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(c, e[..., None])[..., 0])
    lo, hi = chi2.ppf([0.005, 0.995], 3 * len(nees)) / len(nees)
    assert lo <= nees.mean() <= hi, nees.mean()


def test_sequence_standing_still_next_to_parked_cars_is_refused_not_guessed() -> None:
    from toolkit.detect.run import associate_sequence

    t_ns, boxes, est, smart, _, _ = _drive(moving=False, n_rev=30, occluded=range(0, 30))
    link = V2VParams()
    stream = receive(smart, link, np.random.default_rng(1))
    out = associate_sequence(t_ns, boxes, est, stream, link, AssociateParams())
    # the lead is hidden the whole time and a parked car sits inside the 2.5 m-sigma gate, motionless like the
    # prediction's error: nothing tells them apart, so nothing is associated
    assert not out.associated.any()
    assert len(out.perceived) == 0


def test_detect_sequence_on_ray_cast_revolutions() -> None:
    """The whole module: points -> boxes (heading prior from V2V) -> association -> perceived poses."""
    from toolkit.detect.run import detect_sequence

    rng = np.random.default_rng(8)
    n = 8
    t = np.arange(n) * 0.1
    revs, truth = [], []
    for ti in t:  # follower at x = 10 t, lead 14 m ahead heading 5 deg left, a parked car, an oncoming car
        lead = (14.0, 0.4, np.radians(5.0))
        boxes = [car_box(*lead), car_box(20.0 - 10.0 * ti, 5.5, 0.0), car_box(40.0 - 20.0 * ti, -3.5, np.pi)]
        pts, _, _ = scan(boxes, rng)
        revs.append((int(ti * 1e9) + 1_000_000_000, pts))
        truth.append(lead)
    t_ns = np.array([r[0] for r in revs])
    fx = 10.0 * t
    est = Trajectory(
        t_ns,
        np.column_stack([fx + 1.0, -0.8 + 0 * t, 0 * t]),
        geo.quat_from_yaw(0 * t),
        np.tile(np.diag([2.0**2, 2.0**2, 1.0, 1.0, 1.0, np.radians(1.0) ** 2]), (n, 1, 1)),
    )
    st = np.arange(-3, n + 3) * 0.1
    smart = Trajectory(
        (st * 1e9).astype(np.int64) + 1_000_000_000,
        np.column_stack([10.0 * st + 14.0, 0.4 + 0 * st, 0 * st]),
        geo.quat_from_yaw(np.full(len(st), np.radians(5.0))),
    )
    link = V2VParams(latency_s=0.05)
    out = detect_sequence(revs, est, receive(smart, link, np.random.default_rng(0)), PARAMS, link, AssociateParams())
    assert out.n_boxes.min() >= 2
    assoc = out.associated
    assert assoc.sum() >= n - AssociateParams().confirm_revolutions
    err = out.rel[assoc] - np.array(truth)[assoc]
    assert np.abs(err[:, :2]).max() < 0.1 and np.degrees(np.abs(geo.wrap_angle(err[:, 2]))).max() < 1.0
    # perceived follower: x = 10 t, y = 0, yaw = 0 (the estimate was 1 m and 0.8 m off)
    px = 10.0 * (out.perceived.t_ns - 1_000_000_000) * 1e-9
    assert np.abs(out.perceived.p[:, 0] - px).max() < 0.1 and np.abs(out.perceived.p[:, 1]).max() < 0.1
