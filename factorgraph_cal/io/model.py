"""The session as immutable typed objects (session-format.md, ``factorgraph-cal-session/1``): site,
weather, cameras, frames, detections, stars, IMU samples, the rig's temperatures, truth — and the
duplicate-id rule every stage applies. Read by :mod:`factorgraph_cal.io.session`, written by :mod:`factorgraph_cal.io.writer`."""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, Sequence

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
    # prior of the camera's mid-exposure minus the frame's time (s, |·| <= 1) and its 1σ (> 0; None: not
    # given, the calibration chooses its default)
    time_offset_s: float = 0.0
    time_offset_sigma_s: float | None = None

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
    temperature_c: np.ndarray | None = None  # the rig's temperature at the frame, °C, as read; NaN where empty

    def __post_init__(self):
        freeze_fields(self, {"frame": np.int64, "time_utc": tuple, "exposure_s": float, "position": np.int64,
                             "temperature_c": float})

    def __len__(self):
        return len(self.frame)


@dataclass(frozen=True, eq=False)
class Temperatures:
    """``temperatures.csv``: the temperature of a camera at a frame, where the cameras differ; one row
    per listed (frame, camera), each at most once. It rules over frames.csv's ``temperature_c`` for the
    cells it lists (an empty or NaN cell lists nothing: frames.csv's value, or the interpolation, fills it)."""

    frame: np.ndarray  # int64, frames of frames.csv
    camera: np.ndarray  # str, camera ids of session.toml
    temperature_c: np.ndarray  # °C, NaN where a cell was empty

    def __post_init__(self):
        freeze_fields(self, {"frame": np.int64, "camera": str, "temperature_c": float})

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


class TextColumn(Sequence):
    """An immutable column of text held as one Arrow string array — about 30 bytes a cell where a tuple of
    Python strings takes 80 (5 M IMU times: 150 MB instead of 400) — read like a tuple: len, index, slice
    (a tuple), iteration, equality with any sequence of the same strings."""

    __slots__ = ("_arr",)

    def __init__(self, arr):
        import pyarrow as pa

        self._arr = arr.combine_chunks() if isinstance(arr, pa.ChunkedArray) else arr

    def __len__(self) -> int:
        return len(self._arr)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return tuple(self._arr[k].to_pylist())
        n = len(self._arr)
        if not -n <= k < n:
            raise IndexError("TextColumn index out of range")
        return self._arr[k % n].as_py()

    def __iter__(self):
        for a in range(0, len(self._arr), 100_000):
            yield from self._arr.slice(a, 100_000).to_pylist()

    def __eq__(self, other) -> bool:
        if isinstance(other, TextColumn):
            return self._arr.equals(other._arr)
        try:
            return len(other) == len(self) and all(a == b for a, b in zip(self, other))
        except TypeError:
            return NotImplemented

    __hash__ = None

    def __repr__(self) -> str:
        return f"TextColumn({len(self)} cells)"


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
        if not isinstance(self.time_utc, TextColumn):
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
class RigCameraTruth:
    """One camera's entry of truth.toml ``[[rig.camera]]`` (the simulator's, docs/simulation.md): how it
    changes with temperature and its clock offset. Its F and R_vf_cam of ``[[camera]]`` hold at the
    rig's ``reference_temperature_c``."""

    id: str
    focal_length_ppm_per_k: float = 0.0  # a: F(T) = F·(1 + a·1e-6·(T − T_ref))
    rotation_rad_per_k: tuple[float, float, float] = (0.0, 0.0, 0.0)  # b: R_vf_cam(T) = R_vf_cam·Exp(b·(T − T_ref))
    time_offset_s: float = 0.0  # δ: the camera's mid-exposure minus the frame's time
    temperature_offset_k: float = 0.0  # this camera's temperature minus the rig's
    principal_point_px_per_k: tuple[float, float] = (0.0, 0.0)  # the principal point's drift (x0, y0)

    def focal_length_mm(self, focal_length_ref_mm: float, temperature_c, reference_temperature_c: float):
        """F(T) (mm; an array for an array of T)."""
        return focal_length_ref_mm * (1.0 + self.focal_length_ppm_per_k * 1e-6
                                      * (np.asarray(temperature_c, dtype=float) - reference_temperature_c))

    def R_vf_cam(self, R_vf_cam_ref, temperature_c, reference_temperature_c: float) -> np.ndarray:
        """R_vf_cam(T) = R_vf_cam · Exp(b (T − T_ref)) (right perturbation, the camera's own axes); (3, 3),
        or (n, 3, 3) for n temperatures."""
        dT = np.asarray(temperature_c, dtype=float) - reference_temperature_c
        return np.asarray(R_vf_cam_ref, dtype=float) @ rotations.exp_so3(
            np.multiply.outer(dT, np.asarray(self.rotation_rad_per_k, dtype=float)))


@dataclass(frozen=True, eq=False)
class RigTruth:
    """truth.toml ``[rig]`` (:meth:`Truth.rig`): the reference temperature at which the truth's camera
    values hold, every camera's thermal coefficients and clock offset, and the rig's true temperature
    at each frame (before any sensor noise)."""

    reference_temperature_c: float
    cameras: tuple[RigCameraTruth, ...]
    temperature_at_frames_c: np.ndarray | None = None  # one per frame of frames.csv, in its order

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        freeze_fields(self, {"temperature_at_frames_c": float})

    def camera(self, camera_id: str) -> RigCameraTruth:
        """The camera's entry; a camera the table does not list does not change (zeros)."""
        for c in self.cameras:
            if c.id == camera_id:
                return c
        return RigCameraTruth(camera_id)

    def temperature_c(self, camera_id: str) -> np.ndarray | None:
        """The camera's true temperature at each frame (the rig's plus its offset), or None."""
        if self.temperature_at_frames_c is None:
            return None
        return self.temperature_at_frames_c + self.camera(camera_id).temperature_offset_k


def _rig_truth(raw) -> RigTruth | None:
    """truth.toml's ``[rig]`` table (as tomllib reads it, checked by the reader) as a :class:`RigTruth`."""
    if not isinstance(raw, Mapping):
        return None
    cams = []
    for c in raw.get("camera", []):
        cams.append(RigCameraTruth(str(c["id"]), float(c.get("focal_length_ppm_per_k", 0.0)),
                                   tuple(float(v) for v in c.get("rotation_rad_per_k", (0.0, 0.0, 0.0))),
                                   float(c.get("time_offset_s", 0.0)), float(c.get("temperature_offset_k", 0.0)),
                                   tuple(float(v) for v in c.get("principal_point_px_per_k", (0.0, 0.0)))))
    temps = raw.get("temperature_at_frames_c")
    return RigTruth(float(raw["reference_temperature_c"]), tuple(cams),
                    None if temps is None else np.asarray(temps, dtype=float))


@dataclass(frozen=True)
class Truth:
    cameras: tuple[TruthCamera, ...] = ()
    frames: tuple[TruthFrame, ...] = ()
    extra: Mapping = field(default_factory=lambda: MappingProxyType({}))  # simulator settings, kept verbatim

    def rig(self) -> RigTruth | None:
        """truth.toml's ``[rig]`` (the simulator's thermal coefficients, clock offsets and true
        temperatures), typed; None when the truth has none (a rig that does not change)."""
        return _rig_truth(self.extra.get("rig"))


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
    temperatures: Temperatures | None = None  # temperatures.csv, where the cameras differ

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "images", MappingProxyType(dict(self.images)))

    def rig_temperature_c(self) -> np.ndarray | None:
        """Every camera's temperature at every frame, °C: shape (len(frames), len(cameras)), rows in
        ``frames.frame`` order, columns in ``cameras`` order, every value finite; None when the session
        records no temperature (neither frames.csv's ``temperature_c`` nor temperatures.csv).

        A cell is temperatures.csv's value where it lists the (frame, camera), else frames.csv's
        ``temperature_c`` of the frame; a cell neither gives (empty or NaN) is interpolated linearly in
        time from the camera's nearest recorded frames before and after, and held at the nearest recorded
        value before the first or after the last (session-format.md, *Temperatures*). A session built in
        code with a camera that no cell gives a temperature is a ValueError (the reader refuses it)."""
        rig = _rig_temperatures(self)
        return None if rig is None else rig[0].copy()

    def temperature_interpolated(self) -> np.ndarray | None:
        """Boolean (len(frames), len(cameras)): the cells of :meth:`rig_temperature_c` that were
        interpolated (or held beyond the ends) rather than recorded; None without temperatures."""
        rig = _rig_temperatures(self)
        return None if rig is None else ~rig[1]

    def temperature_note(self) -> str | None:
        """One line for the user on the session's temperatures (their range first … last frame in time,
        the rate by a least-squares line through the recorded values, per camera where they differ, how
        many frames were interpolated), or that they are constant; None without temperatures."""
        rig = _rig_temperatures(self)
        if rig is None:
            return None
        T, recorded, t_s = rig
        n = len(self.frames)
        n_interp = int(np.count_nonzero(~recorded.all(axis=1)))
        tail = (f"; {n_interp} of {n} frames interpolated (linearly in time, held beyond the ends)" if n_interp
                else f"; recorded in all {n} frames")
        values = T[recorded]
        if values.size and np.all(values == values[0]):
            return f"temperature {values[0]:.2f} °C in every frame, constant: nothing to fit a temperature model to" + tail
        order = np.argsort(t_s, kind="stable")
        same = all(np.array_equal(T[:, 0], T[:, j]) for j in range(T.shape[1]))
        cols = [0] if same else range(T.shape[1])
        parts = []
        for j in cols:
            col = T[order, j]
            lo, hi = float(np.min(T[:, j])), float(np.max(T[:, j]))
            first, last = float(col[0]), float(col[-1])
            txt = f"{first:.2f} … {last:.2f} °C"
            margin = max(0.1, 0.05 * (hi - lo))  # a noisy sensor's first reading is not the night's extreme
            if lo < min(first, last) - margin or hi > max(first, last) + margin:
                txt += f" (range {lo:.2f} … {hi:.2f})"
            rate = rate_k_per_h(t_s[recorded[:, j]], T[recorded[:, j], j])
            txt += ", rate n/a" if rate is None else f", {rate:+.2f} K/h"
            parts.append(txt if same else f"{self.cameras[j].id} {txt}")
        head = "temperature " if same else "temperature per camera: "
        return head + "; ".join(parts) + tail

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




def rate_k_per_h(t_s: np.ndarray, T: np.ndarray) -> float | None:
    """Least-squares slope of T against time, K/h; None with fewer than two distinct times."""
    if len(t_s) < 2 or np.ptp(t_s) == 0:
        return None
    h = (t_s - t_s.mean()) / 3600.0
    return float(np.sum(h * (T - T.mean())) / np.sum(h * h))


def _rig_temperatures(s: Session):
    """``(T, recorded, t_s)`` of :meth:`Session.rig_temperature_c`: the filled (frames, cameras) table, the
    cells given by the files, and the frames' times (s since the first row); None without temperatures."""
    fr, tt = s.frames, s.temperatures
    if fr.temperature_c is None and tt is None:
        return None
    n, ids = len(fr), [c.id for c in s.cameras]
    T = np.full((n, len(ids)), np.nan)
    if fr.temperature_c is not None:
        T[:] = np.asarray(fr.temperature_c, dtype=float)[:, None]
    if tt is not None and len(tt):
        row_of = {f: i for i, f in enumerate(fr.frame.tolist())}
        col_of = {c: j for j, c in enumerate(ids)}
        for f, c, v in zip(tt.frame.tolist(), tt.camera.tolist(), tt.temperature_c.tolist()):
            if v == v and f in row_of and c in col_of:  # NaN: not listed
                T[row_of[f], col_of[c]] = v
    recorded = np.isfinite(T)
    t_s = utc_seconds_since(fr.time_utc, fr.time_utc[:1]) if n else np.zeros(0)
    for j, cid in enumerate(ids):
        known = recorded[:, j]
        if known.all():
            continue
        if not known.any():
            raise ValueError(f"session {s.name!r}: camera {cid!r} has no temperature in any frame (neither "
                             "temperatures.csv nor frames.csv's temperature_c gives one)")
        k = np.flatnonzero(known)
        k = k[np.argsort(t_s[k], kind="stable")]
        T[~known, j] = np.interp(t_s[~known], t_s[k], T[k, j])  # constant beyond the ends
    return T, recorded, t_s
