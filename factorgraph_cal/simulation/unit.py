"""Another night of the same unit (``fgcal simulate --unit OTHER/truth.toml``): the true cameras of an
earlier simulation (and its true R_vf_mf, when both nights have an IMU; its rig's thermal coefficients,
reference temperature and clock offsets, when it has a ``[rig]``), the rest (sky, noise, seed, the
IMU's bias and noise, the factory values and nominal orientations drawn around that truth) new;
``move_cameras`` moves one of its cameras first (``--turn``, ``--shift``: a night after the unit changed)."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np

from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation.simulate import ConfigError


def unit_config(cfg: dict, truth_path) -> dict:
    """``cfg`` with the cameras of another simulated session, the same unit on another night: from its
    truth.toml the true orientations and intrinsics, from its session.toml (beside it) the sensors (size,
    pixel size), the factory sigmas, ``nominal_sigma_deg`` and ``centroid_sigma_px``. The factory values
    and nominal orientations are then drawn around that truth as for any simulation; sky, noise and seed
    are the configuration's. ``truth_path``: the truth.toml or the session directory holding it."""
    path = Path(truth_path)
    root = path if path.is_dir() else path.parent
    if not path.is_dir() and path.name != "truth.toml":
        raise ConfigError(f"--unit {path}: expected the truth.toml of a simulated session (or its directory)")
    if not (root / "truth.toml").is_file():
        raise ConfigError(f"--unit {path}: no truth.toml there; expected the truth of a simulated session "
                          "(fgcal simulate writes it)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = read_session(root)
    truth = {c.id: c for c in s.truth.cameras}
    cams = []
    for k, c in enumerate(s.cameras):
        t = truth.get(c.id)
        if t is None or t.focal_length_mm is None or t.principal_point_px is None or t.radial_distortion is None:
            raise ConfigError(f"--unit {root / 'truth.toml'}: camera {c.id!r} has no true intrinsics there")
        if k == 0 and not np.allclose(t.R_vf_cam, np.eye(3), atol=1e-12):
            raise ConfigError(f"--unit {root / 'truth.toml'}: the first camera {c.id!r} is not VF itself "
                              "(its true rotation is not the identity), as the simulator makes the reference")
        entry = {"id": c.id, "width_px": int(c.width_px), "height_px": int(c.height_px),
                 "pixel_size_um": float(c.pixel_size_um), "focal_length_mm": float(t.focal_length_mm),
                 "focal_length_sigma_mm": float(c.focal_length_sigma_mm),
                 "principal_point_px": [float(v) for v in t.principal_point_px],
                 "principal_point_sigma_px": [float(v) for v in c.principal_point_sigma_px],
                 "radial_distortion": [float(v) for v in t.radial_distortion],
                 "radial_distortion_sigma": [float(v) for v in c.radial_distortion_sigma],
                 "ypr_deg": [float(v) for v in rotations.ypr_deg_from_matrix(t.R_vf_cam)],
                 "nominal_sigma_deg": float(c.nominal_sigma_deg)}
        if c.centroid_sigma_px is not None:
            entry["centroid_sigma_px"] = float(c.centroid_sigma_px)
        cams.append(entry)
    out = copy.deepcopy(cfg)
    out["camera"] = cams
    out["unit"] = {"session": s.name}
    rig = s.truth.rig() if s.truth is not None else None
    if rig is not None:  # the same unit: its lenses, mounts and clocks change as they did (simulation.rig)
        out["rig"] = _unit_rig(out.get("rig"), rig, [c.id for c in s.cameras])
    imu_truth = s.truth.extra.get("imu") if s.truth is not None else None
    if isinstance(out.get("imu"), dict) and imu_truth and "rotation_vf_mf" in imu_truth:
        # the same unit: the IMU sits where it sat (its bias and noise are the new night's)
        R_vf_mf = np.asarray(imu_truth["rotation_vf_mf"], dtype=float)
        out["imu"]["ypr_deg"] = [float(v) for v in rotations.ypr_deg_from_matrix(R_vf_mf)]
    return out


def _unit_rig(cfg_rig, rig, camera_ids) -> dict:
    """The configuration's ``[rig]`` with the unit's truth: its reference temperature (at which its F and
    R_vf_cam hold), each camera's a, b (rad/K, exactly) and δ; the night's temperature profile, noise and
    each camera's ``temperature_offset_k`` stay the configuration's. Without a ``[rig]`` in the
    configuration the night is at the reference temperature throughout, none recorded."""
    out = copy.deepcopy(cfg_rig) if isinstance(cfg_rig, dict) else {"write_temperature": False}
    out["reference_temperature_c"] = float(rig.reference_temperature_c)
    given = {e.get("id"): e for e in out.get("camera", []) if isinstance(e, dict)}
    cams = []
    for cid in camera_ids:
        c = rig.camera(cid)
        entry = {"id": cid, "focal_length_ppm_per_k": float(c.focal_length_ppm_per_k),
                 "rotation_rad_per_k": [float(v) for v in c.rotation_rad_per_k], "time_offset_s": float(c.time_offset_s)}
        if "temperature_offset_k" in given.get(cid, {}):
            entry["temperature_offset_k"] = given[cid]["temperature_offset_k"]
        cams.append(entry)
    out["camera"] = cams
    return out


def move_cameras(cfg: dict, turns: dict | None = None, shifts: dict | None = None) -> dict:
    """``cfg`` (a unit_config) with cameras moved, for ``fgcal simulate --unit … --turn/--shift``: another
    night of the unit after a camera moved (fgcal compare's tests and study). ``turns``: camera id → a
    turn (″) about the camera's own x, y, z axes, right perturbation ``R_vf_cam ← R_vf_cam Exp(ω)``;
    ``shifts``: camera id → its principal point's shift (dx, dy) px. The truth (truth.toml) is the moved
    camera, and its ``[unit]`` records the moves (``turn_arcsec``, ``shift_px``). An unknown camera, or a
    turn of the reference camera (the first: its orientation defines VF, so turning it is a turn of VF
    itself, seen as the other cameras turning the opposite way), is a ConfigError."""
    turns, shifts = dict(turns or {}), dict(shifts or {})
    out = copy.deepcopy(cfg)
    cams = out.get("camera") or []
    ids = [c.get("id") for c in cams]
    for option, moves in (("--turn", turns), ("--shift", shifts)):
        for cid in moves:
            if cid not in ids:
                raise ConfigError(f"{option} {cid}=…: no camera {cid!r} in the unit (cameras: "
                                  f"{', '.join(map(str, ids))})")
    if ids and ids[0] in turns:
        raise ConfigError(f"--turn {ids[0]}=…: {ids[0]} is the reference camera, whose orientation defines VF "
                          "(R_vf_cam = I); turning it is a turn of VF itself, which no star calibration sees — to "
                          "move it against the others, turn each other camera the opposite way (in its own axes: "
                          "−R_vf_camᵀ ω)")
    for c in cams:
        cid = c["id"]
        if cid in turns:
            w = np.radians(np.asarray(turns[cid], dtype=float) / 3600.0)
            R = rotations.matrix_from_ypr_deg(c["ypr_deg"]) @ rotations.exp_so3(w)
            c["ypr_deg"] = [float(v) for v in rotations.ypr_deg_from_matrix(R)]
        if cid in shifts:
            c["principal_point_px"] = [float(a) + float(b) for a, b in zip(c["principal_point_px"], shifts[cid])]
    if turns or shifts:
        unit = dict(out.get("unit") or {})
        if turns:
            unit["turn_arcsec"] = {k: [float(v) for v in w] for k, w in turns.items()}
        if shifts:
            unit["shift_px"] = {k: [float(v) for v in s] for k, s in shifts.items()}
        out["unit"] = unit
    return out
