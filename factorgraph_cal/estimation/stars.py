"""All the stars of a calibration problem as flat arrays, and the star measurement equation
evaluated on them in one numpy pass (the fast path's residuals and Jacobians; method.md §5):

    v_j = R_enu_vf,nᵀ s_enu,j,   s_j = R_vf_cam,iᵀ v_j,   o_j = s_j + [t_g, 0] × s_j,
    e_j = m(x_j, y_j; p_i) − q(o_j; p_i)                                   (px)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorgraph_cal.estimation import graph as gr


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


@dataclass
class State:
    """All variables of the star graph as arrays: R_enu_vf (N,3,3), R_vf_cam (I,3,3), p (I,5), t_rad (G,2)."""

    R_enu_vf: np.ndarray
    R_vf_cam: np.ndarray
    p: np.ndarray
    t_rad: np.ndarray | None

    def copy(self) -> "State":
        return State(self.R_enu_vf.copy(), self.R_vf_cam.copy(), self.p.copy(),
                     None if self.t_rad is None else self.t_rad.copy())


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

    def push_weights(self, w: np.ndarray):
        for key, part in self.split(w).items():
            self.problem.blocks[key].weight = part.copy()
        self.weight = w.copy()

    def evaluate(self, st: State, jacobians: bool = False):
        """Unwhitened residuals ``e`` (R, 2) px and, if asked, (J_a, J_b, J_p, J_t) per star as in
        factors.star_residuals: ``(R,2,3)``, ``(R,2,3)``, ``(R,2,5)``, ``(R,2,2)``."""
        if not jacobians:
            return self._evaluate(st, None), None
        has_t = st.t_rad is not None
        X = np.empty((len(self), 2, (5 if has_t else 3) + 9))
        e = self._evaluate(st, X)
        nl = 5 if has_t else 3
        return e, (X[:, :, :3], X[:, :, nl:nl + 3], X[:, :, nl + 3:nl + 8], X[:, :, 3:5] if has_t else None)

    def _evaluate(self, st: State, X: np.ndarray | None, w: np.ndarray | None = None):
        """Residuals (R, 2); with ``X`` (R, 2, nl + 9) also the Jacobians written into its columns
        ``[J_a | J_t | J_b | J_p | −r]`` (nl = 3 or 5 with image motion), whitened by ``w`` when given
        (a star behind the camera gets weight 0 and zero rows), element by element:

            s = (R_enu_vf R_vf_cam)ᵀ s_enu,  o = s + [t, 0] × s,  J_q = (F/a)/o_z [[1, 0, −o_x/o_z], [0, 1, −o_y/o_z]]
            J_b = −J_q [s×],  J_a = −J_q R_vf_camᵀ [v×] = J_b R_vf_camᵀ,  J_t = (J_q [o×])[:, :2]
        """
        Mg = np.einsum("gij,gjk->gik", st.R_enu_vf[self.block_frame], st.R_vf_cam[self.block_cam])  # R_enu_vf R_vf_cam
        s = np.einsum("kji,kj->ki", Mg[self.block], self.s_enu)
        sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
        if st.t_rad is not None:
            t = st.t_rad[self.block]
            tx, ty = t[:, 0], t[:, 1]
            ox, oy, oz = sx + ty * sz, sy - tx * sz, sz + tx * sy - ty * sx
        else:
            ox, oy, oz = sx, sy, sz
        p = st.p[self.cam]
        F, x0, y0, k1, k2 = p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4]
        dx, dy = self.x_px - x0, self.y_px - y0
        s2 = (self.pixel_mm / F) ** 2
        rho2 = s2 * (dx * dx + dy * dy)
        g = 1.0 + k1 * rho2 + k2 * rho2 * rho2
        f_px = F / self.pixel_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = 1.0 / oz
            front = oz > 0
            qx, qy = f_px * ox * inv_z, f_px * oy * inv_z
        e = np.empty((len(s), 2))
        e[:, 0] = dx * g - np.where(front, qx, np.nan)
        e[:, 1] = dy * g - np.where(front, qy, np.nan)
        if X is None:
            return e
        has_t = st.t_rad is not None
        nl = 5 if has_t else 3
        a_ = f_px * inv_z
        c0, c1 = -qx * inv_z, -qy * inv_z
        Xt = np.empty((X.shape[2], 2, len(s)))  # column-major: each write below is contiguous
        Xt[nl, 0], Xt[nl + 1, 0], Xt[nl + 2, 0] = c0 * sy, a_ * sz - c0 * sx, -a_ * sy  # J_b
        Xt[nl, 1], Xt[nl + 1, 1], Xt[nl + 2, 1] = c1 * sy - a_ * sz, -c1 * sx, a_ * sx
        for i, (s0, s1) in enumerate(self.cam_span):  # J_a = J_b R_vf_camᵀ: J_a[:, l] = Σ_j J_b[:, j] R[l, j]
            R = st.R_vf_cam[i]
            Jb = Xt[nl:nl + 3, :, s0:s1]
            for l in range(3):
                Xt[l, :, s0:s1] = Jb[0] * R[l, 0] + Jb[1] * R[l, 1] + Jb[2] * R[l, 2]
        if has_t:
            Xt[3, 0], Xt[4, 0] = -c0 * oy, c0 * ox - a_ * oz
            Xt[3, 1], Xt[4, 1] = a_ * oz - c1 * oy, c1 * ox
        gp = k1 + 2.0 * k2 * rho2
        j = nl + 3
        for row, d, q in ((0, dx, qx), (1, dy, qy)):
            dgp = d * gp
            Xt[j, row] = dgp * (-2.0 * rho2 / F) - q / F
            Xt[j + 1, row] = dgp * (-2.0 * s2 * dx)
            Xt[j + 2, row] = dgp * (-2.0 * s2 * dy)
            Xt[j + 3, row] = d * rho2
            Xt[j + 4, row] = d * rho2 * rho2
        Xt[j + 1, 0] -= g
        Xt[j + 2, 1] -= g
        if w is None:
            Xt[-1] = 0.0
        else:
            bad = ~np.isfinite(e).all(axis=1)
            w = np.where(bad, 0.0, w)
            Xt[-1, 0], Xt[-1, 1] = -e[:, 0], -e[:, 1]
            if bad.any():
                Xt[:, :, bad] = 0.0
            Xt *= w
        X[...] = Xt.transpose(2, 1, 0)
        return e

    def whitening(self) -> np.ndarray:
        """``sqrt(w_j)/σ_j`` per star."""
        return np.sqrt(self.weight) / self.sigma_px
