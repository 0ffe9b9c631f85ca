"""The `--tf` argument of `toolkit localize`: a static transform as static_transform_publisher takes it."""

from __future__ import annotations

import numpy as np

from toolkit.errors import ConfigError
from toolkit.filter.sensors import StaticTransform


def parse_tf_arg(text: str) -> StaticTransform:
    """`x y z yaw pitch roll parent child` (or `x y z qx qy qz qw parent child`), as static_transform_publisher."""
    parts = text.split()
    if len(parts) in (8, 9):
        bad = [v for v in parts[: len(parts) - 2] if _is_nonfinite(v)]
        if bad:
            raise ConfigError(f"--tf {text!r}: {bad[0]!r} is not a finite number; give metres and radians")
    try:
        if len(parts) == 8:
            x, y, z, yaw, pitch, roll = (float(v) for v in parts[:6])
            return StaticTransform.from_xyz_ypr(x, y, z, yaw, pitch, roll, parts[6], parts[7])
        if len(parts) == 9:
            x, y, z, qx, qy, qz, qw = (float(v) for v in parts[:7])
            q = np.array([qx, qy, qz, qw])
            if not np.linalg.norm(q) > 0:
                raise ValueError("zero quaternion")
            q = q / np.linalg.norm(q)
            return StaticTransform(parts[7], parts[8], (x, y, z), tuple(float(v) for v in q))
    except ValueError:
        pass
    raise ConfigError(
        f"--tf {text!r}: expected 'x y z yaw pitch roll parent child' (radians) or 'x y z qx qy qz qw parent child'"
    )


def _is_nonfinite(text: str) -> bool:
    try:
        return not np.isfinite(float(text))
    except ValueError:
        return False  # not a number at all: the format error below names it
