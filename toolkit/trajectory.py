"""The core value type: a trajectory as parallel numpy arrays (not a list of pose objects)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from toolkit import geometry as geo
from toolkit.errors import InputError

# the optional per-row fields of a Trajectory: (name, dtype, shape of one row)
_ROW_FIELDS: tuple[tuple[str, type, tuple[int, ...]], ...] = (
    ("cov", np.float64, (6, 6)),
    ("log_t_ns", np.int64, ()),
    ("twist", np.float64, (6,)),
    ("twist_cov", np.float64, (6, 6)),
)


@dataclass(frozen=True)
class Trajectory:
    """Poses over time.

    t_ns: int64 (N,) stamps; p: float64 (N, 3) positions; q: float64 (N, 4) unit quaternions
    (x, y, z, w); cov: optional float64 (N, 6, 6) pose covariance in ROS order
    (x, y, z, roll, pitch, yaw); frame: the world frame the poses are expressed in.

    Optional per-row fields (each None or one row per pose; `select`, `window`, `sorted` keep them in step):
    cov; log_t_ns: int64 (N,) record (arrival) times, where they differ from the stamps (a filter input read
    from a log); twist: float64 (N, 6) body-frame linear and angular velocity and twist_cov: float64
    (N, 6, 6) its covariance (an EKF estimate). `meta` holds free-form annotations only (source, warnings).
    """

    t_ns: np.ndarray
    p: np.ndarray
    q: np.ndarray
    cov: np.ndarray | None = None
    frame: str = "map"
    child_frame: str = "base_link"
    meta: dict = field(default_factory=dict, compare=False)
    log_t_ns: np.ndarray | None = None
    twist: np.ndarray | None = None
    twist_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        p = np.asarray(self.p, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(self.q, dtype=np.float64).reshape(-1, 4)
        if not (len(t) == len(p) == len(q)):
            raise InputError(f"trajectory arrays differ in length: t {len(t)}, p {len(p)}, q {len(q)}")
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "q", q)
        for name, dtype, shape in _ROW_FIELDS:
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=dtype).reshape(-1, *shape)
                if len(arr) != len(t):
                    raise InputError(f"trajectory {name} has {len(arr)} rows for {len(t)} poses")
                object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) * 1e-9 if len(self) else 0.0

    def select(self, index: np.ndarray | slice) -> Trajectory:
        """A new trajectory of the selected rows (boolean mask, index array or slice)."""
        rows = {name: getattr(self, name) for name, _dtype, _shape in _ROW_FIELDS}
        return replace(
            self,
            t_ns=self.t_ns[index],
            p=self.p[index],
            q=self.q[index],
            **{name: None if v is None else v[index] for name, v in rows.items()},
        )

    def window(self, t0_ns: int | None = None, t1_ns: int | None = None) -> Trajectory:
        """Rows with t0_ns <= t_ns <= t1_ns (either bound optional)."""
        m = np.ones(len(self), dtype=bool)
        if t0_ns is not None:
            m &= self.t_ns >= t0_ns
        if t1_ns is not None:
            m &= self.t_ns <= t1_ns
        return self.select(m)

    def sorted(self) -> Trajectory:
        """Rows in stamp order (stable)."""
        order = np.argsort(self.t_ns, kind="stable")
        return self.select(order)

    def is_sorted(self) -> bool:
        return bool(np.all(np.diff(self.t_ns) >= 0))

    def rpy(self) -> np.ndarray:
        """(N, 3) roll, pitch, yaw (rad)."""
        return geo.rpy_from_quat(self.q)

    def yaw(self) -> np.ndarray:
        return geo.yaw_from_quat(self.q)

    def step_lengths(self) -> np.ndarray:
        """(N-1,) distances between consecutive positions (m)."""
        return np.linalg.norm(np.diff(self.p, axis=0), axis=1)

    def distances(self) -> np.ndarray:
        """(N,) travelled distance from the first pose (m)."""
        return np.concatenate([[0.0], np.cumsum(self.step_lengths())])

    def path_length(self) -> float:
        return float(self.step_lengths().sum())

    def transformed(self, p_t: np.ndarray, q_t: np.ndarray, frame: str | None = None) -> Trajectory:
        """T * pose for every pose (T a single transform); covariance rotated with it (the body-frame twist is
        unchanged)."""
        p, q = geo.compose(np.broadcast_to(p_t, self.p.shape), np.broadcast_to(q_t, self.q.shape), self.p, self.q)
        cov = None
        if self.cov is not None:
            cov = geo.rotate_covariance6(self.cov, geo.quat_to_matrix(np.asarray(q_t, np.float64)))
        return replace(self, p=p, q=q, cov=cov, frame=frame or self.frame)
