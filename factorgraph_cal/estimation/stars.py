"""All the stars of a calibration problem as flat arrays, and the star measurement equation
evaluated on them in one numpy pass (the fast path's residuals and Jacobians; method.md §5):

    v_j = R_enu_vf,nᵀ s_enu,j,   s_j = R_vf_cam,iᵀ v_j,   o_j = s_j + [t_g, 0] × s_j,
    e_j = m(x_j, y_j; p_i) − q(o_j; p_i)                                   (px; camera.CAMERA_MODEL)

and, with a changing rig (rig.py; covariate u of the block, camera i's ``[a, b, δ, a2, b2]``):
``s_j = (Exp(δ_i w_sky)ᵀ R_enu_vf,n R_vf_cam,i Exp(b_i u + b2_i u²))ᵀ s_enu,j`` and
``F → F (1 + 1e-6 (a_i u + a2_i u²))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.geometry.camera import CAMERA_MODEL, is_structural_zero


def exp_so3_batch(w: np.ndarray) -> np.ndarray:
    """Rodrigues ``Exp(w) = I + sin θ/θ [w×] + (1 − cos θ)/θ² [w×]²`` for (n, 3) → (n, 3, 3)."""
    th2 = np.einsum("ki,ki->k", w, w)
    th = np.sqrt(th2)
    small = th2 < 1e-16
    safe = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + A[:, None, None] * K + B[:, None, None] * (K @ K)


def _mul_sub(a, b, c, d):
    """``a b − c d`` where ``a`` or ``c`` may be a structural zero of the camera model's column-form
    Jacobians (camera.is_structural_zero): no array operation is spent on it."""
    if is_structural_zero(a):
        return -(c * d)
    if is_structural_zero(c):
        return a * b
    return a * b - c * d


def _row_cross(u, s):
    """``u [s×] = u × s`` for a Jacobian row ``u`` (3 columns) and a direction ``s`` (3 columns)."""
    (u0, u1, u2), (sx, sy, sz) = u, s
    return _mul_sub(u1, sz, u2, sy), _mul_sub(u2, sx, u0, sz), _mul_sub(u0, sy, u1, sx)


@dataclass
class State:
    """All variables of the star graph as arrays: R_enu_vf (N,3,3), R_vf_cam (I,3,3), p (I,5), t_rad (G,2),
    and with a changing rig its vector per camera (I, rig.N_COMPONENTS), held components at their priors."""

    R_enu_vf: np.ndarray
    R_vf_cam: np.ndarray
    p: np.ndarray
    t_rad: np.ndarray | None
    rig: np.ndarray | None = None

    def copy(self) -> "State":
        return State(self.R_enu_vf.copy(), self.R_vf_cam.copy(), self.p.copy(),
                     None if self.t_rad is None else self.t_rad.copy(),
                     None if self.rig is None else self.rig.copy())


class StarArrays:
    """Every star of ``problem.blocks`` concatenated, blocks sorted by (camera, frame): each camera's
    stars are one contiguous run (its products need no gather)."""

    def __init__(self, problem: gr.Problem):
        self.problem = problem
        self.keys = sorted(problem.blocks, key=lambda k: (k[1], k[0]))
        blocks = [problem.blocks[k] for k in self.keys]
        self.sizes = np.array([len(b) for b in blocks], dtype=np.int64)
        self.start = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)
        self.block_frame = np.array([k[0] for k in self.keys], dtype=np.int64)
        self.block_cam = np.array([k[1] for k in self.keys], dtype=np.int64)
        self.x_px = np.concatenate([b.x_px for b in blocks])
        self.y_px = np.concatenate([b.y_px for b in blocks])
        self.s_enu = np.concatenate([b.s_enu for b in blocks])
        self.brightness = np.concatenate([b.brightness for b in blocks])  # flux or 10^(−0.4 Hp) (noise.py)
        self.block = np.repeat(np.arange(len(blocks)), self.sizes)
        self.frame = self.block_frame[self.block]
        self.cam = self.block_cam[self.block]
        self.pixel_mm = problem.pixel_size_mm[self.cam]
        ends = np.append(self.start, len(self.x_px))
        first = np.searchsorted(self.block_cam, np.arange(problem.n_cameras + 1))
        self.cam_span = [(int(ends[first[i]]), int(ends[first[i + 1]])) for i in range(problem.n_cameras)]
        self.sigma_px = np.ones(len(self.x_px))
        self.weight = np.ones(len(self.x_px))
        self.pull()
        # the blocks in frame order, and where each frame's run starts (for the per-frame sums)
        self.frame_perm = np.argsort(self.block_frame, kind="stable")
        self.frame_block_start = np.searchsorted(self.block_frame[self.frame_perm], np.arange(problem.n_frames))
        # a changing rig (rig.py): its covariate per block and star, and its columns in the Jacobian
        self.rig = problem.rig if problem.has_rig else None
        self.rig_columns = self.rig.columns if self.rig is not None else ()  # the rig's Jacobian columns
        self.n_rig = len(self.rig_columns)
        if self.rig is not None:
            fn = problem.frame_numbers
            self.block_u = np.array([self.rig.u.get((int(fn[n]), i), 0.0) for (n, i) in self.keys], dtype=float)
            self.u = self.block_u[self.block]

    def __len__(self):
        return len(self.x_px)

    def pull(self):
        """Read the blocks' current sigmas and IRLS weights (fit() updates them between solves)."""
        blocks = [self.problem.blocks[k] for k in self.keys]
        self.sigma_px = np.concatenate([b.sigma_px for b in blocks])
        self.weight = np.concatenate([b.weight for b in blocks])

    def split(self, a: np.ndarray) -> dict:
        """Per-star array → {(n, i): rows of that block}."""
        ends = np.append(self.start[1:], len(a)).tolist()
        return {key: a[s0:s1] for key, s0, s1 in zip(self.keys, self.start.tolist(), ends)}

    def evaluate(self, st: State, jacobians: bool = False):
        """Unwhitened residuals ``e`` (R, 2) px and, if asked, (J_a, J_b, J_p, J_t) per star as in
        factors.star_residuals: ``(R,2,3)``, ``(R,2,3)``, ``(R,2,dim)``, ``(R,2,2)``."""
        if not jacobians:
            return self._evaluate(st, None), None
        has_t = st.t_rad is not None
        nl, dim = (5 if has_t else 3), CAMERA_MODEL.dim
        X = np.empty((len(self), 2, nl + 3 + dim + self.n_rig + 1))
        e = self._evaluate(st, X)
        return e, (X[:, :, :3], X[:, :, nl:nl + 3], X[:, :, nl + 3:nl + 3 + dim], X[:, :, 3:5] if has_t else None)

    def rig_jacobian(self, st: State) -> np.ndarray:
        """∂e/∂(rig vector) (R, 2, rig.N_COMPONENTS) at ``st`` (unwhitened; every component, free or not)."""
        has_t = st.t_rad is not None
        nl, dim = (5 if has_t else 3), CAMERA_MODEL.dim
        X = np.empty((len(self), 2, nl + 3 + dim + rg.N_COMPONENTS + 1))
        self._evaluate(st, X, rig_columns=tuple(range(rg.N_COMPONENTS)))
        return X[:, :, nl + 3 + dim:nl + 3 + dim + rg.N_COMPONENTS].copy()

    def _evaluate(self, st: State, X: np.ndarray | None, w: np.ndarray | None = None, rig_columns=None,
                  column_major: bool = False):
        """Residuals (R, 2); with ``X`` (R, 2, nl + 3 + dim + 1) also the Jacobians written into its
        columns ``[J_a | J_t | J_b | J_p | −r]`` (nl = 3 or 5 with image motion, dim the camera model's),
        whitened by ``w`` when given (a star behind the camera gets weight 0 and zero rows); with
        ``column_major`` X is the transposed layout (nl + 3 + dim + 1, 2, R), written in place.  The camera
        part, ``e = m − q`` with ``J_o = ∂e/∂o`` and ``J_p = ∂e/∂p``, is CAMERA_MODEL.residual_columns;
        the rotation chain, column by column:

            s = (R_enu_vf R_vf_cam)ᵀ s_enu,  o = s + [t, 0] × s,
            J_b = J_o [s×],  J_a = J_o R_vf_camᵀ [v×] = J_b R_vf_camᵀ,  J_t = J_o (−[o×])[:, :2]
        """
        Mg = np.einsum("gij,gjk->gik", st.R_enu_vf[self.block_frame], st.R_vf_cam[self.block_cam])  # R_enu_vf R_vf_cam
        rig = self.rig if st.rig is not None else None
        p_cols = st.p.T[:, self.cam]
        if rig is not None:  # Exp(δ w_sky)ᵀ R_enu_vf R_vf_cam Exp(b u) per block, F (1 + 1e-6 a u) per star
            Rd = exp_so3_batch(st.rig[:, 4:5] * rig.w_sky[None, :])  # (I, 3, 3)
            Mg = np.einsum("gji,gjk->gik", Rd[self.block_cam], Mg)
            ub = self.block_u[:, None]
            Mg = np.einsum("gij,gjk->gik", Mg, exp_so3_batch(st.rig[self.block_cam, 1:4] * ub
                                                             + st.rig[self.block_cam, 6:9] * ub * ub))
            scale_F = 1.0 + 1e-6 * (st.rig[self.cam, 0] * self.u + st.rig[self.cam, 5] * self.u * self.u)
            p_cols = p_cols.copy()
            p_cols[0] = p_cols[0] * scale_F
        s = np.einsum("kji,kj->ki", Mg[self.block], self.s_enu)
        sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
        if st.t_rad is not None:
            t = st.t_rad[self.block]
            tx, ty = t[:, 0], t[:, 1]
            ox, oy, oz = sx + ty * sz, sy - tx * sz, sz + tx * sy - ty * sx
        else:
            ox, oy, oz = sx, sy, sz
        e_cols, J_o, J_p = CAMERA_MODEL.residual_columns(self.x_px, self.y_px, (ox, oy, oz), p_cols,
                                                         self.pixel_mm, jacobians=X is not None)
        e = np.empty((len(s), 2))
        e[:, 0], e[:, 1] = e_cols
        if X is None:
            return e
        has_t = st.t_rad is not None
        nl = 5 if has_t else 3
        Xt = X if column_major else np.empty((X.shape[2], 2, len(s)))  # column-major: each write is contiguous
        for r in (0, 1):  # J_b = J_o [s×]
            Xt[nl, r], Xt[nl + 1, r], Xt[nl + 2, r] = _row_cross(J_o[r], (sx, sy, sz))
        for i, (s0, s1) in enumerate(self.cam_span):  # J_a = J_b R_vf_camᵀ: J_a[:, l] = Σ_j J_b[:, j] R[l, j]
            R = st.R_vf_cam[i]
            Jb = Xt[nl:nl + 3, :, s0:s1]
            for l in range(3):
                Xt[l, :, s0:s1] = Jb[0] * R[l, 0] + Jb[1] * R[l, 1] + Jb[2] * R[l, 2]
        if has_t:  # J_t = J_o ∂o/∂t, ∂o/∂t = −[o×][:, :2] to first order: (o × J_o row)[:2]
            for r in (0, 1):
                u0, u1, u2 = J_o[r]
                Xt[3, r], Xt[4, r] = _mul_sub(u2, oy, u1, oz), _mul_sub(u0, oz, u2, ox)
        j = nl + 3
        for r in (0, 1):
            for c in range(CAMERA_MODEL.dim):
                Xt[j + c, r] = J_p[r][c]
        if rig is not None:  # ∂e/∂a = ∂e/∂F_j F u 1e-6, ∂e/∂F = ∂e/∂F_j (1 + 1e-6 a u), ∂e/∂b = J_b u, ∂e/∂δ = −J_b w_cam
            jr = j + CAMERA_MODEL.dim
            F_cam = st.p[self.cam, 0]
            w_cam = np.einsum("gji,j->gi", Mg, rig.w_sky)[self.block]  # the sky's rate in camera axes
            cols = self.rig_columns if rig_columns is None else rig_columns  # only the free components'
            u = self.u
            for r in (0, 1):
                dF = Xt[j, r].copy()
                Xt[j, r] = dF * scale_F
                Jb = Xt[nl:nl + 3, r]
                for k, c in enumerate(cols):  # [a, b_x, b_y, b_z, δ, a2, b2_x, b2_y, b2_z] (the quadratic: × u again)
                    if c in (0, 5):
                        Xt[jr + k, r] = dF * F_cam * 1e-6 * (u if c == 0 else u * u)
                    elif c == 4:
                        Xt[jr + k, r] = -(Jb[0] * w_cam[:, 0] + Jb[1] * w_cam[:, 1] + Jb[2] * w_cam[:, 2])
                    else:
                        Xt[jr + k, r] = Jb[(c - 1) % 5] * (u if c < 4 else u * u)
        if w is None:
            Xt[-1] = 0.0
        else:
            bad = ~np.isfinite(e).all(axis=1)
            w = np.where(bad, 0.0, w)
            Xt[-1, 0], Xt[-1, 1] = -e[:, 0], -e[:, 1]
            if bad.any():
                Xt[:, :, bad] = 0.0
            Xt *= w
        if not column_major:
            X[...] = Xt.transpose(2, 1, 0)
        return e

    def whitening(self) -> np.ndarray:
        """``sqrt(w_j)/σ_j`` per star."""
        return np.sqrt(self.weight) / self.sigma_px
