"""Rotations: the one place that states the conventions.

* ``R_a_b`` maps coordinates in frame ``b`` to frame ``a``:  ``v_a = R_a_b @ v_b``.
  So ``s_cam = R_vf_cam.T @ R_enu_vf.T @ s_enu``.
* Perturbations are on the right, as in GTSAM: ``R ⊕ δ = R · Exp(δ)``, so a
  rotation's covariance is in the axes of the rotated frame ``b``.
* Euler angles ``ypr = (psi, theta, gamma)`` (heading clockwise, pitch, roll):
  ``R = Rz(-psi) · Rx(theta) · Ry(gamma)``; inverse ``theta = asin(R[2,1])``,
  ``psi = atan2(R[0,1], R[1,1])``, ``gamma = atan2(-R[2,0], R[2,2])``
  (session-format.md).
* Quaternions are ``[w, x, y, z]``, Hamilton, ``w >= 0`` on output.

Plain NumPy; functions accept stacks (``(..., 3)`` vectors, ``(..., 3, 3)``
matrices) where that is cheap.
"""

from __future__ import annotations

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD as _ARCSEC_RAD

_SMALL_ANGLE_RAD = 1e-4  # below this, Taylor series replace sin/cos ratios


def Rx(a_rad: float) -> np.ndarray:
    """Right-handed rotation about x: ``[[1,0,0],[0,c,-s],[0,s,c]]``."""
    c, s = np.cos(a_rad), np.sin(a_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def Ry(a_rad: float) -> np.ndarray:
    """Right-handed rotation about y: ``[[c,0,s],[0,1,0],[-s,0,c]]``."""
    c, s = np.cos(a_rad), np.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def Rz(a_rad: float) -> np.ndarray:
    """Right-handed rotation about z: ``[[c,-s,0],[s,c,0],[0,0,1]]``."""
    c, s = np.cos(a_rad), np.sin(a_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def matrix_from_ypr_rad(ypr_rad) -> np.ndarray:
    """``R = Rz(-psi) · Rx(theta) · Ry(gamma)`` from ``(psi, theta, gamma)`` in rad."""
    psi, theta, gamma = (float(a) for a in ypr_rad)
    return Rz(-psi) @ Rx(theta) @ Ry(gamma)


def ypr_rad_from_matrix(R) -> np.ndarray:
    """Inverse of :func:`matrix_from_ypr_rad`: ``(psi, theta, gamma)`` in rad.

    ``theta`` is in [-π/2, π/2]; ``psi`` and ``gamma`` in (-π, π].  At
    ``|theta| = π/2`` (gimbal lock) psi and gamma are not separable; the
    formula then returns whatever atan2 gives for the rounded entries.
    """
    R = np.asarray(R, dtype=float)
    theta = np.arcsin(np.clip(R[2, 1], -1.0, 1.0))
    psi = np.arctan2(R[0, 1], R[1, 1])
    gamma = np.arctan2(-R[2, 0], R[2, 2])
    return np.array([psi, theta, gamma])


def matrix_from_ypr_deg(ypr_deg) -> np.ndarray:
    """:func:`matrix_from_ypr_rad` with the angles in degrees (session.toml's unit)."""
    return matrix_from_ypr_rad(np.radians(np.asarray(ypr_deg, dtype=float)))


def ypr_deg_from_matrix(R) -> np.ndarray:
    """:func:`ypr_rad_from_matrix` in degrees."""
    return np.degrees(ypr_rad_from_matrix(R))


def skew(v) -> np.ndarray:
    """``[v×]``, the matrix with ``skew(v) @ w == cross(v, w)``; stacks ``(..., 3)``."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def exp_so3(omega_rad) -> np.ndarray:
    """Rodrigues: ``Exp(ω) = I + (sin θ/θ)[ω×] + ((1 − cos θ)/θ²)[ω×]²``, θ = |ω|."""
    omega = np.asarray(omega_rad, dtype=float)
    theta2 = np.sum(omega * omega, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = skew(omega)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def quaternion_wxyz_from_matrix(R) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` (w ≥ 0) of a rotation matrix, Shepperd's method.

    Picks the largest of ``(1 + trace, 1 + 2R_ii − trace)`` as pivot, so it is
    accurate for every rotation, including half turns.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    pivots = np.concatenate([tr[:, None], diag], axis=1)
    k = np.argmax(pivots, axis=1)
    r = lambda i, j: R[:, i, j]  # noqa: E731
    # the four candidate quaternions (unnormalized: each is 4·q_pivot · q)
    cands = np.stack([
        np.stack([1.0 + tr, r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)], axis=1),
        np.stack([r(2, 1) - r(1, 2), 1.0 + 2.0 * r(0, 0) - tr, r(0, 1) + r(1, 0), r(0, 2) + r(2, 0)], axis=1),
        np.stack([r(0, 2) - r(2, 0), r(0, 1) + r(1, 0), 1.0 + 2.0 * r(1, 1) - tr, r(1, 2) + r(2, 1)], axis=1),
        np.stack([r(1, 0) - r(0, 1), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1), 1.0 + 2.0 * r(2, 2) - tr], axis=1),
    ], axis=0)
    q = cands[k, np.arange(R.shape[0])]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(shape + (4,))


def matrix_from_quaternion_wxyz(q) -> np.ndarray:
    """Rotation matrix of a (normalized here) quaternion ``[w, x, y, z]``."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def log_so3(R) -> np.ndarray:
    """``Log(R)``: the rotation vector ω (rad, |ω| ≤ π) with ``Exp(ω) = R``.

    Through the quaternion: ``ω = 2 atan2(|q_v|, w) q_v / |q_v|``, accurate near
    0 and near π alike.
    """
    q = quaternion_wxyz_from_matrix(R)
    w = q[..., 0]
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    small = n < 1e-12
    safe = np.where(small, 1.0, n)
    # near zero: 2 atan2(n, w)/n → 2/w
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300), 2.0 * np.arctan2(n, w) / safe)
    return v * scale[..., None]


def angle_rad(R) -> np.ndarray:
    """Rotation angle |Log(R)| in rad."""
    return np.linalg.norm(log_so3(R), axis=-1)


def nearest_rotation(M) -> np.ndarray:
    """The rotation closest to M in the Frobenius norm: ``U diag(1, 1, det(UVᵀ)) Vᵀ``."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def orthonormality_error(R) -> float:
    """``max |RᵀR − I|`` (entry-wise); 0 for an exact rotation."""
    R = np.asarray(R, dtype=float)
    return float(np.max(np.abs(R.T @ R - np.eye(3))))


def solve_wahba(e_b, e_a, weights=None) -> np.ndarray:
    """Wahba's problem by SVD (Markley 1988): the rotation ``R_a_b`` minimizing
    ``Σ_r w_r |e_a,r − R_a_b e_b,r|²``.

    ``B = Σ w_r e_a,r e_b,rᵀ = U S Vᵀ``, ``R_a_b = U diag(1, 1, det U det V) Vᵀ``.
    ``e_b``, ``e_a``: ``(n, 3)`` unit vectors (n ≥ 2, not all parallel).
    """
    e_b = np.asarray(e_b, dtype=float)
    e_a = np.asarray(e_a, dtype=float)
    if e_a.shape != e_b.shape or e_a.ndim != 2 or e_a.shape[1] != 3:
        raise ValueError(f"solve_wahba: expected two (n, 3) arrays, got {e_b.shape} and {e_a.shape}")
    if e_a.shape[0] < 2:
        raise ValueError(f"solve_wahba: needs at least 2 directions, got {e_a.shape[0]}")
    w = np.ones(len(e_a)) if weights is None else np.asarray(weights, dtype=float)
    B = (e_a * w[:, None]).T @ e_b
    U, S, Vt = np.linalg.svd(B)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    if S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("solve_wahba: the directions are all parallel; the rotation about them is undetermined")
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _wahba_from_pairs(e_b, e_a, i, j) -> np.ndarray:
    """Rotations ``R_a_b`` (m, 3, 3) from the star pairs ``(i[k], j[k])`` (Wahba on two directions)."""
    B = np.einsum("mk,ml->mkl", e_a[i], e_b[i]) + np.einsum("mk,ml->mkl", e_a[j], e_b[j])
    U, S, Vt = np.linalg.svd(B)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    D = np.zeros((len(i), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    return U @ D @ Vt, S[:, 1] > 1e-6 * S[:, 0]


def _star_pairs(n: int, max_pairs: int):
    """All pairs ``i < j`` of n stars in ``np.triu_indices(n, 1)`` order, or ``max_pairs`` of them drawn
    with a fixed seed (the same ones as indexing that list with ``default_rng(0).choice``) — without
    forming the n²/2 list, which for a camera's ~10⁵ stars would take tens of GB."""
    total = n * (n - 1) // 2
    if total <= max_pairs:
        return np.triu_indices(n, 1)
    pick = np.random.default_rng(0).choice(total, max_pairs, replace=False)
    rows = np.arange(n, dtype=np.int64)
    row_start = rows * (n - 1) - rows * (rows - 1) // 2  # index of (i, i + 1) in the row-major list
    i = np.searchsorted(row_start, pick, side="right") - 1
    j = pick - row_start[i] + i + 1
    return i, j


def solve_wahba_robust(e_b, e_a, *, min_gate_rad: float = 3e-4, k: float = 5.0, iterations: int = 5,
                       max_hypotheses: int = 400):
    """Wahba with gross outliers removed, for initial values: a misidentified star points somewhere
    else entirely, and with all other stars in one narrow field it can even take over the roll about
    the boresight (a least-squares start then never recovers).

    1. Gated least squares: solve, drop pairs whose angle exceeds ``max(k × median angle,
       min_gate_rad)``, solve again (a few rounds).  When at least half the pairs fit within
       ``min_gate_rad`` (median angle over all of them), that is the answer: a rotation that fits half
       the stars that well is the right one unless half of them are outliers.
    2. Otherwise least median of squares over two-star hypotheses: the rotation of every star pair
       (all pairs, or ``max_hypotheses`` drawn with a fixed seed), scored by the median angle
       ``|e_a − R e_b|`` over all stars (up to half the stars may be outliers); the best one, if it
       beats step 1, starts the gated iteration again.  Returns ``(R_a_b, inlier mask)``.
    """
    e_b = np.asarray(e_b, dtype=float)
    e_a = np.asarray(e_a, dtype=float)
    n = len(e_a)

    def angles(R_):
        return np.arccos(np.clip(np.sum((e_b @ R_.T) * e_a, axis=1), -1.0, 1.0))

    def gated(R):
        keep = np.ones(n, dtype=bool)
        first = True
        for _ in range(iterations):
            angle = angles(R)
            gate = max(k * float(np.median(angle if first else angle[keep])), min_gate_rad)
            new_keep = angle <= gate
            if new_keep.sum() < 2 or (np.array_equal(new_keep, keep) and not first):
                break
            keep, first = new_keep, False
            R = solve_wahba(e_b[keep], e_a[keep])
        return R, keep

    R, keep = gated(solve_wahba(e_b, e_a))
    median = float(np.median(angles(R)))
    if n < 4 or median <= min_gate_rad:
        return R, keep
    i, j = _star_pairs(n, max_hypotheses)
    R_h, ok = _wahba_from_pairs(e_b, e_a, i, j)
    R_h = R_h[ok]
    if len(R_h):
        med_h = np.median(np.arccos(np.clip(np.einsum("mnk,nk->mn", e_b @ R_h.transpose(0, 2, 1), e_a),
                                            -1.0, 1.0)), axis=1)
        best = int(np.argmin(med_h))
        if med_h[best] < median:
            R, keep = gated(R_h[best])
    return R, keep


def _group_medians(values: np.ndarray, group: np.ndarray, keep: np.ndarray, n_groups: int) -> np.ndarray:
    """np.median of ``values[keep]`` per group (NaN for a group with none kept)."""
    order = np.lexsort((values, ~keep, group))  # per group: the kept values first, ascending
    counts = np.bincount(group[keep], minlength=n_groups)
    start = np.searchsorted(group[order], np.arange(n_groups))
    lo = start + np.maximum(counts - 1, 0) // 2
    hi = start + counts // 2
    v = values[order]
    med = 0.5 * (v[np.minimum(lo, len(v) - 1)] + v[np.minimum(hi, len(v) - 1)])
    return np.where(counts > 0, med, np.nan)


def solve_wahba_robust_groups(e_b, e_a, group_start, *, min_gate_rad: float = 3e-4, k: float = 5.0,
                              iterations: int = 5) -> np.ndarray:
    """solve_wahba_robust on each group of rows ``[group_start[g], group_start[g + 1])`` at once: the gated
    least squares of step 1 as array operations over all groups (``B_g = Σ_r∈g e_a,r e_b,rᵀ``, one batched
    SVD), the least-median fallback of step 2 group by group where step 1 leaves the median angle above
    ``min_gate_rad``.  The same rotations as calling solve_wahba_robust per group (tested).  Returns
    R_a_b (G, 3, 3)."""
    e_b = np.asarray(e_b, dtype=float)
    e_a = np.asarray(e_a, dtype=float)
    starts = np.asarray(group_start, dtype=np.int64)
    G, n_rows = len(starts), len(e_a)
    sizes = np.diff(np.append(starts, n_rows))
    if G == 0:
        return np.zeros((0, 3, 3))
    if np.any(sizes < 1):
        raise ValueError("solve_wahba_robust_groups: every group needs at least one row")
    group = np.repeat(np.arange(G), sizes)
    outer = e_a[:, :, None] * e_b[:, None, :]  # (R, 3, 3)

    def solve(keep):
        B = np.add.reduceat(outer * keep[:, None, None], starts, axis=0)
        U, S, Vt = np.linalg.svd(B)
        D = np.zeros((G, 3, 3))
        D[:, 0, 0] = D[:, 1, 1] = 1.0
        D[:, 2, 2] = np.linalg.det(U) * np.linalg.det(Vt)
        return U @ D @ Vt, S[:, 1] > 1e-12 * np.maximum(S[:, 0], 1e-300)

    def angles(R):
        return np.arccos(np.clip(np.einsum("rk,rk->r", np.einsum("rkl,rl->rk", R[group], e_b), e_a), -1.0, 1.0))

    R, ok = solve(np.ones(n_rows, dtype=bool))
    keep = np.ones(n_rows, dtype=bool)
    active = ok.copy()  # groups still iterating (a degenerate group is left to solve_wahba_robust)
    for it in range(iterations):
        if not active.any():
            break
        angle = angles(R)
        gate = np.maximum(k * _group_medians(angle, group, keep, G), min_gate_rad)
        new_keep = angle <= gate[group]
        n_new = np.bincount(group[new_keep], minlength=G)
        same = np.bincount(group[new_keep != keep], minlength=G) == 0
        stop = (n_new < 2) | (same & (it > 0))
        active &= ~stop
        upd = active[group]
        keep = np.where(upd, new_keep, keep)
        R_new, ok_new = solve(keep)
        R = np.where(active[:, None, None], R_new, R)
        bad = active & ~ok_new
        ok &= ~bad
        active &= ok_new
    median = _group_medians(angles(R), group, np.ones(n_rows, dtype=bool), G)
    redo = ~ok | ((sizes >= 4) & ~(median <= min_gate_rad))
    for g in np.flatnonzero(redo).tolist():
        s0, s1 = starts[g], starts[g] + sizes[g]
        R[g] = solve_wahba_robust(e_b[s0:s1], e_a[s0:s1], min_gate_rad=min_gate_rad, k=k, iterations=iterations)[0]
    return R


def ypr_sigma_arcsec(R_vf_cam: np.ndarray, cov_rot: np.ndarray) -> np.ndarray:
    """1σ of (ψ, ϑ, γ) in arcsec from the right-perturbation covariance of R_vf_cam."""
    J = np.zeros((3, 3))
    h = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        plus = ypr_rad_from_matrix(R_vf_cam @ exp_so3(d))
        minus = ypr_rad_from_matrix(R_vf_cam @ exp_so3(-d))
        J[:, k] = np.angle(np.exp(1j * (plus - minus))) / (2 * h)
    return np.sqrt(np.maximum(np.diag(J @ cov_rot @ J.T), 0)) / _ARCSEC_RAD
