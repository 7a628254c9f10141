"""The star factor tested the GTSAM way (style.md): zero error at the truth, analytic Jacobians
against numerical derivatives at and away from the truth, LM recovering the truth from 20° off;
and our LM loop against GTSAM's stock optimizer."""

import gtsam
import numpy as np
import pytest

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.estimation.factors import StarBlock, StarFactorKeys, star_factor, star_residuals
from factorgraph_cal.estimation.stars import StarArrays, State, exp_so3_batch
from factorgraph_cal.geometry.camera import CAMERA_MODEL
from factorgraph_cal.estimation.solve import levenberg_marquardt

KEYS = [(gr.A(0), 3), (gr.C(1), 3), (gr.K(1), 5), (gr.T(4), 2)]
STEPS = {gr.A(0): [1e-6] * 3, gr.C(1): [1e-6] * 3, gr.K(1): [1e-5, 1e-4, 1e-4, 1e-6, 1e-6], gr.T(4): [1e-7] * 2}


def make_block(rng, cam, R, C, k=10, noise_rad=0.0):
    x, y = rng.uniform(-0.5, 2047.5, k), rng.uniform(-0.5, 2047.5, k)
    s_enu = (cm.raster_to_direction(x, y, cam) @ C.T) @ R.T
    s_enu = s_enu + rng.normal(scale=noise_rad, size=s_enu.shape)
    s_enu /= np.linalg.norm(s_enu, axis=1, keepdims=True)
    return StarBlock(x, y, s_enu, np.full(k, 0.1), cam.pixel_size_mm)


def values_at(R, C, p, t):
    v = gtsam.Values()
    v.insert(gr.A(0), gtsam.Rot3(R))
    v.insert(gr.C(1), gtsam.Rot3(C))
    v.insert(gr.K(1), np.asarray(p, dtype=float))
    v.insert(gr.T(4), np.asarray(t, dtype=float))
    return v


def numerical_jacobian(factor, values):
    """Central differences through Values.retract (the right perturbation GTSAM uses)."""
    cols = []
    for key, d in KEYS:
        for j in range(d):
            h = STEPS[key][j]
            pair = []
            for sign in (+1, -1):
                delta = gtsam.VectorValues()
                for k2, d2 in KEYS:
                    z = np.zeros(d2)
                    if k2 == key:
                        z[j] = sign * h
                    delta.insert(k2, z)
                pair.append(factor.unwhitenedError(values.retract(delta)))
            cols.append((pair[0] - pair[1]) / (2 * h))
    return np.array(cols).T


@pytest.fixture
def scene():
    rng = np.random.default_rng(3)
    cam = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.004, 0.2, 6.9e-3)
    R = ro.exp_so3(rng.normal(size=3))
    C = ro.exp_so3(np.radians(25) * rng.normal(size=3) / 1.7)
    return rng, cam, R, C


def test_zero_error_at_the_truth(scene):
    rng, cam, R, C = scene
    block = make_block(rng, cam, R, C)
    f = star_factor(block, StarFactorKeys(gr.A(0), gr.C(1), gr.K(1), gr.T(4)))
    assert np.max(np.abs(f.unwhitenedError(values_at(R, C, cam.vector, [0.0, 0.0])))) < 1e-8  # px × 10


@pytest.mark.parametrize("away", [False, True])
def test_analytic_jacobians_match_numerical_derivatives(scene, away):
    rng, cam, R, C = scene
    block = make_block(rng, cam, R, C, noise_rad=1e-4)
    f = star_factor(block, StarFactorKeys(gr.A(0), gr.C(1), gr.K(1), gr.T(4)))
    if away:  # 0.5° and a few px from the truth, with image motion
        v = values_at(R @ ro.exp_so3([0.005, -0.004, 0.006]), C @ ro.exp_so3([-0.003, 0.002, 0.001]),
                      cam.vector + [0.05, 2.0, -1.5, 0.002, 0.1], [2e-5, -3e-5])
    else:
        v = values_at(R, C, cam.vector, [0.0, 0.0])
    linear = f.linearize(v)  # keep it alive: getA() views its memory
    J = np.array(linear.getA())
    J_num = numerical_jacobian(f, v)
    # 1e-5 relative: the central differences' own error reaches 4e-6 in the stiffest column, and the
    # first-order treatment of the image-motion tilt (|t| ≈ 4e-5 rad away from the truth) adds less than that
    # (measured 4e-6 at most away from the truth, 2e-8 elsewhere at the truth)
    scale = np.max(np.abs(J_num), axis=0)
    assert np.all(np.max(np.abs(J - J_num), axis=0) <= 1e-5 * scale + 1e-9)


def test_lm_recovers_the_truth_from_20_degrees_off():
    """Two cameras, 20 frames: frame attitudes and the second camera's orientation start 20° off."""
    rng = np.random.default_rng(11)
    cam = cm.Intrinsics(106.0, 1023.5, 1023.5, 0.0, 0.0, 6.9e-3)
    C_true = ro.matrix_from_ypr_deg([10, 25, -5])
    graph, values, truth = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    for n in range(20):
        R = ro.exp_so3(rng.normal(size=3))
        truth[n] = R
        for i, C in ((0, np.eye(3)), (1, C_true)):
            b = make_block(rng, cam, R, C, k=12)
            graph.add(star_factor(b, StarFactorKeys(gr.A(n), None if i == 0 else gr.C(1), None, None, cam.vector)))
        values.insert(gr.A(n), gtsam.Rot3(R @ ro.exp_so3(np.radians(20) * np.array([0.6, -0.5, 0.62]))))
    values.insert(gr.C(1), gtsam.Rot3(C_true @ ro.exp_so3(np.radians(20) * np.array([-0.3, 0.8, 0.52]))))
    res = levenberg_marquardt(graph, values)
    assert res.converged
    assert ro.angle_rad(C_true.T @ res.values.atRot3(gr.C(1)).matrix()) < 1e-9
    assert max(ro.angle_rad(truth[n].T @ res.values.atRot3(gr.A(n)).matrix()) for n in truth) < 1e-9


def test_our_lm_matches_gtsams_optimizer():
    rng = np.random.default_rng(2)
    cam = cm.Intrinsics(106.0, 1023.5, 1023.5, 0.001, 0.0, 6.9e-3)
    C_true = ro.matrix_from_ypr_deg([0, 25, 0])
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for n in range(10):
        R = ro.exp_so3(rng.normal(size=3))
        for i, C in ((0, np.eye(3)), (1, C_true)):
            b = make_block(rng, cam, R, C, k=15, noise_rad=5e-6)
            graph.add(star_factor(b, StarFactorKeys(gr.A(n), None if i == 0 else gr.C(1), gr.K(i), None)))
        values.insert(gr.A(n), gtsam.Rot3(R @ ro.exp_so3([1e-3, -2e-3, 1e-3])))
    values.insert(gr.C(1), gtsam.Rot3(C_true @ ro.exp_so3([2e-3, 1e-3, -1e-3])))
    for i in (0, 1):
        values.insert(gr.K(i), cam.vector + [0.02, 0.5, -0.5, 0.0, 0.0])
        graph.add(gtsam.PriorFactorVector(gr.K(i), cam.vector, gtsam.noiseModel.Diagonal.Sigmas([0.05, 1, 1, 0.05, 5])))
    ours = levenberg_marquardt(graph, values).values
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    stock = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    assert graph.error(ours) == pytest.approx(graph.error(stock), rel=1e-9)
    assert ro.angle_rad(ours.atRot3(gr.C(1)).matrix().T @ stock.atRot3(gr.C(1)).matrix()) < 1e-10
    np.testing.assert_allclose(ours.atVector(gr.K(1)), stock.atVector(gr.K(1)), rtol=0, atol=1e-8)
    m1, m2 = gtsam.Marginals(graph, ours), gtsam.Marginals(graph, stock)
    np.testing.assert_allclose(m1.marginalCovariance(gr.C(1)), m2.marginalCovariance(gr.C(1)), rtol=1e-6)


def test_behind_the_camera_stars_carry_no_weight(scene):
    rng, cam, R, C = scene
    block = make_block(rng, cam, R, C, k=5)
    block.s_enu[2] *= -1  # a misidentified star on the other side of the sky
    f = star_factor(block, StarFactorKeys(gr.A(0), gr.C(1), gr.K(1), gr.T(4)))
    e = f.unwhitenedError(values_at(R, C, cam.vector, [0, 0]))
    assert np.all(np.isfinite(e)) and np.all(e[4:6] == 0)


def _two_camera_problem(rng, cam, R_enu_vf, C):
    """Frames at the attitudes ``R_enu_vf``, 6 stars per (frame, camera), the second camera at ``C``."""
    blocks = {}
    for n, Rn in enumerate(R_enu_vf):
        for i, Ci in ((0, np.eye(3)), (1, C)):
            blocks[(n, i)] = make_block(rng, cam, Rn, Ci, k=6, noise_rad=1e-5)
    blocks[(1, 1)].s_enu[2] *= -1  # behind the camera: NaN residual, weight 0 in the whitened system
    return gr.Problem(camera_ids=("a", "b"), reference=0, frame_numbers=np.arange(len(R_enu_vf)), blocks=blocks,
                      block_rows={}, pixel_size_mm=np.full(2, cam.pixel_size_mm), prior_p=np.tile(cam.vector, (2, 1)),
                      prior_p_sigma=np.tile([0.1, 1.0, 1.0, 0.01, 0.1], (2, 1)),
                      nominal_R_vf_cam=np.array([np.eye(3), C]), nominal_sigma_rad=np.full(2, 0.01),
                      sensor_px=np.tile([2048, 2048], (2, 1)))


def test_reference_and_fast_paths_are_the_one_measurement_equation(scene):
    """factors.star_residuals (per block) and stars.StarArrays (all stars, columns written into X) both call
    CAMERA_MODEL: equal residuals (NaN behind the camera in both) and Jacobians, to rounding (1e-12 of each
    Jacobian's largest entry: the two chain the same products in another order); whitened, the star behind
    the camera has zero rows."""
    rng, cam, R, C = scene
    R_enu_vf = np.array([R @ ro.exp_so3(rng.normal(scale=0.3, size=3)) for _ in range(3)])
    problem = _two_camera_problem(rng, cam, R_enu_vf, C)
    sa = StarArrays(problem)
    R_enu_vf = R_enu_vf @ exp_so3_batch(rng.normal(scale=1e-3, size=(3, 3)))  # away from the truth
    p = problem.prior_p + [[0.05, 2.0, -1.5, 0.002, 0.1], [-0.03, -1.0, 0.5, -0.001, 0.05]]
    t_rad = rng.normal(scale=3e-5, size=(len(sa.keys), 2))
    st = State(R_enu_vf, problem.nominal_R_vf_cam.copy(), p, t_rad)
    e, J = sa.evaluate(st, jacobians=True)
    assert J[2].shape == (len(sa), 2, CAMERA_MODEL.dim)
    for g, key in enumerate(sa.keys):
        n, i = key
        rows = slice(sa.start[g], sa.start[g] + sa.sizes[g])
        e_ref, J_ref = star_residuals(problem.blocks[key], R_enu_vf[n], st.R_vf_cam[i], p[i], t_rad[g], True)
        # px, NaN in the same places: the two rotation chains round s differently, ~1e-16 rad × F/a ≈ 1.5e4 px/rad
        # is ~1e-12 px (measured 2e-12); 1e-9 px leaves room and is still far below any effect (σ = 0.1 px)
        np.testing.assert_allclose(e[rows], e_ref, rtol=0, atol=1e-9)
        for J_fast, J_slow in zip(J, J_ref):
            ok = np.isfinite(e_ref).all(axis=1)
            scale = np.max(np.abs(J_slow[ok]))
            assert np.max(np.abs(J_fast[rows][ok] - J_slow[ok])) <= 1e-12 * scale
    assert np.isnan(e[sa.start[sa.keys.index((1, 1))] + 2]).all()
    X = np.empty((len(sa), 2, 5 + 3 + CAMERA_MODEL.dim + 1))
    sa._evaluate(st, X, sa.whitening())
    bad = ~np.isfinite(e).all(axis=1)
    assert bad.sum() == 1 and not X[bad].any() and np.isfinite(X).all()
    w = sa.whitening()[~bad]
    np.testing.assert_allclose(X[~bad, :, -1], -e[~bad] * w[:, None], rtol=1e-15)
