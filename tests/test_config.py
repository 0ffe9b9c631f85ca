"""The typed fuse configuration: TOML loading, --set overrides, validation naming the key, round trips."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import pytest

from toolkit.config import (
    FuseConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
    set_dotted,
    write_config_toml,
)
from toolkit.errors import ConfigError, OutputExistsError

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_defaults_are_the_papers_table1_setting():
    cfg = load_config(None, [])
    assert cfg == FuseConfig()
    assert (cfg.input.smart_vehicle, cfg.input.follower_vehicle) == (1, 2)
    assert (cfg.raw_noise.sigma_m, cfg.raw_noise.gamma_deg) == (2.5, 0.0)
    assert (cfg.perception.sigma_m, cfg.perception.gamma_deg, cfg.perception.max_dt_s) == (0.3, 10.0, 0.1)
    assert cfg.perception.smart_pose == "ground_truth" and math.isinf(cfg.perception.max_range_m)
    assert cfg.node2.raw_fusion == "relative" and cfg.evaluate.align == "posyaw"
    assert len(cfg.node1.pose0_config) == 15 and len(cfg.node1.process_noise_covariance) == 15


def test_shipped_default_recipe_equals_the_defaults():
    assert load_config(RECIPES / "fuse_default.toml", []) == FuseConfig()


def _field_docs(cls: type, prefix: str = "") -> dict[str, str]:
    """Dotted key -> its description (the field's metadata)."""
    out: dict[str, str] = {}
    for f in dataclasses.fields(cls):
        sub = getattr(cls(), f.name)
        out.update(
            _field_docs(type(sub), f"{prefix}{f.name}.")
            if dataclasses.is_dataclass(sub)
            else {prefix + f.name: f.metadata.get("doc")}
        )
    return out


def test_every_key_is_documented():
    docs = _field_docs(FuseConfig)
    flat = {f"{s}.{k}" for s, sub in config_to_dict(FuseConfig()).items() if isinstance(sub, dict) for k in sub}
    assert flat | {"seed"} == set(docs)
    assert all(docs.values())


def test_toml_round_trip_including_inf(tmp_path):
    cfg = load_config(None, ["perception.max_range_m=80", "node2.pose1_rejection_threshold=5", "seed=7"])
    out = write_config_toml(tmp_path / "run.config.toml", cfg)
    text = out.read_text()
    assert config_from_dict(tomllib.loads(text)) == cfg
    assert "inf" in text  # the other thresholds stay unlimited, written as TOML's inf
    assert load_config(out, []) == cfg
    with pytest.raises(OutputExistsError):
        write_config_toml(out, cfg, force=False)


def test_recipe_then_overrides(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text(
        "seed = 3\n[perception]\nsigma_m = 0.9\ngamma_deg = 15\n[decimate]\nraw_keep_every = 2\n"
        "[sweep]\nname = 'ignored by fuse'\n"
    )
    cfg = load_config(recipe, ["perception.sigma_m=0.6", "perception.smart_pose=raw", "node2.raw_fusion='absolute'"])
    assert cfg.seed == 3 and cfg.decimate.raw_keep_every == 2
    assert cfg.perception.sigma_m == 0.6 and cfg.perception.gamma_deg == 15.0  # int accepted for a float
    assert isinstance(cfg.perception.gamma_deg, float)
    assert cfg.perception.smart_pose == "raw" and cfg.node2.raw_fusion == "absolute"


def test_parse_override_uses_toml_value_syntax():
    assert parse_override("a.b=1") == ("a.b", 1)
    assert parse_override("a.b = 2.5") == ("a.b", 2.5)
    assert parse_override("a.b=true") == ("a.b", True)
    assert parse_override("a.b=[true, false]") == ("a.b", [True, False])
    assert parse_override("a.b=inf")[1] == math.inf
    assert parse_override('a.b="x y"') == ("a.b", "x y")
    assert parse_override("a.b=ground_truth") == ("a.b", "ground_truth")  # bare word: a string
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        parse_override("no_equals_sign")


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("perception.sigmaa=1", r"unknown configuration key perception\.sigmaa \(known in perception: .*sigma_m"),
        ("percepton.sigma_m=1", r"unknown configuration key percepton\.sigma_m"),
        ("perception.sigma_m=abc", r"perception\.sigma_m: expected a number, got 'abc'"),
        ("perception.sigma_m=-0.1", r"perception\.sigma_m: -0\.1 is out of range \(must be >= 0\)"),
        ("perception.outlier_fraction=1.5", r"perception\.outlier_fraction: 1\.5 is out of range"),
        ("perception.interpolate=1", r"perception\.interpolate: expected true or false"),
        ("decimate.raw_keep_every=2.5", r"decimate\.raw_keep_every: expected an integer"),
        ("decimate.raw_keep_every=true", r"decimate\.raw_keep_every: expected an integer"),
        ("decimate.perception_keep_every=0", r"decimate\.perception_keep_every: 0 is out of range"),
        ("node2.raw_fusion=sideways", r"node2\.raw_fusion: 'sideways' is not one of 'relative', 'absolute'"),
        ("node1.pose0_config=[true, false]", r"node1\.pose0_config: expected 15 booleans"),
        ("node1.process_noise_covariance=[1.0, 2.0]", r"node1\.process_noise_covariance: expected 15 .* or 225"),
        ("node1.pose0_config=[1,0,0,0,0,0,0,0,0,0,0,0,0,0,0]", r"node1\.pose0_config\[0\]: expected true or false"),
        ("input.follower_vehicle=1", r"input\.follower_vehicle: the follower must differ"),
        ("perception=3", r"perception is a section"),
        ("seed=-1", r"seed: -1 is out of range"),
    ],
)
def test_bad_values_name_the_dotted_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_bad_recipe_files(tmp_path):
    with pytest.raises(ConfigError, match="no such recipe"):
        load_config(tmp_path / "missing.toml", [])
    bad = tmp_path / "bad.toml"
    bad.write_text("[perception\nsigma_m = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, [])
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[raw_noise]\nsigma = 2.5\n")
    with pytest.raises(ConfigError, match=r"unknown.toml: unknown configuration key raw_noise\.sigma "):
        load_config(unknown, [])
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[raw_noise]\nsigma_m = "2.5"\n')
    with pytest.raises(ConfigError, match=r"raw_noise\.sigma_m: expected a number"):
        load_config(wrong, [])
    grid = tmp_path / "grid.toml"
    grid.write_text("[sweep]\nname = 'g'\n[perception]\nsigma_m = [0.3, 0.6]\n")
    with pytest.raises(ConfigError, match="this recipe is a grid: run it with `toolkit sweep`"):
        load_config(grid, [])
    assert load_config(grid, ["perception.sigma_m=0.6"]).perception.sigma_m == 0.6  # pinned by an override


def test_set_dotted_is_a_validated_copy():
    base = FuseConfig()
    cfg = set_dotted(base, "perception.gamma_deg", 15)
    assert cfg.perception.gamma_deg == 15.0 and base.perception.gamma_deg == 10.0
    assert set_dotted(cfg, "perception.gamma_deg", 10.0) == base
    with pytest.raises(ConfigError):
        set_dotted(base, "perception.gamma_deg", "high")


def test_config_dict_round_trip_and_hashable():
    cfg = load_config(None, ["evaluate.align=posyaw", "evaluate.distances_m=[20, 40]"])
    d = config_to_dict(cfg)
    assert d["evaluate"]["distances_m"] == [20.0, 40.0]
    assert config_from_dict(d) == cfg
    assert hash(cfg) == hash(config_from_dict(d))  # frozen dataclasses of tuples: usable as cache keys


# --------------------------------------------------------------------------- warnings are not dropped


def _fuse_cli(*args: str):
    from typer.testing import CliRunner

    from toolkit.cli import app

    return CliRunner().invoke(app, ["fuse", *args])


def test_fuse_set_with_a_misspelled_node_key_is_refused_naming_it():
    r = _fuse_cli("--set", "node2.frequncy=30")
    assert r.exit_code != 0
    assert "unknown configuration key node2.frequncy" in r.output and "frequency" in r.output


def test_fuse_refuses_node1_relative_and_differential_together():
    # robot_localization would warn and use differential mode; the node's warnings used to be dropped
    r = _fuse_cli("--set", "node1.pose0_relative=true", "--set", "node1.pose0_differential=true")
    assert r.exit_code != 0
    assert "node1.pose0_relative and node1.pose0_differential are both true" in r.output


def test_the_pipelines_node_parameters_parse_without_a_warning():
    from toolkit.filter.params import parse_params
    from toolkit.fuse.frames import LOCAL_FRAME
    from toolkit.fuse.nodes import node_params

    cfg = FuseConfig()
    sensor = {"name": "pose0", "topic": "/raw", "config": cfg.node1.pose0_config, "rejection_threshold": 3.0}
    for node_cfg in (cfg.node1, cfg.node2):
        ekf, warnings = parse_params(node_params(node_cfg, LOCAL_FRAME, [sensor]))
        assert warnings == []
        assert ekf.frequency == node_cfg.frequency and ekf.sensors[0].rejection_threshold == 3.0


def test_a_misspelled_key_in_node_parameters_is_a_config_error():
    from toolkit.filter.api import ekf_config_from_params
    from toolkit.fuse.frames import LOCAL_FRAME
    from toolkit.fuse.nodes import node_params

    cfg = FuseConfig()
    sensor = {"name": "pose0", "topic": "/raw", "config": cfg.node1.pose0_config}
    params = node_params(cfg.node1, LOCAL_FRAME, [sensor])
    assert ekf_config_from_params(params).sensors[0].topic == "/raw"
    params["pose0_rejection_treshold"] = params.pop("pose0_rejection_threshold")
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) ignored: pose0_rejection_treshold"):
        ekf_config_from_params(params)
    params = node_params(cfg.node1, LOCAL_FRAME, [sensor]) | {"sensor_timout": 0.5}
    with pytest.raises(ConfigError, match="sensor_timout"):
        ekf_config_from_params(params)
    with pytest.raises(ConfigError, match="use_control"):  # a recognized option this node does not implement
        ekf_config_from_params(node_params(cfg.node1, LOCAL_FRAME, [sensor]) | {"use_control": True})
