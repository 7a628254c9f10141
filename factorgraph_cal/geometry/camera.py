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

:class:`RadialCamera` is this model as a type (GTSAM's ``Cal3_S2``/``Cal3DS2`` role): names, dimension,
priors, the measurement equation with its Jacobians, projection and inverse; ``CAMERA_MODEL`` is the
instance the project uses (the factors, the fast path and the simulator call it; the rest asks it for
its size).  The functions of an :class:`Intrinsics` below are that model applied to one camera.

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


def distortion_factor(rho2, k1, k2):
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


# --------------------------------------------------------------------------- the camera model as a type


def is_structural_zero(v) -> bool:
    """An entry of a Jacobian in column form that is identically zero: the Python float 0.0 (the other
    entries are arrays), so that a chain rule spends no array operation on it."""
    return type(v) is float and v == 0.0


def _stack_xy(cols) -> np.ndarray:
    """``(a_x, a_y)`` → ``(..., 2)`` (broadcast first when their shapes differ)."""
    if np.shape(cols[0]) != np.shape(cols[1]):
        cols = np.broadcast_arrays(*cols)
    return np.stack(cols, axis=-1)


def _assemble(rows, shape, n_cols: int) -> np.ndarray:
    """Jacobian rows in column form (2 rows of ``n_cols`` arrays or structural zeros) → ``shape + (2, n_cols)``."""
    J = np.empty(tuple(shape) + (2, n_cols))
    for r, row in enumerate(rows):
        for c, v in enumerate(row):
            J[..., r, c] = v
    return J


class RadialCamera:
    """Pinhole with a two-term radial correction of the *measured* raster (GTSAM's ``Cal3_S2``/``Cal3DS2``
    role): the measurement equation of a star, its Jacobians, projection and inverse, in one place.

    ``p = [F_mm, x0_px, y0_px, k1, k2]``, pixel size ``a`` (mm) a constant of the sensor, ``o`` a
    direction in the camera frame (any norm):

        m(x, y; p) = (x − x0, y − y0) · g(ρ²),  g = 1 + k1 ρ² + k2 ρ⁴,  ρ² = (a/F)² ((x − x0)² + (y − y0)²)
        q(o; p)    = (F/a) (o_x/o_z, o_y/o_z)                 (NaN for o_z ≤ 0: behind the camera)
        e          = m − q                                    (ideal image plane, px)

    Stateless: ``p`` is one vector ``(dim,)`` or one per star ``(k, dim)``; ``pixel_size_mm`` a
    scalar or ``(k,)``.  The ``*_columns`` methods are the kernels (tuples of 1-D arrays, the fast
    path's layout); the others stack them into ``(..., 2)`` / ``(..., 2, n)`` arrays.
    """

    names = INTRINSICS_NAMES
    dim = len(INTRINSICS_NAMES)
    units = ("mm", "px", "px", "1", "1")

    # ------------------------------------------------------------------ parameters

    @staticmethod
    def columns(p) -> tuple:
        """``p`` (dim,) or (k, dim) → its columns ``(F_mm, x0_px, y0_px, k1, k2)`` (scalars or (k,))."""
        p = np.asarray(p, dtype=float)
        return tuple(p[..., j] for j in range(p.shape[-1]))

    def intrinsics(self, p, pixel_size_mm: float) -> Intrinsics:
        return Intrinsics.from_vector(p, pixel_size_mm)

    def prior(self, camera) -> tuple[np.ndarray, np.ndarray]:
        """Factory ``p`` and its 1σ from a session ``[[camera]]`` (io.model.Camera), in ``names`` order."""
        p = np.array([camera.focal_length_mm, *camera.principal_point_px, *camera.radial_distortion], dtype=float)
        sigma = np.array([camera.focal_length_sigma_mm, *camera.principal_point_sigma_px,
                          *camera.radial_distortion_sigma], dtype=float)
        return p, sigma

    def convergence_scale(self, p_prior, pixel_size_mm: float, sensor_px) -> np.ndarray:
        """A tangent correction's effect on a direction (rad per unit of each parameter), at the corner
        radius ``ρ = ½ hypot(w, h) a/F``: ``[ρ/F, a/F, a/F, ρ³, ρ⁵]`` (for convergence tests)."""
        F = p_prior[0]
        a = pixel_size_mm
        rho = 0.5 * np.hypot(*sensor_px) * a / F  # normalized radius of the corner
        return np.array([rho / F, a / F, a / F, rho**3, rho**5])

    # ------------------------------------------------------------------ kernels (column form)

    def measured_columns(self, x_px, y_px, p_cols, pixel_size_mm, jacobian: bool = False):
        """``m = (x − x0, y − y0) g(ρ²)`` px as ``(m_x, m_y)`` and, if asked, ``∂m/∂p`` as 2 rows of
        ``dim`` columns.  With ``s² = (a/F)²``, ``g' = k1 + 2 k2 ρ²``, ``d`` = dx or dy:
        ``∂m/∂F = d g' (−2ρ²/F)``, ``∂m/∂x0 = d g' (−2 s² dx) − g [row x]``, ``∂m/∂y0 = d g' (−2 s² dy)
        − g [row y]``, ``∂m/∂k1 = d ρ²``, ``∂m/∂k2 = d ρ⁴``."""
        F, x0, y0, k1, k2 = p_cols
        dx, dy = x_px - x0, y_px - y0
        s2 = (pixel_size_mm / F) ** 2
        rho2 = s2 * (dx * dx + dy * dy)
        g = 1.0 + k1 * rho2 + k2 * rho2 * rho2
        m = (dx * g, dy * g)
        if not jacobian:
            return m, None
        gp = k1 + 2.0 * k2 * rho2
        c_F, c_x0, c_y0 = -2.0 * rho2 / F, -2.0 * s2 * dx, -2.0 * s2 * dy  # ∂ρ²/∂(F, x0, y0)
        rows = []
        for d in (dx, dy):
            dgp = d * gp
            rows.append([dgp * c_F, dgp * c_x0, dgp * c_y0, d * rho2, d * rho2 * rho2])
        rows[0][1] -= g
        rows[1][2] -= g
        return m, rows

    @staticmethod
    def _pinhole(o_cols, F, pixel_size_mm):
        """``(q_x, q_y)``, ``j = (F/a)/o_z`` and ``1/o_z`` (inf/negative behind the camera: not masked)."""
        ox, oy, oz = o_cols
        f_px = F / pixel_size_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = 1.0 / oz
            return (f_px * ox * inv_z, f_px * oy * inv_z), f_px * inv_z, inv_z

    def project_columns(self, o_cols, p_cols, pixel_size_mm, jacobians: bool = False):
        """``q = (F/a)(o_x/o_z, o_y/o_z)`` px as ``(q_x, q_y)``, *not* masked behind the camera, and if
        asked ``∂q/∂o = (F/a)/o_z [[1, 0, −o_x/o_z], [0, 1, −o_y/o_z]]`` (2 rows of 3, structural zeros
        0.0) and ``∂q/∂p`` (2 rows of dim: only ``∂q/∂F = q/F``)."""
        F = p_cols[0]
        q, j, inv_z = self._pinhole(o_cols, F, pixel_size_mm)
        if not jacobians:
            return q, None, None
        J_o = [[j, 0.0, -q[0] * inv_z], [0.0, j, -q[1] * inv_z]]
        J_p = [[q[0] / F] + [0.0] * (self.dim - 1), [q[1] / F] + [0.0] * (self.dim - 1)]
        return q, J_o, J_p

    def residual_columns(self, x_px, y_px, o_cols, p_cols, pixel_size_mm, jacobians: bool = False):
        """THE measurement equation in column form: ``e = m(x, y; p) − q(o; p)`` px as ``(e_x, e_y)``
        (NaN where ``o_z ≤ 0``), and if asked ``∂e/∂o = −∂q/∂o`` (2 rows of 3; the structural zeros are
        the float 0.0) and ``∂e/∂p = ∂m/∂p − ∂q/∂p`` (2 rows of dim; q depends on F only).  The
        Jacobians are not masked: a caller gives the stars behind the camera weight 0."""
        m, J_m = self.measured_columns(x_px, y_px, p_cols, pixel_size_mm, jacobians)
        F = p_cols[0]
        q, j, inv_z = self._pinhole(o_cols, F, pixel_size_mm)
        front = o_cols[2] > 0
        e = (m[0] - np.where(front, q[0], np.nan), m[1] - np.where(front, q[1], np.nan))
        if not jacobians:
            return e, None, None
        minus_j = -j
        J_o = [[minus_j, 0.0, q[0] * inv_z], [0.0, minus_j, q[1] * inv_z]]
        J_m[0][0] -= q[0] / F
        J_m[1][0] -= q[1] / F
        return e, J_o, J_m

    # ------------------------------------------------------------------ array form

    def measured(self, x_px, y_px, p, pixel_size_mm, jacobian: bool = False):
        """``m`` (..., 2) px; with ``jacobian`` also ``∂m/∂p`` (..., 2, dim)."""
        x, y = _as_xy(x_px, y_px)
        m, J = self.measured_columns(x, y, self.columns(p), pixel_size_mm, jacobian)
        m = _stack_xy(m)
        return (m, _assemble(J, m.shape[:-1], self.dim)) if jacobian else m

    def project(self, o_cam, p, pixel_size_mm, jacobians: bool = False):
        """``q = (F/a)(o_x/o_z, o_y/o_z)`` (..., 2) px, NaN behind the camera; with ``jacobians`` also
        ``∂q/∂o`` (..., 2, 3) and ``∂q/∂p`` (..., 2, dim) (not masked)."""
        o = np.asarray(o_cam, dtype=float)
        q, J_o, J_p = self.project_columns((o[..., 0], o[..., 1], o[..., 2]), self.columns(p), pixel_size_mm,
                                           jacobians)
        q = _stack_xy(q)
        q_masked = np.where((o[..., 2] > 0)[..., None], q, np.nan)
        if not jacobians:
            return q_masked
        return q_masked, _assemble(J_o, q.shape[:-1], 3), _assemble(J_p, q.shape[:-1], self.dim)

    def residual(self, x_px, y_px, o_cam, p, pixel_size_mm, jacobians: bool = False):
        """THE measurement equation ``e = m(x, y; p) − q(o; p)`` (k, 2) px, NaN for ``o_z ≤ 0``; with
        ``jacobians`` the tuple ``(e, J_o, J_p)``: ``∂e/∂o`` (k, 2, 3) and ``∂e/∂p`` (k, 2, dim)."""
        x, y = _as_xy(x_px, y_px)
        o = np.asarray(o_cam, dtype=float)
        e, J_o, J_p = self.residual_columns(x, y, (o[..., 0], o[..., 1], o[..., 2]), self.columns(p),
                                            pixel_size_mm, jacobians)
        e = _stack_xy(e)
        if not jacobians:
            return e
        return e, _assemble(J_o, e.shape[:-1], 3), _assemble(J_p, e.shape[:-1], self.dim)

    # ------------------------------------------------------------------ raster ↔ direction

    def raster_to_direction(self, x_px, y_px, p, pixel_size_mm):
        """Raster centroid → unit direction in CF: ``[m/(F/a), 1] / ‖·‖`` (the distortion corrected)."""
        m = self.measured(x_px, y_px, p, pixel_size_mm)
        f_px = np.asarray(self.columns(p)[0] / pixel_size_mm)[..., None]
        e = np.concatenate([m / f_px, np.ones(m.shape[:-1] + (1,))], axis=-1)
        return e / np.linalg.norm(e, axis=-1, keepdims=True)

    def _undistort_radius_px(self, r_ideal_px, p_cols, pixel_size_mm):
        """Solve ``r g(s² r²) = r_ideal`` for the measured radius r (px) by Newton."""
        F, _, _, k1, k2 = p_cols
        s2 = (pixel_size_mm / F) ** 2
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

    def direction_to_raster(self, s_cam, p, pixel_size_mm):
        """Direction → *measured* raster (x, y) (..., 2): the ideal projection ``q``, then the inverse of
        the radial correction (``r g(ρ²) = |q|`` by Newton, to ≪ 1e-6 px), plus (x0, y0).  NaN behind."""
        cols = self.columns(p)
        q = self.project(s_cam, p, pixel_size_mm)
        r_ideal = np.linalg.norm(q, axis=-1)
        r = self._undistort_radius_px(r_ideal, cols, pixel_size_mm)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(r_ideal > 0, r / np.where(r_ideal > 0, r_ideal, 1.0), 1.0)
        return q * ratio[..., None] + _stack_xy(cols[1:3])

    to_raster = direction_to_raster

    def direction_to_ideal_raster(self, s_cam, p, pixel_size_mm):
        """Direction → *ideal* raster ``(x0, y0) + q`` (no distortion)."""
        cols = self.columns(p)
        return self.project(s_cam, p, pixel_size_mm) + _stack_xy(cols[1:3])


#: the camera model of the project: everything that needs the intrinsics' size, names or equation asks it
CAMERA_MODEL = RadialCamera()


# --------------------------------------------------------------------------- the functions of Intrinsics
# (the model applied to one Intrinsics; kept for their callers)


def measured_ideal_px(x_px, y_px, cam: Intrinsics):
    """Measured ideal-plane coordinates ``m = (x − x0, y − y0) · g(ρ²)`` in px."""
    return CAMERA_MODEL.measured(x_px, y_px, cam.vector, cam.pixel_size_mm)


def measured_ideal_px_jacobian(x_px, y_px, cam: Intrinsics):
    """``∂m/∂p`` for ``p = [F, x0, y0, k1, k2]``: shape ``(n, 2, 5)`` (RadialCamera.measured_columns)."""
    x, y = _as_xy(x_px, y_px)
    return CAMERA_MODEL.measured(np.atleast_1d(x), np.atleast_1d(y), cam.vector, cam.pixel_size_mm, True)[1]


def raster_to_direction(x_px, y_px, cam: Intrinsics):
    """Raster centroid → unit direction ``e`` in CF, with the distortion correction."""
    return CAMERA_MODEL.raster_to_direction(x_px, y_px, cam.vector, cam.pixel_size_mm)


def project_ideal_px(s_cam, cam: Intrinsics):
    """Predicted ideal-plane coordinates ``q = (F/a)(s_x/s_z, s_y/s_z)`` in px; NaN for ``s_z ≤ 0``."""
    return CAMERA_MODEL.project(s_cam, cam.vector, cam.pixel_size_mm)


def project_ideal_px_jacobians(s_cam, cam: Intrinsics):
    """``(∂q/∂s, ∂q/∂F)``: shapes ``(n, 2, 3)`` and ``(n, 2)``.

    ``∂q/∂s = (F/a) [[1/s_z, 0, −s_x/s_z²], [0, 1/s_z, −s_y/s_z²]]``, ``∂q/∂F = q/F``.
    """
    s = np.atleast_2d(np.asarray(s_cam, dtype=float))
    _, J_s, J_p = CAMERA_MODEL.project(s, cam.vector, cam.pixel_size_mm, jacobians=True)
    return J_s, J_p[..., 0]


def direction_to_ideal_raster(s_cam, cam: Intrinsics):
    """Direction → *ideal* raster coordinates ``(x0, y0) + q`` (no distortion)."""
    return CAMERA_MODEL.direction_to_ideal_raster(s_cam, cam.vector, cam.pixel_size_mm)


def direction_to_raster(s_cam, cam: Intrinsics):
    """Direction → *measured* raster coordinates (x, y): ideal projection, then the
    inverse of the radial correction, solved by Newton to ≪ 1e-6 px.  NaN behind the camera.
    """
    return CAMERA_MODEL.direction_to_raster(s_cam, cam.vector, cam.pixel_size_mm)


def residual_px(x_px, y_px, s_cam, cam: Intrinsics):
    """Ideal-plane residual ``m(x, y; p) − q(s; p)`` in px (method.md §3)."""
    return CAMERA_MODEL.residual(x_px, y_px, s_cam, cam.vector, cam.pixel_size_mm)


def residual_jacobian_intrinsics(x_px, y_px, s_cam, cam: Intrinsics):
    """``∂(m − q)/∂p``, shape ``(n, 2, 5)``: only F enters q."""
    x, y = _as_xy(x_px, y_px)
    s = np.atleast_2d(np.asarray(s_cam, dtype=float))
    return CAMERA_MODEL.residual(np.atleast_1d(x), np.atleast_1d(y), s, cam.vector, cam.pixel_size_mm, True)[2]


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
