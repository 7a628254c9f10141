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
parameters; ``C_d⁺`` over the eigenvalues above CV_RCOND × the largest and CV_FLOOR_RAD²; each half needs
MIN_STARS_PER_CAMERA_HALF stars of every camera, else the test is not made and the verdict says so).  The halves' data are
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
from factorgraph_cal.io.model import utc_seconds_since

CV_RCOND = 1e-13  # eigenvalues of C_d below this × the largest are rounding (the removed common rotation) …
CV_FLOOR_RAD = np.radians(1e-3 / 3600)  # … and so are those of a mapping σ below 0.001″ (poses no real constraint)
MIN_STARS_PER_CAMERA_HALF = 100  # a part of the night with fewer of a camera's stars is not calibrated apart
# a part's solve starts at the night's solution (the parts differ from it by their noise, ≈ 0.1″, where the
# problem is linear): one Gauss–Newton step, the covariance at the start — on the sample one step already
# gives the halves' χ² to 0.1 % and each position's F to 0.05 ppm of the converged values
CV_GRID = 5  # grid points per side of each sensor for the mapping difference
MIN_FRAMES_PER_HALF = 3


def _held_rig(problem: gr.Problem, f) -> object:
    """The whole night's rig terms and clock offsets, every component held (rig.RigModel)."""
    prior = np.array([rg.vector_of(problem, f.values, i) for i in range(problem.n_cameras)])
    return dataclasses.replace(problem.rig, free=np.zeros_like(problem.rig.free), prior=prior)


@dataclasses.dataclass
class Night:
    """The whole night's problem as its parts are calibrated: every block with the night's final weights and
    sigmas, a changing rig held at the night's values, its graph options and its solution as a state."""

    problem: gr.Problem
    options: gr.GraphOptions
    state: object
    keys: dict  # (n, i) → the block's row of state.t_rad

    @classmethod
    def of(cls, problem: gr.Problem, f) -> "Night":
        blocks = {k: dataclasses.replace(b, weight=f.weights[k].copy(), sigma_px=f.sigma_px[k].copy())
                  for k, b in problem.blocks.items()}
        pb = dataclasses.replace(problem, blocks=blocks, rig=_held_rig(problem, f) if problem.has_rig else None)
        opts = gr.GraphOptions(f.options.free_intrinsics, f.sigma_c_rad, f.options.fixed_p)
        fg = bt.FastStarGraph(pb, opts)
        return cls(pb, opts, fg.state_from_values(f.values), {k: g for g, k in enumerate(fg.stars.keys)})


def _half(night: Night, frames_kept: np.ndarray):
    """(the state, the covariance of the calibration vector, its layout) of the night's frames ``frames_kept``
    (graph indices) calibrated alone from the night's solution."""
    pb, st_full = night.problem, night.state
    kept = set(frames_kept.tolist())
    sub = checks.without_frames(pb, [int(fn) for n, fn in enumerate(pb.frame_numbers) if n not in kept])
    fg = bt.FastStarGraph(sub, night.options)
    old_n = {int(fn): n for n, fn in enumerate(pb.frame_numbers)}
    t = None
    if st_full.t_rad is not None:
        t = np.array([st_full.t_rad[night.keys[(old_n[int(sub.frame_numbers[n])], i)]] for (n, i) in fg.stars.keys])
    st = bt.State(st_full.R_enu_vf[[old_n[int(fn)] for fn in sub.frame_numbers]], st_full.R_vf_cam.copy(),
                  st_full.p.copy(), t, None if st_full.rig is None else st_full.rig.copy())
    lin = fg.linearize(st)  # one pass over the part's stars: the step and the covariance from it
    da, dc, dt, _ = fg.solve_step(lin, 0.0)
    Pc, _ = fg.covariances(lin)
    return fg.retract(st, da, dc, dt), Pc, fg.layout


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


def _items(problem, st, session_cameras) -> list[dict]:
    return [{"id": cid, "R_vf_cam": st.R_vf_cam[i], "p": st.p[i], "pixel_size_mm": problem.pixel_size_mm[i],
             "width_px": session_cameras[cid].width_px, "height_px": session_cameras[cid].height_px}
            for i, cid in enumerate(problem.camera_ids)]


@dataclasses.dataclass
class MappingDifference:
    """Two calibrations' raster → VF mappings on a CV_GRID² grid of each sensor, the rotation common to all
    cameras removed: ``d = Π (Q g_A − g_B)`` (stacked per camera, ``size`` rows each), its linear map from
    calibration A's parameters ``A = Π D`` (names), the grid directions ``g_A`` and ``E = −[g_A×]``."""

    d: np.ndarray
    A: np.ndarray
    names: list
    ids: list
    size: int
    g: np.ndarray


def mapping_difference(items_A: list, items_B: list, names: list) -> MappingDifference:
    n = CV_GRID
    gA = np.concatenate([evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"],
                                                     c["height_px"], n) for c in items_A])
    gB = np.concatenate([evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"],
                                                     c["height_px"], n) for c in items_B])
    Q = rotations.solve_wahba(gA, gB)  # B ≈ Q A: the common rotation
    d = (gA @ Q.T - gB).ravel()
    ids = [c["id"] for c in items_A]
    size = 3 * n * n
    D = np.zeros((d.size, len(names)))
    for j, full in enumerate(names):
        cid, pname = full.split(".", 1)
        k = ids.index(cid)
        D[k * size:(k + 1) * size, j] = evaluate._param_vector_effect(items_A[k], pname, evaluate._STEP[pname], n)
    E = -rotations.skew(gA).reshape(-1, 3)
    Pi = np.eye(len(E)) - E @ np.linalg.pinv(E)
    return MappingDifference(Pi @ d, Pi @ D, names, ids, size, gA)


def chi2_in_range(A: np.ndarray, P: np.ndarray, d: np.ndarray) -> tuple[float, int]:
    """dᵀ C_d⁺ d with ``C_d = A P Aᵀ``, in the range of A (k parameters, not the grid's rows): with
    A = U S Vᵀ, C_d = U (S Vᵀ P V S) Uᵀ, so χ² = zᵀ M⁺ z with z = Uᵀ d, M = S Vᵀ P V S (eigenvalues below
    CV_RCOND × the largest left out); returns (χ², rank)."""
    if A.size == 0:  # nothing estimated (one camera, its intrinsics held): nothing to test
        return 0.0, 0
    U, sv, Vt = np.linalg.svd(A, full_matrices=False)
    M = (sv[:, None] * (Vt @ P @ Vt.T)) * sv[None, :]
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > max(CV_RCOND * max(w.max(), 1e-300), CV_FLOOR_RAD ** 2)
    z = V[:, keep].T @ (U.T @ d)
    return float(np.sum(z * z / w[keep])), int(keep.sum())


def _rms_arcsec(d: np.ndarray) -> float:
    """RMS angle (″) of direction differences stacked as 3-vectors: ``sqrt(mean |δe|²)``, as the mapping's σ
    (analysis/evaluate.py) is."""
    return float(np.sqrt(np.mean(np.sum(d.reshape(-1, 3) ** 2, axis=1))) / np.radians(1 / 3600))


def stars_per_camera(problem: gr.Problem, frames) -> np.ndarray:
    """Each camera's star count over the frames (graph indices) ``frames``."""
    sel = set(int(n) for n in frames)
    out = np.zeros(problem.n_cameras, dtype=np.int64)
    for (n, i), b in problem.blocks.items():
        if n in sel:
            out[i] += len(b)
    return out


def halves_test(problem: gr.Problem, f, session_cameras, night: Night | None = None) -> list:
    """The cross-validation of the night's two halves in time (module docstring): one AdequacyTest over
    all cameras and one per camera; [] where a half has fewer than MIN_FRAMES_PER_HALF frames.
    ``session_cameras``: camera id → io.model.Camera (the sensor sizes).  The IMU and other factor
    families are left out: the cameras' own model is tested."""
    N = problem.n_frames
    if N < 2 * MIN_FRAMES_PER_HALF:
        return []
    order = np.argsort(problem.frame_numbers, kind="stable")  # frame numbers follow time (session format)
    halves = (np.sort(order[:N // 2]), np.sort(order[N // 2:]))
    if min(stars_per_camera(problem, h).min() for h in halves) < MIN_STARS_PER_CAMERA_HALF:
        return []
    night = night or Night.of(problem, f)
    parts = []
    for h in halves:
        st, Pc, lay = _half(night, h)
        names, P = _parameters(problem, lay, st, Pc)
        parts.append((st, names, P))
    (stA, names, PA), (stB, namesB, PB) = parts
    assert names == namesB
    md = mapping_difference(_items(problem, stA, session_cameras), _items(problem, stB, session_cameras), names)
    P = (PA + PB) * f.variance_factor
    stat, dof = chi2_in_range(md.A, P, md.d)
    if dof < 1:
        return []
    tests = [aq.chi2_test("cross-validation (halves of the night)", stat, dof,
                          f"the night's first and second halves calibrated apart (shared parts held): their "
                          f"mapping difference, RMS {_rms_arcsec(md.d):.3f}″, against its predicted covariance")]
    for k, cid in enumerate(md.ids):
        sel = slice(k * md.size, (k + 1) * md.size)
        s_k, dof_k = chi2_in_range(md.A[sel], P, md.d[sel])
        if dof_k < 1:
            continue
        tests.append(aq.chi2_test(f"cross-validation {cid}", s_k, dof_k,
                                  f"{cid}: the halves' mapping difference, RMS {_rms_arcsec(md.d[sel]):.3f}″, "
                                  "against its predicted covariance", camera=cid, pattern="changes during the night"))
    return tests


def per_position(problem: gr.Problem, f, session, night: Night | None = None) -> list[dict]:
    """Each static position of the night calibrated alone (what the night shares held, as for the halves),
    for the report's figure of the calibration against time and temperature: per position its frames'
    mean time (h from the first used frame) and temperature (°C, where recorded), and per camera the
    focal length's change against the whole night's (ppm, at the rig's reference) and, for a
    non-reference camera, its turn against the other cameras ω (″, VF axes): the rotation that best maps
    its grid directions onto the night's after the rotation common to all cameras is removed
    (``ω = −E_c⁺ d_c``, mapping_difference), each with the 1σ of the position's own calibration.
    [] for fewer than two positions."""
    fr = session.frames
    if fr.position is None:
        return []
    row_of = {int(x): k for k, x in enumerate(fr.frame.tolist())}
    pos = np.array([int(fr.position[row_of[int(x)]]) for x in problem.frame_numbers])
    positions = [p for p in np.unique(pos).tolist() if np.sum(pos == p) >= MIN_FRAMES_PER_HALF
                 and stars_per_camera(problem, np.flatnonzero(pos == p)).min() >= MIN_STARS_PER_CAMERA_HALF]
    if len(positions) < 2:
        return []
    t_h = utc_seconds_since([fr.time_utc[row_of[int(x)]] for x in problem.frame_numbers],
                            [fr.time_utc[row_of[int(problem.frame_numbers[0])]]]) / 3600.0
    T = session.rig_temperature_c() if hasattr(session, "rig_temperature_c") else None
    cams = {c.id: c for c in session.cameras}
    night = night or Night.of(problem, f)
    whole = night.state
    arc = np.radians(1 / 3600)
    out = []
    for p in positions:
        keep = np.flatnonzero(pos == p)
        st, Pc, lay = _half(night, keep)
        names, P = _parameters(problem, lay, st, Pc)
        P = P * f.variance_factor
        md = mapping_difference(_items(problem, st, cams), _items(problem, whole, cams), names)
        entry = {"position": int(p), "n_frames": int(keep.size), "t_h": float(np.mean(t_h[keep])),
                 "temperature_c": (float(np.mean(T[[row_of[int(problem.frame_numbers[n])] for n in keep]]))
                                   if T is not None else None), "cameras": {}}
        for i, cid in enumerate(problem.camera_ids):
            F0 = float(whole.p[i, 0])
            jF = names.index(f"{cid}.F_mm") if f"{cid}.F_mm" in names else None
            c = {"F_ppm": 1e6 * (float(st.p[i, 0]) / F0 - 1.0),
                 "F_ppm_sigma": 1e6 * float(np.sqrt(P[jF, jF])) / F0 if jF is not None else None}
            if i != problem.reference:
                sel = slice(i * md.size, (i + 1) * md.size)
                L = -np.linalg.pinv(-rotations.skew(md.g[i * md.size // 3:(i + 1) * md.size // 3]).reshape(-1, 3))
                omega = L @ md.d[sel]
                C = L @ md.A[sel] @ P @ md.A[sel].T @ L.T
                c["turn_arcsec"] = [float(x / arc) for x in omega]
                c["turn_sigma_arcsec"] = [float(np.sqrt(max(C[k, k], 0.0)) / arc) for k in range(3)]
            entry["cameras"][cid] = c
        out.append(entry)
    return out
