"""Misidentified stars, rejected by the virtual camera itself (on any session, any night).

A star whose catalog id is wrong has a catalog direction ``s_r`` that no attitude carries its measured
direction ``e_r`` (VF) onto, while the other stars of the frame agree on one attitude. Per frame:

1. **Consensus** (RANSAC over pairs of stars): every pair (i, j) of the brightest ``MAX_PAIR_STARS``
   stars, at least ``MIN_PAIR_SEPARATION_DEG`` apart where the frame has such pairs (stars of two cameras),
   whose angle agrees between VF and ENU, gives a rotation by TRIAD, ``R_p = [s_i, s_ij, s_i × s_ij]
   [e_i, e_ij, e_i × e_ij]ᵀ``. A star is consistent with it when ``∠(R_p e_r, s_r) < K_c σ_r,p``,
   ``σ_r,p = √(σ_r² + σ_p²)``, ``σ_p = √(σ_i² + σ_j²) / sin ∠(e_i, e_j)`` (the pair rotation's error);
   the pair with the least MSAC cost ``Σ_r min((∠ / (K_c σ_r,p))², 1)`` wins, and its consistent stars
   are kept if they are a majority of the frame (else the frame has no attitude: all its stars rejected).
2. **Iterative rejection** against the predicted residual: with the Wahba attitude of the kept stars and
   its P_θ, each star's residual ``ρ_r = e_r × R̂ᵀ s_r`` (rad, ⟂ e_r) has the predicted covariance
   ``C_r = (σ_r² + σ_c²)(I − e_r e_rᵀ) + [e_r×] P_θ [e_r×]ᵀ`` (its own noise, its camera's common image
   motion, the attitude's error; the leverage of the star on its attitude is not subtracted, which keeps
   the test on the safe side); the star of largest ``χ²_r = ρ_rᵀ C_r⁺ ρ_r`` is dropped while it exceeds
   ``REJECT_CHI2`` (χ²(2) at p = 1e-4: 4.3σ), and the attitude recomputed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.geometry import rotations

K_CONSENSUS = 10.0  # inlier tolerance of a pair's rotation, in σ_r,p: a coarse filter, step 2 is the fine one
MIN_PAIR_SEPARATION_DEG = 15.0  # pairs across cameras (45° apart in the paper unit) fix all three axes well
MIN_PAIR_ANGLE_DEG = 0.5  # closer pairs leave the rotation about their common direction undefined
MAX_PAIR_STARS = 24  # pairs among the 24 brightest stars: 276 rotations per frame
REJECT_CHI2 = 18.42  # χ²(2) exceeded with probability 1e-4 (k = 4.29σ): ≈ 0.8 good stars of 7900 per session
MIN_STARS = 3  # fewer stars cannot say which one is wrong


def _angle(a, b) -> np.ndarray:
    """Angle between unit vectors (rows), rad."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def triad(e_i, e_j, s_i, s_j) -> np.ndarray:
    """Rotations ``R`` (P, 3, 3) with ``R e_i = s_i`` exactly and ``R e_j`` in the plane of ``s_i, s_j``."""
    def frame(a, b):
        t2 = np.cross(a, b)
        t2 /= np.linalg.norm(t2, axis=-1, keepdims=True)
        return np.stack([a, t2, np.cross(a, t2)], axis=-1)  # columns

    return np.einsum("pij,pkj->pik", frame(s_i, s_j), frame(e_i, e_j))


def consensus(e_vf, s_enu, sigma_rad) -> np.ndarray:
    """The stars (bool mask) consistent with the best pair rotation (module docstring, step 1); all False
    when no rotation has a majority. Frames with fewer than MIN_STARS stars are returned as they are."""
    n = len(e_vf)
    if n < MIN_STARS:
        return np.ones(n, bool)
    top = min(n, MAX_PAIR_STARS)
    i, j = np.triu_indices(top, 1)
    sep = _angle(e_vf[i], e_vf[j])
    wide = sep >= np.radians(MIN_PAIR_SEPARATION_DEG)
    keep = wide if wide.any() else sep >= np.radians(MIN_PAIR_ANGLE_DEG)
    sig_ij = np.hypot(sigma_rad[i], sigma_rad[j])
    keep &= np.abs(sep - _angle(s_enu[i], s_enu[j])) < K_CONSENSUS * sig_ij  # the pair itself agrees
    i, j, sep, sig_ij = i[keep], j[keep], sep[keep], sig_ij[keep]
    if len(i) == 0:
        return np.zeros(n, bool)
    R = triad(e_vf[i], e_vf[j], s_enu[i], s_enu[j])
    res = _angle(np.einsum("pij,rj->pri", R, e_vf), s_enu[None])  # (P, n)
    sig_p = sig_ij / np.sin(sep)
    tol = K_CONSENSUS * np.sqrt(sigma_rad[None] ** 2 + sig_p[:, None] ** 2)
    cost = np.minimum((res / tol) ** 2, 1.0).sum(axis=1)
    best = int(np.argmin(cost))
    inlier = res[best] < tol[best]
    return inlier if inlier.sum() > n / 2 else np.zeros(n, bool)


def residual_chi2(vc: vcm.VirtualCamera, e_vf, s_enu, sigma_rad, R_enu_vf, P_theta) -> np.ndarray:
    """``χ²_r = ρ_rᵀ C_r⁺ ρ_r`` of each star (module docstring, step 2), 2 degrees of freedom."""
    s_vf = s_enu @ R_enu_vf  # rows: R̂ᵀ s_r
    rho = np.cross(e_vf, s_vf)
    # a tangent basis (u, v) ⟂ e_r
    a = np.where(np.abs(e_vf[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = np.cross(e_vf, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(e_vf, u)
    B = np.stack([u, v], axis=-1)  # (n, 3, 2)
    X = rotations.skew(e_vf)
    C = (sigma_rad**2 + vc.image_motion_sigma_rad**2)[:, None, None] * np.eye(2)[None]
    C = C + np.einsum("rai,rab,bc,rdc,rdj->rij", B, X, P_theta, X, B)
    r2 = np.einsum("rai,ra->ri", B, rho)
    return np.einsum("ri,rij,rj->r", r2, np.linalg.inv(C), r2)


def screen_frame(vc: vcm.VirtualCamera, fs: vcm.FrameStars) -> np.ndarray:
    """The stars of one frame that are kept (bool mask): consensus, then iterative rejection."""
    n = len(fs.camera)
    e = np.empty((n, 3))
    for cid in np.unique(fs.camera):
        m = fs.camera == cid
        e[m] = vc.directions_vf(cid, fs.x_px[m], fs.y_px[m], fs.u_of(cid))
    sig = fs.sigma_rad(vc)
    keep = consensus(e, fs.s_enu, sig)
    while keep.sum() >= MIN_STARS:
        k = np.flatnonzero(keep)
        R = vcm.pooled_attitude(e[k], fs.s_enu[k], sig[k])
        P = vcm.error_model(vc, fs.camera[k], fs.x_px[k], fs.y_px[k], e[k], sig[k], fs.u, R)["total"]
        chi2 = residual_chi2(vc, e[k], fs.s_enu[k], sig[k], R, P)
        worst = int(np.argmax(chi2))
        if chi2[worst] <= REJECT_CHI2:
            break
        keep[k[worst]] = False
    return keep


def screen(vc: vcm.VirtualCamera, stars: dict) -> dict:
    """Every frame's stars without the ones screen_frame rejects; ``FrameStars.rejected_camera`` holds the
    cameras of the rejected ones (their count per frame goes to the attitude CSV)."""
    out = {}
    for f, fs in stars.items():
        keep = screen_frame(vc, fs)
        cb = None if fs.catalog_brightness is None else fs.catalog_brightness[keep]
        out[f] = replace(fs, camera=fs.camera[keep], x_px=fs.x_px[keep], y_px=fs.y_px[keep], s_enu=fs.s_enu[keep],
                         brightness=fs.brightness[keep], catalog_brightness=cb, rejected_camera=fs.camera[~keep])
    return out
