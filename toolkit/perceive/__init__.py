"""Perception on sensor data (the app layer): LiDAR detection of the lead vehicle over an MCAP, and its outputs."""
