"""Generic ROS: message definitions, typestores and the one columnar codec (ROS 1 and CDR)."""
