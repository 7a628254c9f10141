"""The IMU alignment's gyro family (estimation/imu.py) on a synthetic IMU: the gyros of a unit whose MF
turns between the simulated frames at a constant inertial rate (so that every frame time is a sample
boundary and the preintegration is exact), with white rate noise and a constant bias.

Tolerances: preintegration against the closed form of a constant rate, 1e-12 rad (float64 sums over
10³ samples); Jacobians against central differences, 1e-6 relative (step 1e-6 rad, truncation 1e-12);
fast = reference path as tests/test_batched.py (1e-9 rad, covariances 1e-7 relative)."""

import gtsam
import numpy as np
import pytest

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.tables import parse_utc
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.sky.earth_rotation import R_i_enu

R_VF_MF = ro.matrix_from_ypr_deg([2.0, -1.0, 0.5])
ARW = 5.8e-7  # rad/s/√Hz (0.002°/√h)
BIAS = np.array([4e-8, -3e-8, 5e-8])  # rad/s (≈ 0.01°/h)
RATE_HZ = 50.0


def _seconds(utc):
    _, (days, ns) = parse_utc(utc)
    return days * 86400.0 + ns * 1e-9


def test_preintegration_of_a_constant_rate_is_its_exponential():
    w = np.array([0.01, -0.02, 0.03])
    t = np.arange(0, 1201) * 0.01
    inc = imu.preintegrate(t, np.tile(w, (len(t), 1)), np.array([0.005, 11.995]), [0, 1],
                           np.array([np.eye(3), np.eye(3)]), ARW)[0]
    np.testing.assert_allclose(inc.delta_R, gtsam.Rot3.Expmap(w * 11.99).matrix(), atol=1e-12)
    # the angle random walk over T: N² T per axis
    np.testing.assert_allclose(np.diag(inc.covariance), ARW**2 * 11.99, rtol=1e-9)


def test_gyro_factor_jacobians_against_central_differences():
    rng = np.random.default_rng(1)
    Ra, Rb, Q = (ro.exp_so3(rng.normal(size=3)) for _ in range(3))
    inc = imu.GyroIncrement(0, 1, 0.0, 12.0, ro.exp_so3(rng.normal(scale=0.3, size=3)), -12 * np.eye(3) +
                            0.1 * rng.normal(size=(3, 3)), np.eye(3) * 1e-12, ro.exp_so3(rng.normal(scale=1e-3, size=3)))
    b = rng.normal(scale=1e-6, size=3)
    e, J = imu.gyro_error(inc, Ra, Rb, Q, b, jacobians=True)
    h = 1e-6
    for slot, (X, pert) in enumerate(((Ra, "a"), (Rb, "b"), (Q, "q"))):
        num = np.zeros((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            args = {"a": Ra, "b": Rb, "q": Q}
            plus, minus = dict(args), dict(args)
            plus[pert], minus[pert] = X @ ro.exp_so3(d), X @ ro.exp_so3(-d)
            num[:, k] = (imu.gyro_error(inc, plus["a"], plus["b"], plus["q"], b)[0]
                         - imu.gyro_error(inc, minus["a"], minus["b"], minus["q"], b)[0]) / (2 * h)
        np.testing.assert_allclose(J[slot], num, rtol=1e-6, atol=1e-8)
    num = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-8
        num[:, k] = (imu.gyro_error(inc, Ra, Rb, Q, b + d)[0] - imu.gyro_error(inc, Ra, Rb, Q, b - d)[0]) / 2e-8
    np.testing.assert_allclose(J[3], num, rtol=1e-5, atol=1e-8)


def test_scale_and_clock_offset_jacobians_against_central_differences():
    """The corrected increment D = Exp(−ω_a δt) ΔR̃ Exp(J_b b + J_s s) Exp(ω_b δt) at a nonzero point
    (b, s, δt all ≠ 0, so every term of ∂e/∂· is exercised): J_bias, J_scale, J_dt against central
    differences (steps 1e-8 rad/s, 1e-7, 1e-6 s; truncation ≪ the 1e-6 relative tolerance)."""
    rng = np.random.default_rng(5)
    Ra, Rb, Q = (ro.exp_so3(rng.normal(size=3)) for _ in range(3))
    inc = imu.GyroIncrement(0, 1, 0.0, 12.0, ro.exp_so3(rng.normal(scale=0.5, size=3)),
                            -12 * np.eye(3) + 0.1 * rng.normal(size=(3, 3)), np.eye(3) * 1e-12,
                            ro.exp_so3(rng.normal(scale=1e-3, size=3)), 2.0 * rng.normal(size=(3, 3)),
                            rng.normal(scale=0.05, size=3), rng.normal(scale=0.05, size=3))
    b, s, dt = rng.normal(scale=1e-6, size=3), rng.normal(scale=1e-5, size=3), 0.004
    _, J = imu.gyro_error(inc, Ra, Rb, Q, b, jacobians=True, scale=s, dt_s=dt)
    err = lambda b_, s_, dt_: imu.gyro_error(inc, Ra, Rb, Q, b_, scale=s_, dt_s=dt_)[0]  # noqa: E731
    for slot, h, shift in ((3, 1e-8, lambda d: (b + d, s, dt)), (4, 1e-7, lambda d: (b, s + d, dt))):
        num = np.column_stack([(err(*shift(h * np.eye(3)[k])) - err(*shift(-h * np.eye(3)[k]))) / (2 * h)
                               for k in range(3)])
        np.testing.assert_allclose(J[slot], num, rtol=1e-6, atol=1e-9)
    num = (err(b, s, dt + 1e-6) - err(b, s, dt - 1e-6)) / 2e-6
    np.testing.assert_allclose(J[5][:, 0], num, rtol=1e-6, atol=1e-9)


def _varying_rates(seed=3, T=20.0, dt=0.01):
    rng = np.random.default_rng(seed)
    t = np.arange(0, T + dt / 2, dt)
    w = np.column_stack([0.3 * np.sin(t), 0.2 * np.cos(0.5 * t), 0.1 + 0.05 * t]) + rng.normal(scale=1e-3,
                                                                                             size=(len(t), 3))
    return t, w, np.array([0.005, 3.333, 7.0, 12.5, 19.995])  # frame times inside samples: split pieces


def test_numpy_preintegration_equals_gtsams():
    """The vectorized preintegration (prefix_increments) against GTSAM's PreintegratedRotation (ΔR̃, J_b)
    and PreintegratedAhrsMeasurements (covariance) on rates that vary sample to sample, frame times
    splitting samples: 1e-12 (rad, rad per rad/s, relative) — float64 rounding over 2000 pieces."""
    t, w, tf = _varying_rates()
    Ri = np.array([np.eye(3)] * len(tf))
    for a, g in zip(imu.preintegrate(t, w, tf, range(len(tf)), Ri, 1e-4),
                    imu.preintegrate(t, w, tf, range(len(tf)), Ri, 1e-4, engine="gtsam")):
        assert np.max(np.abs(a.delta_R - g.delta_R)) < 1e-12
        assert np.max(np.abs(a.J_bias - g.J_bias)) < 1e-12
        assert np.max(np.abs(a.covariance - g.covariance)) < 1e-12 * np.max(g.covariance)
    with pytest.raises(ValueError, match="engine"):
        imu.preintegrate(t, w, tf, range(len(tf)), Ri, 1e-4, engine="fortran")


def test_preintegration_in_runs_equals_one_run(monkeypatch):
    """A night's preintegration in runs of whole intervals (memory bounded) equals the one-run product:
    the intervals' increments do not depend on where the prefix product starts.  1e-13 (rad, rad per
    rad/s): rounding of products taken from another origin over ≤ 2000 pieces."""
    t, w, tf = _varying_rates()
    whole = imu.prefix_increments(t, w, tf)
    monkeypatch.setattr(imu, "PREINTEGRATION_CHUNK", 300)  # runs of one or two intervals
    runs = imu.prefix_increments(t, w, tf)
    for a, b in zip(whole, runs):
        assert np.max(np.abs(a - b)) < 1e-13


def test_scale_jacobian_against_integrating_scaled_rates():
    """J_s (no GTSAM counterpart) against integrating ω̃ ∓ h ω̃ on one axis: the increment's right
    perturbation per unit scale error, step 1e-6 (truncation ~1e-12 against J_s ~ 1), 1e-8 absolute."""
    t, w, tf = _varying_rates()
    Ri = np.array([np.eye(3)] * len(tf))
    base = imu.preintegrate(t, w, tf, range(len(tf)), Ri, 1e-4)
    h = 1e-6
    for ax in range(3):
        s = np.zeros(3)
        s[ax] = h
        plus = imu.preintegrate(t, w - s * w, tf, range(len(tf)), Ri, 1e-4)
        minus = imu.preintegrate(t, w + s * w, tf, range(len(tf)), Ri, 1e-4)
        for inc, p_, m_ in zip(base, plus, minus):
            num = (ro.log_so3(inc.delta_R.T @ p_.delta_R) - ro.log_so3(inc.delta_R.T @ m_.delta_R)) / (2 * h)
            np.testing.assert_allclose(inc.J_scale[:, ax], num, atol=1e-8)


@pytest.fixture(scope="module")
def night():
    """The paper preset with 60-s positions (4 positions: turns about the vertical and a horizontal axis)
    and a synthetic IMU through the true attitudes."""
    cfg = sim.load_config("paper")
    cfg["position"].append({"heading_deg": 60.0, "tilt_deg": -10.0, "duration_s": 60.0})
    for p in cfg["position"]:
        p["duration_s"] = 60.0
    s = sim.simulate(cfg, seed=21).session
    truth = {f.frame: f.R_enu_vf for f in s.truth.frames}
    frames = [int(f) for f in s.frames.frame]
    t = np.array([_seconds(u) for u in s.frames.time_utc])
    order = np.argsort(t)
    frames, t = [frames[k] for k in order], t[order]
    Ri = R_i_enu([s.frames.time_utc[k] for k in order], s.site)
    rng = np.random.default_rng(5)
    t_imu, w_imu = [t[0]], [np.zeros(3)]
    for j in range(len(frames) - 1):
        R_a = Ri[j] @ truth[frames[j]] @ R_VF_MF
        R_b = Ri[j + 1] @ truth[frames[j + 1]] @ R_VF_MF
        T = t[j + 1] - t[j]
        m = max(1, int(round(T * RATE_HZ)))
        w = ro.log_so3(R_a.T @ R_b) / T
        dt = T / m
        for k in range(1, m + 1):
            t_imu.append(t[j] + k * dt)
            w_imu.append(w + BIAS + rng.normal(scale=ARW / np.sqrt(dt), size=3))
    return s, frames, t, Ri, np.array(t_imu), np.array(w_imu)


def _family(s, frames, t, Ri, t_imu, w_imu, problem):
    index = {int(f): n for n, f in enumerate(problem.frame_numbers)}
    keep = [k for k, f in enumerate(frames) if f in index]
    incs = imu.preintegrate(t_imu, w_imu, t[keep], [index[frames[k]] for k in keep], Ri[keep], ARW)
    return imu.GyroFamily(incs, np.eye(3), np.radians(5.0), 1e-6)


def _fit(night, fast, sigma_c_rad=ARCSEC_RAD, max_outer=15):
    s = night[0]
    pb, _ = cal.build_problem(s, am.session_star_directions(s, "full", None))
    fam = _family(*night, pb)
    return pb, cal.fit(pb, gr.GraphOptions(True, sigma_c_rad, None), families=(fam,), fast=fast,
                       max_outer=max_outer)


@pytest.mark.filterwarnings("ignore::factorgraph_cal.errors.CalibrationWarning")
def test_imu_family_fast_equals_reference_and_finds_the_mounting(night):
    """With the image-motion variables on (their traces on frames the family touches), both paths
    alike; the outer loop does not settle here (see the next test), which both paths do the same."""
    pb, fa = _fit(night, True)
    _, fr = _fit(night, False)
    for n in range(pb.n_frames):
        R = fa.values.atRot3(gr.A(n)).matrix().T @ fr.values.atRot3(gr.A(n)).matrix()
        assert np.max(np.abs(R - np.eye(3))) < 1e-9
    Qa, Qr = fa.values.atRot3(imu.MOUNT(0)).matrix(), fr.values.atRot3(imu.MOUNT(0)).matrix()
    assert np.max(np.abs(Qa.T @ Qr - np.eye(3))) < 1e-9
    keys = [imu.MOUNT(0), imu.BIAS(0)]
    Pa, Pr = fa.joint_covariance(keys), fr.joint_covariance(keys)
    d = np.sqrt(np.outer(np.diag(Pr), np.diag(Pr)))
    assert np.max(np.abs(Pa - Pr) / d) < 1e-7
    assert fa.family_scales["imu"] == pytest.approx(fr.family_scales["imu"], rel=1e-7)
    # against the truth: the estimated VF differs from the true one by a constant D (the reference
    # camera's principal point), so R_est ≈ Dᵀ R_vf_mf; with D removed within 3σ per axis
    truth = {f.frame: f.R_enu_vf for f in night[0].truth.frames}
    U, _, Vt = np.linalg.svd(sum(truth[int(pb.frame_numbers[n])].T @ fa.values.atRot3(gr.A(n)).matrix()
                                 for n in range(pb.n_frames)))
    D = U @ Vt
    err = ro.log_so3(Qa.T @ D.T @ R_VF_MF)
    sig = np.sqrt(np.diag(fa.joint_covariance([imu.MOUNT(0)]) * fa.variance_factor))
    assert np.all(np.abs(err) < 3 * sig), (err / ARCSEC_RAD, sig / ARCSEC_RAD)
    # every axis determined by the gyros, not the 5° (18 000″) prior: 13″, 13″, 2.6″ here (a minute per
    # position, three turns mostly about the vertical; the issue's ≈ 1″ needs a night of positions)
    assert np.all(sig < 60 * ARCSEC_RAD)
    b = fa.values.atVector(imu.BIAS(0))
    sb = np.sqrt(np.diag(fa.joint_covariance([imu.BIAS(0)]) * fa.variance_factor))
    assert np.all(np.abs(b - BIAS) < 3 * sb)


def test_gyro_variance_component_recovers_the_stated_noise(night):
    """The gyros' own variance component with the noise as simulated: its scale → 1 within 4σ of the
    estimate (relative sd 1/√(2 r), r ≈ 69 increments' residuals). Without the image-motion variables:
    with them the per-(frame, camera) tilts, which together can mimic a frame rotation, and the gyros
    trade the frames' noise, and the two variance components drift apart (σ_c up, the gyros' scale down
    to 0.25 after 15 rounds) — an open point of the IMU alignment (issue 19)."""
    _, f = _fit(night, True, sigma_c_rad=None, max_outer=30)
    assert f.converged
    terms, = f.family_terms
    assert f.family_scales["imu"] == pytest.approx(1.0, abs=4 / np.sqrt(2 * terms.redundancy))


def test_observability_names_the_weak_axis_and_the_turn_that_fixes_it():
    """A covariance whose z axis (MF = VF = ENU up here) has σ 500″ and the others 1″: the weak axis is
    named in MF and VF, 'unobservable' beyond 100× the threshold, 'poorly observable' above it, with a
    turn about a horizontal axis as the fix (a turn about an axis leaves the error along it unseen)."""
    as2 = (np.pi / 648000) ** 2
    P = np.diag([1.0, 1.0, 500.0**2]) * as2
    obs = imu.observability(P, np.eye(3), np.eye(3))
    (weak,) = obs["weak"]
    assert weak["sigma_arcsec"] == pytest.approx(500.0, rel=1e-9)
    assert abs(weak["axis_mf"][2]) == pytest.approx(1.0) and weak["fix"] == "turn about a horizontal axis"
    text = imu.observability_warning(obs)
    assert "poorly observable" in text and "in MF" in text and "σ 500.0″" in text  # the axis' sign is free
    obs = imu.observability(np.diag([1.0, 1.0, 5000.0**2]) * as2, np.eye(3), np.eye(3))
    assert "unobservable" in imu.observability_warning(obs)
    assert imu.observability_warning(imu.observability(np.eye(3) * as2, np.eye(3), np.eye(3))) is None
    # a weak horizontal axis: the fix is a turn about the vertical or another horizontal axis
    obs = imu.observability(np.diag([500.0**2, 1.0, 1.0]) * as2, np.eye(3), np.eye(3))
    assert obs["weak"][0]["fix"].startswith("turn about the vertical")


def test_batched_gyro_factors_answer_each_point_as_a_lone_factor_would():
    """The gyro factors share one vectorized evaluation (families.BatchedFactors); a row is never answered
    from another point: rows evaluated in turn at two different Values (and at the same point through a
    copy) give the single-increment gyro_error's whitened value and Jacobians, to 1e-12."""
    rng = np.random.default_rng(7)
    incs = [imu.GyroIncrement(n, n + 1, 12.0 * n, 12.0 * (n + 1), ro.exp_so3(rng.normal(scale=0.3, size=3)),
                              -12 * np.eye(3), ARW**2 * 12 * np.eye(3), np.eye(3)) for n in range(4)]
    fam = imu.GyroFamily(incs, np.eye(3), 0.01, 1e-6)

    class _Pb:
        n_frames = 5
    graph = fam.factors(_Pb(), None, sigma_scale=2.0)
    gyro = [graph.at(k) for k in range(graph.size()) if isinstance(graph.at(k), gtsam.CustomFactor)]

    def values(seed):
        r = np.random.default_rng(seed)
        v = gtsam.Values()
        for n in range(5):
            v.insert(gr.A(n), gtsam.Rot3(ro.exp_so3(r.normal(size=3))))
        v.insert(imu.MOUNT(0), gtsam.Rot3(ro.exp_so3(r.normal(scale=0.01, size=3))))
        v.insert(imu.BIAS(0), r.normal(scale=1e-6, size=3))
        return v
    v1, v2 = values(1), values(2)
    for k, v in [(0, v1), (1, v2), (2, v1), (3, gtsam.Values(v2)), (1, v1), (0, v2)]:
        inc = incs[k]
        e, _ = imu.gyro_error(inc, v.atRot3(gr.A(inc.a)).matrix(), v.atRot3(gr.A(inc.b)).matrix(),
                              v.atRot3(imu.MOUNT(0)).matrix(), v.atVector(imu.BIAS(0)))
        w = np.linalg.inv(np.linalg.cholesky(inc.covariance)) / 2.0
        np.testing.assert_allclose(gyro[k].unwhitenedError(v), w @ e, rtol=1e-12, atol=1e-12)
        lin = gyro[k].linearize(v)
        assert np.allclose(lin.jacobian()[1], -(w @ e), rtol=1e-12, atol=1e-12)
