"""The IMU's plausibility (issue 30; method.md §10, *Plausibility*): the IMU's data judged against the stars
before the alignment trusts them, and the alignment's numbers judged against their priors after it — in
both modes, so that a calibration that is wrong never looks right.

**Before the solve.**  The stars give the attitudes R_n = R_enu_vf(t_n) of the calibrated frames (the joint
mode: the reference camera's stars by Wahba with its prior intrinsics, VF being that camera's frame; the
two-stage mode: stage 1's frames), each with a covariance P_n.  Between consecutive frames the stars'
rotation in VF and the gyros' preintegrated one in MF (estimation/imu.py, at zero bias) are, for the true
Q = R_vf_mf,

    r_s = Log(R_aᵀ E_ab R_b)  (VF, rad),    r_g = Log(ΔR̃)  (MF, rad),    r_g = Qᵀ r_s + ε

(``Log(Qᵀ M Q) = Qᵀ Log(M)``; ε the bias, scale error and noise).  Hence:

* the **angle ratio** ``k = median |r_g| / |r_s|`` over the turns (over all increments on a night without
  one) does not depend on Q: 1 for rates in rad/s, 57.3 in deg/s, 0 for gyros that read 0 — outside
  ``1 ± ANGLE_RATIO_TOLERANCE`` it is an error naming the likely unit;
* each candidate P — the nominal Q, the best rotation P₊ and the best improper orthogonal matrix P₋ (a
  mirrored axis set: a negated axis, all three negated, two axes swapped), both by Kabsch on the
  rotation vectors with weights 1/σ² — leaves each increment the misfit ``d = |r_g − P r_s|``, which must
  stay within ``τ = TOL_ANGLE_RAD + TOL_FRACTION |r_s| + 5 σ``, ``σ² = tr(P_a + P_b)/3 + N² Δt + (σ_b Δt)²``
  (and ``+ 5 σ_nominal |r_s|`` for the nominal, whose error the prior allows); an increment beyond τ is
  *gross*.  The nominal fits → the data are plausible, but a gross increment (a spike, a gap) is an
  error naming it, the sample or the gap; P₊ fits but not the nominal → the nominal R_vf_mf (or the gyro
  axes, when P₊ is the nominal with the MF axes permuted or two negated) is wrong; only P₋ fits → the
  gyro axes are mirrored; nothing fits → the gyros do not measure this night's rotations.
* the accelerometers (when configured): at rest ``R_a Q f̃/|f̃|`` is the up of ENU; a mean angle from it
  beyond ``5 σ_nominal + TOL_UP_RAD`` is an error (≈ 180°: their sign).

**After the solve** (:func:`judge_solution`): the gyros' variance factor above ``VARIANCE_FACTOR_ERROR``
(residuals 10× their stated noise) and scale errors beyond ``SCALE_ERROR_PPM`` are errors — such a fit is
not a calibration; a variance factor outside ``1 ± 5 √(2/dof)`` (and beyond a factor VARIANCE_FACTOR_WARN),
scale errors, bias and R_vf_mf beyond ``PRIOR_SIGMAS`` of their priors are warnings.

Errors are :class:`CalibrationError` (one line, exit 2), warnings :class:`CalibrationWarning`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from factorgraph_cal.analysis.imu_trajectory import EARTH_RATE_RAD_S
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import imu
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations

MAX_RATE_RAD_S = 1000.0  # 57 000 °/s: 30× the widest range of gyros (±2000 °/s); a larger sample is corrupt
ANGLE_RATIO_TOLERANCE = 0.05  # |k − 1|: far above a gyro's scale error (≤ 1e-3 even for MEMS), far below ×57.3
TOL_ANGLE_RAD = 60.0 * ARCSEC_RAD  # an increment's misfit floor: 60″ (the stars' increments are good to ≈ 5″)
TOL_FRACTION = 0.02  # … plus 2 % of the angle turned (prior intrinsics, a clock offset during a turn)
MIN_TURN_RAD = np.radians(1.0)  # an increment turning more than this is a turn (gyro.TURN_DEG)
GROSS_FRACTION = 0.1  # a candidate orientation fits when at most this fraction of increments is gross
TOL_UP_RAD = np.radians(1.0)  # the accelerometers' up may differ from ENU's by 5 σ_nominal + this
VARIANCE_FACTOR_ERROR = 100.0  # the gyros' residuals 10× their stated noise: not a calibration
VARIANCE_FACTOR_WARN = 2.0  # … and a factor 2 (with 5 √(2/dof) of χ²'s spread) is said
SCALE_ERROR_PPM = 1e4  # a 1 % scale error is a wrong unit or axis, not a gyro's scale error
NOISE_OVERSTATED = 100.0  # a stated gyro noise this many times the misfit the data show is not this IMU's
PRIOR_SIGMAS = 5.0  # an estimate this many prior σ off is a warning (checks.PRIOR_CONFLICT_SIGMA)
DEG_PER_RAD = 180.0 / np.pi
_UNITS = ((DEG_PER_RAD, "deg/s instead of rad/s"), (1.0 / DEG_PER_RAD, "rad/s read as deg/s, or degrees per sample"),
          (3600.0 * DEG_PER_RAD, "deg/h instead of rad/s"), (1000.0, "mrad/s instead of rad/s"),
          (2.0 * np.pi, "rev/s or Hz instead of rad/s"))


def big(x: float) -> str:
    """A number for a message: 3 significant digits, exponent form when large or small (never 300 digits)."""
    x = float(x)
    if not math.isfinite(x):
        return str(x)
    return f"{x:.3g}"


@dataclass
class StarFrames:
    """The stars' attitudes of calibrated frames in time order: frame numbers, times on the IMU's axis (s),
    UTC, R_enu_vf (F, 3, 3) and covariances (F, 3, 3, rad², right perturbation)."""

    frame: np.ndarray
    t_s: np.ndarray
    time_utc: list
    R_enu_vf: np.ndarray
    P_rad2: np.ndarray


def star_frames_of_problem(session, problem, t_frames_s: np.ndarray) -> StarFrames:
    """The joint mode's star attitudes before the solve: per frame with ≥ 3 reference-camera stars, robust
    Wahba of its stars (prior intrinsics) against their ENU directions (VF is the reference camera's frame),
    ``P = σ² (Σ (I − e eᵀ))⁻¹`` with σ the RMS angle of the inliers (at least 1″);
    ``t_frames_s`` the problem's frames on the IMU's axis."""
    ref = problem.reference
    p = cm.Intrinsics.from_vector(problem.prior_p[ref], problem.pixel_size_mm[ref])
    utc = {int(f): t for f, t in zip(session.frames.frame.tolist(), session.frames.time_utc)}
    rows = []
    for n in range(problem.n_frames):
        b = problem.blocks.get((n, ref))
        if b is None or len(b) < 3:
            continue
        e = cm.raster_to_direction(b.x_px, b.y_px, p)
        try:
            R, keep = rotations.solve_wahba_robust(e, b.s_enu)
        except ValueError:
            continue
        if keep.sum() < 3:
            continue
        ang = np.arccos(np.clip(np.sum((e[keep] @ R.T) * b.s_enu[keep], axis=1), -1.0, 1.0))
        sigma = max(float(np.sqrt(np.mean(ang ** 2))), ARCSEC_RAD)
        v = e[keep] @ R.T  # in ENU; the covariance in VF (right perturbation): rotate back
        info = np.sum(np.eye(3)[None] - v[:, :, None] * v[:, None, :], axis=0)
        try:
            P_enu = sigma ** 2 * np.linalg.inv(info)
        except np.linalg.LinAlgError:
            continue
        rows.append((int(problem.frame_numbers[n]), float(t_frames_s[n]), R, R.T @ P_enu @ R))
    rows.sort(key=lambda r: r[1])
    return StarFrames(np.array([r[0] for r in rows], dtype=np.int64), np.array([r[1] for r in rows]),
                      [utc[r[0]] for r in rows], np.array([r[2] for r in rows]).reshape(-1, 3, 3),
                      np.array([r[3] for r in rows]).reshape(-1, 3, 3))


def _kabsch(r_g: np.ndarray, r_s: np.ndarray, w: np.ndarray, proper: bool) -> np.ndarray:
    """The orthogonal P (det +1 or −1) minimizing ``Σ w |r_g − P r_s|²``: ``B = Σ w r_g r_sᵀ = U S Vᵀ``,
    ``P = U diag(1, 1, ±det(U Vᵀ)) Vᵀ``."""
    U, _, Vt = np.linalg.svd((r_g * w[:, None]).T @ r_s)
    d = np.linalg.det(U @ Vt)
    return U @ np.diag([1.0, 1.0, d if proper else -d]) @ Vt


def _signed_permutation(M: np.ndarray) -> str | None:
    """"(−x, −y, z)" when the orthogonal M is within 5° of a signed permutation of the axes other than I."""
    S = np.zeros((3, 3))
    idx = np.argmax(np.abs(M), axis=1)
    if len(set(idx.tolist())) != 3:
        return None
    S[np.arange(3), idx] = np.sign(M[np.arange(3), idx])
    if np.allclose(S, np.eye(3)) or np.linalg.norm(M - S) > 2 * np.sin(np.radians(5.0) / 2) * 3:
        return None
    return "(" + ", ".join(("−" if S[i, idx[i]] < 0 else "") + "xyz"[idx[i]] for i in range(3)) + ")"


@dataclass
class Increments:
    """The increments between consecutive star frames: the stars' and the gyros' rotation vectors, σ, Δt."""

    frames: StarFrames
    r_s: np.ndarray  # (m, 3) VF, rad
    r_g: np.ndarray  # (m, 3) MF, rad
    sigma: np.ndarray  # (m,) rad
    dt_s: np.ndarray  # (m,)

    def misfit(self, P: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self.r_g - self.r_s @ P.T, axis=1)

    def tolerance(self, extra_fraction: float = 0.0) -> np.ndarray:
        size = np.linalg.norm(self.r_s, axis=1)
        return TOL_ANGLE_RAD + (TOL_FRACTION + extra_fraction) * size + 5.0 * self.sigma


def delta_R(t_imu_s, omega_mf_rad_s, t_frames_s) -> np.ndarray:
    """ΔR̃ = C_aᵀ C_b per interval of consecutive frames at zero bias (imu.prefix_increments' first output,
    without the Jacobians: C the prefix product of the pieces' Exp(ω̃ Δt)); (F − 1, 3, 3)."""
    om, dt, j = imu._pieces(np.asarray(t_imu_s, float), np.asarray(omega_mf_rad_s, float),
                            np.asarray(t_frames_s, float))
    C = rotations.matrix_from_quaternion_wxyz(imu._prefix_product(imu._quaternion_of_rotvec(om * dt[:, None])))
    last = np.searchsorted(j, np.arange(len(t_frames_s) - 1), side="right") - 1
    C_b = C[last]
    C_a = np.concatenate([np.eye(3)[None], C_b[:-1]])
    return np.swapaxes(C_a, -1, -2) @ C_b


def increments(session, frames: StarFrames) -> Increments:
    """The stars' and the gyros' rotation between each pair of consecutive frames (module docstring)."""
    from factorgraph_cal.sky.earth_rotation import R_i_enu

    im, cfg = session.imu, session.imu.config
    dR = delta_R(im.t_s, im.gyro_rad_s, frames.t_s)
    Ri = R_i_enu(frames.time_utc, session.site)
    R = frames.R_enu_vf
    E = np.swapaxes(Ri[:-1], -1, -2) @ Ri[1:]
    r_s = rotations.log_so3(np.swapaxes(R[:-1], -1, -2) @ E @ R[1:])
    r_g = rotations.log_so3(dR)
    dt = np.diff(frames.t_s)
    att = (np.trace(frames.P_rad2[:-1], axis1=1, axis2=2) + np.trace(frames.P_rad2[1:], axis1=1, axis2=2)) / 3.0
    sigma = np.sqrt(att + cfg.gyro_noise_rad_s_sqrt_hz ** 2 * dt + (cfg.gyro_bias_sigma_rad_s * dt) ** 2)
    return Increments(frames, r_s, r_g, sigma, dt)


def _ypr(R) -> str:
    y, p, r = (round(float(v), 2) + 0.0 for v in rotations.ypr_deg_from_matrix(R))  # + 0.0: no "-0.00"
    return f"ψ {y:.2f}°, ϑ {p:.2f}°, γ {r:.2f}°"


def _angle_deg(A, B) -> float:
    return float(np.degrees(rotations.angle_rad(A.T @ B)))


def judge_gyros(session, frames: StarFrames, mode: str) -> None:
    """The gyros against the stars' increments (module docstring): a CalibrationError naming the likely
    cause when they disagree; nothing when they agree (or when fewer than 3 frames have star attitudes)."""
    im, cfg = session.imu, session.imu.config
    src = im.source or "imu.csv"
    if len(frames.frame) < 3:
        return
    w_abs = np.abs(im.gyro_rad_s)
    if np.max(w_abs) > MAX_RATE_RAD_S:  # before any arithmetic: 1e300 rad/s is no rate
        row, axis = np.unravel_index(int(np.argmax(w_abs)), w_abs.shape)
        raise CalibrationError(f"{mode} IMU alignment: {src}: {im.where(int(row))} has gyro_{'xyz'[axis]}_rad_s = "
                               f"{big(im.gyro_rad_s[row, axis])}; expected a rate within ±{MAX_RATE_RAD_S:g} rad/s "
                               f"(no gyro measures more); remove or repair that row")
    inc = increments(session, frames)
    size_s, size_g = np.linalg.norm(inc.r_s, axis=1), np.linalg.norm(inc.r_g, axis=1)
    turns = size_s > MIN_TURN_RAD
    # the ratio from the smallest increments still well measured (a gyro in deg/s wraps a turn's angle past π),
    # not those across a gap of the samples (_gross_message names it)
    from factorgraph_cal.io.imu import find_gaps

    t = frames.t_s
    clear = np.ones(len(size_s), dtype=bool)
    for g in find_gaps(im):
        clear &= ~((im.t_s[g.row - 1] < t[1:]) & (im.t_s[g.row] > t[:-1]))
    pick = clear & (size_s > 10 * inc.sigma) & (size_s < MIN_TURN_RAD)
    if pick.sum() < 3:
        pick = clear & (turns if (clear & turns).any() else size_s > 5 * inc.sigma)
    if not pick.any():
        return  # the stars saw no rotation the gyros could be held to
    where = f"{mode} IMU alignment: {src}"
    if not np.any(im.gyro_rad_s):
        raise CalibrationError(f"{where}: every gyro sample is 0; expected the IMU's rates in rad/s (at rest the "
                               f"Earth's {EARTH_RATE_RAD_S:.3g} rad/s, 15.04″/s): the stars turned "
                               f"{np.degrees(size_s.sum()):.3g}° between the frames")
    ratios = size_g[pick] / size_s[pick]
    k = float(np.median(ratios))
    # the median's own scatter (the stars' attitudes before the solve are good to tens of ″ about the roll)
    spread = 1.4826 * float(np.median(np.abs(ratios - k))) * 1.25 / np.sqrt(len(ratios))
    if not abs(k - 1.0) <= ANGLE_RATIO_TOLERANCE + 3.0 * spread:
        unit = next((u for f, u in _UNITS if abs(k / f - 1.0) <= ANGLE_RATIO_TOLERANCE), None)
        what = "turns" if (pick & turns).any() else "increments at rest (the Earth's rotation)"
        raise CalibrationError(f"{where}: the gyros' angles are {big(k)}× the stars' over the {int(pick.sum())} "
                               f"{what} between frames; expected 1 (gyro_*_rad_s in rad/s, the mean rate over each "
                               f"sample's interval): {unit or 'wrong units, a scale factor, or rates that are not this IMU’s'}")
    w = 1.0 / np.maximum(inc.sigma, ARCSEC_RAD) ** 2
    nominal = cfg.R_vf_mf_nominal
    sig_nom = np.radians(cfg.nominal_sigma_deg)
    allowed = max(1, int(GROSS_FRACTION * len(size_s)))

    def fit(proper: bool):
        P = _kabsch(inc.r_g, inc.r_s, w, proper)
        for _ in range(3):  # refit without the gross increments (a spike, a gap)
            good = inc.misfit(P) <= inc.tolerance()
            if good.sum() < 3 or good.all():
                break
            P = _kabsch(inc.r_g[good], inc.r_s[good], w[good], proper)
        return P, inc.misfit(P) > inc.tolerance()

    gross_nom = inc.misfit(nominal.T) > inc.tolerance(PRIOR_SIGMAS * sig_nom)
    P_plus, gross_plus = fit(True)
    P_minus, gross_minus = fit(False)
    if gross_nom.sum() <= allowed or gross_plus.sum() <= allowed and _angle_deg(P_plus.T, nominal) <= \
            np.degrees(PRIOR_SIGMAS * sig_nom) + 0.5:
        gross = gross_nom & gross_plus if gross_plus.sum() <= allowed else gross_nom
        P = P_plus if gross_plus.sum() <= allowed else nominal.T
        if gross.any():
            raise CalibrationError(_gross_message(session, inc, gross, P, where))
        _judge_noise(inc, P, cfg, where)
        return
    if gross_plus.sum() <= allowed and gross_plus.sum() <= gross_minus.sum():
        Q = P_plus.T
        perm = _signed_permutation(nominal.T @ Q)
        hint = (f" (the same to the gyros as imu.csv's gyro columns being {perm} of MF's axes)" if perm else "")
        raise CalibrationError(
            f"{where}: the gyros and the stars agree on R_vf_mf ≈ {_ypr(Q)}, {_angle_deg(nominal, Q):.1f}° from "
            f"[imu]'s nominal {_ypr(nominal)} ± {cfg.nominal_sigma_deg:g}° (nominal_sigma_deg); "
            f"{int(gross_nom.sum())} of {len(gross_nom)} gyro increments disagree with the nominal{hint}; "
            "correct the nominal orientation in session.toml [imu]")
    if gross_minus.sum() <= allowed:
        perm = _signed_permutation(nominal.T @ P_minus.T)
        axes = f" (imu.csv's gyros look like {perm} of the IMU's axes)" if perm else ""
        raise CalibrationError(
            f"{where}: the gyros turn the mirror image of the stars' rotations{axes}: a gyro axis has the wrong "
            "sign, all three are negated, or two are swapped; expected gyro_x/y/z_rad_s along MF's right-handed "
            f"axes ({int(gross_plus.sum())} of {len(gross_plus)} increments disagree with every rotation)")
    raise CalibrationError(_gross_message(session, inc, gross_nom, nominal.T, where, everything=True))


def _judge_noise(inc: Increments, P: np.ndarray, cfg, where: str) -> None:
    """The stated angle random walk N√Δt against the misfit the gyros actually show: the misfit (gyros and
    stars together) bounds the gyros' noise from above, so ``median N√Δt > NOISE_OVERSTATED × median misfit``
    states a noise the data do not have (and leaves the gyros without weight; the joint solve then loses
    frames near the turns)."""
    good = inc.misfit(P) <= inc.tolerance()
    if good.sum() < 3:
        return
    stated = cfg.gyro_noise_rad_s_sqrt_hz * np.sqrt(inc.dt_s[good])
    seen = max(float(np.median(inc.misfit(P)[good])), ARCSEC_RAD)
    if float(np.median(stated)) > NOISE_OVERSTATED * seen:
        raise CalibrationError(
            f"{where}: [imu] gyro_noise_rad_s_sqrt_hz = {cfg.gyro_noise_rad_s_sqrt_hz:g} states "
            f"{big(np.median(stated) / ARCSEC_RAD)}″ of noise per increment between frames, but the gyros agree with "
            f"the stars to {big(seen / ARCSEC_RAD)}″ (median over {int(good.sum())}): the density is overstated "
            f"more than {NOISE_OVERSTATED:g}×; expected this IMU's angle random walk in rad/s/√Hz")


def indeterminate_message(key: int | None, what: str, imu_in_graph: bool) -> str | None:
    """calibrate's message for a singular system at ``key`` when the IMU is in the graph (None otherwise): an IMU
    variable, or a frame's attitude that stiff IMU factors leave singular, is not the stars' fault."""
    if not imu_in_graph or key is None:
        return None
    import gtsam

    from factorgraph_cal.estimation import graph as gr

    kind = gr.KEY_KINDS.get(chr(gtsam.Symbol(key).chr()))
    check = ("check session.toml [imu]: a noise density far below the IMU's (gyro_noise_rad_s_sqrt_hz, "
             "accel_noise_m_s2_sqrt_hz) makes its factors outweigh everything else, a sigma far below its "
             "variable's spread holds it against the data; and imu.csv's rates")
    if kind is not None and kind.owner.startswith("IMU"):
        return (f"{gtsam.DefaultKeyFormatter(key)}, the {kind.meaning}, is not determined by the gyros and the "
                f"stars (the linear system is singular there): {check}")
    return (f"{what} is not determined (the linear system is singular there) with the IMU's factors in the graph: "
            f"{check}; or too few stars with weight left in that frame (compare --no-imu)")


def _gross_message(session, inc: Increments, gross: np.ndarray, P: np.ndarray, where: str,
                   everything: bool = False) -> str:
    """The first gross increment in words: its frames and misfit, and what in imu.csv explains it — a gap
    of the samples across it, or its largest single-sample spike."""
    from factorgraph_cal.io.imu import find_gaps

    im = session.imu
    fr = inc.frames
    bad = np.flatnonzero(gross)
    gaps = find_gaps(im)
    across = [(j, g) for j in bad for g in gaps if im.t_s[g.row - 1] < fr.t_s[j + 1] and im.t_s[g.row] > fr.t_s[j]]
    j = across[0][0] if across else int(bad[0])  # an increment across a gap explains itself first
    ta, tb = fr.t_s[j], fr.t_s[j + 1]
    d = inc.misfit(P)
    head = (f"{where}: {int(gross.sum())} of {len(gross)} gyro increments disagree with the stars' attitudes by "
            f"more than {TOL_ANGLE_RAD / ARCSEC_RAD:.0f}″ + {100 * TOL_FRACTION:g} % of the angle turned, the first "
            f"between frames {int(fr.frame[j])} and {int(fr.frame[j + 1])} by {big(np.degrees(d[j]))}° "
            f"(the stars turned {big(np.degrees(np.linalg.norm(inc.r_s[j])))}°, the gyros "
            f"{big(np.degrees(np.linalg.norm(inc.r_g[j])))}°)")
    if across:
        g = max((g for i, g in across if i == j), key=lambda g: g.duration_s)
        return (f"{head}: the samples stop for {big(g.duration_s)} s there (before {im.where(g.row)}, "
                f"{g.start_utc} … {g.end_utc}); a sample holds the mean rate over its interval, so the rates across "
                "the gap are a guess: expected samples without gaps while the mount moves (or the time stamps are wrong)")
    k0 = max(int(np.searchsorted(im.t_s, ta, side="right")), 1)
    k1 = min(int(np.searchsorted(im.t_s, tb, side="left")), len(im.t_s) - 1)
    if k1 >= k0:
        w = im.gyro_rad_s
        lo, hi = max(k0 - 5, 0), min(k1 + 6, len(w))
        med = np.median(w[lo:hi], axis=0)
        dev = np.abs(w[k0:k1 + 1] - med)
        k, axis = np.unravel_index(int(np.argmax(dev)), dev.shape)
        row = k0 + int(k)
        dt = im.t_s[row] - im.t_s[row - 1] if row > 0 else 0.0
        if dev[k, axis] * dt > 0.5 * d[j]:  # this one sample makes most of the misfit
            col = f"gyro_{'xyz'[axis]}_rad_s"
            return (f"{head}: {im.where(row)} has {col} = {big(w[row, axis])} rad/s, a single-sample spike (the "
                    f"samples around it {big(med[axis])} rad/s); remove or repair that row")
    if everything:
        return (f"{head}: no rotation of the gyro axes fits the stars' increments; expected imu.csv's rates to be "
                "this night's (check its time stamps, [imu] time_offset_s, and the columns)")
    return (f"{head}: expected imu.csv's rates to integrate to the stars' rotation there (check its samples and time "
            "stamps in that span)")


def judge_accelerometers(session, frames: StarFrames, intervals) -> None:
    """At rest the accelerometers' up in ENU, ``R_a Q f̃/|f̃|``, against ENU's up (module docstring);
    ``intervals``: imu_accel.AccelInterval with graph indices a into ``frames`` order."""
    cfg = session.imu.config
    if not intervals:
        return
    Q = cfg.R_vf_mf_nominal
    R_of = {int(f): R for f, R in zip(frames.frame, frames.R_enu_vf)}
    ups = []
    for frame, iv in intervals:
        R = R_of.get(int(frame))
        if R is not None and np.linalg.norm(iv.f_mf_m_s2) > 0:
            ups.append(R @ Q @ (iv.f_mf_m_s2 / np.linalg.norm(iv.f_mf_m_s2)))
    if not ups:
        return
    from factorgraph_cal.simulation.imu import normal_gravity_m_s2

    g = normal_gravity_m_s2(session.site.latitude_deg, session.site.height_m)
    norm = float(np.median([np.linalg.norm(iv.f_mf_m_s2) for _, iv in intervals]))
    if abs(norm / g - 1.0) > 0.02:  # imu_accel.GRAVITY_TOLERANCE
        unit = " (in g instead of m/s²?)" if abs(norm - 1.0) < 0.02 else ""
        raise CalibrationError(f"IMU alignment: {session.imu.source or 'imu.csv'}: the accelerometers' mean specific "
                               f"force at rest is {big(norm)} m/s² over {len(intervals)} static intervals; expected the "
                               f"normal gravity at the site, {g:.6g} m/s², within 2 %{unit}")
    up = np.mean(ups, axis=0)
    angle = float(np.degrees(np.arccos(np.clip(up[2] / max(np.linalg.norm(up), 1e-300), -1.0, 1.0))))
    limit = PRIOR_SIGMAS * cfg.nominal_sigma_deg + np.degrees(TOL_UP_RAD)
    if angle <= limit:
        return
    src = session.imu.source or "imu.csv"
    why = ("the specific force points down: the accelerometers' sign is flipped (expected the reaction to gravity, "
           "up)" if angle > 150 else "an accelerometer axis is swapped or negated, or the nominal R_vf_mf is wrong")
    raise CalibrationError(f"IMU alignment: {src}: at rest the accelerometers' up (acc_x/y/z_m_s2 through the "
                           f"nominal R_vf_mf and the stars' attitudes) is {angle:.1f}° from the local vertical over "
                           f"{len(ups)} static intervals, beyond {limit:.3g}°: {why}")


def judge_solution(section: dict, config, mode: str) -> None:
    """results.json's ``imu`` section against its priors (module docstring): CalibrationError for a fit that
    is not a calibration, CalibrationWarning for numbers beyond PRIOR_SIGMAS of their priors."""
    where = f"{mode} IMU alignment"
    vf = float(section.get("gyro_variance_factor", 1.0))
    n = int(section.get("n_increments") or 1)
    spread = 5.0 * np.sqrt(2.0 / (3 * n))
    noise = f"[imu] gyro_noise_rad_s_sqrt_hz = {config.gyro_noise_rad_s_sqrt_hz:g}"
    if not math.isfinite(vf) or vf > VARIANCE_FACTOR_ERROR:
        raise CalibrationError(
            f"{where}: the gyros' residuals are {big(math.sqrt(vf)) if vf >= 0 else vf}× their stated noise (variance "
            f"factor {big(vf)}, expected 1 ± {spread / 5:.2g}): the gyros do not fit the stars' attitudes at {noise} — "
            "wrong rates (units, axes, sign, gaps), a wrong nominal R_vf_mf, or a noise density far too small"
            + (f"; R_vf_mf is held to ±{config.nominal_sigma_deg:g}° of [imu]'s nominal (nominal_sigma_deg): if the "
               "nominal is off by more, loosen it" if config.nominal_sigma_deg < 0.01 else ""))
    if vf > max(1.0 + spread, VARIANCE_FACTOR_WARN):
        warnings.warn(CalibrationWarning(
            f"{where}: the gyros' variance factor is {big(vf)} (residuals {math.sqrt(vf):.2g}× the stated noise; "
            f"expected 1 ± {spread / 5:.2g}): {noise} is too small for this IMU, or some increments are disturbed; "
            "the IMU's sigmas are scaled by it in the joint mode only"), stacklevel=3)
    elif vf < min(1.0 - spread, 1.0 / VARIANCE_FACTOR_WARN ** 2) and vf >= 0:
        warnings.warn(CalibrationWarning(
            f"{where}: the gyros' variance factor is {big(vf)} (residuals {math.sqrt(vf):.2g}× the stated noise): "
            f"{noise} overstates this IMU's noise; its sigmas are pessimistic"), stacklevel=3)
    va = section.get("accel_variance_factor")
    if va is not None and (not math.isfinite(va) or va > VARIANCE_FACTOR_ERROR):
        # a warning: their own variance component down-weights them (a mount that wobbles at its positions
        # puts 1e4 here while R_vf_mf stays within its σ), and their sign and magnitude were judged before
        warnings.warn(CalibrationWarning(
            f"{where}: the accelerometers' residuals are {big(math.sqrt(va))}× their stated noise (variance factor "
            f"{big(va)}): their up at rest does not fit the stars' attitudes at [imu] accel_noise_m_s2_sqrt_hz = "
            f"{config.accel_noise_m_s2_sqrt_hz:g} — an IMU not quite at rest between frames, or a noise density far "
            "too small; they are down-weighted by it"), stacklevel=3)
    s = section.get("gyro_scale_ppm")
    if s is not None:
        s = np.asarray(s, dtype=float)
        worst = int(np.argmax(np.abs(s)))
        if abs(s[worst]) > SCALE_ERROR_PPM:
            raise CalibrationError(
                f"{where}: the gyros' scale error on {'xyz'[worst]} is {big(s[worst])} ppm ({big(s[worst] / 1e4)} %), "
                f"beyond {SCALE_ERROR_PPM:g} ppm: not a scale error but rates in other units or axes "
                f"([imu] gyro_scale_sigma_ppm = {config.gyro_scale_sigma_ppm:g})")
        sig = config.gyro_scale_sigma_ppm
        if sig > 0 and abs(s[worst]) > PRIOR_SIGMAS * sig:
            warnings.warn(CalibrationWarning(
                f"{where}: the gyros' scale error on {'xyz'[worst]} is {big(s[worst])} ppm, {big(abs(s[worst]) / sig)}σ "
                f"of [imu] gyro_scale_sigma_ppm = {sig:g}"), stacklevel=3)
    b = np.asarray(section.get("gyro_bias_rad_s", [0, 0, 0]), dtype=float)
    sb = config.gyro_bias_sigma_rad_s
    if sb > 0 and np.max(np.abs(b)) > PRIOR_SIGMAS * sb:
        worst = int(np.argmax(np.abs(b)))
        warnings.warn(CalibrationWarning(
            f"{where}: the gyro bias on {'xyz'[worst]} is {big(b[worst])} rad/s, {big(abs(b[worst]) / sb)}σ of "
            f"[imu] gyro_bias_sigma_rad_s = {sb:g}"), stacklevel=3)
    R = np.asarray(section.get("rotation_vf_mf", np.eye(3)), dtype=float)
    off = _angle_deg(config.R_vf_mf_nominal, R)
    if off > PRIOR_SIGMAS * config.nominal_sigma_deg:
        warnings.warn(CalibrationWarning(
            f"{where}: R_vf_mf ({_ypr(R)}) is {off:.3g}° from [imu]'s nominal, {big(off / config.nominal_sigma_deg)}σ of "
            f"nominal_sigma_deg = {config.nominal_sigma_deg:g}"), stacklevel=3)
