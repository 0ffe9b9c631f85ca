"""The cached LiDAR scenario (issue 13): the scenario keys, the distractor density, one cached MCAP per key set."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.config import config_from_dict
from toolkit.errors import ConfigError


@pytest.fixture(scope="module")
def scenario():
    from toolkit.ford.scenario import generate_scenario

    return generate_scenario(30.0, seed=2)


def test_distractor_density_scales_parked_and_oncoming_cars(scenario):
    from toolkit.ford.scene import Scene

    base, same, none, dense = (Scene(scenario, distractors=m) for m in (1.0, 1.0, 0.0, 2.0))
    default = Scene(scenario)  # 1.0 is the generator's own: the same draws as without the knob
    for s in (same, default):
        np.testing.assert_array_equal(s.parked.bottom, base.parked.bottom)
        np.testing.assert_array_equal(s.traffic.s0_m, base.traffic.s0_m)
        np.testing.assert_array_equal(s.static.center, base.static.center)
    assert len(none.parked) == 0 and len(none.traffic.ids) == 0
    assert len(base.parked) > 10 and len(base.traffic.ids) > 3
    # twice the density: ~0.9 of the parking slots filled instead of 0.45, twice the oncoming cars per km
    assert 1.5 * len(base.parked) < len(dense.parked)
    per_m = [len(s.traffic.s0_m) / s.traffic.s0_m.max() for s in (base, dense)]
    assert 1.6 < per_m[1] / per_m[0] < 2.5
    # the rest of the scene (buildings, poles, trees) does not depend on it: same ground
    np.testing.assert_array_equal(dense.ground.down_m, base.ground.down_m)


def test_distractor_density_errors(scenario, tmp_path):
    from typer.testing import CliRunner

    from toolkit.cli import app
    from toolkit.ford.scene import Scene

    with pytest.raises(ConfigError, match=r"distractor density -1\.0 is out of range"):
        Scene(scenario, distractors=-1.0)
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "o"), "--duration", "1", "--lidar", "red",
                                 "--distractors", "11"])  # fmt: skip
    assert r.exit_code == 2 and "distractor density 11.0 is out of range" in r.output
    assert not (tmp_path / "o").exists()


def test_scenario_keys_are_checked():
    cfg = config_from_dict({"input": {"scenario_lidar": "red,green", "scenario_distractors": 0.5}})
    assert cfg.input.scenario_lidar == "red,green" and cfg.input.scenario_distractors == 0.5
    assert config_from_dict({}).input.scenario_lidar == "none"
    with pytest.raises(ConfigError, match=r"input\.scenario_lidar: unknown sensor 'purple'"):
        config_from_dict({"input": {"scenario_lidar": "red,purple"}})
    with pytest.raises(ConfigError, match=r"input\.scenario_distractors"):
        config_from_dict({"input": {"scenario_distractors": -0.1}})


def test_scenario_names_keep_the_default_and_separate_the_variants():
    from toolkit.fuse.cache import scenario_name

    assert scenario_name(300.0, 0) == "default-s0-d300"  # the embedded default's cache file as it always was
    names = {
        scenario_name(60.0, 0, ("red",)),
        scenario_name(60.0, 0, ("red", "blue", "green", "yellow")),
        scenario_name(60.0, 0, ("red",), 2.0),
        scenario_name(60.0, 1, ("red",)),
        scenario_name(30.0, 0, ("red",)),
    }
    names.add(scenario_name(60.0, 0, ("red",), lidar_vehicle=1))  # the follower's LiDAR: vehicle 1 when it follows
    assert len(names) == 6 and scenario_name(60.0, 0, ("red",), 0.5) == "lidar-v2-packets-red-x0.5-s0-d60"


def test_lidar_scenario_is_generated_once_per_key_set_and_reused(tmp_path, monkeypatch):
    """A sweep whose cells differ in the scenario keys prepares one input per cell group, each from its own
    cached MCAP (with the follower's LiDAR packets and /tf_static, and no smart-vehicle LiDAR); preparing again
    reuses the files."""
    from mcap.reader import make_reader

    from toolkit.config import config_to_dict
    from toolkit.fuse.cache import default_scenario_mcap
    from toolkit.perceive.revolutions import lidar_topics
    from toolkit.sweep.recipe import parse_recipe
    from toolkit.sweep.run import _input_group, prepare_shared

    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))
    recipe = parse_recipe(
        {
            "input": {"scenario_duration_s": 2.0, "scenario_seed": 4, "scenario_lidar": "red",
                      "scenario_distractors": [1.0, 0.0]},
            "perception": {"sigma_m": [0.3, 0.6]},
        }
    )  # fmt: skip
    configs = {}
    for cell in recipe.cells:  # as run_sweep groups its cells: by the [input] section
        configs.setdefault(_input_group(config_to_dict(cell.config)), cell.config)
    assert len(recipe.cells) == 4 and len(configs) == 2
    shared, bad = prepare_shared(None, configs)
    assert not bad
    files = sorted((tmp_path / "cache").glob("*.mcap"))
    stems = [f.name.rsplit("-", 1)[0] for f in files]
    assert stems == ["lidar-v2-packets-red-x0-s4-d2", "lidar-v2-packets-red-x1-s4-d2"]
    a, b = (shared[g] for g in configs)
    assert {a.mcap, b.mcap} == {str(f) for f in files} and "LiDAR scenario" in a.source
    with open(files[0], "rb") as fh:
        summary = make_reader(fh).get_summary()
    channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert lidar_topics(channels, 2) == ["/v2/lidar_red_scan"] and lidar_topics(channels, 1) == []
    assert "/v2/tf_static" in channels and not [t for t in channels if t.startswith("/v1/") and "lidar" in t]
    np.testing.assert_array_equal(a.follower_truth.t_ns, b.follower_truth.t_ns)  # the same drive
    stamp = [f.stat().st_mtime_ns for f in files]
    calls = []
    import toolkit.ford.synth as synth

    monkeypatch.setattr(synth, "write_ford_bags", lambda *a, **k: calls.append(a))
    again = default_scenario_mcap(2.0, 4, lidar=("red",))  # the follower (vehicle 2) by default
    assert again == files[1] and [f.stat().st_mtime_ns for f in files] == stamp and not calls


def test_lidar_bags_are_the_same_bytes_on_one_or_two_cores(tmp_path, monkeypatch):
    """synth --lidar writes the second vehicle's bag in a forked worker when there are two cores; every random draw
    is seeded per vehicle and sensor, so one core (both bags in this process) writes the same bytes."""
    import os

    from toolkit.ford.synth import write_ford_bags

    two = write_ford_bags(tmp_path / "two", duration_s=1.0, seed=6, lidar=("red",), distractors=1.5)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    one = write_ford_bags(tmp_path / "one", duration_s=1.0, seed=6, lidar=("red",), distractors=1.5)
    assert two.lidar_scans == one.lidar_scans and two.lidar_scans[2]["/lidar_red_scan"] >= 7
    for v in (1, 2):
        assert two.bags[v].read_bytes() == one.bags[v].read_bytes()


def test_follower_only_lidar_sensors_split_over_two_cores_write_the_same_bytes(tmp_path, monkeypatch):
    """With LiDAR on one vehicle only, the second half of its sensors is cast in a forked worker (two cores); each
    sensor's draws are its own, so one core writes the same bytes."""
    import os

    import toolkit.ford.lidar_write as lw
    from toolkit.ford.synth import write_ford_bags

    started = []
    real = lw._ScanWorker.__init__

    def spy(self, scheds, sensors, *a):
        real(self, scheds, sensors, *a)
        started.append((list(sensors), self.proc is not None))

    monkeypatch.setattr(lw._ScanWorker, "__init__", spy)
    colors = ("red", "blue", "yellow")
    two = write_ford_bags(tmp_path / "two", duration_s=1.0, seed=7, lidar=colors, lidar_vehicles=(2,))
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    one = write_ford_bags(tmp_path / "one", duration_s=1.0, seed=7, lidar=colors, lidar_vehicles=(2,))
    assert started == [([1, 2], True), ([], False)]  # red here, blue and yellow in the worker; then all here
    assert set(two.lidar_scans[2]) == {"/lidar_red_scan", "/lidar_blue_scan", "/lidar_yellow_scan"}
    assert two.lidar_scans == one.lidar_scans and min(two.lidar_scans[2].values()) >= 7
    assert two.bags[2].read_bytes() == one.bags[2].read_bytes()


def test_follower_only_lidar_bags_are_the_plain_smart_bag_and_the_same_follower_bag(tmp_path):
    """lidar_vehicles=(2,): the smart vehicle's bag is byte for byte its bag without LiDAR, the follower's the
    same bytes as when both vehicles carry LiDAR (every draw is seeded per vehicle and sensor)."""
    from toolkit.ford.synth import write_ford_bags

    both = write_ford_bags(tmp_path / "both", duration_s=1.0, seed=6, lidar=("red",), distractors=1.5)
    plain = write_ford_bags(tmp_path / "plain", duration_s=1.0, seed=6)
    mine = write_ford_bags(tmp_path / "mine", duration_s=1.0, seed=6, lidar=("red",), distractors=1.5,
                           lidar_vehicles=(2,))  # fmt: skip
    assert mine.bags[1].read_bytes() == plain.bags[1].read_bytes()
    assert mine.bags[2].read_bytes() == both.bags[2].read_bytes()
    assert mine.lidar_scans == {2: both.lidar_scans[2]}
    assert mine.bags[1].stat().st_size < both.bags[1].stat().st_size / 5
    with pytest.raises(ConfigError, match=r"lidar_vehicles \(3,\) must name vehicle 1"):
        write_ford_bags(tmp_path / "bad", duration_s=1.0, lidar=("red",), lidar_vehicles=(3,))
    assert not (tmp_path / "bad").exists()


def test_cached_lidar_scenario_smart_bag_has_no_lidar_follower_all_four(tmp_path, monkeypatch):
    """The cached `--lidar all` scenario: the follower's four sensors' packets (VelodyneScan, as recorded) and
    /tf_static, each revolution a full cloud when decoded; nothing of LiDAR for the smart vehicle (no scans,
    /ground_truth/objects, no LiDAR in its /tf_static: body -> imu, gps only)."""
    from toolkit.ford.lidar_rig import COLORS
    from toolkit.fuse.cache import default_scenario_mcap
    from toolkit.perceive.revolutions import iter_sensor_revolutions, mcap_channels

    monkeypatch.setenv("TOOLKIT_CACHE_DIR", str(tmp_path / "cache"))
    path = default_scenario_mcap(1.5, 5, lidar=COLORS)
    assert path.name.startswith("lidar-v2-packets-red+blue+green+yellow-x1-s5-d1.5-")
    channels = mcap_channels(path)
    scans = sorted(t for t, ty in channels.items() if ty.endswith("VelodyneScan"))
    assert scans == sorted(f"/v2/lidar_{c}_scan" for c in COLORS)
    assert "/v2/tf_static" in channels and "/v2/ground_truth/objects" in channels
    assert not [t for t in channels if "pointcloud" in t]
    smart = sorted(t for t in channels if t.startswith("/v1/"))
    assert "/v1/pose_ground_truth" in smart and not [t for t in smart if "lidar" in t or "objects" in t]
    from mcap.reader import make_reader

    from toolkit.ros.typestores import ros2_typestore

    with open(path, "rb") as f:
        (_s, _c, m), *_ = make_reader(f).iter_messages(["/v1/tf_static"])
    tf = ros2_typestore().deserialize_cdr(m.data, "tf2_msgs/msg/TFMessage").transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in tf] == [("v1/body", "v1/imu"), ("v1/body", "v1/gps")]
    counts: dict[str, list[int]] = {}
    for rev in iter_sensor_revolutions(path, 2, 0, 2**62):
        counts.setdefault(rev.frame, []).append(len(rev.xyz_m))
    assert sorted(counts) == sorted(f"lidar_{c}" for c in COLORS)
    for frame, n in counts.items():  # ~10 Hz, each revolution ~20-50 k points of an HDL-32E
        assert 13 <= len(n) <= 16 and min(n) > 10_000, (frame, n)


def test_packets_and_points_give_the_same_revolutions(tmp_path):
    """The reader decodes a packets MCAP (the cache's form) into what the points MCAP holds: the same points per
    revolution (float32), stamps, and firing times on the stamp's clock (convert moves the header to GPS time
    but copies the packets, whose stamps stay on the host clock; velodyne_pointcloud's `time` is within a packet
    of the last packet's stamp)."""
    from toolkit.ford.convert import ConvertOptions, convert
    from toolkit.ford.synth import write_ford_bags
    from toolkit.perceive.revolutions import iter_sensor_revolutions

    res = write_ford_bags(tmp_path / "bags", duration_s=1.0, seed=8, lidar=("blue",), lidar_vehicles=(2,))
    assert abs(res.host_minus_gps_ns[2]) > 10_000_000  # the clocks differ: a mixed-up stamp shows
    revs = {}
    for form in ("packets", "points"):
        convert(sorted(res.bags.values()), tmp_path / f"{form}.mcap", ConvertOptions(lidar=form))
        revs[form] = list(iter_sensor_revolutions(tmp_path / f"{form}.mcap", 2, 0, 2**62))
    assert len(revs["packets"]) == len(revs["points"]) >= 7
    for a, b in zip(revs["packets"], revs["points"], strict=True):
        assert a.t_ns == b.t_ns and a.frame == b.frame == "lidar_blue" and len(a.xyz_m) == len(b.xyz_m) > 10_000
        np.testing.assert_allclose(a.xyz_m, b.xyz_m, atol=1e-4)  # float32 in the cloud and the body move: 0.1 mm
        np.testing.assert_allclose(a.intensity, b.intensity)
        np.testing.assert_allclose(a.t_rel_s, b.t_rel_s, atol=6e-4)  # less than one packet (0.553 ms)
        assert -0.101 < a.t_rel_s.min() < -0.09 and a.t_rel_s.max() < 6e-4


def test_the_lidar_recipe_pins_the_scenario():
    from pathlib import Path

    from toolkit.config import load_config
    from toolkit.sweep.recipe import load_recipe

    path = Path(__file__).resolve().parents[1] / "recipes" / "lidar.toml"
    cfg = load_config(path)  # what `toolkit fuse --recipe recipes/lidar.toml` runs
    ic = cfg.input
    assert (ic.scenario_duration_s, ic.scenario_lidar, ic.scenario_distractors) == (60.0, "all", 1.0)
    assert (cfg.raw_noise.sigma_m, cfg.raw_noise.gamma_deg) == (2.5, 0.0)  # Table I
    assert len(load_recipe(path).cells) >= 1
