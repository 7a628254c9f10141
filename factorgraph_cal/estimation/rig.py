"""A rig that changes during the night, and each camera's clock offset (method.md §11).

Per camera i, with a per-(frame, camera) covariate u — the rig's temperature ``T − T0`` (K) for the
``temperature`` model, or the time ``(t − t0)/3600`` (h) for the ``time`` model — and the camera's
exposure time-tag offset δ_i (its mid-exposure minus the frame time, s):

    F_i(u)        = F_i · (1 + 1e-6 (a_i u + a2_i u²))      (a_i: ppm per K, or per hour)
    R_vf_cam,i(u) = R_vf_cam,i · Exp(b_i u + b2_i u²)       (b_i: rad per K or per hour, camera axes)
    s_enu(t + δ_i) = Exp(δ_i w_sky) s_enu(t)                (the sky's rotation in ENU, rad/s)

with ``w_sky = −Ω_E (0, cos B, sin B)`` (East, North, Up; B the site's latitude): a fixed inertial
direction seen from the Earth turns opposite to the Earth, |ds/dt| = Ω_E cos δ ≈ 15″/s · cos δ.  Every
reported value (F, R_vf_cam) holds at u = 0, i.e. at T0 (the night's median temperature) or t0 (its
median frame time).  The reference camera's b is 0 (its orientation defines VF) and its δ is one with
the frame attitudes, held at its prior; within one static position a δ is a constant rotation about
the Earth's axis that R_vf_cam absorbs, so a non-reference δ is estimated only on a night of at least
two positions.

The quadratic terms a2, b2 are the drift model's only (a night's cooling curve bends: over two hours of an
exponential cooling a straight line in time leaves ≈ 0.5 K at the ends, 3× the mapping's σ there); the
temperature model is linear in T (a lens and a bracket follow their temperature).

The rig vector of camera i is ``[a, b_x, b_y, b_z, δ, a2, b2_x, b2_y, b2_z]`` (COMPONENTS); the components the model frees
are the key ``H(i)`` of the calibration vector (graph.camera_keys), the others held at their prior
values.  They enter the stars' measurement equation itself (stars.py), so they are camera keys of the
fast path's reduced system, not a factor family of their own: their stars count in χ², redundancy and
the variance factor as every star does, and their rows are in the joint covariance.

Principal point and k1 are not given a temperature term: a principal-point shift of a non-reference
camera is the same first-order image motion as its b_x, b_y, and of the reference camera the same as
the frame attitudes; lenses' k1 changes with temperature are of the order of their ppm scale change
times k1 (≈ 1e-3 of the focal term), below the noise of a night.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.errors import CalibrationError
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry.rotations import exp_so3
from factorgraph_cal.io.model import utc_seconds_since

EARTH_RATE_RAD_S = 7.2921150e-5  # sidereal rotation rate of the Earth
COMPONENTS = ("a", "b_x", "b_y", "b_z", "time_offset_s", "a2", "b2_x", "b2_y", "b2_z")
QUADRATIC = slice(5, 9)  # a2, b2: the drift model's curvature (per h²)
N_COMPONENTS = len(COMPONENTS)
MODELS = ("auto", "constant", "temperature", "time")

#: weak priors of the change terms (1σ): lens materials give |a| of 5–30 ppm/K, brackets tenths of ″/K
A_PRIOR_SIGMA_PPM = {"K": 100.0, "h": 400.0}  # and per K², h² for the quadratic terms
B_PRIOR_SIGMA_RAD = {"K": 10.0 * ARCSEC_RAD, "h": 40.0 * ARCSEC_RAD}
DEFAULT_TIME_OFFSET_SIGMA_S = 0.1  # a camera's time-tag offset prior when session.toml gives none
MAX_TIME_OFFSET_S = 1.0


def sky_rate_enu(latitude_deg: float) -> np.ndarray:
    """``w_sky = −Ω_E (0, cos B, sin B)``: ``s_enu(t + dt) = Exp(dt w_sky) s_enu(t)`` (rad/s)."""
    B = np.radians(latitude_deg)
    return -EARTH_RATE_RAD_S * np.array([0.0, np.cos(B), np.sin(B)])


@dataclass(eq=False)
class RigModel:
    """What the stars' measurement equation needs of the rig model, on the problem's indices.

    ``kind``: "constant" (only clock offsets may be free), "temperature" or "time"; ``unit``: "K" or
    "h" (the covariate's); ``reference``: T0 (°C) or t0 (ISO UTC); ``u``: (session frame number, camera
    index) → covariate of the block (frame numbers, so that leaving frames out keeps it); ``free``: (I, 5) bool; ``prior``, ``prior_sigma``: (I, 5) (held components keep ``prior``);
    ``w_sky``: (3,) rad/s in ENU; ``notes``: what was decided and why (for the summary)."""

    kind: str
    unit: str
    reference: object
    u: dict
    free: np.ndarray
    prior: np.ndarray
    prior_sigma: np.ndarray
    w_sky: np.ndarray
    u_range: tuple = (0.0, 0.0)
    notes: tuple = ()
    offsets_estimated: bool = False

    @property
    def active(self) -> bool:
        """Anything of it in the star equation: a free component, or a clock offset held at a non-zero prior."""
        return bool(self.free.any() or np.any(self.prior[:, 4] != 0))

    def free_index(self, i: int) -> np.ndarray:
        return np.flatnonzero(self.free[i])

    @property
    def columns(self) -> tuple:
        """The components free in some camera: the rig's columns of the fast path's Jacobian (a held
        component enters the equation but needs no column)."""
        return tuple(int(c) for c in np.flatnonzero(self.free.any(axis=0)))

    def initial(self, i: int) -> np.ndarray:
        return self.prior[i, self.free[i]].astype(float)

    def convergence_scale(self, i: int, rho_corner: float) -> np.ndarray:
        """A unit correction of each free component as its effect on a direction (rad): a in ppm/unit at
        the corner over the covariate's range, b over the range, δ by the sky's rate."""
        du = max(abs(self.u_range[0]), abs(self.u_range[1]), 1e-9)
        full = np.array([1e-6 * rho_corner * du, du, du, du, float(np.linalg.norm(self.w_sky)),
                         1e-6 * rho_corner * du * du, du * du, du * du, du * du])
        return full[self.free[i]]


def component_names(unit: str) -> tuple:
    """Results names of the rig vector's components (``cam2.F_ppm_per_k`` …)."""
    per = "per_k" if unit == "K" else "per_hour"
    return (f"F_ppm_{per}", f"rot_x_{per}", f"rot_y_{per}", f"rot_z_{per}", "time_offset_s",
            f"F_ppm_{per}2", f"rot_x_{per}2", f"rot_y_{per}2", f"rot_z_{per}2")


def build(kind: str, unit: str, reference, u_blocks: dict, n_cameras: int, reference_camera: int,
          time_offset_prior_s, time_offset_sigma_s, estimate_offsets: bool, latitude_deg: float,
          notes=()) -> RigModel:
    """The RigModel of a problem: ``u_blocks`` (session frame number, camera index) → covariate (ignored for "constant"); per camera
    the time-offset prior and its σ (None: DEFAULT_TIME_OFFSET_SIGMA_S)."""
    I = n_cameras
    free = np.zeros((I, N_COMPONENTS), dtype=bool)
    prior = np.zeros((I, N_COMPONENTS))
    sigma = np.zeros((I, N_COMPONENTS))
    changing = kind in ("temperature", "time")
    for i in range(I):
        prior[i, 4] = float(time_offset_prior_s[i])
        s = time_offset_sigma_s[i]
        sigma[i, 4] = DEFAULT_TIME_OFFSET_SIGMA_S if s is None else float(s)
        sigma[i, 0] = sigma[i, 5] = A_PRIOR_SIGMA_PPM[unit]
        sigma[i, 1:4] = sigma[i, 6:9] = B_PRIOR_SIGMA_RAD[unit]
        if changing:
            free[i, 0] = True
            free[i, 1:4] = i != reference_camera
        if kind == "time":  # the cooling curve's bend
            free[i, 5] = True
            free[i, 6:9] = i != reference_camera
        free[i, 4] = estimate_offsets and i != reference_camera
    u = {k: float(v) for k, v in u_blocks.items()} if changing else {}
    vals = list(u.values())
    rng = (min(vals), max(vals)) if vals else (0.0, 0.0)
    return RigModel(kind, unit, reference, u, free, prior, sigma, sky_rate_enu(latitude_deg), rng, tuple(notes),
                    bool(free[:, 4].any()))


class RigError(CalibrationError):
    """The rig model asked for cannot be fitted to this session (exit 2, as every CalibrationError)."""


def covariates(session, problem, kind: str):
    """(u per (session frame number, camera index), unit, reference, note) of the ``temperature`` or
    ``time`` model for the problem's frames and cameras: ``T − T0`` with T0 the median temperature of
    the used frames (K), or ``(t − t0)/3600`` with t0 the median used frame's time (h)."""
    fr = session.frames
    row_of = {int(f): k for k, f in enumerate(fr.frame.tolist())}
    used = [int(f) for f in problem.frame_numbers]
    rows = np.array([row_of[f] for f in used])
    if kind == "temperature":
        T = session.rig_temperature_c() if hasattr(session, "rig_temperature_c") else None
        if T is None:
            raise RigError("--rig temperature: the session records no temperature (frames.csv temperature_c or "
                           "temperatures.csv); use --rig time or --rig auto")
        col_of = {c.id: j for j, c in enumerate(session.cameras)}
        cols = [col_of[c] for c in problem.camera_ids]
        Tu = T[np.ix_(rows, cols)]
        if float(np.ptp(Tu)) < 0.05:
            raise RigError(f"--rig temperature: the recorded temperature is constant over the used frames "
                           f"({float(Tu.min()):.2f} °C, range {float(np.ptp(Tu)):.3f} K): nothing to fit a "
                           "temperature model to; use --rig constant or --rig time")
        T0 = float(np.median(Tu))
        u = {(f, i): float(Tu[k, i] - T0) for k, f in enumerate(used) for i in range(problem.n_cameras)}
        return u, "K", round(T0, 6), f"temperature model: T0 = {T0:.2f} °C, range {float(Tu.min()):.2f} … " \
                                    f"{float(Tu.max()):.2f} °C"
    times = [fr.time_utc[r] for r in rows]
    order = np.argsort(utc_seconds_since(times, [times[0]]), kind="stable")
    t0 = times[int(order[len(order) // 2])]
    h = utc_seconds_since(times, [t0]) / 3600.0
    u = {(f, i): float(h[k]) for k, f in enumerate(used) for i in range(problem.n_cameras)}
    return u, "h", t0, f"drift model: quadratic in time from t0 = {t0}, {float(h.min()):+.2f} … {float(h.max()):+.2f} h"


def for_problem(session, problem, kind: str, time_offsets: str = "auto") -> RigModel | None:
    """The RigModel of ``kind`` ("constant", "temperature", "time") for a problem, or None when nothing of
    it is free. ``time_offsets``: "auto" (estimated for the non-reference cameras on a night of ≥ 2
    positions, where they are observable; held at ``time_offset_s`` on one position, and said so),
    "estimate" or "hold" (at their priors)."""
    notes = []
    n_pos = 1
    if session.frames.position is not None:
        fr = session.frames
        row_of = {int(f): k for k, f in enumerate(fr.frame.tolist())}
        n_pos = len({int(fr.position[row_of[int(f)]]) for f in problem.frame_numbers})
    cams = [session.camera(c) for c in problem.camera_ids]
    if time_offsets == "auto":  # where the positions make them observable
        estimate = n_pos >= 2 and problem.n_cameras > 1
        if problem.n_cameras > 1 and not estimate:
            notes.append("time offsets held at their priors: one static position, where a camera's offset is a "
                         "constant rotation its orientation absorbs (not observable)")
    else:
        estimate = time_offsets == "estimate"
    prior = [getattr(c, "time_offset_s", 0.0) or 0.0 for c in cams]
    sigma = [getattr(c, "time_offset_sigma_s", None) for c in cams]
    if kind in ("temperature", "time"):
        u, unit, ref, note = covariates(session, problem, kind)
        notes.insert(0, note)
    else:
        u, unit, ref = {}, "K", None
    model = build(kind, unit, ref, u, problem.n_cameras, problem.reference, prior, sigma, estimate,
                  session.site.latitude_deg, notes)
    return model if model.active else None


def camera_at(R_vf_cam, p, rig_values, u: float):
    """A camera's ``(R_vf_cam(u), p(u))`` from its values at the reference and its rig vector."""
    v = np.asarray(rig_values, dtype=float)
    p_u = np.array(p, dtype=float)
    p_u[0] = p_u[0] * (1.0 + 1e-6 * (v[0] * u + v[5] * u * u))
    return np.asarray(R_vf_cam) @ exp_so3(v[1:4] * u + v[6:9] * u * u), p_u


def vector_of(problem, values, i: int) -> np.ndarray:
    """Camera i's whole rig vector at a solution (gtsam.Values): the free components from ``H(i)``."""
    v = problem.rig.prior[i].astype(float).copy()
    if problem.rig.free[i].any():
        v[problem.rig.free[i]] = values.atVector(gr.H(i))
    return v


def summary(problem) -> dict | None:
    """results.json's ``rig``: the model, its unit and reference, the notes, each frame's covariate per camera."""
    if not problem.has_rig:
        return None
    rig = problem.rig
    by_frame: dict = {}
    for (frame, i), u in rig.u.items():
        by_frame.setdefault(str(frame), {})[problem.camera_ids[i]] = float(u)
    return {"model": rig.kind, "unit": rig.unit, "reference": rig.reference, "notes": list(rig.notes),
            "w_sky_rad_s": [float(x) for x in rig.w_sky], "covariate_by_frame": by_frame or None}


def with_model(session, problem, rig: str, time_offsets: str, say):
    """The problem with its rig model: ``rig`` "auto" takes the temperature model where the session
    records a temperature that changes, else the constant rig (the verdict then decides whether the drift
    model is needed); a model that cannot be fitted is a RigError (a CalibrationError)."""
    if rig not in MODELS:
        raise ValueError(f"rig: expected one of {MODELS}, got {rig!r}")
    if time_offsets not in ("auto", "estimate", "hold"):
        raise ValueError(f"time_offsets: expected 'auto', 'estimate' or 'hold', got {time_offsets!r}")
    kind = rig
    if kind == "auto":
        kind = "temperature" if records_changing_temperature(session) else "constant"
    model = for_problem(session, problem, kind, time_offsets)
    if model is not None:
        for note in model.notes:
            say(note)
        if model.offsets_estimated:
            say("time offsets: estimated for " + ", ".join(
                problem.camera_ids[i] for i in range(problem.n_cameras) if model.free[i, 4]))
    return dataclasses.replace(problem, rig=model)


def records_changing_temperature(session) -> bool:
    """Whether the session records a rig temperature that changes (by ≥ 0.05 K)."""
    T = session.rig_temperature_c() if hasattr(session, "rig_temperature_c") else None
    if T is None:
        return False
    return float(np.ptp(T)) >= 0.05


def camera_result(problem, values, i: int, cov) -> dict | None:
    """Camera i's rig terms at a solution (gtsam.Values): the model, the reference, each component's value
    and σ (NaN: held) from its block ``cov`` of the joint covariance."""
    if not problem.has_rig:
        return None
    rig = problem.rig
    vec = vector_of(problem, values, i)
    sig = np.full(N_COMPONENTS, np.nan)
    if cov is not None:
        sig[rig.free[i]] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return {"kind": rig.kind, "unit": rig.unit, "reference": rig.reference, "values": vec, "sigma": sig,
            "free": rig.free[i].copy(), "prior_sigma": rig.prior_sigma[i].copy(), "covariance": cov}
