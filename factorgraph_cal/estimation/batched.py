"""The fast path: all star factors evaluated in one numpy pass, the LM step by Schur complement.

Same equations as :mod:`factorgraph_cal.estimation.factors` (the reference: one ``CustomFactor`` per
(frame, camera)), evaluated for every star of the session at once (performance-notes.md §8):

    v_j = R_enu_vf,nᵀ s_enu,j,   s_j = R_vf_cam,iᵀ v_j,   o_j = s_j + [t_g, 0] × s_j,
    e_j = m(x_j, y_j; p_i) − q(o_j; p_i)                                   (px)

whitened by ``sqrt(w_j)/σ_j``.  The Gauss–Newton system ``(JᵀJ + λI) δ = −Jᵀr`` of the whole
graph (stars, image-motion priors, intrinsics and orientation priors) is the same as the one
solve.levenberg_marquardt hands to GTSAM; here the variables local to one frame — its attitude
``a_n`` (3) and its image-motion tilts ``t_g`` (2 per camera) — are eliminated in batched numpy
(first each ``t_g``, then each ``a_n``), which leaves the Schur complement ``S δc = g_c`` on the
calibration keys ``C(i)``, ``K(i)`` (≤ 8 per camera).  That reduced system, together with the
prior factors linearized by GTSAM, is a ``gtsam.GaussianFactorGraph`` solved by GTSAM; the local
corrections follow by back-substitution ``δa_n = H_aa⁻¹ (g_a − H_ac δc)``.

The marginal covariance of the calibration keys is GTSAM's marginal of that reduced graph (the
Schur complement *is* the marginal information), and the image-motion covariances follow from
the block inverse ``P_tt = H_tt⁻¹ + E P_yy Eᵀ``, ``E = H_tt⁻¹ H_ty`` — no relinearization and no
Python callbacks (performance-notes.md §5).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, fields

import gtsam
import numpy as np

from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import stars as sm
from factorgraph_cal.estimation.fast_covariance import CALIBRATION, FastCovariances
from factorgraph_cal.estimation.solve import (IndeterminateError,
                                              lm_step_outcome)
from factorgraph_cal.estimation.stars import (  # noqa: F401 (re-exported)
    StarArrays, exp_so3_batch)
from factorgraph_cal.geometry import camera as cm

_NC = 3 + cm.CAMERA_MODEL.dim  # a camera's columns in the calibration vector: rotation, then intrinsics

REWHITEN_MAX_CHANGED = 1.0  # rewhiten when at most this fraction of the stars change otherwise than by one factor
_CHUNK_STARS = 100000  # stars per chunk of the normal-equation accumulation (5 × 14 numbers per star)


@dataclass
class State(sm.State):
    """The star graph's arrays (stars.State) and the extra families' variables (``extra``, gtsam.Values)."""

    extra: gtsam.Values | None = None

    def copy(self) -> "State":
        base = sm.State.copy(self)
        return State(**{f.name: getattr(base, f.name) for f in fields(sm.State)},
                     extra=None if self.extra is None else gtsam.Values(self.extra))


def _check_determined(Haa: np.ndarray, rcond: float = 1e-12) -> None:
    """Each frame's 3 × 3 attitude information (after the tilts are eliminated) must be positive
    definite: an eigenvalue ≤ rcond × the largest means a rotation axis no star constrains (all its
    stars rejected, or one star left).  Raises IndeterminateError with the first such frame's key."""
    ev = np.linalg.eigvalsh(Haa)
    bad = np.flatnonzero(ev[:, 0] <= rcond * np.maximum(ev[:, -1], 1e-300))
    if len(bad):
        raise IndeterminateError(gr.A(int(bad[0])), f"frame index {int(bad[0])}: attitude information singular")


@dataclass
class Layout:
    """The calibration vector c: per camera [rot (3, non-reference), p (the camera model's, free
    intrinsics)], in graph.camera_keys order; ``cols[i, :]`` maps camera i's 3 + dim local columns into c
    (``Mc`` = unused)."""

    keys: list  # (camera, kind, key) as graph.camera_keys
    dims: list
    offsets: list
    Mc: int
    cols: np.ndarray  # (I, nc)
    nc: int = _NC  # a camera's local columns: rotation, intrinsics, and with a changing rig its vector (rig.py)

    @classmethod
    def of(cls, problem: gr.Problem, options: gr.GraphOptions) -> "Layout":
        keys = gr.camera_keys(problem, options)
        rig_cols = problem.rig.columns if problem.has_rig else ()
        nc = _NC + len(rig_cols)
        dims = [3 if kind == "rot" else cm.CAMERA_MODEL.dim if kind == "p" else int(problem.rig.free[i].sum())
                for i, kind, _ in keys]
        offsets = list(np.concatenate([[0], np.cumsum(dims)[:-1]]).astype(int)) if keys else []
        Mc = int(sum(dims))
        cols = np.full((problem.n_cameras, nc), Mc, dtype=np.int64)
        for (i, kind, _), off, d in zip(keys, offsets, dims):
            if kind == "rot":
                cols[i, :3] = np.arange(off, off + 3)
            elif kind == "p":
                cols[i, 3:_NC] = np.arange(off, off + d)
            else:
                cols[i, [_NC + rig_cols.index(int(c)) for c in problem.rig.free_index(i)]] = np.arange(off, off + d)
        return cls(keys, dims, offsets, Mc, cols, nc)


def _prior_graph(problem: gr.Problem, options: gr.GraphOptions) -> gtsam.NonlinearFactorGraph:
    """The non-star factors on the calibration keys (intrinsics and orientation priors), as GTSAM factors."""
    g = gtsam.NonlinearFactorGraph()
    gr.IntrinsicsPriorFamily().add(g, None, problem, options)
    gr.OrientationPriorFamily().add(g, None, problem, options)
    gr.RigPriorFamily().add(g, None, problem, options)
    return g


class FastStarGraph(FastCovariances):
    """The default graph (stars, image-motion priors, intrinsics and orientation priors) on arrays, and
    the extra ``families`` (``family_scales``: name → noise scale) as GTSAM factors linearized into the
    reduced system: the frames they touch keep their attitude in GTSAM's graph (families.py)."""

    def __init__(self, problem: gr.Problem, options: gr.GraphOptions, stars: StarArrays | None = None,
                 families=(), family_scales: dict | None = None):
        self.problem, self.options = problem, options
        self.stars = stars if stars is not None else StarArrays(problem)  # a given one keeps its sigmas/weights
        self.layout = Layout.of(problem, options)
        self.priors = _prior_graph(problem, options)
        self.sigma_c = options.image_motion_sigma_rad
        I = problem.n_cameras
        self.scale_c = np.ones(self.layout.Mc)
        for (i, kind, key), off, d in zip(self.layout.keys, self.layout.offsets, self.layout.dims):
            self.scale_c[off:off + d] = gr.key_scale_rad(problem, key, d)
        self.I = I
        self._init_families(tuple(families), family_scales or {})

    def _init_families(self, families, scales):
        pb = self.problem
        self.families = families
        self.fam_vars = [v for fam in families for v in fam.variables(pb, self.options)]
        self.fam_graph = gtsam.NonlinearFactorGraph()
        for fam in families:
            self.fam_graph.push_back(fam.factors(pb, self.options, scales.get(fam.name, 1.0)))
        self.touched = np.zeros(pb.n_frames, dtype=bool)
        known = {k for _, _, k in self.layout.keys} | {v.key for v in self.fam_vars}
        fam_keys = list(self.fam_graph.keys())  # the keys of all the families' factors (one set, from GTSAM)
        for key in fam_keys:
            sym = gtsam.Symbol(key)
            if chr(sym.chr()) == "a" and sym.index() < pb.n_frames:
                self.touched[sym.index()] = True
            elif key not in known:
                raise ValueError(f"a factor of the extra families is on {gtsam.DefaultKeyFormatter(key)}, which "
                                 "is neither a frame attitude, a camera key of this graph nor a family variable")
        self.touched_frames = np.flatnonzero(self.touched)
        self.families_on_cameras = any(k in {key for _, _, key in self.layout.keys} for k in fam_keys)
        self.has_families = bool(families)
        self._fam_gaussian = all(not getattr(f, "robust", False) for f in families)
        self._fam_zero = gtsam.VectorValues()
        for key in fam_keys:
            self._fam_zero.insert(key, np.zeros(self._dims_of(key)))

    # ------------------------------------------------------------------ state ⇄ gtsam.Values
    def state_from_values(self, values: gtsam.Values) -> State:
        pb, op = self.problem, self.options
        Rf = np.array([values.atRot3(gr.A(n)).matrix() for n in range(pb.n_frames)])
        Rc = np.array([np.eye(3) if i == pb.reference else values.atRot3(gr.C(i)).matrix()
                       for i in range(pb.n_cameras)])
        p = np.array([values.atVector(gr.K(i)) if op.free_intrinsics else op.fixed_p[i]
                      for i in range(pb.n_cameras)], dtype=float)
        t = None
        if self.sigma_c is not None:
            t = np.array([values.atVector(gr.tilt_key(pb, n, i)) for (n, i) in self.stars.keys]).reshape(-1, 2)
        rig = None
        if pb.has_rig:
            rig = pb.rig.prior.astype(float).copy()
            for i in range(pb.n_cameras):
                if pb.rig.free[i].any() and values.exists(gr.H(i)):
                    rig[i, pb.rig.free[i]] = values.atVector(gr.H(i))
        extra = None
        if self.fam_vars:
            extra = gtsam.Values()
            for v in self.fam_vars:
                gr.insert_value(extra, v.key, gr.value_of(values, v) if values.exists(v.key) else v.initial)
        return State(Rf, Rc, p, t, rig, extra)

    def values_from_state(self, st: State, base: gtsam.Values | None = None) -> gtsam.Values:
        """A ``gtsam.Values`` holding the state (other variables of ``base`` kept)."""
        out = gtsam.Values(base) if base is not None else gtsam.Values()
        pb = self.problem

        def put(key, val):
            if out.exists(key):
                out.update(key, val)
            else:
                out.insert(key, val)
        for n in range(pb.n_frames):
            put(gr.A(n), gtsam.Rot3(st.R_enu_vf[n]))
        self._put_calibration(st, put)
        if st.t_rad is not None:
            for g, (n, i) in enumerate(self.stars.keys):
                put(gr.tilt_key(pb, n, i), np.array(st.t_rad[g]))
        if st.extra is not None:
            for v in self.fam_vars:
                put(v.key, gr.value_of(st.extra, v))
        return out

    def _put_calibration(self, st: State, put):
        for i, kind, key in self.layout.keys:
            if kind == "rot":
                put(key, gtsam.Rot3(st.R_vf_cam[i]))
            elif kind == "p":
                put(key, np.array(st.p[i], dtype=float))
            else:
                put(key, np.array(st.rig[i, self.problem.rig.free[i]], dtype=float))

    def _calibration_values(self, st: State) -> gtsam.Values:
        v = gtsam.Values()
        self._put_calibration(st, v.insert)
        return v

    def _family_values(self, st: State) -> gtsam.Values:
        """What the families' factors read: the calibration keys, the touched frames, the families' variables."""
        v = self._calibration_values(st)
        for n in self.touched_frames:
            v.insert(gr.A(int(n)), gtsam.Rot3(st.R_enu_vf[n]))
        if st.extra is not None:
            v.insert(st.extra)
        return v

    # ------------------------------------------------------------------ error
    def error(self, st: State) -> float:
        """``0.5 Σ |r|²`` over stars, image-motion priors and the prior factors (= graph.error)."""
        e, _ = self.stars.evaluate(st)
        w = self.stars.whitening()
        bad = ~np.isfinite(e).all(axis=1)
        r = np.where(bad[:, None], 0.0, e) * np.where(bad, 0.0, w)[:, None]
        err = 0.5 * float(np.sum(r * r))
        if st.t_rad is not None:
            err += 0.5 * float(np.sum(st.t_rad ** 2)) / self.sigma_c ** 2
        if self.has_families:
            err += self.fam_graph.error(self._family_values(st))
        return err + self.priors.error(self._calibration_values(st))

    # ------------------------------------------------------------------ the reduced system
    def linearize(self, st: State) -> "Linearization":
        """One pass over all stars: residuals, Jacobians, the error, and the undamped normal-equation
        pieces.  Per star only the products with its local columns L = [J_a, J_t] are formed
        (5 × 14 numbers), summed per block; the camera-camera products ``J_cᵀJ_c`` are one matrix
        product per camera."""
        sa, lay = self.stars, self.layout
        has_t = st.t_rad is not None
        nl = 5 if has_t else 3  # local columns: a, t
        NC = lay.nc
        Xt = np.empty((nl + NC + 1, 2, len(sa)))  # [J_a | J_t | J_b | J_p | J_rig | −r]ᵀ, whitened, per star
        wh = sa.whitening()
        e_raw = sa._evaluate(st, Xt, wh, column_major=True)
        r = -Xt[-1]
        err = err_stars = 0.5 * float(np.sum(r * r))
        if has_t:
            err += 0.5 * float(np.sum(st.t_rad ** 2)) / self.sigma_c ** 2
        err += self.priors.error(self._calibration_values(st))
        fam_lin = None
        if self.has_families:
            fv = self._family_values(st)
            fam_lin = self.fam_graph.linearize(fv)
            # Gaussian noise models: the linearized factors' ½|b|² is the error (one pass of the callbacks)
            err += fam_lin.error(self._fam_zero) if self._fam_gaussian else self.fam_graph.error(fv)
        G = len(sa.keys)
        W = Xt.shape[0]
        P = np.empty((G, nl, W))  # per block Lᵀ [L | J_c | −r]
        bstart = np.append(sa.start, len(sa))
        g0 = 0
        while g0 < G:  # chunks aligned to block boundaries (memory at 0.9 M stars)
            g1 = int(np.searchsorted(bstart, bstart[g0] + _CHUNK_STARS, side="right")) - 1
            g1 = min(max(g1, g0 + 1), G)
            s0, s1 = bstart[g0], bstart[g1]
            Q = np.einsum("irk,jrk->ijk", Xt[:nl, :, s0:s1], Xt[:, :, s0:s1])  # (nl, W, stars): contiguous sums
            P[g0:g1] = np.add.reduceat(Q, sa.start[g0:g1] - s0, axis=2).transpose(2, 0, 1)
            g0 = g1
        Hcc = np.zeros((lay.Mc + 1, lay.Mc + 1))
        gc = np.zeros(lay.Mc + 1)
        for i in range(self.I):  # Σ J_cᵀJ_c and −J_cᵀr per camera: one product each (stars sorted by camera)
            s0, s1 = sa.cam_span[i]
            if s1 == s0:
                continue
            Xi = Xt[nl:, :, s0:s1]  # [J_c | −r]ᵀ of camera i, (NC + 1, 2, stars)
            HJ = Xi[:, 0] @ Xi[:NC, 0].T + Xi[:, 1] @ Xi[:NC, 1].T
            ci = lay.cols[i]
            Hcc[np.ix_(ci, ci)] += HJ[:NC]
            np.add.at(gc, ci, HJ[NC])
        return Linearization(st, e_raw, err, P, Hcc, gc, nl, fam_lin, Xt=Xt, whitening=wh,
                             base=(P, Hcc, gc, err_stars))

    def _star_products(self, Xt: np.ndarray, rows: np.ndarray, factor: np.ndarray, nl: int):
        """Σ over star ``rows`` of ``factor`` × their normal-equation pieces from the whitened Jacobian Xt:
        per block (G, nl, W) as linearize's P, the camera part (Mc+1, Mc+1) and (Mc+1,), ½Σ factor |r|²."""
        sa, lay = self.stars, self.layout
        NC = lay.nc
        all_rows = len(rows) == Xt.shape[2]
        X = Xt if all_rows else Xt[:, :, rows]
        blk = sa.block[rows]  # non-decreasing: rows ascend and the stars are sorted by block
        runs = np.flatnonzero(np.concatenate([[True], blk[1:] != blk[:-1]])) if len(blk) else np.zeros(0, int)
        P = np.zeros((len(sa.keys), nl, Xt.shape[0]))
        for k0 in range(0, len(runs), _CHUNK_STARS // 16):  # chunks of runs (memory as linearize's)
            r = runs[k0:k0 + _CHUNK_STARS // 16]
            s0, s1 = r[0], (runs[k0 + len(r)] if k0 + len(r) < len(runs) else len(blk))
            Q = np.einsum("irk,jrk->ijk", X[:nl, :, s0:s1] * factor[s0:s1], X[:, :, s0:s1])
            P[blk[r]] = np.add.reduceat(Q, r - s0, axis=2).transpose(2, 0, 1)
        Hcc = np.zeros((lay.Mc + 1, lay.Mc + 1))
        gc = np.zeros(lay.Mc + 1)
        cam = sa.cam[rows]
        for i in range(self.I):
            m = cam == i
            if not m.any():
                continue
            Xi, fi = X[nl:, :, m], factor[m]
            HJ = (Xi[:, 0] * fi) @ Xi[:NC, 0].T + (Xi[:, 1] * fi) @ Xi[:NC, 1].T
            ci = lay.cols[i]
            Hcc[np.ix_(ci, ci)] += HJ[:NC]
            np.add.at(gc, ci, HJ[NC])
        return P, Hcc, gc, 0.5 * float(np.sum(factor * np.sum(X[-1] ** 2, axis=0)))

    def rewhiten(self, lin: "Linearization", max_changed: float = REWHITEN_MAX_CHANGED) -> "Linearization | None":
        """``lin`` (made at the same state by a graph of the same stars) for this graph's star whitening, without
        a pass over the stars: with ``f_j`` each star's whitening over the one Xt was made with and ``c`` the
        most common of them, ``P = c² P₀ + Σ_{f_j ≠ c} (f_j² − c²) P_j`` (likewise the camera part and the
        error; P₀ lin's own pieces, P_j star j's from Xt) — exact, the same sums in another order.  None (the
        caller linearizes) with families, or when more than ``max_changed`` of the stars change otherwise than
        by c (the brightness model's rounds), or a star gains weight from none."""
        if self.has_families or lin.Xt is None or lin.base is None:
            return None
        wh_new, wh_old = self.stars.whitening(), lin.whitening
        live = wh_old > 0
        if np.any(~live & (wh_new > 0)):
            return None
        f = np.where(live, wh_new / np.where(live, wh_old, 1.0), 0.0)
        c = float(np.median(f[live])) if live.any() else 1.0
        f2 = f * f
        changed = np.flatnonzero(live & (f2 != c * c))
        if changed.size > max_changed * len(f):
            return None
        P0, Hcc0, gc0, err0 = lin.base
        P, Hcc, gc, err = c * c * P0, c * c * Hcc0, c * c * gc0, c * c * err0
        if changed.size > len(f) // 2:  # most stars: every star's correction (0 for the rest), no gather
            dP, dH, dg, de = self._star_products(lin.Xt, np.arange(len(f)), np.where(live, f2 - c * c, 0.0), lin.nl)
            P, Hcc, gc, err = P + dP, Hcc + dH, gc + dg, err + de
        elif changed.size:
            dP, dH, dg, de = self._star_products(lin.Xt, changed, f2[changed] - c * c, lin.nl)
            P, Hcc, gc, err = P + dP, Hcc + dH, gc + dg, err + de
        st = lin.state
        if st.t_rad is not None:
            err += 0.5 * float(np.sum(st.t_rad ** 2)) / self.sigma_c ** 2
        err += self.priors.error(self._calibration_values(st))
        return Linearization(st, lin.e, err, P, Hcc, gc, lin.nl, None, Xt=lin.Xt, whitening=lin.whitening,
                             base=lin.base)

    def reduced_system(self, lin, lam: float):
        """Normal equations ``(JᵀJ + λI) δ = −Jᵀr`` with the frame-local variables eliminated: first each
        block's image-motion tilt, then each frame's attitude.  Returns the pieces needed to solve and
        back-substitute, and ``(S, g_c)`` of the calibration vector (stars only)."""
        if isinstance(lin, sm.State):
            lin = self.linearize(lin)
        sa, lay, st = self.stars, self.layout, lin.state
        P, nl, G = lin.P, lin.nl, len(sa.keys)
        Hcc, gc = lin.Hcc.copy(), lin.gc.copy()
        has_t = st.t_rad is not None
        red = {}
        Haa_b = P[:, :3, :3]
        NC = lay.nc
        Hac_b8 = P[:, :3, nl:nl + NC]
        ga_b = P[:, :3, -1]
        if has_t:  # 1. eliminate the image-motion tilt of each block (prior t/σ_c plus damping)
            Htt = P[:, 3:5, 3:5] + (1.0 / self.sigma_c ** 2 + lam) * np.eye(2)
            gt = P[:, 3:5, -1] - st.t_rad / self.sigma_c ** 2
            Htt_inv = np.linalg.inv(Htt)
            HtY = np.concatenate([P[:, 3:5, :3], P[:, 3:5, nl:nl + NC]], axis=2)  # (G, 2, 3 + NC)
            E = Htt_inv @ HtY
            u = np.einsum("gij,gj->gi", Htt_inv, gt)
            corr = np.swapaxes(HtY, 1, 2) @ E  # (G, 3 + NC, 3 + NC) = H_Yt H_tt⁻¹ H_tY
            gcorr = np.einsum("gji,gj->gi", HtY, u)
            Haa_b = Haa_b - corr[:, :3, :3]
            Hac_b8 = Hac_b8 - corr[:, :3, 3:]
            ga_b = ga_b - gcorr[:, :3]
            for i in range(self.I):
                sel = sa.block_cam == i
                if sel.any():
                    ci = lay.cols[i]
                    Hcc[np.ix_(ci, ci)] -= corr[sel, 3:, 3:].sum(axis=0)
                    np.add.at(gc, ci, -gcorr[sel, 3:].sum(axis=0))
            red.update(Htt_inv=Htt_inv, E=E, gt=gt)
        # 2. per frame: sum the blocks' attitude parts; scatter the camera parts into c
        fb, fp = sa.frame_block_start, sa.frame_perm
        Haa = np.add.reduceat(Haa_b[fp], fb, axis=0) + lam * np.eye(3)
        ga = np.add.reduceat(ga_b[fp], fb, axis=0)
        Mc1 = lay.Mc + 1
        colsb = lay.cols[sa.block_cam]  # (G, NC)
        Hac_b = np.zeros((G, 3, Mc1))
        rows = np.arange(G)
        for j in range(NC):  # columns of one camera are distinct: no collisions within a block
            Hac_b[rows, :, colsb[:, j]] += Hac_b8[:, :, j]
        Hac = np.add.reduceat(Hac_b[fp], fb, axis=0)  # (N, 3, Mc+1)
        if lam == 0.0:  # undamped (the covariances): a frame the stars do not determine is named
            _check_determined(Haa)
        Haa_inv = np.linalg.inv(Haa)
        X = Haa_inv @ Hac  # (N, 3, Mc+1)
        S = Hcc - np.einsum("nia,nib->ab", Hac, X)
        gcr = gc - np.einsum("nia,ni->a", Hac, np.einsum("nij,nj->ni", Haa_inv, ga))
        red.update(Haa_inv=Haa_inv, Hac=Hac, ga=ga, colsb=colsb, S=S[:lay.Mc, :lay.Mc], gc=gcr[:lay.Mc])
        if self.has_families:
            red.update(Haa=Haa)
        return red

    def reduced_gaussian_graph(self, red: dict, st: State, lam: float, fam_lin=None) -> gtsam.GaussianFactorGraph:
        """The reduced system on the calibration keys as a GTSAM ``GaussianFactorGraph``: the stars'
        Schur complement as Hessian pieces (one per key and per key pair), the prior factors
        linearized by GTSAM, and the damping ``√λ I`` on each calibration key (with extra families:
        _family_gaussian_graph)."""
        if self.has_families:
            return fm.reduced_graph_with_families(self, red, st, lam, fam_lin, CALIBRATION)
        lay = self.layout
        gfg = gtsam.GaussianFactorGraph()
        S, gc = red["S"], red["gc"]
        K = len(lay.keys)
        sl = [slice(o, o + d) for o, d in zip(lay.offsets, lay.dims)]
        for a in range(K):
            gfg.push_back(gtsam.HessianFactor(lay.keys[a][2], S[sl[a], sl[a]], gc[sl[a]], 0.0))
            for b in range(a + 1, K):
                da, db = lay.dims[a], lay.dims[b]
                gfg.push_back(gtsam.HessianFactor(lay.keys[a][2], lay.keys[b][2], np.zeros((da, da)), S[sl[a], sl[b]],
                                                  np.zeros(da), np.zeros((db, db)), np.zeros(db), 0.0))
        lin = self.priors.linearize(self._calibration_values(st))
        for k in range(lin.size()):
            gfg.push_back(lin.at(k))
        if lam > 0:
            root = np.sqrt(lam)
            for (_, _, key), d in zip(lay.keys, lay.dims):
                gfg.add(key, root * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d))
        return gfg

    def _dims_of(self, key) -> int:
        """Tangent dimension of a key of the families' factors."""
        lay = self.layout
        for (_, _, k), d in zip(lay.keys, lay.dims):
            if k == key:
                return d
        if chr(gtsam.Symbol(key).chr()) == "a":
            return 3
        return next(v.dim for v in self.fam_vars if v.key == key)

    def solve_step(self, lin, lam: float):
        """The damped Gauss–Newton step of all variables: (δa (N,3), δc (Mc,), δt (G,2) or None, the
        families' variables' step as gtsam.VectorValues or None)."""
        if isinstance(lin, sm.State):
            lin = self.linearize(lin)
        st = lin.state
        red = self.reduced_system(lin, lam)
        lay = self.layout
        dc = np.zeros(lay.Mc + 1)
        delta = None
        if lay.Mc or self.has_families:
            gfg = self.reduced_gaussian_graph(red, st, lam, lin.fam)
            try:
                delta = gfg.optimize()
            except RuntimeError as exc:  # GTSAM's indeterminate system, with the key it names
                m = re.search(r"near variable\s+(\d+)", str(exc))
                if m is None:
                    raise
                raise IndeterminateError(int(m.group(1)), "the reduced calibration system is singular") from None
            if self.has_families:
                if lay.Mc:
                    dc[:lay.Mc] = delta.at(CALIBRATION)
            else:
                for (_, _, key), off, d in zip(lay.keys, lay.offsets, lay.dims):
                    dc[off:off + d] = delta.at(key)
        da = np.einsum("nij,nj->ni", red["Haa_inv"], red["ga"] - red["Hac"] @ dc)
        dfam = None
        if self.has_families:
            for n in self.touched_frames:
                da[n] = delta.at(gr.A(int(n)))
            dfam = gtsam.VectorValues()
            for v in self.fam_vars:
                dfam.insert(v.key, delta.at(v.key))
        dt = None
        if st.t_rad is not None:
            sa = self.stars
            dY = np.concatenate([da[sa.block_frame], dc[red["colsb"]]], axis=1)  # (G, 11)
            dt = np.einsum("gij,gj->gi", red["Htt_inv"], red["gt"]) - np.einsum("gij,gj->gi", red["E"], dY)
        return da, dc[:lay.Mc], dt, dfam

    def retract(self, st: State, da, dc, dt, dfam=None) -> State:
        """``R ⊕ δ = R Exp(δ)`` for rotations, ``+`` for vectors (as gtsam.Values.retract)."""
        out = st.copy() if isinstance(st, State) else State(**{f.name: getattr(st.copy(), f.name)
                                                                 for f in fields(sm.State)})
        if dfam is not None:
            out.extra = st.extra.retract(dfam)
        out.R_enu_vf = st.R_enu_vf @ exp_so3_batch(da)
        for (i, kind, _), off, d in zip(self.layout.keys, self.layout.offsets, self.layout.dims):
            if kind == "rot":
                out.R_vf_cam[i] = st.R_vf_cam[i] @ exp_so3_batch(dc[None, off:off + 3])[0]
            elif kind == "p":
                out.p[i] = st.p[i] + dc[off:off + d]
            else:
                out.rig[i, self.problem.rig.free[i]] = st.rig[i, self.problem.rig.free[i]] + dc[off:off + d]
        if dt is not None:
            out.t_rad = st.t_rad + dt
        return out





@dataclass
class Linearization:
    """The graph linearized at ``state``: residuals ``e`` (R, 2) px, ``error`` (= graph.error), per block
    ``P = Lᵀ[L | J_c | −r]`` (G, nl, nl + 9), and the camera part ``Σ J_cᵀJ_c``, ``−Σ J_cᵀr`` (in c)."""

    state: State
    e: np.ndarray
    error: float
    P: np.ndarray
    Hcc: np.ndarray
    gc: np.ndarray
    nl: int
    fam: gtsam.GaussianFactorGraph | None = None  # the extra families' factors linearized by GTSAM
    # for FastStarGraph.rewhiten: the whitened Jacobian (nl + nc + 1, 2, R), the whitening it was made with,
    # and its own (P, Hcc, gc, ½Σ|r|²) — the pieces above are these reweighted when rewhiten made them
    Xt: np.ndarray | None = field(default=None, repr=False)
    whitening: np.ndarray | None = field(default=None, repr=False)
    base: tuple | None = field(default=None, repr=False)


@dataclass
class FastResult:
    state: State
    iterations: list = field(default_factory=list)
    converged: bool = False
    linearization: Linearization | None = None  # at ``state``: covariances need no further pass

    @property
    def n_iterations(self) -> int:
        return sum(1 for it in self.iterations if it.accepted)


def levenberg_marquardt_fast(fg: FastStarGraph, st: State, *, tol_rad: float = 1e-9, rel_tol: float = 1e-12,
                             max_iterations: int = 100, lambda_initial: float = 1e-5, log=None,
                             leave_small_step: bool = False, lin0: "Linearization | None" = None,
                             max_accepted: int | None = None) -> FastResult:
    """solve.levenberg_marquardt on the reduced system: the same damping, acceptance, λ schedule and
    stopping rule (largest correction as its effect on a direction < ``tol_rad``, or the relative
    decrease of the error < ``rel_tol``).  ``leave_small_step``: a step already below ``tol_rad`` is not
    taken (converged where it stands; no pass over the stars to confirm it) — for the outer loop's
    intermediate solves, whose weights change after them anyway.  ``lin0``: the linearization at ``st``
    when the caller has it (FastStarGraph.rewhiten); ``max_accepted`` as solve.levenberg_marquardt's."""
    lin = lin0 if lin0 is not None else fg.linearize(st)
    err = lin.error
    lam = lambda_initial
    out = FastResult(st)
    for it in range(1, max_iterations + 1):
        da, dc, dt, dfam = fg.solve_step(lin, lam)
        corr = [np.max(np.abs(da))]
        if dc.size:
            corr.append(np.max(np.abs(dc * fg.scale_c)))
        if dt is not None:
            corr.append(np.max(np.abs(dt)))
        for v in fg.fam_vars:
            corr.append(np.max(np.abs(dfam.at(v.key) * np.asarray(v.scale_rad))))
        max_corr = float(max(corr))
        if leave_small_step and max_corr < tol_rad and it > 1:
            out.converged = True
            break
        candidate = fg.retract(st, da, dc, dt, dfam)
        lin_c = fg.linearize(candidate)  # the error, and the next iteration's system if accepted
        new_err = lin_c.error
        accepted, lam, stop = lm_step_outcome(out, it, err, new_err, lam, max_corr, tol_rad, rel_tol, log)
        if accepted:
            st, err, lin = candidate, new_err, lin_c
        if stop or (max_accepted is not None and out.n_iterations >= max_accepted):
            break
    out.state = st
    out.linearization = lin
    return out
