"""Reading recorded sessions (session-format.md, ``factorgraph-cal-session/1``).

:func:`read_session` turns a session directory into immutable typed objects
(:mod:`factorgraph_cal.io.model`) or raises :class:`SessionError`, whose message names the
file, the row or key, and what was expected.  Unknown keys and columns give a
:class:`SessionWarning` and are ignored.  :func:`write_session` (io.writer) writes the same
format atomically; write → read → write is byte-identical.
"""

from __future__ import annotations

import math
import warnings
from collections import Counter
from pathlib import Path
from types import MappingProxyType

import numpy as np

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io import columnar
from factorgraph_cal.io.images import check_image_size, decode_image, image_header, mono_image, read_image
from factorgraph_cal.io.imu import frames_outside_error, parse_imu_config, read_imu
from factorgraph_cal.io.model import (
    _CAMERA_ID,
    IMAGE_EXTENSIONS,
    SESSION_FORMAT,
    Camera,
    Detections,
    EarthOrientation,
    Frames,
    Imu,
    ImuConfig,
    NominalOrientation,
    Session,
    Site,
    StarTable,
    Temperatures,
    Truth,
    TruthCamera,
    TruthFrame,
    Weather,
    duplicate_id_mask,
)
from factorgraph_cal.io.tables import (
    RawTable,
    SessionError,
    SessionWarning,
    brief,
    float_column,
    session_fail,
    int_column,
    load_toml,
    read_csv,
    read_parquet,
    require_columns,
    str_column,
    time_column,
)
from factorgraph_cal.io.writer import write_session, write_session_files
from factorgraph_cal.sky.catalog import Catalog, canonical_star_id, load_hipparcos

__all__ = [
    "SESSION_FORMAT", "SessionError", "SessionWarning", "Site", "Weather", "EarthOrientation",
    "NominalOrientation", "Camera", "Frames", "Temperatures", "Detections", "StarTable", "Imu", "ImuConfig", "TruthCamera",
    "TruthFrame", "Truth", "Session", "read_session", "write_session", "read_image", "image_header",
    "check_image_size", "decode_image", "mono_image", "write_session_files", "duplicate_id_mask", "IMAGE_EXTENSIONS",
]

_ORIENTATION_KEYS = ("ypr_deg", "quaternion_wxyz", "rotation")
_ROTATION_TOL = 1e-6  # max |RᵀR − I| accepted for a written rotation (≈ 0.2″)

# physically plausible camera values (session.toml); beyond them the solvers lose their numbers
PIXEL_SIZE_UM = (0.1, 100.0)  # pixel pitches of real sensors are 1 … 30 µm
FOCAL_LENGTH_MM = (0.1, 100_000.0)
MAX_DISTORTION = 1e6  # |k1|, |k2| and their sigmas (ρ = tan of the field angle, < 6 at 80°)
MAX_CENTROID_SIGMA_PX = 100.0
# stars.csv: beyond the extremes of Hipparcos 2 (parallax −258 … 797 mas, |μ| ≤ 10 328 mas/yr, Hp −1.1 … 14.6)
PARALLAX_MAS = (-1000.0, 1000.0)  # Proxima Centauri: 768 mas
MAX_PROPER_MOTION_MAS_PER_YR = 20_000.0  # Barnard's star: 10 400 mas/yr
MAX_RADIAL_VELOCITY_KM_S = 3_000.0  # the fastest hypervelocity stars: ~1 700 km/s
MAGNITUDE = (-5.0, 30.0)
MAX_STAR_ID_CHARS = 64  # "HIP 120404", "Gaia DR3 5853498713190525696", "TYC 4733-1210-1"
# the rig's temperature (frames.csv temperature_c, temperatures.csv): beyond any night a camera survives
TEMPERATURE_C = (-100.0, 100.0)
MAX_TIME_OFFSET_S = 1.0  # [[camera]] time_offset_s: a time tag's offset is milliseconds, never seconds


# ============================================================================ session.toml


class _Toml:
    """Typed access to a parsed TOML table with error messages that name the key."""

    def __init__(self, file: str, table: dict, prefix: str, warn):
        self.file, self.table, self.prefix, self.warn = file, table, prefix, warn
        self.used: set[str] = set()

    def _where(self, key: str) -> str:
        return f"key '{self.prefix}{key}'"

    def error(self, key: str, message: str) -> SessionError:
        return SessionError(self.file, self._where(key), message)

    def has(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str, required: bool = True):
        self.used.add(key)
        if key not in self.table:
            if required:
                raise SessionError(self.file, self._where(key), "required key is missing")
            return None
        return self.table[key]

    def number(self, key, *, required=True, lo=None, hi=None, lo_open=False, unit="", what=None):
        v = self.get(key, required)
        if v is None:
            return None
        return _check_number(self, key, v, lo, hi, lo_open, unit, what)

    def plausible(self, key, bounds, unit, what):
        """A number > 0 (the format's rule), then within the physically plausible ``bounds = (lo, hi)``."""
        v = self.number(key, lo=0, lo_open=True, unit=unit, what=what)
        lo, hi = bounds
        if not lo <= v <= hi:
            raise self.error(key, f"expected {what} of {lo:g} … {hi:g} {unit}, got {v:g}")
        return v

    def integer(self, key, *, lo=1, hi=10**6):
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, f"expected an integer, got {v!r}")
        if not lo <= v <= hi:
            raise self.error(key, f"expected an integer in [{lo}, {hi}], got {v}")
        return v

    def vector(self, key, n, *, required=True, lo=None, hi=None, unit=""):
        v = self.get(key, required)
        if v is None:
            return None
        if not isinstance(v, list) or len(v) != n:
            raise self.error(key, f"expected an array of {n} numbers{unit and ' (' + unit + ')'}, got {v!r}")
        return tuple(_check_number(self, key, x, lo, hi, False, unit, None) for x in v)

    def _typed(self, key, required, kind, what):
        v = self.get(key, required)
        if v is not None and not isinstance(v, kind):
            raise self.error(key, f"expected {what}, got {v!r}")
        return v

    def string(self, key, required=True):
        return self._typed(key, required, str, "a string")

    def table_of(self, key, required=True):
        return self._typed(key, required, dict, f"a table [{self.prefix}{key}]")

    def warn_unknown(self):
        for k in self.table:
            if k not in self.used:
                self.warn(f"{self.file}: unknown key '{self.prefix}{k}' ignored")


def _check_number(t: _Toml, key, v, lo, hi, lo_open, unit, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise t.error(key, f"expected a number{unit and ' in ' + unit}, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise t.error(key, f"expected a finite number, got {v!r}")
    bad = (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi)
    if bad:
        lo_txt = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
        hi_txt = "" if hi is None else f"<= {hi:g}"
        rng = " and ".join(x for x in (lo_txt, hi_txt) if x)
        raise t.error(key, f"expected {what or 'a number'} {rng}{unit and ' ' + unit}, got {v:g}")
    return v


def _matrix3(t: _Toml, key, v) -> tuple:
    if not (isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) and len(r) == 3 for r in v)):
        raise t.error(key, f"expected a 3×3 rotation matrix [[…],[…],[…]] (row-major), got {v!r}")
    rows = tuple(tuple(_check_number(t, key, x, None, None, False, "", None) for x in r) for r in v)
    R = np.array(rows)
    err = rotations.orthonormality_error(R)
    if err > _ROTATION_TOL or np.linalg.det(R) <= 0:
        raise t.error(key, f"expected a proper rotation matrix (RᵀR = I within {_ROTATION_TOL:g}, det = +1), "
                           f"got max |RᵀR − I| = {err:.3g}, det = {np.linalg.det(R):.6g}")
    return rows


def _parse_camera(file, i, raw, warn) -> Camera:
    if not isinstance(raw, dict):
        raise SessionError(file, f"[[camera]] #{i + 1}", f"expected a table, got {raw!r}")
    cid = raw.get("id")
    label = f"[[camera]] #{i + 1}" + (f" ('{cid}')" if isinstance(cid, str) else "")
    t = _Toml(file, raw, "", warn)
    t._where = lambda key: f"{label} key '{key}'"  # type: ignore[method-assign]
    cid = t.string("id")
    if not _CAMERA_ID.fullmatch(cid):
        raise t.error("id", f"expected an id of letters, digits, '_' and '-' only, got {cid!r}")
    reference = t.get("reference", required=False)
    if reference is not None and not isinstance(reference, bool):
        raise t.error("reference", f"expected true or false, got {reference!r}")
    w = t.integer("width_px", lo=1, hi=100_000)
    h = t.integer("height_px", lo=1, hi=100_000)
    a_um = t.plausible("pixel_size_um", PIXEL_SIZE_UM, "µm", "a pixel size")
    F = t.plausible("focal_length_mm", FOCAL_LENGTH_MM, "mm", "a focal length")
    F_sig = t.number("focal_length_sigma_mm", lo=0, hi=F, unit="mm", what="a sigma (at most the focal length)")
    pp = t.vector("principal_point_px", 2, unit="px")
    if not (-0.5 <= pp[0] <= w - 0.5 and -0.5 <= pp[1] <= h - 0.5):
        raise t.error("principal_point_px", f"expected a point on the {w}×{h} sensor "
                                            f"(x in [-0.5, {w - 0.5}], y in [-0.5, {h - 0.5}]), got {list(pp)}")
    pp_sig = t.vector("principal_point_sigma_px", 2, lo=0, hi=max(w, h), unit="px")
    k = t.vector("radial_distortion", 2, lo=-MAX_DISTORTION, hi=MAX_DISTORTION)
    k_sig = t.vector("radial_distortion_sigma", 2, lo=0, hi=MAX_DISTORTION)
    nominal = _nominal_orientation(t, label, "R_vf_cam")
    sigma_deg = t.number("nominal_sigma_deg", lo=0, hi=180, lo_open=True, unit="deg", what="a sigma")
    c_sig = t.number("centroid_sigma_px", required=False, lo=0, hi=MAX_CENTROID_SIGMA_PX, lo_open=True, unit="px",
                     what="a sigma")
    bad = cm.sensor_problem(cm.Intrinsics(F, pp[0], pp[1], k[0], k[1], a_um * 1e-3), w, h)
    if bad:
        raise SessionError(file, label, f"focal_length_mm, pixel_size_um and radial_distortion: {bad}; expected "
                                        "intrinsics that map the sensor one to one")
    dt = t.number("time_offset_s", required=False, unit="s")
    if dt is not None and abs(dt) > MAX_TIME_OFFSET_S:
        raise t.error("time_offset_s", f"time_offset_s = {dt:g} is beyond ±{MAX_TIME_OFFSET_S:g} s; expected the "
                                       "prior of the camera's mid-exposure minus the frame's time in s, within "
                                       f"±{MAX_TIME_OFFSET_S:g} s (a time tag's offset is milliseconds)")
    dt_sig = t.number("time_offset_sigma_s", required=False, lo=0, hi=MAX_TIME_OFFSET_S, lo_open=True, unit="s",
                      what="a sigma of the time offset")
    t.warn_unknown()
    return Camera(cid, w, h, a_um, F, F_sig, pp, pp_sig, k, k_sig, nominal, sigma_deg, c_sig, bool(reference),
                  0.0 if dt is None else dt, dt_sig)


def _nominal_orientation(t: _Toml, label: str, what: str) -> NominalOrientation:
    """Exactly one of ypr_deg, quaternion_wxyz, rotation: the nominal rotation ``what``."""
    present = [key for key in _ORIENTATION_KEYS if t.has(key)]
    if len(present) != 1:
        raise SessionError(t.file, label, "expected exactly one of ypr_deg, quaternion_wxyz, rotation "
                                          f"(the nominal {what}), got {present or 'none'}")
    form = present[0]
    if form == "ypr_deg":
        values = t.vector("ypr_deg", 3, unit="deg")
    elif form == "quaternion_wxyz":
        values = t.vector("quaternion_wxyz", 4)
        norm = math.sqrt(sum(q * q for q in values))
        if abs(norm - 1.0) > _ROTATION_TOL:
            raise t.error("quaternion_wxyz", f"expected a unit quaternion (norm 1 within {_ROTATION_TOL:g}), "
                                             f"got norm {norm:.9g}")
    else:
        values = _matrix3(t, "rotation", t.get("rotation"))
    return NominalOrientation(form, values)


def _read_toml(path: Path, label: str) -> dict:
    return load_toml(path, label)


def _parse_manifest(path: Path, label: str, default_name: str, warn):
    doc = _read_toml(path, label)
    top = _Toml(label, doc, "", warn)
    fmt = top.get("format")
    if fmt != SESSION_FORMAT:
        raise top.error("format", f"expected exactly {SESSION_FORMAT!r}, got {fmt!r}")
    name = top.string("name", required=False)
    name = default_name if name is None else name

    site_t = _Toml(label, top.table_of("site"), "site.", warn)
    site = Site(
        site_t.number("latitude_deg", lo=-90, hi=90, unit="deg", what="a geodetic latitude"),
        site_t.number("longitude_deg", lo=-180, hi=360, unit="deg", what="a longitude"),
        site_t.number("height_m", lo=-500, hi=50_000, unit="m", what="a height above the ellipsoid"),
    )
    site_t.warn_unknown()

    weather = Weather()
    wt = top.table_of("weather", required=False)
    if wt is not None:
        w = _Toml(label, wt, "weather.", warn)
        weather = Weather(
            w.number("pressure_hpa", required=False, lo=0, hi=1200, lo_open=True, unit="hPa", what="a pressure"),
            w.number("temperature_c", required=False, lo=-90, hi=60, unit="°C", what="a temperature"),
            w.number("relative_humidity", required=False, lo=0, hi=1, what="a relative humidity (fraction)"),
            w.number("wavelength_um", required=False, lo=0.2, hi=3.0, unit="µm", what="an optical wavelength"),
        )
        w.warn_unknown()

    eop = None
    et = top.table_of("earth_orientation", required=False)
    if et is not None:
        e = _Toml(label, et, "earth_orientation.", warn)
        eop = EarthOrientation(
            e.number("dut1_s", lo=-1, hi=1, unit="s", what="UT1 − UTC"),
            e.number("xp_arcsec", lo=-2, hi=2, unit="arcsec", what="a polar motion coordinate"),
            e.number("yp_arcsec", lo=-2, hi=2, unit="arcsec", what="a polar motion coordinate"),
        )
        e.warn_unknown()

    imu_config = None
    it = top.table_of("imu", required=False)
    if it is not None:
        t_imu = _Toml(label, it, "imu.", warn)
        imu_config = parse_imu_config(t_imu, _nominal_orientation(t_imu, "[imu]", "R_vf_mf"))

    cams_raw = top.get("camera")
    if not isinstance(cams_raw, list) or not cams_raw:
        raise top.error("camera", f"expected one or more [[camera]] tables, got {cams_raw!r}")
    cameras = tuple(_parse_camera(label, i, c, warn) for i, c in enumerate(cams_raw))
    seen: dict[str, int] = {}
    for i, c in enumerate(cameras):
        if c.id in seen:
            raise SessionError(label, f"[[camera]] #{i + 1} key 'id'",
                               f"camera id '{c.id}' is already used by [[camera]] #{seen[c.id] + 1}")
        seen[c.id] = i
    refs = [c.id for c in cameras if c.reference]
    if len(refs) > 1:
        raise SessionError(label, "key 'reference'", f"expected at most one camera with reference = true, "
                                                     f"got {', '.join(refs)}")
    top.warn_unknown()
    return name, site, weather, eop, cameras, imu_config


# ============================================================================ tables


def _find_table(root: Path, stem: str, required: bool) -> tuple[Path, str] | None:
    csv_p, pq_p = root / f"{stem}.csv", root / f"{stem}.parquet"
    if csv_p.exists() and pq_p.exists():
        raise SessionError(root / stem, "", f"both {stem}.csv and {stem}.parquet exist; expected one of them")
    for p in (csv_p, pq_p):
        if p.exists():
            if not p.is_file():
                raise SessionError(p, "", "expected a file")
            return p, "csv" if p.suffix == ".csv" else "parquet"
    if required:
        raise SessionError(csv_p, "", f"required table is missing (expected {stem}.csv or {stem}.parquet)")
    return None


def _load_table(root: Path, stem: str, required: bool) -> RawTable | None:
    found = _find_table(root, stem, required)
    if found is None:
        return None
    path, kind = found
    return read_csv(path, str(path)) if kind == "csv" else read_parquet(path, str(path))


def _temperature_cells(t: RawTable, name: str = "temperature_c") -> np.ndarray:
    """A temperature column: °C within TEMPERATURE_C, an empty or NaN cell read as NaN (interpolated or
    filled, session-format.md), but not every cell of the table."""
    lo, hi = TEMPERATURE_C
    v = float_column(t, name, what=f"a temperature in °C within {lo:g} … {hi:g} (or an empty cell)",
                     allow_empty=True, nan_is_empty=True, check=lambda x: lo <= x <= hi)
    if not np.isfinite(v).any():
        raise (t.fail or session_fail(t.label))(
            f"column '{name}'", "expected at least one temperature in °C, but "
                               f"{'the table has no rows' if not len(v) else 'every cell is empty or NaN'} (leave the "
                               f"{'file' if 'camera' in t.columns else 'column'} out when no temperature was recorded)")
    return v


def _parse_frames(t: RawTable, warn) -> Frames:
    require_columns(t, ("frame", "time_utc"), ("exposure_s", "position", "temperature_c"), warn)
    frame = int_column(t, "frame", minimum=0)
    first: dict[int, int] = {}
    for i, f in enumerate(frame.tolist()):
        if f in first:
            raise t.error(i, "frame", f"duplicate frame {f}: already at {t.where(first[f])}")
        first[f] = i
    times = time_column(t, "time_utc", unique=True)
    exposure = None
    if "exposure_s" in t.columns:
        exposure = float_column(t, "exposure_s", what="a positive exposure in s", allow_empty=True,
                                check=lambda x: x > 0)
    position = int_column(t, "position", minimum=0) if "position" in t.columns else None
    temperature = _temperature_cells(t) if "temperature_c" in t.columns else None
    return Frames(frame, times, exposure, position, temperature)


def _frame_and_camera_columns(t: RawTable, cameras: tuple[Camera, ...], frames: Frames):
    """A table's ``frame`` and ``camera`` columns, every frame one of frames.csv's and every camera one of
    session.toml's (else the row is named)."""
    frame = int_column(t, "frame")
    known_frames = set(frames.frame.tolist())
    for i, f in enumerate(frame.tolist()):
        if f not in known_frames:
            raise t.error(i, "frame", f"frame {f} is not in frames.csv")
    cam = str_column(t, "camera")
    ids = [c.id for c in cameras]
    for i, c in enumerate(cam):
        if c not in ids:
            raise t.error(i, "camera", f"camera '{c}' is not defined in session.toml (cameras: {', '.join(ids)})")
    return frame, cam


def _parse_temperatures(t: RawTable, cameras: tuple[Camera, ...], frames: Frames, warn) -> Temperatures:
    """temperatures.csv: (frame, camera) of the session, each at most once, °C within TEMPERATURE_C."""
    require_columns(t, ("frame", "camera", "temperature_c"), (), warn)
    frame, cam = _frame_and_camera_columns(t, cameras, frames)
    first: dict[tuple[int, str], int] = {}
    for i, key in enumerate(zip(frame.tolist(), cam)):
        if key in first:
            raise t.error(i, "camera", f"frame {key[0]} camera {key[1]} is listed twice: already at "
                                       f"{t.where(first[key])}; expected each (frame, camera) at most once")
        first[key] = i
    return Temperatures(frame, np.array(cam, dtype=str), _temperature_cells(t))


def _check_every_camera_has_a_temperature(t: RawTable, cameras, frames: Frames, temps: Temperatures) -> None:
    """With temperatures.csv and no frames.csv column, every camera needs a temperature of its own."""
    if frames.temperature_c is not None:
        return
    given = {c for c, v in zip(temps.camera.tolist(), temps.temperature_c.tolist()) if v == v}
    missing = [c.id for c in cameras if c.id not in given]
    if missing:
        raise (t.fail or session_fail(t.label))(
            "column 'camera'", f"no temperature for camera(s) {', '.join(missing)}, and frames.csv has no "
                               "temperature_c column; expected at least one row with a temperature for every "
                               "camera (or frames.csv's temperature_c for the cameras it does not list)")


def _parse_detections(t: RawTable, cameras: tuple[Camera, ...], frames: Frames, catalog_ids, warn) -> Detections:
    require_columns(t, ("frame", "camera", "x_px", "y_px"), ("flux", "star_id"), warn)
    frame, cam = _frame_and_camera_columns(t, cameras, frames)
    by_id = {c.id: c for c in cameras}
    x = float_column(t, "x_px", what="a finite raster coordinate in px")
    y = float_column(t, "y_px", what="a finite raster coordinate in px")
    width = np.array([by_id[c].width_px for c in cam], dtype=float)
    height = np.array([by_id[c].height_px for c in cam], dtype=float)
    for name, v, size, axis in (("x_px", x, width, "x"), ("y_px", y, height, "y")):
        off = np.flatnonzero((v < -0.5) | (v > size - 0.5))
        if off.size:
            i = int(off[0])
            raise t.error(i, name, f"expected a centroid on the sensor of {cam[i]} ({axis} in [-0.5, {size[i] - 0.5:g}]), "
                                   f"got {float(v[i])!r}")
    flux = float_column(t, "flux", what="a finite flux", allow_empty=True) if "flux" in t.columns else None
    star_id = None
    if "star_id" in t.columns:
        raw = _star_ids(t)
        canonical = {s: canonical_star_id(s) if s else "" for s in set(raw)}  # each distinct id once
        star_id = [canonical[s] for s in raw]
        unknown = {s for s in set(star_id) if s and s not in catalog_ids}
        if unknown:
            i = next(i for i, s in enumerate(star_id) if s in unknown)
            raise t.error(i, "star_id", f"star '{star_id[i]}' is in neither the bundled catalog nor stars.csv")
        counts = Counter((f, c, s) for f, c, s in zip(frame.tolist(), cam, star_id) if s)
        dups = [k for k, n in counts.items() if n > 1]
        if dups:
            f, c, s = dups[0]
            warn(f"{t.label}: {len(dups)} star id(s) appear twice in one (frame, camera), e.g. '{s}' in frame {f} "
                 f"camera {c}: a sure sign of a misidentification; the calibration excludes them")
    return Detections(frame, np.array(cam, dtype=str), x, y, flux,
                      None if star_id is None else np.array(star_id, dtype=str))


def _star_ids(t: RawTable) -> list[str]:
    ids = str_column(t, "star_id")
    long = [i for i, s in enumerate(ids) if len(s) > MAX_STAR_ID_CHARS]
    if long:
        i = long[0]
        raise t.error(i, "star_id", f"expected a star identifier of at most {MAX_STAR_ID_CHARS} characters, "
                                    f"got {brief(ids[i])}")
    return ids


def _parse_stars(t: RawTable, warn) -> StarTable:
    cols = ("star_id", "ra_deg", "dec_deg", "pmra_mas_per_yr", "pmdec_mas_per_yr", "parallax_mas",
            "epoch_jyear", "mag")
    require_columns(t, cols, ("radial_velocity_km_s",), warn)
    ids = [canonical_star_id(s) for s in _star_ids(t)]
    first: dict[str, int] = {}
    for i, s in enumerate(ids):
        if not s:
            raise t.error(i, "star_id", "expected an identifier, the cell is empty")
        if s in first:
            raise t.error(i, "star_id", f"star '{s}' is already defined at {t.where(first[s])}")
        first[s] = i
    rv = None
    v_max = MAX_RADIAL_VELOCITY_KM_S
    if "radial_velocity_km_s" in t.columns:
        rv = np.nan_to_num(float_column(t, "radial_velocity_km_s", allow_empty=True, check=lambda v: abs(v) <= v_max,
                                        what=f"a radial velocity in [-{v_max:g}, {v_max:g}] km/s"), nan=0.0)
    pm_max = MAX_PROPER_MOTION_MAS_PER_YR
    (plx_lo, plx_hi), (mag_lo, mag_hi) = PARALLAX_MAS, MAGNITUDE
    return StarTable(
        tuple(ids),
        float_column(t, "ra_deg", what="a right ascension in [0, 360] deg", check=lambda v: 0 <= v <= 360),
        float_column(t, "dec_deg", what="a declination in [-90, 90] deg", check=lambda v: -90 <= v <= 90),
        *(float_column(t, c, what=f"a proper motion in [-{pm_max:g}, {pm_max:g}] mas/yr",
                       check=lambda v: abs(v) <= pm_max) for c in ("pmra_mas_per_yr", "pmdec_mas_per_yr")),
        float_column(t, "parallax_mas", what=f"a parallax in [{plx_lo:g}, {plx_hi:g}] mas (0 if unknown)",
                     check=lambda v: plx_lo <= v <= plx_hi),
        float_column(t, "epoch_jyear", what="an epoch in Julian years, 1800..2200",
                     check=lambda v: 1800 <= v <= 2200),
        float_column(t, "mag", what=f"a magnitude in [{mag_lo:g}, {mag_hi:g}]",
                     check=lambda v: mag_lo <= v <= mag_hi),
        rv,
    )



def _parse_truth(path: Path, label: str, cameras, frames: Frames, warn) -> Truth:
    doc = _read_toml(path, label)
    cam_ids = {c.id for c in cameras}
    frame_ids = set(frames.frame.tolist())
    out_c, out_f = [], []
    extra = {k: v for k, v in doc.items() if k not in ("camera", "frame")}
    for key, sink in (("camera", out_c), ("frame", out_f)):
        items = doc.get(key, [])
        if not isinstance(items, list):
            raise SessionError(label, f"key '{key}'", f"expected [[{key}]] tables, got {items!r}")
        for i, raw in enumerate(items):
            if not isinstance(raw, dict):
                raise SessionError(label, f"[[{key}]] #{i + 1}", f"expected a table, got {raw!r}")
            t = _Toml(label, raw, "", warn)
            t._where = lambda k, i=i, key=key: f"[[{key}]] #{i + 1} key '{k}'"  # type: ignore[method-assign]
            rot = _matrix3(t, "rotation", t.get("rotation"))
            if key == "camera":
                cid = t.string("id")
                if cid not in cam_ids:
                    raise t.error("id", f"camera '{cid}' is not defined in session.toml")
                F = t.number("focal_length_mm", required=False, lo=0, lo_open=True, unit="mm")
                sink.append(TruthCamera(cid, rot, F, t.vector("principal_point_px", 2, required=False),
                                        t.vector("radial_distortion", 2, required=False)))
            else:
                f = t.get("frame")
                if isinstance(f, bool) or not isinstance(f, int) or f not in frame_ids:
                    raise t.error("frame", f"expected a frame number of frames.csv, got {f!r}")
                sink.append(TruthFrame(f, rot))
            t.warn_unknown()
    if "rig" in doc:
        _check_rig_truth(label, doc["rig"], cam_ids, len(frames), warn)
    return Truth(tuple(out_c), tuple(out_f), MappingProxyType(extra))


def _check_rig_truth(label: str, raw, cam_ids, n_frames: int, warn) -> None:
    """truth.toml ``[rig]`` (the simulator's): checked here, kept verbatim in ``Truth.extra``, read through
    ``Truth.rig()``."""
    if not isinstance(raw, dict):
        raise SessionError(label, "key 'rig'", f"expected a table [rig], got {brief(raw)}")
    t = _Toml(label, raw, "rig.", warn)
    t.number("reference_temperature_c", lo=TEMPERATURE_C[0], hi=TEMPERATURE_C[1], unit="°C", what="a temperature")
    temps = t.get("temperature_at_frames_c", required=False)
    if temps is not None:
        if not isinstance(temps, list) or len(temps) != n_frames:
            raise t.error("temperature_at_frames_c", f"expected an array of {n_frames} temperatures (one per frame "
                                                     f"of frames.csv), got {brief(temps)}")
        for x in temps:
            _check_number(t, "temperature_at_frames_c", x, TEMPERATURE_C[0], TEMPERATURE_C[1], False, "°C",
                          "a temperature")
    cams = t.get("camera", required=False)
    if cams is not None and not isinstance(cams, list):
        raise t.error("camera", f"expected [[rig.camera]] tables, got {brief(cams)}")
    for i, c in enumerate(cams or []):
        if not isinstance(c, dict):
            raise SessionError(label, f"[[rig.camera]] #{i + 1}", f"expected a table, got {brief(c)}")
        ct = _Toml(label, c, "", warn)
        ct._where = lambda k, i=i: f"[[rig.camera]] #{i + 1} key '{k}'"  # type: ignore[method-assign]
        cid = ct.string("id")
        if cid not in cam_ids:
            raise ct.error("id", f"camera '{cid}' is not defined in session.toml")
        ct.number("focal_length_ppm_per_k", required=False, lo=-1e6, hi=1e6, unit="ppm/K")
        ct.vector("rotation_rad_per_k", 3, required=False, lo=-1.0, hi=1.0, unit="rad/K")
        ct.number("time_offset_s", required=False, lo=-MAX_TIME_OFFSET_S, hi=MAX_TIME_OFFSET_S, unit="s")
        ct.number("temperature_offset_k", required=False, lo=-200, hi=200, unit="K")
        ct.vector("principal_point_px_per_k", 2, required=False, lo=-100.0, hi=100.0, unit="px/K")
        ct.warn_unknown()
    t.warn_unknown()


def _index_images(root: Path, cameras, frames: Frames, warn) -> dict[tuple[str, int], Path]:
    img_root = root / "images"
    if not img_root.exists():
        return {}
    if not img_root.is_dir():
        raise SessionError(img_root, "", "expected a directory images/<camera>/<frame>.<ext>")
    cam_ids = {c.id for c in cameras}
    frame_ids = set(frames.frame.tolist())
    out: dict[tuple[str, int], Path] = {}
    for cam_dir in sorted(img_root.iterdir()):
        if not cam_dir.is_dir():
            warn(f"{cam_dir}: not a camera directory, ignored")
            continue
        if cam_dir.name not in cam_ids:
            raise SessionError(cam_dir, "", f"camera '{cam_dir.name}' is not defined in session.toml "
                                            f"(cameras: {', '.join(c.id for c in cameras)})")
        for f in sorted(cam_dir.iterdir()):
            stem, ext = f.stem, f.suffix.lower()
            if ext not in IMAGE_EXTENSIONS or not stem.isdigit() or not stem.isascii():
                warn(f"{f}: not an image named <frame>.{{fits,fit,png,tif,tiff}}, ignored")
                continue
            frame = int(stem)
            if frame not in frame_ids:
                raise SessionError(f, "", f"frame {frame} is not in frames.csv")
            if not f.is_file() or f.stat().st_size == 0:
                raise SessionError(f, "", "expected a non-empty image file")
            key = (cam_dir.name, frame)
            if key in out:
                raise SessionError(f, "", f"a second image of frame {frame} for camera {cam_dir.name} "
                                          f"(the first is {out[key].name})")
            out[key] = f
    return out


# ============================================================================ reading


def read_session(path, *, catalog: Catalog | None = None) -> Session:
    """Read and validate a session directory.

    ``catalog``: the bundled catalog to check star ids against (default: the
    bundled Hipparcos 2).  Raises :class:`SessionError`; warns
    :class:`SessionWarning`.
    """
    root = Path(path)
    if not root.is_dir():
        raise SessionError(root, "", "expected a session directory (with session.toml and frames.csv)")
    _refuse_pending_commit(root)

    def warn(message: str):
        warnings.warn(message, SessionWarning, stacklevel=3)

    manifest = root / "session.toml"
    if not manifest.is_file():
        raise SessionError(manifest, "", "is a directory; expected the session's TOML file" if manifest.is_dir()
                           else "required file is missing")
    name, site, weather, eop, cameras, imu_config = _parse_manifest(manifest, str(manifest), root.resolve().name, warn)
    frames = _parse_frames(_load_table(root, "frames", required=True), warn)

    stars_t = _load_table(root, "stars", required=False)
    stars = _parse_stars(stars_t, warn) if stars_t is not None else None

    temps_t = _load_table(root, "temperatures", required=False)
    temperatures = None
    if temps_t is not None:
        temperatures = _parse_temperatures(temps_t, cameras, frames, warn)
        _check_every_camera_has_a_temperature(temps_t, cameras, frames, temperatures)

    det_found = _find_table(root, "detections", required=False)
    det_t, detections = None, None
    if det_found is not None:
        base = catalog if catalog is not None else load_hipparcos()
        known = _KnownIds(base, stars)
        if det_found[1] == "csv":  # a plain file at C speed; else (or anything amiss) row by row, naming the row
            detections = columnar.detections(det_found[0], cameras, frames, known, warn, MAX_STAR_ID_CHARS)
        if detections is None:
            det_t = _load_table(root, "detections", required=False)
            detections = _parse_detections(det_t, cameras, frames, known, warn)

    images = _index_images(root, cameras, frames, warn)
    if (detections is None or len(detections) == 0) and not images:
        where = str(det_found[0]) if det_found is not None else str(root / "detections.csv")
        raise SessionError(where, "", "the session has no detections and no images; expected detections.csv "
                                      "rows or images/<camera>/<frame>.<ext>")

    imu = _read_imu(root, manifest, imu_config, warn)
    if imu is not None and (late := frames_outside_error(Session(name, site, cameras, frames, imu=imu))):
        warn(f"{late}; the IMU-alignment step will refuse this session")
    truth_p = root / "truth.toml"
    if truth_p.exists() and not truth_p.is_file():
        raise SessionError(truth_p, "", "is a directory; expected the simulator's TOML file (or nothing)")
    truth = _parse_truth(truth_p, str(truth_p), cameras, frames, warn) if truth_p.is_file() else None

    known_entries = {"session.toml", "frames.csv", "frames.parquet", "detections.csv", "detections.parquet",
                     "stars.csv", "stars.parquet", "images", "imu.csv", "imu.parquet", "truth.toml",
                     "temperatures.csv", "temperatures.parquet"}
    for entry in sorted(root.iterdir()):
        if entry.name not in known_entries and not entry.name.startswith("."):
            warn(f"{entry}: not part of the session format, ignored")
    return Session(name, site, cameras, frames, weather, eop, detections, stars, images, imu, truth, root,
                   temperatures)


def _refuse_pending_commit(root: Path) -> None:
    """A session whose commit journal is present holds a mix of two runs' files (issue 30): refused."""
    from factorgraph_cal.io.outputs import JOURNAL

    if (root / JOURNAL).exists() or (root / JOURNAL).is_symlink():
        raise SessionError(root, "", f"an fgcal run was interrupted while replacing this session (its commit "
                                     f"journal {JOURNAL} is pending), or is replacing it now; run the command "
                                     "that wrote it (fgcal simulate, detect -o or init) into it again, which completes "
                                     "the commit first, then retry")


def _read_imu(root: Path, manifest: Path, config, warn) -> Imu | None:
    """imu.csv / imu.parquet with the [imu] table (io.imu): the two come together or not at all."""
    found = _find_table(root, "imu", required=False)
    if found is None and config is not None:
        raise SessionError(root / "imu.csv", "", "required table is missing: session.toml has an [imu] table "
                                                 "(expected imu.csv or imu.parquet)")
    if found is not None and config is None:
        raise SessionError(manifest, "key 'imu'", f"required table is missing: the session holds "
                                                  f"{found[0].name}, which needs the [imu] table")
    return read_imu(*found, config, warn) if found is not None else None


class _KnownIds:
    """Membership in the bundled catalog ∪ stars.csv."""

    def __init__(self, catalog: Catalog, stars: StarTable | None):
        self.catalog = catalog
        self.extra = set(stars.star_id) if stars is not None else set()

    def __contains__(self, star_id: str) -> bool:
        return star_id in self.extra or star_id in self.catalog


