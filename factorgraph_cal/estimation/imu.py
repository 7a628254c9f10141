"""The IMU alignment's gyro factors (method.md §10): the star sensor's attitudes R_enu_vf of two frames,
the Earth's rotation between them and the IMU's mounting R_vf_mf predict the rotation of MF in
inertial space that the gyros integrate:

    R_i_mf(t) = R_i_enu(t) R_enu_vf(t) R_vf_mf,
    ΔR_ab = R_i_mf(t_a)ᵀ R_i_mf(t_b) = Qᵀ R_aᵀ E_ab R_b Q,   E_ab = R_i_enu(t_a)ᵀ R_i_enu(t_b),

with Q = R_vf_mf and R_i_enu from ERFA (sky/earth_rotation.py: precession-nutation, ERA, polar motion,
the same chain as the astrometry).  The gyro samples (mean inertial rates in MF over each sample's interval) between
two consecutive calibrated frames are preintegrated once with GTSAM (``PreintegratedRotation``: the
increment ΔR̃ at zero bias and its bias Jacobian J, ``ΔR̃(b) ≈ ΔR̃ Exp(J b)``;
``PreintegratedAhrsMeasurements``: its covariance from the rate-noise density), and each interval is a
factor on A(a), A(b), Q and the constant gyro bias b:

    e = Log(ΔR̃(b)ᵀ Qᵀ R_aᵀ E_ab R_b Q)          (rad, 3)

Frames across a turn (lost to the stars) are linked by one factor over the whole turn.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr

gr.register_key("m", "mounting R_vf_mf of the IMU", 3, "IMU alignment")
gr.register_key("g", "gyro bias of the IMU (rad/s, MF)", 3, "IMU alignment")
MOUNT = gtsam.symbol_shorthand.M  # MOUNT(0): R_vf_mf
BIAS = gtsam.symbol_shorthand.G  # BIAS(0): the constant gyro bias


@dataclass(frozen=True)
class GyroIncrement:
    """The gyros between two calibrated frames (graph indices a < b, times in s on the frames' clock)."""

    a: int
    b: int
    t_a_s: float
    t_b_s: float
    delta_R: np.ndarray  # ΔR̃ at zero bias (MF_a → MF_b)
    J_bias: np.ndarray  # ∂ΔR̃/∂b: ΔR̃(b) ≈ ΔR̃ Exp(J b)
    covariance: np.ndarray  # of Log(ΔR̃), rad², from the rate-noise density
    E_ab: np.ndarray  # R_i_enu(t_a)ᵀ R_i_enu(t_b)


def preintegrate(t_imu_s: np.ndarray, omega_mf_rad_s: np.ndarray, t_frames_s: np.ndarray, frame_index,
                 R_i_enu_frames: np.ndarray, noise_density_rad_s_sqrt_hz: float) -> list[GyroIncrement]:
    """Preintegrate the gyros between consecutive frames (``t_frames_s`` ascending, ``frame_index`` their
    graph indices, ``R_i_enu_frames`` their R_i_enu). Sample k holds the mean rate over (t_{k−1}, t_k]; a
    frame time inside a sample's interval splits it (the rate is constant within). GTSAM takes the
    rate-noise density N: a piece of length Δt has the discrete rate covariance N²/Δt per axis."""
    t = np.asarray(t_imu_s, dtype=float)
    w = np.asarray(omega_mf_rad_s, dtype=float)
    params = gtsam.PreintegratedRotationParams()
    params.setGyroscopeCovariance(noise_density_rad_s_sqrt_hz ** 2 * np.eye(3))
    zero = np.zeros(3)
    out = []
    for j in range(len(t_frames_s) - 1):
        ta, tb = float(t_frames_s[j]), float(t_frames_s[j + 1])
        rot = gtsam.PreintegratedRotation(params)
        ahrs = gtsam.PreintegratedAhrsMeasurements(params, zero)
        k0 = int(np.searchsorted(t, ta, side="right"))  # the sample whose interval holds t_a
        k1 = min(int(np.searchsorted(t, tb, side="left")), len(t) - 1)  # the one whose interval holds t_b
        for k in range(max(k0, 1), k1 + 1):
            dt = min(t[k], tb) - max(t[k - 1], ta)
            if dt > 0:
                rot.integrateGyroMeasurement(w[k], zero, dt)
                ahrs.integrateMeasurement(w[k], dt)
        out.append(GyroIncrement(int(frame_index[j]), int(frame_index[j + 1]), ta, tb, rot.deltaRij().matrix(),
                                 np.asarray(rot.delRdelBiasOmega()), np.asarray(ahrs.preintMeasCov()),
                                 R_i_enu_frames[j].T @ R_i_enu_frames[j + 1]))
    return out


def gyro_error(inc: GyroIncrement, R_a, R_b, Q, bias, jacobians: bool = False):
    """``e = Log(ΔR̃(b)ᵀ Qᵀ R_aᵀ E R_b Q)`` (module docstring) and, if asked, its Jacobians for right
    perturbations of R_a, R_b, Q and for the bias: those of families.relative_rotation_error with
    R_a → Eᵀ R_a, and ``∂e/∂b = −J_l⁻¹(e) J_r(J b) J``."""
    Jb = inc.J_bias @ np.asarray(bias, dtype=float)
    D = inc.delta_R @ gtsam.Rot3.Expmap(Jb).matrix()
    e, J = fm.relative_rotation_error(D, inc.E_ab.T @ R_a, R_b, Q, jacobians=jacobians)
    if not jacobians:
        return e, None
    J_l_inv = fm.right_jacobian_inverse(-e)  # J_l⁻¹(θ) = J_r⁻¹(−θ)
    J_r_Jb = np.linalg.inv(fm.right_jacobian_inverse(Jb))
    return e, (*J, -J_l_inv @ J_r_Jb @ inc.J_bias)


class GyroFamily(gr.FactorFamily):
    """The IMU alignment's family: variables R_vf_mf (prior at the design value ``nominal`` with
    ``nominal_sigma_rad`` per axis) and the constant gyro bias (prior 0 ± ``bias_sigma_rad_s``); one gyro
    factor per GyroIncrement, with its own variance component (the gyros' noise scale, reported)."""

    name = "imu"
    own_noise = True

    def __init__(self, increments, nominal_R_vf_mf: np.ndarray, nominal_sigma_rad: float,
                 bias_sigma_rad_s: float):
        """``increments``: the GyroIncrements, or a function of the problem giving them (so that a
        calibration that leaves frames out links the frames it keeps)."""
        self._for_problem = increments if callable(increments) else None
        self._cache: dict = {}
        self.increments = [] if callable(increments) else list(increments)
        self.nominal = np.asarray(nominal_R_vf_mf, dtype=float)
        self.nominal_sigma_rad = float(nominal_sigma_rad)
        self.bias_sigma_rad_s = float(bias_sigma_rad_s)

    def variables(self, problem, options):
        return [gr.FamilyVariable(MOUNT(0), "R_vf_mf", gtsam.Rot3(self.nominal), (1.0, 1.0, 1.0),
                                  ("rot_x", "rot_y", "rot_z")),
                # a bias correction's effect on a direction over the longest increment, rad per rad/s
                gr.FamilyVariable(BIAS(0), "gyro_bias_rad_s", np.zeros(3), (self._longest_s(problem),) * 3,
                                  ("x", "y", "z"))]

    def increments_of(self, problem) -> list:
        if self._for_problem is None:
            return [inc for inc in self.increments if inc.a < problem.n_frames and inc.b < problem.n_frames]
        key = tuple(int(f) for f in problem.frame_numbers)
        if key not in self._cache:
            self._cache = {key: self._for_problem(problem)}
        return self._cache[key]

    def _longest_s(self, problem) -> float:
        return max((inc.t_b_s - inc.t_a_s for inc in self.increments_of(problem)), default=1.0)

    def factors(self, problem, options, sigma_scale=1.0):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorRot3(MOUNT(0), gtsam.Rot3(self.nominal),
                                    gtsam.noiseModel.Isotropic.Sigma(3, self.nominal_sigma_rad)))
        g.add(gtsam.PriorFactorVector(BIAS(0), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, max(self.bias_sigma_rad_s, 1e-15))))
        for inc in self.increments_of(problem):
            noise = gtsam.noiseModel.Gaussian.Covariance(inc.covariance * sigma_scale ** 2)
            g.add(_gyro_factor(inc, noise))
        return g


def _gyro_factor(inc: GyroIncrement, noise) -> gtsam.CustomFactor:
    ka, kb = gr.A(inc.a), gr.A(inc.b)

    def error(this, values, H):
        e, J = gyro_error(inc, values.atRot3(ka).matrix(), values.atRot3(kb).matrix(),
                          values.atRot3(MOUNT(0)).matrix(), values.atVector(BIAS(0)), jacobians=H is not None)
        if H is not None:
            H[0], H[1], H[2], H[3] = J
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector([ka, kb, MOUNT(0), BIAS(0)]), error)


WEAK_ARCSEC = 10.0  # default --imu-weak-arcsec: a direction of R_vf_mf with σ above this is named


def observability(P_rot_rad2: np.ndarray, R_vf_mf: np.ndarray, R_enu_vf_typical: np.ndarray,
                  weak_arcsec: float = WEAK_ARCSEC) -> dict:
    """The eigen-decomposition of R_vf_mf's covariance (right perturbation, MF axes): σ per principal
    axis (″), each axis in MF and VF, and the weak ones (σ > ``weak_arcsec``) with what would fix them:
    a turn about an axis leaves the mounting error along that axis unseen (the increment error is
    (I − Mᵀ) δq), so a weak axis that was vertical during the turns wants a turn about a horizontal
    axis, and a horizontal one a turn about the vertical or another horizontal axis.
    ``R_enu_vf_typical``: an attitude of the session (to say vertical or horizontal)."""
    w, V = np.linalg.eigh(0.5 * (P_rot_rad2 + P_rot_rad2.T))
    sig = np.sqrt(np.maximum(w, 0)) / (np.pi / 648000)
    axes = []
    for k in np.argsort(-sig):
        a_mf = V[:, k] / np.linalg.norm(V[:, k])
        a_vf = R_vf_mf @ a_mf
        up = float(abs((R_enu_vf_typical @ a_vf)[2]))
        axes.append({"sigma_arcsec": float(sig[k]), "axis_mf": a_mf.tolist(), "axis_vf": a_vf.tolist(),
                     "vertical_component": up,
                     "fix": "turn about a horizontal axis" if up > 0.7 else "turn about the vertical or "
                                                                              "another horizontal axis"})
    weak = [a for a in axes if a["sigma_arcsec"] > weak_arcsec]
    return {"axes": axes, "weak": weak, "weak_arcsec": float(weak_arcsec)}


def observability_warning(obs: dict) -> str | None:
    """The warning text for the weak directions of R_vf_mf (None when none is weak)."""
    if not obs["weak"]:
        return None
    parts = []
    for a in obs["weak"]:
        mf = ", ".join(f"{x:+.2f}" for x in a["axis_mf"])
        vf = ", ".join(f"{x:+.2f}" for x in a["axis_vf"])
        word = "unobservable" if a["sigma_arcsec"] > 100 * obs["weak_arcsec"] else "poorly observable"
        parts.append(f"R_vf_mf is {word} about the axis ({mf}) in MF = ({vf}) in VF: σ {a['sigma_arcsec']:.1f}″ "
                     f"(> {obs['weak_arcsec']:g}″); {a['fix']} would fix it")
    return "; ".join(parts)
