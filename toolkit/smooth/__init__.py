"""An offline factor-graph smoother over the fuse stage's measurements (GTSAM, optional): the reference for
how good the EKF could be with the same data. See docs in `toolkit.smooth.model` and README text."""
