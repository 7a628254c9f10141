"""Simulated sessions with known truth, and the presets."""
