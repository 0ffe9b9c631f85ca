"""The one flattener of nested configuration tables to dotted keys ("node2.pose1_config"), and the two
spellings of its values that the recordings store: text for the MCAP's metadata record, scalars for the
.rrd's properties. The two recordings spell `inf` differently (`inf` and a float infinity; inside a list
both `Infinity`, JSON's) and keep doing so: each file's bytes stay what readers of it know."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

Scalar = bool | int | float | str


def flatten(data: Mapping[str, Any], defaults: Mapping[str, Any] | None = None, prefix: str = "") -> dict[str, Any]:
    """Nested tables to dotted keys, values as they are; a table stays a leaf where the defaults hold a plain
    (non-table) value, e.g. a mapping-valued setting."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        default = defaults.get(k) if isinstance(defaults, Mapping) else None
        if isinstance(v, Mapping) and (default is None or isinstance(default, Mapping)):
            out.update(flatten(v, default if isinstance(default, Mapping) else None, key + "."))
        else:
            out[key] = v
    return out


def text_value(value: Any) -> str:
    """A value as TOML-like text (the MCAP's `fuse_config`): true/false, inf/-inf, lists as JSON."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, list | tuple):
        return json.dumps(list(value))
    return str(value)


def scalar_value(value: Any) -> Scalar | None:
    """A value as a Rerun property scalar (the .rrd's `config`): scalars as they are (numpy ones unwrapped),
    others as JSON text, None for a missing value (left out); an empty string is left out too (rerun's
    AnyValues drops it: perception.topic = "" would read back absent)."""
    if isinstance(value, str) and value == "":
        return None
    if isinstance(value, Scalar):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if value is None:
        return None
    return json.dumps(value, default=str)


def text_config(config: Mapping[str, Any]) -> dict[str, str]:
    """Dotted keys -> text values (the MCAP's metadata record)."""
    return {k: text_value(v) for k, v in flatten(config).items()}


def scalar_config(config: Mapping[str, Any]) -> dict[str, Scalar]:
    """Dotted keys -> scalar values, missing values left out (the .rrd's properties)."""
    return {k: s for k, v in flatten(config).items() if (s := scalar_value(v)) is not None}
