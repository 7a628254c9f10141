"""Astrometry against ERFA/SOFA's published test values and astropy, and the size of each correction."""

import zlib

import erfa
import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import AltAz, Distance, EarthLocation, SkyCoord
from astropy.time import Time

import helpers
from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.io.session import EarthOrientation, read_session

MAS = np.radians(1 / 3.6e6)
ARCSEC = np.radians(1 / 3600)


def angle_rad(a, b):
    """Angle between unit vectors, accurate at tiny angles (atan2 of |a×b| and a·b)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def az_zd(s_enu):
    return np.arctan2(s_enu[..., 0], s_enu[..., 1]), np.arctan2(np.hypot(s_enu[..., 0], s_enu[..., 1]), s_enu[..., 2])


# --------------------------------------------------------------- ERFA / SOFA published test values (t_erfa_c.c)

ERFA_SITE = dict(latitude_deg=np.degrees(-1.2345856), longitude_deg=np.degrees(-0.527800806), height_m=2738.0)
ERFA_UTC = Time(2456384.5, 0.969254051, format="jd", scale="utc")
ERFA_EOP = EarthOrientation(dut1_s=0.1550675, xp_arcsec=2.47230737e-7 / erfa.DAS2R, yp_arcsec=1.82640464e-6 / erfa.DAS2R)


def test_full_model_reproduces_erfa_t_atco13():
    """t_atco13: rc = 2.71, dc = 0.174 (J2000), pr = 1e-5, pd = 5e-6 rad/yr, px = 0.1″, rv = 55 km/s,
    731 hPa, 12.8 °C, RH 0.59, 0.55 µm → aob = 0.9251774485485515207e-1, zob = 1.407661405256499357 rad."""
    rc, dc = 2.71, 0.174
    s = am.observed_enu(np.degrees(rc), np.degrees(dc), 1e-5 * np.cos(dc) / MAS, 5e-6 / MAS, 100.0, 2000.0, ERFA_UTC,
                        **ERFA_SITE, pressure_hpa=731.0, temperature_c=12.8, relative_humidity=0.59,
                        wavelength_um=0.55, radial_velocity_km_s=55.0, earth_orientation_override=ERFA_EOP)
    az, zd = az_zd(s[0])
    assert az == pytest.approx(0.9251774485485515207e-1, abs=1e-11)
    assert zd == pytest.approx(1.407661405256499357, abs=1e-11)


def test_refraction_constants_reproduce_erfa_t_refco():
    """t_refco: 800 hPa, 10 °C, RH 0.9, 0.4 µm → A = 0.2264949956241415009e-3, B = −0.2598658261729343970e-6 rad,
    as used by our per-frame context (apco13 → refa, refb)."""
    atm = am.Atmosphere.at_site(0.0, 800.0, 10.0, 0.9, 0.4)
    eop = am.earth_orientation(Time(["2013-04-02T23:15:43"], scale="utc"), ERFA_EOP)
    utc1, utc2 = am.utc_parts(Time(["2013-04-02T23:15:43"], scale="utc"))
    astrom = am.full_frame_astrom(utc1, utc2, am.Site(**ERFA_SITE), atm, eop)
    assert astrom["refa"][0] == pytest.approx(0.2264949956241415009e-3, abs=1e-15)
    assert astrom["refb"][0] == pytest.approx(-0.2598658261729343970e-6, abs=1e-18)


def test_paper_terms_reproduce_erfa_t_epv00():
    """t_epv00 at TT 2400000.5 + 53411.52501161: barycentric velocity (−0.1091874268116823295e-1,
    −0.1246525461732861538e-1, −0.5404773180966231279e-2) au/d; heliocentric position
    (−0.7757238809297706813, 0.5598052241363340596, 0.2426998466481686993) au."""
    eop = am.EarthOrientationUsed(np.zeros(1), np.zeros(1), np.zeros(1), "test")
    f = am.paper_frame_terms(np.array([2400000.5]), np.array([53411.52501161]), np.array([2400000.5]),
                             np.array([53411.52501161]), eop)
    np.testing.assert_allclose(f.v_c[0] * erfa.DC, [-0.1091874268116823295e-1, -0.1246525461732861538e-1,
                                                    -0.5404773180966231279e-2], atol=1e-15)
    assert f.sun_distance_au[0] == pytest.approx(np.linalg.norm([-0.7757238809297706813, 0.5598052241363340596,
                                                                 0.2426998466481686993]), abs=1e-14)


def test_paper_aberration_reproduces_erfa_t_ab():
    """t_ab: the relativistic aberration step the paper model applies (am.annual_aberration)."""
    pnat = np.array([-0.76321968546737951, -0.60869453983060384, -0.21676408580639883])
    v = np.array([2.1044018893653786e-5, -8.9108923304429319e-5, -3.8633714797716569e-5])
    terms = am.PaperFrameTerms(v[None], np.array([0.99980921395708788]), np.array([0.99999999506209258]),
                               np.eye(3)[None])
    ppr = am.annual_aberration(pnat[None], terms, [0])[0]
    np.testing.assert_allclose(ppr, [-0.7631631094219556269, -0.6087553082505590832, -0.2167926269368471279],
                               atol=1e-12)


# --------------------------------------------------------------- against astropy

SITES = [(55.75, 37.62, 180.0), (-24.63, -70.40, 2635.0), (52.08, 4.37, 5.0)]  # Moscow, Paranal, Noordwijk
DATES = ["2019-07-29T20:47:26", "2023-10-03T20:15:07.25", "2026-03-20T02:00:00"]


@pytest.mark.parametrize("site", SITES, ids=["moscow", "paranal", "noordwijk"])
@pytest.mark.parametrize("date", DATES)
def test_full_model_matches_astropy_altaz_to_1_mas(site, date):
    """astropy SkyCoord.apply_space_motion(...).transform_to(AltAz(pressure, temperature, relative_humidity,
    obswl)) with the same bundled IERS table; 1000 random stars with random proper motions and parallaxes."""
    lat, lon, h = site
    rng = np.random.default_rng(zlib.crc32(repr((site, date)).encode()))  # deterministic per case
    n = 1000
    ra = rng.uniform(0, 360, n)
    dec = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    pmra, pmdec = rng.normal(0, 200, n), rng.normal(0, 200, n)
    px = rng.uniform(0.5, 400, n)
    weather = dict(pressure_hpa=990.0 * np.exp(-h / 8400), temperature_c=6.0, relative_humidity=0.6, wavelength_um=0.65)
    ours = am.observed_enu(ra, dec, pmra, pmdec, px, 1991.25, date + "Z", lat, lon, h, **weather)

    t = Time(date, scale="utc")
    c = SkyCoord(ra=ra * u.deg, dec=dec * u.deg, pm_ra_cosdec=pmra * u.mas / u.yr, pm_dec=pmdec * u.mas / u.yr,
                 distance=Distance(parallax=px * u.mas), radial_velocity=np.zeros(n) * u.km / u.s,
                 obstime=Time(1991.25, format="jyear", scale="tt"), frame="icrs")
    frame = AltAz(obstime=t, location=EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m),
                  pressure=weather["pressure_hpa"] * u.hPa, temperature=weather["temperature_c"] * u.deg_C,
                  relative_humidity=weather["relative_humidity"], obswl=weather["wavelength_um"] * u.micron)
    aa = c.apply_space_motion(new_obstime=t).transform_to(frame)
    ref = am.enu_from_az_zd(aa.az.rad, np.pi / 2 - aa.alt.rad)
    up = ref[:, 2] > np.cos(np.radians(80))
    assert up.sum() > 300
    assert np.max(angle_rad(ours[up], ref[up])) <= 1 * MAS


# --------------------------------------------------------------- sizes of the corrections

def test_annual_aberration_is_20_5_arcsec_over_a_year():
    """A star at the ecliptic pole is displaced by κ ≈ 20.5″ all year (±1.7 % with the orbit's eccentricity)."""
    times = Time("2023-01-01T00:00:00", scale="tt") + np.arange(0, 365, 5) * u.day
    tt1, tt2 = times.jd1, times.jd2
    eop = am.EarthOrientationUsed(np.zeros(len(times)), np.zeros(len(times)), np.zeros(len(times)), "test")
    f = am.paper_frame_terms(tt1, tt2, tt1, tt2, eop)
    pole = erfa.s2c(np.radians(270.0), np.radians(66.5607))
    shifted = am.annual_aberration(np.broadcast_to(pole, (len(times), 3)), f, np.arange(len(times)))
    shift_arcsec = angle_rad(shifted, pole) / ARCSEC
    assert np.mean(shift_arcsec) == pytest.approx(20.496, abs=0.05)
    assert 20.0 < shift_arcsec.min() and shift_arcsec.max() < 20.9


@pytest.mark.parametrize("lat", [0.0, 55.75, -70.0])
def test_diurnal_aberration_is_0_32_arcsec_cos_latitude(lat):
    """The observer's rotation speed ω N cos B (N: prime-vertical radius) over c: 0.32″ cos B."""
    utc1, utc2 = am.utc_parts(Time(["2023-10-03T20:00:00"], scale="utc"))
    eop = am.EarthOrientationUsed(np.zeros(1), np.zeros(1), np.zeros(1), "test")
    atm = am.Atmosphere.at_site(0.0)
    topo = am.full_frame_astrom(utc1, utc2, am.Site(lat, 37.0, 0.0), atm, eop)
    pvh, pvb = erfa.epv00(*am.tt_parts(utc1, utc2))
    geo_v = pvb["v"][0] / erfa.DC
    diurnal_arcsec = np.linalg.norm(topo["v"][0] - geo_v) / ARCSEC
    assert diurnal_arcsec == pytest.approx(0.32 * np.cos(np.radians(lat)), rel=0.01, abs=1e-4)


def test_refraction_at_45_degrees_in_the_standard_atmosphere_matches_erfa_refco():
    """Refraction through our chain at z ≈ 45° against ERFA's own two-term model at the same weather,
    ``R = A tan z + B tan³ z`` with (A, B) from ``erfa.refco`` (1013.25 hPa, 15 °C, RH 0, 0.55 µm: the
    standard atmosphere at sea level that the default weather fills in). ±0.05″: evaluating the model at
    the unrefracted rather than the refracted z differs by R · A sec²z ≈ 0.03″ here."""
    import erfa

    t = "2023-10-03T20:15:07Z"
    # pick the direction at true zenith distance 45° by aiming the site: search over declinations
    decs = np.linspace(-30, 89, 2000)
    s_vac = am.observed_enu(30.0, decs, 0, 0, 0, 2000.0, t, 55.75, 37.62, 0.0, pressure_hpa=0.0)
    s_std = am.observed_enu(30.0, decs, 0, 0, 0, 2000.0, t, 55.75, 37.62, 0.0)  # standard atmosphere
    z_vac = np.degrees(az_zd(s_vac)[1])
    k = np.argmin(np.abs(z_vac - 45.0))
    assert abs(z_vac[k] - 45.0) < 0.1
    refraction_arcsec = (az_zd(s_vac[k])[1] - az_zd(s_std[k])[1]) / ARCSEC
    atm = am.Atmosphere.at_site(0.0)
    assert atm.pressure_hpa == 1013.25 and atm.temperature_c == 15.0
    A, B = erfa.refco(atm.pressure_hpa, atm.temperature_c, atm.relative_humidity, atm.wavelength_um)
    tan_z = np.tan(az_zd(s_std[k])[1])
    assert refraction_arcsec == pytest.approx((A * tan_z + B * tan_z**3) / ARCSEC, abs=0.05)
    # and the paper model's Snell refraction agrees at this zenith distance to about an arc-second
    s_paper = am.observed_enu(30.0, decs[k], 0, 0, 0, 2000.0, t, 55.75, 37.62, 0.0, model="paper")[0]
    s_paper_vac = am.observed_enu(30.0, decs[k], 0, 0, 0, 2000.0, t, 55.75, 37.62, 0.0, model="paper",
                                  pressure_hpa=1e-9)[0]
    paper_refraction = (az_zd(s_paper_vac)[1] - az_zd(s_paper)[1]) / ARCSEC
    assert paper_refraction == pytest.approx(refraction_arcsec, abs=1.5)


def test_polar_motion_on_2023_10_03():
    """method.md §4: on 2023-10-03 xp ≈ 0.300″, yp ≈ 0.329″ (IERS)."""
    eop = am.earth_orientation(Time(["2023-10-03T20:00:00"], scale="utc"))
    assert eop.xp_arcsec[0] == pytest.approx(0.300, abs=0.005)
    assert eop.yp_arcsec[0] == pytest.approx(0.329, abs=0.005)
    assert "IERS-B (final)" in eop.source


@pytest.mark.parametrize("dec", [0.0, 30.0, 60.0])
def test_one_second_of_ut1_moves_a_star_by_15_04_arcsec_cos_dec(dec):
    t = "2023-10-03T20:15:07Z"
    base = am.earth_orientation(Time([t[:-1]], scale="utc"))
    shifted = EarthOrientation(float(base.dut1_s[0]) + 1.0, float(base.xp_arcsec[0]), float(base.yp_arcsec[0]))
    same = EarthOrientation(float(base.dut1_s[0]), float(base.xp_arcsec[0]), float(base.yp_arcsec[0]))
    kw = dict(pressure_hpa=0.0)  # no refraction, so only the Earth's rotation differs
    ra = 330.0  # near the meridian at this time and site: above the horizon
    a = am.observed_enu(ra, dec, 0, 0, 0, 2000.0, t, 55.75, 37.62, 180.0, earth_orientation_override=same, **kw)
    b = am.observed_enu(ra, dec, 0, 0, 0, 2000.0, t, 55.75, 37.62, 180.0, earth_orientation_override=shifted, **kw)
    moved_arcsec = angle_rad(a, b)[0] / ARCSEC
    # the rotation is about the pole of date: use the declination of date (CIRS), not the J2000 one
    tt1, tt2 = am.tt_parts(*am.utc_parts(Time([t[:-1]], scale="utc")))
    _, dec_of_date, _ = erfa.atci13(np.radians(ra), np.radians(dec), 0, 0, 0, 0, tt1[0], tt2[0])
    era_arcsec_per_s = 15.0 * 1.00273781191135448  # ERA rate: 2π × 1.00273781191135448 per UT1 day
    assert moved_arcsec == pytest.approx(era_arcsec_per_s * np.cos(dec_of_date), rel=1e-4)


# --------------------------------------------------------------- dates, sessions, API

@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning")  # astropy's own "dubious year" for 2035
@pytest.mark.filterwarnings("ignore:times up to:factorgraph_cal.sky.astrometry.AstrometryWarning")  # 2035: expected
def test_date_outside_the_tables_is_a_clear_error_unless_given():
    with pytest.raises(am.AstrometryError, match=r"after the bundled IERS .*\[earth_orientation\]"):
        am.observed_enu(10.0, 20.0, 0, 0, 0, 1991.25, "2035-01-01T00:00:00Z", 55.75, 37.62, 180.0)
    with pytest.raises(am.AstrometryError, match="before the bundled IERS"):
        am.observed_enu(10.0, 20.0, 0, 0, 0, 1991.25, "1965-01-01T00:00:00Z", 55.75, 37.62, 180.0)
    s = am.observed_enu(10.0, 20.0, 0, 0, 0, 1991.25, "2035-01-01T00:00:00Z", 55.75, 37.62, 180.0,
                        earth_orientation_override=EarthOrientation(0.1, 0.2, 0.3))
    assert s.shape == (1, 3) and np.isclose(np.linalg.norm(s), 1.0)


def test_broadcasting_and_time_forms():
    t = ["2023-10-03T20:15:07Z", "2023-10-03T20:45:07Z"]
    both = am.observed_enu([10.0, 20.0], [30.0, 40.0], 0, 0, 0, 1991.25, t, 55.75, 37.62, 180.0)
    one = am.observed_enu(20.0, 40.0, 0, 0, 0, 1991.25, Time("2023-10-03T20:45:07", scale="utc"), 55.75, 37.62, 180.0)
    assert both.shape == (2, 3)
    np.testing.assert_allclose(both[1], one[0], atol=1e-15)
    grid = am.observed_enu(np.array([[10.0], [20.0]]), 30.0, 0, 0, 0, 1991.25, t, 55.75, 37.62, 180.0)
    assert grid.shape == (4, 3)


def test_session_directions_match_the_public_function():
    s = read_session(helpers.VALID_SESSION)
    d = am.session_star_directions(s)
    det = s.detections
    assert len(d.detection_index) == det.identified.sum()
    cat = s.catalog()
    for k in (0, 7, len(d.detection_index) - 1):
        row = d.detection_index[k]
        i = cat.index_of([det.star_id[row]])[0]
        t = s.frames.time_utc[d.frame_index[k]]
        w = s.weather
        ref = am.observed_enu(np.degrees(cat.ra_rad[i]), np.degrees(cat.dec_rad[i]), cat.pmra_mas_per_yr[i],
                              cat.pmdec_mas_per_yr[i], cat.parallax_mas[i], cat.epoch_jyear[i], t,
                              s.site.latitude_deg, s.site.longitude_deg, s.site.height_m, w.pressure_hpa,
                              w.temperature_c, w.relative_humidity, w.wavelength_um,
                              radial_velocity_km_s=cat.radial_velocity_km_s[i],
                              earth_orientation_override=s.earth_orientation)[0]
        assert angle_rad(d.s_enu[k], ref) < 1e-12
    np.testing.assert_array_equal(d.beyond_limit, d.zenith_deg > 70.0)
    assert d.eop.source == "session.toml [earth_orientation]"
    assert d.eop.summary()["dut1_s"] == [0.0115, 0.0115]
    paper = am.session_star_directions(s, model="paper")
    assert paper.zenith_limit_deg == 50.0


def test_unknown_model_is_rejected():
    with pytest.raises(ValueError, match="model"):
        am.observed_enu(10.0, 20.0, 0, 0, 0, 1991.25, "2023-10-03T20:15:07Z", 55.75, 37.62, 180.0, model="best")


def test_eop_table_cache_gives_astropys_values(tmp_path, monkeypatch):
    """The pickled Earth-orientation table (astrometry._eop_table) interpolates exactly as astropy's own
    table does, and a corrupt cache file is rebuilt rather than trusted."""
    from astropy.time import Time
    from astropy.utils import iers

    monkeypatch.setenv("FGCAL_CACHE_DIR", str(tmp_path))
    am._eop_table.cache_clear()
    t = Time(["2023-10-03T19:00:00", "2021-01-01T00:00:00", "2016-12-31T23:59:59"], scale="utc")
    try:
        first = am._eop_table()  # parses and writes the cache
        assert (tmp_path / "iers-table.pkl").is_file()
        am._eop_table.cache_clear()
        cached = am._eop_table()  # from the cache
        ref = iers.earth_orientation_table.get()
        for table in (first, cached):
            np.testing.assert_array_equal(table.ut1_utc(t).to_value("s"), ref.ut1_utc(t).to_value("s"))
            for a, b in zip(table.pm_xy(t), ref.pm_xy(t)):
                np.testing.assert_array_equal(a.to_value("arcsec"), b.to_value("arcsec"))
        (tmp_path / "iers-table.pkl").write_bytes(b"not a pickle")
        am._eop_table.cache_clear()
        rebuilt = am._eop_table()
        np.testing.assert_array_equal(rebuilt.ut1_utc(t).to_value("s"), ref.ut1_utc(t).to_value("s"))
    finally:
        am._eop_table.cache_clear()


def test_times_beyond_the_leap_second_table_warn_once_in_our_words():
    """ERFA's 'dubious year' per conversion becomes one warning that says what it means; within the
    table nothing is said."""
    import warnings

    with pytest.warns(am.AstrometryWarning, match="beyond the leap-second table") as record:
        with warnings.catch_warnings():
            warnings.simplefilter("error", erfa.ErfaWarning)  # ERFA's own must not escape
            am.as_utc_time(["2031-10-03T19:00:00Z", "2031-10-03T19:29:00Z"])
    assert len([w for w in record if issubclass(w.category, am.AstrometryWarning)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        am.as_utc_time("2023-10-03T19:00:00Z")


def test_a_nights_astrom_equals_apco13_frame_by_frame():
    """full_frame_astrom on a night of many frames (CIP and ephemeris on 60-s nodes, interpolated) against
    ERFA's apco13 called for every frame.  Tolerances in the units they move a star by: the aberration
    velocity and the bias-precession-nutation matrix within 1e-13 (rad on the sky; a calibration resolves
    1e-7 rad), the barycentric position within 1e-9 au (150 m: 4e-15 rad of parallax at the nearest star);
    the Earth rotation angle, polar motion and refraction constants as apco13's to rounding."""
    import erfa
    from types import SimpleNamespace

    n = 3000
    utc1, utc2 = np.full(n, 2460221.5), 0.3 + np.arange(n) * 7.0 / 86400.0  # 5.8 h, a frame every 7 s
    site = am.Site(55.75, 37.62, 180.0)
    atm = SimpleNamespace(pressure_hpa=995.0, temperature_c=4.0, relative_humidity=0.7, wavelength_um=0.65)
    eop = SimpleNamespace(dut1_s=np.linspace(0.010, 0.011, n), xp_arcsec=np.linspace(0.10, 0.1001, n),
                          yp_arcsec=np.full(n, 0.3))
    ours = am.full_frame_astrom(utc1, utc2, site, atm, eop)
    ref, _ = erfa.apco13(utc1, utc2, eop.dut1_s, np.radians(37.62), np.radians(55.75), 180.0,
                         eop.xp_arcsec * erfa.DAS2R, eop.yp_arcsec * erfa.DAS2R, 995.0, 4.0, 0.7, 0.65)
    diff = {f: float(np.max(np.abs(np.asarray(ours[f]) - np.asarray(ref[f])))) for f in ref.dtype.names}
    assert diff["v"] < 1e-13 and diff["bpn"] < 1e-13 and diff["bm1"] < 1e-15
    assert diff["eb"] < 1e-9 and diff["eh"] < 1e-9 and diff["em"] < 1e-9
    for f in ("eral", "along", "xpl", "ypl", "sphi", "cphi", "diurab", "refa", "refb", "pmt"):
        assert diff[f] < 1e-14, f
