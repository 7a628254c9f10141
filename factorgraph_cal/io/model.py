"""The session as immutable typed objects (session-format.md, ``factorgraph-cal-session/1``): site,
weather, cameras, frames, detections, stars, IMU samples, truth — and the duplicate-id rule every stage
applies. Read by :mod:`factorgraph_cal.io.session`, written by :mod:`factorgraph_cal.io.writer`."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import erfa
import numpy as np

from factorgraph_cal.geometry import rotations
from factorgraph_cal.geometry.camera import Intrinsics
from factorgraph_cal.io.tables import parse_utc
from factorgraph_cal.sky.catalog import Catalog, freeze_fields, frozen_array, load_hipparcos

SESSION_FORMAT = "factorgraph-cal-session/1"
IMAGE_EXTENSIONS = (".fits", ".fit", ".png", ".tif", ".tiff")
_CAMERA_ID = re.compile(r"[A-Za-z0-9_-]+")
_EPOCH_1970 = datetime(1970, 1, 1)
_IMU_COLUMNS = ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2")
# the numeric columns of stars.csv, in the order they are written (star_id first)
_STAR_COLUMNS = ("ra_deg", "dec_deg", "pmra_mas_per_yr", "pmdec_mas_per_yr", "parallax_mas", "radial_velocity_km_s",
                 "epoch_jyear", "mag")


# ============================================================================ objects


@dataclass(frozen=True)
class Site:
    latitude_deg: float  # geodetic, north positive (WGS84)
    longitude_deg: float  # east positive
    height_m: float  # above the WGS84 ellipsoid


@dataclass(frozen=True)
class Weather:
    """Measured weather; ``None`` = not given (the standard atmosphere is used)."""

    pressure_hpa: float | None = None
    temperature_c: float | None = None
    relative_humidity: float | None = None  # 0..1
    wavelength_um: float | None = None


@dataclass(frozen=True)
class EarthOrientation:
    """User-supplied Earth orientation for dates the bundled IERS tables lack."""

    dut1_s: float  # UT1 − UTC
    xp_arcsec: float
    yp_arcsec: float


@dataclass(frozen=True)
class NominalOrientation:
    """The design orientation ``R_vf_cam`` in the form it was written."""

    form: str  # "ypr_deg" | "quaternion_wxyz" | "rotation"
    values: tuple  # as written: 3 floats, 4 floats or 3 rows of 3

    @property
    def matrix(self) -> np.ndarray:
        """The rotation (R_vf_cam of a camera, R_vf_mf of the IMU)."""
        if self.form == "ypr_deg":
            return rotations.matrix_from_ypr_deg(self.values)
        if self.form == "quaternion_wxyz":
            return rotations.matrix_from_quaternion_wxyz(np.array(self.values))
        return rotations.nearest_rotation(np.array(self.values))

    @property
    def R_vf_cam(self) -> np.ndarray:
        return self.matrix

    @classmethod
    def from_matrix(cls, R_vf_cam) -> "NominalOrientation":
        return cls("rotation", tuple(tuple(float(v) for v in row) for row in np.asarray(R_vf_cam)))


@dataclass(frozen=True)
class Camera:
    """One ``[[camera]]`` table: sensor, factory intrinsics (priors) and nominal orientation."""

    id: str
    width_px: int
    height_px: int
    pixel_size_um: float
    focal_length_mm: float
    focal_length_sigma_mm: float
    principal_point_px: tuple[float, float]
    principal_point_sigma_px: tuple[float, float]
    radial_distortion: tuple[float, float]  # k1, k2
    radial_distortion_sigma: tuple[float, float]
    nominal: NominalOrientation
    nominal_sigma_deg: float
    centroid_sigma_px: float | None = None
    reference: bool = False  # written ``reference = true``

    @property
    def intrinsics_prior(self) -> Intrinsics:
        """The factory intrinsics as a camera model."""
        return Intrinsics(self.focal_length_mm, self.principal_point_px[0], self.principal_point_px[1],
                          self.radial_distortion[0], self.radial_distortion[1], self.pixel_size_um * 1e-3)

    @property
    def intrinsics_sigma(self) -> np.ndarray:
        """1σ of ``[F_mm, x0_px, y0_px, k1, k2]``."""
        return np.array([self.focal_length_sigma_mm, *self.principal_point_sigma_px, *self.radial_distortion_sigma])

    @property
    def R_vf_cam_nominal(self) -> np.ndarray:
        return self.nominal.R_vf_cam


@dataclass(frozen=True, eq=False)
class Frames:
    frame: np.ndarray  # int64, unique
    time_utc: tuple[str, ...]  # canonical ISO-8601 UTC, ``...Z``
    exposure_s: np.ndarray | None = None  # NaN where a cell was empty
    position: np.ndarray | None = None  # int64

    def __post_init__(self):
        freeze_fields(self, {"frame": np.int64, "time_utc": tuple, "exposure_s": float, "position": np.int64})

    def __len__(self):
        return len(self.frame)


@dataclass(frozen=True, eq=False)
class Detections:
    frame: np.ndarray  # int64
    camera: np.ndarray  # str
    x_px: np.ndarray
    y_px: np.ndarray
    flux: np.ndarray | None = None  # NaN where a cell was empty
    star_id: np.ndarray | None = None  # str, "" = not identified

    def __post_init__(self):
        freeze_fields(self, {"frame": np.int64, "camera": str, "x_px": float, "y_px": float, "flux": float,
                             "star_id": str})

    def __len__(self):
        return len(self.frame)

    @property
    def identified(self) -> np.ndarray:
        """Boolean mask of the rows with a star_id."""
        if self.star_id is None:
            return np.zeros(len(self), dtype=bool)
        return self.star_id != ""


def duplicate_id_mask(frame, camera, star_id, considered=None) -> np.ndarray:
    """Rows (among ``considered``) whose star id appears more than once in their (frame, camera): a sure
    sign of a misidentification, and the rule every stage applies (the calibration excludes both)."""
    n = len(frame)
    out = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(np.ones(n, dtype=bool) if considered is None else np.asarray(considered, dtype=bool))
    if not len(idx):
        return out
    codes = [np.unique(np.asarray(a)[idx], return_inverse=True)[1].astype(np.int64) for a in (frame, camera, star_id)]
    key = (codes[0] * (codes[1].max() + 1) + codes[1]) * (codes[2].max() + 1) + codes[2]
    _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    out[idx[cnt[inv] > 1]] = True
    return out


@dataclass(frozen=True, eq=False)
class StarTable:
    """``stars.csv``: catalog entries that override or extend the bundled catalog."""

    star_id: tuple[str, ...]
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    pmra_mas_per_yr: np.ndarray  # μ_α cos δ
    pmdec_mas_per_yr: np.ndarray
    parallax_mas: np.ndarray
    epoch_jyear: np.ndarray
    mag: np.ndarray
    radial_velocity_km_s: np.ndarray | None = None

    def __post_init__(self):
        freeze_fields(self, {"star_id": tuple, **dict.fromkeys(_STAR_COLUMNS, float)})

    def __len__(self):
        return len(self.star_id)

    def to_catalog(self) -> Catalog:
        rv = self.radial_velocity_km_s if self.radial_velocity_km_s is not None else np.zeros(len(self))
        return Catalog(self.star_id, np.radians(self.ra_deg), np.radians(self.dec_deg), self.pmra_mas_per_yr,
                       self.pmdec_mas_per_yr, self.parallax_mas, rv, self.epoch_jyear, self.mag, source="stars.csv")


@dataclass(frozen=True)
class ImuConfig:
    """The ``[imu]`` table of session.toml (session-format.md), SI units; the optional keys with their
    defaults (``None``: not given, the accelerometers' noise and bias are then not modelled)."""

    rate_hz: float  # nominal sample rate (samples may be dropped: time_utc rules)
    nominal: NominalOrientation  # the design R_vf_mf, in the form it was written
    nominal_sigma_deg: float  # 1-sigma per axis of the design value's error
    gyro_noise_rad_s_sqrt_hz: float  # white rate noise (angle random walk)
    gyro_bias_sigma_rad_s: float  # prior on the constant (turn-on) bias per axis
    gyro_bias_instability_rad_s: float = 0.0  # random-walk bias, rad/s per √s (0: constant bias)
    gyro_scale_sigma_ppm: float = 0.0  # residual scale-factor error per axis (0: none modelled)
    accel_noise_m_s2_sqrt_hz: float | None = None
    accel_bias_sigma_m_s2: float | None = None
    time_offset_s: float = 0.0  # IMU clock − frame clock
    time_offset_sigma_s: float = 0.0  # > 0 lets the calibration estimate it

    @property
    def R_vf_mf_nominal(self) -> np.ndarray:
        return self.nominal.matrix


@dataclass(frozen=True, eq=False)
class Imu:
    """``imu.csv`` / ``imu.parquet`` with its ``[imu]`` table: sample k holds the mean rates over
    ``(t_s[k-1], t_s[k]]`` (the first sample's interval starts before the table).

    ``t_s``: elapsed SI seconds since ``time_utc[0]`` (leap seconds counted), on the IMU's clock; computed
    from ``time_utc`` when not given (the reader gives it, parsed vectorized). ``source`` and ``lines``
    (the file, the CSV line of each row) only serve messages.
    """

    time_utc: tuple[str, ...]  # canonical ISO-8601 UTC, strictly increasing
    gyro_rad_s: np.ndarray  # (n, 3) mean inertial angular rate of MF, in MF
    acc_m_s2: np.ndarray  # (n, 3) mean specific force, in MF
    config: ImuConfig | None = None  # the [imu] table (always given by the reader)
    t_s: np.ndarray | None = None  # (n,) float64
    source: str | None = None
    lines: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "gyro_rad_s", frozen_array(np.reshape(self.gyro_rad_s, (-1, 3)), float))
        object.__setattr__(self, "acc_m_s2", frozen_array(np.reshape(self.acc_m_s2, (-1, 3)), float))
        object.__setattr__(self, "time_utc", tuple(self.time_utc))
        t_s = self.t_s if self.t_s is not None else utc_seconds_since(self.time_utc, self.time_utc[:1])
        object.__setattr__(self, "t_s", frozen_array(t_s, float))
        if self.lines is not None:
            object.__setattr__(self, "lines", frozen_array(self.lines, np.int64))

    def __len__(self):
        return len(self.time_utc)

    @property
    def omega_mf_rad_s(self) -> np.ndarray:
        """The gyro rates, (n, 3) rad/s in MF (= ``gyro_rad_s``)."""
        return self.gyro_rad_s

    def where(self, i: int) -> str:
        """Row ``i`` (0-based) as messages name it: ``row i+1`` (and its CSV line)."""
        return f"row {i + 1}" + (f" (line {int(self.lines[i])})" if self.lines is not None else "")


def utc_elapsed_ns(days, ns_of_day) -> np.ndarray:
    """Exact sort keys of :func:`tables.parse_utc` → elapsed ns on one continuous scale, from midnight of
    the earliest day: ``(day − day₀)·86400e9 + ns_of_day + 1e9·(ΔAT(day) − ΔAT(day₀))`` (ΔAT = TAI − UTC),
    so 23:59:60.x of a leap second falls between 23:59:59.x and the next day's 00:00:00.x."""
    days = np.asarray(days, dtype=np.int64)
    uniq, inv = np.unique(days, return_inverse=True)
    with warnings.catch_warnings():  # erfa.dat warns for dates beyond its table ("dubious year")
        warnings.simplefilter("ignore")
        dat = np.array([_dat_s(int(d)) for d in uniq], dtype=np.int64)
    dat -= dat[0] if len(dat) else 0
    rel_days = days - (uniq[0] if len(uniq) else 0)
    return rel_days * 86_400_000_000_000 + np.asarray(ns_of_day, dtype=np.int64) + dat[inv] * 1_000_000_000


def _dat_s(days_since_1970: int) -> int:
    y, m, d = (_EPOCH_1970 + timedelta(days=days_since_1970)).timetuple()[:3]
    try:
        return int(round(erfa.dat(y, m, d, 0.0)))
    except Exception:  # before 1960: no UTC; the scale is then plain UTC seconds
        return 0


def utc_seconds_since(times_utc, t0_utc) -> np.ndarray:
    """``times_utc`` (ISO-8601) as elapsed SI seconds since ``t0_utc[0]`` (:func:`utc_elapsed_ns`)."""
    keys = [parse_utc(t)[1] for t in (*t0_utc, *times_utc)]
    if not keys:
        return np.zeros(0)
    e = utc_elapsed_ns([k[0] for k in keys], [k[1] for k in keys])
    return (e[1:] - e[0]) * 1e-9


@dataclass(frozen=True)
class TruthCamera:
    id: str
    rotation: tuple  # true R_vf_cam, 3 rows of 3
    focal_length_mm: float | None = None
    principal_point_px: tuple[float, float] | None = None
    radial_distortion: tuple[float, float] | None = None

    @property
    def R_vf_cam(self) -> np.ndarray:
        return np.array(self.rotation, dtype=float)


@dataclass(frozen=True)
class TruthFrame:
    frame: int
    rotation: tuple  # true R_enu_vf

    @property
    def R_enu_vf(self) -> np.ndarray:
        return np.array(self.rotation, dtype=float)


@dataclass(frozen=True)
class Truth:
    cameras: tuple[TruthCamera, ...] = ()
    frames: tuple[TruthFrame, ...] = ()
    extra: Mapping = field(default_factory=lambda: MappingProxyType({}))  # simulator settings, kept verbatim


@dataclass(frozen=True, eq=False)
class Session:
    name: str
    site: Site
    cameras: tuple[Camera, ...]
    frames: Frames
    weather: Weather = Weather()
    earth_orientation: EarthOrientation | None = None
    detections: Detections | None = None
    stars: StarTable | None = None
    images: Mapping[tuple[str, int], Path] = field(default_factory=lambda: MappingProxyType({}))
    imu: Imu | None = None
    truth: Truth | None = None
    path: Path | None = None

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "images", MappingProxyType(dict(self.images)))

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    @property
    def reference_camera(self) -> Camera:
        """The camera with ``reference = true``, else the first one."""
        for c in self.cameras:
            if c.reference:
                return c
        return self.cameras[0]

    def camera(self, camera_id: str) -> Camera:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise KeyError(f"no camera {camera_id!r} in session {self.name!r} (cameras: {', '.join(self.camera_ids)})")

    def catalog(self) -> Catalog:
        """The bundled catalog with this session's stars.csv applied."""
        base = load_hipparcos()
        return base.with_entries(self.stars.to_catalog()) if self.stars is not None else base

    def image_path(self, camera_id: str, frame: int) -> Path | None:
        return self.images.get((camera_id, int(frame)))


