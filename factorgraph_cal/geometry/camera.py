"""The camera model of session-format.md: raster ↔ direction, Jacobians, OpenCV.

Intrinsics ``p = [F, x0, y0, k1, k2]`` (F in mm, principal point in raster px,
k1, k2 dimensionless); the pixel size ``a`` (mm here, µm in session.toml) is a
constant of the sensor.  From a raster centroid (x, y) to a unit direction in
the camera frame CF:

    u = a (x − x0) / F,   v = a (y − y0) / F,   ρ² = u² + v²
    u' = u (1 + k1 ρ² + k2 ρ⁴),   v' = v (1 + k1 ρ² + k2 ρ⁴)
    e = [u', v', 1] / ‖[u', v', 1]‖

The correction maps *measured* coordinates to *ideal* ones.  Residuals are
formed in the ideal image plane, in pixels, relative to the principal point
(method.md §3):

    measured:   m = (F/a)(u', v') = (x − x0, y − y0) · (1 + k1 ρ² + k2 ρ⁴)
    predicted:  q = (F/a)(s_x/s_z, s_y/s_z)
    residual:   m − q

Plain NumPy, vectorized over stars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: order of the intrinsics vector used everywhere (graph, covariances, results)
INTRINSICS_NAMES = ("F_mm", "x0_px", "y0_px", "k1", "k2")

_INVERSE_TOL_PX = 1e-9  # Newton stops below this; the contract is 1e-6 px
_INVERSE_MAX_ITER = 50


@dataclass(frozen=True)
class Intrinsics:
    """``p = [F, x0, y0, k1, k2]`` plus the (fixed) pixel size of the sensor."""

    focal_length_mm: float
    x0_px: float
    y0_px: float
    k1: float
    k2: float
    pixel_size_mm: float

    @classmethod
    def from_vector(cls, p, pixel_size_mm: float) -> "Intrinsics":
        F, x0, y0, k1, k2 = (float(v) for v in p)
        return cls(F, x0, y0, k1, k2, float(pixel_size_mm))

    @property
    def vector(self) -> np.ndarray:
        """``[F_mm, x0_px, y0_px, k1, k2]``."""
        return np.array([self.focal_length_mm, self.x0_px, self.y0_px, self.k1, self.k2])

    @property
    def focal_length_px(self) -> float:
        """F/a: the focal length in pixels."""
        return self.focal_length_mm / self.pixel_size_mm


def _as_xy(x_px, y_px):
    return np.asarray(x_px, dtype=float), np.asarray(y_px, dtype=float)


def distortion_factor(rho2, k1: float, k2: float):
    """``g(ρ²) = 1 + k1 ρ² + k2 ρ⁴``."""
    return 1.0 + k1 * rho2 + k2 * rho2 * rho2


MAX_HALF_DIAGONAL_DEG = 80.0  # a pinhole model beyond this is not a star camera's (and 90° is its end)


def sensor_problem(cam: Intrinsics, width_px: int, height_px: int) -> str | None:
    """Why these intrinsics cannot describe the sensor, or None: the field's half-diagonal (from the
    principal point to the farthest corner) must stay within MAX_HALF_DIAGONAL_DEG, and the measured →
    ideal mapping ``r g(ρ²)`` must grow with r over the sensor, ``1 + 3 k1 ρ² + 5 k2 ρ⁴ > 0`` (else two
    sky directions meet at one pixel)."""
    s = cam.pixel_size_mm / cam.focal_length_mm
    corners = np.array([[-0.5, -0.5], [width_px - 0.5, -0.5], [-0.5, height_px - 0.5],
                        [width_px - 0.5, height_px - 0.5]])
    rho_max = s * float(np.max(np.hypot(corners[:, 0] - cam.x0_px, corners[:, 1] - cam.y0_px)))
    if not np.degrees(np.arctan(rho_max)) <= MAX_HALF_DIAGONAL_DEG:
        return (f"the field's half-diagonal is {np.degrees(np.arctan(rho_max)):.1f}° (pixel size / focal length "
                f"{s:.3g}), more than a pinhole star camera's {MAX_HALF_DIAGONAL_DEG:g}°")
    rho2 = np.linspace(0.0, rho_max, 401) ** 2
    slope = 1.0 + 3.0 * cam.k1 * rho2 + 5.0 * cam.k2 * rho2 * rho2
    if np.any(slope <= 0):
        r_px = np.sqrt(rho2[np.argmax(slope <= 0)]) / s
        return (f"the radial distortion [{cam.k1:g}, {cam.k2:g}] folds the image {r_px:.0f} px from the principal "
                "point (1 + 3 k1 ρ² + 5 k2 ρ⁴ ≤ 0 there): two sky directions would meet at one pixel")
    return None


def measured_ideal_px(x_px, y_px, cam: Intrinsics):
    """Measured ideal-plane coordinates ``m = (x − x0, y − y0) · g(ρ²)`` in px."""
    x, y = _as_xy(x_px, y_px)
    dx, dy = x - cam.x0_px, y - cam.y0_px
    s2 = (cam.pixel_size_mm / cam.focal_length_mm) ** 2
    g = distortion_factor(s2 * (dx * dx + dy * dy), cam.k1, cam.k2)
    return np.stack([dx * g, dy * g], axis=-1)


def measured_ideal_px_jacobian(x_px, y_px, cam: Intrinsics):
    """``∂m/∂p`` for ``p = [F, x0, y0, k1, k2]``: shape ``(n, 2, 5)``.

    With ``s = a/F``, ``ρ² = s²(dx² + dy²)``, ``g = 1 + k1ρ² + k2ρ⁴``,
    ``g' = dg/dρ² = k1 + 2k2ρ²``:
    ``∂m_x/∂F = dx g' (−2ρ²/F)``,
    ``∂m_x/∂x0 = −g + dx g' (−2s² dx)``, ``∂m_x/∂y0 = dx g' (−2s² dy)``,
    ``∂m_x/∂k1 = dx ρ²``, ``∂m_x/∂k2 = dx ρ⁴`` (likewise for y).
    """
    x, y = _as_xy(x_px, y_px)
    x, y = np.atleast_1d(x), np.atleast_1d(y)
    F = cam.focal_length_mm
    dx, dy = x - cam.x0_px, y - cam.y0_px
    s2 = (cam.pixel_size_mm / F) ** 2
    rho2 = s2 * (dx * dx + dy * dy)
    g = distortion_factor(rho2, cam.k1, cam.k2)
    gp = cam.k1 + 2.0 * cam.k2 * rho2
    J = np.empty(x.shape + (2, 5))
    for row, d in ((0, dx), (1, dy)):
        J[..., row, 0] = d * gp * (-2.0 * rho2 / F)
        J[..., row, 1] = d * gp * (-2.0 * s2 * dx)
        J[..., row, 2] = d * gp * (-2.0 * s2 * dy)
        J[..., row, 3] = d * rho2
        J[..., row, 4] = d * rho2 * rho2
    J[..., 0, 1] -= g
    J[..., 1, 2] -= g
    return J


def raster_to_direction(x_px, y_px, cam: Intrinsics):
    """Raster centroid → unit direction ``e`` in CF, with the distortion correction."""
    m = measured_ideal_px(x_px, y_px, cam)
    f_px = cam.focal_length_px
    e = np.concatenate([m / f_px, np.ones(m.shape[:-1] + (1,))], axis=-1)
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def project_ideal_px(s_cam, cam: Intrinsics):
    """Predicted ideal-plane coordinates ``q = (F/a)(s_x/s_z, s_y/s_z)`` in px.

    Directions with ``s_z ≤ 0`` (behind the camera) give NaN.
    """
    s = np.asarray(s_cam, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        sz = np.where(s[..., 2] > 0, s[..., 2], np.nan)
        return cam.focal_length_px * s[..., :2] / sz[..., None]


def project_ideal_px_jacobians(s_cam, cam: Intrinsics):
    """``(∂q/∂s, ∂q/∂F)``: shapes ``(n, 2, 3)`` and ``(n, 2)``.

    ``∂q/∂s = (F/a) [[1/s_z, 0, −s_x/s_z²], [0, 1/s_z, −s_y/s_z²]]``, ``∂q/∂F = q/F``.
    """
    s = np.atleast_2d(np.asarray(s_cam, dtype=float))
    f_px = cam.focal_length_px
    inv_z = 1.0 / s[..., 2]
    J_s = np.zeros(s.shape[:-1] + (2, 3))
    J_s[..., 0, 0] = f_px * inv_z
    J_s[..., 1, 1] = f_px * inv_z
    J_s[..., 0, 2] = -f_px * s[..., 0] * inv_z * inv_z
    J_s[..., 1, 2] = -f_px * s[..., 1] * inv_z * inv_z
    q = f_px * s[..., :2] * inv_z[..., None]
    return J_s, q / cam.focal_length_mm


def direction_to_ideal_raster(s_cam, cam: Intrinsics):
    """Direction → *ideal* raster coordinates ``(x0, y0) + q`` (no distortion)."""
    return project_ideal_px(s_cam, cam) + np.array([cam.x0_px, cam.y0_px])


def _undistort_radius_px(r_ideal_px, cam: Intrinsics):
    """Solve ``r g(s² r²) = r_ideal`` for the measured radius r (px) by Newton."""
    s2 = (cam.pixel_size_mm / cam.focal_length_mm) ** 2
    k1, k2 = cam.k1, cam.k2
    r = np.array(r_ideal_px, dtype=float, copy=True)
    for _ in range(_INVERSE_MAX_ITER):
        r2 = s2 * r * r
        f = r * distortion_factor(r2, k1, k2) - r_ideal_px
        fp = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
        if np.any(fp <= 0):
            raise ValueError(
                "direction_to_raster: the distortion polynomial is not monotonic at this radius "
                f"(k1={k1}, k2={k2}); the measured position is not unique"
            )
        step = f / fp
        r = r - step
        if not np.any(np.abs(step) >= _INVERSE_TOL_PX):  # NaN rows (behind the camera) stay NaN
            break
    else:
        raise ValueError("direction_to_raster: Newton iteration did not converge")
    return r


def direction_to_raster(s_cam, cam: Intrinsics):
    """Direction → *measured* raster coordinates (x, y): ideal projection, then the
    inverse of the radial correction, solved by Newton to ≪ 1e-6 px.  NaN behind the camera.
    """
    q = project_ideal_px(s_cam, cam)
    r_ideal = np.linalg.norm(q, axis=-1)
    r = _undistort_radius_px(r_ideal, cam)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(r_ideal > 0, r / np.where(r_ideal > 0, r_ideal, 1.0), 1.0)
    return q * ratio[..., None] + np.array([cam.x0_px, cam.y0_px])


def residual_px(x_px, y_px, s_cam, cam: Intrinsics):
    """Ideal-plane residual ``m(x, y; p) − q(s; p)`` in px (method.md §3)."""
    return measured_ideal_px(x_px, y_px, cam) - project_ideal_px(s_cam, cam)


def residual_jacobian_intrinsics(x_px, y_px, s_cam, cam: Intrinsics):
    """``∂(m − q)/∂p``, shape ``(n, 2, 5)``: only F enters q."""
    J = measured_ideal_px_jacobian(x_px, y_px, cam)
    _, dq_dF = project_ideal_px_jacobians(s_cam, cam)
    J[..., 0] -= dq_dF
    return J


# --------------------------------------------------------------------------- OpenCV

#: OpenCV distortion vector length we produce: (k1, k2, p1, p2, k3)
OPENCV_DIST_LEN = 5


def opencv_camera_matrix(cam: Intrinsics) -> np.ndarray:
    """OpenCV ``K = [[F/a, 0, x0], [0, F/a, y0], [0, 0, 1]]``.

    OpenCV's raster origin is the centre of the first pixel, as ours, so the
    principal point carries over unchanged.
    """
    f = cam.focal_length_px
    return np.array([[f, 0.0, cam.x0_px], [0.0, f, cam.y0_px], [0.0, 0.0, 1.0]])


def _sample_radii_norm(cam: Intrinsics, width_px: int, height_px: int, n: int = 400):
    """Normalized measured radii ρ from 0 to the farthest sensor corner."""
    corners = np.array([[-0.5, -0.5], [width_px - 0.5, -0.5], [-0.5, height_px - 0.5], [width_px - 0.5, height_px - 0.5]])
    r_max_px = np.max(np.hypot(corners[:, 0] - cam.x0_px, corners[:, 1] - cam.y0_px))
    return np.linspace(0.0, r_max_px / cam.focal_length_px, n)


def to_opencv(cam: Intrinsics, width_px: int, height_px: int, n_radial: int = 3):
    """OpenCV ``(K, dist, max_error_px)`` for this camera (``n_radial`` = 2 for k1, k2 only,
    e.g. Kalibr's ``radtan``).

    The two radial models are inverses of each other in form: ours maps the
    *measured* normalized radius ρ to the ideal one, ``ρ_i = ρ (1 + k1ρ² + k2ρ⁴)``;
    OpenCV maps the *ideal* radius to the distorted one,
    ``ρ = ρ_i (1 + c1ρ_i² + c2ρ_i⁴ + c3ρ_i⁶)``.  They coincide exactly when
    k1 = k2 = 0.  Otherwise (c1, c2, c3) are fitted by least squares to our
    inverse over the radii of the sensor (centre to farthest corner); the
    returned ``max_error_px`` is the largest radial difference over that range
    (of order k1³ρ⁷·F/a: far below 1e-3 px for a star camera's k1).
    Tangential terms are zero.
    """
    rho = _sample_radii_norm(cam, width_px, height_px)
    rho_i = rho * distortion_factor(rho * rho, cam.k1, cam.k2)
    dist = np.zeros(OPENCV_DIST_LEN)
    if cam.k1 != 0.0 or cam.k2 != 0.0:
        # ρ/ρ_i − 1 = c1 ρ_i² + c2 ρ_i⁴ + c3 ρ_i⁶   (ρ_i > 0)
        sel = rho_i > 0
        A = np.stack([rho_i[sel] ** 2, rho_i[sel] ** 4, rho_i[sel] ** 6], axis=1)[:, :n_radial]
        b = rho[sel] / rho_i[sel] - 1.0
        w = rho_i[sel]  # weight by radius: we fit ρ, not the ratio
        c, *_ = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)
        dist[[0, 1, 4][:n_radial]] = c
    rho_cv = rho_i * (1.0 + dist[0] * rho_i**2 + dist[1] * rho_i**4 + dist[4] * rho_i**6)
    max_error_px = float(np.max(np.abs(rho_cv - rho)) * cam.focal_length_px)
    return opencv_camera_matrix(cam), dist, max_error_px


def from_opencv(K, dist, pixel_size_mm: float, width_px: int, height_px: int):
    """Our :class:`Intrinsics` from OpenCV ``K`` and ``dist``, and the fit's max error (px).

    Needs square pixels (fx = fy), no skew and no tangential or thin-prism
    terms: our model has none of them.  k1, k2 are fitted to OpenCV's radial
    polynomial over the sensor (the inverse of :func:`to_opencv`).
    """
    K = np.asarray(K, dtype=float)
    d = np.zeros(14)
    dist = np.ravel(np.asarray(dist, dtype=float))
    d[: dist.size] = dist
    fx, fy = K[0, 0], K[1, 1]
    if abs(fx - fy) > 1e-9 * abs(fx) or K[0, 1] != 0.0:
        raise ValueError(f"from_opencv: the model needs square pixels and no skew, got fx={fx}, fy={fy}, skew={K[0, 1]}")
    if np.any(d[[2, 3]] != 0.0) or np.any(d[5:] != 0.0):
        raise ValueError("from_opencv: only radial terms k1, k2, k3 can be represented (p1 = p2 = k4… = 0 expected)")
    c1, c2, c3 = d[0], d[1], d[4]
    cam0 = Intrinsics(float(fx * pixel_size_mm), float(K[0, 2]), float(K[1, 2]), 0.0, 0.0, float(pixel_size_mm))
    rho_max = _sample_radii_norm(cam0, width_px, height_px)[-1]
    # ideal radii covering the sensor's measured radii
    rho_i = np.linspace(0.0, rho_max * 1.2, 400)
    rho = rho_i * (1.0 + c1 * rho_i**2 + c2 * rho_i**4 + c3 * rho_i**6)
    sel = (rho > 0) & (rho <= rho_max)
    k = np.zeros(2)
    if c1 != 0.0 or c2 != 0.0 or c3 != 0.0:
        A = np.stack([rho[sel] ** 2, rho[sel] ** 4], axis=1)
        b = rho_i[sel] / rho[sel] - 1.0
        w = rho[sel]
        k, *_ = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)
    cam = Intrinsics(cam0.focal_length_mm, cam0.x0_px, cam0.y0_px, float(k[0]), float(k[1]), pixel_size_mm)
    fit = rho[sel] * distortion_factor(rho[sel] ** 2, cam.k1, cam.k2)
    max_error_px = float(np.max(np.abs(fit - rho_i[sel])) * cam.focal_length_px) if np.any(sel) else 0.0
    return cam, max_error_px
