"""Camera model: round trips, analytic Jacobians against numerical derivatives, OpenCV cross-checks."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from factorgraph_cal.geometry import camera as cm

# Star cameras: 1k–4k sensors, 5–10 µm pixels, principal point near the centre, and a field whose
# half-diagonal reaches ρ_max = tan(half field) from 0.03 to 0.3 (2° to 33° diagonal): over that range
# the correction polynomial is monotonic for every |k1| ≤ 0.3, |k2| ≤ 5, so the inverse is unique.


def _camera(w, h, a_um, rho_max, fx, fy, k1, k2):
    half_diag_mm = 0.5 * np.hypot(w, h) * a_um * 1e-3
    F = half_diag_mm / rho_max  # an off-centre principal point pushes a corner up to ~20 % further
    return cm.Intrinsics(F, fx * (w - 1), fy * (h - 1), k1, k2, a_um * 1e-3), w, h


cameras = st.builds(
    _camera, st.integers(1024, 4096), st.integers(768, 4096), st.floats(5.0, 10.0), st.floats(0.03, 0.3),
    st.floats(0.4, 0.6), st.floats(0.4, 0.6), st.floats(-0.3, 0.3), st.floats(-5.0, 5.0),
)

ROUND_TRIP_TOL_PX = 1e-6  # the contract of issue 2
JACOBIAN_REL_TOL = 1e-7


def grid_on_sensor(w, h, n=15):
    x, y = np.meshgrid(np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n))
    return x.ravel(), y.ravel()


@settings(max_examples=300)
@given(cam=cameras)
def test_raster_direction_raster_round_trip(cam):
    c, w, h = cam
    x, y = grid_on_sensor(w, h)
    e = cm.raster_to_direction(x, y, c)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-15)
    xy = cm.direction_to_raster(e, c)
    assert np.max(np.abs(xy - np.c_[x, y])) < ROUND_TRIP_TOL_PX


def _numerical_jacobian(f, p0, steps):
    """5-point central differences (truncation error O(h⁴)), column by column."""
    cols = []
    for j, h in enumerate(steps):
        def at(d):
            p = np.array(p0, dtype=float)
            p[j] += d
            return f(p)
        cols.append((-at(2 * h) + 8 * at(h) - 8 * at(-h) + at(-2 * h)) / (12 * h))
    return np.stack(cols, axis=-1)


def _close_relative(J_analytic, J_numeric, tol):
    scale = np.max(np.abs(J_numeric), axis=(-2, -1), keepdims=True)  # per star: the Jacobian's own size
    return np.max(np.abs(J_analytic - J_numeric) / scale) < tol


@settings(max_examples=200)
@given(cam=cameras, seed=st.integers(0, 2**31))
def test_intrinsics_jacobian_matches_numerical_derivative(cam, seed):
    c, w, h = cam
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.5, w - 0.5, 20), rng.uniform(-0.5, h - 0.5, 20)
    # a predicted direction near each measured one (away from the truth: the residual is not zero)
    s = cm.raster_to_direction(x + rng.normal(0, 3, 20), y + rng.normal(0, 3, 20), c)
    a = c.pixel_size_mm

    def residual(p):
        return cm.residual_px(x, y, s, cm.Intrinsics.from_vector(p, a))

    steps = [1e-3 * c.focal_length_mm * 1e-2, 1e-2, 1e-2, 1e-4, 1e-3]
    J_num = _numerical_jacobian(residual, c.vector, steps)
    J = cm.residual_jacobian_intrinsics(x, y, s, c)
    assert _close_relative(J, J_num, JACOBIAN_REL_TOL)


@settings(max_examples=200)
@given(cam=cameras, seed=st.integers(0, 2**31))
def test_projection_jacobian_matches_numerical_derivative(cam, seed):
    c, w, h = cam
    rng = np.random.default_rng(seed)
    s0 = cm.raster_to_direction(rng.uniform(0, w, 10), rng.uniform(0, h, 10), c)
    J_s, _ = cm.project_ideal_px_jacobians(s0, c)
    for i in range(len(s0)):
        J_num = _numerical_jacobian(lambda v: cm.project_ideal_px(v, c), s0[i], [1e-5] * 3)
        assert _close_relative(J_s[i], J_num, JACOBIAN_REL_TOL)


def test_residual_is_zero_at_the_truth():
    c = cm.Intrinsics(106.0, 1030.0, 1010.0, 0.01, -0.5, 6.9e-3)
    x, y = grid_on_sensor(2048, 2048, 9)
    s = cm.raster_to_direction(x, y, c)
    assert np.max(np.abs(cm.residual_px(x, y, s, c))) < 1e-9


def test_pixel_scale_matches_a_over_F():
    """One pixel at the centre subtends a/F rad: 13.4″ for the published cameras (method.md §8)."""
    c = cm.Intrinsics(106.0, 1023.5, 1023.5, 0.0, 0.0, 6.9e-3)
    e = cm.raster_to_direction([1023.5, 1024.5], [1023.5, 1023.5], c)
    angle_arcsec = np.degrees(np.arccos(np.clip(e[0] @ e[1], -1, 1))) * 3600
    assert angle_arcsec == pytest.approx(13.4267, abs=1e-3)


def test_behind_the_camera_is_nan():
    c = cm.Intrinsics(106.0, 1023.5, 1023.5, 0.003, 0.0, 6.9e-3)
    assert np.all(np.isnan(cm.project_ideal_px(np.array([[0.1, 0.0, -1.0]]), c)))
    xy = cm.direction_to_raster(np.array([[0.1, 0.0, -1.0], [0.01, 0.02, 1.0]]), c)
    assert np.all(np.isnan(xy[0])) and np.all(np.isfinite(xy[1]))  # one bad row does not spoil the rest


# ------------------------------------------------------------------ OpenCV cross-checks


def test_no_distortion_equals_opencv_exactly():
    """k1 = k2 = 0: the models coincide; OpenCV's raster origin is the first pixel's centre, as ours."""
    c = cm.Intrinsics(106.0, 1030.2, 1015.7, 0.0, 0.0, 6.9e-3)
    K, dist, err = cm.to_opencv(c, 2048, 2048)
    assert err == 0.0 and not dist.any()
    x, y = grid_on_sensor(2048, 2048)
    e = cm.raster_to_direction(x, y, c)
    pts, _ = cv2.projectPoints(e.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(pts.reshape(-1, 2), np.c_[x, y], atol=1e-9)
    und = cv2.undistortPoints(np.c_[x, y].reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    np.testing.assert_allclose(und, e[:, :2] / e[:, 2:], atol=1e-12)


@pytest.mark.parametrize("k1, k2", [(1e-3, 0.0), (0.05, -1.0), (0.3, 5.0), (-0.3, -5.0)])
def test_with_distortion_agrees_with_opencv_within_the_stated_fit_error(k1, k2):
    c = cm.Intrinsics(106.0, 1030.2, 1015.7, k1, k2, 6.9e-3)
    K, dist, max_err_px = cm.to_opencv(c, 2048, 2048)
    assert max_err_px < 1e-4  # the documented approximation: tiny for star-camera fields
    x, y = grid_on_sensor(2048, 2048)
    e = cm.raster_to_direction(x, y, c)
    pts, _ = cv2.projectPoints(e.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    # OpenCV projects with its own polynomial: within our fit error (+ float slack) of our measured raster
    assert np.max(np.abs(pts.reshape(-1, 2) - np.c_[x, y])) < max_err_px + 1e-7
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    und = cv2.undistortPoints(np.c_[x, y].reshape(-1, 1, 2), K, dist, criteria=crit).reshape(-1, 2)
    ideal = cm.measured_ideal_px(x, y, c) / c.focal_length_px
    assert np.max(np.abs(und - ideal)) * c.focal_length_px < max_err_px * 2 + 1e-7


def test_from_opencv_inverts_to_opencv():
    c = cm.Intrinsics(106.0, 1030.2, 1015.7, 0.05, -1.0, 6.9e-3)
    K, dist, _ = cm.to_opencv(c, 2048, 2048)
    back, err = cm.from_opencv(K, dist, 6.9e-3, 2048, 2048)
    assert err < 1e-4
    assert back.focal_length_mm == pytest.approx(106.0, rel=1e-14)
    assert (back.x0_px, back.y0_px) == (1030.2, 1015.7)
    x, y = grid_on_sensor(2048, 2048)
    diff = cm.measured_ideal_px(x, y, back) - cm.measured_ideal_px(x, y, c)
    assert np.max(np.abs(diff)) < 1e-4


def test_from_opencv_rejects_what_the_model_cannot_hold():
    K = np.array([[1000.0, 0, 500], [0, 1001.0, 400], [0, 0, 1]])
    with pytest.raises(ValueError, match="square pixels"):
        cm.from_opencv(K, np.zeros(5), 5e-3, 1000, 800)
    K[1, 1] = 1000.0
    with pytest.raises(ValueError, match="radial"):
        cm.from_opencv(K, [0.0, 0.0, 1e-4, 0.0, 0.0], 5e-3, 1000, 800)


# ------------------------------------------------------------------ the camera model as a type

MODEL = cm.CAMERA_MODEL
# Jacobian tolerances, relative to each star's largest entry.  Finite differences: the 5-point stencil's
# truncation (h⁴ f⁽⁵⁾) and rounding (ε |e| / h ≈ 1e-16 · 1e3 px / 1e-2 px) errors are both below 1e-10 of
# the Jacobian's size at these steps; 1e-7 leaves room for the stiff ρ⁴ columns at a 0.3 field.
FD_REL_TOL = 1e-7
# OpenCV computes the same analytic derivatives in double precision in another order: they differ by
# rounding only (measured ≤ 1e-15 of the largest entry); 1e-12 is a few thousand ulp.
OPENCV_REL_TOL = 1e-12


def test_model_names_dimension_units_and_convergence_scale():
    assert MODEL.names == cm.INTRINSICS_NAMES == ("F_mm", "x0_px", "y0_px", "k1", "k2")
    assert MODEL.dim == 5 and len(MODEL.units) == MODEL.dim
    F, a, w, h = 106.0, 6.9e-3, 2048, 1536
    rho = 0.5 * np.hypot(w, h) * a / F
    np.testing.assert_array_equal(MODEL.convergence_scale([F, 1023.5, 767.5, 0.0, 0.0], a, (w, h)),
                                  [rho / F, a / F, a / F, rho**3, rho**5])


def _scene(c, w, h, rng, n=20):
    """Measured rasters on the sensor and a direction near each (a few px off: e ≠ 0), direction norms ≠ 1."""
    x, y = rng.uniform(-0.5, w - 0.5, n), rng.uniform(-0.5, h - 0.5, n)
    o = cm.raster_to_direction(x + rng.normal(0, 3, n), y + rng.normal(0, 3, n), c)
    return x, y, o * rng.uniform(0.5, 2.0, (n, 1))


@settings(max_examples=200)
@given(cam=cameras, seed=st.integers(0, 2**31))
def test_residual_jacobians_match_finite_differences(cam, seed):
    c, w, h = cam
    rng = np.random.default_rng(seed)
    x, y, o = _scene(c, w, h, rng)
    a, p = c.pixel_size_mm, c.vector
    e, J_o, J_p = MODEL.residual(x, y, o, p, a, jacobians=True)
    assert e.shape == (20, 2) and J_o.shape == (20, 2, 3) and J_p.shape == (20, 2, MODEL.dim)
    np.testing.assert_array_equal(e, MODEL.residual(x, y, o, p, a))
    steps_p = [1e-5 * c.focal_length_mm, 1e-2, 1e-2, 1e-4, 1e-3]
    J_p_num = _numerical_jacobian(lambda q: MODEL.residual(x, y, o, q, a), p, steps_p)
    assert _close_relative(J_p, J_p_num, FD_REL_TOL)
    for k in range(len(x)):
        J_o_num = _numerical_jacobian(lambda v: MODEL.residual(x[k:k + 1], y[k:k + 1], v[None], p, a)[0],
                                      o[k], [1e-6 * np.linalg.norm(o[k])] * 3)
        assert _close_relative(J_o[k], J_o_num, FD_REL_TOL)


def test_per_star_intrinsics_and_pixel_sizes_equal_one_vector_each():
    rng = np.random.default_rng(4)
    c1 = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.004, 0.2, 6.9e-3)
    c2 = cm.Intrinsics(50.0, 640.0, 500.0, -0.02, 0.5, 5.0e-3)
    x1, y1, o1 = _scene(c1, 2048, 2048, rng, 7)
    x2, y2, o2 = _scene(c2, 1280, 1000, rng, 5)
    p = np.vstack([np.tile(c1.vector, (7, 1)), np.tile(c2.vector, (5, 1))])
    a = np.r_[np.full(7, c1.pixel_size_mm), np.full(5, c2.pixel_size_mm)]
    both = MODEL.residual(np.r_[x1, x2], np.r_[y1, y2], np.vstack([o1, o2]), p, a, jacobians=True)
    one = MODEL.residual(x1, y1, o1, c1.vector, c1.pixel_size_mm, jacobians=True)
    two = MODEL.residual(x2, y2, o2, c2.vector, c2.pixel_size_mm, jacobians=True)
    for b, u, v in zip(both, one, two):
        np.testing.assert_array_equal(b, np.concatenate([u, v]))


def test_the_functions_of_intrinsics_are_the_model():
    rng = np.random.default_rng(5)
    c = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.004, 0.2, 6.9e-3)
    x, y, o = _scene(c, 2048, 2048, rng)
    e, J_o, J_p = MODEL.residual(x, y, o, c.vector, c.pixel_size_mm, jacobians=True)
    np.testing.assert_array_equal(cm.residual_px(x, y, o, c), e)
    np.testing.assert_array_equal(cm.residual_jacobian_intrinsics(x, y, o, c), J_p)
    J_s, dq_dF = cm.project_ideal_px_jacobians(o, c)
    np.testing.assert_array_equal(J_s, -J_o)
    np.testing.assert_array_equal(cm.measured_ideal_px(x, y, c) - cm.project_ideal_px(o, c), e)
    np.testing.assert_array_equal(cm.measured_ideal_px_jacobian(x, y, c)[..., 0] - dq_dF, J_p[..., 0])
    np.testing.assert_array_equal(cm.direction_to_raster(o, c), MODEL.to_raster(o, c.vector, c.pixel_size_mm))


def test_model_residual_is_nan_behind_the_camera_only():
    c = cm.Intrinsics(106.0, 1023.5, 1023.5, 0.003, 0.0, 6.9e-3)
    o = np.array([[0.01, 0.0, -1.0], [0.01, 0.02, 1.0], [0.0, 0.0, 0.0]])
    e, J_o, J_p = MODEL.residual([1000.0, 1100.0, 900.0], [1000.0, 1200.0, 900.0], o, c.vector, c.pixel_size_mm, True)
    assert np.all(np.isnan(e[[0, 2]])) and np.all(np.isfinite(e[1]))
    assert np.all(np.isfinite(J_o[:2])) and np.all(np.isfinite(J_p[:2]))  # not masked: the caller weights 0


def test_projection_jacobians_equal_opencvs():
    """q = (F/a)(o_x/o_z, o_y/o_z) is OpenCV's projectPoints with K = [[F/a, 0, 0], [0, F/a, 0], [0, 0, 1]],
    no distortion, rvec = tvec = 0: ∂q/∂o is its ∂/∂tvec, ∂q/∂F its (∂/∂fx, ∂/∂fy) / a — for any k1, k2
    (the distortion of our model acts on the measured raster, not on the projection)."""
    rng = np.random.default_rng(6)
    c = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.05, -1.0, 6.9e-3)
    _, _, o = _scene(c, 2048, 2048, rng, 50)
    f = c.focal_length_px
    K = np.array([[f, 0.0, 0.0], [0.0, f, 0.0], [0.0, 0.0, 1.0]])
    pts, jac = cv2.projectPoints(o.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.zeros(5))
    jac = jac.reshape(-1, 2, jac.shape[1])
    q, J_o, J_p = MODEL.project(o, c.vector, c.pixel_size_mm, jacobians=True)
    np.testing.assert_allclose(q, pts.reshape(-1, 2), rtol=0, atol=1e-12 * f)  # px: rounding of ~1e3 px values
    assert _close_relative(J_o, jac[:, :, 3:6], OPENCV_REL_TOL)
    dq_dF_cv = np.stack([jac[:, 0, 6], jac[:, 1, 7]], axis=-1) / c.pixel_size_mm
    assert np.max(np.abs(J_p[..., 0] - dq_dF_cv)) < OPENCV_REL_TOL * np.max(np.abs(dq_dF_cv))
    assert not J_p[..., 1:].any()


def test_residual_jacobians_equal_opencvs_without_distortion():
    """k1 = k2 = 0 and (x, y) where OpenCV projects o: e = (x, y) − projectPoints(o; K, c) exactly (K with the
    principal point), so ∂e/∂o = −∂/∂tvec, ∂e/∂F = −(∂/∂fx, ∂/∂fy)/a, ∂e/∂(x0, y0) = −∂/∂(cx, cy); and
    OpenCV's radial terms invert ours to first order (c1 = −k1, c2 = −k2 at k = 0), so
    ∂e/∂(k1, k2) = +∂/∂(c1, c2) there."""
    rng = np.random.default_rng(7)
    c = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.0, 0.0, 6.9e-3)
    _, _, o = _scene(c, 2048, 2048, rng, 50)
    K, dist, _ = cm.to_opencv(c, 2048, 2048)
    pts, jac = cv2.projectPoints(o.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    xy, jac = pts.reshape(-1, 2), jac.reshape(-1, 2, jac.shape[1])
    e, J_o, J_p = MODEL.residual(xy[:, 0], xy[:, 1], o, c.vector, c.pixel_size_mm, jacobians=True)
    assert np.max(np.abs(e)) < 1e-12 * c.focal_length_px  # px: the same number by two routes, rounding only
    assert _close_relative(J_o, -jac[:, :, 3:6], OPENCV_REL_TOL)
    J_cv = np.empty_like(J_p)
    J_cv[..., 0] = -np.stack([jac[:, 0, 6], jac[:, 1, 7]], axis=-1) / c.pixel_size_mm
    J_cv[..., 1], J_cv[..., 2] = -jac[:, :, 8], -jac[:, :, 9]
    J_cv[..., 3], J_cv[..., 4] = jac[:, :, 10], jac[:, :, 11]
    for j in range(MODEL.dim):  # column by column: F, x0, k1, k2 differ by orders of magnitude
        scale = np.max(np.abs(J_cv[..., j]))
        assert np.max(np.abs(J_p[..., j] - J_cv[..., j])) < OPENCV_REL_TOL * scale, MODEL.names[j]


def test_column_form_is_the_array_form_with_structural_zeros_marked():
    rng = np.random.default_rng(8)
    c = cm.Intrinsics(106.0, 1024.3, 1022.7, 0.004, 0.2, 6.9e-3)
    x, y, o = _scene(c, 2048, 2048, rng)
    e_cols, J_o_rows, J_p_rows = MODEL.residual_columns(x, y, tuple(o.T), MODEL.columns(c.vector), c.pixel_size_mm,
                                                        jacobians=True)
    e, J_o, J_p = MODEL.residual(x, y, o, c.vector, c.pixel_size_mm, jacobians=True)
    zeros = [[cm.is_structural_zero(v) for v in row] for row in J_o_rows]
    assert zeros == [[False, True, False], [True, False, False]]
    assert not any(cm.is_structural_zero(v) for row in J_p_rows for v in row)
    np.testing.assert_array_equal(np.stack(e_cols, axis=-1), e)
    for r in (0, 1):
        np.testing.assert_array_equal(np.stack(np.broadcast_arrays(*J_o_rows[r], x), axis=-1)[:, :3], J_o[:, r])
        np.testing.assert_array_equal(np.stack(J_p_rows[r], axis=-1), J_p[:, r])
