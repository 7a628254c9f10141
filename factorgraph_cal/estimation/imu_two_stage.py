"""The IMU alignment in two stages (method.md §10, "Joint or two-stage"; issue 19 --imu-mode two-stage):
the source's procedure.  Stage 1 is the cameras-only calibration; stage 2 takes its per-frame attitudes
R̂_n = R_enu_vf(t_n) as measurements and solves a small graph for Q = R_vf_mf and the gyro bias b from
the gyro increments between consecutive calibrated frames (estimation/imu.py, ``gyro_error``).

The attitudes' errors, from the stars of each frame with the calibration held (analysis/virtual_camera.py
``error_model``, method.md §7): ``R̂_n = R_n Exp(θ_n)``, θ_n in VF axes, with

    θ_n = θ_n,frame + J_n δc,     Cov(θ_n,frame) = P_n (star fluctuation + image motion),

where δc is the error of stage 1's camera parameters (covariance P_c = the calibration's joint
covariance) and J_n = ∂θ_n/∂c the frame's calibration Jacobian.  In a least-squares stage 1 the
attitude is the conditional optimum given the cameras, so θ_n,frame is independent of δc and between
frames: Cov(θ) = blockdiag(P_n) + J P_c Jᵀ exactly (to first order).  Why these and not Σ JᵀJ/σ² from the
residual record: ``error_model`` *is* that information (K = (Σ w (I − e eᵀ))⁻¹ over the frame's used stars
with the calibration's per-star noise model) and it adds the image motion the calibration estimated,
and its calibration Jacobian gives the part common to all frames — the source's star-sensor attitude
covariance, computed by the project's one implementation of it.

Neighbouring increments share a frame, so their attitude errors are correlated (and all of them share
δc).  That is modelled exactly, not approximated: the graph keeps every attitude as a variable A_n with
the measurement ``r_n = Log(R̂_nᵀ A_n) + J_n c ~ N(0, P_n)`` and the calibration error as a variable c
with the prior N(0, P_c); the gyro factors ``e = gyro_error(inc, A_a, A_b, Q, b) ~ N(0, C_inc)`` link the
attitudes.  Eliminating A and c is the generalized least squares on the stacked increments with their
full covariance ``Σ = blockdiag(C_inc) + J_θ (blockdiag(P_n) + J P_c Jᵀ) J_θᵀ`` (banded plus rank n_c),
at O(frames) cost.  ``increment_covariance`` gives one increment's diagonal block of Σ (the measurement
noise the source uses per increment, without the correlations).

The IMU's variables are the joint mode's (imu.GyroFamily): Q, b, and the gyros' scale errors and the
clock offset when [imu] gives them a sigma > 0.  The accelerometer factors (estimation/imu_accel.py, beyond
the source) are not used: stage 2 is the source's gyro-only procedure, so on a night with static
positions the joint mode, which has them, knows MF's tilt better.  The frame's stars are those of status
``used`` in stage 1's record; the ones the robust loss down-weighted are left out (P_n slightly larger).

Covariances: Q's marginal (right perturbation, MF axes) with c marginalised is against the true VF —
``rotation_covariance_rad2``, as the joint mode reports it; with c held (the calibration taken as
exact) it is against stage 1's VF, ``rotation_covariance_given_calibration_rad2``.  They are not scaled
by the variance factor: both noise inputs are already a-posteriori (P_n carries stage 1's sigma0 and
noise model, C_inc the gyro's stated density), and χ²/(m − u) with m − u = 3·increments is reported as
``gyro_variance_factor`` as a check of that noise model.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import gtsam
import numpy as np

from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu
from factorgraph_cal.estimation import imu_plausibility as plausibility
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.imu import check_frames_inside, frame_times_s
from factorgraph_cal.sky.earth_rotation import R_i_enu

gr.register_key("v", "the stage-1 calibration's error (two-stage IMU alignment)", None, "IMU alignment, two-stage")
CAL_ERROR = gtsam.symbol_shorthand.V  # CAL_ERROR(0): δc, the cameras' parameter errors of stage 1


@dataclass(frozen=True, eq=False)
class FrameAttitude:
    """A calibrated frame for stage 2: R̂_enu_vf with its per-frame covariance P (rad², VF, right
    perturbation) and its calibration Jacobian ``J_cal`` = ∂θ/∂c (3 × n_c)."""

    frame: int
    t_s: float  # on the IMU's time axis (io.imu.frame_times_s)
    time_utc: str
    R_enu_vf: np.ndarray
    P_rad2: np.ndarray
    J_cal: np.ndarray


def frame_attitudes(session, cal, say=None) -> tuple[list, np.ndarray]:
    """Stage 1's attitudes in time order with their error model (module docstring), and P_c (the
    calibration's joint covariance, the columns of J_cal).  A calibrated frame with fewer than 2 used
    stars in the record has no attitude covariance and is left out (said)."""
    from factorgraph_cal.analysis import virtual_camera as vcm  # analysis builds on estimation: import late
    from factorgraph_cal.io.results import results_dict

    say = say or (lambda m: None)
    vc = vcm.VirtualCamera.from_dict(results_dict(cal), session, cal.detections)
    stars = vcm.frame_stars(session, vc)
    t_all = frame_times_s(session)
    row_of = {int(f): k for k, f in enumerate(session.frames.frame.tolist())}
    out, left_out = [], []
    for f, R, _ in cal.frames:
        fs = stars.get(int(f))
        if fs is None or len(fs.camera) < 2:
            left_out.append(int(f))
            continue
        cams, x, y = fs.camera, fs.x_px, fs.y_px
        parts = vcm.error_model(vc, cams, x, y, sigma_rad=fs.sigma_rad(vc))
        r = row_of[int(f)]
        out.append(FrameAttitude(int(f), float(t_all[r]), session.frames.time_utc[r], np.asarray(R, float),
                                 parts["fluctuation"] + parts["image_motion"], parts["calibration_jacobian"]))
    if left_out:
        say(f"two-stage IMU: {len(left_out)} calibrated frame(s) without 2 used stars left out: {left_out[:10]}")
    out.sort(key=lambda a: a.t_s)
    return out, np.asarray(vc.covariance, float)


def increment_covariance(inc: imu.GyroIncrement, R_a, R_b, Q, bias, P_a, P_b) -> np.ndarray:
    """The noise of one increment's error with the attitudes as measurements:
    ``C_inc + J_a P_a J_aᵀ + J_b P_b J_bᵀ`` (J from gyro_error, P right perturbations in VF)."""
    _, J = imu.gyro_error(inc, R_a, R_b, Q, bias, jacobians=True)
    J_a, J_b = J[0], J[1]
    return inc.covariance + J_a @ P_a @ J_a.T + J_b @ P_b @ J_b.T


def _gaussian(P: np.ndarray):
    """A full Gaussian noise model of covariance P.  Not GTSAM's "smart" default, which takes a matrix whose
    off-diagonal entries are below 1e-9 for diagonal — every covariance in rad² here — and drops them."""
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (P + P.T), False)


def _attitude_factor(k: int, att: FrameAttitude, with_cal: bool) -> gtsam.CustomFactor:
    """``r = Log(R̂ᵀ A) + J_cal c`` with noise P (module docstring)."""
    R_hat = gtsam.Rot3(att.R_enu_vf)
    noise = _gaussian(att.P_rad2)
    keys = [gr.A(k), CAL_ERROR(0)] if with_cal else [gr.A(k)]

    def error(this, values, H):
        phi = gtsam.Rot3.Logmap(R_hat.between(values.atRot3(gr.A(k))))
        if H is not None:
            H[0] = fm.right_jacobian_inverse(phi)  # ∂Log(R̂ᵀ A Exp(δ))/∂δ
            if with_cal:
                H[1] = att.J_cal
        return phi + att.J_cal @ values.atVector(CAL_ERROR(0)) if with_cal else phi

    return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), error)


def _gyro_factor(inc: imu.GyroIncrement, with_scale: bool, with_offset: bool) -> gtsam.CustomFactor:
    ka, kb = gr.A(inc.a), gr.A(inc.b)
    keys = [ka, kb, imu.MOUNT(0), imu.BIAS(0)] + [imu.SCALE(0)] * with_scale + [imu.OFFSET(0)] * with_offset

    def error(this, values, H):
        scale = values.atVector(imu.SCALE(0)) if with_scale else None
        dt_s = float(values.atVector(imu.OFFSET(0))[0]) if with_offset else 0.0
        e, J = imu.gyro_error(inc, values.atRot3(ka).matrix(), values.atRot3(kb).matrix(),
                              values.atRot3(imu.MOUNT(0)).matrix(), values.atVector(imu.BIAS(0)),
                              jacobians=H is not None, scale=scale, dt_s=dt_s)
        if H is not None:
            H[0], H[1], H[2], H[3] = J[0], J[1], J[2], J[3]
            if with_scale:
                H[4] = J[4]
            if with_offset:
                H[4 + with_scale] = np.reshape(J[5], (3, 1))
        return e

    return gtsam.CustomFactor(_gaussian(inc.covariance), gtsam.KeyVector(keys), error)


def solve_mounting(attitudes, increments, P_cal, nominal_R_vf_mf, nominal_sigma_rad: float,
                   bias_sigma_rad_s: float, scale_sigma: float = 0.0, time_offset_sigma_s: float = 0.0) -> dict:
    """Stage 2's graph (module docstring): attitudes (FrameAttitude, graph index = list position, as the
    increments' a, b), the GyroIncrements, P_c (None or empty: the calibration taken as exact), priors
    Q ~ nominal ⊕ N(0, σ²I), b ~ N(0, σ_b² I) and, as the joint mode (imu.GyroFamily), the gyros' scale
    errors ~ N(0, scale_sigma² I) and the clock offset ~ N(0, time_offset_sigma_s²) when those are > 0.
    Levenberg–Marquardt, then the marginals.  Returns R_vf_mf, the IMU variables' vector parts, their
    covariance in the order (Q, b[, s][, δt]) with c marginalised and with c held, χ² and its degrees of
    freedom."""
    with_cal = P_cal is not None and np.size(P_cal) > 0
    with_scale, with_offset = scale_sigma > 0, time_offset_sigma_s > 0
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(gtsam.PriorFactorRot3(imu.MOUNT(0), gtsam.Rot3(nominal_R_vf_mf),
                                gtsam.noiseModel.Isotropic.Sigma(3, nominal_sigma_rad)))
    v.insert(imu.MOUNT(0), gtsam.Rot3(nominal_R_vf_mf))
    vectors = [(imu.BIAS(0), 3, max(bias_sigma_rad_s, 1e-15))]
    vectors += [(imu.SCALE(0), 3, scale_sigma)] * with_scale + [(imu.OFFSET(0), 1, time_offset_sigma_s)] * with_offset
    for key, dim, sigma in vectors:
        g.add(gtsam.PriorFactorVector(key, np.zeros(dim), gtsam.noiseModel.Isotropic.Sigma(dim, sigma)))
        v.insert(key, np.zeros(dim))
    if with_cal:
        P_cal = np.asarray(P_cal, float)
        g.add(gtsam.PriorFactorVector(CAL_ERROR(0), np.zeros(len(P_cal)), _gaussian(P_cal)))
        v.insert(CAL_ERROR(0), np.zeros(len(P_cal)))
    for k, att in enumerate(attitudes):
        g.add(_attitude_factor(k, att, with_cal))
        v.insert(gr.A(k), gtsam.Rot3(att.R_enu_vf))
    for inc in increments:
        g.add(_gyro_factor(inc, with_scale, with_offset))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(g, v, params)
    sol = opt.optimize()
    keys = [imu.MOUNT(0)] + [key for key, _, _ in vectors] + ([CAL_ERROR(0)] if with_cal else [])
    n = 3 + sum(dim for _, dim, _ in vectors)
    P = gtsam.Marginals(g, sol).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    P_imu = P[:n, :n]
    P_imu_given_cal = P_imu - P[:n, n:] @ np.linalg.solve(P[n:, n:], P[n:, :n]) if with_cal else P_imu
    return {"R_vf_mf": sol.atRot3(imu.MOUNT(0)).matrix(), "bias_rad_s": np.asarray(sol.atVector(imu.BIAS(0))),
            "scale": np.asarray(sol.atVector(imu.SCALE(0))) if with_scale else None,
            "time_offset_s": float(sol.atVector(imu.OFFSET(0))[0]) if with_offset else None,
            "covariance": P_imu, "covariance_given_calibration": P_imu_given_cal,
            "chi2": 2.0 * g.error(sol), "dof": 3 * len(increments), "iterations": int(opt.iterations()),
            "values": sol}


def _warn_of_accelerometers(session, frames) -> None:
    """Stage 2 does not use the accelerometers, but what the joint mode would refuse in them (their magnitude
    or their up at rest against the stars, imu_plausibility.judge_accelerometers) is said as a warning."""
    from factorgraph_cal.estimation import imu_accel  # it builds on imu_calibration's pieces: import late

    cfg = session.imu.config
    if not imu_accel.accel_configured(cfg):
        return
    ivs = imu_accel.static_intervals(session.imu.t_s, session.imu.acc_m_s2, frames.t_s, np.arange(len(frames.t_s)),
                                     imu_accel.static_spans_s(session), cfg.accel_noise_m_s2_sqrt_hz)
    try:
        plausibility.judge_accelerometers(session, frames, [(frames.frame[iv.a], iv) for iv in ivs
                                                            if imu_accel.at_rest(session, iv)])
    except CalibrationError as exc:
        warnings.warn(CalibrationWarning(f"{exc} (the two-stage mode does not use the accelerometers: its R_vf_mf "
                                         "stands; the joint mode would refuse them)"), stacklevel=3)


def two_stage(session, cal, weak_arcsec: float = imu.WEAK_ARCSEC, say=None) -> dict:
    """results.json's ``imu`` section (the shape of imu_calibration.imu_results, ``"mode": "two-stage"``)
    from a session with an IMU and its cameras-only calibration ``cal`` (calibrate(session,
    Options(imu=False))): stage 2 of the module docstring on cal's frames; a weak axis of R_vf_mf is a
    CalibrationWarning naming it.  Every frame must lie inside the IMU's span (SessionError otherwise)."""
    say = say or (lambda m: None)
    t0 = time.perf_counter()
    check_frames_inside(session)
    cfg = session.imu.config
    attitudes, P_cal = frame_attitudes(session, cal, say)
    if len(attitudes) < 2:
        raise ValueError(f"two-stage IMU alignment: {len(attitudes)} calibrated frame(s) with stars; at least 2 "
                         "are needed for a gyro increment")
    t_s = np.array([a.t_s for a in attitudes])
    # stage 1's attitudes hold the gyros to the stars' rotations before stage 2 trusts them
    star_frames = plausibility.StarFrames(np.array([a.frame for a in attitudes]), t_s, [a.time_utc for a in attitudes],
                                          np.array([a.R_enu_vf for a in attitudes]),
                                          np.array([a.P_rad2 for a in attitudes]))
    plausibility.judge_gyros(session, star_frames, "two-stage")
    _warn_of_accelerometers(session, star_frames)
    Ri = R_i_enu([a.time_utc for a in attitudes], session.site)
    increments = imu.preintegrate(session.imu.t_s, session.imu.gyro_rad_s, t_s, np.arange(len(attitudes)), Ri,
                                  cfg.gyro_noise_rad_s_sqrt_hz, engine=getattr(cal.options, "imu_preintegration", "numpy"))
    try:
        sol = solve_mounting(attitudes, increments, P_cal, cfg.R_vf_mf_nominal, np.radians(cfg.nominal_sigma_deg),
                             cfg.gyro_bias_sigma_rad_s, cfg.gyro_scale_sigma_ppm * 1e-6, cfg.time_offset_sigma_s)
    except (RuntimeError, np.linalg.LinAlgError) as exc:  # GTSAM's "Indeterminate linear system", a singular block
        raise CalibrationError(
            f"two-stage IMU alignment: stage 2 (R_vf_mf, the gyro bias from {len(increments)} gyro increments) has no "
            f"unique solution ({' '.join(str(exc).split())[:120]}): the [imu] sigmas and noise densities make its "
            "system singular (a noise or sigma far too small or large beside the others), or the gyro samples are "
            "not finite rates; check session.toml [imu] and imu.csv") from None
    if not all(np.all(np.isfinite(sol[k])) for k in ("R_vf_mf", "bias_rad_s", "covariance")):
        raise CalibrationError("two-stage IMU alignment: stage 2's solution is not finite; check session.toml [imu]'s "
                               "noise densities and sigmas and imu.csv's gyro columns")
    R, b = sol["R_vf_mf"], sol["bias_rad_s"]
    P, P_given_cal = sol["covariance"], sol["covariance_given_calibration"]
    sig = np.sqrt(np.maximum(np.diag(P), 0))
    vfac = sol["chi2"] / max(sol["dof"], 1)
    say(f"IMU (two-stage): R_vf_mf and the gyro bias from {len(increments)} increments between "
        f"{len(attitudes)} calibrated frames, χ²/dof {vfac:.2f}, {time.perf_counter() - t0:.1f} s")
    # the observability is the trajectory's: given the calibration, as the joint mode reports it — the
    # marginal also holds VF's own uncertainty (≈ 10″ about the horizontal axes on paper-imu), which no
    # turn reduces
    obs = imu.observability(P_given_cal[:3, :3], R, attitudes[len(attitudes) // 2].R_enu_vf, weak_arcsec)
    obs["basis"] = "given the cameras' calibration"
    text = imu.observability_warning(obs)
    if text:
        warnings.warn(CalibrationWarning(text), stacklevel=2)
    out = {"rotation_vf_mf": R.tolist(), "ypr_deg": [float(x) for x in rotations.ypr_deg_from_matrix(R)],
           "ypr_sigma_arcsec": rotations.ypr_sigma_arcsec(R, P[:3, :3]).tolist(),
           "rotation_covariance_rad2": P[:3, :3].tolist(),
           "rotation_covariance_given_calibration_rad2": P_given_cal[:3, :3].tolist(),
           "gyro_bias_rad_s": b.tolist(), "gyro_bias_sigma_rad_s": sig[3:6].tolist(),
           "gyro_variance_factor": float(vfac), "n_increments": len(increments), "mode": "two-stage",
           "observability": obs}
    at = 6
    if sol["scale"] is not None:
        out["gyro_scale_ppm"] = (sol["scale"] * 1e6).tolist()
        out["gyro_scale_sigma_ppm"] = (sig[at:at + 3] * 1e6).tolist()
        at += 3
    if sol["time_offset_s"] is not None:
        out["time_offset_s"] = float(cfg.time_offset_s + sol["time_offset_s"])
        out["time_offset_sigma_s"] = float(sig[at])
    plausibility.judge_solution(out, cfg, "two-stage")
    return out
