"""The estimator (method.md §5–6): one outer loop — robust IRLS weights, variance components of the
star noise and of the image motion (Förstner, with Aitken's Δ²), the convergence test — around
Levenberg–Marquardt, driving one of two solvers of the same equations: the fast path (batched numpy
+ the Schur-reduced GTSAM system) or the reference path (a CustomFactor graph of every factor family,
GTSAM's LM and Marginals)."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD, MAD_SIGMA
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import batched as bt
from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import noise
from factorgraph_cal.estimation.factors import star_residuals
from factorgraph_cal.estimation.solve import joint_covariance, levenberg_marquardt, marginals
from factorgraph_cal.estimation.stars import StarArrays

# ============================================================================ residuals


def block_residuals(problem: gr.Problem, values: gtsam.Values, options: gr.GraphOptions) -> dict:
    """Unwhitened residuals (k, 2) px per block at ``values``."""
    out = {}
    for (n, i), b in problem.blocks.items():
        R = values.atRot3(gr.A(n)).matrix()
        C = np.eye(3) if i == problem.reference else values.atRot3(gr.C(i)).matrix()
        p = values.atVector(gr.K(i)) if options.free_intrinsics else options.fixed_p[i]
        t = values.atVector(gr.tilt_key(problem, n, i)) if options.image_motion_sigma_rad is not None else None
        out[(n, i)] = star_residuals(b, R, C, p, t)[0]
    return out


def _rms_px(res: dict, weights: dict, camera: int | None = None) -> float:
    """RMS per axis (px) over the full-weight stars (``weights``: per block, Fit.weights; the outliers'
    residuals would swamp it)."""
    parts = [r[weights[key] >= 1.0] for key, r in res.items() if camera is None or key[1] == camera]
    if not parts:
        return float("nan")
    r = np.concatenate(parts)
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1) / 2))) if len(r) else float("nan")


# ============================================================================ the solve


@dataclass
class Fit:
    problem: gr.Problem
    options: gr.GraphOptions
    values: gtsam.Values
    scale: float  # star-noise scale relative to the centroid sigmas
    sigma_c_rad: float | None
    variance_factor: float
    n_parameters: int
    residuals_before: dict
    residuals_after: dict
    iterations: int
    outer_iterations: int
    robust_threshold_px: float | None
    log: list
    families: tuple = ()
    # the joint marginal covariance (unscaled) of graph.camera_keys, when the fast path computed it
    camera_covariance_unscaled: np.ndarray | None = None
    _graph: gtsam.NonlinearFactorGraph | None = None
    converged: bool = True  # the outer loop settled before its limit
    family_scales: dict | None = None  # family name → noise scale (1 unless it has its own variance component)
    family_terms: tuple = ()  # families.FamilyTerms at the solution
    _joint: object = None  # keys → unscaled joint marginal covariance, when the solver kept its marginals
    # per (frame, camera) block: the final IRLS weights and star sigmas (px) — the problem itself is not changed
    weights: dict = field(default_factory=dict)
    sigma_px: dict = field(default_factory=dict)
    brightness_noise: noise.BrightnessNoise | None = None  # the star noise model by brightness (noise.py)

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """The GTSAM graph of the final solve (one CustomFactor per (frame, camera)), built on first use:
        the fast path never needs it."""
        if self._graph is None:
            self._graph = gr.build_graph(self.problem, self.options, gtsam.Values(self.values),
                                         gr.DEFAULT_FAMILIES + tuple(self.families), self.family_scales)
        return self._graph

    def camera_covariance(self) -> np.ndarray:
        """Unscaled joint marginal covariance of the camera keys (graph.camera_keys order)."""
        if self.camera_covariance_unscaled is not None:
            return self.camera_covariance_unscaled
        return self.joint_covariance([k for _, _, k in gr.camera_keys(self.problem, self.options)])

    def joint_covariance(self, keys: list[int]) -> np.ndarray:
        """Unscaled joint marginal covariance of any ``keys`` of the graph (e.g. cameras and a family's)."""
        if not keys:
            return np.zeros((0, 0))
        if self._joint is not None:
            return self._joint(keys)
        return joint_covariance(self.graph, self.values, keys)


def _n_parameters(problem: gr.Problem, options: gr.GraphOptions) -> int:
    return (3 * problem.n_frames + 3 * (problem.n_cameras - 1) + (5 * problem.n_cameras if options.free_intrinsics
                                                                  else 0)
            + (int(problem.rig.free.sum()) if problem.has_rig else 0))


GROSS_OUTLIER_FACTOR = 10.0  # residuals beyond this × the Huber threshold get weight 0
INTERMEDIATE_LM_STEPS = 1  # accepted LM steps of an outer round before its weights and noise levels are re-estimated


def _huber_weights(norms: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS weights of Huber's loss on a star's 2-D residual norm: 1 inside, threshold/|r| outside;
    0 beyond ``GROSS_OUTLIER_FACTOR`` × threshold.  Huber's bounded influence is not zero: a few
    misidentified stars hundreds of pixels off would still pull, along the weak principal-point/tilt
    direction, harder than the priors hold."""
    w = np.where(norms <= threshold, 1.0, threshold / np.maximum(norms, 1e-300))
    return np.where((norms > GROSS_OUTLIER_FACTOR * threshold) | ~np.isfinite(norms), 0.0, w)


def _check_every_frame_has_weight(problem: gr.Problem, weight: np.ndarray | None = None) -> None:
    """A frame whose stars were all rejected (weight 0) leaves its attitude undetermined: say which.
    ``weight``: the per-frame sums of the IRLS weights (default: from the blocks). The error carries
    the session frame numbers as ``frames_rejected`` (calibrate.py leaves them out and fits again)."""
    if weight is None:
        weight = np.zeros(problem.n_frames)
        for (n, _), b in problem.blocks.items():
            weight[n] += float(np.sum(b.weight))
    dead = problem.frame_numbers[weight == 0]
    if len(dead):
        error = CalibrationError(
            f"frame(s) {', '.join(str(int(f)) for f in dead[:10])}{' …' if len(dead) > 10 else ''}: every "
            "star was rejected as a gross outlier (residual beyond 10 × the robust threshold), so the frame's "
            "attitude is undetermined; check those frames' time stamps and identifications")
        error.frames_rejected = [int(f) for f in dead]
        raise error


@dataclass
class _VarianceRound:
    scale: float | None
    sigma_c: float | None
    message: str
    converged: bool
    family_scales: dict | None = None


def _variance_round(outer, n_lm, t_sq, tr_p, sigma_c, history, chi2_in, n_in, M, scale, threshold,
                    w_change, family_terms=(), family_scales=None, noise=None) -> _VarianceRound:
    """One round of variance-component estimation (both solve paths): Förstner's σ_c² = Σ|t̂|² / r_t with
    the priors' redundancy r_t = Σ(2 − tr P_t / σ_c²) — the same fixed point as the EM step
    σ_c² ← mean(|t̂|² + tr P_t)/2, but it does not crawl when σ_c is small against the star noise —
    then Aitken's Δ² on the σ_c iterates (``history``, updated), and scale² ← scale² χ²_stars / r_stars,
    r_stars = 2R + Σ m_f − M − r_t − Σ r_f (families.py); a family with its own variance component
    s_f² ← s_f² χ²_f / r_f.  ``scale`` None: the stars' noise is the brightness model instead (``noise``:
    (its largest relative change this round, its message); noise.py).  Converged when the scales,
    σ_c, the noise model and the weights change by < 1e-3 (a family's noise scale: by < family_tolerance)."""
    absorbed, new_sigma_c = 0.0, sigma_c
    if sigma_c is not None:
        absorbed = _tilt_redundancy(tr_p, sigma_c)
        new_sigma_c = (float(np.sqrt(np.sum(t_sq) / absorbed)) if absorbed > 1.0
                       else float(np.sqrt(np.mean(t_sq + tr_p) / 2)))
    r_stars = _star_redundancy(n_in, M, absorbed, family_terms)
    new_scale = None if scale is None else scale * float(np.sqrt(chi2_in / r_stars))
    new_fam = dict(family_scales or {})
    for t in family_terms:
        if t.own_noise and t.redundancy > 1.0 and t.chi2 > 0:
            new_fam[t.name] = family_scales[t.name] * float(np.sqrt(t.chi2 / t.redundancy))
    accelerated = ""
    if sigma_c is not None:
        history.append(new_sigma_c)
        jump = _aitken_sigma(history)
        if jump is not None:
            new_sigma_c, accelerated = jump, " (Aitken Δ²)"
            history.clear()
            history.append(new_sigma_c)
    noise_text = f"noise scale {new_scale:.4f}" if scale is not None else noise[1]
    message = (f"outer {outer}: {n_lm} LM iterations, {noise_text}"
               + "".join(f", {name} noise scale {v:.4f}" for name, v in new_fam.items())
               + (f", σ_c {new_sigma_c / ARCSEC_RAD:.3f}″{accelerated}" if new_sigma_c is not None else "")
               + (f", robust threshold {threshold:.4f} px, weights changed by ≤ {w_change:.3g}"
                  if threshold is not None else ""))
    converged = ((abs(new_scale / scale - 1) < 1e-3 if scale is not None else noise[0] < 1e-3) and w_change < 1e-3
                 and (sigma_c is None or abs(new_sigma_c / sigma_c - 1) < 1e-3)
                 and all(abs(new_fam[t.name] / family_scales[t.name] - 1) < family_tolerance(t) for t in family_terms
                         if t.name in new_fam))
    return _VarianceRound(new_scale, new_sigma_c, message, converged, new_fam)


def family_tolerance(t) -> float:
    """The relative change of a family's noise scale below which the outer loop calls it settled: 1e-3,
    or a tenth of the scale's own standard error 1/√(2 r_f) when that is larger — a variance component
    from r_f redundant residuals is known only to that; iterating it finer changes the solution by a
    small fraction of that fraction of the difference between the family's and the stars' solutions (a
    gyro chain of 400 residuals: 0.35 %, where its fixed point creeps by 0.1–0.5 % a round)."""
    return max(1e-3, 0.1 / np.sqrt(2.0 * max(t.redundancy, 1.0)))


def _tilt_redundancy(tr_p, sigma_c) -> float:
    """The image-motion priors' redundancy r_t = Σ(2 − tr P_t / σ_c²)."""
    return float(np.sum(2 - tr_p / sigma_c**2))


def _star_redundancy(n_in, M, absorbed, family_terms=()) -> float:
    """r_stars = 2R + Σ m_f − M − r_t − Σ r_f (at least 1)."""
    if family_terms:
        return max(2 * n_in + sum(t.n_residuals for t in family_terms) - M - absorbed
                   - sum(t.redundancy for t in family_terms), 1.0)
    return max(2 * n_in - M - absorbed, 1.0)


def _aitken_sigma(history):
    """Aitken's Δ² on the last three σ_c iterates, in log σ_c: the variance-component fixed point
    converges linearly, slowly when the (frame, camera) tilts are weakly determined by their stars;
    for a linear rate ρ, ``x* = x₂ − (Δx₂)² / (Δx₂ − Δx₁)``.  Only for a steady, monotone approach
    (0 < ρ < 0.95) and a jump of at most a factor 2; otherwise ``None``."""
    if len(history) < 3:
        return None
    x0, x1, x2 = np.log(history[-3:])
    d1, d2 = x1 - x0, x2 - x1
    if d1 == 0 or not 0 < d2 / d1 < 0.95:
        return None
    x_star = x2 - d2 * d2 / (d2 - d1)
    if abs(x_star - x2) > np.log(2.0):
        return None
    return float(np.exp(x_star))


class _Path:
    """What both solvers share: the stars' weights (set by the outer loop) and the start of a solve."""

    def set_weights(self, w: np.ndarray) -> None:
        self.stars.weight = w

    def frame_weight(self) -> np.ndarray:
        return np.bincount(self.stars.frame, weights=self.stars.weight, minlength=self.problem.n_frames)

    def _begin_solve(self, scale, sigma_c, family_scales: dict) -> None:
        """This solve's star sigmas (the session's × ``scale``), options and families' noise scales."""
        self.stars.sigma_px = self.base_sigma * scale
        self.opts = gr.GraphOptions(self.gopt.free_intrinsics, sigma_c, self.gopt.fixed_p)
        self.family_scales = dict(family_scales)


class _ReferencePath(_Path):
    """The solver of the reference path: the CustomFactor graph of every family, GTSAM's LM
    (solve.levenberg_marquardt) and gtsam.Marginals. Its stars are read and written through the same
    flat arrays as the fast path's (StarArrays order), so the outer loop is one."""

    def __init__(self, problem, gopt, families, init_values, log):
        self.problem, self.gopt, self.log = problem, gopt, log
        self.extra = tuple(families)
        self.families = gr.DEFAULT_FAMILIES + self.extra
        self.stars = StarArrays(problem)
        self.base_sigma = self.stars.sigma_px.copy()
        self.stars.weight = np.ones(len(self.stars))
        self.values = init_values if init_values is not None else gr.initial_values(problem, gopt)
        self.e = self.e_before = self._residuals(gopt)
        self.graph = None
        self._marg = None
        self.key_scales = {v.key: v.scale_rad for fam in self.extra for v in fam.variables(problem, gopt)}

    def _residuals(self, opts) -> np.ndarray:
        r = block_residuals(self.problem, self.values, opts)
        return np.concatenate([r[k] for k in self.stars.keys]) if r else np.zeros((0, 2))

    def solve(self, scale: float, sigma_c, family_scales: dict, final: bool = True) -> int:
        self._begin_solve(scale, sigma_c, family_scales)
        # the star factors read their block's weights and sigmas: this solve's copies, not the problem's
        w, sig = self.stars.split(self.stars.weight), self.stars.split(self.stars.sigma_px)
        current = dataclasses.replace(self.problem, blocks={
            key: dataclasses.replace(b, weight=w[key].copy(), sigma_px=sig[key].copy())
            for key, b in self.problem.blocks.items()})
        self.graph = gr.build_graph(current, self.opts, self.values, self.families, self.family_scales)
        res = levenberg_marquardt(self.graph, self.values, log=self.log.append,
                                  scale=lambda k, d: gr.key_scale_rad(self.problem, k, d, self.key_scales),
                                  max_accepted=None if final else INTERMEDIATE_LM_STEPS)
        self.values, self._marg = res.values, None
        self.e = self._residuals(self.opts)
        return res.n_iterations

    def family_values(self) -> gtsam.Values:
        return self.values

    def _marginals(self):
        if self._marg is None:
            self._marg = marginals(self.graph, self.values)
        return self._marg

    def joint(self, keys) -> np.ndarray:
        return self._marginals().jointMarginalCovariance(gtsam.KeyVector(list(keys))).fullMatrix()

    def tilts(self, with_traces: bool):
        """|t̂_g|² per (frame, camera) and, when asked, tr P_t,g from the marginals."""
        keys = [gr.tilt_key(self.problem, n, i) for (n, i) in self.problem.blocks]
        t_sq = np.array([float(np.sum(self.values.atVector(k) ** 2)) for k in keys])
        if not with_traces:
            return t_sq, None
        marg = self._marginals()
        return t_sq, np.array([float(np.trace(marg.marginalCovariance(k))) for k in keys])

    def family_terms(self, with_redundancy: bool = True) -> list:
        return [fm.family_terms(f, f.factors(self.problem, self.opts, self.family_scales[f.name]), self.values,
                                self.problem, self.opts, self.joint if with_redundancy else None)
                for f in self.extra]

    def result(self):
        """(values, camera covariance if computed here, graph, keys → joint covariance or None)."""
        return self.values, None, self.graph, (self.joint if self.extra else None)


class _FastPath(_Path):
    """The solver of the fast path: every star in one numpy pass and the Schur-reduced system solved
    with GTSAM (batched.py), the extra families linearized by GTSAM into it; the same iterates and
    covariances as the reference path (tested)."""

    def __init__(self, problem, gopt, families, init_values, log):
        self.problem, self.gopt, self.log = problem, gopt, log
        self.extra = tuple(families)
        self.stars = StarArrays(problem)
        self.stars.weight = np.ones(len(self.stars))
        self.base_sigma = self.stars.sigma_px.copy()
        values0 = init_values if init_values is not None else gr.initial_values(problem, gopt)
        self.st = bt.FastStarGraph(problem, gopt, self.stars, self.extra).state_from_values(values0)
        self.e = self.e_before = self.stars.evaluate(self.st)[0]
        self._cov, self.lin = None, None  # lin: the last solve's final linearization (rewhitened by the next)

    def solve(self, scale: float, sigma_c, family_scales: dict, final: bool = True) -> int:
        self._begin_solve(scale, sigma_c, family_scales)
        self.fg = bt.FastStarGraph(self.problem, self.opts, self.stars, self.extra, self.family_scales)
        st = self.st
        if sigma_c is not None and st.t_rad is None:
            st = st.copy()
            st.t_rad = np.zeros((len(self.stars.keys), 2))
        lin0 = None
        if self.lin is not None and self.lin.state is st:  # where the last solve ended
            lin0 = self.fg.rewhiten(self.lin)
        self.lin = None  # its Jacobian lives on in lin0 only (memory: one star pass's worth at a time)
        res = bt.levenberg_marquardt_fast(self.fg, st, log=self.log.append, leave_small_step=not final, lin0=lin0,
                                          max_accepted=None if final else INTERMEDIATE_LM_STEPS)
        self.st, self.lin, self._cov = res.state, res.linearization, None
        self.e = res.linearization.e
        return res.n_iterations

    def _covariances(self):
        """(P_cam, tr P_t) at the current linearization, computed once (it also keeps GTSAM's marginals)."""
        if self._cov is None:
            self._cov = self.fg.covariances(self.lin)
        return self._cov

    def family_values(self) -> gtsam.Values:
        return self.fg._family_values(self.st)

    def joint(self, keys) -> np.ndarray:
        self._covariances()
        return self.fg.joint_covariance(keys)

    def tilts(self, with_traces: bool):
        t_sq = np.sum(self.st.t_rad ** 2, axis=1)
        return t_sq, (self._covariances()[1] if with_traces else None)

    def family_terms(self, with_redundancy: bool = True) -> list:
        values = self.fg._family_values(self.st)
        chain = None
        if with_redundancy and any(f.own_noise for f in self.extra):
            self._covariances()
            chain = self.fg._chain
        return [fm.family_terms(f, f.factors(self.problem, self.opts, self.family_scales[f.name]), values,
                                self.problem, self.opts, self.joint if with_redundancy else None, chain)
                for f in self.extra]

    def result(self):
        P_cam, _ = self._covariances()
        values = self.fg.values_from_state(self.st)
        return values, P_cam, None, (self.joint if self.extra else None)


def fit(problem: gr.Problem, gopt: gr.GraphOptions, *, robust=True, robust_px=None, families=(),
        init_values=None, max_outer=15, say=None, fast: bool = True, label: str = "calibration",
        noise_model: str = "single") -> Fit:
    """Robust IRLS + variance components around LM (module docstring): one outer loop driving either
    solver — ``fast`` (default; _FastPath) or the reference path (_ReferencePath), both with any extra
    factor ``families`` (families.py: their variables, χ², redundancy and variance components).
    ``noise_model``: "single" (one noise scale for all stars) or "brightness" (each camera's star
    variance a function of brightness, noise.py); with the latter the robust loss judges each residual
    against its star's sigma (scaled to the median star's, so the threshold stays in px).
    Stopping at ``max_outer`` unconverged is a CalibrationWarning naming what did not settle, and
    ``Fit.converged`` is False."""
    say = say or (lambda m: None)
    log: list = []
    extra = tuple(families)
    if problem.has_rig and not fast:
        raise ValueError("a changing rig or clock offsets (rig.py) are in the fast path's star equation only; "
                         "the reference path's factors do not have them")
    path = (_FastPath if fast else _ReferencePath)(problem, gopt, extra, init_values, log)
    if noise_model not in noise.MODELS:
        raise ValueError(f"noise_model: expected one of {noise.MODELS}, got {noise_model!r}")
    # the brightness model takes over once the loop with one noise level has settled: before, the residuals
    # of a start far off (or of a broken camera) would be measured as noise and hide what is wrong
    bn_wanted = noise_model == "brightness"
    bn = None
    scale, sigma_c = 1.0, gopt.image_motion_sigma_rad

    def star_scale():
        """Each star's sigma over its session centroid sigma (what the solvers multiply)."""
        return scale if bn is None else bn.sigma_px() / path.base_sigma

    family_scales = {f.name: 1.0 for f in extra}
    M = _n_parameters(problem, gopt) + fm.variable_dims(extra, problem, gopt)
    total_iter, threshold = 0, None

    def reweight() -> float:
        nonlocal threshold
        e = path.e
        if bn is not None:  # each residual against its star's sigma, in px of the median star
            sig = path.stars.sigma_px
            e = e * (np.median(sig) / sig)[:, None]
        if not robust:  # least squares; only a star behind the camera (no residual at all) drops out
            w = np.isfinite(e).all(axis=1).astype(float)
        else:  # Huber at 4 × the robust (MAD) sigma of the residuals per axis, or the user's threshold
            threshold = (4.0 * MAD_SIGMA * float(np.nanmedian(np.abs(e)))) if robust_px is None else float(robust_px)
            w = _huber_weights(np.linalg.norm(e, axis=1), threshold)
        change = float(np.max(np.abs(w - path.stars.weight))) if len(w) else 0.0
        path.set_weights(w)
        if robust and solved:  # a family with a robust loss of its own (imu.GyroFamily) reweights too
            values = path.family_values()
            for f in extra:
                if hasattr(f, "reweight"):
                    change = max(change, f.reweight(problem, values, family_scales[f.name]))
        return change

    def chi2_full_weight() -> tuple[float, int]:
        """Σ |e_j|²/σ_j² and the count over the full-weight stars (down-weighted stars are outliers)."""
        inl = path.stars.weight >= 1.0
        return float(np.sum(np.sum(path.e[inl] ** 2, axis=1) / path.stars.sigma_px[inl] ** 2)), int(inl.sum())

    sigma_c_history = [sigma_c] if sigma_c is not None else []
    converged, unsettled, phase_start, rounds, solved = False, "", 0, 0, False
    for outer in range(1, 2 * max_outer + 1):
        if outer - phase_start > max_outer:  # each phase (one noise level; by brightness) has max_outer rounds
            break
        rounds = outer
        w_change = reweight()
        _check_every_frame_has_weight(problem, path.frame_weight())
        # the first round from the start converges (a start can be far off); later ones take a step each —
        # with extra families every round converges (their noise scales are estimated from their χ² too,
        # which an unconverged state would misjudge)
        n_lm = path.solve(star_scale(), sigma_c, family_scales, final=outer == 1 or bool(extra))
        total_iter += n_lm
        solved = True
        chi2_in, n_in = chi2_full_weight()
        t_sq, tr_p = path.tilts(True) if sigma_c is not None else (None, None)
        terms = path.family_terms() if extra else ()
        noise_round = None
        if bn is not None:  # the brightness model's round, with the stars' redundancy of this round
            r_stars = _star_redundancy(n_in, M, 0.0 if sigma_c is None else _tilt_redundancy(tr_p, sigma_c), terms)
            change = bn.update(path.e, path.stars.weight >= 1.0, r_stars / max(2 * n_in, 1))
            noise_round = (change, f"star noise by brightness {np.nanmin(bn.sigma_class):.3f}–"
                                   f"{np.nanmax(bn.sigma_class):.3f} px (changed ≤ {100 * change:.2g} %)")
        vc = _variance_round(outer, n_lm, t_sq, tr_p, sigma_c, sigma_c_history, chi2_in, n_in, M,
                             scale, threshold if robust else None, w_change, terms, family_scales, noise_round)
        log.append(vc.message)
        say(vc.message)
        unsettled = _unsettled(vc, scale, sigma_c, w_change)
        scale, sigma_c, family_scales = vc.scale, vc.sigma_c, vc.family_scales
        if vc.converged and outer > phase_start + 1:
            if bn_wanted and bn is None:  # one noise level settled: now by brightness, from that level
                bn = noise.BrightnessNoise(path.stars.cam, path.stars.brightness, path.base_sigma * scale,
                                           problem.n_cameras)
                scale, phase_start = None, outer
                continue
            converged = True
            break
    if not converged:
        warnings.warn(CalibrationWarning(
            f"{label}: the outer loop stopped after {rounds} rounds, at its limit of {max_outer} rounds per noise "
            f"phase{' (one noise level, then by brightness)' if bn_wanted else ''}, before it settled ({unsettled} in "
            "the last round, against 0.1 % to stop); the result is reported with \"converged\": false (the "
            "summary's verdict says what to do)"), stacklevel=3)
    # the final solve at the final weights and noise levels gives the covariance and σ̂²
    reweight()
    total_iter += path.solve(star_scale(), sigma_c, family_scales)
    chi2, n_in = chi2_full_weight()
    if sigma_c is not None:
        chi2 += float(np.sum(path.tilts(False)[0])) / sigma_c**2
    terms = tuple(path.family_terms(with_redundancy=False)) if extra else ()
    chi2 += sum(t.chi2 for t in terms)
    variance_factor = chi2 / max(2 * n_in + sum(t.n_residuals for t in terms) - M, 1)
    values, P_cam, graph, joint = path.result()
    overall = scale if bn is None else float(np.sqrt(np.mean(star_scale()[path.stars.weight >= 1.0] ** 2)))
    return Fit(problem, path.opts, values, overall, sigma_c, variance_factor, M,
               path.stars.split(path.e_before),
               path.stars.split(path.e), total_iter, rounds, threshold if robust else None, log, extra, P_cam,
               graph, converged, family_scales, terms, joint,
               {k: v.copy() for k, v in path.stars.split(path.stars.weight).items()},
               {k: v.copy() for k, v in path.stars.split(path.stars.sigma_px).items()}, bn)


def _unsettled(vc: _VarianceRound, scale: float, sigma_c, w_change: float) -> str:
    """What still moved in a round of the outer loop, for the warning of one that did not converge."""
    parts = [f"noise scale {100 * abs(vc.scale / scale - 1):.2g} %" if scale is not None else "the noise model"]
    if sigma_c is not None:
        parts.insert(0, f"image motion σ_c {100 * abs(vc.sigma_c / sigma_c - 1):.2g} %")
    parts.append(f"robust weights {w_change:.2g}")
    return "changes: " + ", ".join(parts)


