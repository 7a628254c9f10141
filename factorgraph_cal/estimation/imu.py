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

from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry import rotations
from factorgraph_cal.geometry.rotations import skew

gr.register_key("m", "mounting R_vf_mf of the IMU", 3, "IMU alignment")
gr.register_key("g", "gyro bias of the IMU (rad/s, MF)", 3, "IMU alignment")
gr.register_key("s", "gyro scale errors of the IMU (dimensionless, MF axes)", 3, "IMU alignment")
gr.register_key("d", "clock offset of the IMU beyond [imu] time_offset_s (s)", 1, "IMU alignment")
MOUNT = gtsam.symbol_shorthand.M  # MOUNT(0): R_vf_mf
BIAS = gtsam.symbol_shorthand.G  # BIAS(0): the constant gyro bias
SCALE = gtsam.symbol_shorthand.S  # SCALE(0): the gyros' residual scale errors
OFFSET = gtsam.symbol_shorthand.D  # OFFSET(0): the clock offset (IMU − frames) beyond the stated one


@dataclass(frozen=True)
class GyroIncrement:
    """The gyros between two calibrated frames (graph indices a < b, times in s on the IMU's clock)."""

    a: int
    b: int
    t_a_s: float
    t_b_s: float
    delta_R: np.ndarray  # ΔR̃ at zero bias (MF_a → MF_b)
    J_bias: np.ndarray  # ∂ΔR̃/∂b: ΔR̃(b) ≈ ΔR̃ Exp(J b)
    covariance: np.ndarray  # of Log(ΔR̃), rad², from the rate-noise density
    E_ab: np.ndarray  # R_i_enu(t_a)ᵀ R_i_enu(t_b)
    J_scale: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # ∂ΔR̃/∂s (s: scale errors, 1)
    omega_a: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the rate at t_a (rad/s, MF)
    omega_b: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the rate at t_b


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products of (..., 4) quaternions (w, x, y, z)."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def _quaternion_of_rotvec(theta: np.ndarray) -> np.ndarray:
    """Exp(θ) as unit quaternions (w, x, y, z): ``(cos(|θ|/2), sin(|θ|/2) θ/|θ|)``; stacks (N, 3)."""
    th = np.linalg.norm(theta, axis=1)
    half = 0.5 * th
    small = th < 1e-8
    k = np.where(small, 0.5 - th * th / 48.0, np.sin(half) / np.where(small, 1.0, th))  # sin(θ/2)/θ
    return np.column_stack([np.cos(half), k[:, None] * theta])


def _prefix_product(q: np.ndarray) -> np.ndarray:
    """C_k = q_0 q_1 … q_k for (N, 4) quaternions: in blocks of ≈ √N, a sequential product along the
    blocks (vectorized across them), then each block's carry — O(N) work in O(√N) numpy steps."""
    n = len(q)
    B = max(1, int(np.ceil(np.sqrt(n))))
    nb = -(-n // B)
    blocks = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (nb * B, 1))
    blocks[:n] = q
    blocks = blocks.reshape(nb, B, 4)
    for i in range(1, B):
        blocks[:, i] = _quat_mul(blocks[:, i - 1], blocks[:, i])
    carry = np.empty((nb, 4))
    carry[0] = (1.0, 0.0, 0.0, 0.0)
    for k in range(1, nb):
        carry[k] = _quat_mul(carry[k - 1], blocks[k - 1, -1])
    return _quat_mul(carry[:, None, :], blocks).reshape(nb * B, 4)[:n]


def right_jacobian(theta: np.ndarray) -> np.ndarray:
    """``J_r(θ) = I − (1 − cos θ)/θ² [θ×] + (θ − sin θ)/θ³ [θ×]²`` (SO(3)); stacks (..., 3). Written with
    ``[θ×]² = θθᵀ − θ² I`` entry by entry (the preintegration takes it for every sample of a night)."""
    theta = np.asarray(theta, dtype=float)
    th2 = np.sum(theta * theta, axis=-1)
    th = np.sqrt(th2)
    small = th2 < 1e-12
    safe = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / safe ** 2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (safe - np.sin(safe)) / safe ** 3)
    x, y, z = theta[..., 0], theta[..., 1], theta[..., 2]
    J = b[..., None, None] * theta[..., :, None] * theta[..., None, :]
    d = 1.0 - b * th2
    for i in range(3):
        J[..., i, i] += d
    J[..., 0, 1] += a * z
    J[..., 1, 0] -= a * z
    J[..., 0, 2] -= a * y
    J[..., 2, 0] += a * y
    J[..., 1, 2] += a * x
    J[..., 2, 1] -= a * x
    return J


def right_jacobian_inverse(theta: np.ndarray) -> np.ndarray:
    """``J_r⁻¹(θ) = I + ½[θ×] + (1/θ² − (1 + cos θ)/(2θ sin θ)) [θ×]²``; stacks (..., 3)."""
    theta = np.asarray(theta, dtype=float)
    th2 = np.sum(theta * theta, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th2 < 1e-12
    safe = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0, 1.0 / safe ** 2 - (1 + np.cos(safe)) / (2 * safe * np.sin(safe)))
    W = skew(theta)
    return np.eye(3) + 0.5 * W + c * (W @ W)


def _pieces(t: np.ndarray, w: np.ndarray, t_frames: np.ndarray):
    """The samples between the first and last frame cut at the frame times: (ω, Δt, interval) per piece,
    in time order (sample k holds the mean rate over (t_{k−1}, t_k])."""
    lo, hi = t_frames[0], t_frames[-1]
    u = np.unique(np.concatenate([t[(t > lo) & (t < hi)], t_frames]))
    dt = np.diff(u)
    k = np.minimum(np.searchsorted(t, u[1:], side="left"), len(t) - 1)
    j = np.searchsorted(t_frames, u[1:], side="left") - 1
    keep = dt > 0
    return w[k[keep]], dt[keep], j[keep]


def prefix_increments(t_imu_s, omega_mf_rad_s, t_frames_s):
    """The preintegration of :func:`preintegrate` vectorized over the night (the same equations as GTSAM's
    PreintegratedRotation): with C_k the prefix product of the pieces' Exp(ω̃_k Δt_k) (one scan over the
    night, ΔR_{k+1→b} = C_kᵀ C_b), per interval (a, b]

        ΔR̃ = C_aᵀ C_b,
        J_b = −Σ_k ΔR_{k+1→b}ᵀ J_r(ω̃_k Δt_k) Δt_k = −C_bᵀ Σ_k C_k J_r Δt_k,
        J_s = −C_bᵀ Σ_k C_k J_r Δt_k diag(ω̃_k)                  (ω = ω̃ − b − s ⊙ ω̃, first order),

    J_b being GTSAM's ``delRdelBiasOmega`` and J_s the scale errors' (no counterpart in GTSAM); both
    tested against GTSAM and numerical derivatives.  Returns (ΔR̃, J_b, J_s), each (F − 1, 3, 3)."""
    t, w, tf = (np.asarray(x, dtype=float) for x in (t_imu_s, omega_mf_rad_s, t_frames_s))
    om, dt, j = _pieces(t, w, tf)
    n = len(tf) - 1
    first = np.searchsorted(j, np.arange(n), side="left")  # every interval has a piece: frame times ascend
    ends = np.append(first[1:], len(j))
    dR, J_b, J_s = np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3))
    a = 0
    while a < n:  # runs of whole intervals of ≤ PREINTEGRATION_CHUNK pieces: memory bounded over a night
        b = max(a + 1, int(np.searchsorted(ends, first[a] + PREINTEGRATION_CHUNK, side="right")))
        b = min(b, n)
        p0, p1 = first[a], ends[b - 1]
        # C within the run: an interval's ΔR̃, J_b, J_s are products C_aᵀ C_k, so where C starts cancels
        dR[a:b], J_b[a:b], J_s[a:b] = _run_increments(om[p0:p1], dt[p0:p1], first[a:b] - p0)
        a = b
    return dR, J_b, J_s


PREINTEGRATION_CHUNK = 250_000  # pieces per run of prefix_increments (≈ 100 MB of 3 × 3 stacks)


def _run_increments(om: np.ndarray, dt: np.ndarray, first: np.ndarray):
    """prefix_increments over consecutive intervals whose pieces are ``om``, ``dt`` (interval k's from
    ``first[k]``), C the prefix product from the run's first piece."""
    theta = om * dt[:, None]
    C = rotations.matrix_from_quaternion_wxyz(_prefix_product(_quaternion_of_rotvec(theta)))
    last = np.append(first[1:], len(dt)) - 1  # each interval's last piece
    C_b = C[last]
    C_a = np.concatenate([np.eye(3)[None], C_b[:-1]])  # C before each interval's first piece
    Ct_b = np.swapaxes(C_b, -1, -2)
    T_b = C @ right_jacobian(theta) * dt[:, None, None]
    out = [np.swapaxes(C_a, -1, -2) @ C_b]
    for T in (T_b, T_b * om[:, None, :]):  # … diag(ω̃_k) scales the columns
        out.append(-Ct_b @ np.add.reduceat(T, first, axis=0))
    return out[0], out[1], out[2]


def preintegrate(t_imu_s: np.ndarray, omega_mf_rad_s: np.ndarray, t_frames_s: np.ndarray, frame_index,
                 R_i_enu_frames: np.ndarray, noise_density_rad_s_sqrt_hz: float,
                 engine: str = "numpy") -> list[GyroIncrement]:
    """Preintegrate the gyros between consecutive frames (``t_frames_s`` ascending on the IMU's clock,
    ``frame_index`` their graph indices, ``R_i_enu_frames`` their R_i_enu). Sample k holds the mean rate
    over (t_{k−1}, t_k]; a frame time inside a sample's interval splits it (the rate is constant within).
    ``engine`` "gtsam": GTSAM's PreintegratedRotation gives ΔR̃ and J_b, PreintegratedAhrsMeasurements
    the covariance from the rate-noise density N (Σ ← F Σ Fᵀ + N² Δt I per piece, F orthogonal: N² (t_b −
    t_a) I); "numpy" (default): prefix_increments, the same numbers (tested to 1e-12) without a Python
    loop over the samples.  J_s from prefix_increments; the rates at the frames are the samples' holding them."""
    t = np.asarray(t_imu_s, dtype=float)
    w = np.asarray(omega_mf_rad_s, dtype=float)
    tf = np.asarray(t_frames_s, dtype=float)
    if len(tf) < 2:
        return []
    dR, J_b, J_s = prefix_increments(t, w, tf)
    k_at = np.minimum(np.searchsorted(t, tf, side="left"), len(t) - 1)  # the sample holding each frame time
    N2 = noise_density_rad_s_sqrt_hz ** 2
    cov = [N2 * (tf[j + 1] - tf[j]) * np.eye(3) for j in range(len(tf) - 1)]
    if engine == "gtsam":
        dR, J_b, cov = _gtsam_preintegration(t, w, tf, N2)
    elif engine != "numpy":
        raise ValueError(f"preintegration engine {engine!r}: expected 'numpy' or 'gtsam'")
    return [GyroIncrement(int(frame_index[j]), int(frame_index[j + 1]), float(tf[j]), float(tf[j + 1]), dR[j],
                          J_b[j], cov[j], R_i_enu_frames[j].T @ R_i_enu_frames[j + 1], J_s[j], w[k_at[j]].copy(),
                          w[k_at[j + 1]].copy()) for j in range(len(tf) - 1)]


def _gtsam_preintegration(t, w, tf, N2):
    """ΔR̃, J_b (PreintegratedRotation) and the covariance (PreintegratedAhrsMeasurements) per interval."""
    params = gtsam.PreintegratedRotationParams()
    params.setGyroscopeCovariance(N2 * np.eye(3))
    zero = np.zeros(3)
    dR, J_b, cov = [], [], []
    for j in range(len(tf) - 1):
        ta, tb = float(tf[j]), float(tf[j + 1])
        rot = gtsam.PreintegratedRotation(params)
        ahrs = gtsam.PreintegratedAhrsMeasurements(params, zero)
        k0 = int(np.searchsorted(t, ta, side="right"))  # the sample whose interval holds t_a
        k1 = min(int(np.searchsorted(t, tb, side="left")), len(t) - 1)  # the one whose interval holds t_b
        for k in range(max(k0, 1), k1 + 1):
            dt = min(t[k], tb) - max(t[k - 1], ta)
            if dt > 0:
                rot.integrateGyroMeasurement(w[k], zero, dt)
                ahrs.integrateMeasurement(w[k], dt)
        dR.append(rot.deltaRij().matrix())
        J_b.append(np.asarray(rot.delRdelBiasOmega()))
        cov.append(np.asarray(ahrs.preintMeasCov()))
    return dR, J_b, cov


@dataclass
class GyroStack:
    """GyroIncrements stacked for the vectorized error (gyro_errors)."""

    delta_R: np.ndarray
    J_bias: np.ndarray
    J_scale: np.ndarray
    E_ab: np.ndarray
    omega_a: np.ndarray
    omega_b: np.ndarray

    @classmethod
    def of(cls, increments) -> "GyroStack":
        return cls(*(np.array([getattr(inc, f) for inc in increments], dtype=float).reshape((len(increments),) + sh)
                     for f, sh in (("delta_R", (3, 3)), ("J_bias", (3, 3)), ("J_scale", (3, 3)), ("E_ab", (3, 3)),
                                   ("omega_a", (3,)), ("omega_b", (3,)))))


def gyro_errors(st: GyroStack, R_a, R_b, Q, bias, scale=None, dt_s: float = 0.0, jacobians: bool = False):
    """``e = Log(D ᵀ Qᵀ R_aᵀ E R_b Q)`` per increment (rad, (N, 3)) with the corrected increment

        D = Exp(−ω_a δt) ΔR̃ Exp(J_b b + J_s s) Exp(ω_b δt)

    (bias b — one, or one per increment (N, 3) — scale errors s, clock offset δt beyond the one the
    preintegration applied: the increment over
    [t_a + δt, t_b + δt] to first order).  With right perturbations of R_a, R_b, Q (families.
    relative_rotation_error with R_a → Eᵀ R_a) and u, the right perturbation of D, ``∂e/∂u = −J_l⁻¹(e)``:
    u = Yᵀ J_r(φ) (J_b δb + J_s δs) + (ω_b − Dᵀ ω_a) δ(δt), Y = Exp(ω_b δt), φ = J_b b + J_s s.
    Returns e and, if asked, (J_a, J_b, J_Q, J_bias, J_scale, J_dt), each (N, 3, ·)."""
    b = np.broadcast_to(np.asarray(bias, dtype=float), st.omega_a.shape)  # one bias, or one per increment
    s = np.zeros(3) if scale is None else np.asarray(scale, dtype=float)
    phi = np.einsum("nij,nj->ni", st.J_bias, b) + st.J_scale @ s
    Y = rotations.exp_so3(st.omega_b * dt_s)
    D = rotations.exp_so3(-st.omega_a * dt_s) @ st.delta_R @ rotations.exp_so3(phi) @ Y
    Qt = Q.T
    M = Qt @ np.swapaxes(R_a, -1, -2) @ st.E_ab @ R_b @ Q
    e = rotations.log_so3(np.swapaxes(D, -1, -2) @ M)
    if not jacobians:
        return e, None
    Jri = right_jacobian_inverse(e)
    minus_Jli = -np.swapaxes(Jri, -1, -2)  # −J_l⁻¹(e) = −J_r⁻¹(e)ᵀ
    Mt = np.swapaxes(M, -1, -2)
    to_u = np.swapaxes(Y, -1, -2) @ right_jacobian(phi)
    J_dt = minus_Jli @ (st.omega_b - np.einsum("nji,nj->ni", D, st.omega_a))[..., None]
    return e, (-Jri @ Mt @ Qt, Jri @ Qt, Jri @ (np.eye(3) - Mt), minus_Jli @ to_u @ st.J_bias,
               minus_Jli @ to_u @ st.J_scale, J_dt)


def gyro_error(inc: GyroIncrement, R_a, R_b, Q, bias, jacobians: bool = False, scale=None, dt_s: float = 0.0):
    """gyro_errors for one increment: e (3,) and, if asked, (J_a, J_b, J_Q, J_bias, J_scale, J_dt)."""
    e, J = gyro_errors(GyroStack.of([inc]), np.asarray(R_a)[None], np.asarray(R_b)[None], np.asarray(Q), bias,
                       scale, dt_s, jacobians)
    return e[0], (None if J is None else tuple(x[0] for x in J))


class GyroFamily(fm.RobustRows, gr.FactorFamily):
    """The IMU alignment's family: variables R_vf_mf (prior at the design value ``nominal`` with
    ``nominal_sigma_rad`` per axis), the constant gyro bias (prior 0 ± ``bias_sigma_rad_s``), when
    ``scale_sigma`` > 0 the gyros' scale errors (diagonal, prior 0 ± it, dimensionless) and when
    ``time_offset_sigma_s`` > 0 the clock offset beyond [imu]'s time_offset_s; one gyro factor per
    GyroIncrement, with its own variance component (the gyros' noise scale, reported) and the stars'
    robust loss (families.RobustRows: a glitch in the gyros is down-weighted).  With
    ``bias_instability_rad_s`` q > 0 the bias is a random walk: one bias per increment (BIAS(j), at its
    first frame), consecutive ones linked by ``b_{j+1} − b_j ~ N(0, q² (t_{j+1} − t_j) I)`` (a process
    model: not scaled by the gyros' variance component)."""

    name = "imu"
    own_noise = True

    def __init__(self, increments, nominal_R_vf_mf: np.ndarray, nominal_sigma_rad: float,
                 bias_sigma_rad_s: float, scale_sigma: float = 0.0, time_offset_sigma_s: float = 0.0,
                 bias_instability_rad_s: float = 0.0):
        """``increments``: the GyroIncrements, or a function of the problem giving them (so that a
        calibration that leaves frames out links the frames it keeps)."""
        self._rows = fm.PerProblem(increments)
        self.nominal = np.asarray(nominal_R_vf_mf, dtype=float)
        self.nominal_sigma_rad = float(nominal_sigma_rad)
        self.bias_sigma_rad_s = float(bias_sigma_rad_s)
        self.scale_sigma = float(scale_sigma)
        self.time_offset_sigma_s = float(time_offset_sigma_s)
        self.bias_instability_rad_s = float(bias_instability_rad_s)
        self._variables_for: tuple = (None, None)  # (the increments they were made for, the variables)
        self._batch_for: tuple = (None, None)  # (the increments, their gyro_batch)

    def variables(self, problem, options):
        incs = self.increments_of(problem)
        key = (id(incs), len(incs))
        if self._variables_for[0] != key:
            self._variables_for = (key, self._variables(incs))
        return self._variables_for[1]

    def _variables(self, incs) -> list:
        longest = max((inc.t_b_s - inc.t_a_s for inc in incs), default=1.0)
        out = [gr.FamilyVariable(MOUNT(0), "R_vf_mf", gtsam.Rot3(self.nominal), (1.0, 1.0, 1.0),
                                 ("rot_x", "rot_y", "rot_z")),
               # a bias correction's effect on a direction over the longest increment, rad per rad/s
               gr.FamilyVariable(BIAS(0), "gyro_bias_rad_s", np.zeros(3), (longest,) * 3, ("x", "y", "z"))]
        if self.scale_sigma > 0:  # a scale error's effect: the largest angle turned about an axis
            turned = max((float(np.max(np.abs(rotations.log_so3(inc.delta_R)))) for inc in incs), default=1.0)
            out.append(gr.FamilyVariable(SCALE(0), "gyro_scale", np.zeros(3), (turned,) * 3, ("x", "y", "z")))
        if self.time_offset_sigma_s > 0:  # a clock offset's effect: the largest rate at a frame
            rate = max((float(np.linalg.norm(inc.omega_b - inc.omega_a)) for inc in incs), default=1.0)
            out.append(gr.FamilyVariable(OFFSET(0), "time_offset_s", np.zeros(1), (max(rate, 1e-6),), ("s",)))
        if self.walks:  # the walk's biases after the first, at the start of each later increment
            out += [gr.FamilyVariable(BIAS(j), f"gyro_bias_rad_s_{j}", np.zeros(3), (longest,) * 3, ("x", "y", "z"))
                    for j in range(1, len(incs))]
        return out

    @property
    def walks(self) -> bool:
        return self.bias_instability_rad_s > 0

    def batch(self, problem) -> fm.BatchedFactors | None:
        """The gyro factors of the problem's increments (made once for them)."""
        incs = self.increments_of(problem)
        if not incs:
            return None
        key = (id(incs), len(incs))
        if self._batch_for[0] != key:
            self._batch_for = (key, gyro_batch(incs, self.scale_sigma > 0, self.time_offset_sigma_s > 0, self.walks))
        return self._batch_for[1]

    def increments_of(self, problem) -> list:
        return self._rows.of(problem)

    def factors(self, problem, options, sigma_scale=1.0):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorRot3(MOUNT(0), gtsam.Rot3(self.nominal),
                                    gtsam.noiseModel.Isotropic.Sigma(3, self.nominal_sigma_rad)))
        g.add(gtsam.PriorFactorVector(BIAS(0), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, max(self.bias_sigma_rad_s, 1e-15))))
        if self.scale_sigma > 0:
            g.add(gtsam.PriorFactorVector(SCALE(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, self.scale_sigma)))
        if self.time_offset_sigma_s > 0:
            g.add(gtsam.PriorFactorVector(OFFSET(0), np.zeros(1),
                                          gtsam.noiseModel.Isotropic.Sigma(1, self.time_offset_sigma_s)))
        incs = self.increments_of(problem)
        if self.walks:
            for j in range(len(incs) - 1):
                q = self.bias_instability_rad_s * np.sqrt(incs[j + 1].t_a_s - incs[j].t_a_s)
                g.add(gtsam.BetweenFactorVector(BIAS(j), BIAS(j + 1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, q)))
        self.add_rows(g, problem, sigma_scale)
        return g


def gyro_batch(increments, with_scale: bool, with_offset: bool, walk: bool = False) -> fm.BatchedFactors:
    """The gyro factors on A(a), A(b), MOUNT, BIAS(0) (BIAS(j) for increment j when the bias ``walk``s)
    [, SCALE] [, OFFSET], evaluated together (gyro_errors)."""
    st = GyroStack.of(increments)
    a = np.array([inc.a for inc in increments], dtype=int)
    b = np.array([inc.b for inc in increments], dtype=int)
    extra = [SCALE(0)] * with_scale + [OFFSET(0)] * with_offset
    bias_keys = [BIAS(j) if walk else BIAS(0) for j in range(len(increments))]

    def evaluate(x, jacobians):
        R_a = np.array([x[gr.A(int(n))] for n in a])
        R_b = np.array([x[gr.A(int(n))] for n in b])
        s = x[SCALE(0)] if with_scale else None
        dt = float(x[OFFSET(0)][0]) if with_offset else 0.0
        bias = np.array([x[k] for k in bias_keys]) if walk else x[BIAS(0)]
        e, J = gyro_errors(st, R_a, R_b, x[MOUNT(0)], bias, s, dt, jacobians)
        if J is None:
            return e, None
        return e, list(J[:4]) + [J[4]] * with_scale + [J[5]] * with_offset

    rows = [[gr.A(int(i)), gr.A(int(j)), MOUNT(0), bias_keys[r]] + extra for r, (i, j) in enumerate(zip(a, b))]
    return fm.BatchedFactors(rows, {gr.A(int(n)) for n in np.union1d(a, b)} | {MOUNT(0)}, evaluate,
                             np.array([inc.covariance for inc in increments]))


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
    sig = np.sqrt(np.maximum(w, 0)) / ARCSEC_RAD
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
        given = " given the cameras" if obs.get("basis", "marginal") != "marginal" else ""
        parts.append(f"R_vf_mf is {word} about the axis ({mf}) in MF = ({vf}) in VF: σ{given} {a['sigma_arcsec']:.1f}″ "
                     f"(> {obs['weak_arcsec']:g}″); {a['fix']} would fix it")
    return "; ".join(parts)
