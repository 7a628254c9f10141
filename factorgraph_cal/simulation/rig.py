"""A rig that changes during the night (issue 25): the configuration's ``[rig]`` table.

The rig's temperature follows a profile over the night (``linear``, or ``exponential``: a cooling
curve), each camera's focal length and orientation follow its temperature, and each camera's
mid-exposure is offset from the frame's time stamp::

    T_c(t)        = T_rig(t) + temperature_offset_k_c
    F_c(T)        = F_c · (1 + a_c · 1e-6 · (T − T_ref))                   (a: focal_length_ppm_per_k)
    x0_c(T), y0_c(T) = x0_c, y0_c + p_c · (T − T_ref)                      (p: principal_point_px_per_k, default 0)
    R_vf_c(T)     = R_vf_c · Exp(b_c · (T − T_ref))                        (b: rotation_arcsec_per_k, camera axes)
    camera c's stars at frame time t are where they are at t + δ_c         (δ: time_offset_s)

F_c and R_vf_c of ``[[camera]]`` (and of truth.toml) hold at ``T_ref = reference_temperature_c``.
The recorded temperatures (frames.csv ``temperature_c``, temperatures.csv for a camera with a
``temperature_offset_k``) are the true ones plus ``temperature_noise_k`` of sensor noise, drawn
from their own generator ``default_rng([seed, 25])``, so that the stars and their noise are those
of the same configuration without ``[rig]`` where the rig does not change them (docs/simulation.md).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations

STREAM = 25  # the rig's generator: default_rng([seed, STREAM])
TEMPERATURE_DIGITS = 4  # recorded temperatures rounded to 0.1 mK: bytes independent of a machine's last bits
TEMPERATURE_C = (-100.0, 100.0)  # the reader's plausible range (io.session.TEMPERATURE_C)
MAX_TIME_OFFSET_S = 1.0  # as the reader's [[camera]] time_offset_s
PROFILES = ("linear", "exponential")
CONFIG_KEYS = ("temperature_start_c", "temperature_end_c", "temperature_profile", "temperature_time_constant_s",
               "temperature_noise_k", "reference_temperature_c", "write_temperature", "time_offset_prior_sigma_s",
               "camera")
CAMERA_KEYS = ("id", "focal_length_ppm_per_k", "rotation_arcsec_per_k", "rotation_rad_per_k", "time_offset_s",
               "temperature_offset_k", "principal_point_px_per_k")


class RigConfigError(ValueError):
    """A ``[rig]`` table that cannot be simulated (names the key); simulate.py makes it a ConfigError."""


@dataclass(frozen=True)
class RigCamera:
    id: str
    focal_length_ppm_per_k: float  # a
    rotation_rad_per_k: np.ndarray  # b, (3,) in the camera's axes
    time_offset_s: float  # δ: mid-exposure − frame time
    temperature_offset_k: float  # the camera's temperature − the rig's
    principal_point_px_per_k: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (x0, y0) drift, px/K


@dataclass(frozen=True, eq=False)
class RigSimulation:
    """The rig of one simulation: the true temperatures, every camera's coefficients, what is written."""

    reference_temperature_c: float
    cameras: tuple[RigCamera, ...]  # in the configuration's camera order
    temperature_at_frames_c: np.ndarray  # (n_frames,) the rig's true temperature
    recorded_frames_c: np.ndarray | None  # frames.csv temperature_c (None: not written)
    recorded_cameras: tuple | None  # temperatures.csv (frame index, camera id, °C) rows, or None
    settings: dict  # truth.toml [simulation.rig]
    time_offset_prior_sigma_s: float | None

    def camera(self, camera_id: str) -> RigCamera:
        return next(c for c in self.cameras if c.id == camera_id)

    def temperature_c(self, camera_id: str) -> np.ndarray:
        """The camera's true temperature at every frame."""
        return self.temperature_at_frames_c + self.camera(camera_id).temperature_offset_k

    def intrinsics(self, camera_id: str, true: cm.Intrinsics, frame_index: int) -> cm.Intrinsics:
        """The camera's intrinsics at the frame: F(T), the rest as they are."""
        c = self.camera(camera_id)
        dT = self.temperature_c(camera_id)[frame_index] - self.reference_temperature_c
        dx, dy = c.principal_point_px_per_k * dT
        return cm.Intrinsics(true.focal_length_mm * (1.0 + c.focal_length_ppm_per_k * 1e-6 * dT), true.x0_px + dx,
                             true.y0_px + dy, true.k1, true.k2, true.pixel_size_mm)

    def R_vf_cam(self, camera_id: str, R_ref: np.ndarray, frame_index: int) -> np.ndarray:
        """R_vf_cam(T) = R_vf_cam · Exp(b (T − T_ref)) at the frame."""
        c = self.camera(camera_id)
        dT = self.temperature_c(camera_id)[frame_index] - self.reference_temperature_c
        return R_ref @ rotations.exp_so3(c.rotation_rad_per_k * dT)

    @property
    def truth_table(self) -> dict:
        """truth.toml ``[rig]`` (io.model.Truth.rig reads it)."""
        return {"reference_temperature_c": float(self.reference_temperature_c),
                "temperature_at_frames_c": [float(v) for v in self.temperature_at_frames_c],
                "camera": [{"id": c.id, "focal_length_ppm_per_k": float(c.focal_length_ppm_per_k),
                            "rotation_rad_per_k": [float(v) for v in c.rotation_rad_per_k],
                            "time_offset_s": float(c.time_offset_s),
                            "temperature_offset_k": float(c.temperature_offset_k),
                            **({"principal_point_px_per_k": [float(v) for v in c.principal_point_px_per_k]}
                               if np.any(c.principal_point_px_per_k != 0) else {})} for c in self.cameras]}


def _number(table: dict, key: str, where: str, default=None, lo=None, hi=None, positive=False) -> float:
    if key not in table:
        if default is None:
            raise RigConfigError(f"simulation config: missing key '{where}{key}'")
        return float(default)
    v = table[key]
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
    if ok and ((lo is not None and v < lo) or (hi is not None and v > hi) or (positive and v <= 0)):
        ok = False
    if not ok:
        rng = " > 0" if positive else ""
        if lo is not None or hi is not None:
            rng += f" in [{lo:g}, {hi:g}]" if lo is not None and hi is not None else (f" >= {lo:g}" if lo is not None
                                                                                   else f" <= {hi:g}")
        raise RigConfigError(f"simulation config: key '{where}{key}' expected a finite number{rng}, got {v!r}")
    return float(v)


def _vector(table: dict, key: str, where: str, n: int, what: str) -> np.ndarray:
    """``table[key]`` as n finite numbers (else a RigConfigError naming the key and ``what`` they are)."""
    v = table[key]
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v)):
        raise RigConfigError(f"simulation config: key '{where}{key}' expected {n} finite numbers {what}, got {v!r}")
    return np.array([float(x) for x in v])


def _vector3(table: dict, key: str, where: str) -> np.ndarray:
    return _vector(table, key, where, 3, "[x, y, z] (the camera's own axes)")


def _vector2(table: dict, key: str, where: str) -> np.ndarray:
    return _vector(table, key, where, 2, "[x0, y0] (px/K)")


def _warn_unknown(table: dict, known, where: str) -> None:
    unknown = sorted(set(table) - set(known))
    if unknown:
        from factorgraph_cal.simulation.simulate import ConfigWarning  # the simulator's warning type

        warnings.warn(ConfigWarning(f"simulation config: unknown key(s) {', '.join(where + k for k in unknown)} "
                                    f"(ignored; the keys here: {', '.join(known)})"), stacklevel=4)


def profile_c(kind: str, start_c: float, end_c: float, t_s: np.ndarray, tau_s: float) -> np.ndarray:
    """The rig's temperature at times ``t_s`` (from the first frame; the last frame at ``t_s[-1]``):
    ``linear`` from start to end, or ``exponential``, a cooling curve with time constant τ through both,
    ``T(t) = T_end + (T_start − T_end) (e^{−t/τ} − e^{−D/τ}) / (1 − e^{−D/τ})``, D the night's length."""
    t = np.asarray(t_s, dtype=float) - (t_s[0] if len(t_s) else 0.0)
    D = float(t[-1]) if len(t) else 0.0
    if D <= 0:
        return np.full(len(t), start_c)
    if kind == "linear":
        return start_c + (end_c - start_c) * t / D
    e_D = np.exp(-D / tau_s)
    return end_c + (start_c - end_c) * (np.exp(-t / tau_s) - e_D) / (1.0 - e_D)


def rig_of(cfg: dict, camera_ids: list[str], offsets_s: np.ndarray, seed: int) -> RigSimulation:
    """The ``[rig]`` table of ``cfg`` for cameras ``camera_ids`` (the first is the reference, VF) at the
    frames' times ``offsets_s`` (s from the scene's start)."""
    raw = cfg["rig"]
    if not isinstance(raw, dict):
        raise RigConfigError(f"simulation config: key 'rig' expected a table [rig], got {raw!r}")
    _warn_unknown(raw, CONFIG_KEYS, "rig.")
    lo, hi = TEMPERATURE_C
    ref_given = "reference_temperature_c" in raw
    ref = _number(raw, "reference_temperature_c", "rig.", lo=lo, hi=hi) if ref_given else None
    if "temperature_start_c" not in raw and ref is None:
        raise RigConfigError("simulation config: missing key 'rig.temperature_start_c' (the rig's temperature at "
                             "the first frame; or give rig.reference_temperature_c for a night at constant temperature)")
    start = _number(raw, "temperature_start_c", "rig.", default=ref, lo=lo, hi=hi)
    end = _number(raw, "temperature_end_c", "rig.", default=start, lo=lo, hi=hi)
    kind = raw.get("temperature_profile", "linear")
    if kind not in PROFILES:
        raise RigConfigError(f"simulation config: key 'rig.temperature_profile' expected one of "
                             f"{', '.join(repr(p) for p in PROFILES)}, got {kind!r}")
    offsets = np.asarray(offsets_s, dtype=float)
    night_s = float(offsets[-1] - offsets[0]) if len(offsets) else 0.0
    tau = _number(raw, "temperature_time_constant_s", "rig.", default=max(night_s / 3.0, 1.0), positive=True)
    noise_k = _number(raw, "temperature_noise_k", "rig.", default=0.0, lo=0.0, hi=100.0)
    write = raw.get("write_temperature", True)
    if not isinstance(write, bool):
        raise RigConfigError(f"simulation config: key 'rig.write_temperature' expected true or false, got {write!r}")
    prior_sigma = None
    if "time_offset_prior_sigma_s" in raw:
        prior_sigma = _number(raw, "time_offset_prior_sigma_s", "rig.", positive=True, hi=MAX_TIME_OFFSET_S)

    entries = raw.get("camera", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise RigConfigError(f"simulation config: key 'rig.camera' expected [[rig.camera]] tables, got {entries!r}")
    by_id: dict[str, RigCamera] = {}
    for j, e in enumerate(entries):
        where = f"rig.camera[{j}]."
        _warn_unknown(e, CAMERA_KEYS, where)
        cid = e.get("id")
        if cid not in camera_ids:
            raise RigConfigError(f"simulation config: key '{where}id' expected one of the cameras "
                                 f"({', '.join(camera_ids)}), got {cid!r}")
        if cid in by_id:
            raise RigConfigError(f"simulation config: key '{where}id': camera {cid!r} has a [[rig.camera]] already")
        if "rotation_arcsec_per_k" in e and "rotation_rad_per_k" in e:
            raise RigConfigError(f"simulation config: key '{where}rotation_rad_per_k': expected one of "
                                 "rotation_arcsec_per_k and rotation_rad_per_k, got both")
        if "rotation_rad_per_k" in e:
            b = _vector3(e, "rotation_rad_per_k", where)
        elif "rotation_arcsec_per_k" in e:
            b = _vector3(e, "rotation_arcsec_per_k", where) * ARCSEC_RAD
        else:
            b = np.zeros(3)
        if cid == camera_ids[0] and np.any(b != 0):
            raise RigConfigError(f"simulation config: key '{where}rotation_arcsec_per_k': camera {cid!r} is the "
                                 "reference (VF is its frame at every temperature): expected [0, 0, 0]")
        by_id[cid] = RigCamera(cid, _number(e, "focal_length_ppm_per_k", where, default=0.0, lo=-1e4, hi=1e4), b,
                               _number(e, "time_offset_s", where, default=0.0, lo=-MAX_TIME_OFFSET_S,
                                       hi=MAX_TIME_OFFSET_S),
                               _number(e, "temperature_offset_k", where, default=0.0, lo=-50.0, hi=50.0),
                               _vector2(e, "principal_point_px_per_k", where) if "principal_point_px_per_k" in e
                               else np.zeros(2))
    cams = tuple(by_id.get(cid, RigCamera(cid, 0.0, np.zeros(3), 0.0, 0.0)) for cid in camera_ids)

    T_rig = profile_c(kind, start, end, offsets, tau)
    if ref is None:
        ref = float(np.median(T_rig)) if len(T_rig) else start
    for c in cams:
        T_c = T_rig + c.temperature_offset_k
        if len(T_c) and (T_c.min() < lo or T_c.max() > hi):
            raise RigConfigError(f"simulation config: camera {c.id!r}'s temperature reaches {T_c.min():g} … "
                                 f"{T_c.max():g} °C (the profile plus its temperature_offset_k); expected {lo:g} … "
                                 f"{hi:g} °C, the session format's range")
    rng = np.random.default_rng([seed, STREAM])
    noise_frames = rng.standard_normal(len(T_rig))  # drawn whatever is written: the draws stay in step
    offset_cams = [c for c in cams if c.temperature_offset_k != 0]
    noise_cams = rng.standard_normal((len(T_rig), len(offset_cams)))
    rec_frames = rec_cams = None
    if write:
        rec_frames = np.clip(np.round(T_rig + noise_k * noise_frames, TEMPERATURE_DIGITS), lo, hi)
        if offset_cams:
            rows = []
            for i in range(len(T_rig)):
                for j, c in enumerate(offset_cams):
                    v = T_rig[i] + c.temperature_offset_k + noise_k * noise_cams[i, j]
                    rows.append((i, c.id, float(np.clip(np.round(v, TEMPERATURE_DIGITS), lo, hi))))
            rec_cams = tuple(rows)
    settings = {"stream": [int(seed), STREAM], "temperature_profile": kind, "temperature_start_c": start,
                "temperature_end_c": end, "temperature_noise_k": noise_k, "write_temperature": write,
                "temperature_digits": TEMPERATURE_DIGITS}
    if kind == "exponential":
        settings["temperature_time_constant_s"] = tau
    if prior_sigma is not None:
        settings["time_offset_prior_sigma_s"] = prior_sigma
    return RigSimulation(float(ref), cams, T_rig, rec_frames, rec_cams, settings, prior_sigma)
