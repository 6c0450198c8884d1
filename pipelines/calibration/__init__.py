"""Calibration stages: hand-eye / robot-world, station generation, camera-on-tracker, pivot and probing."""
