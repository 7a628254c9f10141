"""The IMU's attitude from the stars (method.md §10, last paragraphs): ``R_enu_mf = R_enu_vf · R_vf_mf``
per frame, from the virtual camera's attitude (analysis/virtual_camera.py, its error θ with covariance
P_θ in VF axes) and the calibrated mounting X = R_vf_mf (its error δx with covariance P_X in MF axes,
results.json's ``imu`` section).

Both errors in one convention, the joint covariance's (a right perturbation of the estimate: truth =
estimate · Exp(error)): ``R̃_enu_vf = R_enu_vf Exp(θ)``, ``X̃ = X Exp(δx)``, so

    R̃_enu_mf = R_enu_vf Exp(θ) X Exp(δx) = R_enu_mf Exp(Xᵀθ) Exp(δx) ≈ R_enu_mf Exp(δ),   δ = Xᵀθ + δx

and ``P_mf = Xᵀ P_θ X + P_X + Xᵀ C_θx + C_θxᵀ X`` with ``C_θx = Cov(θ, δx)`` (in the other convention,
estimate = truth · Exp(error) as virtual_camera.py writes θ, both errors change sign and so does nothing
here). θ's calibration part is ``J δc`` (``J = ∂θ/∂c``, virtual_camera.error_model's
``calibration_jacobian``, over the joint covariance's parameters c), so ``C_θx = J Cov(c, δx)``: the
cameras × R_vf_mf block of the calibration's covariance. results.json holds it in the joint covariance when that lists ``imu.rot_x``, ``imu.rot_y``,
``imu.rot_z`` among its parameters, else in the ``imu`` family's ``cross_covariance`` (rows
``imu.R_vf_mf.rot_x`` …); a results.json with neither gives ``C_θx = 0`` (said by ``cross_source``).

Not in C_θx: the correlation of R_vf_mf with the star noise of the calibrated frames themselves (the
calibration's per-frame attitudes come from the same stars); each frame is one of many that determine
R_vf_mf, so that term is of the order of P_θ's per-frame part over the number of frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorgraph_cal.io.results import ResultsError

IMU_JOINT_PARAMETERS = ("imu.rot_x", "imu.rot_y", "imu.rot_z")  # R_vf_mf's rows in the joint covariance
IMU_FAMILY_PARAMETERS = ("imu.R_vf_mf.rot_x", "imu.R_vf_mf.rot_y", "imu.R_vf_mf.rot_z")  # in families[imu]
ORTHONORMAL_ATOL = 1e-6  # as io/results.py's check of the frames' rotations


def imu_attitude(R_enu_vf, P_theta_vf, R_vf_mf, P_x_mf, C_theta_x=None):
    """``(R_enu_mf, P_mf)``: ``R_enu_mf = R_enu_vf X`` and ``P_mf = Xᵀ P_θ X + P_X + Xᵀ C_θx + C_θxᵀ X``
    (rad², MF axes), X = R_vf_mf; P_θ in VF axes, P_X in MF axes, ``C_θx = Cov(θ, δx)`` (3×3, rows VF,
    columns MF; None: 0), all in the right-perturbation convention of the module docstring."""
    X = np.asarray(R_vf_mf, dtype=float)
    P_mf = X.T @ np.asarray(P_theta_vf, dtype=float) @ X + np.asarray(P_x_mf, dtype=float)
    if C_theta_x is not None:
        XC = X.T @ np.asarray(C_theta_x, dtype=float)
        P_mf = P_mf + XC + XC.T
    return np.asarray(R_enu_vf, dtype=float) @ X, P_mf


@dataclass(frozen=True, eq=False)
class ImuMount:
    """The calibrated mounting of results.json's ``imu`` section, with its cross-covariance to the
    joint covariance's parameters (the calibration part of C_θx)."""

    R_vf_mf: np.ndarray
    P_x_mf: np.ndarray  # rad², MF axes
    C_cal_x: np.ndarray | None  # (len(covariance.parameters), 3) Cov(c, δx); None: results.json holds none
    cross_source: str  # where C_cal_x comes from ("from …"), or "zero: …" and why

    def cross_covariance(self, calibration_jacobian) -> np.ndarray | None:
        """``C_θx = J Cov(c, δx)`` for θ's ``J = ∂θ/∂c`` (3 × len(covariance.parameters)); None without it."""
        if self.C_cal_x is None:
            return None
        return np.asarray(calibration_jacobian, dtype=float) @ self.C_cal_x


def _matrix(value, shape, path, key, what) -> np.ndarray:
    try:
        M = np.array(value, dtype=float)
    except (TypeError, ValueError):
        M = None
    if M is None or M.shape != shape or not np.all(np.isfinite(M)):
        raise ResultsError(f"{path}: key {key}: expected {what} ({shape[0]} × {shape[1]} finite numbers)")
    return M


def mount_from_results(res: dict, path="results.json") -> ImuMount | None:
    """The ImuMount of a results dict (results.json's content); None when it has no IMU block
    (``imu`` absent or null). A malformed block is a ResultsError naming the file and the key."""
    im = res.get("imu")
    if im is None:
        return None
    if not isinstance(im, dict):
        raise ResultsError(f"{path}: key 'imu': expected the IMU section fgcal calibrate writes, or null")
    X = _matrix(im.get("rotation_vf_mf"), (3, 3), path, "'imu'.rotation_vf_mf", "a rotation")
    if not np.allclose(X.T @ X, np.eye(3), atol=ORTHONORMAL_ATOL) or np.linalg.det(X) < 0:
        raise ResultsError(f"{path}: key 'imu'.rotation_vf_mf: expected an orthonormal rotation (det +1)")
    P_x = _matrix(im.get("rotation_covariance_rad2"), (3, 3), path, "'imu'.rotation_covariance_rad2",
                  "a covariance in rad²")
    names = list(res.get("covariance", {}).get("parameters", []))
    n = len(names)
    if all(p in names for p in IMU_JOINT_PARAMETERS):
        M = np.array(res["covariance"]["matrix"], dtype=float).reshape(n, n)
        C = M[:, [names.index(p) for p in IMU_JOINT_PARAMETERS]].copy()
        C[[names.index(p) for p in IMU_JOINT_PARAMETERS]] = 0.0  # Cov(δx, δx) is P_X, not a camera's part
        return ImuMount(X, P_x, C, "from the joint covariance's cameras × imu.rot block")
    for k, fam in enumerate(res.get("families") or []):
        pars = list(fam.get("parameters") or [])
        if fam.get("name") == "imu" and all(p in pars for p in IMU_FAMILY_PARAMETERS) and n:
            cross = _matrix(fam.get("cross_covariance"), (len(pars), n), path, f"'families'[{k}].cross_covariance",
                            "the imu family's parameters × the joint covariance's")
            return ImuMount(X, P_x, cross[[pars.index(p) for p in IMU_FAMILY_PARAMETERS]].T,
                            "from the imu family's cross-covariance with the cameras")
    return ImuMount(X, P_x, None, "zero: results.json holds no covariance between the "
                                  "cameras and R_vf_mf")
