"""The IMU alignment in a calibration (method.md §10, joint mode): from a session with an IMU, the gyro
family of estimation/imu.py on the calibrated frames, and after the solve the ``imu`` results — R_vf_mf
with its covariance (right perturbation, MF axes), the gyro bias, the gyros' variance factor and the
observability of R_vf_mf (a weak axis is a CalibrationWarning naming it and the turn that would fix it).
"""

from __future__ import annotations

import warnings

import numpy as np

from factorgraph_cal.errors import CalibrationWarning
from factorgraph_cal.estimation import imu
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.imu import check_frames_inside, frame_times_s
from factorgraph_cal.sky.earth_rotation import R_i_enu


def gyro_family(session) -> imu.GyroFamily:
    """The gyros between consecutive calibrated frames (in time order) as a GyroFamily, preintegrated for
    the frames of the problem it is used with; every frame must lie inside the IMU's span (SessionError
    naming the file and row otherwise)."""
    check_frames_inside(session)
    cfg = session.imu.config
    t_all = frame_times_s(session)
    row_of = {int(f): k for k, f in enumerate(session.frames.frame.tolist())}

    def increments(problem):
        rows = np.array([row_of[int(f)] for f in problem.frame_numbers])
        order = np.argsort(t_all[rows], kind="stable")
        Ri = R_i_enu([session.frames.time_utc[r] for r in rows[order]], session.site)
        return imu.preintegrate(session.imu.t_s, session.imu.gyro_rad_s, t_all[rows[order]], order, Ri,
                                cfg.gyro_noise_rad_s_sqrt_hz)

    return imu.GyroFamily(increments, cfg.R_vf_mf_nominal, np.radians(cfg.nominal_sigma_deg),
                          cfg.gyro_bias_sigma_rad_s)


def imu_results(fam_result, frames, weak_arcsec: float = imu.WEAK_ARCSEC, say=None) -> dict:
    """results.json's ``imu`` section from the family's FamilyResult (calibrate.FamilyResult) and the
    calibrated frames (for a typical attitude); a weak axis of R_vf_mf is a CalibrationWarning."""
    values = {name: v for name, v, _ in fam_result.variables}
    R = np.asarray(values["R_vf_mf"], dtype=float)
    b = np.asarray(values["gyro_bias_rad_s"], dtype=float)
    P = np.asarray(fam_result.covariance, dtype=float)
    P_rot, P_b = P[:3, :3], P[3:6, 3:6]
    R_typ = frames[len(frames) // 2][1] if frames else np.eye(3)
    obs = imu.observability(P_rot, R, R_typ, weak_arcsec)
    text = imu.observability_warning(obs)
    if text:
        warnings.warn(CalibrationWarning(text), stacklevel=3)
    return {"rotation_vf_mf": R.tolist(), "ypr_deg": [float(v) for v in rotations.ypr_deg_from_matrix(R)],
            "ypr_sigma_arcsec": rotations.ypr_sigma_arcsec(R, P_rot).tolist(),
            "rotation_covariance_rad2": P_rot.tolist(), "gyro_bias_rad_s": b.tolist(),
            "gyro_bias_sigma_rad_s": np.sqrt(np.maximum(np.diag(P_b), 0)).tolist(),
            "gyro_variance_factor": float(fam_result.noise_scale) ** 2, "n_increments": int(fam_result.n_residuals // 3 - 2),
            "mode": "joint", "observability": obs}
