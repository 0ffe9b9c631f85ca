"""EKF speed: the compiled kernel vs filterpy's ExtendedKalmanFilter, and `toolkit localize` vs real time.

Run: python benchmarks/bench_filter.py [--steps 200000] [--filterpy-steps 5000] [--localize-seconds 300]

1. A 15-state filter fusing 6-DoF poses at 200 Hz (robot_localization's model, predict + correct per
   pose). filterpy gets the identical problem: F = the same Jacobian (computed by the same code at the
   same state), x' = the same transfer function, the same dt * Q, H, R and measurements, the Joseph
   update, angle-wrapped residuals. Both estimates are checked equal (1e-9) over the filterpy run;
   steps per second are printed side by side with their ratio.
2. `toolkit localize` over a generated 200 Hz odometry + 200 Hz IMU ROS 1 bag (odom0: vx, vy, vyaw;
   imu0: yaw, vyaw, ax with gravity removal; timer mode at 30 Hz): wall time in-process
   (read, filter, write) and as a subprocess (with interpreter start-up), as speed-up over real time.
Times: wall (perf_counter) and CPU (process_time), since the machine may be shared; every timed run is
repeated (--repeat, default 3) and the fastest kept, for both sides alike, because interference from
other processes only ever adds time. `toolkit localize` is also broken down into its stages (read,
prepare, filter, write) and the first call's cost in a fresh interpreter (numba cache loads) is shown.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from toolkit import geometry as geo
from toolkit.filter import kernel as K
from toolkit.filter import node
from toolkit.filter.config import EkfConfig

DT_NS = 5_000_000


def make_poses(n: int, seed: int = 3):
    """Noisy 6-DoF poses of a vehicle driving a gentle curve at 200 Hz (angles stay within +-pi)."""
    rng = np.random.default_rng(seed)
    s = np.arange(n) * 0.005
    yaw = 0.8 * np.sin(s / 20.0)
    v = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], 1) * 0.05
    p = np.cumsum(v, axis=0) + rng.normal(0, 0.1, (n, 3))
    rpy = np.stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), yaw + rng.normal(0, 0.01, n)], 1)
    z = np.zeros((n, 15))
    z[:, 0:3] = p
    z[:, 3:6] = rpy
    c = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4])
    return z, c


def run_ours(z: np.ndarray, c: np.ndarray, publish: bool):
    n = len(z)
    t = np.arange(n, dtype=np.int64) * DT_NS
    mask = np.zeros((n, 15), bool)
    mask[:, :6] = True
    sched = node.per_message_schedule(t, np.arange(n))
    if not publish:
        keep = sched.code == K.OP_PROCESS
        sched = node.Schedule(sched.code[keep], sched.arg[keep], sched.t[keep], 0, 0)
    cov6 = np.ascontiguousarray(np.broadcast_to(c, (n, 6, 6)))
    packed = node.Packed(
        t_ns=t,
        log_t_ns=t,
        seq=np.arange(n),
        stream=np.zeros(n, np.int64),
        row=np.arange(n, dtype=np.int64),
        z=[z],
        mask=[mask],
        cov6=[cov6],
        flags=[np.zeros(n, np.int64)],
        off_s=np.zeros(1, np.int64),
        dex_s=np.zeros((1, 15)),
        lever_s=np.zeros((1, 3)),
        thresh_s=np.full(1, np.inf),
    )
    config = EkfConfig()  # robot_localization's defaults: P0 1e-9 I, its process noise, no 2D mode
    w0, c0 = time.perf_counter(), time.process_time()
    out = node.execute(sched, packed, config)
    return out, time.perf_counter() - w0, time.process_time() - c0


@njit(cache=True)
def _model(x: np.ndarray, dt: float, A: np.ndarray, J: np.ndarray) -> None:
    """The kernel's transfer function and Jacobian at x (what its predict inlines), for filterpy's F."""
    sr, cr, sp, cp, sy, cy = np.sin(x[3]), np.cos(x[3]), np.sin(x[4]), np.cos(x[4]), np.sin(x[5]), np.cos(x[5])
    K._transfer(sr, cr, sp, cp, sy, cy, dt, A)
    K._jacobian(x, sr, cr, sp, cp, sy, cy, dt, A, J, False)


def run_filterpy(z: np.ndarray, c: np.ndarray):
    from filterpy.kalman import ExtendedKalmanFilter

    n = len(z)
    dt = DT_NS * 1e-9
    Q = np.diag(K.DEFAULT_PROCESS_NOISE_DIAG) * dt
    H = np.zeros((6, 15))
    H[np.arange(6), np.arange(6)] = 1.0
    R = c.copy()
    A = np.eye(15)
    J = np.zeros((15, 15))

    class Ekf(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = A @ self.x

    def residual(a, b):
        y = a - b
        y[3:6] = (y[3:6] + np.pi) % (2 * np.pi) - np.pi
        return y

    f = Ekf(dim_x=15, dim_z=6)
    f.x = np.zeros((15, 1))
    f.x[:6, 0] = z[0, :6]  # initialized from the first measurement, like robot_localization
    f.P = np.eye(15) * 1e-9
    f.P[:6, :6] = R
    f.Q = Q
    out = np.zeros((n, 15))
    out[0] = f.x[:, 0]
    hj = lambda x: H  # noqa: E731
    hx = lambda x: H @ x  # noqa: E731
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, n):
        xs = f.x[:, 0]
        _model(np.ascontiguousarray(xs), dt, A, J)
        f.F = J
        f.predict()
        f.x[3:6, 0] = (f.x[3:6, 0] + np.pi) % (2 * np.pi) - np.pi
        f.update(z[i, :6].reshape(6, 1), hj, hx, R=R, residual=residual)
        f.x[3:6, 0] = (f.x[3:6, 0] + np.pi) % (2 * np.pi) - np.pi
        out[i] = f.x[:, 0]
    return out, time.perf_counter() - w0, time.process_time() - c0


def best(runs: list[tuple]) -> tuple:
    """(output of the first run, fastest wall, fastest cpu) over repeated runs."""
    return runs[0][0], min(r[1] for r in runs), min(r[2] for r in runs)


def bench_kernel(steps: int, fp_steps: int, repeat: int = 3) -> None:
    z, c = make_poses(steps)
    run_ours(z[:1000], c, True)  # load / compile
    ours_fp, _, _ = run_ours(z[:fp_steps], c, True)
    theirs, fw, fc = best([run_filterpy(z[:fp_steps], c) for _ in range(repeat)])
    diff = np.max(np.abs(ours_fp.state - theirs))
    assert ours_fp.state.shape == theirs.shape
    assert diff < 1e-9, f"estimates differ by {diff}"
    _, ow, oc = best([run_ours(z, c, False) for _ in range(repeat)])
    _, opw, opc = best([run_ours(z, c, True) for _ in range(repeat)])
    fps_w, fps_c = (fp_steps - 1) / fw, (fp_steps - 1) / fc
    o_w, o_c = steps / ow, steps / oc
    print(f"predict+correct, 15 states, 6-DoF poses at 200 Hz (estimates equal to filterpy within {diff:.1e})")
    print(f"  filterpy EKF      {fps_w:12,.0f} steps/s wall  {fps_c:12,.0f} steps/s cpu   ({fp_steps} steps)")
    print(f"  toolkit kernel    {o_w:12,.0f} steps/s wall  {o_c:12,.0f} steps/s cpu   ({steps} steps)")
    print(f"  + publish each    {steps / opw:12,.0f} steps/s wall  {steps / opc:12,.0f} steps/s cpu")
    print(f"  ratio             {o_w / fps_w:12.0f}x wall        {o_c / fps_c:12.0f}x cpu")


def write_bag(path: Path, seconds: float) -> None:
    """A 200 Hz odometry + 200 Hz IMU ROS 1 bag of a vehicle on a curve (serialized with rosbags)."""
    from rosbags.rosbag1 import Writer

    from toolkit.ros.typestores import ros1_typestore

    store = ros1_typestore()
    T = store.types
    n = int(seconds * 200)
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * DT_NS
    s = np.arange(n) * 0.005
    yaw = 0.3 * s
    v = 5.0
    pos = np.stack([v / 0.3 * np.sin(yaw), v / 0.3 * (1 - np.cos(yaw)), np.zeros(n)], 1)
    q = geo.quat_from_yaw(yaw)
    pc = np.diag([0.05] * 6).reshape(-1)
    tc = np.diag([0.01] * 6).reshape(-1)
    oc = np.diag([1e-3] * 3).reshape(-1)
    vc = np.diag([1e-4] * 3).reshape(-1)
    ac = np.diag([1e-2] * 3).reshape(-1)
    V = T["geometry_msgs/msg/Vector3"]

    def hdr(ti, frame):
        return T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=int(ti) // 10**9, nanosec=int(ti) % 10**9), frame_id=frame
        )

    with Writer(path) as w:
        co = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        ci = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for i in range(n):
            qq = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(q[i, 2]), w=float(q[i, 3]))
            od = T["nav_msgs/msg/Odometry"](
                header=hdr(t[i], "odom"),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=float(pos[i, 0]), y=float(pos[i, 1]), z=0.0),
                        orientation=qq,
                    ),
                    covariance=pc,
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.3)),
                    covariance=tc,
                ),
            )
            w.write(co, int(t[i]), store.serialize_ros1(od, "nav_msgs/msg/Odometry"))
            im = T["sensor_msgs/msg/Imu"](
                header=hdr(t[i] + 1_000_000, "base_link"),
                orientation=qq,
                orientation_covariance=oc,
                angular_velocity=V(x=0.0, y=0.0, z=0.3),
                angular_velocity_covariance=vc,
                linear_acceleration=V(x=0.0, y=v * 0.3, z=9.80665),
                linear_acceleration_covariance=ac,
            )
            w.write(ci, int(t[i]) + 1_000_000, store.serialize_ros1(im, "sensor_msgs/msg/Imu"))


PARAMS = """ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    world_frame: odom
    odom0: /odom
    odom0_config: [false, false, false, false, false, false, true, true, false, false, false, true, false, false, false]
    imu0: /imu
    imu0_config: [false, false, false, false, false, true, false, false, false, false, false, true, true, false, false]
    imu0_remove_gravitational_acceleration: true
"""


def bench_localize(seconds: float, repeat: int = 3) -> None:
    from toolkit.filter.params import parse_params, select_node
    from toolkit.localize import localize

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "ekf.yaml").write_text(PARAMS)
        import yaml

        cfg, _ = parse_params(select_node(yaml.safe_load(PARAMS), None))
        write_bag(d / "warm.bag", 2.0)
        localize(d / "warm.bag", cfg, d / "warm.mcap", force=True)  # numba cache loaded
        t0 = time.perf_counter()
        write_bag(d / "in.bag", seconds)
        gen = time.perf_counter() - t0
        wall = cpu = sub = float("inf")
        stages: dict[str, float] = {}
        for _ in range(repeat):
            st: dict[str, float] = {}
            w0, c0 = time.perf_counter(), time.process_time()
            summ = localize(d / "in.bag", cfg, d / "out.mcap", force=True, timings=st)
            w, c = time.perf_counter() - w0, time.process_time() - c0
            if w < wall:
                wall, stages = w, st
            cpu = min(cpu, c)
        for _ in range(repeat):
            w1 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "toolkit", "localize", str(d / "in.bag"), "--params", str(d / "ekf.yaml"),
                 "-o", str(d / "out2.mcap"), "--force"],
                check=True, capture_output=True,
            )  # fmt: skip
            sub = min(sub, time.perf_counter() - w1)
        first = subprocess.run(
            [sys.executable, "-c", FIRST_CALL, str(d / "warm.bag"), str(d / "ekf.yaml"), str(d / "first.mcap")],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.split()
        dur = summ.input_duration_s
        print(
            f"toolkit localize, 200 Hz odometry + 200 Hz IMU, {dur:.0f} s "
            f"({summ.n_messages} messages; bag written in {gen:.1f} s)"
        )
        print(
            f"  in-process        {wall:8.3f} s wall ({dur / wall:8,.0f}x real time)  "
            f"{cpu:8.3f} s cpu ({dur / cpu:8,.0f}x)"
        )
        print("  stages (fastest run): " + ", ".join(f"{k} {v:.3f} s" for k, v in stages.items()))
        print(f"  subprocess (CLI)  {sub:8.3f} s wall ({dur / sub:8,.0f}x real time, with interpreter start-up)")
        print(
            f"  fresh interpreter: imports {float(first[0]):.3f} s, first localize of a 2 s bag "
            f"{float(first[1]):.3f} s (numba cache loads), second {float(first[2]):.3f} s"
        )
        print(f"  {len(summ.result.state)} states published; fused {summ.result.fused}")


FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
from toolkit.localize import localize
from toolkit.filter.params import load_params, parse_params
t1 = time.perf_counter()
cfg, _ = parse_params(load_params(sys.argv[2]))
localize(sys.argv[1], cfg, sys.argv[3], force=True)
t2 = time.perf_counter()
localize(sys.argv[1], cfg, sys.argv[3], force=True)
print(t1 - t0, t2 - t1, time.perf_counter() - t2)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--filterpy-steps", type=int, default=5_000)
    ap.add_argument("--localize-seconds", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    bench_kernel(a.steps, a.filterpy_steps, a.repeat)
    bench_localize(a.localize_seconds, a.repeat)


if __name__ == "__main__":
    main()
