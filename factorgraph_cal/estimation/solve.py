"""Levenberg–Marquardt around ``graph.linearize`` (performance-notes.md §1), and marginals.

Each iteration linearizes the graph at the current values (the Python callbacks
run from Python, which GTSAM's own optimizer makes slow as graphs grow), adds
the damping ``λ I`` on every variable, solves the sparse linear system by
GTSAM's elimination, and accepts the step if the error decreases (λ ← λ/10),
otherwise rejects it (λ ← 10 λ).  It stops when the largest correction, expressed
as its effect on a direction in rad, is below ``tol_rad`` (1e-9 rad as in the
source method), or the relative decrease of the error is below ``rel_tol``.  A step
below ``tol_rad`` that does not decrease the error also ends the loop: at the optimum
the error's change is round-off, and raising λ further only wastes iterations.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorgraph_cal.errors import IndeterminateError


@dataclass
class Iteration:
    iteration: int
    error: float  # 0.5 Σ whitened residual²
    lambda_: float
    max_correction_rad: float
    accepted: bool


@dataclass
class SolveResult:
    values: gtsam.Values
    iterations: list = field(default_factory=list)
    converged: bool = False

    @property
    def n_iterations(self) -> int:
        return sum(1 for it in self.iterations if it.accepted)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, *, scale=None,
                        tol_rad: float = 1e-9, rel_tol: float = 1e-12, max_iterations: int = 100,
                        lambda_initial: float = 1e-5, log=None, max_accepted: int | None = None) -> SolveResult:
    """Minimize ``graph.error`` from ``values``; ``scale(key, dim)`` turns a key's tangent correction
    into rad on a direction (default: 1).  ``max_accepted``: stop after that many accepted steps (the
    outer loop's intermediate solves)."""
    values = gtsam.Values(values)
    dims = {key: _dim(values, key) for key in values.keys()}
    scales = {key: (scale(key, d) if scale else np.ones(d)) for key, d in dims.items()}
    err = graph.error(values)
    lam = lambda_initial
    out = SolveResult(values)
    for it in range(1, max_iterations + 1):
        linear = graph.linearize(values)
        damp = _damping_dims(dims, lam)
        for i in range(damp.size()):
            linear.push_back(damp.at(i))
        delta = linear.optimize()
        max_corr = max(float(np.max(np.abs(delta.at(k) * scales[k]))) for k in dims)
        candidate = values.retract(delta)
        new_err = graph.error(candidate)
        accepted, lam, stop = lm_step_outcome(out, it, err, new_err, lam, max_corr, tol_rad, rel_tol, log)
        if accepted:
            values, err = candidate, new_err
        if stop or (max_accepted is not None and out.n_iterations >= max_accepted):
            break
    out.values = values
    return out


def lm_step_outcome(out, it: int, err: float, new_err: float, lam: float, max_corr: float,
                    tol_rad: float, rel_tol: float, log=None) -> tuple[bool, float, bool]:
    """The Levenberg–Marquardt bookkeeping shared by every solve path: record iteration ``it`` in
    ``out.iterations``, accept the step if the error did not grow, and update λ (÷10 on acceptance,
    ×10 on rejection).  Stop (``out.converged``) when an accepted step's largest correction is below
    ``tol_rad`` or the error decreased by less than ``rel_tol`` relative, or when a rejected step is
    below ``tol_rad`` already (rejecting it is round-off); stop unconverged when λ exceeds 1e12.
    Returns ``(accepted, λ, stop)``."""
    accepted = new_err <= err
    out.iterations.append(Iteration(it, new_err if accepted else err, lam, max_corr, accepted))
    if log:
        log(f"LM {it:3d}: error {new_err if accepted else err:.6e}  λ {lam:.1e}  "
            f"max correction {max_corr:.2e} rad  {'accepted' if accepted else 'rejected'}")
    if accepted:
        rel = (err - new_err) / max(err, 1e-300)
        out.converged = max_corr < tol_rad or rel < rel_tol
        return True, max(lam / 10.0, 1e-12), out.converged
    if max_corr < tol_rad:
        out.converged = True
        return False, lam, True
    lam *= 10.0
    return False, lam, lam > 1e12


def _dim(values: gtsam.Values, key: int) -> int:
    try:
        return int(values.atVector(key).size)
    except RuntimeError:
        return 3  # Rot3


def _damping_dims(dims: dict, lam: float) -> gtsam.GaussianFactorGraph:
    damp = gtsam.GaussianFactorGraph()
    root = np.sqrt(lam)
    for key, d in dims.items():
        damp.add(gtsam.JacobianFactor(key, root * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d)))
    return damp


def marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Marginals:
    """``gtsam.Marginals``, with GTSAM's indeterminate-system exception turned into an
    :class:`IndeterminateError` that carries the key it names."""
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as exc:
        m = re.search(r"Indeterminate linear system detected while working near variable\s+(\d+)", str(exc))
        if m is None:
            raise
        key = int(m.group(1))
        raise IndeterminateError(key, f"the linear system is singular near {gtsam.DefaultKeyFormatter(key)}") from None


def joint_covariance(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[int]) -> np.ndarray:
    """The joint marginal covariance of ``keys`` (in their order, tangent spaces concatenated)."""
    if not keys:
        return np.zeros((0, 0))
    return marginals(graph, values).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
