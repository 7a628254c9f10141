"""How good is a calibration of a changing rig: the raster → VF mapping at chosen frames of the night,
against the simulated truth and as predicted (analysis/evaluate.py's measures at that frame).

At frame n with the rig's true temperature T_n, the true camera is ``F_t (1 + 1e-6 a_t (T_n − T_ref))``,
``R_t Exp(b_t (T_n − T_ref))`` (truth.toml ``[rig]``); the estimated one is the calibration's at the frame's
covariate u_n (rig.camera_at; a constant calibration is the same at every frame).  The predicted error is
``predicted_mapping_sigma_arcsec`` with the rig rows of the joint covariance acting through u_n.
"""

from __future__ import annotations

import numpy as np

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.analysis.virtual_camera import _rig_of
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.geometry.rotations import exp_so3


def _truth_items(session, k: int) -> list[dict]:
    """The true cameras at frame row k of the session (its true temperature)."""
    truth = session.truth
    rig = truth.rig()
    out = []
    for tc in truth.cameras:
        cam = session.camera(tc.id)
        R = np.asarray(tc.R_vf_cam, dtype=float)
        p = np.array([tc.focal_length_mm, *tc.principal_point_px, *tc.radial_distortion], dtype=float)
        if rig is not None and rig.temperature_at_frames_c is not None:
            rc = rig.camera(tc.id)
            dT = float(rig.temperature_c(tc.id)[k] - rig.reference_temperature_c)
            p[0] *= 1.0 + 1e-6 * rc.focal_length_ppm_per_k * dT
            p[1:3] += np.asarray(rc.principal_point_px_per_k, dtype=float) * dT
            R = R @ exp_so3(np.asarray(rc.rotation_rad_per_k, dtype=float) * dT)
        out.append({"id": tc.id, "R_vf_cam": R, "p": p, "pixel_size_mm": cam.pixel_size_um * 1e-3,
                    "width_px": cam.width_px, "height_px": cam.height_px})
    return out


def _estimated_items(res: dict, frame: int) -> tuple[list[dict], dict]:
    """The calibration's cameras at a frame (its covariate), and the covariates."""
    rig = _rig_of(res)
    u = {}
    if rig is not None and rig["kind"] in ("temperature", "time"):
        u = {c: float(v) for c, v in (rig["by_frame"].get(str(frame)) or {}).items()}
    out = []
    for c in res["cameras"]:
        R, p = np.array(c["rotation"]), np.array([c["focal_length_mm"], *c["principal_point_px"],
                                                   *c["radial_distortion"]], dtype=float)
        if rig is not None and c["id"] in u:
            R, p = rg.camera_at(R, p, rig["values"][c["id"]], u[c["id"]])
        out.append({"id": c["id"], "R_vf_cam": R, "p": p, "pixel_size_mm": c["pixel_size_um"] * 1e-3,
                    "width_px": c["width_px"], "height_px": c["height_px"]})
    return out, u


def frames_of_interest(session) -> dict:
    """Frame numbers of the night's coldest, warmest and middle frames (by the true temperature, else time)."""
    fr = [int(f) for f in session.frames.frame.tolist()]
    rig = session.truth.rig() if session.truth is not None else None
    if rig is not None and rig.temperature_at_frames_c is not None:
        T = np.asarray(rig.temperature_at_frames_c)
        return {"coldest": fr[int(np.argmin(T))], "warmest": fr[int(np.argmax(T))],
                "middle": fr[int(np.argsort(T)[len(T) // 2])]}
    return {"first": fr[0], "last": fr[-1], "middle": fr[len(fr) // 2]}


def mapping_at_frames(session, res: dict, frames: dict | None = None) -> dict:
    """{label: {"frame", "actual_arcsec": {cam: ″}, "predicted_arcsec": {cam: ″}}} at the frames (default
    frames_of_interest) of a calibration (results dict) of a simulated session."""
    frames = frames or frames_of_interest(session)
    row_of = {int(f): k for k, f in enumerate(session.frames.frame.tolist())}
    names = res["covariance"]["parameters"]
    P = np.asarray(res["covariance"]["matrix"], dtype=float).reshape(len(names), len(names))
    keep = [j for j, n in enumerate(names) if not n.startswith("imu.")]
    out = {}
    for label, f in frames.items():
        est, u = _estimated_items(res, f)
        truth = _truth_items(session, row_of[f])
        by_id = {t["id"]: t for t in truth}
        actual = evaluate.mapping_error_arcsec(est, [by_id[c["id"]] for c in est])
        predicted = evaluate.predicted_mapping_sigma_arcsec(est, [names[j] for j in keep], P[np.ix_(keep, keep)],
                                                            u=u)
        out[label] = {"frame": f, "actual_arcsec": actual, "predicted_arcsec": predicted}
    return out


def time_offset_errors_s(session, res: dict) -> dict:
    """Per camera with an estimated offset: (estimated − true) s and its σ."""
    rig = session.truth.rig() if session.truth is not None else None
    out = {}
    for c in res["cameras"]:
        if c.get("time_offset_estimated"):
            true = rig.camera(c["id"]).time_offset_s if rig is not None else 0.0
            out[c["id"]] = (float(c["time_offset_s"] - true), float(c["time_offset_sigma_s"]))
    return out
