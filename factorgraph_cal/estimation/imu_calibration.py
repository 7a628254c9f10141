"""The IMU alignment in a calibration (method.md §10, joint mode): from a session with an IMU, the gyro
family of estimation/imu.py on the calibrated frames (with the scale errors when [imu] gives
``gyro_scale_sigma_ppm`` > 0, the clock offset when ``time_offset_sigma_s`` > 0, and the accelerometer
family of estimation/imu_accel.py when it gives the accelerometers' noise and bias), and after the solve
the ``imu`` results — R_vf_mf with its covariance (right perturbation, MF axes), the gyro bias, scale
errors and clock offset, the gyros' variance factor, the observability of R_vf_mf (a weak axis is a
CalibrationWarning naming it and the turn that would fix it) — and the gyro residual of every increment.
"""

from __future__ import annotations

import warnings

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.errors import CalibrationWarning
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu, imu_accel
from factorgraph_cal.estimation import imu_plausibility as plausibility
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.imu import check_frames_inside, frame_times_s
from factorgraph_cal.sky.earth_rotation import R_i_enu


def gyro_family(session, engine: str = "numpy") -> imu.GyroFamily:
    """The gyros between consecutive calibrated frames (in time order) as a GyroFamily, preintegrated for
    the frames of the problem it is used with (``engine``: imu.preintegrate's); every frame must lie inside
    the IMU's span (SessionError naming the file and row otherwise)."""
    check_frames_inside(session)
    cfg = session.imu.config
    t_all = frame_times_s(session)
    row_of = {int(f): k for k, f in enumerate(session.frames.frame.tolist())}

    judged: list = []

    def increments(problem):
        rows = np.array([row_of[int(f)] for f in problem.frame_numbers])
        if not judged:  # the first problem is the whole night's: the gyros against its stars, before the solve
            judged.append(True)
            plausibility.judge_gyros(session, plausibility.star_frames_of_problem(session, problem, t_all[rows]),
                                     "joint")
        order = np.argsort(t_all[rows], kind="stable")
        Ri = R_i_enu([session.frames.time_utc[r] for r in rows[order]], session.site)
        return imu.preintegrate(session.imu.t_s, session.imu.gyro_rad_s, t_all[rows[order]], order, Ri,
                                cfg.gyro_noise_rad_s_sqrt_hz, engine=engine)

    return imu.GyroFamily(increments, cfg.R_vf_mf_nominal, np.radians(cfg.nominal_sigma_deg),
                          cfg.gyro_bias_sigma_rad_s, scale_sigma=cfg.gyro_scale_sigma_ppm * 1e-6,
                          time_offset_sigma_s=cfg.time_offset_sigma_s,
                          bias_instability_rad_s=cfg.gyro_bias_instability_rad_s)


def imu_results(fam_result, frames, weak_arcsec: float = imu.WEAK_ARCSEC, config=None,
                P_cameras: np.ndarray | None = None) -> dict:
    """results.json's ``imu`` section from the family's FamilyResult (calibrate.FamilyResult), the
    calibrated frames (for a typical attitude) and [imu] (``config``: the stated clock offset, added to
    the estimated one); a weak axis of R_vf_mf is a CalibrationWarning.

    The observability is that of the trajectory: R_vf_mf's covariance given the cameras' calibration
    (``P_cameras``, the cameras' joint covariance, with the family's cross-covariance C):
    ``P_X|c = P_X − C P_c⁻¹ Cᵀ``.  Its marginal covariance also holds the uncertainty of VF itself (the
    reference camera's raster, ≈ 10″ about the horizontal axes on paper-imu), which cancels in the
    raster → MF direction and in R_enu_mf, and which no turn of the mount reduces."""
    values = {name: v for name, v, _ in fam_result.variables}
    R = np.asarray(values["R_vf_mf"], dtype=float)
    b = np.asarray(values["gyro_bias_rad_s"], dtype=float)
    P = np.asarray(fam_result.covariance, dtype=float)
    sig = np.sqrt(np.maximum(np.diag(P), 0))
    P_rot = P[:3, :3]
    R_typ = frames[len(frames) // 2][1] if frames else np.eye(3)
    P_obs, basis = P_rot, "marginal"
    C = np.asarray(fam_result.cross_covariance, dtype=float)[:3] if fam_result.cross_covariance is not None else None
    if P_cameras is not None and C is not None and C.size and np.asarray(P_cameras).size:
        P_obs = P_rot - C @ np.linalg.solve(np.asarray(P_cameras, dtype=float), C.T)
        basis = "given the cameras' calibration"
    obs = imu.observability(P_obs, R, R_typ, weak_arcsec)
    obs["basis"] = basis
    text = imu.observability_warning(obs)
    if text:
        warnings.warn(CalibrationWarning(text), stacklevel=3)
    out = {"rotation_vf_mf": R.tolist(), "ypr_deg": [float(v) for v in rotations.ypr_deg_from_matrix(R)],
           "ypr_sigma_arcsec": rotations.ypr_sigma_arcsec(R, P_rot).tolist(),
           "rotation_covariance_rad2": P_rot.tolist(), "gyro_bias_rad_s": b.tolist(),
           "gyro_bias_sigma_rad_s": sig[3:6].tolist(),
           "gyro_variance_factor": float(fam_result.noise_scale) ** 2, "mode": "joint", "observability": obs}
    at = 6
    if "gyro_scale" in values:
        out["gyro_scale_ppm"] = (np.asarray(values["gyro_scale"], dtype=float) * 1e6).tolist()
        out["gyro_scale_sigma_ppm"] = (sig[at:at + 3] * 1e6).tolist()
        at += 3
    if "time_offset_s" in values:
        stated = config.time_offset_s if config is not None else 0.0
        out["time_offset_s"] = float(stated + np.asarray(values["time_offset_s"], dtype=float)[0])
        out["time_offset_sigma_s"] = float(sig[at])
        at += 1
    walk = [values[f"gyro_bias_rad_s_{j}"] for j in range(1, len(values)) if f"gyro_bias_rad_s_{j}" in values]
    if walk:  # the random walk: the bias at the start of each increment (the first is gyro_bias_rad_s)
        out["gyro_bias_walk_rad_s"] = [b.tolist()] + [np.asarray(v, dtype=float).tolist() for v in walk]
        out["gyro_bias_walk_sigma_rad_s"] = [sig[3:6].tolist()] + [sig[at + 3 * k:at + 3 * k + 3].tolist()
                                                                   for k in range(len(walk))]
    return out


def gyro_residuals(family: imu.GyroFamily, problem, values, noise_scale: float, frame_numbers) -> list[dict]:
    """One row per gyro increment at the solution ``values``: the frames, their times (s on the IMU's
    axis), the angle turned (°), the residual e (″, MF axes) and its per-axis σ at the gyros' noise scale."""
    incs = family.increments_of(problem)
    if not incs:
        return []
    st = imu.GyroStack.of(incs)
    R = lambda n: values.atRot3(gr.A(int(n))).matrix()  # noqa: E731
    R_a = np.array([R(inc.a) for inc in incs])
    R_b = np.array([R(inc.b) for inc in incs])
    Q = values.atRot3(imu.MOUNT(0)).matrix()
    b = np.array([values.atVector(imu.BIAS(j)) for j in range(len(incs))]) if family.walks else values.atVector(imu.BIAS(0))
    s = values.atVector(imu.SCALE(0)) if values.exists(imu.SCALE(0)) else None
    dt = float(values.atVector(imu.OFFSET(0))[0]) if values.exists(imu.OFFSET(0)) else 0.0
    e, _ = imu.gyro_errors(st, R_a, R_b, Q, b, s, dt)
    turn = np.degrees(rotations.angle_rad(st.delta_R))
    w = family.batch(problem).weights  # the robust loss's: a down-weighted increment's σ is σ/√w
    return [{"frame_a": int(frame_numbers[inc.a]), "frame_b": int(frame_numbers[inc.b]), "t_a_s": inc.t_a_s,
             "t_b_s": inc.t_b_s, "turn_deg": float(turn[j]), "e_arcsec": (e[j] / ARCSEC_RAD).tolist(),
             "sigma_arcsec": (noise_scale * np.sqrt(np.diag(inc.covariance) / w[j]) / ARCSEC_RAD).tolist(),
             "weight": float(w[j])} for j, inc in enumerate(incs)]


def imu_families(session, options, say) -> tuple:
    """The IMU's families of a joint calibration (options.imu, a session with an IMU, joint IMU mode):
    the gyros, and the accelerometers when [imu] gives their noise and bias."""
    if not (options.imu and session.imu is not None and options.mode == "joint" and options.imu_mode == "joint"):
        return ()
    cfg = session.imu.config
    extra = [name for name, on in (("scale errors", cfg.gyro_scale_sigma_ppm > 0),
                                   ("clock offset", cfg.time_offset_sigma_s > 0)) if on]
    gyro = gyro_family(session, engine=options.imu_preintegration)
    gyro.trajectory = imu_accel.gyro_trajectory(session)  # before solving: what the turns provide
    turns = ", ".join(f"{np.degrees(t.angle_rad):.1f}° about ({', '.join(f'{v:+.2f}' for v in t.axis_mf)})"
                      for t in gyro.trajectory.turns)
    say(f"IMU before solving, from the gyros alone: turns {turns or 'none'} (MF); R_vf_mf "
        f"{gyro.trajectory.observability.describe()}")
    fams = (gyro,)
    if imu_accel.accel_configured(cfg):
        fams += (imu_accel.accel_family(session, gyro.trajectory),)
        extra.append("accelerometer bias")
    say(f"IMU: R_vf_mf, the gyro bias{''.join(', the ' + e for e in extra)} from {len(session.imu)} samples, "
        "in the same graph")
    return fams


def imu_outputs(session, options, families, fam_results, problem, fit, frames, P_cameras=None) -> tuple:
    """(results.json's ``imu`` section, the gyro residual rows) of a joint calibration, or (None, None)."""
    gyro = next((fam for fam in families if isinstance(fam, imu.GyroFamily)), None)
    result = next((r for r in fam_results if r.name == imu.GyroFamily.name), None)
    if gyro is None or result is None:
        return None, None
    section = imu_results(result, frames, options.imu_weak_arcsec, session.imu.config, P_cameras)
    tr = getattr(gyro, "trajectory", None)
    if tr is not None:  # what the gyros alone said before the solve
        ob = tr.observability
        section["observability"]["before_solve"] = {
            "verdict": ob.verdict, "description": ob.describe(),
            "turns": [{"angle_deg": float(np.degrees(t.angle_rad)), "axis_mf": [float(v) for v in t.axis_mf],
                       "start_s": t.start_s, "end_s": t.end_s} for t in tr.turns]}
    accel = next((r for r in fam_results if r.name == imu_accel.AccelFamily.name), None)
    if accel is not None:
        section.update(imu_accel.accel_results(accel))
        fam = next(f for f in families if isinstance(f, imu_accel.AccelFamily))
        ivs, batch = fam.intervals_of(problem), fam.batch(problem)
        section["accel_outliers"] = [[int(problem.frame_numbers[iv.a]), int(problem.frame_numbers[iv.b]), float(w)]
                                     for iv, w in zip(ivs, batch.weights) if w < 1.0] if batch is not None else []
    rows = gyro_residuals(gyro, problem, fit.values, float(result.noise_scale), problem.frame_numbers)
    section["n_increments"] = len(rows)
    section["gyro_outliers"] = [[r["frame_a"], r["frame_b"], r["weight"]] for r in rows if r["weight"] < 1.0]
    plausibility.judge_solution(section, session.imu.config, "joint")
    return section, rows
