"""LiDAR formats: the Velodyne HDL-32E packet layout, its reference decoder and its calibration file."""
