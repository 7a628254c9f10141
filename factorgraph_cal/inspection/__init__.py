"""Inspection: the per-detection residual table, report.html and the rerun recording."""
