"""The IMU alignment's optional accelerometer factors (method.md §10, issue 19 Build 3): at rest the specific
force in MF is the reaction to gravity plus a constant bias b_a,

    f = Qᵀ R_aᵀ (0, 0, g) + b_a,        Q = R_vf_mf, R_a = R_enu_vf of the frame at the interval's start,

so the mean specific force f̃ over a static interval between two consecutive calibrated frames fixes MF's
tilt to ≈ b_a/g per position, and the rotations between positions separate b_a from the tilt.

The factor is GTSAM's attitude factor (``AttitudeFactorRot3``: nRef = up in ENU, bMeasured = the measured
up in MF) on ``R_enu_mf = R_a Q`` with the bias taken out of the measurement:

    d = (f̃ − b_a) / |f̃ − b_a|,    e = Bᵀ R_a Q d        (2, ≈ rad)

with B = the tangent basis of Unit3(0, 0, 1) in GTSAM (``[[0, −1], [1, 0], [0, 0]]``: e = (north, −east)
components of the measured up in ENU).  A direction error, not a 3-D one in m/s², because the magnitude
of f̃ would need the local gravity to better than the bias: gravity anomalies are 1e-4 … 1e-3 m/s²
(10 … 100 mGal), as large as a navigation-grade bias (50 µg = 4.9e-4 m/s²), and the normal gravity model
(simulation/imu.normal_gravity_m_s2, what the simulator puts in) knows nothing of them; b_a's component
along up is still observed, through the positions' different tilts.  Noise: the mean of white noise of density N
over Δt has N²/Δt per axis; its part across f̃, divided by |f̃|, is isotropic in the tangent plane:
σ = N / (√Δt |f̃|) rad per component.  The accelerometers have their own variance component.

Static intervals: both frames inside one of the gyros' static positions (analysis/imu_trajectory.py,
as ``fgcal info`` shows them; an interval across a turn has no factor), and the gyros' mean rate over the
interval no faster than the Earth's (``at_rest``: a position is static to 0.1 °/s, 1.2° over 12 s, far
too loose for the frame's attitude to hold over the interval).  The samples used are those whose own
interval lies in (t_a, t_b].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from factorgraph_cal.analysis.imu_trajectory import EARTH_RATE_RAD_S, analyze, static_threshold_rad_s
from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import imu
from factorgraph_cal.geometry.rotations import skew
from factorgraph_cal.io.imu import check_frames_inside, frame_times_s
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.simulation.imu import normal_gravity_m_s2

gr.register_key("b", "accelerometer bias of the IMU (m/s², MF)", 3, "IMU alignment")
ACCEL_BIAS = gtsam.symbol_shorthand.B  # ACCEL_BIAS(0): the constant accelerometer bias

#: GTSAM's tangent basis of Unit3(0, 0, 1) (``gtsam.Unit3([0, 0, 1]).basis()``): the error's axes in ENU
B_UP = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 0.0]])
#: |f̃| at rest may differ from the normal gravity by this fraction: far above gravity anomalies (≤ 3e-4 of g)
#: and a tactical-grade bias (1e-3 of g), far below acc columns in g instead of m/s² or a missing axis
GRAVITY_TOLERANCE = 0.02
REST_SIGMAS = 5.0  # at rest the mean gyro rate is within this many sigmas (bias, noise) of the Earth rate
MIN_BIAS_SIGMA_M_S2 = 1e-9  # a zero accel_bias_sigma_m_s2 holds the bias at 0; GTSAM needs a finite sigma
_EDGE_S = 1e-7  # sample and frame times agree to well below the microsecond they are written to


@dataclass(frozen=True)
class AccelInterval:
    """The accelerometers over a static interval between calibrated frames (graph indices a, b)."""

    a: int  # its attitude A(a) is the factor's
    b: int
    t_a_s: float
    t_b_s: float
    f_mf_m_s2: np.ndarray  # mean specific force over the samples used, in MF
    duration_s: float  # Σ Δt of the samples used
    sigma_rad: float  # per component of the direction error: N / (√Δt |f̃|)
    first_row: int  # the first and last sample used (0-based rows of imu.csv)
    last_row: int


def accel_configured(config) -> bool:
    """True when ``[imu]`` gives both accelerometer keys (the factors are on)."""
    return (config is not None and config.accel_noise_m_s2_sqrt_hz is not None
            and config.accel_bias_sigma_m_s2 is not None)


def _require_accel_keys(session) -> None:
    cfg = session.imu.config
    missing = [k for k in ("accel_noise_m_s2_sqrt_hz", "accel_bias_sigma_m_s2")
               if cfg is None or getattr(cfg, k) is None]
    if missing:
        raise SessionError(Path(session.path or ".") / "session.toml", f"key 'imu.{missing[0]}'",
                           "the accelerometer factors need both imu.accel_noise_m_s2_sqrt_hz and "
                           "imu.accel_bias_sigma_m_s2; expected a number")


def static_intervals(t_imu_s, acc_mf_m_s2, t_frames_s, frame_index, static_spans_s,
                     noise_density_m_s2_sqrt_hz: float) -> list[AccelInterval]:
    """Per pair of consecutive frames (``t_frames_s`` ascending, ``frame_index`` their graph indices) that lie
    in one static span ``(start_s, end_s)`` of ``static_spans_s``: the Δt-weighted mean of the samples k ≥ 1
    whose interval ``(t_{k−1}, t_k]`` lies in ``(t_a, t_b]``, ``f̃ = Σ Δt_k f_k / Δt``, and its noise."""
    t = np.asarray(t_imu_s, dtype=float)
    f = np.asarray(acc_mf_m_s2, dtype=float)
    spans = np.asarray(static_spans_s, dtype=float).reshape(-1, 2)
    tf = np.asarray(t_frames_s, dtype=float)
    out = []
    for j in range(len(tf) - 1):
        ta, tb = float(tf[j]), float(tf[j + 1])
        if not np.any((spans[:, 0] <= ta + _EDGE_S) & (tb <= spans[:, 1] + _EDGE_S)):
            continue
        k0 = max(int(np.searchsorted(t, ta - _EDGE_S, side="left")) + 1, 1)  # t_{k0−1} ≥ t_a
        k1 = int(np.searchsorted(t, tb + _EDGE_S, side="right")) - 1  # t_{k1} ≤ t_b
        if k1 < k0:
            continue
        dt = t[k0:k1 + 1] - t[k0 - 1:k1]
        T = float(dt.sum())
        fm = dt @ f[k0:k1 + 1] / T
        norm = float(np.linalg.norm(fm))
        sigma = noise_density_m_s2_sqrt_hz / (np.sqrt(T) * norm) if norm > 0 else np.inf
        out.append(AccelInterval(int(frame_index[j]), int(frame_index[j + 1]), ta, tb, fm, T, float(sigma), k0, k1))
    return out


def gyro_trajectory(session):
    """The gyros' positions and turns (analysis/imu_trajectory.analyze with the noise-aware threshold), as
    ``fgcal info`` finds them."""
    im = session.imu
    return analyze(im.t_s, im.gyro_rad_s, static_rate_rad_s=static_threshold_rad_s(im.config.gyro_noise_rad_s_sqrt_hz))


def static_spans_s(session, trajectory=None) -> np.ndarray:
    """``(P, 2)`` the gyros' static positions (start_s, end_s) on the IMU's time axis (``trajectory``:
    gyro_trajectory's, when already at hand)."""
    tr = trajectory if trajectory is not None else gyro_trajectory(session)
    return np.array([(p.start_s, p.end_s) for p in tr.positions], dtype=float).reshape(-1, 2)


def rest_rate_bound_rad_s(duration_s: float, bias_sigma_rad_s: float, noise_rad_s_sqrt_hz: float) -> float:
    """The largest mean gyro rate over ``duration_s`` at rest: ``ω_E + k √3 (σ_b + N/√Δt)``, k = REST_SIGMAS
    (the Earth rate in MF plus the bias and the rate noise's mean, per axis, over 3 axes). A motion φ over
    Δt shows above it when ``|ω_E + φ/Δt| − ω_E`` exceeds the margin: along the Earth's axis from
    ≈ 4″ over 12 s with a navigation-grade IMU, across it (excess ≈ (φ/Δt)² / 2ω_E) from ≈ 40″."""
    margin = REST_SIGMAS * np.sqrt(3.0) * (bias_sigma_rad_s + noise_rad_s_sqrt_hz / np.sqrt(duration_s))
    return EARTH_RATE_RAD_S + margin


def at_rest(session, iv: AccelInterval) -> bool:
    """Whether the gyros' mean rate over the interval's samples is within rest_rate_bound_rad_s."""
    im, cfg = session.imu, session.imu.config
    dt = im.t_s[iv.first_row:iv.last_row + 1] - im.t_s[iv.first_row - 1:iv.last_row]
    w = dt @ im.gyro_rad_s[iv.first_row:iv.last_row + 1] / dt.sum()
    return bool(np.linalg.norm(w) <= rest_rate_bound_rad_s(iv.duration_s, cfg.gyro_bias_sigma_rad_s,
                                                         cfg.gyro_noise_rad_s_sqrt_hz))


def accel_intervals(session, problem, spans_s: np.ndarray | None = None) -> list[AccelInterval]:
    """The static intervals between the problem's consecutive frames (in time order) from the session's
    imu.csv, those at_rest; ``spans_s``: static_spans_s(session), computed when not given.  A mean specific
    force whose magnitude is not the normal gravity at the site (``GRAVITY_TOLERANCE``) is a SessionError
    naming the file and row: the acc columns are not m/s², or the IMU was not at rest."""
    cfg = session.imu.config
    _require_accel_keys(session)
    t_all = frame_times_s(session)
    row_of = {int(fr): k for k, fr in enumerate(session.frames.frame.tolist())}
    rows = np.array([row_of[int(fr)] for fr in problem.frame_numbers], dtype=int)
    order = np.argsort(t_all[rows], kind="stable")
    spans = static_spans_s(session) if spans_s is None else spans_s
    out = [iv for iv in static_intervals(session.imu.t_s, session.imu.acc_m_s2, t_all[rows[order]], order, spans,
                                         cfg.accel_noise_m_s2_sqrt_hz) if at_rest(session, iv)]
    g = normal_gravity_m_s2(session.site.latitude_deg, session.site.height_m)
    for iv in out:
        norm = float(np.linalg.norm(iv.f_mf_m_s2))
        if abs(norm / g - 1.0) > GRAVITY_TOLERANCE:
            raise SessionError(session.imu.source or "imu.csv", session.imu.where(iv.first_row),
                               f"the mean specific force (acc_x/y/z_m_s2) at rest from here to frame "
                               f"{int(problem.frame_numbers[iv.b])} is {norm:.6g} m/s²; expected the normal gravity "
                               f"at the site, {g:.6g} m/s², within {100 * GRAVITY_TOLERANCE:g} % (units m/s²?)")
    return out


def accel_error(iv: AccelInterval, R_a, Q, bias, jacobians: bool = False):
    """``e = Bᵀ R_a Q d``, ``d = (f̃ − b_a)/|f̃ − b_a|`` (module docstring) and, if asked, its Jacobians for
    right perturbations of R_a and Q and for b_a:
    ``∂e/∂a = −Bᵀ R_a [Q d]×``, ``∂e/∂q = −Bᵀ R_a Q [d]×``, ``∂e/∂b = −Bᵀ R_a Q (I − d dᵀ) / |f̃ − b_a|``."""
    R_a, Q = np.asarray(R_a, dtype=float), np.asarray(Q, dtype=float)
    u = iv.f_mf_m_s2 - np.asarray(bias, dtype=float)
    norm = float(np.linalg.norm(u))
    d = u / norm
    R_enu_mf = R_a @ Q
    e = B_UP.T @ (R_enu_mf @ d)
    if not jacobians:
        return e, None
    return e, (-B_UP.T @ R_a @ skew(Q @ d), -B_UP.T @ R_enu_mf @ skew(d),
               -B_UP.T @ R_enu_mf @ (np.eye(3) - np.outer(d, d)) / norm)


class AccelFamily(fm.RobustRows, gr.FactorFamily):
    """The accelerometer factors of the IMU alignment: variable the constant bias b_a (prior 0 ±
    ``bias_sigma_m_s2`` per axis); one factor per AccelInterval on A(a), the mounting imu.MOUNT(0) and b_a,
    with its own variance component and the stars' robust loss (families.RobustRows).  Always used together with imu.GyroFamily, which declares (and puts a
    prior on) MOUNT(0): this family does not declare it, so that the mounting is counted once."""

    name = "imu accel"
    own_noise = True

    def __init__(self, intervals, bias_sigma_m_s2: float, gravity_m_s2: float = 9.80665):
        """``intervals``: the AccelIntervals, or a function of the problem giving them (so that a
        calibration that leaves frames out uses the frames it keeps); ``gravity_m_s2`` only scales a bias
        correction into a direction for the convergence test."""
        self._rows = fm.PerProblem(intervals)
        self.bias_sigma_m_s2 = float(bias_sigma_m_s2)
        self.gravity_m_s2 = float(gravity_m_s2)
        self._batch_for: tuple = (None, None)  # (the intervals, their _accel_batch)

    def variables(self, problem, options):
        # a bias correction of 1 m/s² turns the measured up by 1/g rad
        return [gr.FamilyVariable(ACCEL_BIAS(0), "accel_bias_m_s2", np.zeros(3), (1.0 / self.gravity_m_s2,) * 3,
                                  ("x", "y", "z"))]

    def intervals_of(self, problem) -> list:
        return self._rows.of(problem)

    def factors(self, problem, options, sigma_scale=1.0):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorVector(ACCEL_BIAS(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
            3, max(self.bias_sigma_m_s2, MIN_BIAS_SIGMA_M_S2))))
        self.add_rows(g, problem, sigma_scale)
        return g

    def batch(self, problem) -> "fm.BatchedFactors | None":
        """The accelerometer factors of the problem's intervals (made once for them)."""
        ivs = self.intervals_of(problem)
        if not ivs:
            return None
        key = (id(ivs), len(ivs))
        if self._batch_for[0] != key:
            self._batch_for = (key, _accel_batch(ivs))
        return self._batch_for[1]


def accel_errors(f_mf_m_s2: np.ndarray, R_a: np.ndarray, Q, bias, jacobians: bool = False):
    """accel_error for N intervals at once: ``f_mf_m_s2`` (N, 3), ``R_a`` (N, 3, 3); e (N, 2) and, if asked,
    the Jacobians (N, 2, 3) for R_a, Q and b_a."""
    u = np.asarray(f_mf_m_s2, dtype=float) - np.asarray(bias, dtype=float)
    norm = np.linalg.norm(u, axis=1)
    d = u / norm[:, None]
    R_enu_mf = R_a @ Q
    Bt = B_UP.T
    e = np.einsum("ij,njk,nk->ni", Bt, R_enu_mf, d)
    if not jacobians:
        return e, None
    BR = Bt @ R_enu_mf  # (N, 2, 3)
    proj = (np.eye(3) - d[:, :, None] * d[:, None, :]) / norm[:, None, None]
    return e, [-(Bt @ R_a) @ skew(d @ Q.T), -BR @ skew(d), -BR @ proj]


def _accel_batch(ivs) -> "fm.BatchedFactors":
    """The accelerometer factors on A(a), MOUNT, ACCEL_BIAS evaluated together (accel_errors)."""
    f = np.array([iv.f_mf_m_s2 for iv in ivs], dtype=float)
    a = [gr.A(iv.a) for iv in ivs]

    def evaluate(x, jacobians):
        return accel_errors(f, np.array([x[k] for k in a]), x[imu.MOUNT(0)], x[ACCEL_BIAS(0)], jacobians)

    return fm.BatchedFactors([[k, imu.MOUNT(0), ACCEL_BIAS(0)] for k in a], set(a) | {imu.MOUNT(0)}, evaluate,
                             np.array([iv.sigma_rad ** 2 * np.eye(2) for iv in ivs]))


def accel_family(session, trajectory=None) -> AccelFamily:
    """The session's accelerometer factors as an AccelFamily (to go with imu_calibration.gyro_family):
    the static positions found once (``trajectory``: gyro_trajectory's, when at hand), the intervals for
    the frames of the problem it is used with."""
    check_frames_inside(session)
    _require_accel_keys(session)
    spans = static_spans_s(session, trajectory)
    judged: list = []

    def intervals(problem):
        out = accel_intervals(session, problem, spans)
        if not judged:  # the whole night's problem first: the accelerometers' up against the stars' attitudes
            judged.append(True)
            from factorgraph_cal.estimation import imu_plausibility as pl

            t_all = frame_times_s(session)
            row_of = {int(fr): k for k, fr in enumerate(session.frames.frame.tolist())}
            t = t_all[[row_of[int(fr)] for fr in problem.frame_numbers]]
            pl.judge_accelerometers(session, pl.star_frames_of_problem(session, problem, t),
                                    [(problem.frame_numbers[iv.a], iv) for iv in out])
        return out

    return AccelFamily(intervals,
                       session.imu.config.accel_bias_sigma_m_s2,
                       normal_gravity_m_s2(session.site.latitude_deg, session.site.height_m))


def accel_results(fam_result) -> dict:
    """results.json's accelerometer keys (for the ``imu`` section) from the family's FamilyResult
    (calibrate.FamilyResult): the bias, its sigma (the covariance scaled by the variance factor) and the
    accelerometers' variance factor (their noise scale²)."""
    values = {name: v for name, v, _ in fam_result.variables}
    P = np.asarray(fam_result.covariance, dtype=float)
    return {"accel_bias_m_s2": np.asarray(values["accel_bias_m_s2"], dtype=float).tolist(),
            "accel_bias_sigma_m_s2": np.sqrt(np.maximum(np.diag(P)[:3], 0)).tolist(),
            "accel_variance_factor": float(fam_result.noise_scale) ** 2,
            "n_accel_intervals": int((fam_result.n_residuals - 3) // 2)}
