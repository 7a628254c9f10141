"""The virtual camera: pooled attitude from the stars of several calibrated cameras, and its
error model P_θ (method.md §7).

Directions measured by camera i are carried into VF, ``e_r = R_vf_cam,i · dir(x_r, y_r; p_i)``,
and the attitude ``R_enu_vf`` solves Wahba's problem on the pooled bundle with weights
``w_r = 1/σ_r²``.  Linearized, with ``R̂ = R Exp(θ)`` (θ in VF axes):

    θ = −K Σ_r w_r (e_r × δe_r),        K = (Σ_r w_r (I − e_r e_rᵀ))⁻¹

and the parts of ``P_θ = Cov(θ)``, returned separately:

* ``fluctuation`` — independent per star (turbulence, centroid noise):
  ``Cov(δe_r) = σ_r² (I − e_r e_rᵀ)`` gives ``K Σ w_r² σ_r² (I − e_r e_rᵀ) K = K``;
* ``image_motion`` — the part common to one camera in one frame (method.md §5; the calibration
  estimated its σ_c): a tilt t = (tx, ty, 0) of camera i moves its stars by ``R_i t × e_r``, so
  ``K N_i R_i diag(σ_c², σ_c², 0) R_iᵀ N_iᵀ K`` with ``N_i = Σ_{r∈i} w_r (I − e_r e_rᵀ)``;
* ``intrinsics`` — ``δe_r = G_r δp_i``, common to camera i: ``K M_i P_p M_jᵀ K`` over camera
  pairs, ``M_i = Σ_{r∈i} w_r [e_r×] G_r``;
* ``orientation`` — ``R̂_vf_cam = R_vf_cam Exp(δα)``: ``δe_r = −[e_r×] R_i δα_i``, so
  ``K N_i R_i P_α R_jᵀ N_jᵀ K``;
* ``cross`` — the intrinsics–orientation cross-covariance terms of the joint calibration
  covariance (the reference camera's principal point defines VF, so they are not negligible).

``total`` is their sum; ``calibration_jacobian`` is ∂θ/∂(calibration parameters), so that the
error of the *difference* of two attitudes from the same calibration can be predicted too.

The stars of each frame (:func:`frame_stars`): on the session that was calibrated they come from the
calibration's detection record (``residuals.csv`` beside results.json, estimation/detections.py) —
the rows of status ``used``, with the catalog directions the calibration computed — so the stars the
calibration excluded (misidentified, beyond the zenith limit, duplicate ids, outliers) stay excluded
and the astrometry is not run again. The record is the session's when every identified detection is
in it with the same frame time and centroid (residuals.session_rows). On any other session the
astrometry runs once, with the calibration's model, zenith limit and refraction, and the same rules
are applied: the zenith limit, the duplicate-id rule (io.session.duplicate_id_mask) and the
calibration's outliers. The misidentified stars that none of these rules catches (another night's, the
calibration's own that it did not list) are rejected by analysis/consensus.py.

Per-star noise: a camera with a noise model (results.json ``noise_model``, estimation/noise.py) gives each
star the sigma of its brightness class, ``σ_r = σ_px(b_r) / f_px`` (f_px = F/a), with ``b_r`` the
detection's flux or ``10^(−0.4 Hp)`` as the model says; without one, every star of the camera has
``σ = sigma0 · centroid_sigma_px / f_px``.

A calibration belongs to its cameras (check_calibration_matches): every calibrated camera must be in the
session with the same sensor (width, height, pixel size); another night of the same unit passes, a
calibration of other cameras is a CalibrationMismatch.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.estimation import detections as rs
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.estimation.noise import NoiseModel, brightness_from_magnitude
from factorgraph_cal.io.results import ResultsError, read_results
from factorgraph_cal.io.session import duplicate_id_mask
from factorgraph_cal.io.model import utc_seconds_since
from factorgraph_cal.io.tables import SessionError
from factorgraph_cal.sky import astrometry as am

PARTS = ("fluctuation", "image_motion", "intrinsics", "orientation", "cross")


@dataclass(frozen=True, eq=False)
class CalibratedCamera:
    id: str
    R_vf_cam: np.ndarray
    intrinsics: cm.Intrinsics
    sigma_px: float  # per-star noise (fluctuation) in px
    noise_model: NoiseModel | None = None  # the star noise by brightness class, None in older results.json


class CalibrationMismatch(ResultsError):
    """A calibration of other cameras than the session's (names the camera and what differs)."""


PIXEL_SIZE_RTOL = 1e-6  # results.json writes the session's pixel size back: equal up to float printing


def check_calibration_matches(res: dict, session, path) -> None:
    """Every calibrated camera is in ``session`` with the same sensor: width and height (px) and pixel size
    (µm); else CalibrationMismatch naming the camera and the two values. Another night of the same unit
    has the same ids and sensors and passes."""
    head = (f"{path}: the calibration of session {res.get('session')!r} does not belong to session "
            f"{session.name!r}")
    ids = session.camera_ids
    for c in res["cameras"]:
        if c["id"] not in ids:
            raise CalibrationMismatch(f"{head}: its camera {c['id']!r} is not in the session (cameras: "
                                      f"{', '.join(ids)}); a calibration applies to the cameras it calibrated")
        sc = session.camera(c["id"])
        there = (int(c["width_px"]), int(c["height_px"]))
        here = (int(sc.width_px), int(sc.height_px))
        if there != here:
            raise CalibrationMismatch(f"{head}: camera {c['id']!r} is {there[0]} × {there[1]} px in the calibration, "
                                      f"{here[0]} × {here[1]} px in the session (another camera)")
        a = c.get("pixel_size_um")
        if a is not None and abs(float(a) - sc.pixel_size_um) > PIXEL_SIZE_RTOL * max(abs(float(a)), sc.pixel_size_um):
            raise CalibrationMismatch(f"{head}: camera {c['id']!r} has {float(a):g} µm pixels in the calibration, "
                                      f"{sc.pixel_size_um:g} µm in the session (another camera)")


def _record_date(results_path) -> str | None:
    """The UTC date of the first row of the detection record beside ``results_path`` (None without one)."""
    path = Path(results_path).parent / rs.RESIDUALS_FILE
    try:
        with path.open(newline="", encoding="utf-8") as f:
            row = next(csv.DictReader(f), None)
    except (OSError, UnicodeDecodeError, csv.Error):
        return None
    t = (row or {}).get("time_utc") or ""
    return t[:10] or None


@dataclass(frozen=True, eq=False)
class VirtualCamera:
    cameras: dict  # id → CalibratedCamera
    parameters: list  # joint covariance parameter names ("cam2.rot_x", "cam1.F_mm", …)
    covariance: np.ndarray
    image_motion_sigma_rad: float  # 0 when the calibration did not model it
    model: str  # astrometry model of the calibration
    zenith_limit_deg: float | None
    refraction: bool
    reference: str
    frames: dict  # frame number → calibrated R_enu_vf
    outliers: frozenset  # (frame, camera, star_id) down-weighted in the calibration
    detections: rs.DetectionTable | None = None  # the calibration's record (residuals.csv), None if not there
    session_name: str = ""  # the calibrated session
    session_date: str | None = None  # its UTC date (from the record), None when unknown
    rig: dict | None = None  # a changing rig (rig.py): kind, unit, reference, w_sky, values {id: rig vector}, by_frame

    def rig_vector(self, camera_id: str) -> np.ndarray:
        """Camera ``camera_id``'s rig vector [a, b_x, b_y, b_z, δ, a2, b2_x, b2_y, b2_z] (zeros for a constant rig)."""
        if self.rig is None or camera_id not in self.rig["values"]:
            return np.zeros(rg.N_COMPONENTS)
        return self.rig["values"][camera_id]

    def frame_covariates(self, session) -> dict:
        """Per frame of ``session`` the rig covariate per camera (K or h from the calibration's reference):
        the calibration's own for the frames it calibrated, else from ``session``'s temperatures or times."""
        if self.rig is None or self.rig["kind"] not in ("temperature", "time"):
            return {}
        own = self.rig.get("by_frame") or {}
        out = {}
        fr = session.frames
        if self.rig["kind"] == "temperature":
            T = session.rig_temperature_c() if hasattr(session, "rig_temperature_c") else None
            if T is None and not own:
                raise ResultsError("the calibration has a temperature model, but the session records no temperature "
                                   "(frames.csv temperature_c or temperatures.csv)")
            col = {c.id: j for j, c in enumerate(session.cameras)}
            for k, f in enumerate(fr.frame.tolist()):
                if T is not None:
                    out[int(f)] = {cid: float(T[k, col[cid]] - self.rig["reference"]) for cid in self.cameras
                                   if cid in col}
        else:
            h = utc_seconds_since(list(fr.time_utc), [self.rig["reference"]]) / 3600.0
            out = {int(f): {cid: float(h[k]) for cid in self.cameras} for k, f in enumerate(fr.frame.tolist())}
        if self.is_calibrated_session(session):
            out.update({int(f): dict(v) for f, v in own.items()})
        return out

    @classmethod
    def from_results(cls, path, session) -> "VirtualCamera":
        """From a calibration's results.json and its session (for the centroid sigmas); with the
        detection record ``residuals.csv`` beside it when there is one and ``session`` has the calibrated
        session's name (frame_stars checks the rest)."""
        res = read_results(path)
        return cls.from_dict(res, session, _record_beside(path, res, session), path, _record_date(path))

    @classmethod
    def from_dict(cls, res: dict, session, detections=None, path="results.json", date=None) -> "VirtualCamera":
        """From a results dict (results.json's content) and its session; ``detections``: the record."""
        check_calibration_matches(res, session, path)
        cams = {}
        for c in res["cameras"]:
            sc = session.camera(c["id"])
            a = c.get("pixel_size_um", sc.pixel_size_um) * 1e-3
            intr = cm.Intrinsics(c["focal_length_mm"], *c["principal_point_px"], *c["radial_distortion"], a)
            base = sc.centroid_sigma_px or 0.1
            try:
                nm = NoiseModel.from_dict(c["noise_model"]) if c.get("noise_model") else None
            except (KeyError, TypeError, ValueError) as exc:
                raise ResultsError(f"{path}: key 'cameras'[{c['id']}].noise_model: expected the noise model "
                                   f"fgcal calibrate writes ({type(exc).__name__}: {exc})") from None
            cams[c["id"]] = CalibratedCamera(c["id"], np.array(c["rotation"]), intr, float(res["sigma0"]) * base, nm)
        sc_arcsec = res.get("image_motion_sigma_arcsec") or 0.0
        n_par = len(res["covariance"]["parameters"])
        return cls(cams, list(res["covariance"]["parameters"]),
                   np.array(res["covariance"]["matrix"], dtype=float).reshape(n_par, n_par),
                   sc_arcsec * ARCSEC_RAD, res["model"], res.get("zenith_limit_deg"), res.get("refraction", True),
                   res["reference_camera"],
                   {f["frame"]: np.array(f["rotation"]) for f in res["frames"]},
                   frozenset(tuple(o) for o in res["outliers"]), detections, str(res.get("session", "")), date,
                   _rig_of(res))

    def describe(self, session) -> str:
        """"calibration of session 'X' (date), applied to session 'Y' (date)"."""
        date = f" ({self.session_date})" if self.session_date else ""
        own = f" ({session.frames.time_utc[0][:10]})" if len(session.frames) else ""
        return f"calibration of session {self.session_name!r}{date}, applied to session {session.name!r}{own}"

    def is_calibrated_session(self, session) -> bool:
        """Whether ``session`` is the night that was calibrated, so that the calibration's per-frame
        attitudes ψ_n are its attitudes: the record's frame times equal the session's on every common
        frame (at least one); without a record, the session has the calibrated name."""
        if self.detections is None:
            return session.name == self.session_name
        rec = dict(zip(self.detections.frame.tolist(), self.detections.time_utc.tolist()))
        own = dict(zip(session.frames.frame.tolist(), session.frames.time_utc))
        common = [f for f in own if f in rec]
        return bool(common) and all(rec[f] == own[f] for f in common)

    def directions_vf(self, camera_id: str, x_px, y_px, u: float = 0.0) -> np.ndarray:
        """Unit directions in VF of raster centroids of camera ``camera_id`` (calibrated intrinsics), (k, 3);
        with a changing rig the camera at covariate ``u`` (rig.camera_at)."""
        c = self.cameras[camera_id]
        if u == 0.0 or self.rig is None:
            return cm.raster_to_direction(x_px, y_px, c.intrinsics) @ c.R_vf_cam.T
        R, p = rg.camera_at(c.R_vf_cam, c.intrinsics.vector, self.rig_vector(camera_id), u)
        return cm.raster_to_direction(x_px, y_px, cm.Intrinsics.from_vector(p, c.intrinsics.pixel_size_mm)) @ R.T

    def sigma_rad(self, camera_id: str) -> float:
        """The per-star noise of camera ``camera_id`` as an angle, rad."""
        c = self.cameras[camera_id]
        return c.sigma_px / c.intrinsics.focal_length_px

    def star_sigma_rad(self, camera_ids, brightness, catalog_brightness=None) -> np.ndarray:
        """Each star's noise as an angle, rad: ``σ_px(b_r) / f_px`` from its camera's noise model, with
        ``b_r`` the flux-or-catalog ``brightness`` for a model of kind ``flux`` and ``catalog_brightness``
        (10^(−0.4 Hp)) for one of kind ``catalog``; the camera's one sigma (sigma_rad) without a model."""
        camera_ids = np.asarray(camera_ids)
        b = np.asarray(brightness, float)
        bc = b if catalog_brightness is None else np.asarray(catalog_brightness, float)
        out = np.empty(len(camera_ids))
        for cid in np.unique(camera_ids):
            m = camera_ids == cid
            c = self.cameras[cid]
            nm = c.noise_model
            if nm is None:
                out[m] = self.sigma_rad(cid)
            else:
                out[m] = nm.sigma_of(bc[m] if nm.kind == "catalog" else b[m]) / c.intrinsics.focal_length_px
        return out


def _rig_of(res: dict) -> dict | None:
    """The rig model of a results dict (results.json ``rig`` and each camera's terms), or None."""
    rig = res.get("rig")
    if not rig:
        return None
    values = {}
    for c in res["cameras"]:
        v = np.zeros(rg.N_COMPONENTS)
        sec = c.get("thermal") or c.get("drift")
        if sec:
            per = "k" if "thermal" in c else "hour"
            v[0] = sec[f"focal_length_ppm_per_{per}"]
            v[1:4] = sec[f"rotation_rad_per_{per}"]
            v[5] = sec.get(f"focal_length_ppm_per_{per}2", 0.0)
            v[6:9] = sec.get(f"rotation_rad_per_{per}2", [0.0, 0.0, 0.0])
        v[4] = c.get("time_offset_s", 0.0)
        values[c["id"]] = v
    return {"kind": rig["model"], "unit": rig["unit"], "reference": rig["reference"],
            "w_sky": np.asarray(rig["w_sky_rad_s"], dtype=float), "values": values,
            "by_frame": rig.get("covariate_by_frame") or {}}


def _record_beside(results_path, res: dict, session) -> rs.DetectionTable | None:
    """The detection record residuals.csv beside ``results_path`` when there is one and ``session`` is
    named as the calibrated session (a record that is there but malformed is an OutputError)."""
    path = Path(results_path).parent / rs.RESIDUALS_FILE
    if not path.is_file() or res.get("session") != session.name:
        return None
    return rs.read_residuals(path)


def pooled_attitude(e_vf, s_enu, sigma_rad) -> np.ndarray:
    """``R_enu_vf`` from Wahba's problem with weights ``1/σ_r²`` (rotations.solve_wahba)."""
    return rotations.solve_wahba(e_vf, s_enu, 1.0 / np.asarray(sigma_rad) ** 2)


def _direction_jacobian_p(x_px, y_px, cam: cm.Intrinsics) -> np.ndarray:
    """``∂dir/∂p`` (k, 3, 5) in the camera frame: ``dir = [u', v', 1]/‖·‖``, ``u' = m/f``, f = F/a."""
    m = cm.measured_ideal_px(x_px, y_px, cam)
    dm = cm.measured_ideal_px_jacobian(x_px, y_px, cam)  # (k, 2, 5)
    f = cam.focal_length_px
    du = dm / f
    du[..., 0] -= m / (f * cam.focal_length_mm)  # ∂(m/f)/∂F includes −m/f² · ∂f/∂F, ∂f/∂F = 1/a
    v = np.concatenate([m / f, np.ones(m.shape[:-1] + (1,))], axis=-1)
    n = np.linalg.norm(v, axis=-1)
    d = v / n[:, None]
    P = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) / n[:, None, None]  # ∂normalize/∂v
    return P[:, :, :2] @ du


def error_model(vc: VirtualCamera, camera_ids, x_px, y_px, e_vf=None, sigma_rad=None, u=None,
                R_enu_vf=None) -> dict:
    """P_θ (3×3, rad², VF axes) and its parts for stars ``(camera_ids[r], x_px[r], y_px[r])`` of noise
    ``sigma_rad[r]`` (default: each camera's one sigma, VirtualCamera.sigma_rad).  With a changing rig
    (``u``: camera id → covariate of the frame) its terms act as ``a → F·1e-6 u`` of F and ``b → u`` of the
    camera's rotation; a clock offset δ as a turn of the camera by ``−R_vf_camᵀ R_enu_vfᵀ w_sky δ``
    (``R_enu_vf``: the frame's attitude; without it δ's rows are left out)."""
    camera_ids = np.asarray(camera_ids)
    x_px, y_px = np.asarray(x_px, float), np.asarray(y_px, float)
    u = u or {}
    if e_vf is None:
        e_vf = np.empty((len(x_px), 3))
        for cid in np.unique(camera_ids):
            m = camera_ids == cid
            e_vf[m] = vc.directions_vf(cid, x_px[m], y_px[m], u.get(cid, 0.0))
    sig = (np.array([vc.sigma_rad(c) for c in camera_ids]) if sigma_rad is None
           else np.asarray(sigma_rad, float))
    w = 1.0 / sig**2
    proj = np.eye(3)[None] - e_vf[:, :, None] * e_vf[:, None, :]  # I − e eᵀ
    K = np.linalg.inv(np.einsum("r,rij->ij", w, proj))
    parts = {p: np.zeros((3, 3)) for p in PARTS}
    parts["fluctuation"] = K @ np.einsum("r,rij->ij", w**2 * sig**2, proj) @ K
    # per camera: N_i = Σ w (I − eeᵀ) R_i  and  M_i = Σ w [e×] G_r,  G_r = R_i ∂dir/∂p
    blocks = {}
    D = np.diag([1.0, 1.0, 0.0]) * vc.image_motion_sigma_rad**2
    for cid in np.unique(camera_ids):
        m = camera_ids == cid
        c = vc.cameras[cid]
        N = np.einsum("r,rij->ij", w[m], proj[m]) @ c.R_vf_cam
        G = np.einsum("ij,rjk->rik", c.R_vf_cam, _direction_jacobian_p(x_px[m], y_px[m], c.intrinsics))
        M = np.einsum("r,rij,rjk->ik", w[m], rotations.skew(e_vf[m]), G)
        parts["image_motion"] += K @ N @ D @ N.T @ K
        blocks[cid] = {"rot": -K @ N, "p": -K @ M}  # θ = Σ_i (blocks·δ) (the minus of θ = −K Σ …)
    # the calibration parts from the joint covariance
    J = np.zeros((3, len(vc.parameters)))
    kind = []
    for j, name in enumerate(vc.parameters):
        cid, pname = name.split(".", 1)
        if cid not in blocks:
            kind.append(None)
            continue
        if pname == "time_offset_s":
            if R_enu_vf is None or vc.rig is None:
                kind.append(None)
                continue
            turn = -vc.cameras[cid].R_vf_cam.T @ (np.asarray(R_enu_vf).T @ vc.rig["w_sky"])
            J[:, j] = blocks[cid]["rot"] @ turn
            kind.append("rot")
        elif "_per_" in pname:  # a rig rate: its base parameter's column times the covariate (squared: "…2")
            base = pname.split("_per_")[0]
            uc = u.get(cid, 0.0) ** (2 if pname.endswith("2") else 1)
            if base == "F_ppm":
                J[:, j] = blocks[cid]["p"][:, 0] * vc.cameras[cid].intrinsics.focal_length_mm * 1e-6 * uc
                kind.append("p")
            else:
                J[:, j] = blocks[cid]["rot"][:, "xyz".index(base[-1])] * uc
                kind.append("rot")
        elif pname.startswith("rot_"):
            J[:, j] = blocks[cid]["rot"][:, "xyz".index(pname[-1])]
            kind.append("rot")
        else:
            J[:, j] = blocks[cid]["p"][:, cm.INTRINSICS_NAMES.index(pname)]
            kind.append("p")
    kind = np.array(kind, dtype=object)
    for a, b, part in (("p", "p", "intrinsics"), ("rot", "rot", "orientation")):
        ia, ib = kind == a, kind == b
        parts[part] = J[:, ia] @ vc.covariance[np.ix_(ia, ib)] @ J[:, ib].T
    ip, ir = kind == "p", kind == "rot"
    C = J[:, ip] @ vc.covariance[np.ix_(ip, ir)] @ J[:, ir].T
    parts["cross"] = C + C.T
    parts["total"] = sum(parts[p] for p in PARTS)
    parts["calibration_jacobian"] = J  # ∂θ/∂(calibration parameters), for differences of two attitudes
    return parts


def sigma_arcsec(P: np.ndarray) -> float:
    """The total angular sigma ``sqrt(tr P)`` in arcsec."""
    return float(np.sqrt(max(np.trace(P), 0.0))) / ARCSEC_RAD


# ----------------------------------------------------------------------------- per-frame stars


@dataclass(frozen=True, eq=False)
class FrameStars:
    """The usable identified stars of one frame, brightest first."""

    frame: int
    camera: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    s_enu: np.ndarray
    brightness: np.ndarray  # flux, or 10^(−0.4 mag) where the session has no flux
    catalog_brightness: np.ndarray | None = None  # 10^(−0.4 mag) (a noise model of kind "catalog"); None: brightness
    rejected_camera: np.ndarray | None = None  # cameras of the stars consensus.py rejected; None: not screened
    u: dict | None = None  # a changing rig: camera id → the frame's covariate (K or h); None: constant

    def u_of(self, camera_id) -> float:
        return 0.0 if self.u is None else float(self.u.get(str(camera_id), 0.0))

    def sigma_rad(self, vc: "VirtualCamera", idx=None) -> np.ndarray:
        """The noise of stars ``idx`` (all by default), rad (VirtualCamera.star_sigma_rad)."""
        idx = np.arange(len(self.camera)) if idx is None else idx
        cb = None if self.catalog_brightness is None else self.catalog_brightness[idx]
        return vc.star_sigma_rad(self.camera[idx], self.brightness[idx], cb)

    def n_rejected(self, cameras=None) -> int:
        """How many stars of ``cameras`` (all by default) the screening rejected."""
        if self.rejected_camera is None:
            return 0
        return int(np.sum(np.isin(self.rejected_camera, list(cameras)))) if cameras is not None else len(
            self.rejected_camera)


def frame_stars(session, vc: VirtualCamera, say=None) -> dict:
    """Per frame the identified stars of the calibrated cameras that the calibration used, sorted
    brightest first (by flux, else by catalog magnitude; ties in detection order): from the calibration's
    record when it is this session's, else from one run of the astrometry with the calibration's rules
    (module docstring). ``say`` is told which."""
    say = say or (lambda m: None)
    det = session.detections
    if det is None or det.star_id is None or not np.any(det.identified):
        raise SessionError(Path(session.path or ".") / "detections.csv", "",
                           "no identified stars (no star_id column, or all empty): the virtual camera needs the "
                           "stars the calibration used")
    table = vc.detections
    rows = rs.session_rows(table, session) if table is not None else None
    if rows is not None:
        say(f"stars from the calibration's record ({rs.RESIDUALS_FILE}): {int(np.sum(table.status == 'used'))} used")
        ok = (table.status == "used") & np.isin(table.camera, list(vc.cameras))
        s_enu, mag = table.s_enu, table.mag
    else:
        say(f"astrometry ({vc.model} model) for {int(np.sum(det.identified))} identified detections: no record of "
            "the calibration for this session")
        d = am.session_star_directions(session, vc.model, vc.zenith_limit_deg, refraction=vc.refraction)
        rows, s_enu = d.detection_index, d.s_enu
        cat = session.catalog()
        mag = cat.mag[cat.index_of(det.star_id[rows])]
        ok = ~d.beyond_limit & np.isin(det.camera[rows], list(vc.cameras))
        ok &= ~duplicate_id_mask(det.frame[rows], det.camera[rows], det.star_id[rows], ~d.beyond_limit)  # as calibrated
        ok &= np.array([(int(det.frame[r]), str(det.camera[r]), str(det.star_id[r])) not in vc.outliers for r in rows])
    bright = det.flux[rows] if det.flux is not None else np.full(len(rows), np.nan)
    bright_cat = brightness_from_magnitude(mag)
    bright = np.where(np.isfinite(bright), bright, bright_cat)
    if vc.rig is not None and np.any([vc.rig_vector(c)[4] != 0 for c in vc.cameras]):
        # a camera's clock offset δ: its stars are where they are at t + δ (rig.py)
        s_enu = s_enu.copy()
        cams_of = det.camera[rows]
        for cid in vc.cameras:
            d = vc.rig_vector(cid)[4]
            if d != 0:
                m = cams_of == cid
                s_enu[m] = s_enu[m] @ rotations.exp_so3(d * vc.rig["w_sky"]).T
    cov = vc.frame_covariates(session)
    out = {}
    frames = det.frame[rows]
    sel = np.flatnonzero(ok)
    sel = sel[np.lexsort((rows[sel], -bright[sel], frames[sel]))]  # by frame, brightest first, then detection order
    cuts = np.flatnonzero(np.diff(frames[sel])) + 1
    for k in np.split(sel, cuts) if len(sel) else []:
        f, r = int(frames[k[0]]), rows[k]
        out[f] = FrameStars(f, det.camera[r], det.x_px[r], det.y_px[r], s_enu[k], bright[k], bright_cat[k],
                            u=cov.get(f))
    return out


SELECTIONS = ("brightest", "balanced")


def select_stars(camera: np.ndarray, R: int, selection: str = "brightest") -> np.ndarray:
    """Indices of R stars from a brightest-first list with their camera ids.

    ``brightest``: the R brightest of all cameras together (the published rule, method.md §7).
    ``balanced``: the cameras take turns — every camera's brightest star, then every camera's second
    brightest, … (each round brightest first) — so that R stars span every camera that has stars while
    any camera has stars left; a camera with too few stars leaves its turns to the others."""
    if selection == "brightest":
        return np.arange(min(R, len(camera)))
    if selection != "balanced":
        raise ValueError(f"selection must be one of {SELECTIONS}, not {selection!r}")
    rank = np.empty(len(camera), int)  # 0 for each camera's brightest star, 1 for its second, …
    for cid in np.unique(camera):
        m = camera == cid
        rank[m] = np.arange(int(m.sum()))
    return np.sort(np.lexsort((np.arange(len(camera)), rank))[:R])


def attitude_of(vc: VirtualCamera, fs: FrameStars, cameras=None, brightest: int | None = None,
                selection: str = "brightest"):
    """Wahba attitude from ``brightest`` stars of ``cameras`` chosen by ``selection`` (select_stars);
    ``(R_enu_vf, parts, n)`` or ``None`` when fewer than 2 (or than ``brightest``) stars are available."""
    m = np.isin(fs.camera, list(cameras)) if cameras is not None else np.ones(len(fs.camera), bool)
    idx = np.flatnonzero(m)
    if brightest is not None:
        if len(idx) < brightest:
            return None
        idx = idx[select_stars(fs.camera[idx], brightest, selection)]
    if len(idx) < 2:
        return None
    cams, x, y = fs.camera[idx], fs.x_px[idx], fs.y_px[idx]
    e = np.empty((len(idx), 3))
    for cid in np.unique(cams):
        mm = cams == cid
        e[mm] = vc.directions_vf(cid, x[mm], y[mm], fs.u_of(cid))
    sig = fs.sigma_rad(vc, idx)
    R = pooled_attitude(e, fs.s_enu[idx], sig)
    return R, error_model(vc, cams, x, y, e, sig, fs.u, R), len(idx)


SUMMARY_R = 10  # the brightest stars of all cameras for the calibration summary's attitude accuracy
SUMMARY_MAX_FRAMES = 200  # frames sampled (evenly) for it: a median needs no more


def attitude_accuracy(res: dict, session, detections=None, R: int = SUMMARY_R) -> dict | None:
    """The virtual camera's predicted attitude accuracy from a calibration (results dict) on its own
    session, with the R brightest stars of all cameras: medians over (up to SUMMARY_MAX_FRAMES evenly
    spaced) frames of the σ (″) of P_θ's per-frame part (star noise and image motion: what varies
    from frame to frame) and of its total (with the calibration's part, mostly common to all frames:
    VF's own orientation error); None when no frame has R stars."""
    vc = VirtualCamera.from_dict(res, session, detections)
    stars = frame_stars(session, vc)
    frames = sorted(stars)
    if len(frames) > SUMMARY_MAX_FRAMES:
        frames = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, SUMMARY_MAX_FRAMES)]
    per_frame, total = [], []
    for f in frames:
        out = attitude_of(vc, stars[f], brightest=R)
        if out is not None:
            per_frame.append(sigma_arcsec(out[1]["fluctuation"] + out[1]["image_motion"]))
            total.append(sigma_arcsec(out[1]["total"]))
    if not total:
        return None
    return {"R": int(R), "per_frame_sigma_arcsec_median": float(np.median(per_frame)),
            "total_sigma_arcsec_median": float(np.median(total)), "n_frames": len(total)}

