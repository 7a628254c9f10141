"""factorgraph_cal: calibration of multi-camera star sensors from the night sky.

Data flow: session → (detect → identify) → astrometry → graph → solve →
results → report / rerun.  The numeric core (`camera`, `rotations`) is plain
NumPy, free of astropy.
"""

__version__ = "0.1.0"
