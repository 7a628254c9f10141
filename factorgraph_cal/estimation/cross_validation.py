"""Cross-validation across the night (method.md §11; mrcal's cross-validation and projection difference
are the model): the night's two halves in time are calibrated apart, and their difference is compared
with its predicted covariance.

Each half is the same problem on its frames, solved by the fast path from the whole night's solution,
with what the halves share held at the whole night's values: the stars' final robust weights and
noise sigmas, the image-motion σ_c, and a changing rig's terms and clock offsets (rig.py) — so a model
that is right gives two halves that differ by their noise only, and a rig that changes beyond its model
gives halves that differ by the change.  Per camera, the difference of the raster → VF mappings on a
grid of the sensor, with the rotation common to all cameras removed (analysis/evaluate.py):

    d = Π (g_A − g_B),   C_d = Π D (P_A + P_B) Dᵀ Πᵀ,   χ² = dᵀ C_d⁺ d,   dof = rank C_d

(``g``: the grid's VF directions, ``D = ∂g/∂θ``, ``P_A, P_B`` the halves' covariances of the cameras'
parameters; ``C_d⁺`` over the eigenvalues above CV_RCOND × the largest).  The halves' data are
independent; both carry the same priors, which makes ``P_A + P_B`` an over-estimate of the difference's
covariance in the directions the priors hold (the test is conservative there, never the reverse).  The
IMU and other factor families stay out (the cameras' own model is tested).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.estimation import adequacy as aq
from factorgraph_cal.estimation import batched as bt
from factorgraph_cal.estimation import checks
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations

CV_RCOND = 1e-8  # eigenvalues of C_d below this × the largest carry no information (the removed rotation)
CV_GRID = 5  # grid points per side of each sensor for the mapping difference
MIN_FRAMES_PER_HALF = 3


def _held_rig(problem: gr.Problem, f) -> object:
    """The whole night's rig terms and clock offsets, every component held (rig.RigModel)."""
    prior = np.array([rg.vector_of(problem, f.values, i) for i in range(problem.n_cameras)])
    return dataclasses.replace(problem.rig, free=np.zeros_like(problem.rig.free), prior=prior)


def _half(problem: gr.Problem, f, frames_kept: np.ndarray):
    """(the camera states R_vf_cam (I,3,3), p (I,dim), their covariance in the layout, the layout) of one half."""
    full_blocks = {k: dataclasses.replace(b, weight=f.weights[k].copy(), sigma_px=f.sigma_px[k].copy())
                   for k, b in problem.blocks.items()}
    held = _held_rig(problem, f) if problem.has_rig else None
    pb = dataclasses.replace(problem, blocks=full_blocks, rig=held)
    drop = [int(fn) for n, fn in enumerate(problem.frame_numbers) if n not in set(frames_kept.tolist())]
    sub = checks.without_frames(pb, drop)
    opts = gr.GraphOptions(f.options.free_intrinsics, f.sigma_c_rad, f.options.fixed_p)
    fg_full = bt.FastStarGraph(pb, opts)
    st_full = fg_full.state_from_values(f.values)
    fg = bt.FastStarGraph(sub, opts)
    keep_set = {int(problem.frame_numbers[n]) for n in frames_kept}
    old_n = {int(fn): n for n, fn in enumerate(problem.frame_numbers)}
    t = None
    if st_full.t_rad is not None:
        g_of = {k: g for g, k in enumerate(fg_full.stars.keys)}
        t = np.array([st_full.t_rad[g_of[(old_n[int(sub.frame_numbers[n])], i)]] for (n, i) in fg.stars.keys])
    st = bt.State(st_full.R_enu_vf[[old_n[int(fn)] for fn in sub.frame_numbers]], st_full.R_vf_cam.copy(),
                  st_full.p.copy(), t, None if st_full.rig is None else st_full.rig.copy())
    assert keep_set == {int(x) for x in sub.frame_numbers}
    res = bt.levenberg_marquardt_fast(fg, st)
    Pc, _ = fg.covariances(res.linearization)
    return res.state, Pc, fg.layout


def _parameters(problem, layout, st, Pc):
    """Per camera its (R, p) and the names/covariance of its parameters in results' names."""
    names, idx = [], []
    for (i, kind, _), off, d in zip(layout.keys, layout.offsets, layout.dims):
        cid = problem.camera_ids[i]
        if kind == "rot":
            names += [f"{cid}.rot_x", f"{cid}.rot_y", f"{cid}.rot_z"]
        elif kind == "p":
            names += [f"{cid}.{n}" for n in cm.CAMERA_MODEL.names]
        else:
            continue
        idx += list(range(off, off + d))
    return names, Pc[np.ix_(idx, idx)]


def halves_test(problem: gr.Problem, f, session_cameras) -> list:
    """The cross-validation of the night's two halves in time (module docstring): one AdequacyTest over
    all cameras and one per camera; [] where a half has fewer than MIN_FRAMES_PER_HALF frames.
    ``session_cameras``: camera id → io.model.Camera (the sensor sizes)."""
    if f.families:
        pass  # the IMU and other families are left out: the cameras' model is tested
    N = problem.n_frames
    if N < 2 * MIN_FRAMES_PER_HALF:
        return []
    order = np.argsort(problem.frame_numbers, kind="stable")  # frame numbers follow time (session format)
    halves = (np.sort(order[:N // 2]), np.sort(order[N // 2:]))
    parts = []
    for h in halves:
        st, Pc, lay = _half(problem, f, h)
        names, P = _parameters(problem, lay, st, Pc)
        parts.append((st, names, P))
    (stA, names, PA), (stB, namesB, PB) = parts
    assert names == namesB
    items_A, items_B = [], []
    for i, cid in enumerate(problem.camera_ids):
        cam = session_cameras[cid]
        for items, st in ((items_A, stA), (items_B, stB)):
            items.append({"id": cid, "R_vf_cam": st.R_vf_cam[i], "p": st.p[i],
                          "pixel_size_mm": problem.pixel_size_mm[i], "width_px": cam.width_px,
                          "height_px": cam.height_px})
    n = CV_GRID
    gA = [evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
          for c in items_A]
    gB = [evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
          for c in items_B]
    Q = rotations.solve_wahba(np.concatenate(gA), np.concatenate(gB))  # B ≈ Q A: the common rotation
    d = (np.concatenate(gA) @ Q.T - np.concatenate(gB)).ravel()
    D = np.zeros((d.size, len(names)))
    ids = list(problem.camera_ids)
    size = 3 * n * n
    for j, full in enumerate(names):
        cid, pname = full.split(".", 1)
        k = ids.index(cid)
        D[k * size:(k + 1) * size, j] = evaluate._param_vector_effect(items_A[k], pname, evaluate._STEP[pname], n)
    E = -rotations.skew(np.concatenate(gA)).reshape(-1, 3)
    Pi = np.eye(len(E)) - E @ np.linalg.pinv(E)
    d = Pi @ d
    A = Pi @ D
    P = (PA + PB) * f.variance_factor
    tests = []

    def chi2_of(sel):
        """dᵀ C_d⁺ d in the k-dimensional range of A (k parameters, not the grid's 3n² rows): with A = U S Vᵀ,
        C_d = U (S Vᵀ P V S) Uᵀ, so χ² = zᵀ M⁺ z with z = Uᵀ d, M = S Vᵀ P V S."""
        U, sv, Vt = np.linalg.svd(A[sel], full_matrices=False)
        M = (sv[:, None] * (Vt @ P @ Vt.T)) * sv[None, :]
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        keep = w > CV_RCOND * max(w.max(), 1e-300)
        z = V[:, keep].T @ (U.T @ d[sel])
        return float(np.sum(z * z / w[keep])), int(keep.sum())

    everything = np.arange(d.size)
    stat, dof = chi2_of(everything)
    if dof < 1:
        return []
    diff = np.sqrt(np.mean(d.reshape(-1, 3) ** 2) * 1.5) / np.radians(1 / 3600)  # RMS angle of the tangent 2-D
    tests.append(aq.chi2_test("cross-validation (halves of the night)", stat, dof,
                              f"the night's first and second halves calibrated apart (shared parts held): their "
                              f"mapping difference, RMS {diff:.3f}″, against its predicted covariance"))
    for k, cid in enumerate(ids):
        sel = np.arange(k * size, (k + 1) * size)
        s_k, dof_k = chi2_of(sel)
        if dof_k < 1:
            continue
        diff_k = np.sqrt(np.mean(d[sel].reshape(-1, 3) ** 2) * 1.5) / np.radians(1 / 3600)
        tests.append(aq.chi2_test(f"cross-validation {cid}", s_k, dof_k,
                                  f"{cid}: the halves' mapping difference, RMS {diff_k:.3f}″, against its "
                                  "predicted covariance", camera=cid, pattern="changes during the night"))
    return tests
