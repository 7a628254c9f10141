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
