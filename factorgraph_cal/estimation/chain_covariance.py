"""The covariance of the fast path's reduced system when its frames form a chain (method.md §10: the
gyro factors link consecutive frames), without a dense inverse.

Order the variables as the touched frames f (3 each, in index order) and the border b (the calibration
vector and the families' variables).  When every frame couples only with its neighbours, the frames'
information H_ff is block tridiagonal (diagonal blocks D_n, off-diagonal B_n = H(n, n+1)) and

    W = H_ff⁻¹ H_fb,   P_bb = (H_bb − H_bf W)⁻¹,   P_fb = −W P_bb,
    P_ff = H_ff⁻¹ + W P_bb Wᵀ,

of which only the blocks within the band are needed (a factor's keys are one frame or two neighbours).
The band of H_ff⁻¹ comes from the block recursion (forward Schur complements S_n = D_n − B_{n−1}ᵀ
S_{n−1}⁻¹ B_{n−1}, then backward Z_nn = S_n⁻¹ + S_n⁻¹ B_n Z_{n+1,n+1} B_nᵀ S_n⁻¹,
Z_{n,n+1} = −S_n⁻¹ B_n Z_{n+1,n+1}): O(N) in the number of frames, where the dense inverse is O(N³).
"""

from __future__ import annotations

import gtsam
import numpy as np


class ChainCovariance:
    """The reduced system's covariance blocks within the band (module docstring)."""

    def __init__(self, frame_keys: list, border: list, P_bb: np.ndarray, W: np.ndarray, Z_nn: np.ndarray,
                 Z_next: np.ndarray):
        self.pos = {k: n for n, k in enumerate(frame_keys)}
        self.border_at, at = {}, 0
        for key, d in border:
            self.border_at[key] = (at, d)
            at += d
        self.P_bb, self.W, self.Z_nn, self.Z_next = P_bb, W, Z_nn, Z_next
        WP = W @ P_bb  # (N, 3, nb)
        self.P_fb = -WP
        self.P_nn = Z_nn + np.einsum("nib,njb->nij", WP, W)
        self.P_next = Z_next + np.einsum("nib,njb->nij", WP[:-1], W[1:])

    def _block(self, ki, kj) -> np.ndarray:
        pi, pj = self.pos.get(ki), self.pos.get(kj)
        if pi is None and pj is None:
            (a, da), (b, db) = self.border_at[ki], self.border_at[kj]
            return self.P_bb[a:a + da, b:b + db]
        if pi is None:
            return self._block(kj, ki).T
        if pj is None:
            b, db = self.border_at[kj]
            return self.P_fb[pi, :, b:b + db]
        if abs(pi - pj) > 1:
            raise KeyError("the chain covariance holds only neighbouring frames' cross blocks")
        if pi == pj:
            return self.P_nn[pi]
        return self.P_next[pi] if pj == pi + 1 else self.P_next[pj].T

    def _dim(self, key) -> int:
        return 3 if key in self.pos else self.border_at[key][1]

    def joint(self, keys) -> np.ndarray:
        """The joint covariance of ``keys`` (frames of the chain, border variables), in their order."""
        at = np.concatenate([[0], np.cumsum([self._dim(k) for k in keys])]).astype(int)
        out = np.empty((at[-1], at[-1]))
        for u, ku in enumerate(keys):
            for v in range(u, len(keys)):
                blk = self._block(ku, keys[v])
                out[at[u]:at[u + 1], at[v]:at[v + 1]] = blk
                out[at[v]:at[v + 1], at[u]:at[u + 1]] = blk.T
        return out


def chain_covariance(gfg: gtsam.GaussianFactorGraph, dims: list, frame_keys: list) -> ChainCovariance | None:
    """ChainCovariance of the Gaussian graph ``gfg`` on the variables ``dims`` ((key, dim) pairs), of which
    ``frame_keys`` (dimension 3 each) are the chain in order; None when two frames that are not
    neighbours share a factor (the system is then not block tridiagonal in that order)."""
    pos = {k: n for n, k in enumerate(frame_keys)}
    border = [(k, d) for k, d in dims if k not in pos]
    border_at, nb = {}, 0
    for k, d in border:
        border_at[k] = (nb, d)
        nb += d
    blocks = information_blocks(gfg, pos, border_at, len(frame_keys), nb)
    if blocks is None:
        return None
    return _solve_chain(frame_keys, border, *blocks)


def information_blocks(gfg: gtsam.GaussianFactorGraph, pos: dict, border_at: dict, N: int, nb: int):
    """The information ``H = Σ A_kᵀ A_k`` of the whitened factors of ``gfg`` in chain form: H_ff's diagonal
    blocks D (N, 3, 3) and first off-diagonal blocks B (N − 1, 3, 3) (frames at ``pos``), H_fb as C
    (N, 3, nb) and H_bb (nb, nb) (border variables at ``border_at``: key → (offset, dim)); None when a
    factor is on another variable or on two frames that are not neighbours.  Factors of one shape (the
    same border keys in the same places, the same row count) are stacked and their products taken at
    once: a Python step per factor only to read its Jacobian."""
    D, B = np.zeros((N, 3, 3)), np.zeros((max(N - 1, 0), 3, 3))
    C, H_bb = np.zeros((N, 3, nb)), np.zeros((nb, nb))
    groups: dict = {}
    for j in range(gfg.size()):
        f = gfg.at(j)
        keys = list(f.keys())
        if any(k not in pos and k not in border_at for k in keys):
            return None
        A, _ = f.jacobian()  # whitened, columns in the factor's key order
        sig = tuple(None if k in pos else k for k in keys) + (A.shape[0],)
        group = groups.setdefault(sig, ([], []))
        group[0].append(A)
        group[1].append([pos.get(k, -1) for k in keys])
    for sig, (As, ps) in groups.items():
        A, P = np.stack(As), np.array(ps, dtype=int)
        slots, at = [], 0
        for k in sig[:-1]:
            d = 3 if k is None else border_at[k][1]
            slots.append(slice(at, at + d))
            at += d
        for u, ku in enumerate(sig[:-1]):
            for v in range(u, len(slots)):
                kv = sig[v]
                blk = np.einsum("gmi,gmj->gij", A[:, :, slots[u]], A[:, :, slots[v]])
                if ku is None and kv is None:
                    step = P[:, v] - P[:, u]
                    if np.any(np.abs(step) > 1):
                        return None
                    same, up, down = step == 0, step == 1, step == -1
                    np.add.at(D, P[same, u], blk[same] if u == v else blk[same] + np.swapaxes(blk[same], 1, 2))
                    np.add.at(B, P[up, u], blk[up])
                    np.add.at(B, P[down, v], np.swapaxes(blk[down], 1, 2))
                elif ku is None or kv is None:
                    (f_slot, key), blk_f = ((u, kv), blk) if ku is None else ((v, ku), np.swapaxes(blk, 1, 2))
                    o, d = border_at[key]
                    Cv = C[:, :, o:o + d]
                    np.add.at(Cv, P[:, f_slot], blk_f)
                else:
                    (ou, du), (ov, dv) = border_at[ku], border_at[kv]
                    total = blk.sum(axis=0)
                    H_bb[ou:ou + du, ov:ov + dv] += total
                    if u != v:
                        H_bb[ov:ov + dv, ou:ou + du] += total.T
    return D, B, C, H_bb


def _solve_chain(frame_keys, border, D, B, C, H_bb) -> ChainCovariance:
    """The block recursion of the module docstring on H_ff's blocks D, B, H_fb's C and H_bb."""
    N = len(frame_keys)
    # forward: S_n and the right-hand sides y_n of H_ff W = H_fb
    S_inv = np.empty((N, 3, 3))
    y = C.copy()
    for n in range(N):
        S = D[n] - (B[n - 1].T @ S_inv[n - 1] @ B[n - 1] if n else 0.0)
        S_inv[n] = np.linalg.inv(S)
        if n:
            y[n] -= B[n - 1].T @ (S_inv[n - 1] @ y[n - 1])
    W = np.empty_like(C)
    Z_nn = np.empty((N, 3, 3))
    Z_next = np.empty((max(N - 1, 0), 3, 3))
    for n in range(N - 1, -1, -1):
        if n == N - 1:
            W[n] = S_inv[n] @ y[n]
            Z_nn[n] = S_inv[n]
        else:
            W[n] = S_inv[n] @ (y[n] - B[n] @ W[n + 1])
            G = S_inv[n] @ B[n]
            Z_next[n] = -G @ Z_nn[n + 1]
            Z_nn[n] = S_inv[n] + G @ Z_nn[n + 1] @ G.T
    schur = H_bb - np.einsum("nia,nib->ab", C, W)
    P_bb = np.linalg.inv(0.5 * (schur + schur.T))
    return ChainCovariance(list(frame_keys), border, P_bb, W, Z_nn, Z_next)


def chain_or_none(gfg, dims, frame_keys) -> ChainCovariance | None:
    """chain_covariance, or None when the frames are not a chain or the recursion meets a singular or
    indefinite block (the caller then asks GTSAM's Marginals, which names the variable)."""
    try:
        ch = chain_covariance(gfg, dims, frame_keys)
    except np.linalg.LinAlgError:
        return None
    if ch is None or not (np.all(np.isfinite(ch.P_bb)) and np.all(np.diagonal(ch.P_bb) > 0)
                          and np.all(np.diagonal(ch.Z_nn, axis1=1, axis2=2) > 0)):
        return None
    return ch


def trace_with(ch: ChainCovariance, gfg: gtsam.GaussianFactorGraph) -> float | None:
    """``tr(P H_g)`` of the chain's covariance P with the information H_g of the Gaussian graph ``gfg``
    (a family's linearized factors, on chain frames and border variables): Förstner's absorbed part of
    its redundancy, ``Σ_k tr(A_k P_k A_kᵀ)``, from the band of P in one pass; None when ``gfg`` is on
    another variable or links frames that are not neighbours."""
    blocks = information_blocks(gfg, ch.pos, ch.border_at, len(ch.pos), ch.P_bb.shape[0])
    if blocks is None:
        return None
    D, B, C, H_bb = blocks
    return float(np.sum(ch.P_nn * D) + 2.0 * np.sum(ch.P_next * B) + 2.0 * np.sum(ch.P_fb * C)
                 + np.sum(ch.P_bb * H_bb))
