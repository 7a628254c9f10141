"""The two-stage IMU alignment (estimation/imu_two_stage.py, --imu-mode two-stage) on a shortened simulated
paper-imu night (120 s per position, as tests/test_imu_calibration.py): R_vf_mf and the gyro bias against
the truth within 3σ, side by side with the joint mode, the attitude-noise propagation of one increment
against a Monte Carlo, the exactness of the correlated-attitude model against the closed-form generalized
least squares, and the observability warning of a static night."""

import warnings

import gtsam
import numpy as np
import pytest
from helpers import imu_session

from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import imu
from factorgraph_cal.estimation import imu_two_stage as ts
from factorgraph_cal.geometry import rotations as ro

ARCSEC = np.pi / 648000
KEYS = {"rotation_vf_mf", "ypr_deg", "ypr_sigma_arcsec", "rotation_covariance_rad2", "gyro_bias_rad_s",
        "gyro_bias_sigma_rad_s", "gyro_variance_factor", "n_increments", "mode", "observability"}


_session = imu_session  # a shortened IMU night (tests/helpers.py)


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    """The session, its joint calibration and the two-stage result on its cameras-only calibration."""
    s = _session(tmp_path_factory.mktemp("imu2"), "paper-imu", 120.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the short night's weak axes are not these tests' subject
        joint = cal.calibrate(s, cal.Options())
        stage1 = cal.calibrate(s, cal.Options(imu=False))
        two = ts.two_stage(s, stage1)
    return s, joint, stage1, two


def _vf_offset(s, frames) -> np.ndarray:
    """D: the constant rotation between the true and the estimated VF (R̂_enu_vf ≈ R_enu_vf D)."""
    tf = {f.frame: f.R_enu_vf for f in s.truth.frames}
    U, _, Vt = np.linalg.svd(sum(tf[f].T @ R for f, R, _ in frames))
    return U @ Vt


def _sigma(P) -> np.ndarray:
    return np.sqrt(np.diag(np.asarray(P, float)))


def test_two_stage_finds_the_mounting_and_the_bias(night):
    s, _, stage1, two = night
    truth = s.truth.extra["imu"]
    R_true = np.array(truth["rotation_vf_mf"])
    R = np.array(two["rotation_vf_mf"])
    # against the true VF, no rotation removed: the covariance with the calibration's error marginalised
    err = ro.log_so3(R.T @ R_true)
    assert np.all(np.abs(err) < 3 * _sigma(two["rotation_covariance_rad2"])), (err, two["rotation_covariance_rad2"])
    # against stage 1's VF (D removed, as tests/test_imu_calibration.py does for the joint mode)
    D = _vf_offset(s, stage1.frames)
    err_D = ro.log_so3(R.T @ D.T @ R_true)
    assert np.all(np.abs(err_D) < 3 * _sigma(two["rotation_covariance_rad2"])), err_D / ARCSEC
    # The covariance given the calibration is not a bound for err_D: removing D takes out only the common
    # rotation of the cameras' error, not the part that differs between positions (focal length,
    # distortion), which that covariance leaves out too; over 20 seeds err_D / σ_given_cal has an RMS of
    # 0.8–1.4 per axis (the same with the simulator's gyro scale factors set to 0).
    b, sb = np.array(two["gyro_bias_rad_s"]), np.array(two["gyro_bias_sigma_rad_s"])
    assert np.all(np.abs(b - np.array(truth["gyro_bias_rad_s"])) < 3 * sb)
    # χ²/dof of a correct noise model: 1 ± sqrt(2/dof) (dof = 3 per increment); 4 of those allowed
    dof = 3 * two["n_increments"]
    assert abs(two["gyro_variance_factor"] - 1.0) < 4 * np.sqrt(2.0 / dof), two["gyro_variance_factor"]


def test_joint_and_two_stage_side_by_side(night):
    s, joint, stage1, two = night
    jm = joint.imu
    assert two["mode"] == "two-stage" and set(two) >= KEYS
    assert two["n_increments"] == len(stage1.frames) - 1
    R_true = np.array(s.truth.extra["imu"]["rotation_vf_mf"])
    rows = []
    for name, res, frames in (("joint", jm, joint.frames), ("two-stage", two, stage1.frames)):
        R = np.array(res["rotation_vf_mf"])
        rows.append((name, R, ro.log_so3(R.T @ R_true), ro.log_so3(R.T @ _vf_offset(s, frames).T @ R_true),
                     _sigma(res["rotation_covariance_rad2"]), np.array(res["gyro_bias_rad_s"]),
                     np.array(res["gyro_bias_sigma_rad_s"]), res["gyro_variance_factor"]))
    print("\nR_vf_mf per MF axis (″) and gyro bias (°/h), paper-imu 120 s per position, seed 2")
    print(f"{'mode':10s} {'error vs truth':>24s} {'error, D removed':>24s} {'σ':>24s} {'bias':>24s} {'σ bias':>20s}  χ²/dof")
    dph = 180 / np.pi * 3600
    for name, _, e, eD, sig, b, sb, vf in rows:
        f = lambda v, k=1.0, d=2: " ".join(f"{x * k:7.{d}f}" for x in v)  # noqa: E731
        print(f"{name:10s} {f(e, 1 / ARCSEC):>24s} {f(eD, 1 / ARCSEC):>24s} {f(sig, 1 / ARCSEC):>24s} "
              f"{f(b, dph, 4):>24s} {f(sb, dph, 4):>20s}  {vf:.2f}")
    (_, R_j, _, _, sig_j, b_j, sb_j, _), (_, R_t, _, _, sig_t, b_t, sb_t, _) = rows
    diff = ro.log_so3(R_j.T @ R_t)
    assert np.all(np.abs(diff) < 3 * np.hypot(sig_j, sig_t)), (diff / ARCSEC, sig_j / ARCSEC, sig_t / ARCSEC)
    assert np.all(np.abs(b_j - b_t) < 3 * np.hypot(sb_j, sb_t))


def _random_rotation(rng, angle_rad) -> np.ndarray:
    axis = rng.normal(size=3)
    return gtsam.Rot3.Expmap(angle_rad * axis / np.linalg.norm(axis)).matrix()


def _spd(rng, sigma_rad) -> np.ndarray:
    """A random anisotropic covariance with principal sigmas of the order of ``sigma_rad``."""
    U = _random_rotation(rng, 2.0)
    return U @ np.diag((sigma_rad * np.array([0.5, 1.0, 2.0])) ** 2) @ U.T


def _consistent_increment(a, b, R_a, R_b, Q, bias, E_ab, J_bias, C) -> imu.GyroIncrement:
    """A noise-free increment: ΔR̃ Exp(J b) equals the attitudes' prediction Qᵀ (Eᵀ R_a)ᵀ R_b Q."""
    M = Q.T @ (E_ab.T @ R_a).T @ R_b @ Q
    dR = M @ gtsam.Rot3.Expmap(J_bias @ bias).matrix().T
    return imu.GyroIncrement(a, b, 0.0, 60.0, dR, J_bias, C, E_ab)


def test_increment_covariance_against_a_monte_carlo():
    """One 120° turn's increment with attitudes of noise P_a, P_b (a few ″) and gyro noise C: the sample
    covariance of gyro_error over 20 000 draws against C + J_a P_a J_aᵀ + J_b P_b J_bᵀ, each element
    within 5 of its standard errors sqrt((Σ_ii Σ_jj + Σ_ij²)/N)."""
    rng = np.random.default_rng(7)
    R_a, Q = _random_rotation(rng, 1.0), _random_rotation(rng, 1.6)
    R_b = R_a @ gtsam.Rot3.Expmap(np.radians(120.0) * np.array([0.0, 0.3, 0.95])).matrix()
    E_ab = gtsam.Rot3.Expmap(np.radians(0.25) * np.array([0.1, 0.6, 0.8])).matrix()  # a minute of Earth rate
    bias = np.array([3e-8, -2e-8, 5e-8])
    J_bias = -60.0 * np.eye(3) + rng.normal(scale=5.0, size=(3, 3))
    C = _spd(rng, 0.5 * ARCSEC)
    P_a, P_b = _spd(rng, 2.0 * ARCSEC), _spd(rng, 3.0 * ARCSEC)
    inc = _consistent_increment(0, 1, R_a, R_b, Q, bias, E_ab, J_bias, C)
    expected = ts.increment_covariance(inc, R_a, R_b, Q, bias, P_a, P_b)
    n = 20000
    th_a = rng.multivariate_normal(np.zeros(3), P_a, n)
    th_b = rng.multivariate_normal(np.zeros(3), P_b, n)
    noise = rng.multivariate_normal(np.zeros(3), C, n)
    e = np.empty((n, 3))
    for k in range(n):
        # the gyros' increment with its own noise (right perturbation, as the preintegrated covariance)
        inc_k = imu.GyroIncrement(0, 1, 0.0, 60.0, inc.delta_R @ gtsam.Rot3.Expmap(noise[k]).matrix(), J_bias, C,
                                  E_ab)
        e[k] = imu.gyro_error(inc_k, R_a @ gtsam.Rot3.Expmap(th_a[k]).matrix(),
                              R_b @ gtsam.Rot3.Expmap(th_b[k]).matrix(), Q, bias)[0]
    sample = np.cov(e.T)
    se = np.sqrt((np.outer(np.diag(expected), np.diag(expected)) + expected**2) / n)
    assert np.all(np.abs(sample - expected) < 5 * se), ((sample - expected) / se)
    # and the attitudes' share is not negligible here (the test would notice J_a, J_b being wrong)
    assert np.trace(expected) > 10 * np.trace(C)


def test_the_correlated_attitude_model_is_the_generalized_least_squares():
    """solve_mounting keeps the attitudes and the calibration error as variables; its marginal covariance
    of (R_vf_mf, bias) must equal the closed-form GLS on the stacked increments with their full
    covariance Σ = blockdiag(C) + J_θ (blockdiag(P_n) + J_c P_c J_cᵀ) J_θᵀ — neighbouring increments
    correlated through their shared frame — to 1e-6 relative (noise-free data: the solution is the truth,
    so both linearize at the same point)."""
    rng = np.random.default_rng(3)
    n_frames, n_c = 5, 4
    Q, bias = _random_rotation(rng, 1.5), np.zeros(3)  # at the priors' means: noise-free data, no conflict
    R = [_random_rotation(rng, 2.5)]
    for k in range(n_frames - 1):  # turns of 30–90° about varied axes
        R.append(R[-1] @ _random_rotation(rng, np.radians(30 + 15 * k)))
    P = [_spd(rng, (1 + k) * ARCSEC) for k in range(n_frames)]
    J_c = [rng.normal(scale=0.5, size=(3, n_c)) for _ in range(n_frames)]
    P_c = np.diag(rng.uniform(0.5, 2.0, n_c) * ARCSEC) ** 2  # camera parameters of ″-size errors
    atts = [ts.FrameAttitude(k, 60.0 * k, "", R[k], P[k], J_c[k]) for k in range(n_frames)]
    incs = []
    for k in range(n_frames - 1):
        E = gtsam.Rot3.Expmap(np.radians(0.25) * np.array([0.0, 0.6, 0.8])).matrix()
        incs.append(_consistent_increment(k, k + 1, R[k], R[k + 1], Q, bias, E,
                                          -60.0 * np.eye(3) + rng.normal(scale=3.0, size=(3, 3)),
                                          _spd(rng, 0.5 * ARCSEC)))
    sig_q, sig_b = np.radians(1.0), 5e-8
    for with_cal in (True, False):
        sol = ts.solve_mounting(atts, incs, P_c if with_cal else None, Q, sig_q, sig_b)
        np.testing.assert_allclose(sol["R_vf_mf"], Q, atol=1e-10)
        m = len(incs)
        H = np.zeros((3 * m, 6))
        J_th = np.zeros((3 * m, 3 * n_frames))
        Sigma = np.zeros((3 * m, 3 * m))
        for k, inc in enumerate(incs):
            _, J = imu.gyro_error(inc, R[inc.a], R[inc.b], Q, bias, jacobians=True)
            H[3 * k:3 * k + 3] = np.hstack([J[2], J[3]])
            J_th[3 * k:3 * k + 3, 3 * inc.a:3 * inc.a + 3] = J[0]
            J_th[3 * k:3 * k + 3, 3 * inc.b:3 * inc.b + 3] = J[1]
            Sigma[3 * k:3 * k + 3, 3 * k:3 * k + 3] = inc.covariance
        P_th = np.zeros((3 * n_frames, 3 * n_frames))
        for k in range(n_frames):
            P_th[3 * k:3 * k + 3, 3 * k:3 * k + 3] = P[k]
        if with_cal:
            Jc = np.vstack(J_c)
            P_th += Jc @ P_c @ Jc.T
        Sigma += J_th @ P_th @ J_th.T
        info = H.T @ np.linalg.solve(Sigma, H) + np.diag([sig_q**-2] * 3 + [sig_b**-2] * 3)
        np.testing.assert_allclose(sol["covariance"][:6, :6], np.linalg.inv(info), rtol=1e-6,
                                   atol=1e-6 * np.abs(np.linalg.inv(info)).max())
        if not with_cal:
            continue
        # the covariance given the calibration: the same GLS without the calibration's share
        Sigma0 = Sigma - J_th @ (Jc @ P_c @ Jc.T) @ J_th.T
        info0 = H.T @ np.linalg.solve(Sigma0, H) + np.diag([sig_q**-2] * 3 + [sig_b**-2] * 3)
        np.testing.assert_allclose(sol["covariance_given_calibration"], np.linalg.inv(info0), rtol=1e-6,
                                   atol=1e-6 * np.abs(np.linalg.inv(info0)).max())


def test_a_static_night_warns_in_two_stage_too(tmp_path):
    s = _session(tmp_path, "paper-imu-static", 240.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stage1 = cal.calibrate(s, cal.Options(imu=False))
    with pytest.warns(cal.CalibrationWarning, match="(unobservable|poorly observable) about the axis"):
        out = ts.two_stage(s, stage1)
    assert out["observability"]["weak"]
