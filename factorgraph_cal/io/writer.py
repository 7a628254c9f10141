"""Writing a session in the format, atomically (io.outputs.OutputDir); write → read → write is
byte-identical."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
import tomlkit

from factorgraph_cal.io.atomic import copy_file
from factorgraph_cal.io.images import _write_fits
from factorgraph_cal.io.model import _CAMERA_ID, _IMU_COLUMNS, _STAR_COLUMNS, SESSION_FORMAT, Session, Truth
from factorgraph_cal.io.outputs import OutputDir
from factorgraph_cal.io.tables import (
    SessionError,
    format_float,
    write_csv,
    write_parquet,
)

# ============================================================================ writing


def _manifest_dict(s: Session) -> dict:
    doc: dict = {"format": SESSION_FORMAT, "name": s.name,
                 "site": {"latitude_deg": float(s.site.latitude_deg), "longitude_deg": float(s.site.longitude_deg),
                          "height_m": float(s.site.height_m)}}
    weather = {k: float(v) for k, v in vars(s.weather).items() if v is not None}
    if weather:
        doc["weather"] = weather
    if s.earth_orientation is not None:
        doc["earth_orientation"] = {k: float(v) for k, v in vars(s.earth_orientation).items()}
    cams = []
    for c in s.cameras:
        d = {"id": c.id}
        if c.reference:
            d["reference"] = True
        d.update({
            "width_px": int(c.width_px), "height_px": int(c.height_px), "pixel_size_um": float(c.pixel_size_um),
            "focal_length_mm": float(c.focal_length_mm), "focal_length_sigma_mm": float(c.focal_length_sigma_mm),
            "principal_point_px": [float(v) for v in c.principal_point_px],
            "principal_point_sigma_px": [float(v) for v in c.principal_point_sigma_px],
            "radial_distortion": [float(v) for v in c.radial_distortion],
            "radial_distortion_sigma": [float(v) for v in c.radial_distortion_sigma],
        })
        d.update(_nominal_entry(c.nominal))
        d["nominal_sigma_deg"] = float(c.nominal_sigma_deg)
        if c.centroid_sigma_px is not None:
            d["centroid_sigma_px"] = float(c.centroid_sigma_px)
        if c.time_offset_s != 0:  # the default 0 is left out: the sessions before issue 25 stay byte for byte
            d["time_offset_s"] = float(c.time_offset_s)
        if c.time_offset_sigma_s is not None:
            d["time_offset_sigma_s"] = float(c.time_offset_sigma_s)
        cams.append(d)
    doc["camera"] = cams
    config = getattr(s.imu, "config", None) if s.imu is not None else None
    if config is not None:
        doc["imu"] = _imu_manifest(config)
    return doc


def _nominal_entry(nominal) -> dict:
    """A nominal orientation in the form it was written: ``ypr_deg``, ``quaternion_wxyz`` or ``rotation``."""
    if nominal.form == "rotation":
        return {"rotation": [[float(v) for v in row] for row in nominal.values]}
    return {nominal.form: [float(v) for v in nominal.values]}


def _imu_manifest(c) -> dict:
    """session.toml ``[imu]`` from an ``ImuConfig``, keys in the specification's order; an optional key
    that is ``None`` (not given) is left out."""
    d = {"rate_hz": float(c.rate_hz), **_nominal_entry(c.nominal), "nominal_sigma_deg": float(c.nominal_sigma_deg)}
    for key in ("gyro_noise_rad_s_sqrt_hz", "gyro_bias_sigma_rad_s", "gyro_bias_instability_rad_s",
                "gyro_scale_sigma_ppm", "accel_noise_m_s2_sqrt_hz", "accel_bias_sigma_m_s2", "time_offset_s",
                "time_offset_sigma_s"):
        if (v := getattr(c, key)) is not None:
            d[key] = float(v)
    return d


def _truth_dict(t: Truth) -> dict:
    doc = dict(t.extra)
    if t.cameras:
        cams = []
        for c in t.cameras:
            d = {"id": c.id, "rotation": [[float(v) for v in row] for row in c.rotation]}
            if c.focal_length_mm is not None:
                d["focal_length_mm"] = float(c.focal_length_mm)
            if c.principal_point_px is not None:
                d["principal_point_px"] = [float(v) for v in c.principal_point_px]
            if c.radial_distortion is not None:
                d["radial_distortion"] = [float(v) for v in c.radial_distortion]
            cams.append(d)
        doc["camera"] = cams
    if t.frames:
        doc["frame"] = [{"frame": int(f.frame), "rotation": [[float(v) for v in row] for row in f.rotation]}
                        for f in t.frames]
    return doc


def _table_columns(s: Session) -> dict[str, dict[str, tuple[list, list]]]:
    """Per table: column → (text cells for CSV, typed values for Parquet)."""
    ints = lambda a: ([str(int(v)) for v in a], [int(v) for v in a])  # noqa: E731
    floats = lambda a: ([format_float(v) for v in a], [None if v != v else float(v) for v in a])  # noqa: E731
    strs = lambda a: ([str(v) for v in a], [str(v) if str(v) else None for v in a])  # noqa: E731

    def columns(table, spec):  # the attributes of the columns' names, in order; an absent (None) one left out
        return {name: cells(v) for name, cells in spec if (v := getattr(table, name)) is not None}

    out = {"frames": columns(s.frames, [("frame", ints), ("time_utc", strs), ("exposure_s", floats),
                                        ("position", ints), ("temperature_c", floats)])}
    if s.temperatures is not None:
        out["temperatures"] = columns(s.temperatures, [("frame", ints), ("camera", strs), ("temperature_c", floats)])
    if s.detections is not None:
        out["detections"] = columns(s.detections, [("frame", ints), ("camera", strs), ("x_px", floats),
                                                   ("y_px", floats), ("flux", floats), ("star_id", strs)])
    if s.stars is not None:
        out["stars"] = columns(s.stars, [("star_id", strs), *((c, floats) for c in _STAR_COLUMNS)])
    if s.imu is not None:
        m = s.imu
        cols = {"time_utc": strs(m.time_utc)}
        for j, c in enumerate(_IMU_COLUMNS[:3]):
            cols[c] = floats(m.gyro_rad_s[:, j])
        for j, c in enumerate(_IMU_COLUMNS[3:]):
            cols[c] = floats(m.acc_m_s2[:, j])
        out["imu"] = cols
    return out


def write_session(session: Session, out_dir, *, overwrite: bool = False, table_format: str = "csv",
                  image_arrays: Mapping[tuple[str, int], np.ndarray] | None = None, say=None) -> Path:
    """Write ``session`` to ``out_dir`` in the session format, atomically (outputs.OutputDir).

    A failure leaves nothing half-written. An existing non-empty ``out_dir`` is an error unless
    ``overwrite`` and it is an earlier fgcal session output (then only its files are replaced).
    """
    out = Path(out_dir)
    if session.path is not None and out.exists() and out.resolve() == Path(session.path).resolve():
        raise ValueError(f"{out}: is the session's own directory; a session is never written over its input")
    if not overwrite and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: already exists; refusing to overwrite it (choose another output)")
    with OutputDir(out, "session", say=say) as od:
        write_session_files(session, od, table_format=table_format, image_arrays=image_arrays)
        od.commit()
    return out


def write_session_files(session: Session, od, *, table_format: str = "csv",
                        image_arrays: Mapping[tuple[str, int], np.ndarray] | None = None) -> None:
    """Stage the files of ``session`` in ``od`` (an outputs.OutputDir); the caller commits.

    Images: ``session.images`` (paths) are copied; ``image_arrays`` (2-D uint8/uint16 arrays) are
    written as FITS, named canonically ``images/<camera>/<frame:06d>.<ext>`` (camera ids checked
    against the format's ``[A-Za-z0-9_-]+`` before any path is made from them).
    """
    if table_format not in ("csv", "parquet"):
        raise ValueError(f"table_format: expected 'csv' or 'parquet', got {table_format!r}")
    keys = set(session.images) | set(image_arrays or {})
    for cam, frame in sorted(keys, key=str):
        if not (isinstance(cam, str) and _CAMERA_ID.fullmatch(cam)):
            raise SessionError(od.path, "", f"camera id {cam!r}: expected [A-Za-z0-9_-]+ (it names images/<id>/)")
        if not (isinstance(frame, (int, np.integer)) and 0 <= int(frame) < 10 ** 12):
            raise SessionError(od.path, "", f"image frame {frame!r}: expected a frame number 0 … 10¹² − 1")
    od.write("session.toml", tomlkit.dumps(_manifest_dict(session)).encode("utf-8"))
    for stem, cols in _table_columns(session).items():
        if table_format == "csv":
            write_csv(od.file(f"{stem}.csv"), {k: v[0] for k, v in cols.items()})
        else:
            write_parquet(od.file(f"{stem}.parquet"), {k: v[1] for k, v in cols.items()})
    if session.truth is not None:
        od.write("truth.toml", tomlkit.dumps(_truth_dict(session.truth)).encode("utf-8"))
    for (cam, frame), src in sorted(session.images.items()):
        copy_file(src, od.file(f"images/{cam}/{int(frame):06d}{Path(src).suffix.lower()}"))
    for (cam, frame), arr in sorted((image_arrays or {}).items()):
        _write_fits(od.file(f"images/{cam}/{int(frame):06d}.fits"), arr)


