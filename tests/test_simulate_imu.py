"""The simulated IMU (issue 19): imu.csv, [imu] and truth's [imu] of ``fgcal simulate --preset paper-imu``."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import GCRS, ITRS, AltAz, CartesianRepresentation, EarthLocation
from astropy.time import Time

from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.session import Site, read_session, write_session
from factorgraph_cal.simulation import imu as imu_mod
from factorgraph_cal.simulation import simulate as sm
from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.sky import earth_rotation as er

import erfa

ERRORS_OFF = {"imu": {k: 0.0 for k in ("gyro_noise_rad_s_sqrt_hz", "gyro_bias_sigma_rad_s", "gyro_scale_sigma_ppm",
                                       "accel_noise_m_s2_sqrt_hz", "accel_bias_sigma_m_s2")}}
SITE = Site(55.75, 37.62, 180.0)


def _simulate(preset: str, seed: int = 1, override: dict | None = None):
    cfg = sm.load_preset(preset)
    return sm.simulate(sm.merge_config(cfg, override) if override else cfg, seed=seed)


@pytest.fixture(scope="module")
def clean():
    """paper-imu with every IMU error 0: the exact mean rates and specific forces."""
    return _simulate("paper-imu", override=ERRORS_OFF)


@pytest.fixture(scope="module")
def noisy():
    return _simulate("paper-imu")


def _times(sim) -> Time:
    return am.as_utc_time(list(sim.session.imu.time_utc))


def _dt_s(sim) -> np.ndarray:
    """Each sample's interval from the times as written (the first: t_0 − t_{−1}, one period)."""
    return np.diff(sim.imu.t_s)


def _static(sim) -> np.ndarray:
    """Samples whose whole interval lies in a static position."""
    t, tr = sim.imu.t_s, sim.imu.trajectory
    lo, hi = t[:-1], t[1:]
    inside = np.zeros(len(hi), dtype=bool)
    for p in range(len(tr.start_s)):
        first, last = p == 0, p == len(tr.start_s) - 1
        inside |= ((lo >= tr.start_s[p]) | first) & ((hi <= tr.end_s[p]) | last)
    return inside


def _R_vf_mf(sim) -> np.ndarray:
    return np.array(sim.session.truth.extra["imu"]["rotation_vf_mf"])


def test_R_i_enu_matches_astropy_within_1_mas():
    """ENU's axes as AltAz directions → topocentric ITRS (a rotation by the geodetic latitude and longitude)
    → GCRS (astropy: polar motion with s', ERA, the CIO-based bias-precession-nutation, the bundled IERS
    tables). Both are ERFA's IAU 2006/2000A with the same Earth orientation, so they agree to rounding (measured
    ≈ 1e-6 mas; 1 mas is the budget the calibration cares about, ~1e-3 of the star noise). The direct
    AltAz → GCRS route is not a rotation: it adds the diurnal aberration (0.18″ here)."""
    t = Time("2023-10-03T19:00:00", scale="utc") + np.array([0.0, 437.3, 1800.0, 86400.0 * 40]) * u.s
    R = er.R_i_enu(t, SITE)
    loc = EarthLocation.from_geodetic(SITE.longitude_deg * u.deg, SITE.latitude_deg * u.deg, SITE.height_m * u.m)
    worst = 0.0
    for k in range(len(t)):
        aa = AltAz(az=[90.0, 0.0, 0.0] * u.deg, alt=[0.0, 0.0, 90.0] * u.deg, obstime=t[k], location=loc,
                   pressure=0 * u.hPa)
        d = aa.transform_to(ITRS(obstime=t[k], location=loc)).cartesian.xyz.value.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        g = ITRS(CartesianRepresentation((d * 1e6).T * u.km), obstime=t[k]).transform_to(GCRS(obstime=t[k]))
        v = g.cartesian.xyz.to_value(u.km).T
        A = (v / np.linalg.norm(v, axis=1, keepdims=True)).T  # columns: e, n, u in GCRS
        worst = max(worst, float(rotations.angle_rad(rotations.nearest_rotation(A).T @ R[k])))
    assert np.degrees(worst) * 3.6e6 < 1.0, f"{np.degrees(worst) * 3.6e6:.2e} mas"


def test_R_i_enu_interpolated_nutation_equals_c2t06a():
    """X, Y, s interpolated between nodes 60 s apart vs ERFA c2t06a at every time: < 1e-12 rad (measured ≈ 3e-15)."""
    t = Time("2023-10-03T19:00:00", scale="utc") + np.linspace(0, 3 * 3600, 41) * u.s
    eop = am.earth_orientation(t)
    utc1, utc2 = am.utc_parts(t)
    tt1, tt2 = am.tt_parts(utc1, utc2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ut11, ut12 = erfa.utcut1(utc1, utc2, eop.dut1_s)
    rc2t = erfa.c2t06a(tt1, tt2, ut11, ut12, eop.xp_arcsec * erfa.DAS2R, eop.yp_arcsec * erfa.DAS2R)
    direct = np.swapaxes(am.R_enu_itrs(SITE.latitude_deg, SITE.longitude_deg) @ rc2t, -1, -2)
    assert rotations.angle_rad(np.swapaxes(er.R_i_enu(t, SITE, eop), -1, -2) @ direct).max() < 1e-12


def test_integrated_gyro_reproduces_the_frames_true_attitudes(clean):
    """Π Exp(ω_k Δt_k) from R_i_mf(t_{−1}) reaches R_i_enu(t_n) R_enu_vf(t_n) R_vf_mf at every frame within 1e-9 rad:
    ω_k is Log(R_i_mf(t_{k−1})ᵀ R_i_mf(t_k)) / Δt_k exactly, so the product telescopes; what is left is rounding
    (12 digits in the file: ≤ 4e-16 rad/s at rest, ≤ 1800 s of it; double precision over 1.8e5 products)."""
    sim = clean
    R_vf_mf = _R_vf_mf(sim)
    truth = {f.frame: f.R_enu_vf for f in sim.session.truth.frames}
    t_frame = dict(zip(sim.session.frames.time_utc, sim.session.frames.frame.tolist()))
    dt = _dt_s(sim)
    E = rotations.exp_so3(sim.session.imu.gyro_rad_s * dt[:, None])
    t_first = am.as_utc_time(sim.session.imu.time_utc[0]) - dt[0] * u.s
    R = er.R_i_enu(t_first, SITE)[0] @ truth[0] @ R_vf_mf
    at = {}
    for k, time_utc in enumerate(sim.session.imu.time_utc):
        R = R @ E[k]
        if time_utc in t_frame:
            at[t_frame[time_utc]] = (k, R)
    assert sorted(at) == sorted(truth)  # every frame is a sample time (100 Hz divides the 12 s period)
    ks = [at[f][0] for f in sorted(at)]
    R_i_enu_n = er.R_i_enu(_times(sim)[ks], SITE)
    errs = [rotations.angle_rad(truth[f].T @ R_i_enu_n[j].T @ at[f][1] @ R_vf_mf.T) for j, f in enumerate(sorted(at))]
    assert max(errs) < 1e-9, max(errs)


def test_at_rest_the_gyros_measure_the_earth_rate_in_mf(clean):
    sim = clean
    st = _static(sim)
    R_mf_enu = np.swapaxes(sim.imu.trajectory.R_enu_vf(sim.imu.t_s[1:][st]) @ _R_vf_mf(sim), -1, -2)
    expected = R_mf_enu @ er.earth_rate_enu_rad_s(SITE.latitude_deg)
    omega = sim.session.imu.gyro_rad_s[st]
    assert st.sum() > 150_000
    assert np.abs(np.linalg.norm(omega, axis=1) - 7.2921e-5).max() < 1e-9
    # ERA of a two-part Julian date resolves ≈ 4e-14 rad: ≤ 1e-11 rad/s over 10 ms (it telescopes in the integral)
    assert np.abs(np.linalg.norm(omega, axis=1) - er.EARTH_RATE_RAD_S).max() < 1e-11
    assert np.abs(omega - expected).max() < 1e-9  # polar motion (≈ 1.5e-6 rad) moves the axis by ≈ 1e-10 rad/s


def test_at_rest_the_accelerometers_measure_gravity_up(clean):
    sim = clean
    st = _static(sim)
    f_mf = sim.session.imu.acc_m_s2[st]
    R_enu_mf = sim.imu.trajectory.R_enu_vf(sim.imu.t_s[1:][st]) @ _R_vf_mf(sim)
    f_enu = np.einsum("kij,kj->ki", R_enu_mf, f_mf)
    g = np.linalg.norm(f_mf, axis=1)
    assert np.abs(g - 9.81).max() < 0.02
    assert np.abs(g - imu_mod.normal_gravity_m_s2(SITE.latitude_deg, SITE.height_m)).max() < 1e-8
    assert np.abs(f_enu[:, :2] / g[:, None]).max() < 1e-9  # along the geodetic up
    assert np.all(f_enu[:, 2] > 0)


def test_error_model_bias_scale_and_white_noise(clean, noisy):
    """Same seed, errors on and off: ω̃ − (1 + s) ω − b is the white noise, σ = N/√Δt per sample (5 %)."""
    truth = noisy.session.truth.extra["imu"]
    cfg = sm.load_preset("paper-imu")["imu"]
    b_g, s_g, b_a = (np.array(truth[k]) for k in ("gyro_bias_rad_s", "gyro_scale_ppm", "accel_bias_m_s2"))
    assert np.all(np.abs(b_g) < 5 * cfg["gyro_bias_sigma_rad_s"]) and np.any(b_g != 0)
    assert np.all(np.abs(s_g) < 5 * cfg["gyro_scale_sigma_ppm"]) and np.all(np.abs(b_a) < 5 * cfg["accel_bias_sigma_m_s2"])
    omega = clean.session.imu.gyro_rad_s
    dt = _dt_s(noisy)
    n_g = noisy.session.imu.gyro_rad_s - (1 + 1e-6 * s_g) * omega - b_g
    n_a = noisy.session.imu.acc_m_s2 - clean.session.imu.acc_m_s2 - b_a
    assert len(dt) > 1e5
    for noise, density in ((n_g, cfg["gyro_noise_rad_s_sqrt_hz"]), (n_a, cfg["accel_noise_m_s2_sqrt_hz"])):
        sigma = density / np.sqrt(dt)
        ratio = noise.std(axis=0) / sigma.mean()
        assert np.all(np.abs(ratio - 1) < 0.05), ratio
        assert np.all(np.abs(noise.mean(axis=0)) < 5 * sigma.mean() / np.sqrt(len(dt)))
    # the truth of the error-free run is the same R_vf_mf, no bias
    assert clean.session.truth.extra["imu"]["rotation_vf_mf"] == truth["rotation_vf_mf"]
    assert clean.session.truth.extra["imu"]["gyro_bias_rad_s"] == [0.0, 0.0, 0.0]


def test_paper_imu_turns_about_the_vertical_and_a_horizontal_axis(clean):
    """From the gyros: each turn's increment in MF; the axes of the vertical and the horizontal turn ≈ 90° apart."""
    sim = clean
    tr, t = sim.imu.trajectory, sim.imu.t_s
    up = [abs(a[2]) / np.linalg.norm(a) for a in tr.turn_rotvec_enu]
    assert max(up) > 0.999 and min(up) < 1e-3  # in ENU: vertical and horizontal
    dt = _dt_s(sim)
    axes = []
    for p in range(len(tr.start_s) - 1):
        m = (t[1:] > tr.end_s[p]) & (t[:-1] < tr.start_s[p + 1])
        dR = np.eye(3)
        for E in rotations.exp_so3(sim.session.imu.gyro_rad_s[m] * dt[m, None]):
            dR = dR @ E
        phi = rotations.log_so3(dR)
        assert np.linalg.norm(phi) > np.radians(20)
        axes.append(phi / np.linalg.norm(phi))
    angles = np.degrees(np.arccos(np.clip(np.abs([[a @ b for b in axes] for a in axes]), 0, 1)))
    assert angles.max() > 85, angles


def test_paper_imu_optical_axes_stay_within_50_deg_of_the_zenith(clean):
    sim = clean
    R_enu_vf = sim.imu.trajectory.R_enu_vf(sim.imu.t_s)
    z = [np.degrees(np.arccos((R_enu_vf @ c.R_vf_cam[:, 2])[:, 2])) for c in sim.truth_cameras]
    assert max(zz.max() for zz in z) < 50.0


def test_paper_imu_nominal_is_within_1_deg_of_the_truth(clean):
    c = clean.session.imu.config
    assert np.degrees(rotations.angle_rad(c.nominal.matrix.T @ _R_vf_mf(clean))) < 1.0
    assert np.degrees(rotations.angle_rad(_R_vf_mf(clean))) > 45  # a non-trivial rotation


def test_static_preset_sees_only_the_earth_rate():
    sim = _simulate("paper-imu-static", override=ERRORS_OFF)
    assert len(sim.imu.trajectory.start_s) == 1 and len(sim.session.imu) > 1e5
    R_mf_enu = np.swapaxes(sim.imu.trajectory.R_enu_vf_pos[0] @ _R_vf_mf(sim), -1, -2)
    assert np.abs(sim.session.imu.gyro_rad_s - R_mf_enu @ er.earth_rate_enu_rad_s(SITE.latitude_deg)).max() < 1e-9


def test_same_seed_same_files_and_the_reader_reads_them_back(tmp_path):
    short = {"position": [{"heading_deg": 0.0, "tilt_deg": -26.0, "duration_s": 24.0},
                          {"heading_deg": 90.0, "tilt_deg": -10.0, "duration_s": 24.0}]}
    files = ("imu.csv", "session.toml", "truth.toml", "frames.csv", "detections.csv")
    out = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        sm.write_simulation(_simulate("paper-imu", seed, short), tmp_path / name)
        out[name] = {f: (tmp_path / name / f).read_bytes() for f in files}
    assert out["a"] == out["b"]
    assert out["a"]["imu.csv"] != out["c"]["imu.csv"]
    assert out["a"]["imu.csv"].startswith(b"time_utc,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,acc_x_m_s2,acc_y_m_s2,"
                                          b"acc_z_m_s2\n2023-10-03T18:59:59Z,")
    # the reader takes what was written, and write → read → write is byte-identical
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = read_session(tmp_path / "a")
    sim = _simulate("paper-imu", 3, short)
    assert s.imu.time_utc == sim.session.imu.time_utc
    assert np.array_equal(s.imu.gyro_rad_s, sim.session.imu.gyro_rad_s)
    assert np.array_equal(s.imu.acc_m_s2, sim.session.imu.acc_m_s2)
    assert s.imu.config == sim.session.imu.config
    write_session(s, tmp_path / "again")
    assert {f: (tmp_path / "again" / f).read_bytes() for f in files} == out["a"]


def test_presets_without_imu_write_no_imu(tmp_path):
    sim = sm.simulate(sm.merge_config(sm.load_preset("images"), {}), seed=1)
    assert sim.imu is None and sim.session.imu is None and "imu" not in sim.session.truth.extra


def test_imu_configuration_errors_and_unknown_keys_are_named():
    cfg = sm.merge_config(sm.load_preset("paper-imu-static"), {"position": [{"heading_deg": 0.0, "tilt_deg": -26.0,
                                                                            "duration_s": 12.0}]})
    with pytest.raises(sm.ConfigError, match=r"key 'imu.rate_hz' expected a finite number > 0"):
        sm.simulate(sm.merge_config(cfg, {"imu": {"rate_hz": 0}}), seed=1)
    with pytest.raises(sm.ConfigError, match=r"key 'imu.ypr_deg' expected 3 finite numbers"):
        sm.simulate(sm.merge_config(cfg, {"imu": {"ypr_deg": [1.0, 2.0]}}), seed=1)
    with pytest.warns(sm.ConfigWarning, match=r"unknown key\(s\) imu.rate"):
        sm.simulate(sm.merge_config(cfg, {"imu": {"rate": 50.0}}), seed=1)


def _short(extra: dict | None = None, scene: dict | None = None) -> dict:
    cfg = sm.load_preset("paper-imu")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    cfg["scene"].update(scene or {})
    cfg["imu"].update(extra or {})
    return cfg


def test_a_clock_offset_stamps_the_same_samples_later():
    """clock_offset_s = 5 ms: the same samples (gyro and accelerometer values bit for bit), each stamped
    5000 µs later; session.toml's [imu] gets time_offset_sigma_s, truth.toml the offset."""
    base = sm.simulate(_short(), seed=3).session
    late = sm.simulate(_short({"clock_offset_s": 0.005, "time_offset_sigma_s": 0.02}), seed=3).session
    np.testing.assert_array_equal(late.imu.gyro_rad_s, base.imu.gyro_rad_s)
    np.testing.assert_array_equal(late.imu.acc_m_s2, base.imu.acc_m_s2)
    dt = (am.as_utc_time(list(late.imu.time_utc[:50])) - am.as_utc_time(list(base.imu.time_utc[:50]))).to_value(u.s)
    np.testing.assert_allclose(dt, 0.005, atol=1e-9)  # µs-exact strings; astropy's difference to 1 ns
    assert late.imu.config.time_offset_sigma_s == 0.02 and late.imu.config.time_offset_s == 0.0
    assert late.truth.extra["imu"]["time_offset_s"] == 0.005 and "time_offset_s" not in base.truth.extra["imu"]
    with pytest.raises(sm.ConfigError, match="clock_offset_s"):
        sm.simulate(_short({"clock_offset_s": 2.0}), seed=3)


def test_a_rocking_mount_moves_the_frames_and_the_gyros_follow():
    """scene.wobble_deg 0.3 over 40 s: the frames' true attitudes are R_p Exp(a sin(2π n τ) e_x) (at most
    0.3° from R_p, 0 at a position's ends), and the gyros, integrated with every error off, reach them
    (as test_integrated_gyro_reproduces_the_frames_true_attitudes, 1e-9 rad)."""
    off = {k: 0.0 for k in ERRORS_OFF["imu"]}
    sim = sm.simulate(_short(off, {"wobble_deg": 0.3, "wobble_period_s": 40.0}), seed=1)
    s = sim.session
    tr = sim.imu.trajectory
    truth = {f.frame: f.R_enu_vf for f in s.truth.frames}
    dev = [np.degrees(rotations.angle_rad(tr.R_enu_vf_pos[p].T @ truth[f]))
           for f, p in zip(s.frames.frame.tolist(), s.frames.position.tolist())]
    assert 0.2 < max(dev) <= 0.3 + 1e-9
    first = [k for k in range(len(dev)) if k == 0 or s.frames.position[k] != s.frames.position[k - 1]]
    assert max(dev[k] for k in first) < 1e-9
    R_vf_mf = _R_vf_mf(sim)
    dt = _dt_s(sim)
    E = rotations.exp_so3(s.imu.gyro_rad_s * dt[:, None])
    t_first = am.as_utc_time(s.imu.time_utc[0]) - dt[0] * u.s
    R = er.R_i_enu(t_first, SITE)[0] @ truth[0] @ R_vf_mf
    frame_at = dict(zip(s.frames.time_utc, s.frames.frame.tolist()))
    errs = []
    for k, time_utc in enumerate(s.imu.time_utc):
        R = R @ E[k]
        if time_utc in frame_at:
            R_i_enu_k = er.R_i_enu(am.as_utc_time(time_utc), SITE)[0]
            errs.append(rotations.angle_rad(truth[frame_at[time_utc]].T @ R_i_enu_k.T @ R @ R_vf_mf.T))
    assert len(errs) == len(truth) and max(errs) < 1e-9


def test_a_walking_bias_has_the_stated_instability():
    """gyro_bias_instability_rad_s q: truth.toml's bias at the frames steps by q √Δt per axis between
    frames (12 s apart: the sample RMS of 3 × 43 steps within 25 % of q √12)."""
    q = 2e-9
    sim = sm.simulate(_short({"gyro_bias_instability_rad_s": q}), seed=4)
    b = np.array(sim.session.truth.extra["imu"]["gyro_bias_at_frames_rad_s"])
    assert b.shape == (len(sim.session.frames), 3)
    same = np.diff(sim.session.frames.position) == 0
    steps = np.diff(b, axis=0)[same]
    assert abs(np.sqrt(np.mean(steps ** 2)) / (q * np.sqrt(12.0)) - 1) < 0.25
    assert sim.session.imu.config.gyro_bias_instability_rad_s == q


def test_another_night_of_the_same_unit_keeps_the_imus_mounting(tmp_path):
    from factorgraph_cal.simulation.unit import unit_config

    first = sm.write_simulation(sm.simulate(_short(), seed=1), tmp_path / "n1")
    cfg = _short()
    cfg["imu"]["ypr_deg"] = [10.0, 1.0, 2.0]  # not this unit's: --unit replaces it with the first night's
    second = sm.simulate(unit_config(cfg, first / "truth.toml"), seed=2).session
    R1 = np.array(read_session(first).truth.extra["imu"]["rotation_vf_mf"])
    np.testing.assert_allclose(np.array(second.truth.extra["imu"]["rotation_vf_mf"]), R1, atol=1e-14)
