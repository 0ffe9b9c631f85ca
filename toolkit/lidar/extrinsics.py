"""Static sensor extrinsics as YAML files in the `geometry_msgs/TransformStamped` shape Ford ships.

The shape (what Ford's `extrinsics_broadcaster.py` reads): `header.frame_id` (parent), `child_frame_id`,
`transform.translation.{x,y,z}` (m) and `transform.rotation.{x,y,z,w}`, a transform that maps points in
the child frame into the parent frame (p_parent = R p_child + t), as tf does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.errors import InputError


@dataclass(frozen=True)
class Extrinsics:
    """One static transform parent <- child: p_parent = R(rotation_xyzw) p_child + translation_m."""

    parent_frame: str
    child_frame: str
    translation_m: np.ndarray  # (3,)
    rotation_xyzw: np.ndarray  # (4,) unit quaternion


def write_extrinsics(path: str | os.PathLike[str], e: Extrinsics) -> None:
    """Write one extrinsics YAML file atomically (the TransformStamped shape, header seq 0 and a zero stamp)."""
    import yaml

    from toolkit.io.atomic import write_text

    t = [float(v) for v in e.translation_m]
    q = [float(v) for v in e.rotation_xyzw]
    doc = {
        "header": {"seq": 0, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": e.parent_frame},
        "child_frame_id": e.child_frame,
        "transform": {
            "translation": {"x": t[0], "y": t[1], "z": t[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
        },
    }
    write_text(path, yaml.safe_dump(doc, sort_keys=False))


def read_extrinsics(path: str | os.PathLike[str], sensor: str = "") -> Extrinsics:
    """Read one extrinsics YAML file; a missing file or key raises InputError naming the file (and sensor)."""
    import yaml

    p = Path(path)
    who = f" of {sensor}" if sensor else ""
    if not p.is_file():
        raise InputError(f"extrinsics file{who} not found: {p} (give --calibration DIR holding it)")
    try:
        doc = yaml.safe_load(p.read_text())
        tr, rot = doc["transform"]["translation"], doc["transform"]["rotation"]
        t = np.array([float(tr[k]) for k in "xyz"])
        q = np.array([float(rot[k]) for k in "xyzw"])
        parent, child = str(doc["header"]["frame_id"]), str(doc["child_frame_id"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"extrinsics file{who} {p} is malformed ({type(exc).__name__}: {exc}); it needs header.frame_id, "
            "child_frame_id, transform.translation.{x,y,z} and transform.rotation.{x,y,z,w}"
        ) from None
    norm = float(np.linalg.norm(q))
    if not (np.isfinite(t).all() and np.isfinite(q).all()) or abs(norm - 1.0) > 1e-3:
        raise InputError(f"extrinsics file{who} {p}: the rotation is not a unit quaternion (norm {norm:.6g})")
    return Extrinsics(parent, child, t, q / norm)
