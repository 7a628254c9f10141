"""factorgraph_cal: calibration of multi-camera star sensors from the night sky.

Data flow: session (io) → detection and identification (images) → astrometry (sky) → factor graph
and solvers (estimation) → results (io) → virtual camera and studies (analysis) → report and rerun
(inspection). The numeric core (geometry) is plain NumPy, free of astropy.

The facade below names what a script needs; each name is imported on first use: every import of a
submodule runs this file first, so it imports none of them (``import factorgraph_cal.io.tables`` loads
neither GTSAM nor the estimation, and no submodule's import can come back here in a cycle).
"""

import importlib

__version__ = "0.1.0"

_FACADE = {
    "read_session": "factorgraph_cal.io.session",
    "write_session": "factorgraph_cal.io.session",
    "Session": "factorgraph_cal.io.session",
    "SessionError": "factorgraph_cal.io.tables",
    "calibrate": "factorgraph_cal.estimation.calibrate",
    "Options": "factorgraph_cal.estimation.calibrate",
    "Calibration": "factorgraph_cal.estimation.calibrate",
    "CalibrationError": "factorgraph_cal.errors",
    "read_results": "factorgraph_cal.io.results",
    "VirtualCamera": "factorgraph_cal.analysis.virtual_camera",
    "simulate": "factorgraph_cal.simulation.simulate",
    "load_config": "factorgraph_cal.simulation.simulate",
    "write_simulation": "factorgraph_cal.simulation.simulate",
}

__all__ = ["__version__", *_FACADE]


def __getattr__(name):
    if name in _FACADE:
        return getattr(importlib.import_module(_FACADE[name]), name)
    raise AttributeError(f"module 'factorgraph_cal' has no attribute {name!r}")
