"""The fast path (batched.py) against the reference path (one CustomFactor per (frame, camera),
solve.levenberg_marquardt, gtsam.Marginals) on small simulated problems: the same residuals and
Jacobians, the same LM steps, the same covariances, the same calibration.

Tolerances: both paths evaluate the same formulas in float64, in a different order (one einsum
over all stars against per-block numpy; Schur complement against GTSAM's elimination of the
whole graph), so they differ by round-off amplified by the conditioning of the normal equations
(the principal-point/tilt near-degeneracy of method.md §5 makes it ~4e6): 1e-12 relative for
residuals and Jacobians, ε × cond × |step| for LM steps, 1e-9 relative for covariances; the
solutions agree far below the convergence threshold of 1e-9 rad."""

import dataclasses

import gtsam
import numpy as np
import pytest

import helpers

from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.estimation import batched as bt
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.estimation.factors import star_residuals
from factorgraph_cal.estimation.solve import _damping_dims, _dim

ARCSEC = np.pi / (180 * 3600)


@pytest.fixture(scope="module")
def problem():
    return helpers.paper_problem()


def options(kind, problem):
    sigma_c = ARCSEC if kind != "no-image-motion" else None
    if kind == "fixed-intrinsics":
        return gr.GraphOptions(False, sigma_c, problem.prior_p.copy())
    return gr.GraphOptions(True, sigma_c, None)


_SOLVED = {}


def perturbed_values(problem, opts, seed=0):
    """Values near the optimum (the Wahba start solved by LM), moved by ~1e-5 rad (rotations),
    0.05 px (principal point), 1″ (image motion): a generic point where the linearization matters."""
    rng = np.random.default_rng(seed)
    key = (opts.free_intrinsics, opts.image_motion_sigma_rad)
    if key not in _SOLVED:
        fg = bt.FastStarGraph(problem, opts)
        st = bt.levenberg_marquardt_fast(fg, fg.state_from_values(gr.initial_values(problem, opts))).state
        _SOLVED[key] = fg.values_from_state(st)
    v = _SOLVED[key]
    out = gtsam.Values()
    for key in v.keys():
        d = _dim(v, key)
        ch = chr(gtsam.Symbol(key).chr())
        if ch in "ac":
            out.insert(key, v.atRot3(key).retract(rng.normal(scale=1e-5, size=3)))
        elif ch == "k":
            out.insert(key, v.atVector(key) + rng.normal(scale=[0.002, 0.05, 0.05, 1e-4, 0.01]))
        else:
            out.insert(key, v.atVector(key) + rng.normal(scale=ARCSEC, size=d))
    return out


KINDS = ["default", "no-image-motion", "fixed-intrinsics"]


@pytest.mark.parametrize("kind", KINDS)
def test_residuals_and_jacobians_match_the_per_block_factor(problem, kind):
    opts = options(kind, problem)
    v = perturbed_values(problem, opts)
    fg = bt.FastStarGraph(problem, opts)
    st = fg.state_from_values(v)
    e, (J_a, J_b, J_p, J_t) = fg.stars.evaluate(st, jacobians=True)
    e_blocks = fg.stars.split(e)
    parts = {name: fg.stars.split(J) for name, J in (("a", J_a), ("b", J_b), ("p", J_p), ("t", J_t)) if J is not None}
    for g, (n, i) in enumerate(fg.stars.keys):
        t = st.t_rad[g] if st.t_rad is not None else None
        e_ref, J_ref = star_residuals(problem.blocks[(n, i)], st.R_enu_vf[n], st.R_vf_cam[i], st.p[i], t,
                                      jacobians=True)
        np.testing.assert_allclose(e_blocks[(n, i)], e_ref, rtol=1e-12, atol=1e-9)  # px; |e| up to ~1e3 px
        for name, J in zip("abpt", J_ref):
            if J is not None:
                np.testing.assert_allclose(parts[name][(n, i)], J, rtol=1e-12, atol=1e-9 * np.max(np.abs(J)))
    assert len(fg.stars.keys) == len(problem.blocks)  # every (frame, camera) block was compared


def reference_step(problem, opts, values, lam):
    graph = gr.build_graph(problem, opts, values)
    linear = graph.linearize(values)
    dims = {key: _dim(values, key) for key in values.keys()}
    damp = _damping_dims(dims, lam)
    for k in range(damp.size()):
        linear.push_back(damp.at(k))
    return graph, linear.optimize()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("lam", [1e-5, 1.0])
def test_lm_step_matches_gtsams_elimination_of_the_whole_graph(problem, kind, lam):
    opts = options(kind, problem)
    v = perturbed_values(problem, opts, seed=1)
    _, delta = reference_step(problem, opts, v, lam)
    fg = bt.FastStarGraph(problem, opts)
    st = fg.state_from_values(v)
    da, dc, dt, _ = fg.solve_step(st, lam)
    ref_a = np.array([delta.at(gr.A(n)) for n in range(problem.n_frames)])
    ref_c = np.concatenate([delta.at(k) for _, _, k in fg.layout.keys]) if fg.layout.keys else np.zeros(0)
    # round-off of two elimination orders: ε × cond × |δ| with the condition number of the reduced system
    # (columns scaled to unit diagonal; ~4e6 with free intrinsics, the principal point/tilt trade) and the
    # step in rad on a direction; ×10 for the accumulation
    S = fg.reduced_system(st, lam)["S"]
    d = np.sqrt(np.diag(S))
    cond = np.linalg.cond(S / np.outer(d, d))
    step = max(np.max(np.abs(ref_a)), np.max(np.abs(ref_c * fg.scale_c)))
    # floors: 1e-12 relative for sums over ~10³ stars, 1e-14 rad absolute (≈ 50 ε of unit-sized rotations
    # composed per star: the two paths measured 2.7e-15 apart on this problem)
    tol_rad = max(max(10 * np.finfo(float).eps * cond, 1e-12) * step, 1e-14)
    assert tol_rad < 1e-9  # a tenth of the convergence threshold or better here
    assert np.max(np.abs(da - ref_a)) <= tol_rad
    assert np.max(np.abs((dc - ref_c) * fg.scale_c), initial=0) <= tol_rad
    if dt is not None:
        ref_t = np.array([delta.at(gr.tilt_key(problem, n, i)) for (n, i) in fg.stars.keys])
        assert np.max(np.abs(dt - ref_t)) <= tol_rad
    # the retraction is GTSAM's (R Exp(δ), p + δ) and the error is graph.error: applied to GTSAM's own step
    new = fg.retract(st, ref_a, ref_c, ref_t if dt is not None else None)
    ref_v = v.retract(delta)
    for n in range(problem.n_frames):
        assert np.max(np.abs(new.R_enu_vf[n] - ref_v.atRot3(gr.A(n)).matrix())) < 1e-14
    assert np.max(np.abs(fg.state_from_values(ref_v).p - new.p)) < 1e-12
    graph = gr.build_graph(problem, opts, v)
    assert fg.error(new) == pytest.approx(graph.error(ref_v), rel=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_covariances_match_gtsam_marginals(problem, kind):
    """Schur complement / GTSAM marginal of the reduced graph against gtsam.Marginals of the full
    nonlinear graph (which relinearizes through the callbacks and eliminates everything)."""
    opts = options(kind, problem)
    v = perturbed_values(problem, opts, seed=2)
    fg = bt.FastStarGraph(problem, opts)
    st = fg.state_from_values(v)
    P_c, tr_t = fg.covariances(st)
    graph = gr.build_graph(problem, opts, v)
    marg = gtsam.Marginals(graph, v)
    keys = [k for _, _, k in fg.layout.keys]
    if keys:
        P_ref = marg.jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
        # relative to the diagonal (the parameters' units differ by orders of magnitude)
        d = np.sqrt(np.outer(np.diag(P_ref), np.diag(P_ref)))
        assert np.max(np.abs(P_c - P_ref) / d) < 1e-9
    if tr_t is not None:
        ref = np.array([np.trace(marg.marginalCovariance(gr.tilt_key(problem, n, i)))
                        for (n, i) in fg.stars.keys])
        np.testing.assert_allclose(tr_t, ref, rtol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_fit_fast_equals_fit_reference(problem, kind):
    """The whole estimator (Huber IRLS with gross rejection, variance components σ_c and noise
    scale, the final solve and covariance) on both paths."""
    opts = options(kind, problem)
    out = {}
    for fast in (True, False):
        out[fast] = cal.fit(problem, opts, fast=fast)
        out[fast] = (out[fast], out[fast].weights, out[fast].camera_covariance())
    (fa, wa, Pa), (fr, wr, Pr) = out[True], out[False]
    assert fa.outer_iterations == fr.outer_iterations
    # the last step of a solve lies at the round-off floor (error change ~1e-13 relative) and may be accepted
    # on one path and rejected on the other: at most one iteration per solve (outer rounds + the final one)
    assert abs(fa.iterations - fr.iterations) <= fr.outer_iterations + 1
    assert fa.scale == pytest.approx(fr.scale, rel=1e-8)
    assert fa.variance_factor == pytest.approx(fr.variance_factor, rel=1e-8)
    if fr.sigma_c_rad is not None:
        assert fa.sigma_c_rad == pytest.approx(fr.sigma_c_rad, rel=1e-7)
    # the two solutions may differ by a last step below the 1e-9 rad threshold (1.5e-5 px at F/a = 15 400 px):
    # first-order quantities of the residuals (their median, the Huber weights thr/|r|) to 1e-4 relative
    # (1.5e-5 px against residuals ≥ 0.15 px); the sums of squares above are stationary there (1e-8)
    assert fa.robust_threshold_px == pytest.approx(fr.robust_threshold_px, rel=1e-4)
    for k in wr:
        np.testing.assert_allclose(wa[k], wr[k], rtol=0, atol=1e-4)
    for n in range(problem.n_frames):
        R = fa.values.atRot3(gr.A(n)).matrix().T @ fr.values.atRot3(gr.A(n)).matrix()
        assert np.max(np.abs(R - np.eye(3))) < 1e-9  # rad: both stop once the last correction is below 1e-9 rad
    for i, kind_, key in gr.camera_keys(problem, fa.options):
        if kind_ == "rot":
            R = fa.values.atRot3(key).matrix().T @ fr.values.atRot3(key).matrix()
            assert np.max(np.abs(R - np.eye(3))) < 1e-9
        else:
            # as the effect on a direction at the sensor corner (graph.key_scale_rad), rad
            d = (fa.values.atVector(key) - fr.values.atVector(key)) * gr.key_scale_rad(problem, key, 5)
            assert np.max(np.abs(d)) < 1e-9
    if Pr.size:
        d = np.sqrt(np.outer(np.diag(Pr), np.diag(Pr)))
        assert np.max(np.abs(Pa - Pr) / d) < 1e-7
    # the residuals reported are the same
    for k in fr.residuals_after:
        # px; rtol for misidentified stars far off the sensor (|e| up to 6e4 px), where a direction error grows
        np.testing.assert_allclose(fa.residuals_after[k], fr.residuals_after[k], rtol=1e-9, atol=1.5e-5)


def test_exp_so3_batch_matches_gtsam():
    rng = np.random.default_rng(4)
    w = np.concatenate([rng.normal(size=(20, 3)), 1e-10 * rng.normal(size=(5, 3)), np.zeros((1, 3))])
    R = bt.exp_so3_batch(w)
    for k in range(len(w)):
        assert np.max(np.abs(R[k] - gtsam.Rot3.Expmap(w[k]).matrix())) < 1e-14


def test_duplicate_ids_are_excluded_and_listed(problem):
    """The same star twice in one (frame, camera): both detections out, each listed (build_problem)."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 24.0
    s = sim.simulate(cfg, seed=6).session
    det = s.detections
    i0 = int(np.flatnonzero(det.identified)[0])
    i1 = next(int(i) for i in np.flatnonzero(det.identified)
              if det.frame[i] == det.frame[i0] and det.camera[i] == det.camera[i0] and i != i0)
    ids = det.star_id.copy()
    ids[i1] = ids[i0]
    s = dataclasses.replace(s, detections=dataclasses.replace(det, star_id=ids))
    det = s.detections
    pb, ex = cal.build_problem(s, am.session_star_directions(s, "full", None))
    key = (int(det.frame[i0]), str(det.camera[i0]), str(det.star_id[i0]))
    assert ex.duplicate_ids == [key, key]
    used_rows = np.concatenate(list(pb.block_rows.values()))
    assert i0 not in used_rows and i1 not in used_rows
    assert pb.n_stars() == int(det.identified.sum()) - 2 - len(ex.beyond_zenith)


def test_star_pairs_are_the_triu_pairs_without_forming_them():
    """rotations._star_pairs: the same hypotheses as indexing np.triu_indices(n, 1) with the fixed-seed
    choice (so solve_wahba_robust is unchanged), for small n (all pairs) and large; at n = 2·10⁵ stars
    (2·10¹⁰ pairs, 320 GB as index arrays) it returns 400 valid pairs."""
    from factorgraph_cal.geometry.rotations import _star_pairs
    for n in (4, 10, 28, 29, 50, 300, 1000):
        i, j = np.triu_indices(n, 1)
        if len(i) > 400:
            pick = np.random.default_rng(0).choice(len(i), 400, replace=False)
            i, j = i[pick], j[pick]
        a, b = _star_pairs(n, 400)
        assert np.array_equal(a, i) and np.array_equal(b, j)
    a, b = _star_pairs(200_000, 400)
    assert len(a) == 400 and np.all((0 <= a) & (a < b) & (b < 200_000))
    assert len(set(zip(a.tolist(), b.tolist()))) == 400


def test_rewhiten_equals_a_fresh_linearization(problem):
    """FastStarGraph.rewhiten (the linearization at the same state for new star weights, from the last
    one's whitened Jacobian) against linearize: the noise scale changed for every star, and besides a few
    stars' robust weights; then every star by its own factor.  Tolerance 1e-12 relative to the largest entry: the same sums in another order."""
    from factorgraph_cal.estimation import stars as sm

    gopt = options("joint", problem)
    stars = sm.StarArrays(problem)
    stars.sigma_px = np.full(len(stars), 0.1)
    fg = bt.FastStarGraph(problem, gopt, stars)
    st = fg.state_from_values(perturbed_values(problem, gopt))
    lin = fg.linearize(st)
    rng = np.random.default_rng(1)
    stars.sigma_px = np.full(len(stars), 0.137)
    some = rng.choice(len(stars), len(stars) // 20, replace=False)
    stars.weight = stars.weight.copy()
    stars.weight[some] = rng.uniform(0.2, 0.9, some.size)
    fg2 = bt.FastStarGraph(problem, gopt, stars)
    re, fresh = fg2.rewhiten(lin), fg2.linearize(st)
    assert re is not None
    for name in ("P", "Hcc", "gc"):
        a, b = getattr(re, name), getattr(fresh, name)
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b)), name
    assert abs(re.error - fresh.error) <= 1e-12 * fresh.error
    stars.weight[:] = rng.uniform(0.2, 0.9, len(stars))  # every star its own factor (the brightness model)
    fg3 = bt.FastStarGraph(problem, gopt, stars)
    re, fresh = fg3.rewhiten(lin), fg3.linearize(st)
    for name in ("P", "Hcc", "gc"):
        a, b = getattr(re, name), getattr(fresh, name)
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b)), name
    assert fg3.rewhiten(lin, max_changed=0.25) is None  # a caller's limit: a fresh pass instead
