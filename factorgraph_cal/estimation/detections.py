"""Per-star residuals of a calibration: the table that the report and the rerun recording read.

Recomputed from the session and the solved :class:`~factorgraph_cal.estimation.calibrate.Calibration`
with the measurement equation of factors.py (method.md §5), star by star:

    s_cam = R_vf_camᵀ R_enu_vfᵀ s_enu         (catalog star into the camera frame)
    o     = Exp([t, 0]) s_cam                  (the (frame, camera)'s estimated image motion t, rad)
    e     = m(x, y; p) − q(o; p)               (ideal-plane residual, px: what the solver minimized)
    (x_pred, y_pred) = direction_to_raster(o)  (where the catalog star is predicted on the raster, px)

Every identified detection of the session is a row, with a ``status``: ``used`` (full weight),
``outlier`` (down-weighted by the robust loss), ``beyond_zenith``, ``duplicate_id``,
``frame_excluded`` (its frame was not calibrated), ``camera_excluded``.  Rows whose frame and
camera were calibrated carry a residual even when excluded; the others have NaN there (so does the
predicted position of a star whose ideal point lies beyond the sensor diagonal, e.g. a misidentified one).

Written by ``fgcal calibrate`` as ``residuals.csv`` beside results.json, so ``fgcal report OUT``
works later without the session.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.io.session import duplicate_id_mask

RESIDUALS_FILE = "residuals.csv"


class OutputError(ValueError):
    """A file of a calibration output directory is not what fgcal wrote (the message names it)."""


STATUSES = ("used", "outlier", "beyond_zenith", "duplicate_id", "frame_excluded", "camera_excluded")
COLUMNS = ("frame", "time_utc", "t_s", "camera", "star_id", "mag", "zenith_deg", "s_enu_x", "s_enu_y", "s_enu_z",
           "x_px", "y_px", "x_pred_px", "y_pred_px", "ex_px", "ey_px", "radius_px", "status")
_FLOAT_COLUMNS = ("t_s", "mag", "zenith_deg", "s_enu_x", "s_enu_y", "s_enu_z", "x_px", "y_px", "x_pred_px",
                  "y_pred_px", "ex_px", "ey_px", "radius_px")


@dataclass
class ResidualTable:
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
    status: np.ndarray  # str, one of STATUSES

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, mask) -> "ResidualTable":
        return ResidualTable(**{c: getattr(self, c)[mask] for c in COLUMNS})

    @property
    def s_enu(self) -> np.ndarray:
        return np.stack([self.s_enu_x, self.s_enu_y, self.s_enu_z], axis=-1)

    @property
    def norm_px(self) -> np.ndarray:
        return np.hypot(self.ex_px, self.ey_px)

    def to_csv(self) -> str:
        buf = io.StringIO(newline="")
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        cols = [getattr(self, c) for c in COLUMNS]
        for row in zip(*cols):
            w.writerow([_cell(name, v) for name, v in zip(COLUMNS, row)])
        return buf.getvalue()


def _cell(name: str, v) -> str:
    if name in _FLOAT_COLUMNS:
        return "" if not np.isfinite(v) else repr(float(v))
    return str(v)


def read_residuals(path) -> ResidualTable:
    """Read ``residuals.csv``; a missing file is FileNotFoundError, a malformed one OutputError, both naming
    the file and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; expected the per-star residuals that fgcal calibrate writes "
                                f"beside results.json (re-run fgcal calibrate)")
    from factorgraph_cal.io.tables import float_column, int_column, read_csv, str_column

    raw = read_csv(path, str(path), lambda where, message: OutputError(f"{path}: {where + ': ' if where else ''}"
                                                                      f"{message} (re-run fgcal calibrate)"))
    if tuple(raw.columns) != COLUMNS:
        raise OutputError(f"{path}: expected the header {','.join(COLUMNS)}, got {','.join(raw.columns)[:200]!r}")
    data = {}
    for name in COLUMNS:
        if name == "frame":
            data[name] = int_column(raw, name)
        elif name in _FLOAT_COLUMNS:
            data[name] = float_column(raw, name, allow_empty=True)
        else:
            data[name] = np.array(str_column(raw, name), dtype=str)
    bad = set(data["status"].tolist()) - set(STATUSES)
    if bad:
        raise OutputError(f"{path}: column 'status': unknown values {sorted(bad)} (expected {', '.join(STATUSES)})")
    from factorgraph_cal.io.tables import parse_utc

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
    return ResidualTable(**data)


def _utc_seconds(canonical: str) -> float:
    from factorgraph_cal.io.tables import parse_utc

    _, (days, ns) = parse_utc(canonical)
    return days * 86400.0 + ns * 1e-9


def residual_table(session, cal) -> ResidualTable:
    """Recompute every identified detection's residual from ``session`` and the solved ``cal``."""
    from factorgraph_cal.sky import astrometry as am
    from factorgraph_cal.estimation import graph as gr

    det = session.detections
    o = cal.options
    directions = am.session_star_directions(session, o.model, cal.zenith_limit_deg, refraction=o.refraction)
    rows = directions.detection_index
    n = len(rows)
    cat = session.catalog()
    frame = det.frame[rows].astype(np.int64)
    camera = det.camera[rows].astype(str)
    star_id = det.star_id[rows].astype(str)
    mag = cat.mag[cat.index_of(star_id)] if n else np.zeros(0)
    times = list(session.frames.time_utc)
    secs = np.array([_utc_seconds(t) for t in times])
    t0 = secs.min() if len(secs) else 0.0
    time_utc = np.array([times[i] for i in directions.frame_index], dtype=str) if n else np.zeros(0, dtype=str)
    t_s = secs[directions.frame_index] - t0 if n else np.zeros(0)

    cams = {c.id: (i, c) for i, c in enumerate(cal.cameras)}
    frames = {f: (k, R) for k, (f, R, _) in enumerate(cal.frames)}
    I = len(cal.cameras)
    outliers = set(map(tuple, cal.outliers))
    status = np.full(n, "used", dtype=object)
    # the same id twice in one (frame, camera) within the zenith limit: calibrate excludes both
    dup = duplicate_id_mask(frame, camera, star_id, ~directions.beyond_limit)
    x_pred, y_pred = np.full(n, np.nan), np.full(n, np.nan)
    ex, ey, radius = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    values = cal.values
    groups: dict = {}
    for k in range(n):
        groups.setdefault((int(frame[k]), camera[k]), []).append(k)
    for (f, cid), ks in groups.items():
        ks = np.array(ks)
        if cid not in cams or f not in frames:
            continue
        i, c = cams[cid]
        nf, R_enu_vf = frames[f]
        model = c.camera_model
        s_cam = directions.s_enu[ks] @ R_enu_vf @ c.R_vf_cam  # rows: R_vf_camᵀ R_enu_vfᵀ s_enu
        key = gr.T(nf * I + i)
        if values is not None and cal.image_motion_sigma_arcsec is not None and values.exists(key):
            t = values.atVector(key)
            s_cam = s_cam + np.cross(np.array([t[0], t[1], 0.0]), s_cam)  # Exp([t, 0]) s to first order
        x, y = det.x_px[rows[ks]], det.y_px[rows[ks]]
        e = cm.residual_px(x, y, s_cam, model)
        ex[ks], ey[ks] = e[:, 0], e[:, 1]
        # the predicted position only where the ideal point is near the sensor: a misidentified star's
        # direction may lie far outside, where the distortion polynomial need not be invertible
        q = cm.project_ideal_px(s_cam, model)
        near = np.linalg.norm(q, axis=1) <= np.hypot(c.width_px, c.height_px)
        if near.any():
            pred = cm.direction_to_raster(s_cam[near], model)
            x_pred[ks[near]], y_pred[ks[near]] = pred[:, 0], pred[:, 1]
        radius[ks] = np.hypot(x - model.x0_px, y - model.y0_px)
    for k in range(n):
        key = (int(frame[k]), camera[k], star_id[k])
        if directions.beyond_limit[k]:
            status[k] = "beyond_zenith"
        elif dup[k]:
            status[k] = "duplicate_id"
        elif camera[k] not in cams:
            status[k] = "camera_excluded"
        elif int(frame[k]) not in frames:
            status[k] = "frame_excluded"
        elif key in outliers:
            status[k] = "outlier"
    order = np.lexsort((star_id, camera, frame))
    s_enu = directions.s_enu.astype(float)
    table = ResidualTable(frame, time_utc, t_s, camera, star_id, np.asarray(mag, dtype=float),
                          directions.zenith_deg.astype(float), s_enu[:, 0], s_enu[:, 1], s_enu[:, 2],
                          det.x_px[rows].astype(float), det.y_px[rows].astype(float), x_pred, y_pred, ex, ey, radius,
                          status.astype(str))
    return table.select(order)


def rms_px(table: ResidualTable, camera: str | None = None) -> float:
    """RMS per axis (px) over the ``used`` (full-weight) stars, as results.json's ``residual_rms_px``."""
    m = table.status == "used"
    if camera is not None:
        m &= table.camera == camera
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean((table.ex_px[m] ** 2 + table.ey_px[m] ** 2) / 2)))


def per_frame_rms_px(table: ResidualTable, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame numbers, t_s, RMS per axis px) over the used stars of ``camera`` in each frame."""
    m = (table.status == "used") & (table.camera == camera)
    frames = np.unique(table.frame[m])
    t, rms = [], []
    for f in frames:
        mm = m & (table.frame == f)
        t.append(table.t_s[mm][0])
        rms.append(np.sqrt(np.mean((table.ex_px[mm] ** 2 + table.ey_px[mm] ** 2) / 2)))
    return frames, np.array(t, dtype=float), np.array(rms, dtype=float)
