"""The core value: optional per-row fields (log times, twist) stay in step with the poses."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit import geometry as geo
from toolkit.errors import InputError
from toolkit.trajectory import Trajectory


def _traj(n: int = 5, **rows) -> Trajectory:
    t = np.array([40, 10, 30, 20, 50][:n], dtype=np.int64)
    p = np.arange(3 * n, dtype=np.float64).reshape(n, 3)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    return Trajectory(t, p, q, **rows)


def test_row_fields_follow_select_window_and_sorted() -> None:
    n = 5
    log = np.array([41, 11, 31, 21, 51], dtype=np.int64)
    twist = np.arange(6 * n, dtype=np.float64).reshape(n, 6)
    tcov = np.arange(36 * n, dtype=np.float64).reshape(n, 6, 6)
    tr = _traj(n, log_t_ns=log, twist=twist, twist_cov=tcov)
    s = tr.sorted()
    order = [1, 3, 2, 0, 4]
    np.testing.assert_array_equal(s.t_ns, [10, 20, 30, 40, 50])
    np.testing.assert_array_equal(s.log_t_ns, log[order])
    np.testing.assert_array_equal(s.twist, twist[order])
    np.testing.assert_array_equal(s.twist_cov, tcov[order])
    w = s.window(20, 40)
    np.testing.assert_array_equal(w.log_t_ns, [21, 31, 41])
    np.testing.assert_array_equal(w.twist[:, 0], twist[[3, 2, 0], 0])
    assert w.twist_cov.shape == (3, 6, 6)
    assert tr.select(slice(0, 0)).twist.shape == (0, 6)


def test_row_fields_are_optional_and_typed() -> None:
    tr = _traj(log_t_ns=[1, 2, 3, 4, 5])
    assert tr.twist is None and tr.twist_cov is None and tr.select([0, 1]).twist is None
    assert tr.log_t_ns.dtype == np.int64
    assert _traj(twist=np.zeros(30)).twist.shape == (5, 6)  # flat rows reshaped


@pytest.mark.parametrize("field", ["cov", "log_t_ns", "twist", "twist_cov"])
def test_a_row_field_of_another_length_is_refused(field: str) -> None:
    shape = {"cov": (4, 6, 6), "log_t_ns": (4,), "twist": (4, 6), "twist_cov": (4, 6, 6)}[field]
    with pytest.raises(InputError, match=f"{field} has 4 rows for 5 poses"):
        _traj(**{field: np.zeros(shape)})


def test_transformed_moves_the_poses_and_keeps_the_body_frame_twist() -> None:
    twist = np.ones((5, 6))
    tr = _traj(twist=twist)
    q_t = geo.quat_from_yaw(np.array([np.pi / 2]))[0]
    out = tr.transformed(np.array([1.0, 0.0, 0.0]), q_t, frame="odom")
    assert out.frame == "odom"
    np.testing.assert_allclose(out.p[1], [1.0 - 4.0, 3.0, 5.0], atol=1e-12)  # (3, 4, 5) turned 90 deg, shifted
    np.testing.assert_array_equal(out.twist, twist)
