"""The IMU alignment's accelerometer factors (estimation/imu_accel.py).

* the error against GTSAM's own AttitudeFactorRot3 (nRef = up, bMeasured = f̃ − b_a) on R_enu_mf = R_a Q:
  the same 2-D error and ∂e/∂q to 1e-12 (float64 of O(1) quantities);
* Jacobians against central differences on the manifold: step 1e-6 rad (1e-6 m/s² for the bias, at
  |f| ≈ 9.8 m/s²), truncation O(h²) ≈ 1e-12, rounding ≈ 1e-16/h = 1e-10: atol 1e-8;
* zero at the truth on the simulator's noise-free specific force (simulation/imu.py) — its values are
  rounded to 10 significant digits (1e-9 m/s², 1e-10 rad over g): 1e-9 rad; the interval across the
  turn has no factor;
* end to end on a shortened simulated paper-imu night: the bias within 3σ of the truth and determined
  by the accelerometers (σ < 0.1 × the prior), the accelerometers' variance factor within 4σ of 1, the
  fast path equal to the reference path to 1e-9 rad on R_vf_mf; results through calibrate's Options.families;
* the rest test: the Earth rate passes, a motion of 50″ over 12 s across it does not;
* bad input: acc columns in g instead of m/s², a missing [imu] accelerometer key."""

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu, imu_accel, imu_calibration
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.model import Site
from factorgraph_cal.io.session import read_session
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.simulation import imu as imu_sim
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.sky import astrometry as am

G = 9.81


def _interval(f_mf, sigma=1e-6):
    return imu_accel.AccelInterval(0, 1, 0.0, 12.0, np.asarray(f_mf, dtype=float), 12.0, sigma, 1, 1200)


@pytest.fixture
def random_case():
    rng = np.random.default_rng(7)
    R_a, Q = ro.exp_so3(rng.normal(size=3)), ro.exp_so3(rng.normal(size=3))
    bias = rng.normal(scale=5e-4, size=3)
    # a specific force near the up of this attitude, tilted by ≈ 10 arc-minutes
    f = Q.T @ R_a.T @ np.array([0.0, 0.0, G]) + bias + rng.normal(scale=3e-2, size=3)
    return _interval(f), R_a, Q, bias


def test_error_is_gtsams_attitude_factor(random_case):
    iv, R_a, Q, bias = random_case
    e, J = imu_accel.accel_error(iv, R_a, Q, bias, jacobians=True)
    factor = gtsam.AttitudeFactorRot3(1, gtsam.Unit3(np.array([0.0, 0.0, 1.0])), gtsam.noiseModel.Unit.Create(2),
                                      gtsam.Unit3(iv.f_mf_m_s2 - bias))
    values = gtsam.Values()
    values.insert(1, gtsam.Rot3(R_a @ Q))
    np.testing.assert_allclose(e, factor.unwhitenedError(values), atol=1e-12)
    H, _ = factor.linearize(values).jacobian()  # right perturbation of R_enu_mf = R_a Q: that of Q
    np.testing.assert_allclose(J[1], H, atol=1e-12)
    assert np.linalg.norm(e) > 1e-3  # a case away from zero: the comparison is not 0 = 0


def test_jacobians_against_central_differences(random_case):
    iv, R_a, Q, bias = random_case
    _, J = imu_accel.accel_error(iv, R_a, Q, bias, jacobians=True)
    h = 1e-6
    for slot, name in ((0, "a"), (1, "q")):
        num = np.zeros((2, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            if name == "a":
                ep = imu_accel.accel_error(iv, R_a @ ro.exp_so3(d), Q, bias)[0]
                em = imu_accel.accel_error(iv, R_a @ ro.exp_so3(-d), Q, bias)[0]
            else:
                ep = imu_accel.accel_error(iv, R_a, Q @ ro.exp_so3(d), bias)[0]
                em = imu_accel.accel_error(iv, R_a, Q @ ro.exp_so3(-d), bias)[0]
            num[:, k] = (ep - em) / (2 * h)
        np.testing.assert_allclose(J[slot], num, atol=1e-8)
    num = np.zeros((2, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        ep, em = (imu_accel.accel_error(iv, R_a, Q, bias + sign * d)[0] for sign in (1, -1))
        num[:, k] = (ep - em) / (2 * h)
    np.testing.assert_allclose(J[2], num, atol=1e-8)
    assert np.abs(J[2]).max() > 0.05  # ≈ 1/g: a bias of 1 m/s² turns the measured up by 0.1 rad


def test_zero_at_the_truth_on_noise_free_simulated_specific_force():
    R1 = ro.matrix_from_ypr_deg([10.0, -26.0, 0.0])
    R2 = ro.matrix_from_ypr_deg([130.0, 0.0, 5.0])
    traj = imu_sim.mount_trajectory([30.0, 30.0], 10.0, [R1, R2])
    cfg = {"rate_hz": 100.0, "ypr_deg": [90.35, -0.42, 0.27], "nominal_ypr_deg": [90.0, 0.0, 0.0],
           "nominal_sigma_deg": 1.0, "gyro_noise_rad_s_sqrt_hz": 0.0, "gyro_bias_sigma_rad_s": 0.0,
           "gyro_scale_sigma_ppm": 0.0, "accel_noise_m_s2_sqrt_hz": 0.0, "accel_bias_sigma_m_s2": 4.9e-4}
    s = imu_sim.simulate_imu(cfg, traj, "2023-10-03T19:00:00Z", Site(55.75, 37.62, 180.0), [0.0, 70.0], seed=4)
    b_true = np.array(s.truth_table["accel_bias_m_s2"])
    Q_true = np.array(s.truth_table["rotation_vf_mf"])
    assert np.linalg.norm(b_true) > 1e-4  # drawn with 4.9e-4 per axis: the bias is in the data
    t_frames = np.arange(0.0, 70.0 + 1e-9, 3.0)  # seconds from the scene's start
    t_frames = t_frames[(t_frames <= 30.0) | (t_frames >= 40.0)]  # none during the turn (30 … 40 s)
    shift = s.t_s[1]  # the IMU's axis starts at its first written sample
    spans = np.column_stack([traj.start_s, traj.end_s]) - shift
    ivs = imu_accel.static_intervals(s.imu.t_s, s.imu.acc_m_s2, t_frames - shift, np.arange(len(t_frames)),
                                     spans, 2e-4)
    n_first = int(np.sum(t_frames <= 30.0))
    assert [iv.a for iv in ivs] == [j for j in range(len(t_frames) - 1) if j != n_first - 1]  # not across the turn
    R_frames = traj.R_enu_vf(t_frames)
    for iv in ivs:
        assert iv.duration_s == pytest.approx(3.0, abs=1e-9)  # every sample of (t_a, t_b], no more
        e, _ = imu_accel.accel_error(iv, R_frames[iv.a], Q_true, b_true)
        assert np.max(np.abs(e)) < 1e-9, e
        # the noise: N / (√Δt |f̃|)
        assert iv.sigma_rad == pytest.approx(2e-4 / (np.sqrt(3.0) * np.linalg.norm(iv.f_mf_m_s2)), rel=1e-12)
    # without the bias the same data are off by ≈ b_a⊥/g: the test sees a bias
    e0, _ = imu_accel.accel_error(ivs[0], R_frames[ivs[0].a], Q_true, np.zeros(3))
    assert np.max(np.abs(e0)) > 1e-6


def test_rest_bound_takes_the_earth_rate_and_refuses_a_slow_motion():
    """Navigation grade (σ_b 4.8e-8 rad/s, N 5.8e-7 rad/s/√Hz) over 12 s: the bound is ω_E + 1.9e-6 rad/s."""
    bound = imu_accel.rest_rate_bound_rad_s(12.0, 4.8e-8, 5.8e-7)
    w_E = imu_accel.EARTH_RATE_RAD_S
    assert bound == pytest.approx(w_E + 5 * np.sqrt(3) * (4.8e-8 + 5.8e-7 / np.sqrt(12.0)), rel=1e-12)
    assert np.linalg.norm([w_E + 3 * np.sqrt(3) * 4.8e-8, 0, 0]) < bound  # Earth rate + a 3σ bias: at rest
    assert np.hypot(w_E, 2e-5) > bound  # 2e-5 rad/s across it (50″ over 12 s): moving


def _night(tmp_path, seconds=120.0, seed=2):
    cfg = sim.load_config("paper-imu")
    for p in cfg["position"]:
        p["duration_s"] = seconds
    return read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp_path / "paper-imu"))


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    s = _night(tmp_path_factory.mktemp("accel"))
    assert imu_accel.accel_configured(s.imu.config)  # the preset's [imu] gives both accelerometer keys
    # imu.csv holds the specific force: its median magnitude is g within the bias (≤ 3 × 4.9e-4 × √3 m/s²)
    g = imu_sim.normal_gravity_m_s2(s.site.latitude_deg, s.site.height_m)
    assert abs(np.median(np.linalg.norm(s.imu.acc_m_s2, axis=1)) - g) < 3e-3
    pb, _ = cal.build_problem(s, am.session_star_directions(s, "full", None))
    gopt = gr.GraphOptions(True, cal.DEFAULT_IMAGE_MOTION_ARCSEC * cal.ARCSEC_RAD, None)
    fits = {}
    for fast in (True, False):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the short night's weak axes of R_vf_mf (test_imu_calibration.py)
            fits[fast] = cal.fit(pb, gopt, families=(imu_calibration.gyro_family(s), imu_accel.accel_family(s)),
                                 fast=fast, noise_model="brightness")
    return s, pb, fits


def test_the_bias_is_recovered_within_3_sigma(night):
    s, pb, fits = night
    f = fits[True]
    n_iv = len(imu_accel.accel_family(s).intervals_of(pb))
    assert n_iv == pb.n_frames - 1 - 3  # every pair of consecutive frames but the 3 across a turn is at rest
    b = f.values.atVector(imu_accel.ACCEL_BIAS(0))
    sb = np.sqrt(np.diag(f.joint_covariance([imu_accel.ACCEL_BIAS(0)]) * f.variance_factor))
    b_true = np.array(s.truth.extra["imu"]["accel_bias_m_s2"])
    assert np.all(np.abs(b - b_true) < 3 * sb), ((b - b_true) / sb)
    prior = s.imu.config.accel_bias_sigma_m_s2
    assert np.all(sb < 0.1 * prior), sb  # the accelerometers determine it, not its 50-µg prior
    # the accelerometers' variance component with the noise as simulated: scale² = 1 within 4σ, σ(s²) = √(2/r)
    r = 2 * n_iv - 3
    assert abs(f.family_scales["imu accel"] ** 2 - 1.0) < 4 * np.sqrt(2.0 / r)


def test_fast_path_equals_reference_path(night):
    _, pb, fits = night
    fa, fr = fits[True], fits[False]
    Qa, Qr = fa.values.atRot3(imu.MOUNT(0)).matrix(), fr.values.atRot3(imu.MOUNT(0)).matrix()
    assert np.max(np.abs(Qa.T @ Qr - np.eye(3))) < 1e-9  # rad: both stop once the last correction is below 1e-9
    ba, br = fa.values.atVector(imu_accel.ACCEL_BIAS(0)), fr.values.atVector(imu_accel.ACCEL_BIAS(0))
    assert np.max(np.abs(ba - br)) < 1e-9 * imu_sim.normal_gravity_m_s2(55.75, 180.0)  # 1e-9 rad × g
    Pa, Pr = (x.joint_covariance([imu_accel.ACCEL_BIAS(0)]) for x in (fa, fr))
    assert np.max(np.abs(Pa - Pr) / np.sqrt(np.outer(np.diag(Pr), np.diag(Pr)))) < 1e-7
    assert fa.family_scales["imu accel"] == pytest.approx(fr.family_scales["imu accel"], rel=1e-7)


def test_calibrate_uses_the_accelerometers_and_reports_their_bias(night):
    """[imu] gives the accelerometers' noise and bias: calibrate adds their family after the gyros' and
    results.json's imu section carries the bias."""
    s = night[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(s, cal.Options())
    assert [r.name for r in c.families] == ["imu", "imu accel"]
    fam = next(r for r in c.families if r.name == "imu accel")
    assert fam.parameters == ["imu accel.accel_bias_m_s2.x", "imu accel.accel_bias_m_s2.y",
                              "imu accel.accel_bias_m_s2.z"]  # MOUNT is the gyro family's, counted once
    res = imu_accel.accel_results(fam)
    b, sb = np.array(res["accel_bias_m_s2"]), np.array(res["accel_bias_sigma_m_s2"])
    np.testing.assert_allclose(b, c.values.atVector(imu_accel.ACCEL_BIAS(0)), rtol=0, atol=0)
    b_true = np.array(s.truth.extra["imu"]["accel_bias_m_s2"])
    assert np.all(np.abs(b - b_true) < 3 * sb)
    assert [fr for fr, _, _ in c.frames] == [int(fr) for fr in night[1].frame_numbers]  # the same frames as fit's
    assert res["n_accel_intervals"] == len(imu_accel.accel_family(s).intervals_of(night[1]))
    assert c.imu["accel_bias_m_s2"] == res["accel_bias_m_s2"]
    assert c.imu["accel_bias_sigma_m_s2"] == res["accel_bias_sigma_m_s2"]


def test_acc_columns_in_g_are_refused_naming_the_file_and_row(night):
    s = night[0]
    bad = dataclasses.replace(s, imu=dataclasses.replace(s.imu, acc_m_s2=s.imu.acc_m_s2 / 9.80665))
    fam = imu_accel.accel_family(bad)
    with pytest.raises(SessionError, match=r"imu\.csv row \d+.*1\.0\d* m/s².*normal gravity"):
        fam.intervals_of(night[1])


def test_a_missing_accelerometer_key_is_refused_naming_it(night):
    s = night[0]
    cfg = dataclasses.replace(s.imu.config, accel_noise_m_s2_sqrt_hz=None)
    bad = dataclasses.replace(s, imu=dataclasses.replace(s.imu, config=cfg))
    assert not imu_accel.accel_configured(cfg)
    with pytest.raises(SessionError, match=r"session\.toml key 'imu\.accel_noise_m_s2_sqrt_hz'"):
        imu_accel.accel_family(bad)
