"""Collaborative localization toolkit: Ford-format data, perception simulation, EKF fusion, evaluation."""

__version__ = "0.1.0"
