"""``fgcal evaluate SESSION RESULTS``: a calibration scored against its simulated session's truth.

Built on the measures the studies use (scripts/calibration_accuracy.py, scripts/rig_accuracy.py,
``fgcal montecarlo``):

* per camera the raster → VF mapping error over the sensor against the truth, one rotation common to all
  cameras removed, and the error the calibration's joint covariance predicts for it
  (analysis/evaluate.py, at a frame of the night by analysis/rig_evaluate.py: a constant rig's middle
  frame, where every frame is the same; a changing rig's coldest, warmest and middle frames, or first,
  middle and last);
* each estimated clock offset against the truth's (rig_evaluate.time_offset_errors_s);
* with an IMU block, R_vf_mf's error per axis (VF's own offset from the truth removed, as the IMU
  Monte Carlo does) with its σ, the raster → MF mapping error per camera and the gyro bias error with
  its σ (analysis/imu_montecarlo.run_statistics).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from factorgraph_cal.analysis import imu_montecarlo as imu_mc
from factorgraph_cal.analysis import rig_evaluate as rev

RAD_S_TO_DEG_H = 180.0 / np.pi * 3600.0


class TruthError(ValueError):
    """The session has no truth to score against, or a truth of other cameras (the message names it)."""


def _changing(session) -> bool:
    rig = session.truth.rig()
    return rig is not None and rig.temperature_at_frames_c is not None


def score(session, res: dict, session_path="SESSION") -> dict:
    """The calibration ``res`` (results.json's dict) of ``session`` against its truth: see the module."""
    truth = session.truth
    if truth is None:
        raise TruthError(f"{session_path}/truth.toml: not found; fgcal evaluate scores a calibration of a simulated "
                         "session (fgcal simulate writes its truth.toml)")
    true_ids = [c.id for c in truth.cameras]
    ids = [c["id"] for c in res["cameras"]]
    missing = [c for c in ids if c not in true_ids]
    if missing:
        raise TruthError(f"{session_path}/truth.toml: no true camera {', '.join(missing)} of the calibration "
                         f"(the truth has {', '.join(true_ids)}); expected the session that was calibrated")
    frames = [int(f) for f in session.frames.frame.tolist()]
    changing = _changing(session) or bool((res.get("rig") or {}).get("model") in ("temperature", "time"))
    at = rev.frames_of_interest(session) if changing else {"night": frames[len(frames) // 2]}
    m = rev.mapping_at_frames(session, res, at)
    cams = {}
    for cid in ids:
        act = [m[k]["actual_arcsec"][cid] for k in m]
        pre = [m[k]["predicted_arcsec"][cid] for k in m]
        worst = int(np.argmax(act))
        cams[cid] = {"actual_arcsec": act[worst], "predicted_arcsec": pre[worst],
                     "ratio": act[worst] / pre[worst] if pre[worst] > 0 else None,
                     "at": list(m)[worst]}
    out = {"session": res["session"], "cameras": cams, "frames": m, "changing_rig": changing}
    offs = rev.time_offset_errors_s(session, res)
    if offs:
        out["time_offsets"] = {c: {"error_s": e, "sigma_s": s} for c, (e, s) in offs.items()}
    out["imu"] = imu_score(session, res, at)
    return out


def imu_score(session, res: dict, at: dict) -> dict | None:
    """The IMU block against truth.toml's ``[imu]`` (None without an IMU block)."""
    if not res.get("imu"):
        return None
    frame = next(iter(at.values()))
    row = {int(f): k for k, f in enumerate(session.frames.frame.tolist())}[frame]
    est, _ = rev._estimated_items(res, frame)
    tru = {t["id"]: t for t in rev._truth_items(session, row)}
    cal_like = SimpleNamespace(imu=res["imu"], frames=[(int(f["frame"]), np.array(f["rotation"], dtype=float),
                                                        f.get("n_stars")) for f in res["frames"]])
    try:
        r = imu_mc.run_statistics(cal_like, session.truth, est, [tru[e["id"]] for e in est])
    except ValueError as exc:
        raise TruthError(str(exc)) from None
    return {"mode": r["mode"], "rotation_error_arcsec": r["rot_error_arcsec"],
            "rotation_sigma_arcsec": r["rot_sigma_arcsec"], "vf_offset_arcsec": r["vf_offset_arcsec"],
            "raster_mf_arcsec": r["raster_mf_arcsec"],
            "gyro_bias_error_deg_h": [v * RAD_S_TO_DEG_H for v in r["bias_error_rad_s"]],
            "gyro_bias_sigma_deg_h": [v * RAD_S_TO_DEG_H for v in r["bias_sigma_rad_s"]]}


def table_lines(result: dict) -> list[str]:
    """The printed table: per camera the mapping error against the truth and as predicted; offsets; IMU."""
    L = [f"calibration of {result['session']!r} against its truth (raster → VF mapping over the sensor, RMS, one "
         "rotation common to all cameras removed)"]
    L.append(f"{'camera':<8} {'actual ″':>9} {'predicted ″':>12} {'actual/predicted':>17}"
             + ("  at frame" if result["changing_rig"] else ""))
    for cid, c in result["cameras"].items():
        ratio = "—" if c["ratio"] is None else f"{c['ratio']:.2f}"
        where = f"  {c['at']} ({result['frames'][c['at']]['frame']}), the worst" if result["changing_rig"] else ""
        L.append(f"{cid:<8} {c['actual_arcsec']:>9.3f} {c['predicted_arcsec']:>12.3f} {ratio:>17}{where}")
    if result.get("time_offsets"):
        L.append("time offsets, estimated − true: " + ", ".join(
            f"{c} {1e3 * v['error_s']:+.1f} ± {1e3 * v['sigma_s']:.1f} ms" for c, v in result["time_offsets"].items()))
    im = result.get("imu")
    if im:
        L.append(f"IMU R_vf_mf ({im['mode']}) error, VF's own {im['vf_offset_arcsec']:.2f}″ offset removed: "
                 + ", ".join(f"{a} {e:+.2f} ± {s:.2f}″" for a, e, s in
                             zip("xyz", im["rotation_error_arcsec"], im["rotation_sigma_arcsec"])))
        L.append("IMU raster → MF mapping error: " + ", ".join(f"{c} {v:.3f}″" for c, v in im["raster_mf_arcsec"].items()))
        L.append("gyro bias error (true − estimated): " + ", ".join(
            f"{e:+.4f} ± {s:.4f}" for e, s in zip(im["gyro_bias_error_deg_h"], im["gyro_bias_sigma_deg_h"])) + " °/h")
    L.append("actual/predicted near 1: the calibration's σ are honest (over many seeds the RMS ratio is the test: "
             "fgcal montecarlo)")
    return L
