"""Constants shared across the package, each defined once."""

import numpy as np

ARCSEC_RAD = np.pi / (180 * 3600)  # one arc-second in radians
MAD_SIGMA = 1.4826  # σ = 1.4826 × median |r − median r| for Gaussian r
