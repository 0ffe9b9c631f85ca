"""A factor-graph smoother over the fuse stage's measurements (GTSAM, an optional extra): the reference for how
good the EKF could be with the same data, so that a run says how much error is the measurements' and how
much the filter's. The README's smoother section describes the factor model and its consistency (NEES 3/4
per horizontal axis, exact); in short:

- state per keyframe (`keyframe_hz`): pose (x, y, z, roll, pitch, yaw) in the map frame (yaw continuous), its
  rate, and the raw poses' slowly varying error b (the unknown map -> odom offset, a Gauss-Markov process);
- motion prior: constant velocity with white acceleration per pose coordinate (PSD `accel_psd`), discretized
  exactly; in map-frame pose coordinates, not the EKF's body frame, so that every factor stays linear;
- raw poses measure pose + b + white noise (neither differenced nor taken relative to the first: their shared
  error is b); perceived poses measure the pose; each is attached to its nearest keyframe through the
  motion model (factors.py), with the coordinates node 2's pose0/pose1_config select;
- prior: the known start pose (`start_sigma_m` / `start_sigma_deg`), the start rate unknown, b stationary;
- robust losses (huber, cauchy) by iteratively reweighted least squares; solvers batch (Levenberg-Marquardt)
  or fixed-lag (iSAM2 keeping `lag_s`), marginal covariances at the ellipsoid rate.

Modules: backend (the gtsam import), model (settings, measurement streams, problem, solution), factors (the
factors as numpy arrays), solve (the gtsam graph and the solvers).
"""
