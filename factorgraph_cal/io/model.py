"""The session as immutable typed objects (session-format.md, ``factorgraph-cal-session/1``): site,
weather, cameras, frames, detections, stars, IMU samples, truth — and the duplicate-id rule every stage
applies. Read by :mod:`factorgraph_cal.io.session`, written by :mod:`factorgraph_cal.io.writer`."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import numpy as np

from factorgraph_cal.geometry import rotations
from factorgraph_cal.geometry.camera import Intrinsics
from factorgraph_cal.sky.catalog import Catalog, freeze_fields, frozen_array, load_hipparcos

SESSION_FORMAT = "factorgraph-cal-session/1"
IMAGE_EXTENSIONS = (".fits", ".fit", ".png", ".tif", ".tiff")
_CAMERA_ID = re.compile(r"[A-Za-z0-9_-]+")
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
    def R_vf_cam(self) -> np.ndarray:
        if self.form == "ypr_deg":
            return rotations.matrix_from_ypr_deg(self.values)
        if self.form == "quaternion_wxyz":
            return rotations.matrix_from_quaternion_wxyz(np.array(self.values))
        return rotations.nearest_rotation(np.array(self.values))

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


@dataclass(frozen=True, eq=False)
class Imu:
    time_utc: tuple[str, ...]
    gyro_rad_s: np.ndarray  # (n, 3) in MF
    acc_m_s2: np.ndarray  # (n, 3) in MF

    def __post_init__(self):
        object.__setattr__(self, "gyro_rad_s", frozen_array(np.reshape(self.gyro_rad_s, (-1, 3)), float))
        object.__setattr__(self, "acc_m_s2", frozen_array(np.reshape(self.acc_m_s2, (-1, 3)), float))
        object.__setattr__(self, "time_utc", tuple(self.time_utc))

    def __len__(self):
        return len(self.time_utc)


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


