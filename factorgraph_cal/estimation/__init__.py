"""Estimation: star factors, the factor graph, the solvers (reference and fast path) and calibrate."""
