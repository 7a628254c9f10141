"""The rotation of the site's ENU frame in inertial space, ``R_i_enu(t)`` (method.md §10).

I is the GCRS (axes kinematically non-rotating, geocentric), the inertial frame of the gyros.  The chain
is ERFA's ``c2t06a`` (IAU 2006/2000A, CIO based), vectorized over the times:

    R_itrs_gcrs(t) = W(xp, yp, s')  R3(ERA(UT1))  Q(X, Y, s)        (erfa.pom00 · era00 · c2ixys = c2tcio)
    R_i_enu(t)     = R_itrs_gcrsᵀ  R_enu_itrsᵀ                       (R_enu_itrs: geodetic ENU, astrometry.R_enu_itrs)

The CIP coordinates X, Y and the CIO locator s (``xys06a``, 1365 nutation terms: ≈ 35 µs per time) are
evaluated on a fixed grid of TT every ``XYS_NODE_STEP_S`` from J2000 and interpolated linearly: their
second derivative is below 1e-16 rad/s² (the fortnightly nutation term: 1e-6 rad × (5e-6 rad/s)²), so the
interpolation error is below 1e-16 × 60² / 8 ≈ 1e-13 rad, and a time's value does not depend on the
other times of the call.  ERA, s' and polar motion are evaluated at every time.
"""

from __future__ import annotations

import warnings

import erfa
import numpy as np

from factorgraph_cal.sky.astrometry import R_enu_itrs, as_utc_time, earth_orientation, tt_parts, utc_parts

XYS_NODE_STEP_S = 60.0
#: |ω| of the Earth's rotation: dERA/dt = 2π · 1.00273781191135448 / 86400 s (IERS Conventions 2010, eq. 5.15)
EARTH_RATE_RAD_S = 2.0 * np.pi * 1.00273781191135448 / 86400.0


def _xys_interpolated(tt1, tt2, node_step_s: float = XYS_NODE_STEP_S):
    """X, Y, s (rad) at TT ``tt1 + tt2``, linear between ``xys06a`` on the grid J2000 + k · step."""
    step_d = node_step_s / 86400.0
    u = ((np.asarray(tt1, float) - erfa.DJ00) + np.asarray(tt2, float)) / step_d  # grid units since J2000
    k0, k1 = int(np.floor(u.min())), int(np.floor(u.max())) + 1
    k = np.arange(k0, k1 + 1)
    Xn, Yn, sn = erfa.xys06a(np.full(k.shape, erfa.DJ00), k * step_d)
    grid = k.astype(float)
    return np.interp(u, grid, Xn), np.interp(u, grid, Yn), np.interp(u, grid, sn)


def R_itrs_gcrs(times, eop=None) -> np.ndarray:
    """``(n, 3, 3)`` GCRS → ITRS at UTC ``times`` (astropy Time or ISO strings): ``W R3(ERA) Q``; ``eop``: an
    ``astrometry.EarthOrientationUsed`` for the times, else the bundled IERS tables."""
    t = np.atleast_1d(as_utc_time(times))
    eop = earth_orientation(t) if eop is None else eop
    utc1, utc2 = utc_parts(t)
    tt1, tt2 = tt_parts(utc1, utc2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year": said once by as_utc_time
        ut11, ut12 = erfa.utcut1(utc1, utc2, np.asarray(eop.dut1_s, float))
    X, Y, s = _xys_interpolated(tt1, tt2)
    rpom = erfa.pom00(np.asarray(eop.xp_arcsec, float) * erfa.DAS2R, np.asarray(eop.yp_arcsec, float) * erfa.DAS2R,
                      erfa.sp00(tt1, tt2))
    return erfa.c2tcio(erfa.c2ixys(X, Y, s), erfa.era00(ut11, ut12), rpom)


def R_i_enu(times, site, eop=None) -> np.ndarray:
    """``(n, 3, 3)`` ENU at ``site`` (anything with ``latitude_deg``, ``longitude_deg``) → inertial (GCRS)
    at UTC ``times``: ``R_i_enu = R_itrs_gcrsᵀ R_enu_itrsᵀ``."""
    R_enu_i = R_enu_itrs(site.latitude_deg, site.longitude_deg) @ R_itrs_gcrs(times, eop)
    return np.swapaxes(R_enu_i, -1, -2)


def earth_rate_enu_rad_s(latitude_deg: float) -> np.ndarray:
    """The Earth's angular velocity in geodetic ENU, ``ω (0, cos B, sin B)`` (polar motion, ≈ 1e-6 rad, and
    the CIP's motion in GCRS, ≈ 1e-11 rad/s, left out)."""
    B = np.radians(latitude_deg)
    return EARTH_RATE_RAD_S * np.array([0.0, np.cos(B), np.sin(B)])
