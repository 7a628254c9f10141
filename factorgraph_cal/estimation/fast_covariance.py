"""The fast path's covariances (batched.py's FastStarGraph inherits them): GTSAM's ``Marginals`` of the
reduced calibration system — the joint marginal covariance of the camera keys, of the extra families'
variables and of the frames they touch — and each block's image-motion marginal, whose trace the outer
loop's variance component of σ_c needs (method.md §6).
"""

from __future__ import annotations

import re

import gtsam
import numpy as np

from factorgraph_cal.estimation import chain_covariance as cc
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import stars as sm
from factorgraph_cal.estimation.solve import IndeterminateError

gr.register_key("z", "the whole calibration vector δc in the fast path's reduced system with families", None,
                "the fast path")
CALIBRATION = gtsam.symbol("z", 0)
DENSE_COVARIANCE_MAX_DIM = 6000  # reduced systems up to this size are inverted densely (≈ 4 s, 290 MB at 6000)


class FastCovariances:
    """The covariance methods of batched.FastStarGraph (its layout, stars, families and reduced system)."""

    def _reduced_dims(self):
        """(key, dim) of the variables of the reduced graph (fixed for the graph: computed once)."""
        if getattr(self, "_reduced_dims_list", None) is None:
            lay = self.layout
            if not self.has_families:
                out = [(key, d) for (_, _, key), d in zip(lay.keys, lay.dims)]
            else:
                out = [(CALIBRATION, lay.Mc)] if lay.Mc else []
                out += [(gr.A(int(n)), 3) for n in self.touched_frames]
                out += [(v.key, v.dim) for v in self.fam_vars]
            self._reduced_dims_list, self._reduced_dims_map = out, dict(out)
        return self._reduced_dims_list

    def _marginals_of(self, gfg, dims) -> None:
        """GTSAM's Marginals of the reduced graph (an indeterminate system is an IndeterminateError naming
        the key), and for a small one with families its dense covariance."""
        zero = gtsam.VectorValues()
        for key, d in dims:
            zero.insert(key, np.zeros(d))
        try:
            self.marginals = gtsam.Marginals(gfg, zero)
        except RuntimeError as exc:  # GTSAM's indeterminate system, with the key it names
            m = re.search(r"near variable\s+(\d+)", str(exc))
            if m is None:
                raise
            raise IndeterminateError(int(m.group(1)), "the reduced calibration system is singular") from None
        if self.has_families and sum(d for _, d in dims) <= DENSE_COVARIANCE_MAX_DIM:
            order = gtsam.Ordering()  # one dense inverse instead of a jointMarginalCovariance per factor
            for key, _ in dims:
                order.push_back(key)
            H, _ = gfg.hessian(order)
            self._dense = np.linalg.inv(0.5 * (H + H.T))
            self._dense_at = dict(zip([k for k, _ in dims], np.cumsum([0] + [d for _, d in dims])[:-1]))

    def joint_covariance(self, keys: list[int]) -> np.ndarray:
        """The joint marginal covariance of ``keys`` (camera keys, families' variables, touched frames; in
        their order) from the Marginals of the last ``covariances`` call."""
        lay = self.layout
        cols = {key: (off, d) for (_, _, key), off, d in zip(lay.keys, lay.offsets, lay.dims)}
        if not self.has_families:
            return self.marginals.jointMarginalCovariance(gtsam.KeyVector(list(keys))).fullMatrix()
        asked = [k for k in dict.fromkeys(CALIBRATION if k in cols else k for k in keys)]
        self._reduced_dims()
        dims = self._reduced_dims_map
        if self._chain is not None:
            J = self._chain.joint(asked)
        elif self._dense is not None:  # the whole reduced covariance at hand: slice it
            at = self._dense_at
            sel = np.concatenate([np.arange(at[k], at[k] + dims[k]) for k in asked])
            J = self._dense[np.ix_(sel, sel)]
        else:
            J = self.marginals.jointMarginalCovariance(gtsam.KeyVector(asked)).fullMatrix()
        start = dict(zip(asked, np.concatenate([[0], np.cumsum([dims[k] for k in asked])[:-1]]).astype(int)))
        idx = []
        for k in keys:
            if k in cols:
                idx.extend(range(start[CALIBRATION] + cols[k][0], start[CALIBRATION] + cols[k][0] + cols[k][1]))
            else:
                idx.extend(range(start[k], start[k] + dims[k]))
        return J[np.ix_(idx, idx)]

    def covariances(self, lin):
        """At a state or its linearization (no damping): the joint marginal covariance of the calibration
        keys (layout order), from GTSAM's ``Marginals`` of the reduced graph, and the trace of each
        block's image-motion marginal covariance (or None)."""
        if isinstance(lin, sm.State):
            lin = self.linearize(lin)
        st = lin.state
        red = self.reduced_system(lin, 0.0)
        lay = self.layout
        Pc = np.zeros((lay.Mc + 1, lay.Mc + 1))
        self.marginals = None  # GTSAM's Marginals of the reduced graph, for the families' joint covariances
        self._dense = self._dense_at = self._chain = None  # or the whole of it (dense), or its band (chain)
        if lay.Mc or self.has_families:
            gfg = self.reduced_gaussian_graph(red, st, 0.0, lin.fam)
            dims = self._reduced_dims()
            if self.has_families:  # a per-frame joint marginal from GTSAM costs ≈1 ms: thousands per round
                self._chain = cc.chain_or_none(gfg, dims, [gr.A(int(n)) for n in self.touched_frames])
            if self._chain is None:
                self._marginals_of(gfg, dims)
            if lay.Mc:
                Pc[:lay.Mc, :lay.Mc] = self.joint_covariance([k for _, _, k in lay.keys])
        tr_t = None
        if st.t_rad is not None:
            sa = self.stars
            X = red["Haa_inv"] @ red["Hac"]  # (N, 3, Mc+1)
            Pac = -X @ Pc  # (N, 3, Mc+1)
            Paa = red["Haa_inv"] + (X @ Pc) @ np.swapaxes(X, 1, 2)
            if self._chain is not None and lay.Mc:  # the touched frames' blocks at once
                z = self._chain.border_at[CALIBRATION][0]
                ch, tf = self._chain, self.touched_frames
                Paa[tf], Pac[tf, :, :lay.Mc], Pac[tf, :, lay.Mc:] = ch.P_nn, ch.P_fb[:, :, z:z + lay.Mc], 0.0
            else:
                for n in self.touched_frames:  # linked to each other by the families: their joint marginal with c
                    J = self.joint_covariance([gr.A(int(n))] + [k for _, _, k in lay.keys])
                    Paa[n], Pac[n, :, :lay.Mc], Pac[n, :, lay.Mc:] = J[:3, :3], J[:3, 3:], 0.0
            fbl, cb = sa.block_frame, red["colsb"]
            G = len(sa.keys)
            NC = lay.nc
            PY = np.empty((G, 3 + NC, 3 + NC))
            PY[:, :3, :3] = Paa[fbl]
            PYac = np.take_along_axis(Pac[fbl], cb[:, None, :].repeat(3, axis=1), axis=2)  # (G, 3, NC)
            PY[:, :3, 3:] = PYac
            PY[:, 3:, :3] = np.swapaxes(PYac, 1, 2)
            PY[:, 3:, 3:] = Pc[cb[:, :, None], cb[:, None, :]]
            E = red["E"]
            Ptt = red["Htt_inv"] + E @ PY @ np.swapaxes(E, 1, 2)
            tr_t = np.trace(Ptt, axis1=1, axis2=2)
        return Pc[:lay.Mc, :lay.Mc], tr_t
