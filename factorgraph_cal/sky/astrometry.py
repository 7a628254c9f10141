"""Catalog star + time + site (+ weather) → apparent unit vector in local ENU.

Two models (method.md §4):

* ``paper`` — the source method, steps 1–6: space motion to the epoch (ERFA
  ``pmsafe``), relativistic annual aberration with the Earth's barycentric
  velocity (``epv00``, ``ab``), GCRS → ITRS by ``c2t06a`` (IAU 2006/2000A,
  ERA from UT1, polar motion), ITRS → ENU, and plane-parallel Snell refraction
  ``n sin z_obs = sin z`` with ``n − 1 = 77.6e-6 (P/T)(1 + 7.52e-3 λ⁻²)``
  (P in hPa, T in K, λ in µm; no humidity term).  No light deflection,
  diurnal aberration or annual parallax.
* ``full`` (default) — the complete IAU/ERFA chain: ``apco13`` once per frame
  (light deflection, annual + diurnal aberration, parallax, precession-
  nutation, Earth rotation, polar motion, refraction constants from pressure,
  temperature, humidity and wavelength), then ``atciq`` + ``atioq``
  vectorized over the (star, frame) pairs.

Missing weather: the standard atmosphere at the site height,
``T = 15 °C − 6.5 K/km · H``, ``P = 1013.25 hPa · (1 − 0.0065 H / 288.15 K)^5.25588``,
relative humidity 0 (the ISA is dry), wavelength 0.55 µm.

Earth orientation (UT1 − UTC, xp, yp) comes from astropy's bundled IERS
tables, never downloaded (``auto_download = False``, ``auto_max_age = None``),
unless the session gives ``[earth_orientation]``.  A time the tables do not
cover raises :class:`AstrometryError` saying so and what to supply.
"""

from __future__ import annotations

import functools
import os
import pickle
import tempfile
import warnings
from dataclasses import dataclass
from types import SimpleNamespace

import astropy
import astropy_iers_data
import erfa
import numpy as np
from astropy.time import Time
from astropy.utils import iers

from factorgraph_cal.io.session import Site
from factorgraph_cal.sky.catalog import default_cache_dir

iers.conf.auto_download = False
iers.conf.auto_max_age = None

MODELS = ("full", "paper")
DEFAULT_ZENITH_LIMIT_DEG = {"full": 70.0, "paper": 50.0}
STANDARD_WAVELENGTH_UM = 0.55
_MAS_TO_RAD = erfa.DAS2R * 1e-3
_IERS_SOURCE = {iers.FROM_IERS_B: "IERS-B (final)", iers.FROM_IERS_A: "IERS-A (final)",
                iers.FROM_IERS_A_PREDICTION: "IERS-A (predicted)"}


class AstrometryWarning(UserWarning):
    """The astrometry ran on an assumption worth knowing (names it)."""


class AstrometryError(ValueError):
    """Astrometry cannot be computed as asked (e.g. a date outside the IERS tables)."""


# ----------------------------------------------------------------------------- atmosphere


def standard_atmosphere(height_m: float) -> tuple[float, float]:
    """ISA troposphere at ``height_m``: ``(pressure_hpa, temperature_c)``."""
    T_k = 288.15 - 0.0065 * height_m
    return 1013.25 * (T_k / 288.15) ** 5.25588, T_k - 273.15


@dataclass(frozen=True)
class Atmosphere:
    """The weather used: the session's values, gaps filled from the standard atmosphere."""

    pressure_hpa: float
    temperature_c: float
    relative_humidity: float
    wavelength_um: float
    from_standard: tuple[str, ...] = ()  # which values came from the standard atmosphere

    @classmethod
    def at_site(cls, height_m, pressure_hpa=None, temperature_c=None, relative_humidity=None,
                wavelength_um=None) -> "Atmosphere":
        p_std, t_std = standard_atmosphere(height_m)
        filled = []
        if pressure_hpa is None:
            pressure_hpa = p_std
            filled.append("pressure_hpa")
        if temperature_c is None:
            temperature_c = t_std
            filled.append("temperature_c")
        if relative_humidity is None:
            relative_humidity = 0.0
            filled.append("relative_humidity")
        if wavelength_um is None:
            wavelength_um = STANDARD_WAVELENGTH_UM
            filled.append("wavelength_um")
        return cls(float(pressure_hpa), float(temperature_c), float(relative_humidity), float(wavelength_um),
                   tuple(filled))

    def refractivity_paper(self) -> float:
        """``n − 1 = 77.6e-6 (P/T)(1 + 7.52e-3 λ⁻²)``: dry air, optical (the paper model)."""
        return 77.6e-6 * self.pressure_hpa / (self.temperature_c + 273.15) * (1.0 + 7.52e-3 / self.wavelength_um**2)


# ----------------------------------------------------------------------------- time and EOP


def as_utc_time(time_utc) -> Time:
    """An ISO string (``Z`` allowed), a sequence of them, or an astropy ``Time`` → UTC ``Time``."""
    if isinstance(time_utc, Time):
        return time_utc.utc
    arr = np.atleast_1d(np.asarray(time_utc, dtype=object))
    strings = [str(s).strip().rstrip("Zz") for s in arr.ravel()]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", erfa.ErfaWarning)
        try:
            t = Time(strings, format="isot", scale="utc")
        except ValueError:
            t = Time(strings, scale="utc")
    dubious = [w for w in caught if issubclass(w.category, erfa.ErfaWarning) and "dubious year" in str(w.message)]
    for w in caught:  # anything else is not ours to swallow
        if w not in dubious:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if dubious:
        early = min(strings) < "1960"
        warnings.warn(AstrometryWarning(
            f"times from {min(strings)} lie before 1960, where UTC is not defined by leap seconds: ERFA's "
            "UTC there is approximate" if early else
            f"times up to {max(strings)} lie beyond the leap-second table of this ERFA ({erfa.__version__}): "
            "UTC − TAI is taken as at its end (a leap second announced since would be missed)"), stacklevel=2)
    return t.reshape(arr.shape) if np.ndim(time_utc) else t[0]


@dataclass(frozen=True, eq=False)
class EarthOrientationUsed:
    """UT1 − UTC and polar motion used for each time, and where they came from."""

    dut1_s: np.ndarray
    xp_arcsec: np.ndarray
    yp_arcsec: np.ndarray
    source: str

    def summary(self) -> dict:
        """The ``earth_orientation`` record of results.json: ``[min, max]`` of each, and the source."""
        rng = lambda a: [float(np.min(a)), float(np.max(a))]  # noqa: E731
        return {"dut1_s": rng(self.dut1_s), "xp_arcsec": rng(self.xp_arcsec), "yp_arcsec": rng(self.yp_arcsec),
                "source": self.source}


@functools.lru_cache(maxsize=1)
def _eop_table():
    """astropy's Earth-orientation table (bundled IERS-A + IERS-B, no download), kept pickled in the
    cache directory: parsing the bundled text tables costs ≈ 1 s per process, unpickling ≈ 15 ms.  The
    cache is keyed by the astropy and astropy-iers-data versions, so an update
    of either is picked up; a cache that does not load is rebuilt, never trusted."""
    key = f"astropy {astropy.__version__} | astropy-iers-data {astropy_iers_data.__version__}"
    cache_file = default_cache_dir() / "iers-table.pkl"
    try:
        with open(cache_file, "rb") as fh:
            cached_key, table = pickle.load(fh)
        if cached_key == key and isinstance(table, iers.IERS):
            return table
    except Exception:  # absent, corrupt or foreign: rebuilt below
        pass
    table = iers.earth_orientation_table.get()
    try:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache_file.parent, prefix=".iers-table-", suffix=".pkl")
        with os.fdopen(fd, "wb") as fh:
            pickle.dump((key, table), fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, cache_file)
    except OSError:
        pass  # no cache: the tables are parsed in every process, as astropy does
    return table


def earth_orientation(t: Time, override=None) -> EarthOrientationUsed:
    """EOP at UTC times ``t``: from ``override`` (an object with ``dut1_s``,
    ``xp_arcsec``, ``yp_arcsec``), else interpolated in the bundled IERS tables.
    """
    t = np.atleast_1d(t)
    n = t.shape
    if override is not None:
        return EarthOrientationUsed(np.full(n, override.dut1_s), np.full(n, override.xp_arcsec),
                                    np.full(n, override.yp_arcsec), "session.toml [earth_orientation]")
    table = _eop_table()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # out-of-range is reported below, with advice
        dut1, st_ut1 = table.ut1_utc(t, return_status=True)
        xp, yp, st_pm = table.pm_xy(t, return_status=True)
    status = np.minimum(st_ut1, st_pm)
    bad = status < 0
    if np.any(bad):
        first = t[np.flatnonzero(bad)[0]]
        mjd = table["MJD"].value
        span = Time([mjd[0], mjd[-1]], format="mjd", scale="utc").iso
        side = "before" if np.any(status == iers.TIME_BEFORE_IERS_RANGE) else "after"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year": said once by as_utc_time
            first_iso = first.isot
        raise AstrometryError(
            f"time {first_iso}Z is {side} the bundled IERS Earth-orientation tables "
            f"(astropy-iers-data, {span[0][:10]} … {span[1][:10]}); give UT1−UTC and polar motion in "
            f"session.toml [earth_orientation] (dut1_s, xp_arcsec, yp_arcsec), or update astropy-iers-data")
    sources = sorted({_IERS_SOURCE[int(s)] for s in np.unique(status)})
    return EarthOrientationUsed(np.asarray(dut1.to_value("s")), np.asarray(xp.to_value("arcsec")),
                                np.asarray(yp.to_value("arcsec")), "astropy bundled " + " + ".join(sources))


def utc_parts(t: Time):
    """UTC as ERFA's two-part Julian date (jd1, jd2) arrays."""
    t = np.atleast_1d(t.utc)
    return np.asarray(t.jd1, dtype=float), np.asarray(t.jd2, dtype=float)


def tt_parts(utc1, utc2):
    """TT = UTC + ΔAT + 32.184 s (erfa.utctai, erfa.taitt), two-part Julian dates."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year" past the leap-second table
        tai1, tai2 = erfa.utctai(utc1, utc2)
        return erfa.taitt(tai1, tai2)


# ----------------------------------------------------------------------------- geometry


def R_enu_itrs(latitude_deg: float, longitude_deg: float) -> np.ndarray:
    """Rows e, n, u at geodetic (B, L): ``e = (−sin L, cos L, 0)``,
    ``n = (−sin B cos L, −sin B sin L, cos B)``, ``u = (cos B cos L, cos B sin L, sin B)``."""
    B, L = np.radians(latitude_deg), np.radians(longitude_deg)
    return np.array([
        [-np.sin(L), np.cos(L), 0.0],
        [-np.sin(B) * np.cos(L), -np.sin(B) * np.sin(L), np.cos(B)],
        [np.cos(B) * np.cos(L), np.cos(B) * np.sin(L), np.sin(B)],
    ])


def enu_from_az_zd(azimuth_rad, zenith_rad):
    """Azimuth (from North through East) and zenith distance → ENU unit vectors."""
    sz = np.sin(zenith_rad)
    return np.stack([sz * np.sin(azimuth_rad), sz * np.cos(azimuth_rad), np.cos(zenith_rad)], axis=-1)


def zenith_deg_of(s_enu) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.asarray(s_enu)[..., 2], -1.0, 1.0)))


def refract_plane_parallel(s_enu, refractivity: float):
    """Snell at the observer: ``n sin z_obs = sin z`` at constant azimuth (z = true zenith distance)."""
    s = np.asarray(s_enu, dtype=float)
    horiz = np.hypot(s[..., 0], s[..., 1])
    z = np.arctan2(horiz, s[..., 2])
    z_obs = np.arcsin(np.sin(z) / (1.0 + refractivity))
    z_obs = np.where(z < np.pi / 2, z_obs, z)  # below the horizon: leave unrefracted (flagged anyway)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(horiz > 0, np.sin(z_obs) / np.where(horiz > 0, horiz, 1.0), 0.0)
    return np.stack([s[..., 0] * scale, s[..., 1] * scale, np.cos(z_obs)], axis=-1)


# ----------------------------------------------------------------------------- the chain


def space_motion(ra_rad, dec_rad, pmra_mas_per_yr, pmdec_mas_per_yr, parallax_mas, rv_km_s, epoch_jyear,
                 tt1, tt2):
    """Catalog place at ``epoch_jyear`` → ``(ra, dec, pmr, pmd, parallax_arcsec, rv)`` at TT ``tt1 + tt2``
    by ERFA ``pmsafe`` (rigorous straight-line space motion); ``pmr`` is dα/dt in rad/yr.

    ERFA wants dα/dt, not μ_α cos δ; a parallax ≤ 0 is treated by pmsafe as a distant star.
    """
    ep1, ep2 = erfa.epj2jd(epoch_jyear)
    pmr = pmra_mas_per_yr * _MAS_TO_RAD / np.cos(dec_rad)
    pmd = pmdec_mas_per_yr * _MAS_TO_RAD
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)  # "distance overridden" for px ≤ 0 is expected
        return erfa.pmsafe(ra_rad, dec_rad, pmr, pmd, parallax_mas * 1e-3, rv_km_s, ep1, ep2, tt1, tt2)


ASTROM_GRID_S = 60.0  # node spacing of the slowly varying terms (CIP X, Y, s; the Earth's barycentric pv)


def full_frame_astrom(utc1, utc2, site: Site, atmosphere: Atmosphere, eop: EarthOrientationUsed,
                      per_frame: bool = False):
    """ERFA ``apco13`` per frame: the star-independent parameters of the full chain.

    For a night of many frames, apco13's own steps with its two costly series — the CIP's X, Y, s
    (``xys06a``: ``pnm06a``, ``bpn2xy``, ``s06``, ≈ 0.2 ms a date) and the Earth's ephemeris (``epv00``) —
    evaluated on nodes every ASTROM_GRID_S of TT and interpolated linearly to each frame: their fastest
    terms (the fortnightly nutation, the Moon's pull on the Earth) bend by ≈ 1e-9″ over a minute (the
    interpolation's error, (2π h / P)² A / 8).  The Earth rotation angle, the TIO locator, polar motion
    and the observer's place are each frame's own (``era00``, ``sp00``, ``apco``), as in apco13.  Tested
    against apco13 per frame.  ``per_frame``: apco13 for every frame (the simulator's truth)."""
    utc1, utc2 = np.atleast_1d(np.asarray(utc1, dtype=float)), np.atleast_1d(np.asarray(utc2, dtype=float))
    elong, phi = np.radians(site.longitude_deg), np.radians(site.latitude_deg)
    xp, yp = eop.xp_arcsec * erfa.DAS2R, eop.yp_arcsec * erfa.DAS2R
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        tt1, tt2 = tt_parts(utc1, utc2)
        t_days = (tt1 - tt1[0]) + tt2 if len(tt1) else tt2  # TT days since tt1[0] (two-part: full precision)
        span_s = 86400.0 * (float(np.max(t_days) - np.min(t_days))) if len(t_days) else 0.0
        n_nodes = int(np.ceil(span_s / ASTROM_GRID_S)) + 1
        if per_frame or len(utc1) <= 2 * n_nodes + 2:  # few frames: apco13 itself
            astrom, _eo = erfa.apco13(utc1, utc2, eop.dut1_s, elong, phi, site.height_m, xp, yp,
                                      atmosphere.pressure_hpa, atmosphere.temperature_c,
                                      atmosphere.relative_humidity, atmosphere.wavelength_um)
            return astrom
        nodes = np.min(t_days) + np.arange(n_nodes) * (ASTROM_GRID_S / 86400.0)
        x_n, y_n, s_n = erfa.xys06a(np.full(n_nodes, tt1[0]), nodes)
        ehpv_n, ebpv_n = erfa.epv00(np.full(n_nodes, tt1[0]), nodes)
        lin = lambda v: np.interp(t_days, nodes, v)  # noqa: E731
        x, y, s = lin(x_n), lin(y_n), lin(s_n)
        ebpv = np.zeros(len(utc1), dtype=ebpv_n.dtype)
        for k in range(3):
            ebpv["p"][:, k], ebpv["v"][:, k] = lin(ebpv_n["p"][:, k]), lin(ebpv_n["v"][:, k])
        ehp = np.stack([lin(ehpv_n["p"][:, k]) for k in range(3)], axis=-1)
        ut11, ut12 = erfa.utcut1(utc1, utc2, eop.dut1_s)
        theta = erfa.era00(ut11, ut12)
        sp = erfa.sp00(tt1, tt2)
        refa, refb = erfa.refco(atmosphere.pressure_hpa, atmosphere.temperature_c, atmosphere.relative_humidity,
                                atmosphere.wavelength_um)
        return erfa.apco(tt1, tt2, ebpv, ehp, x, y, s, theta, elong, phi, site.height_m, xp, yp, sp, refa, refb)


@dataclass(frozen=True, eq=False)
class PaperFrameTerms:
    """Per frame, the paper model's star-independent terms."""

    v_c: np.ndarray  # (n, 3) barycentric velocity of the Earth / c, BCRS (epv00)
    sun_distance_au: np.ndarray  # (n,) |heliocentric position of the Earth|
    bm1: np.ndarray  # sqrt(1 − |v|²)
    R_itrs_gcrs: np.ndarray  # (n, 3, 3) c2t06a: W(xp, yp) R(ERA) N P


def paper_frame_terms(tt1, tt2, ut11, ut12, eop: EarthOrientationUsed) -> PaperFrameTerms:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        pvh, pvb = erfa.epv00(tt1, tt2)
        rc2t = erfa.c2t06a(tt1, tt2, ut11, ut12, eop.xp_arcsec * erfa.DAS2R, eop.yp_arcsec * erfa.DAS2R)
    v_c = pvb["v"] / erfa.DC  # au/day → units of c
    return PaperFrameTerms(v_c, np.linalg.norm(pvh["p"], axis=-1), np.sqrt(1.0 - np.sum(v_c * v_c, axis=-1)), rc2t)


def annual_aberration(p_bcrs, terms: PaperFrameTerms, frame_index) -> np.ndarray:
    """Relativistic annual aberration (ERFA ``ab``): natural BCRS direction → proper GCRS
    direction, with each pair's frame velocity ``terms.v_c[frame_index]``."""
    fi = np.asarray(frame_index, dtype=np.int64)
    return erfa.ab(p_bcrs, terms.v_c[fi], terms.sun_distance_au[fi], terms.bm1[fi])


def apparent_enu_pairs(stars, star_index, times: Time, frame_index, site: Site, atmosphere: Atmosphere,
                       eop: EarthOrientationUsed, model: str = "full", per_frame: bool = False):
    """ENU unit vectors for pairs ``(star_index[k], frame_index[k])``.

    ``stars``: an object with ``ra_rad, dec_rad, pmra_mas_per_yr, pmdec_mas_per_yr,
    parallax_mas, radial_velocity_km_s, epoch_jyear`` arrays (a :class:`~factorgraph_cal.sky.catalog.Catalog`).
    ``times``: the frames' UTC times; ``eop`` for each of them.  The frame-dependent
    part (ERFA ``apco13`` or ``epv00`` + ``c2t06a``) is computed once per frame (``per_frame``: apco13
    itself for each, else full_frame_astrom's nodes for a long night).
    """
    if model not in MODELS:
        raise ValueError(f"model: expected one of {', '.join(MODELS)}, got {model!r}")
    star_index = np.asarray(star_index, dtype=np.int64)
    frame_index = np.asarray(frame_index, dtype=np.int64)
    utc1, utc2 = utc_parts(times)
    tt1, tt2 = tt_parts(utc1, utc2)
    take = lambda a: np.asarray(a, dtype=float)[star_index]  # noqa: E731
    args = (take(stars.ra_rad), take(stars.dec_rad), take(stars.pmra_mas_per_yr), take(stars.pmdec_mas_per_yr),
            take(stars.parallax_mas), take(stars.radial_velocity_km_s), take(stars.epoch_jyear))

    if model == "full":
        # to ERFA's reference epoch J2000.0 (TDB ≈ TT), then atciq applies the motion to the date itself
        ra0, dec0, pmr, pmd, px, rv = space_motion(*args, erfa.DJ00, 0.0)
        a = full_frame_astrom(utc1, utc2, site, atmosphere, eop, per_frame)[frame_index]
        ri, di = erfa.atciq(ra0, dec0, pmr, pmd, px, rv, a)
        aob, zob, _hob, _dob, _rob = erfa.atioq(ri, di, a)
        return enu_from_az_zd(aob, zob)

    # paper: steps 1–6 of method.md §4
    ra2, dec2, *_ = space_motion(*args, tt1[frame_index], tt2[frame_index])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ut11, ut12 = erfa.utcut1(utc1, utc2, eop.dut1_s)
    f = paper_frame_terms(tt1, tt2, ut11, ut12, eop)
    p_gcrs = annual_aberration(erfa.s2c(ra2, dec2), f, frame_index)
    R_enu_gcrs = R_enu_itrs(site.latitude_deg, site.longitude_deg) @ f.R_itrs_gcrs
    s_enu = np.einsum("kij,kj->ki", R_enu_gcrs[frame_index], p_gcrs)
    return refract_plane_parallel(s_enu, atmosphere.refractivity_paper())


def observed_enu(ra_deg, dec_deg, pmra_mas_per_yr, pmdec_mas_per_yr, parallax_mas, epoch_jyear, time_utc,
                 latitude_deg, longitude_deg, height_m, pressure_hpa=None, temperature_c=None,
                 relative_humidity=None, wavelength_um=None, model="full", radial_velocity_km_s=0.0,
                 earth_orientation_override=None) -> np.ndarray:
    """Apparent (observed) ENU unit vectors, ``(n, 3)``, of catalog stars at UTC times.

    Star arguments and ``time_utc`` (ISO string, astropy ``Time``, or arrays of
    them) broadcast against each other; ``pmra`` is μ_α cos δ.  Weather ``None``:
    the standard atmosphere at ``height_m``.  ``model``: ``"full"`` or ``"paper"``.
    """
    t = as_utc_time(time_utc)
    t_flat = np.atleast_1d(t)
    star_args = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (
        ra_deg, dec_deg, pmra_mas_per_yr, pmdec_mas_per_yr, parallax_mas, epoch_jyear, radial_velocity_km_s)))
    time_pos = np.arange(t_flat.size).reshape(t_flat.shape)
    b = np.broadcast_arrays(*star_args, time_pos)
    ra, dec, pmra, pmdec, px, ep, rv, tpos = (np.ravel(x) for x in b)
    # one frame per distinct time
    jd = np.stack([np.atleast_1d(t_flat.jd1)[tpos], np.atleast_1d(t_flat.jd2)[tpos]], axis=1)
    uniq, frame_index = np.unique(jd, axis=0, return_inverse=True)
    times = Time(uniq[:, 0], uniq[:, 1], format="jd", scale="utc")

    stars = SimpleNamespace(ra_rad=np.radians(ra), dec_rad=np.radians(dec), pmra_mas_per_yr=pmra,
                            pmdec_mas_per_yr=pmdec, parallax_mas=px, radial_velocity_km_s=rv, epoch_jyear=ep)

    atm = Atmosphere.at_site(height_m, pressure_hpa, temperature_c, relative_humidity, wavelength_um)
    eop = earth_orientation(times, earth_orientation_override)
    return apparent_enu_pairs(stars, np.arange(ra.size), times, frame_index.ravel(),
                              Site(latitude_deg, longitude_deg, height_m), atm, eop, model)


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True, eq=False)
class StarDirections:
    """Apparent directions of a session's identified detections."""

    detection_index: np.ndarray  # rows of session.detections
    frame_index: np.ndarray  # rows of session.frames
    s_enu: np.ndarray  # (n, 3)
    zenith_deg: np.ndarray
    beyond_limit: np.ndarray  # zenith distance > zenith_limit_deg: excluded from the calibration
    model: str
    zenith_limit_deg: float
    atmosphere: Atmosphere
    eop: EarthOrientationUsed  # per frame of the session


def session_star_directions(session, model: str = "full", zenith_limit_deg: float | None = None,
                            catalog=None, refraction: bool = True) -> StarDirections:
    """All identified (star, frame) pairs of a session at once, the frame part once per frame.
    ``refraction=False`` (a site not known precisely): no refraction (pressure 0)."""
    if model not in MODELS:
        raise ValueError(f"model: expected one of {', '.join(MODELS)}, got {model!r}")
    limit = DEFAULT_ZENITH_LIMIT_DEG[model] if zenith_limit_deg is None else float(zenith_limit_deg)
    det = session.detections
    cat = catalog if catalog is not None else session.catalog()
    times = as_utc_time(list(session.frames.time_utc))
    eop = earth_orientation(times, session.earth_orientation)
    w = session.weather
    atm = Atmosphere.at_site(session.site.height_m, w.pressure_hpa if refraction else 0.0, w.temperature_c,
                             w.relative_humidity, w.wavelength_um)
    if det is None or not det.identified.any():
        empty = np.zeros(0, dtype=np.int64)
        return StarDirections(empty, empty, np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=bool), model, limit,
                              atm, eop)
    rows = np.flatnonzero(det.identified)
    star_index = cat.index_of(det.star_id[rows])
    if np.any(star_index < 0):
        bad = det.star_id[rows[np.flatnonzero(star_index < 0)[0]]]
        raise AstrometryError(f"star '{bad}' is not in the catalog")
    frame_pos = {f: i for i, f in enumerate(session.frames.frame.tolist())}
    frame_index = np.array([frame_pos[f] for f in det.frame[rows].tolist()], dtype=np.int64)
    s_enu = apparent_enu_pairs(cat, star_index, times, frame_index, session.site, atm, eop, model)
    z = zenith_deg_of(s_enu)
    return StarDirections(rows, frame_index, s_enu, z, z > limit, model, limit, atm, eop)
