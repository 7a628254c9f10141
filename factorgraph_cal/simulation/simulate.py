"""Calibration sessions with known truth, written through the same session types.

The sky is the bundled Hipparcos catalog to ``scene.mag_limit``, carried to each
frame by the ``full`` astrometry (method.md §4), which is the truth here.  The
mount holds the sensor static in P positions (``R_enu_vf = ypr(heading, tilt, 0)``);
frames are lost while it turns.  For each frame and camera:

    s_cam = R_vf_camᵀ R_enu_vfᵀ s_enu                            (true direction)
    s_cam' = Exp([δ_c + δ_r, 0]) s_cam                            (image motion: δ_c common to the
                                                                  (frame, camera), δ_r per star; rad)
    (x, y) = direction_to_raster(s_cam'; true intrinsics) + ε     (camera.CAMERA_MODEL; ε: centroid noise,
                                                                  σ = √(σ_floor² + (σ_ref 10^(0.2 (m − m_ref)))²))

Stars behind the camera, off the sensor or beyond ``zenith_limit_deg`` are
dropped.  A fraction ``wrong_id_fraction`` of the detections gets the id of a
random other star; of those, a share ``wrong_id_near_fraction`` (optional, default 0) gets instead the
id of the nearest other star detected in the same (frame, camera) — a near miss that is also a
duplicate id, as real identifiers make them — and of those near misses a share ``wrong_id_undetected_fraction``
(optional, default 0) the id of the nearest star of the whole bundled catalog (fainter stars included) that
is not detected in that (frame, camera) — the other near miss of a real identifier, which no duplicate
betrays.  The session's factory intrinsics are drawn around the true
ones with their sigmas, its nominal orientations around the true ones with
``nominal_sigma_deg`` (right perturbation ``R Exp(δ)``); the reference camera
(the first) is VF itself.  Everything is drawn from one ``numpy`` generator in
a fixed order, so a seed gives a byte-identical session.

``simulation.unit.unit_config`` makes another night of the same unit: the true cameras (orientations, intrinsics) of an
earlier simulation's truth.toml and its sensors and sigmas (session.toml beside it) replace the
configuration's, and the factory values and nominal orientations are drawn anew around them.

With an ``[imu]`` table, ``simulation.imu`` adds imu.csv and the ``[imu]`` tables: the mount static in each
position and turning between them (cosine profile over ``scene.turn_s``), the gyros' exact mean inertial
rates and the specific force in MF, with bias, scale-factor and white-noise errors (docs/simulation.md).

With a ``[rig]`` table, ``simulation.rig`` makes the rig change during the night: its temperature follows a
profile, each camera's focal length and orientation its temperature (``F(T) = F (1 + a 1e-6 (T − T_ref))``,
``R_vf_cam(T) = R_vf_cam Exp(b (T − T_ref))``), each camera's stars are where they are at its mid-exposure
``t + δ`` (the apparent directions computed at that time), and frames.csv gets ``temperature_c``.

With ``images``, 16-bit FITS frames are rendered (Gaussian PSF, sky background,
shot and read noise); detections.csv then holds the positions at which the
stars were rendered, before any centroid noise (the image supplies that).
"""

from __future__ import annotations

import copy
import tomllib
import warnings
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
from astropy import units as u

from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.geometry.camera import CAMERA_MODEL
from factorgraph_cal.sky.catalog import load_hipparcos
from factorgraph_cal.simulation import imu as imu_sim
from factorgraph_cal.simulation import rig as rig_sim
from factorgraph_cal.io.outputs import OutputDir
from factorgraph_cal.io.session import (
    _CAMERA_ID,
    Camera,
    Detections,
    Frames,
    NominalOrientation,
    Session,
    Site,
    Temperatures,
    Truth,
    TruthCamera,
    TruthFrame,
    Weather,
    read_session,
    write_session_files,
)
from factorgraph_cal.io.tables import Fail, SessionError, brief, load_toml, parse_utc
from factorgraph_cal.constants import ARCSEC_RAD

EARTH_RATE_DEG_PER_S = 360.0 / 86164.0905


class ConfigWarning(UserWarning):
    """A simulation configuration that runs but is probably not what was meant."""


class ConfigError(ValueError):
    """A simulation configuration is incomplete or inconsistent (names the key)."""


# ============================================================================ configuration


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("factorgraph_cal.simulation.presets").iterdir()
                  if p.name.endswith(".toml"))


def load_preset(name: str, _seen: tuple = ()) -> dict:
    """A preset's configuration; a preset with ``extends = "OTHER"`` is OTHER's with its own tables merged
    in (:func:`merge_config`), e.g. thermal-notemp."""
    if name not in preset_names():
        raise ConfigError(f"unknown preset {name!r} (presets: {', '.join(preset_names())})")
    doc = tomllib.loads(resources.files("factorgraph_cal.simulation.presets").joinpath(f"{name}.toml").read_text("utf-8"))
    base = doc.pop("extends", None)
    if base is None:
        return doc
    if base in _seen or base == name:
        raise ConfigError(f"preset {name!r}: extends {base!r}, which extends it again")
    return merge_config(load_preset(base, (*_seen, name)), doc)


def _config_fail(label) -> Fail:
    return lambda where, message: ConfigError(f"{label}: {where + ': ' if where else ''}{message}")


def load_config_file(path: Path) -> dict:
    """A user's configuration TOML (UTF-8, valid TOML, 64-bit integers, shallow nesting), or ConfigError."""
    try:
        return load_toml(path, path, _config_fail(path), expected="a readable TOML file")
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable TOML file: {exc.strerror or exc}") from None


def check_camera_ids(cfg: dict, label: str = "simulation config") -> None:
    """The ``[[camera]]`` ids name directories of the session (images/<id>/): the format's
    ``[A-Za-z0-9_-]+``, checked before anything is simulated or written (the other rules of the
    format, unique ids among them, when the session is read back)."""
    cams = cfg.get("camera")
    if not isinstance(cams, list):
        return  # _true_cameras names what is wrong with it
    for i, c in enumerate(cams):
        key = f"key 'camera[{i}].id'"
        if not isinstance(c, dict):
            raise ConfigError(f"{label}: key 'camera[{i}]': expected a [[camera]] table, got {brief(c)}")
        cid = c.get("id")
        if not isinstance(cid, str) or not _CAMERA_ID.fullmatch(cid):
            raise ConfigError(f"{label}: {key}: expected an id of letters, digits, '_' and '-' only "
                              f"(it names the directory images/<id>/), got {brief(cid)}")


def merge_config(base: dict, override: dict) -> dict:
    """Tables merge key by key; everything else (arrays of tables included) is replaced."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_config(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(preset: str = "paper", config_file: Path | None = None) -> dict:
    cfg = load_preset(preset)
    if config_file is not None:
        path = Path(config_file)
        user = load_config_file(path)
        check_camera_ids(user, str(path))
        warn_unknown_keys(cfg, user)
        cfg = merge_config(cfg, user)
    check_camera_ids(cfg)
    return cfg


def _get(cfg: dict, dotted: str):
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"simulation config: missing key '{dotted}'")
        node = node[part]
    return node


def _num(cfg: dict, dotted: str, lo=None, hi=None) -> float:
    v = _get(cfg, dotted)
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (lo is not None and v < lo)
            or (hi is not None and v > hi)):
        rng = ("" if lo is None and hi is None else f" in [{lo}, {hi}]" if lo is not None and hi is not None
               else f" >= {lo}" if lo is not None else f" <= {hi}")
        raise ConfigError(f"simulation config: key '{dotted}' expected a finite number{rng}, got {v!r}")
    return float(v)


OPTIONAL_KEYS = {"scene.factory_values", "noise.wrong_id_near_fraction", "noise.wrong_id_undetected_fraction",
                 "imu", "scene.wobble_deg", "scene.wobble_period_s", "imu.clock_offset_s", "imu.time_offset_sigma_s",
                 "imu.gyro_bias_instability_rad_s", "rig"}  # read with a default, absent from presets
MAX_IMAGE_BYTES = 4_000_000_000  # rendered frames are kept in memory until written: a sixth of this machine
MAX_FRAMES = 100_000  # a night at 1 frame/s is 43 200; beyond this a configuration is a typo, not a session


def warn_unknown_keys(base: dict, override: dict, prefix: str = "") -> None:
    """A key of ``override`` that the preset does not have is ignored by the simulator: say so (a typo
    would otherwise pass silently). Arrays of tables are compared with the keys of the preset's entries."""
    for k, v in override.items():
        dotted = f"{prefix}{k}"
        if dotted in OPTIONAL_KEYS:
            continue
        if k not in base:
            warnings.warn(ConfigWarning(f"simulation config: unknown key '{dotted}' (ignored; the preset's keys "
                                        f"here: {', '.join(sorted(base)) or 'none'})"), stacklevel=3)
        elif isinstance(v, dict) and isinstance(base[k], dict):
            warn_unknown_keys(base[k], v, dotted + ".")
        elif isinstance(v, list) and isinstance(base[k], list) and base[k] and all(isinstance(x, dict) for x in base[k]):
            known = set().union(*(x.keys() for x in base[k]))
            for j, entry in enumerate(v):
                if isinstance(entry, dict):
                    warn_unknown_keys({key: None for key in known}, entry, f"{dotted}[{j}].")


# ============================================================================ the scene


@dataclass(frozen=True)
class TrueCamera:
    id: str
    width_px: int
    height_px: int
    intrinsics: cm.Intrinsics
    R_vf_cam: np.ndarray


def _timeline(cfg: dict):
    """Frames ``(frame number, UTC seconds offset, position)``; numbering runs through the turns."""
    period = _num(cfg, "scene.frame_period_s", lo=1e-3)
    turn = _num(cfg, "scene.turn_s", lo=0)
    positions = _get(cfg, "position")
    if not isinstance(positions, list) or not positions:
        raise ConfigError("simulation config: expected one or more [[position]] tables")
    durations = [_num({"p": pos}, "p.duration_s", lo=0) for pos in positions]
    n_total = sum(int(min(np.floor(d / period + 1e-9), 10 * MAX_FRAMES)) + 1 for d in durations)
    if n_total > MAX_FRAMES:
        raise ConfigError(f"simulation config: the positions' duration_s over scene.frame_period_s {period:g} s give "
                          f"{n_total} frames; expected at most {MAX_FRAMES}")
    out, t0 = [], 0.0
    for p, dur in enumerate(durations):
        n = int(np.floor(dur / period + 1e-9)) + 1
        for k in range(n):
            t = t0 + k * period
            out.append((int(round(t / period)), t, p))
        t0 += dur + turn
    return out


def _true_cameras(cfg: dict) -> list[TrueCamera]:
    cams = _get(cfg, "camera")
    if not isinstance(cams, list) or not cams:
        raise ConfigError("simulation config: expected one or more [[camera]] tables")
    out = []
    for i, c in enumerate(cams):
        label = f"camera[{i}]"
        w = {label: c}

        def vec(key, n):
            v = _get(w, f"{label}.{key}")
            if (not isinstance(v, list) or len(v) != n
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v)):
                raise ConfigError(f"simulation config: key '{label}.{key}' expected {n} finite numbers, got {v!r}")
            return [float(x) for x in v]

        k, pp = vec("radial_distortion", 2), vec("principal_point_px", 2)
        R = rotations.matrix_from_ypr_deg(vec("ypr_deg", 3)) if i > 0 else np.eye(3)
        size = [_num(w, f"{label}.{key}", lo=1, hi=100_000) for key in ("width_px", "height_px")]
        F = _num(w, f"{label}.focal_length_mm", lo=1e-3)
        a_mm = _num(w, f"{label}.pixel_size_um", lo=1e-3, hi=1000) * 1e-3
        for key in ("focal_length_sigma_mm", "nominal_sigma_deg"):
            _num(w, f"{label}.{key}", lo=0, hi=180 if key == "nominal_sigma_deg" else None)
        vec("principal_point_sigma_px", 2), vec("radial_distortion_sigma", 2)
        if "centroid_sigma_px" in c:
            _num(w, f"{label}.centroid_sigma_px", lo=0)
        out.append(TrueCamera(str(_get(w, f"{label}.id")), int(size[0]), int(size[1]),
                              cm.Intrinsics(F, pp[0], pp[1], k[0], k[1], a_mm), R))
    return out


def _session_cameras(cfg: dict, truth: list[TrueCamera], rng) -> tuple[Camera, ...]:
    """Factory values and nominal orientations drawn around the truth (``scene.factory_values =
    "truth"``: the factory intrinsics are the true ones; the draws are still made, so that the rest
    of the session is the same as with drawn values)."""
    factory = cfg.get("scene", {}).get("factory_values", "drawn")
    if factory not in ("drawn", "truth"):
        raise ConfigError(f"simulation config: key 'scene.factory_values' expected 'drawn' or 'truth', got {factory!r}")
    out = []
    for i, (c, t) in enumerate(zip(_get(cfg, "camera"), truth)):
        sF = float(c["focal_length_sigma_mm"])
        spp = np.asarray(c["principal_point_sigma_px"], dtype=float)
        sk = np.asarray(c["radial_distortion_sigma"], dtype=float)
        sig_nom = float(c["nominal_sigma_deg"])
        p = t.intrinsics
        F = p.focal_length_mm + sF * rng.standard_normal()
        pp = np.array([p.x0_px, p.y0_px]) + spp * rng.standard_normal(2)
        pp = np.clip(pp, -0.5, np.array([t.width_px, t.height_px]) - 0.5)
        k = np.array([p.k1, p.k2]) + sk * rng.standard_normal(2)
        if factory == "truth":
            F, pp, k = p.focal_length_mm, np.array([p.x0_px, p.y0_px]), np.array([p.k1, p.k2])
        if i == 0:
            R_nom = np.eye(3)  # VF is the reference camera's frame: its orientation is I by definition
        else:
            R_nom = t.R_vf_cam @ rotations.exp_so3(np.radians(sig_nom) * rng.standard_normal(3))
        ypr = tuple(float(v) for v in rotations.ypr_deg_from_matrix(R_nom))
        out.append(Camera(
            t.id, t.width_px, t.height_px, p.pixel_size_mm * 1e3, float(F), sF, (float(pp[0]), float(pp[1])),
            tuple(float(v) for v in spp), (float(k[0]), float(k[1])), tuple(float(v) for v in sk),
            NominalOrientation("ypr_deg", ypr), sig_nom,
            float(c["centroid_sigma_px"]) if "centroid_sigma_px" in c else None,
        ))
    return tuple(out)


def _boresight_enu(R_enu_vf, cam: TrueCamera):
    return R_enu_vf @ cam.R_vf_cam @ np.array([0.0, 0.0, 1.0])


def _raster_of(s_cam, cam: TrueCamera) -> np.ndarray:
    """Measured raster (x, y) px of camera-frame directions (k, 3) under the true intrinsics: the model's
    projection, then the inverse of its radial correction (CAMERA_MODEL.direction_to_raster, the
    inverse of the measurement equation ``m(x, y; p) = q(s; p)``); NaN behind the camera."""
    return CAMERA_MODEL.direction_to_raster(s_cam, cam.intrinsics.vector, cam.intrinsics.pixel_size_mm)


def _half_diagonal_deg(cam: TrueCamera) -> float:
    f_px = cam.intrinsics.focal_length_px
    return float(np.degrees(np.arctan(0.5 * np.hypot(cam.width_px, cam.height_px) / f_px)))


# ============================================================================ simulation


@dataclass(frozen=True, eq=False)
class Simulation:
    session: Session
    image_arrays: dict
    truth_cameras: list[TrueCamera]
    wrong_rows: np.ndarray  # detection rows with a wrong star id
    imu: imu_sim.ImuSimulation | None = None  # with an [imu] table: the IMU's samples, truth and trajectory
    rig: rig_sim.RigSimulation | None = None  # with a [rig] table: temperatures, coefficients, clock offsets


def simulate(cfg: dict, seed: int = 0, images: bool = False, progress=None) -> Simulation:
    """Simulate a session from a configuration (see ``presets/paper.toml``)."""
    check_camera_ids(cfg)
    rng = np.random.default_rng(seed)
    scene_t = _get(cfg, "scene.start_utc")
    try:
        start_iso, _ = parse_utc(str(scene_t))
    except ValueError as exc:
        raise ConfigError(f"simulation config: key 'scene.start_utc': {exc}") from None
    site = Site(_num(cfg, "scene.site.latitude_deg", -90, 90), _num(cfg, "scene.site.longitude_deg", -180, 360),
                _num(cfg, "scene.site.height_m", -500, 50_000))
    wcfg = _get(cfg, "scene.weather")
    weather = Weather(*(float(wcfg[k]) if k in wcfg else None
                        for k in ("pressure_hpa", "temperature_c", "relative_humidity", "wavelength_um")))
    atm = am.Atmosphere.at_site(site.height_m, *vars(weather).values())
    mag_limit = _num(cfg, "scene.mag_limit")
    zlimit = _num(cfg, "scene.zenith_limit_deg", lo=0)
    noise = {k: _num(cfg, f"noise.{k}", lo=0) for k in (
        "image_motion_independent_arcsec", "image_motion_common_arcsec", "centroid_sigma_px", "centroid_mag_ref",
        "centroid_sigma_floor_px", "wrong_id_fraction", "flux_at_mag0")}
    _num(cfg, "noise.wrong_id_fraction", 0, 1)
    near_fraction = (_num(cfg, "noise.wrong_id_near_fraction", 0, 1)
                     if "wrong_id_near_fraction" in cfg.get("noise", {}) else 0.0)
    undetected_fraction = (_num(cfg, "noise.wrong_id_undetected_fraction", 0, 1)
                           if "wrong_id_undetected_fraction" in cfg.get("noise", {}) else 0.0)

    truth_cams = _true_cameras(cfg)
    session_cams = _session_cameras(cfg, truth_cams, rng)
    timeline = _timeline(cfg)
    t_start = am.as_utc_time(start_iso)
    offsets = np.array([t for _, t, _ in timeline])
    rig = _rig(cfg, truth_cams, offsets, seed) if "rig" in cfg else None
    if rig is not None and rig.time_offset_prior_sigma_s is not None:
        session_cams = tuple(replace(c, time_offset_sigma_s=rig.time_offset_prior_sigma_s) for c in session_cams)
    times = t_start + offsets * u.s
    frame_numbers = np.array([f for f, _, _ in timeline], dtype=np.int64)
    frame_position = np.array([p for _, _, p in timeline], dtype=np.int64)
    eop = am.earth_orientation(times)
    cat = load_hipparcos().brighter_than(mag_limit)
    positions = _get(cfg, "position")
    R_enu_vf_pos = []
    for k, p in enumerate(positions):
        w = {f"position[{k}]": p}
        R_enu_vf_pos.append(rotations.matrix_from_ypr_deg([_num(w, f"position[{k}].heading_deg"),
                                                           _num(w, f"position[{k}].tilt_deg"), 0.0]))

    trajectory = _trajectory(cfg, R_enu_vf_pos)
    R_frames = ([R_enu_vf_pos[p] for p in frame_position] if trajectory.wobble_rad == 0
                else list(trajectory.R_enu_vf(offsets)))  # the mount's attitude at each frame
    # a camera whose mid-exposure is t + δ (the [rig]'s time_offset_s): its stars at t + δ, and a rocking
    # mount's attitude at t + δ (a static one is the position's at any time of it)
    shifted = {} if rig is None else {c.id: rig.camera(c.id).time_offset_s for c in truth_cams
                                      if rig.camera(c.id).time_offset_s != 0}
    R_shifted = {cid: (R_frames if trajectory.wobble_rad == 0 else list(trajectory.R_enu_vf(offsets + dt)))
                 for cid, dt in shifted.items()}
    rows = {"frame": [], "camera": [], "x": [], "y": [], "flux": [], "star": [], "x_true": [], "y_true": []}
    for p, R_enu_vf in enumerate(R_enu_vf_pos):
        fidx = np.flatnonzero(frame_position == p)
        if fidx.size == 0:
            continue
        if progress:
            progress(f"position {p + 1}/{len(R_enu_vf_pos)}: {fidx.size} frames")
        # candidates: stars near a boresight at the position's middle time (the sky turns ω·Δt meanwhile)
        mid = fidx[fidx.size // 2]
        eop_mid = am.EarthOrientationUsed(eop.dut1_s[mid:mid + 1], eop.xp_arcsec[mid:mid + 1],
                                          eop.yp_arcsec[mid:mid + 1], eop.source)
        s_mid = am.apparent_enu_pairs(cat, np.arange(len(cat)), times[mid:mid + 1], np.zeros(len(cat), int), site,
                                      atm, eop_mid, "full", per_frame=True)
        span_s = offsets[fidx[-1]] - offsets[fidx[0]]
        near = np.zeros(len(cat), dtype=bool)
        for c in truth_cams:
            radius = _half_diagonal_deg(c) + EARTH_RATE_DEG_PER_S * span_s / 2 + 0.5
            near |= s_mid @ _boresight_enu(R_enu_vf, c) > np.cos(np.radians(radius))
        cand = np.flatnonzero(near)
        star_index = np.tile(cand, fidx.size)
        frame_index = np.repeat(fidx, cand.size)
        s_enu = am.apparent_enu_pairs(cat, star_index, times, frame_index, site, atm, eop, "full", per_frame=True)
        z_ok = am.zenith_deg_of(s_enu) <= zlimit
        s_enu_at, z_ok_at = {}, {}  # per time offset δ: the same pairs at t + δ
        for dt in sorted(set(shifted.values())):
            times_dt = times + dt * u.s
            s_enu_at[dt] = am.apparent_enu_pairs(cat, star_index, times_dt, frame_index, site, atm,
                                                 am.earth_orientation(times_dt), "full", per_frame=True)
            z_ok_at[dt] = am.zenith_deg_of(s_enu_at[dt]) <= zlimit
        for fi in fidx:
            sel = frame_index == fi
            s_f, stars_f, zok_f = s_enu[sel], star_index[sel], z_ok[sel]
            for c in truth_cams:
                if rig is None:
                    s_cam = s_f @ (R_frames[fi] @ c.R_vf_cam)  # rows: (R_enu_vf R_vf_cam)ᵀ s_enu
                    keep = (s_cam[:, 2] > 0) & zok_f
                else:  # the camera at its temperature, its stars and the mount at its mid-exposure
                    dt = shifted.get(c.id)
                    s_c, zok_c = (s_f, zok_f) if dt is None else (s_enu_at[dt][sel], z_ok_at[dt][sel])
                    R_mount = R_frames[fi] if dt is None else R_shifted[c.id][fi]
                    s_cam = s_c @ (R_mount @ rig.R_vf_cam(c.id, c.R_vf_cam, fi))
                    keep = (s_cam[:, 2] > 0) & zok_c
                s_cam, stars = s_cam[keep], stars_f[keep]
                common = noise["image_motion_common_arcsec"] * ARCSEC_RAD * rng.standard_normal(2)
                indep = noise["image_motion_independent_arcsec"] * ARCSEC_RAD * rng.standard_normal((len(stars), 2))
                delta = np.zeros((len(stars), 3))
                delta[:, :2] = common + indep
                s_obs = np.einsum("kij,kj->ki", rotations.exp_so3(delta), s_cam)
                xy_true = (_raster_of(s_obs, c) if rig is None else CAMERA_MODEL.direction_to_raster(
                    s_obs, (intr := rig.intrinsics(c.id, c.intrinsics, fi)).vector, intr.pixel_size_mm))
                mag = cat.mag[stars]
                sig = np.hypot(noise["centroid_sigma_floor_px"],
                               noise["centroid_sigma_px"] * 10 ** (0.2 * (mag - noise["centroid_mag_ref"])))
                xy = xy_true + sig[:, None] * rng.standard_normal((len(stars), 2))
                flux = noise["flux_at_mag0"] * 10 ** (-0.4 * mag) * (1 + 0.02 * rng.standard_normal(len(stars)))
                on = ((xy_true[:, 0] >= -0.5) & (xy_true[:, 0] <= c.width_px - 0.5) & (xy_true[:, 1] >= -0.5)
                      & (xy_true[:, 1] <= c.height_px - 0.5) & (xy[:, 0] >= -0.5) & (xy[:, 0] <= c.width_px - 0.5)
                      & (xy[:, 1] >= -0.5) & (xy[:, 1] <= c.height_px - 0.5))
                n = int(on.sum())
                rows["frame"] += [int(frame_numbers[fi])] * n
                rows["camera"] += [c.id] * n
                rows["x"].append(xy[on, 0])
                rows["y"].append(xy[on, 1])
                rows["x_true"].append(xy_true[on, 0])
                rows["y_true"].append(xy_true[on, 1])
                rows["flux"].append(flux[on])
                rows["star"].append(stars[on])
    if not any(len(r) for r in rows["star"]):
        raise ConfigError(f"simulation config: no star brighter than scene.mag_limit {mag_limit:g} falls within "
                          f"scene.zenith_limit_deg {zlimit:g} in any camera's field of any frame: no detections")
    cat_rows = np.concatenate(rows["star"])
    star_id = np.array([cat.star_id[i] for i in cat_rows], dtype=object)
    n_wrong = int(round(noise["wrong_id_fraction"] * len(star_id)))
    wrong = np.sort(rng.choice(len(star_id), size=n_wrong, replace=False)) if n_wrong else np.zeros(0, np.int64)
    true_id = star_id.copy()
    if near_fraction > 0:  # as a real identifier errs: the id of the nearest other star detected in the field
        x_all, y_all = np.concatenate(rows["x"]), np.concatenate(rows["y"])
        fr_all, cam_all = np.asarray(rows["frame"]), np.asarray(rows["camera"])
        near = rng.random(len(wrong)) < near_fraction
        if undetected_fraction > 0:  # drawn only when asked for: the sessions without it stay byte for byte
            undetected = rng.random(len(wrong)) < undetected_fraction
            full = load_hipparcos()
            v_full = _unit_vectors(full.ra_rad, full.dec_rad)
    for j, r in enumerate(wrong):
        if near_fraction > 0 and near[j] and undetected_fraction > 0 and undetected[j]:
            seen = {true_id[k] for k in np.flatnonzero((fr_all == fr_all[r]) & (cam_all == cam_all[r]))}
            star_id[r] = _nearest_other(full, v_full, _unit_vectors(cat.ra_rad[cat_rows[r]], cat.dec_rad[cat_rows[r]]),
                                        seen)
            continue
        if near_fraction > 0 and near[j]:
            same = np.flatnonzero((fr_all == fr_all[r]) & (cam_all == cam_all[r]) & (true_id != true_id[r]))
            if len(same):
                star_id[r] = true_id[same[np.argmin(np.hypot(x_all[same] - x_all[r], y_all[same] - y_all[r]))]]
                continue
        other = int(rng.integers(0, len(cat) - 1))
        other += other >= cat_rows[r]  # any star but the true one
        star_id[r] = cat.star_id[other]

    use_true = images  # rendered frames carry their own centroid noise
    x = np.concatenate(rows["x_true"] if use_true else rows["x"])
    y = np.concatenate(rows["y_true"] if use_true else rows["y"])
    flux = np.concatenate(rows["flux"])
    detections = Detections(rows["frame"], rows["camera"], x, y, flux, star_id.astype(str))
    frames = Frames(frame_numbers, tuple(f"{t.isot}Z" for t in times),
                    np.full(len(timeline), _num(cfg, "scene.exposure_s", lo=0)), frame_position)
    # canonical time strings, as the reader would produce them
    frames = Frames(frames.frame, tuple(parse_utc(t)[0] for t in frames.time_utc), frames.exposure_s, frames.position,
                    None if rig is None else rig.recorded_frames_c)
    temperatures = None
    if rig is not None and rig.recorded_cameras:
        idx, cids, vals = zip(*rig.recorded_cameras)
        temperatures = Temperatures(frame_numbers[list(idx)], np.array(cids, dtype=str), np.array(vals))
    imu = _simulate_imu(cfg, trajectory, start_iso, site, offsets, seed) if "imu" in cfg else None
    truth = Truth(
        cameras=tuple(TruthCamera(c.id, _rows(c.R_vf_cam), float(c.intrinsics.focal_length_mm),
                                  (float(c.intrinsics.x0_px), float(c.intrinsics.y0_px)),
                                  (float(c.intrinsics.k1), float(c.intrinsics.k2))) for c in truth_cams),
        frames=tuple(TruthFrame(int(frame_numbers[i]), _rows(R_frames[i]))
                     for i in range(len(timeline))),
        extra={"simulation": {"seed": int(seed), "preset_name": str(_get(cfg, "scene.name")),
                              "images": bool(images), "noise": {k: float(v) for k, v in noise.items()},
                              **({"imu": imu.settings} if imu else {}),
                              **({"rig": rig.settings} if rig else {})},
               **({"unit": dict(cfg["unit"])} if "unit" in cfg else {}),
               **({"imu": imu.truth_table} if imu else {}),
               **({"rig": rig.truth_table} if rig else {}),
               "wrong_identifications": [[int(detections.frame[r]), str(detections.camera[r]), str(star_id[r])]
                                         for r in wrong]},
    )
    session = Session(str(_get(cfg, "scene.name")), site, session_cams, frames, weather, None, detections,
                      imu=imu.imu if imu else None, truth=truth, temperatures=temperatures)
    image_arrays = render_images(session, truth_cams, cfg, rng) if images else {}
    return Simulation(session, image_arrays, truth_cams, wrong, imu, rig)


def _rig(cfg: dict, truth_cams, offsets, seed: int) -> "rig_sim.RigSimulation":
    """The ``[rig]`` table (simulation.rig): the night's temperatures, each camera's a, b and δ."""
    try:
        return rig_sim.rig_of(cfg, [c.id for c in truth_cams], offsets, seed)
    except rig_sim.RigConfigError as exc:
        raise ConfigError(str(exc)) from None


def _trajectory(cfg: dict, R_enu_vf_pos) -> "imu_sim.MountTrajectory":
    """The mount through the positions of ``_timeline``, static while the frames are taken (or rocking by
    ``scene.wobble_deg`` over ``scene.wobble_period_s``), turning between them."""
    durations = [_num({"p": pos}, "p.duration_s", lo=0) for pos in _get(cfg, "position")]
    scene = cfg.get("scene", {})
    wobble = _num(cfg, "scene.wobble_deg", lo=0, hi=5) if "wobble_deg" in scene else 0.0
    period = _num(cfg, "scene.wobble_period_s", lo=1) if "wobble_period_s" in scene else 60.0
    return imu_sim.mount_trajectory(durations, _num(cfg, "scene.turn_s", lo=0), R_enu_vf_pos, wobble, period)


def _simulate_imu(cfg: dict, trajectory, start_iso: str, site: Site, offsets, seed: int):
    """The IMU of an ``[imu]`` table (simulation.imu) on the mount's ``trajectory``."""
    unknown = sorted(set(cfg["imu"]) - set(imu_sim.CONFIG_KEYS)) if isinstance(cfg["imu"], dict) else []
    if unknown:
        warnings.warn(ConfigWarning(f"simulation config: unknown key(s) {', '.join('imu.' + k for k in unknown)} "
                                    f"(ignored; the keys of [imu]: {', '.join(imu_sim.CONFIG_KEYS)})"), stacklevel=3)
    try:
        return imu_sim.simulate_imu(cfg["imu"], trajectory, start_iso, site, offsets, seed)
    except imu_sim.ImuConfigError as exc:
        raise ConfigError(str(exc)) from None


def _unit_vectors(ra_rad, dec_rad) -> np.ndarray:
    """ICRS unit vectors of (ra, dec), rad."""
    ra, dec = np.asarray(ra_rad, float), np.asarray(dec_rad, float)
    return np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=-1)


def _nearest_other(full, v_full: np.ndarray, v: np.ndarray, excluded: set) -> str:
    """The id of the catalog star nearest to direction ``v`` whose id is not in ``excluded`` (the stars
    detected in the frame and camera, the true one among them)."""
    order = np.argsort(-(v_full @ v))
    return next(full.star_id[i] for i in order if full.star_id[i] not in excluded)


def _rows(R) -> tuple:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(R))


# ============================================================================ images


def render_images(session: Session, truth_cams: list[TrueCamera], cfg: dict, rng) -> dict:
    """16-bit frames: background + Gaussian PSFs of the detections' fluxes, Poisson shot noise
    (``gain`` e⁻/ADU) and Gaussian read noise, clipped at saturation."""
    r = {k: _num(cfg, f"render.{k}", lo=0) for k in ("psf_sigma_px", "background_adu", "read_noise_adu",
                                                      "gain_e_per_adu", "saturation_adu")}
    for k in ("psf_sigma_px", "gain_e_per_adu"):
        if not r[k] > 0:
            raise ConfigError(f"simulation config: key 'render.{k}' expected a number > 0, got {r[k]!r}")
    n_px = sum(c.width_px * c.height_px for c in truth_cams)
    stored = 2 * n_px * len(session.frames)  # uint16 frames, all kept until written
    if stored > MAX_IMAGE_BYTES or 8 * max(c.width_px * c.height_px for c in truth_cams) > MAX_IMAGE_BYTES // 8:
        raise ConfigError(f"simulation config: --images would hold {stored / 1e9:.1f} GB of 16-bit frames "
                          f"({len(session.frames)} frames × {n_px} px); expected at most {MAX_IMAGE_BYTES / 1e9:.0f} GB "
                          "(fewer frames, smaller sensors, or no --images)")
    det = session.detections
    out = {}
    sig = r["psf_sigma_px"]
    half = int(np.ceil(5 * sig))
    for frame in session.frames.frame.tolist():
        for c in truth_cams:
            m = (det.frame == frame) & (det.camera == c.id)
            img = np.full((c.height_px, c.width_px), r["background_adu"])
            for x, y, f in zip(det.x_px[m], det.y_px[m], det.flux[m]):
                x0, y0 = int(np.floor(x)) - half, int(np.floor(y)) - half
                xs = np.arange(max(x0, 0), min(x0 + 2 * half + 2, c.width_px))
                ys = np.arange(max(y0, 0), min(y0 + 2 * half + 2, c.height_px))
                if xs.size == 0 or ys.size == 0:
                    continue
                gx = np.exp(-0.5 * ((xs - x) / sig) ** 2)
                gy = np.exp(-0.5 * ((ys - y) / sig) ** 2)
                img[np.ix_(ys, xs)] += f * np.outer(gy, gx) / (2 * np.pi * sig * sig)
            electrons = rng.poisson(np.maximum(img, 0) * r["gain_e_per_adu"])
            adu = electrons / r["gain_e_per_adu"] + r["read_noise_adu"] * rng.standard_normal(img.shape)
            out[(c.id, int(frame))] = np.clip(np.round(adu), 0, r["saturation_adu"]).astype(np.uint16)
    return out


def write_simulation(sim: Simulation, out, overwrite: bool = False) -> Path:
    """Write the simulated session into ``out`` (a path, or an outputs.OutputDir claimed before simulating),
    after reading it back from the staging: a configuration whose session breaks a rule of the format (a
    sensor of 0 px, a humidity of 70, …) is a ConfigError naming that rule, and nothing is written."""
    if not isinstance(out, OutputDir):
        path = Path(out)
        if path.exists() and not overwrite and (not path.is_dir() or any(path.iterdir())):
            raise FileExistsError(f"{path}: already exists; choose a new output directory")
        with OutputDir(path, "session") as od:
            return write_simulation(sim, od)
    od = out
    write_session_files(sim.session, od, image_arrays=sim.image_arrays)
    staged = od.stage
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read_session(staged)
    except SessionError as exc:
        f = Path(exc.file)
        rel = f.relative_to(staged) if staged in f.parents else f.name
        raise ConfigError(f"simulation config: the session it makes is not valid — {rel}"
                          f"{' ' + exc.where if exc.where else ''}: {exc.detail}") from None
    od.commit()
    return od.path
