"""GTSAM factors of the calibration graph, with analytic Jacobians.

The star-projection factor of one (frame, camera) stacks the residuals of its
k stars (method.md §5):

    v_j = R_enu_vfᵀ s_enu,j                 (VF)
    s_j = R_vf_camᵀ v_j                     (camera frame)
    o_j = Exp([t, 0]) s_j                   (optional image motion t = (tx, ty) of the (frame, camera), rad)
    e_j = m(x_j, y_j; p) − q(o_j; p)        (ideal plane, px; camera.CAMERA_MODEL.residual)

whitened per star by ``sqrt(w_j) / σ_j`` (σ_j the centroid sigma in px, w_j the
robust IRLS weight, updated in place between solves).  Rotations are perturbed
on the right, ``R ⊕ a = R Exp(a)``:

    ∂v/∂a = [v×],   ∂s/∂a = R_vf_camᵀ [v×],   ∂s/∂b = [s×],   ∂o/∂t = −[o×][:, :2] (to first order)
    ∂e/∂· = J_o (∂o/∂·),   J_o = ∂e/∂o = −∂q/∂o,   J_p = ∂e/∂p = ∂m/∂p − ∂q/∂p   (from the camera model)

One Python callback per (frame, camera), vectorized over its stars: a callback
per star is far too slow (performance-notes.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorgraph_cal.geometry.camera import CAMERA_MODEL
from factorgraph_cal.geometry.rotations import skew


@dataclass(eq=False)
class StarBlock:
    """The stars of one (frame, camera): measurements, catalog directions, weights."""

    x_px: np.ndarray
    y_px: np.ndarray
    s_enu: np.ndarray  # (k, 3)
    sigma_px: np.ndarray  # (k,) centroid sigma per star
    pixel_size_mm: float
    weight: np.ndarray = field(default=None)  # (k,) IRLS weights, 1 = full weight
    brightness: np.ndarray = field(default=None)  # (k,) flux, or 10^(−0.4 Hp) (estimation/noise.py); larger brighter

    def __post_init__(self):
        if self.weight is None:
            self.weight = np.ones(len(self.x_px))
        if self.brightness is None:
            self.brightness = np.ones(len(self.x_px))

    def __len__(self):
        return len(self.x_px)

    def whitening(self) -> np.ndarray:
        """``sqrt(w_j)/σ_j`` repeated for the two rows of each star."""
        return np.repeat(np.sqrt(self.weight) / self.sigma_px, 2)


def star_residuals(block: StarBlock, R_enu_vf, R_vf_cam, p, t=None, jacobians=False):
    """Unwhitened residuals ``(k, 2)`` px and, if asked, Jacobians w.r.t. (a, b, p, t):
    shapes ``(k, 2, 3)``, ``(k, 2, 3)``, ``(k, 2, dim)``, ``(k, 2, 2)``.

    ``e = m(x, y; p) − q(o; p)`` is CAMERA_MODEL.residual; the chain here is the rotations':
    ``J_a = J_o R_vf_camᵀ [v×]``, ``J_b = J_o [s×]``, ``J_t = J_o (−[o×])[:, :2]`` (∂o/∂s ≈ I: the
    image-motion rotation is tiny)."""
    v = block.s_enu @ R_enu_vf  # rows: R_enu_vfᵀ s
    s_cam = v @ R_vf_cam  # rows: R_vf_camᵀ v
    if t is not None:
        o_cam = s_cam + np.cross(np.array([t[0], t[1], 0.0]), s_cam)  # Exp([t, 0]) s to first order (|t| ~ 1e-5 rad)
    else:
        o_cam = s_cam
    if not jacobians:
        return CAMERA_MODEL.residual(block.x_px, block.y_px, o_cam, p, block.pixel_size_mm), None
    e, J_o, J_p = CAMERA_MODEL.residual(block.x_px, block.y_px, o_cam, p, block.pixel_size_mm, jacobians=True)
    dS_da = np.einsum("ij,kjl->kil", R_vf_cam.T, skew(v))  # ∂s/∂a = R_vf_camᵀ [v×]
    J_a = np.einsum("kij,kjl->kil", J_o, dS_da)
    J_b = np.einsum("kij,kjl->kil", J_o, skew(s_cam))  # ∂s/∂b = [s×]
    J_t = np.einsum("kij,kjl->kil", J_o, skew(-o_cam)[:, :, :2]) if t is not None else None  # ∂o/∂t = −[o×][:, :2]
    return e, (J_a, J_b, J_p, J_t)


@dataclass(frozen=True)
class StarFactorKeys:
    """Which variables a star factor has; a ``None`` key means a constant (held) value."""

    frame: int
    camera: int | None  # None: the reference camera, R_vf_cam = I
    intrinsics: int | None  # None: intrinsics held at ``fixed_p``
    image_motion: int | None  # None: no image-motion variable
    fixed_p: np.ndarray | None = None


def star_factor(block: StarBlock, keys: StarFactorKeys) -> gtsam.CustomFactor:
    """A ``CustomFactor`` over the present keys, error = whitened stacked residuals (2k)."""
    key_list = [keys.frame]
    slots = {"a": 0}
    for name, k in (("b", keys.camera), ("p", keys.intrinsics), ("t", keys.image_motion)):
        if k is not None:
            slots[name] = len(key_list)
            key_list.append(k)
    eye = np.eye(3)

    def error(this, values, H):
        R = values.atRot3(keys.frame).matrix()
        C = values.atRot3(keys.camera).matrix() if keys.camera is not None else eye
        p = values.atVector(keys.intrinsics) if keys.intrinsics is not None else keys.fixed_p
        t = values.atVector(keys.image_motion) if keys.image_motion is not None else None
        e, J = star_residuals(block, R, C, p, t, jacobians=H is not None)
        wsq = block.whitening()
        bad = ~np.isfinite(e).all(axis=1)  # behind the camera: such a star must carry weight 0
        if bad.any():
            e = np.where(bad[:, None], 0.0, e)
            wsq = np.where(np.repeat(bad, 2), 0.0, wsq)
            if J is not None:
                J = tuple(None if j is None else np.where(bad[:, None, None], 0.0, j) for j in J)
        if H is not None:
            J_a, J_b, J_p, J_t = J
            H[slots["a"]] = J_a.reshape(-1, 3) * wsq[:, None]
            if "b" in slots:
                H[slots["b"]] = J_b.reshape(-1, 3) * wsq[:, None]
            if "p" in slots:
                H[slots["p"]] = J_p.reshape(-1, CAMERA_MODEL.dim) * wsq[:, None]
            if "t" in slots:
                H[slots["t"]] = J_t.reshape(-1, 2) * wsq[:, None]
        return e.ravel() * wsq

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * len(block)), gtsam.KeyVector(key_list), error)
