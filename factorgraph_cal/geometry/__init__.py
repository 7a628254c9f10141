"""Geometry: rotations (SO(3), the ypr convention) and the camera model."""
