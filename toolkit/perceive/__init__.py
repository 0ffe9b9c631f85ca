"""Perception on sensor data: the follower's LiDAR revolutions (revolutions), the lead vehicle found, associated
and turned into perceived poses (lidar), and perceived poses brought from a topic (topic). `toolkit fuse` and
`toolkit detect` both call these."""
