"""The detection record of a calibration: one row per identified detection, built once by the
calibration from what it knew (``Calibration.detections``), written as ``residuals.csv`` beside
results.json, and read by every later stage — ``fgcal report``, the rerun recording, the virtual
camera (``fgcal attitude``, ``fgcal study``) — instead of recomputing the astrometry.

:func:`detection_table` takes the calibration's star directions (the one astrometry run), its problem
(the star blocks with their final IRLS weights and sigmas) and its fit. The residual of a star in the
fit is the fit's own (``Fit.residuals_after``); a star left out of the fit but in a calibrated
(frame, camera) gets one from the same measurement equation, ``factors.star_residuals``, at the
solution (method.md §5):

    s_cam = R_vf_camᵀ R_enu_vfᵀ s_enu         (catalog star into the camera frame)
    o     = Exp([t, 0]) s_cam                  (the (frame, camera)'s estimated image motion t, rad; 0 if none)
    e     = m(x, y; p) − q(o; p)               (ideal-plane residual, px: what the solver minimized)
    (x_pred, y_pred) = direction_to_raster(o)  (where the catalog star is predicted on the raster, px)

Columns (``COLUMNS``): frame, time_utc, t_s, camera, star_id, mag, zenith_deg, s_enu_{x,y,z}, x_px, y_px,
x_pred_px, y_pred_px, ex_px, ey_px, radius_px, ``weight`` (the final IRLS weight, 1 full; NaN when not
in the fit), ``sigma_px`` (the star's noise sigma in the final solve: the centroid sigma times the
estimated noise scale; NaN when not in the fit), status.

``status`` says why, the first that applies:

* ``misidentified`` — in a calibrated (frame, camera), the catalog star, through the calibrated
  solution, lies more than ``MISIDENTIFIED_DEG`` (1°) from the measured direction (or behind the
  camera). No error of the astrometry or of a calibration comes near: all of the refraction at the
  horizon is 35′, and the sample's misidentifications lie 5° and more off (its true stars within
  10″). So a wrong id is called so whether the calibration excluded it as beyond the zenith limit (a
  wrong id's catalog star is anywhere on the sky), as one of a duplicate pair (its partner stays
  ``duplicate_id``) or gave it weight 0 in the fit; a wrong id within 1° of its detection shows as
  an ``outlier``;
* ``beyond_zenith`` — beyond the zenith limit (left out of the fit), not misidentified;
* ``duplicate_id`` — the same id twice in one (frame, camera): the calibration excludes both;
* ``camera_excluded`` / ``frame_excluded`` — its camera (no usable star) or its frame (fewer than 3
  usable stars) was not calibrated: there is no solution to judge the star by;
* ``outlier`` — in the fit, down-weighted by the robust loss (weight < 1);
* ``used`` — in the fit at full weight.

Which are in the fit is told by ``weight`` (finite), not by the status: a misidentified star that the
calibration kept (weight 0 from the robust loss, or 1 without it) has its weight there.

Rows of a calibrated (frame, camera) carry a residual whatever their status; the others have NaN
there (so does the predicted position of a star whose ideal point lies beyond the sensor diagonal).
Files of an earlier version (no weight, sigma_px, no ``misidentified``) are still read, with NaN weights.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry.camera import CAMERA_MODEL
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.estimation.stars import exp_so3_batch
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.io.session import duplicate_id_mask
from factorgraph_cal.io.tables import float_column, int_column, parse_utc, read_csv, str_column

RESIDUALS_FILE = "residuals.csv"
MISIDENTIFIED_DEG = 1.0  # catalog star this far from its detection: a wrong id (module docstring)


class OutputError(ValueError):
    """A file of a calibration output directory is not what fgcal wrote (the message names it)."""


STATUSES = ("used", "outlier", "misidentified", "beyond_zenith", "duplicate_id", "frame_excluded",
            "camera_excluded")
EXCLUDED = ("misidentified", "beyond_zenith", "duplicate_id", "frame_excluded", "camera_excluded")
COLUMNS = ("frame", "time_utc", "t_s", "camera", "star_id", "mag", "zenith_deg", "s_enu_x", "s_enu_y", "s_enu_z",
           "x_px", "y_px", "x_pred_px", "y_pred_px", "ex_px", "ey_px", "radius_px", "weight", "sigma_px", "status")
OLD_COLUMNS = tuple(c for c in COLUMNS if c not in ("weight", "sigma_px"))  # residuals.csv before the record
_FLOAT_COLUMNS = ("t_s", "mag", "zenith_deg", "s_enu_x", "s_enu_y", "s_enu_z", "x_px", "y_px", "x_pred_px",
                  "y_pred_px", "ex_px", "ey_px", "radius_px", "weight", "sigma_px")


@dataclass
class DetectionTable:
    """Column arrays, one row per identified detection (see the module docstring)."""

    frame: np.ndarray  # int64
    time_utc: np.ndarray  # str, canonical UTC
    t_s: np.ndarray  # seconds since the session's first frame
    camera: np.ndarray  # str
    star_id: np.ndarray  # str
    mag: np.ndarray  # catalog magnitude (Hipparcos Hp)
    zenith_deg: np.ndarray  # apparent zenith distance
    s_enu_x: np.ndarray  # apparent direction of the catalog star, unit vector in ENU
    s_enu_y: np.ndarray
    s_enu_z: np.ndarray
    x_px: np.ndarray  # measured raster centroid
    y_px: np.ndarray
    x_pred_px: np.ndarray  # predicted raster position of the catalog star
    y_pred_px: np.ndarray
    ex_px: np.ndarray  # ideal-plane residual m − q
    ey_px: np.ndarray
    radius_px: np.ndarray  # |(x, y) − principal point|
    weight: np.ndarray  # final IRLS weight (1 full), NaN when not in the fit
    sigma_px: np.ndarray  # noise sigma of the final solve, NaN when not in the fit
    status: np.ndarray  # str, one of STATUSES
    # made by detection_table: each row's row of ``made_from`` (the session's Detections), for session_rows
    session_row: np.ndarray | None = field(default=None, repr=False, compare=False)
    made_from: object = field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, mask) -> "DetectionTable":
        return DetectionTable(**{c: getattr(self, c)[mask] for c in COLUMNS},
                              session_row=None if self.session_row is None else self.session_row[mask],
                              made_from=self.made_from)

    @property
    def s_enu(self) -> np.ndarray:
        return np.stack([self.s_enu_x, self.s_enu_y, self.s_enu_z], axis=-1)

    @property
    def norm_px(self) -> np.ndarray:
        return np.hypot(self.ex_px, self.ey_px)

    def counts(self) -> dict[str, int]:
        """Rows per status, in the order of STATUSES, the statuses present only."""
        return {s: int(np.sum(self.status == s)) for s in STATUSES if np.any(self.status == s)}

    def accounting(self) -> dict:
        """results.json's ``detections``: the identified detections, the rows per status, and how many of
        the misidentified ones the fit kept (at the robust loss's weight; the others it left out, beyond the
        zenith limit or as duplicates) — the one set of counts the summary, the report and the progress
        line give (io/summary.py ``star_accounting``)."""
        mis = self.status == "misidentified"
        return {"identified": len(self), "by_status": self.counts(),
                "misidentified_in_fit": int(np.sum(mis & np.isfinite(self.weight)))}

    def to_csv(self) -> str:
        buf = io.StringIO(newline="")
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        cols = [getattr(self, c) for c in COLUMNS]
        for row in zip(*cols):
            w.writerow([_cell(name, v) for name, v in zip(COLUMNS, row)])
        return buf.getvalue()


ResidualTable = DetectionTable  # the name before the record carried weights and statuses of its own


def _cell(name: str, v) -> str:
    if name in _FLOAT_COLUMNS:
        return "" if not np.isfinite(v) else repr(float(v))
    return str(v)


def read_residuals(path) -> DetectionTable:
    """Read ``residuals.csv`` (also one of an earlier version, without weight and sigma_px: NaN there); a
    missing file is FileNotFoundError, a malformed one OutputError, both naming the file and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; expected the per-star residuals that fgcal calibrate writes "
                                f"beside results.json (re-run fgcal calibrate)")
    raw = read_csv(path, str(path), lambda where, message: OutputError(f"{path}: {where + ': ' if where else ''}"
                                                                      f"{message} (re-run fgcal calibrate)"))
    if tuple(raw.columns) not in (COLUMNS, OLD_COLUMNS):
        raise OutputError(f"{path}: expected the header {','.join(COLUMNS)}, got {','.join(raw.columns)[:200]!r}")
    data = {}
    for name in COLUMNS:
        if name not in raw.columns:
            data[name] = np.full(raw.n_rows, np.nan)
        elif name == "frame":
            data[name] = int_column(raw, name)
        elif name in _FLOAT_COLUMNS:
            data[name] = float_column(raw, name, allow_empty=True)
        else:
            data[name] = np.array(str_column(raw, name), dtype=str)
    bad = set(data["status"].tolist()) - set(STATUSES)
    if bad:
        raise OutputError(f"{path}: column 'status': unknown values {sorted(bad)} (expected {', '.join(STATUSES)})")
    first = {}
    for k, t in enumerate(data["time_utc"].tolist()):  # one parse per frame time, not per star
        first.setdefault(t, k)
    for t, k in first.items():
        try:
            parse_utc(t)
        except ValueError as exc:
            raise OutputError(f"{path}: row {k + 2}: column 'time_utc': {exc}") from None
    used = data["status"] == "used"
    if not used.any():
        raise OutputError(f"{path}: no row with status 'used'; expected the residuals of a calibration's stars")
    for name in ("x_px", "y_px", "ex_px", "ey_px"):
        nonfinite = np.flatnonzero(used & ~np.isfinite(data[name]))
        if nonfinite.size:
            raise OutputError(f"{path}: row {int(nonfinite[0]) + 2}: column {name!r}: expected a finite number "
                              "for a used star")
    w = data["weight"]
    off = np.flatnonzero(np.isfinite(w) & ((w < 0) | (w > 1)))
    if off.size:
        raise OutputError(f"{path}: row {int(off[0]) + 2}: column 'weight': expected an IRLS weight in [0, 1]")
    return DetectionTable(**data)


def _utc_seconds(canonical: str) -> float:
    _, (days, ns) = parse_utc(canonical)
    return days * 86400.0 + ns * 1e-9


def _positions(keys: np.ndarray, items: np.ndarray) -> np.ndarray:
    """Per item its index in ``keys`` (distinct values), −1 where it is not among them."""
    if not len(keys) or not len(items):
        return np.full(len(items), -1, dtype=np.int64)
    order = np.argsort(keys, kind="stable")
    at = np.minimum(np.searchsorted(keys[order], items), len(keys) - 1)
    return np.where(keys[order][at] == items, order[at], -1).astype(np.int64)


def detection_table(session, directions, problem: gr.Problem, fit) -> DetectionTable:
    """The record of every identified detection of ``session`` (module docstring), from the calibration's
    ``directions`` (astrometry.StarDirections), its ``problem`` (graph.Problem: blocks with the final IRLS
    weights and sigmas, their detection rows) and its ``fit`` (estimator.Fit: residuals and solution)."""
    det = session.detections
    rows = directions.detection_index
    n = len(rows)
    pos = np.full(len(det) if det is not None else 0, -1, dtype=np.int64)  # detection row → table row
    pos[rows] = np.arange(n)
    cat = session.catalog()
    frame = det.frame[rows].astype(np.int64) if n else np.zeros(0, dtype=np.int64)
    camera = det.camera[rows].astype(str) if n else np.zeros(0, dtype=str)
    star_id = det.star_id[rows].astype(str) if n else np.zeros(0, dtype=str)
    x_px = det.x_px[rows].astype(float) if n else np.zeros(0)
    y_px = det.y_px[rows].astype(float) if n else np.zeros(0)
    mag = np.asarray(cat.mag[cat.index_of(star_id)], dtype=float) if n else np.zeros(0)
    times = list(session.frames.time_utc)
    secs = np.array([_utc_seconds(t) for t in times])
    t0 = secs.min() if len(secs) else 0.0
    time_utc = np.asarray(times, dtype=str)[np.asarray(directions.frame_index, dtype=np.int64)] if n else np.zeros(0, dtype=str)
    t_s = secs[directions.frame_index] - t0 if n else np.zeros(0)
    s_enu = np.asarray(directions.s_enu, dtype=float).reshape(n, 3)

    nan = lambda: np.full(n, np.nan)  # noqa: E731
    x_pred, y_pred, ex, ey, radius, weight, sigma, miss_deg = (nan() for _ in range(8))
    for key in problem.blocks:  # the fit's own residuals, weights and sigmas
        k = pos[problem.block_rows[key]]
        e = fit.residuals_after[key]
        ex[k], ey[k] = e[:, 0], e[:, 1]
        weight[k], sigma[k] = fit.weights[key], fit.sigma_px[key]
    in_fit = np.isfinite(weight)

    nf_of = _positions(problem.frame_numbers.astype(np.int64), frame)  # graph frame, −1: none
    i_of = _positions(np.asarray(problem.camera_ids, dtype=str), camera)  # graph camera, −1: none
    values, opts = fit.values, fit.options
    calibrated = (nf_of >= 0) & (i_of >= 0)
    R_enu_vf = np.array([values.atRot3(gr.A(j)).matrix() for j in range(problem.n_frames)]).reshape(-1, 3, 3)

    def tilts(i: int) -> np.ndarray:
        """The image motion t (rad) of camera i per graph frame, (n_frames, 2); zero where it has none."""
        t = np.zeros((problem.n_frames, 2))
        if opts.image_motion_sigma_rad is None:
            return t
        for nf in range(problem.n_frames):
            key = gr.tilt_key(problem, nf, i)
            if values.exists(key):
                t[nf] = values.atVector(key)
        return t

    rig = problem.rig if problem.has_rig else None
    for i, cid in enumerate(problem.camera_ids):  # one pass per camera, its frames' rotations gathered per star
        ks_all = np.flatnonzero(calibrated & (i_of == i))
        if not ks_all.size:
            continue
        R_vf_cam0 = np.eye(3) if i == problem.reference else values.atRot3(gr.C(i)).matrix()
        p0 = values.atVector(gr.K(i)) if opts.free_intrinsics else opts.fixed_p[i]
        a_mm = float(problem.pixel_size_mm[i])
        s_cam = s_enu
        if rig is not None:  # the camera's clock offset δ: its stars where the sky puts them at t + δ (rig.py)
            vec = rg.vector_of(problem, values, i)
            s_cam = s_enu.copy()
            s_cam[ks_all] = s_enu[ks_all] @ exp_so3_batch((vec[4] * rig.w_sky)[None])[0].T
        # a rig that changes: one camera per frame (its covariate); else one for the night
        t_cam = tilts(i)
        groups = ([ks_all] if rig is None or not rig.u else
                  [ks_all[nf_of[ks_all] == nf] for nf in np.unique(nf_of[ks_all]).tolist()])
        for ks in groups:
            R_vf_cam, p = R_vf_cam0, p0
            if rig is not None and rig.u:
                u = rig.u.get((int(problem.frame_numbers[nf_of[ks[0]]]), i), 0.0)
                R_vf_cam, p = rg.camera_at(R_vf_cam0, p0, vec, u)
            _record_rows(ks, nf_of, in_fit, x_px, y_px, s_cam, R_enu_vf, R_vf_cam, p, a_mm, t_cam, ex, ey,
                         miss_deg, x_pred, y_pred, radius, problem.sensor_px[i])

    beyond = np.asarray(directions.beyond_limit, dtype=bool)
    dup = duplicate_id_mask(frame, camera, star_id, ~beyond)  # as build_problem: among the stars within the limit
    status = np.full(n, "used", dtype=object)  # the module docstring's precedence, lowest first
    status[in_fit & (weight < 1.0)] = "outlier"
    status[nf_of < 0] = "frame_excluded"
    status[i_of < 0] = "camera_excluded"
    status[dup] = "duplicate_id"
    status[beyond] = "beyond_zenith"
    status[calibrated & ~(miss_deg <= MISIDENTIFIED_DEG)] = "misidentified"  # NaN (no direction) too
    table = DetectionTable(frame, time_utc, t_s, camera, star_id, mag, np.asarray(directions.zenith_deg, float),
                           s_enu[:, 0], s_enu[:, 1], s_enu[:, 2], x_px, y_px, x_pred, y_pred, ex, ey, radius,
                           weight, sigma, status.astype(str), session_row=np.asarray(rows, dtype=np.int64),
                           made_from=det)
    return table.select(np.lexsort((star_id, camera, frame)))



def _record_rows(ks, nf_of, in_fit, x_px, y_px, s_enu, R_enu_vf, R_vf_cam, p, a_mm, t_cam, ex, ey, miss_deg,
                 x_pred, y_pred, radius, sensor_px) -> None:
    """The record's residuals (for the stars left out of the fit), miss angles, predicted positions and radii
    of rows ``ks`` of camera i, with its ``R_vf_cam`` and ``p`` (at the rows' frame where the rig changes) and
    its image motion ``t_cam`` (n_frames, 2) rad per graph frame: ``o = s + [t, 0] × s``, ``s = R_vf_camᵀ
    R_enu_vfᵀ s_enu`` (factors.star_residuals), one array pass over the rows."""
    model = cm.Intrinsics.from_vector(p, a_mm)
    nfs = nf_of[ks]
    v = np.einsum("kji,kj->ki", R_enu_vf[nfs], s_enu[ks])  # R_enu_vfᵀ s_enu per star
    o = v @ R_vf_cam  # rows: R_vf_camᵀ v
    t_rad = np.zeros((ks.size, 3))
    t_rad[:, :2] = t_cam[nfs]
    o = o + np.cross(t_rad, o)  # Exp([t, 0]) s to first order, as star_residuals
    out = ~in_fit[ks]  # left out of the fit: the one measurement equation gives their residuals
    if out.any():
        e = CAMERA_MODEL.residual(x_px[ks[out]], y_px[ks[out]], o[out], p, a_mm)
        ex[ks[out]], ey[ks[out]] = e[:, 0], e[:, 1]
    o = o / np.linalg.norm(o, axis=1, keepdims=True)
    e_cam = cm.raster_to_direction(x_px[ks], y_px[ks], model)  # measured direction, camera frame
    miss_deg[ks] = np.degrees(np.arctan2(np.linalg.norm(np.cross(e_cam, o), axis=1), np.sum(e_cam * o, axis=1)))
    # the predicted position only where the ideal point is near the sensor: a misidentified star's
    # direction may lie far outside, where the distortion polynomial need not be invertible
    q = cm.project_ideal_px(o, model)
    near = np.linalg.norm(q, axis=1) <= np.hypot(*sensor_px)
    if near.any():
        pred = cm.direction_to_raster(o[near], model)
        x_pred[ks[near]], y_pred[ks[near]] = pred[:, 0], pred[:, 1]
    radius[ks] = np.hypot(x_px[ks] - model.x0_px, y_px[ks] - model.y0_px)

def residual_table(session, cal) -> DetectionTable:
    """The detection record of ``cal`` (a Calibration of ``session``): the one ``calibrate`` built,
    ``cal.detections`` — nothing is recomputed."""
    table = getattr(cal, "detections", None)
    if table is None:
        raise ValueError(f"the calibration of {session.name!r} carries no detection record (Calibration.detections);"
                         " it is made by estimation.calibrate.calibrate")
    return table


def session_rows(table: DetectionTable, session) -> np.ndarray | None:
    """Per row of ``table`` its row in ``session.detections`` when ``table`` is the record of this session
    (every identified detection once, the same frame times, centroids equal to the last bit); else None."""
    det = session.detections
    if det is None or det.star_id is None or len(table) != int(np.sum(det.identified)):
        return None
    if table.made_from is det and table.session_row is not None:  # made from these very detections
        return table.session_row
    times = dict(zip(session.frames.frame.tolist(), session.frames.time_utc))
    for f, t in dict(zip(table.frame.tolist(), table.time_utc.tolist())).items():
        if times.get(f) != t:
            return None
    ident = np.flatnonzero(det.identified)
    where = {k: r for r, k in zip(ident.tolist(), zip(det.frame[ident].tolist(), det.camera[ident].tolist(),
                                                       det.star_id[ident].tolist(), det.x_px[ident].tolist(),
                                                       det.y_px[ident].tolist()))}
    out = [where.get(k, -1) for k in zip(table.frame.tolist(), table.camera.tolist(), table.star_id.tolist(),
                                         table.x_px.tolist(), table.y_px.tolist())]
    out = np.array(out, dtype=np.int64)
    if np.any(out < 0) or len(np.unique(out)) != len(out):
        return None
    return out


def rms_px(table: DetectionTable, camera: str | None = None) -> float:
    """RMS per axis (px) over the ``used`` (full-weight) stars, as results.json's ``residual_rms_px``."""
    m = table.status == "used"
    if camera is not None:
        m &= table.camera == camera
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean((table.ex_px[m] ** 2 + table.ey_px[m] ** 2) / 2)))


def per_frame_rms_px(table: DetectionTable, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame numbers, t_s, RMS per axis px) over the used stars of ``camera`` in each frame."""
    m = (table.status == "used") & (table.camera == camera)
    frames = np.unique(table.frame[m])
    t, rms = [], []
    for f in frames:
        mm = m & (table.frame == f)
        t.append(table.t_s[mm][0])
        rms.append(np.sqrt(np.mean((table.ex_px[mm] ** 2 + table.ey_px[mm] ** 2) / 2)))
    return frames, np.array(t, dtype=float), np.array(rms, dtype=float)
