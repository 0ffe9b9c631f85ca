"""The one config flattener and the two value spellings the recordings keep (MCAP text, .rrd scalars)."""

from __future__ import annotations

import math

import numpy as np

from toolkit.config import FuseConfig, config_to_dict
from toolkit.record.flatten import flatten, scalar_config, text_config

NESTED = {
    "a": {"x": math.inf, "y": -math.inf, "l": [1.0, math.inf], "b": True, "f": 0.5, "n": None},
    "c": {"d": {"e": np.int64(7)}, "t": (1, 2)},
    "s": "text",
}


def test_flatten_keeps_values_and_names_every_leaf() -> None:
    assert flatten(NESTED) == {
        "a.x": math.inf,
        "a.y": -math.inf,
        "a.l": [1.0, math.inf],
        "a.b": True,
        "a.f": 0.5,
        "a.n": None,
        "c.d.e": 7,
        "c.t": (1, 2),
        "s": "text",
    }


def test_flatten_stops_where_the_defaults_hold_a_plain_value() -> None:
    data = {"a": {"m": {"k": 1}}, "b": {"c": 2}}
    assert flatten(data, defaults={"a": {"m": "plain"}}) == {"a.m": {"k": 1}, "b.c": 2}
    assert flatten(data, defaults={"a": {"m": {}}}) == {"a.m.k": 1, "b.c": 2}


def test_text_spelling_of_the_mcap_metadata() -> None:
    assert text_config(NESTED) == {
        "a.x": "inf",
        "a.y": "-inf",
        "a.l": "[1.0, Infinity]",
        "a.b": "true",
        "a.f": "0.5",
        "a.n": "None",
        "c.d.e": "7",
        "c.t": "[1, 2]",
        "s": "text",
    }


def test_scalar_spelling_of_the_rrd_properties() -> None:
    flat = scalar_config(NESTED)
    assert flat == {
        "a.x": math.inf,
        "a.y": -math.inf,
        "a.l": "[1.0, Infinity]",
        "a.b": True,
        "a.f": 0.5,
        "c.d.e": 7,
        "c.t": "[1, 2]",
        "s": "text",
    }
    assert type(flat["c.d.e"]) is int  # numpy scalars unwrapped for rerun


def test_the_default_configuration_spells_inf_per_recording() -> None:
    cfg = config_to_dict(FuseConfig())
    text, scalars = text_config(cfg), scalar_config(cfg)
    # every key in both, in the same order, but an empty string (rerun's properties cannot hold one)
    assert [k for k, v in text.items() if v != ""] == list(scalars)
    assert text["perception.topic"] == "" and "perception.topic" not in scalars
    assert text["perception.max_range_m"] == "inf" and scalars["perception.max_range_m"] == math.inf
    assert text["node2.pose1_rejection_threshold"] == "inf"
