"""robot_localization parameter files: ROS 2 (`node: ros__parameters: {...}`) and flat ROS 1 rosparam YAML.

`load_params(path, node)` returns the chosen node's flat parameter dict; `parse_params(params)` turns it
into an EkfConfig with robot_localization's defaults, returning warnings for unknown keys (by name)
and for recognized options this offline node does not implement. A value of the wrong type or shape is
a ConfigError naming the key.
"""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from toolkit.errors import ConfigError
from toolkit.filter.config import EkfConfig, SensorConfig

GLOBAL_KEYS = {
    "frequency": "number",
    "sensor_timeout": "number",
    "two_d_mode": "bool",
    "map_frame": "str",
    "odom_frame": "str",
    "base_link_frame": "str",
    "base_link_frame_output": "str",
    "world_frame": "str",
    "smooth_lagged_data": "bool",
    "history_length": "number",
    "predict_to_current_time": "bool",
    "permit_corrected_publication": "bool",
    "dynamic_process_noise_covariance": "bool",
    "gravitational_acceleration": "number",
    "publish_tf": "bool",
    "process_noise_covariance": "matrix",
    "initial_estimate_covariance": "matrix",
    "initial_state": "vector15",
    # toolkit extensions
    "mode": "str",
    "differential_covariance": "str",
    "acceleration_lever_arm": "bool",
    "jacobian": "str",
}
# recognized; no effect offline (ROS plumbing) -> accepted silently
IGNORED_KEYS = {
    "print_diagnostics",
    "debug",
    "debug_out_file",
    "transform_time_offset",
    "transform_timeout",
    "publish_acceleration",
    "reset_on_time_jump",
    "disabled_at_startup",
    "use_sim_time",
    "tf_prefix",
    "diagnostic_updater",
}
# recognized but not implemented: warned when enabled
UNSUPPORTED_KEYS = {
    "use_control",
    "stamped_control",
    "control_timeout",
    "control_config",
    "acceleration_limits",
    "acceleration_gains",
    "deceleration_limits",
    "deceleration_gains",
}
SENSOR_SUFFIXES = {
    "config": "vector15",
    "differential": "bool",
    "relative": "bool",
    "queue_size": "int",
    "nodelay": "bool",
    "rejection_threshold": "number",
    "pose_rejection_threshold": "number",
    "twist_rejection_threshold": "number",
    "linear_acceleration_rejection_threshold": "number",
    "remove_gravitational_acceleration": "bool",
    "pose_use_child_frame": "bool",
}
_SENSOR_FIELDS = {f.name for f in fields(SensorConfig)} - {"name", "kind", "update_vector"}  # suffixes, and topic
_POSE_MODES = ("differential", "relative")
_SENSOR_RE = re.compile(r"^(odom|pose|twist|imu)(\d+)(?:_(.+))?$")


def load_params(path: str | Path, node: str | None = None) -> dict[str, Any]:
    """The parameters of one node from a ROS 2 or ROS 1 YAML file."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such parameter file")
    try:
        doc = yaml.safe_load(p.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        line = getattr(getattr(err, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"{p}: not valid YAML{where}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{p}: expected a mapping of parameters at the top level")
    return select_node(doc, node, str(p))


def _looks_flat(d: dict) -> bool:
    return any(k in GLOBAL_KEYS or _SENSOR_RE.match(str(k)) for k in d)


def select_node(doc: dict, node: str | None, where: str = "params") -> dict[str, Any]:
    """ROS 2: {name: {ros__parameters: {...}}}; ROS 1 flat or namespaced {name: {...}}."""
    nodes: dict[str, dict] = {}
    for k, v in doc.items():
        if isinstance(v, dict) and isinstance(v.get("ros__parameters"), dict):
            nodes[str(k)] = v["ros__parameters"]
    if not nodes:
        if _looks_flat(doc):
            if node is not None and node in doc and isinstance(doc[node], dict):
                return dict(doc[node])
            return dict(doc)
        nodes = {str(k): v for k, v in doc.items() if isinstance(v, dict) and _looks_flat(v)}
        if not nodes:
            raise ConfigError(f"{where}: no robot_localization parameters found (no frequency, odom0, pose0, ...)")
    names = list(nodes)
    if node is None:
        if len(nodes) == 1:
            return dict(nodes[names[0]])
        raise ConfigError(f"{where} has parameters for several nodes ({', '.join(names)}); pick one with --node NAME")
    key = node if node in nodes else node.lstrip("/")
    if key not in nodes:
        raise ConfigError(f"{where}: no node {node!r}; nodes in the file: {', '.join(names)}")
    return dict(nodes[key])


# physical bounds of the node's times and rate: beyond them the nanosecond clock (int64) overflows
MAX_TIME_PARAM_S = 1e6
MAX_FREQUENCY_HZ = 1e6


def _typed(key: str, value: Any, kind: str) -> Any:
    if kind == "number":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if kind in ("vector15", "matrix"):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if kind == "vector15" and key.endswith("_config"):
            if len(value) != 15 or not all(isinstance(v, bool | int) for v in value):
                raise ConfigError(f"{key}: expected 15 booleans (x y z roll pitch yaw vx ... az), got {len(value)}")
            return tuple(bool(v) for v in value)
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise ConfigError(f"{key}: expected numbers, got {value!r}")
        arr = np.asarray(value, float)
        if kind == "vector15":
            if arr.shape != (15,):
                raise ConfigError(f"{key}: expected 15 values, got {arr.size}")
            return arr
        if arr.size == 15:
            return np.diag(arr)
        if arr.size == 225:
            return arr.reshape(15, 15)
        raise ConfigError(f"{key}: expected 15 diagonal values or 225 (a 15x15 matrix), got {arr.size}")
    raise AssertionError(kind)


def parse_params(params: dict[str, Any]) -> tuple[EkfConfig, list[str]]:
    """(EkfConfig, warnings) from a flat robot_localization parameter dict."""
    warnings: list[str] = []
    glob: dict[str, Any] = {}
    sensor_keys: dict[tuple[str, int], dict[str, Any]] = {}
    unknown: list[str] = []
    for raw_key, value in params.items():
        key = str(raw_key)
        if key in GLOBAL_KEYS:
            glob[key] = _typed(key, value, GLOBAL_KEYS[key])
            continue
        if key in IGNORED_KEYS:
            continue
        if key in UNSUPPORTED_KEYS:
            if key == "use_control" and value is True:
                warnings.append("use_control: control input is not supported offline; ignored")
            continue
        m = _SENSOR_RE.match(key)
        if m:
            kind, num, suffix = m.group(1), int(m.group(2)), m.group(3)
            d = sensor_keys.setdefault((kind, num), {})
            if suffix is None:
                if not isinstance(value, str):
                    raise ConfigError(f"{key}: expected a topic name, got {value!r}")
                d["topic"] = value
            elif suffix in SENSOR_SUFFIXES:
                d[suffix] = _typed(key, value, SENSOR_SUFFIXES[suffix])
                if suffix == "pose_use_child_frame" and value:
                    warnings.append(f"{key}: not supported offline; the pose is taken as the base_link's")
            else:
                unknown.append(key)
            continue
        unknown.append(key)
    if unknown:
        warnings.append(f"unknown parameter(s) ignored: {', '.join(unknown)}")

    sensors = []
    for kind in ("odom", "pose", "twist", "imu"):
        nums = sorted(n for (k, n) in sensor_keys if k == kind)
        expected = 0
        for n in nums:
            d = sensor_keys[(kind, n)]
            name = f"{kind}{n}"
            if "topic" not in d:
                warnings.append(f"{name}_* parameters given but no {name} topic; ignored")
                continue
            if n != expected:
                warnings.append(
                    f"{name}: robot_localization stops at the first missing index ({kind}{expected}); ignored"
                )
                continue
            expected += 1
            cfg = d.get("config", (False,) * 15)
            # the keys that are SensorConfig fields (the rest at its defaults); a twist input has no
            # differential or relative mode
            kw = {k: v for k, v in d.items() if k in _SENSOR_FIELDS and not (kind == "twist" and k in _POSE_MODES)}
            sensors.append(SensorConfig(name=name, kind=kind, update_vector=cfg, **kw))
            if d.get("differential") and d.get("relative"):
                warnings.append(
                    f"Both {name}_differential and {name}_relative were set to true. Using differential mode."
                )
            if not any(cfg):
                warnings.append(f"{d['topic']} is listed as an input topic, but all update variables are false")
    # EkfConfig's fields carry the parameter names, but for process_noise
    kw = {("process_noise" if k == "process_noise_covariance" else k): v for k, v in glob.items()}
    if "frequency" in kw and not (kw["frequency"] > 0):
        raise ConfigError(f"frequency: must be positive, got {kw['frequency']}")
    if "history_length" in kw:
        kw["history_length"] = abs(kw["history_length"])
    for key in ("sensor_timeout", "history_length", "transform_timeout"):
        v = kw.get(key)
        if v is not None and not (-MAX_TIME_PARAM_S <= v <= MAX_TIME_PARAM_S):  # NaN fails too
            raise ConfigError(f"{key}: {v!r} s is out of range (at most {MAX_TIME_PARAM_S:g} s)")
    if "frequency" in kw and not kw["frequency"] <= MAX_FREQUENCY_HZ:
        raise ConfigError(f"frequency: {kw['frequency']!r} Hz is out of range (at most {MAX_FREQUENCY_HZ:g} Hz)")
    if glob.get("history_length") and not glob.get("smooth_lagged_data", False):
        warnings.append(
            f"Filter history interval of {glob['history_length']} specified, but smooth_lagged_data is set to "
            "false. Lagged data will not be smoothed."
        )
    cfg = EkfConfig(sensors=tuple(sensors), **kw)
    return cfg, warnings
