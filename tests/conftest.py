"""Test configuration: offline, deterministic, no writes outside temp dirs."""

import os
import tempfile

from hypothesis import HealthCheck, settings

# the catalog cache goes to a throw-away directory unless the caller chose one
os.environ.setdefault("FGCAL_CACHE_DIR", tempfile.mkdtemp(prefix="fgcal-test-cache-"))

# CI runs the same examples every time (derandomize); no example database is written
settings.register_profile("default", derandomize=True, database=None, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# astropy: bundled IERS tables only, never a download (as factorgraph_cal.sky.astrometry itself sets)
from astropy.utils import iers  # noqa: E402

iers.conf.auto_download = False
iers.conf.auto_max_age = None
