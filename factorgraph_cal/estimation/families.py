"""Extra factor families (graph.FactorFamily) and their bookkeeping in the estimator.

A family brings variables (graph.FamilyVariable) and GTSAM factors on them, on frame attitudes
``A(n)`` and on the camera keys.  Both solvers take them: the reference path adds the factors to
its graph; the fast path (batched.py) linearizes them with GTSAM at each iterate and folds them into
its reduced system (reduced_graph_with_families): every frame is still eliminated in numpy, a frame
a family touches gets its attitude back as the elimination's conditional written as a factor, and
GTSAM's sparse elimination takes the families' factors (a chain of consecutive frames is banded).

The bookkeeping of the outer loop (method.md §6), for a family f with m_f residuals and u_f
variables:

* parameters: M = M_stars + Σ u_f;
* redundancy of a family with its own variance component: Förstner's
  ``r_f = m_f − Σ_k tr(A_kᵀ A_k P_k)`` over its linearized factors k (whitened Jacobian A_k,
  joint marginal covariance P_k of the factor's keys), and its noise scale
  ``s_f² ← s_f² χ²_f / r_f``; a family with fixed noise is taken to carry its own variables
  (``r_f = m_f − u_f``);
* the stars' redundancy ``r_stars = 2R + Σ m_f − M − r_t − Σ r_f`` (r_t: the image-motion priors');
* the variance factor ``σ̂² = (χ²_stars + χ²_t + Σ χ²_f) / (2R + Σ m_f − M)``.

:class:`RelativeRotationFamily` is the family of a second sensor on the same base that reports its
own attitude increments between consecutive frames — the test family of the fast path's family
interface, and the shape of the gyro factors of the IMU alignment (method.md §10): its variable is
the sensor's mounting ``R_vf_mf``, its factors link consecutive frames.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import gtsam
import numpy as np

from factorgraph_cal.estimation import chain_covariance as cc
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry.rotations import skew

# ============================================================================ bookkeeping


@dataclass(frozen=True)
class FamilyTerms:
    """What one family adds to the outer loop's sums at a solution."""

    name: str
    chi2: float  # Σ |whitened residual|² of its factors
    n_residuals: int  # m_f
    n_variables: int  # u_f
    redundancy: float  # r_f
    own_noise: bool  # its noise scale is a variance component of its own


def residual_dim(graph: gtsam.NonlinearFactorGraph) -> int:
    return int(sum(graph.at(k).dim() for k in range(graph.size())))


def variable_dims(families, problem, options) -> int:
    return int(sum(v.dim for fam in families for v in fam.variables(problem, options)))


def redundancy(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, joint_marginal) -> float:
    """Förstner's redundancy of the factors of ``graph`` at ``values``: ``m − Σ_k tr(A_kᵀ A_k P_k)``,
    ``joint_marginal(keys)`` giving the joint marginal covariance of a factor's keys (in their order)."""
    lin = graph.linearize(values)
    m, absorbed = 0, 0.0
    for k in range(lin.size()):
        f = lin.at(k)
        A, _ = f.jacobian()  # whitened, columns in the factor's key order
        m += A.shape[0]
        P = joint_marginal(list(f.keys()))
        absorbed += float(np.sum((A @ P) * A))  # tr(A P Aᵀ)
    return m - absorbed


def family_terms(fam, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, problem, options,
                 joint_marginal=None, chain=None) -> FamilyTerms:
    """χ², m_f, u_f and r_f of one family's ``graph`` (built at its current noise scale) at ``values``;
    ``joint_marginal`` is needed only for the exact r_f of a family with its own variance component
    (without it r_f = m_f − u_f, enough for the variance factor, which needs no r_f); ``chain`` (the fast
    path's chain_covariance.ChainCovariance, when it has one): r_f = m_f − tr(P H_f) in one pass instead
    of a joint marginal per factor (the same number).  A family with ``outlier_terms(problem, values)``
    (χ², residual count of its down-weighted rows) has them left out of χ²_f and m_f, as the down-weighted
    stars are of the stars' variance component."""
    m = residual_dim(graph)
    u = int(sum(v.dim for v in fam.variables(problem, options)))
    chi2 = 2.0 * float(graph.error(values))
    if hasattr(fam, "outlier_terms"):  # rows its robust loss down-weighted count as outliers, as stars do
        chi2_out, m_out = fam.outlier_terms(problem, values)
        chi2, m = chi2 - chi2_out, m - m_out
    r = float(m - u)
    if fam.own_noise and joint_marginal is not None:
        absorbed = cc.trace_with(chain, graph.linearize(values)) if chain is not None else None
        r = m - absorbed if absorbed is not None else redundancy(graph, values, joint_marginal)
    return FamilyTerms(fam.name, chi2, m, u, r, bool(fam.own_noise))


# ============================================================================ on the fast path


def reduced_graph_with_families(fg, red, st, lam, fam_lin, calibration_key) -> gtsam.GaussianFactorGraph:
    """The fast path's reduced system (batched.FastStarGraph ``fg``) with extra families, on one variable
    ``calibration_key`` (Z(0)) holding the whole calibration vector δc (Mc), the families' variables and
    the frames they touch.  Every frame is eliminated as
    without families (the same S, g_c); a touched frame n gets back its attitude as the conditional
    of that elimination written as a factor, ``‖L_nᵀ (δa_n + H_aa⁻¹ H_ac δc) − L_n⁻¹ g_a‖²`` with
    ``H_aa = L_n L_nᵀ`` (damped): its information ``[[H_aa, H_ac], [H_ca, H_ca H_aa⁻¹ H_ac]]`` adds back
    exactly what the elimination took from S, so the sum is the frame's star information.  Then the
    priors and the families' linearized factors, their camera keys mapped into Z's columns."""
    Mc = fg.layout.Mc
    gfg = gtsam.GaussianFactorGraph()
    unit = gtsam.noiseModel.Unit.Create
    if Mc:
        gfg.push_back(gtsam.HessianFactor(calibration_key, red["S"], red["gc"], 0.0))
        for lf in (fg.priors.linearize(fg._calibration_values(st)), fam_lin):
            if lf is fam_lin and not fg.families_on_cameras:  # nothing to map: the graph as it is
                gfg.push_back(lf)
                continue
            for k in range(lf.size()):
                gfg.push_back(_into_calibration_key(fg, lf.at(k), calibration_key))
        if lam > 0:
            gfg.add(calibration_key, np.sqrt(lam) * np.eye(Mc), np.zeros(Mc), unit(Mc))
    else:
        gfg.push_back(fam_lin)
    L = np.linalg.cholesky(red["Haa"][fg.touched_frames])  # H_aa = L Lᵀ
    Lt = np.swapaxes(L, 1, 2)
    b = np.linalg.solve(L, red["ga"][fg.touched_frames][..., None])[..., 0]  # L⁻¹ g_a
    W = Lt @ (red["Haa_inv"][fg.touched_frames] @ red["Hac"][fg.touched_frames][:, :, :Mc])  # Lᵀ H_aa⁻¹ H_ac
    for j, n in enumerate(fg.touched_frames):
        if Mc:
            gfg.add(gr.A(int(n)), Lt[j], calibration_key, W[j], b[j], unit(3))
        else:
            gfg.add(gr.A(int(n)), Lt[j], b[j], unit(3))
    if lam > 0:
        root = np.sqrt(lam)
        for v in fg.fam_vars:
            gfg.add(v.key, root * np.eye(v.dim), np.zeros(v.dim), unit(v.dim))
    return gfg

def _into_calibration_key(fg, f, calibration_key):
    """A linear factor with its camera keys replaced by the one calibration variable Z(0)."""
    lay = fg.layout
    cols = {key: (off, d) for (_, _, key), off, d in zip(lay.keys, lay.offsets, lay.dims)}
    keys = list(f.keys())
    if not any(k in cols for k in keys):
        return f
    A, b = f.jacobian()  # whitened
    terms, Az, pos = [], np.zeros((A.shape[0], lay.Mc)), 0
    for k in keys:
        d = cols[k][1] if k in cols else fg._dims_of(k)
        if k in cols:
            Az[:, cols[k][0]:cols[k][0] + d] = A[:, pos:pos + d]
        else:
            terms += [k, A[:, pos:pos + d]]
        pos += d
    terms += [calibration_key, Az]
    if len(terms) > 6:
        raise ValueError("a factor of an extra family on camera keys and more than two other variables: "
                         "the fast path takes at most two besides the cameras; use fast=False")
    return gtsam.JacobianFactor(*terms, b, gtsam.noiseModel.Unit.Create(A.shape[0]))


# ============================================================================ a family linking consecutive frames


def right_jacobian_inverse(theta: np.ndarray) -> np.ndarray:
    """``J_r⁻¹(θ) = I + ½[θ×] + (1/θ² − (1 + cos θ)/(2θ sin θ)) [θ×]²`` (SO(3))."""
    th = float(np.linalg.norm(theta))
    W = skew(theta)
    if th < 1e-6:
        return np.eye(3) + 0.5 * W + W @ W / 12.0
    return np.eye(3) + 0.5 * W + (1.0 / th**2 - (1 + np.cos(th)) / (2 * th * np.sin(th))) * (W @ W)


def relative_rotation_error(dR_meas, R_a, R_b, R_vf_mf, jacobians: bool = False):
    """``e = Log(ΔR_measᵀ Qᵀ R_aᵀ R_b Q)`` (rad), Q = R_vf_mf, R_a, R_b = R_enu_vf of two frames: the
    sensor's measured increment against the one the attitudes predict.  With right perturbations
    (R ⊕ δ = R Exp(δ)), M = Qᵀ R_aᵀ R_b Q:
    ``∂e/∂a = −J_r⁻¹ Mᵀ Qᵀ``, ``∂e/∂b = J_r⁻¹ Qᵀ``, ``∂e/∂q = J_r⁻¹ (I − Mᵀ)``."""
    Q = R_vf_mf
    M = Q.T @ R_a.T @ R_b @ Q
    e = gtsam.Rot3.Logmap(gtsam.Rot3(dR_meas.T @ M))
    if not jacobians:
        return e, None
    Jri = right_jacobian_inverse(e)
    return e, (-Jri @ M.T @ Q.T, Jri @ Q.T, Jri @ (np.eye(3) - M.T))


gr.register_key("r", "mounting R_vf_mf of a relative-rotation sensor", 3, "relative rotations")
MF = gtsam.symbol_shorthand.R  # MF(0): the mounting R_vf_mf


class RelativeRotationFamily(gr.FactorFamily):
    """A second sensor (frame MF) on the base reports its attitude increment between session frames,
    ``ΔR_mf = R_enu_mf,aᵀ R_enu_mf,b`` with ``R_enu_mf = R_enu_vf R_vf_mf``, with isotropic noise
    ``sigma_rad`` per axis; the unknown mounting ``R_vf_mf`` has a prior at ``nominal`` of
    ``prior_sigma_rad``.  ``increments``: {(frame a, frame b): ΔR (3×3)} in session frame numbers;
    pairs whose frames are not both calibrated are left out."""

    name = "relative rotations"

    def __init__(self, increments: dict, sigma_rad: float, nominal: np.ndarray = np.eye(3),
                 prior_sigma_rad: float = 0.05, own_noise: bool = False):
        self.increments = {(int(a), int(b)): np.asarray(dR, dtype=float) for (a, b), dR in increments.items()}
        self.sigma_rad, self.prior_sigma_rad = float(sigma_rad), float(prior_sigma_rad)
        self.nominal = np.asarray(nominal, dtype=float)
        self.own_noise = own_noise

    def variables(self, problem, options):
        return [gr.FamilyVariable(MF(0), "R_vf_mf", gtsam.Rot3(self.nominal), (1.0, 1.0, 1.0),
                                  ("rot_x", "rot_y", "rot_z"))]

    def factors(self, problem, options, sigma_scale=1.0):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorRot3(MF(0), gtsam.Rot3(self.nominal),
                                    gtsam.noiseModel.Isotropic.Sigma(3, self.prior_sigma_rad)))
        index = {int(f): n for n, f in enumerate(problem.frame_numbers)}
        noise = gtsam.noiseModel.Isotropic.Sigma(3, self.sigma_rad * sigma_scale)
        for (fa, fb), dR in sorted(self.increments.items()):
            if fa in index and fb in index:
                g.add(_relative_rotation_factor(gr.A(index[fa]), gr.A(index[fb]), MF(0), dR, noise))
        return g


def _relative_rotation_factor(ka: int, kb: int, kq: int, dR: np.ndarray, noise) -> gtsam.CustomFactor:
    def error(this, values, H):
        e, J = relative_rotation_error(dR, values.atRot3(ka).matrix(), values.atRot3(kb).matrix(),
                                       values.atRot3(kq).matrix(), jacobians=H is not None)
        if H is not None:
            H[0], H[1], H[2] = J
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector([ka, kb, kq]), error)


# ============================================================================ factors evaluated together


class BatchedFactors:
    """Many factors of one kind (rows) as GTSAM CustomFactors whose errors and Jacobians are computed for
    all rows at once — ``evaluate(inputs, jacobians)`` with ``inputs`` {key: value as an array (a Rot3's
    matrix)} giving e (N, m) and, if asked, one (N, m, d) Jacobian per key position of the rows — the first
    time a row asks at a point; every other row then takes its part, once, if its own keys hold the same
    values (else it computes again: a row is never answered from another point).

    The rows are whitened here, ``(W e, W J) / scale`` with ``W = L⁻¹`` of each row's covariance
    ``L Lᵀ`` (``covariances``, (N, m, m)), and their CustomFactors have unit noise: the same factors then
    serve every round of the outer loop, ``set_scale`` giving the family's current noise scale (a graph
    holding them is evaluated at the latest scale)."""

    def __init__(self, row_keys: list, rotation_keys: set, evaluate, covariances: np.ndarray):
        self.row_keys = [list(k) for k in row_keys]
        self.rotation_keys = set(rotation_keys)
        self.evaluate = evaluate
        self.keys = sorted({k for row in self.row_keys for k in row})
        self.inputs, self.e, self.J, self._at = None, None, None, None
        self.fresh = np.zeros(len(self.row_keys), dtype=bool)
        self.W = np.linalg.inv(np.linalg.cholesky(np.asarray(covariances, dtype=float)))
        self.scale = 1.0
        self.weights = np.ones(len(self.row_keys))  # robust (IRLS) weights, set by the outer loop
        self._factors = None

    def set_scale(self, scale: float) -> None:
        if scale != self.scale:
            self.scale = float(scale)
            self.fresh[:] = False

    def set_weights(self, weights: np.ndarray) -> None:
        if not np.array_equal(weights, self.weights):
            self.weights = np.asarray(weights, dtype=float).copy()
            self.fresh[:] = False

    def normalized_residuals(self, values) -> np.ndarray:
        """|W e| / scale per row at ``values``, without the robust weights (the Mahalanobis norm, in σ)."""
        e, _ = self.evaluate({k: self._read(values, k) for k in self.keys}, False)
        return np.linalg.norm(np.einsum("nij,nj->ni", self.W, e), axis=1) / self.scale

    def _read(self, values, key) -> np.ndarray:
        return values.atRot3(key).matrix() if key in self.rotation_keys else values.atVector(key)

    def _compute(self, values, jacobians: bool) -> None:
        self.inputs = {k: self._read(values, k) for k in self.keys}
        e, J = self.evaluate(self.inputs, jacobians)
        Ws = self.W * (np.sqrt(self.weights) / self.scale)[:, None, None]
        self.e = np.einsum("nij,nj->ni", Ws, e)
        self.J = None if J is None else [Ws @ Jk for Jk in J]
        self.fresh[:] = True
        try:
            self._at = weakref.ref(values)
        except TypeError:
            self._at = None

    def _answers(self, j: int, values, jacobians: bool) -> bool:
        if not self.fresh[j] or (jacobians and self.J is None):
            return False
        if self._at is not None and self._at() is values:
            # the very Values object of this pass (alive since: the same wrapper, so the same C++ object;
            # a pass evaluates every row once, so a row is fresh only within the pass that computed it)
            return True
        return all((self._read(values, k) == self.inputs[k]).all() for k in self.row_keys[j])

    def factors(self) -> list:
        """One gtsam.CustomFactor per row (unit noise: the rows are whitened), made once."""
        if self._factors is None:
            self._factors = [gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(self.W.shape[1]), gtsam.KeyVector(keys),
                                                self._callback(j)) for j, keys in enumerate(self.row_keys)]
        return self._factors

    def _callback(self, j: int):
        def error(this, values, H):
            if not self._answers(j, values, H is not None):
                self._compute(values, H is not None)
            self.fresh[j] = False
            if H is not None:
                for p, J in enumerate(self.J):
                    H[p] = J[j]
            return self.e[j]

        return error


class PerProblem:
    """A family's rows (increments, intervals) for the frames of a problem: given rows — those whose
    frames ``a`` and ``b`` are both in it — or a function of the problem, called once per set of frames
    (so that a calibration that leaves frames out links the frames it keeps)."""

    def __init__(self, rows_or_function):
        self._function = rows_or_function if callable(rows_or_function) else None
        self.rows = [] if callable(rows_or_function) else list(rows_or_function)
        self._cache: dict = {}

    def of(self, problem) -> list:
        if self._function is None:
            return [r for r in self.rows if r.a < problem.n_frames and r.b < problem.n_frames]
        key = tuple(int(f) for f in problem.frame_numbers)
        if key not in self._cache:
            self._cache = {key: self._function(problem)}
        return self._cache[key]


ROBUST_K = 4.0  # Huber threshold of a batched row's Mahalanobis residual, σ (the stars': 4 × their robust σ)


class RobustRows:
    """The stars' robust loss for a family whose rows are one BatchedFactors (``self.batch(problem)``):
    the outer loop calls ``reweight`` after each solve (Huber weights ``min(1, k / d)`` on each row's
    Mahalanobis residual d, in σ at the family's noise scale, k = ROBUST_K) and family_terms
    ``outlier_terms`` (the down-weighted rows left out of the family's variance component)."""

    def add_rows(self, graph: gtsam.NonlinearFactorGraph, problem, sigma_scale: float) -> None:
        """Add the problem's rows (their factors made once) to ``graph`` at the round's noise scale."""
        batch = self.batch(problem)
        if batch is not None:
            batch.set_scale(sigma_scale)
            for factor in batch.factors():
                graph.add(factor)

    def reweight(self, problem, values, sigma_scale: float) -> float:
        """Set the rows' weights at ``values``; the largest change of a weight."""
        batch = self.batch(problem)
        if batch is None:
            return 0.0
        batch.set_scale(sigma_scale)
        w = np.minimum(1.0, ROBUST_K / np.maximum(batch.normalized_residuals(values), 1e-300))
        change = float(np.max(np.abs(w - batch.weights)))
        batch.set_weights(w)
        return change

    def outlier_terms(self, problem, values) -> tuple[float, int]:
        """(χ², residual count) of the rows the robust loss down-weighted (weight < 1), at ``values``
        (their weighted whitened residuals, as in the graph's error)."""
        batch = self.batch(problem)
        if batch is None or np.all(batch.weights >= 1.0):
            return 0.0, 0
        out = batch.weights < 1.0
        d = batch.normalized_residuals(values)
        return float(np.sum(batch.weights[out] * d[out] ** 2)), batch.W.shape[1] * int(out.sum())
