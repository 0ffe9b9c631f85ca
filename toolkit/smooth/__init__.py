"""A factor-graph smoother over the fuse stage's measurements (GTSAM, an optional extra): the reference for how
good the EKF could be with the same data, so that a run says how much error is the measurements' and how
much the filter's.

The factor model (what `toolkit fuse` with `[smoother] enabled = true` builds, toolkit.fuse.smoother):

- State per keyframe k (keyframes at `keyframe_hz`, default node 2's output rate, from the window's first
  ground-truth stamp, where the start pose is known): one 18-vector s_k = (pose, rate, raw error) with
  pose = (x, y, z, roll, pitch, yaw) in the map frame (yaw continuous, never wrapped), rate = its time
  derivative, and raw error b = the raw poses' slowly varying error in the same six coordinates.
- Motion prior (comparable to robot_localization's process model, which random-walks every state): constant
  velocity with white acceleration per pose coordinate, PSD `accel_psd` (default 1.0, 1.0, 0.1 (m/s^2)^2/Hz
  for x, y, z; 0.01, 0.01, 0.1 (rad/s^2)^2/Hz for roll, pitch, yaw), discretized exactly between keyframes:
  pose' = pose + dt rate, rate' = rate, Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]. It lives in the map frame's
  pose coordinates, not in the body frame (the EKF's omnidirectional model integrates a body-frame velocity);
  for a road vehicle either one is a smoothness prior, and this one keeps every factor linear.
- Raw poses, fused like node 2: the follower's raw poses relative to the start go through the static
  map -> odom transform (the known start pose) into the map frame, which is the raw pose in the map frame
  itself. Each is a measurement z = pose(t) + b(t) + w of all six coordinates (node2.pose0_config picks),
  w white with the message covariance. White noise on each raw pose is not white on their differences, so
  neither consecutive differences (robot_localization's differential mode) nor poses relative to the first
  one (relative mode: every one of them shares the first pose's error) are fused as if independent: the
  shared part is the state b, the unknown map -> odom offset of the raw poses, which drifts as a
  first-order Gauss-Markov process (std `raw_bias_sigma`, correlation time `raw_bias_tau_s`; defaults: the
  synthetic follower's /pose_raw Gauss-Markov error, toolkit/ford/sensors.py, read from there by
  model.follower_raw_error: 0.1 m / 40 s per horizontal axis, 0.25 m / 5 s in z, 0.02 deg roll and pitch,
  0.12 deg yaw / 60 s; tau = inf makes it a constant offset), with the stationary prior on b_0. Each raw
  pose's own white noise then enters once, exactly. (The generator's attitude error is a small rotation in
  the world frame, the state's in roll, pitch, yaw: the same for a level vehicle, roll and pitch exchanged
  with the heading otherwise; equal roll and pitch sigmas make the stationary variance the same.)
- Perceived poses: z = pose(t) + v, v white with the message covariance (x, y, yaw as the simulator
  perturbs them; z, roll, pitch at its floors), the coordinates node2.pose1_config selects (the rest free,
  as node 2 leaves them). The simulator's noise on the relative x, y and its rotation about the body z axis
  also move the perceived z, roll and pitch through the vehicles' tilt, which its diagonal covariance does
  not say: the smoother takes the message covariance as it is, like node 2, and node2.pose1_config decides
  whether those coordinates are used. With the recipes' 6-DoF pose1_config they are, and the leak is not
  inside every floor: on the default scenario (follower pitch 1.2 deg rms, roll 0.5 deg) a 10 deg yaw noise
  moves the perceived roll by 0.20 deg rms (floor 0.1 deg; pitch 0.09 deg), and a 5 m x, y noise (the basic
  experiment) the perceived z by 0.11 m rms (floor 0.05 m): those coordinates are over-confident there. A
  consistency check with exact covariances therefore fuses x, y and yaw only (tests/test_smoother_fuse.py).
- A measurement at time t between keyframes is attached to the nearest keyframe k through the motion model:
  pose(t) = pose_k + (t - t_k) rate_k, linear in s_k (every factor is linear: yaw measurements are put on the
  branch of a continuous reference yaw beforehand).
- Prior: the start pose (the map -> odom transform) with `start_sigma_m` / `start_sigma_deg` (node 2 knows it
  to 1e-9), the start rate unknown (30 m/s, 2 rad/s std), the raw error at its stationary std.
- Robust losses (`robust = "huber" | "cauchy"`, threshold `robust_k` on the whitened residual norm of each
  measurement, as gtsam's mEstimators): iteratively reweighted least squares (toolkit.smooth.solve).

Consistency: with the true measurement noise the NEES per horizontal axis is 3/4, not 1, on the synthetic
scenario, and that is exact, not a defect: the white-acceleration prior contributes a quarter of the smoothed
position variance in steady state whatever its PSD (Wiener filter H = q / (q + r w^4): the noise passed
through is r H^2 of the claimed r H, and int (1 + u^4)^-2 / int (1 + u^4)^-1 = 3/4), and the scenario's
jerk-limited path is smooth at the smoother's bandwidth, so it realizes none of it. Lowering accel_psd does
not change the 3/4 until the path's own curvature shows through as a bias (on the default scenario: 0.74 at
0.1, 1.2 at 0.01 (m/s^2)^2/Hz), which is scenario-specific: the default PSD stays the EKF-comparable 1.0.

Solvers: batch (gtsam's Levenberg-Marquardt over the whole run) or fixed-lag (gtsam's
IncrementalFixedLagSmoother, iSAM2 keeping `lag_s` seconds; each keyframe's estimate is read when it leaves
the window, i.e. with the data up to lag_s after it). Marginal covariances (gtsam.Marginals, or the fixed-lag
smoother's) at the ellipsoid rate (record.covariance_rate_hz), not for every keyframe.

Modules: backend (the gtsam import), model (settings, measurement streams, problem, solution), factors (the
factors as numpy arrays), solve (the gtsam graph and the solvers).
"""
