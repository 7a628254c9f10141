"""The IMU block of the Monte Carlo study (issue 19's acceptance): per run and over runs.

Per run (``run_statistics``, a calibration with an IMU block against a simulated truth):

* the **raster → MF direction** of every camera, ``d_mf(x, y) = R_vf_mfᵀ R_vf_cam · dir(x, y; p)``, estimate
  against truth, as the RMS angle (″) over an 11 × 11 grid of the sensor. Intrinsics, ``R_vf_cam`` and
  ``R_vf_mf`` compose into it, so VF's definition cancels: **no rotation is removed**;
* the **R_vf_mf error** per MF axis, ``err = Log(R_estᵀ Dᵀ R_true)`` (the right perturbation of
  results.json's ``rotation_covariance_rad2``, ″). ``R_vf_mf`` is relative to VF, and the estimated VF is
  the true one turned by a constant ``D`` (the reference camera's estimated principal point defines it);
  ``D = argmin Σ_f |R_true,f D − R_est,f|`` over the frames' ``R_enu_vf`` (SVD), so that ``Dᵀ R_true`` is
  the true MF in the estimated VF — **D removed**; with it the normalized error ``err/σ``. Beside it the
  error with **nothing removed**, ``Log(R_estᵀ R_true)``: the covariance marginalizes the reference
  camera's intrinsics, i.e. VF's own uncertainty, so σ describes this one (D's tilt about VF's x, y —
  the principal point's prior, 1 px ≈ 13″ — dominates both it and σ on those axes);
* the **gyro bias** error ``b_true − b_est`` (rad/s, MF axes: no VF involved) and ``(b_true − b_est)/σ``.

Over runs (``aggregate``): per camera the RMS / mean / max of the raster → MF RMS and the fraction of runs
within 2″; per R_vf_mf axis and bias axis the actual RMS, predicted RMS σ, ``RMS(err)/RMS(σ)``, RMS of
``err/σ`` and the fraction of runs with ``|err| < 3σ``.
"""

from __future__ import annotations

import math

import numpy as np

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import rotations

AXES = ("x", "y", "z")
RASTER_MF_LIMIT_ARCSEC = 2.0  # the acceptance's bound on the raster → MF RMS over the sensor
COLUMNS = ["quantity", "axis", "camera", "unit", "runs", "actual_rms", "actual_mean", "actual_max", "predicted_rms",
           "rms_ratio", "z_rms", "z_rms_lo95", "z_rms_hi95", "within_3sigma", "within_2arcsec"]


def raster_to_mf_directions(R_vf_mf, R_vf_cam, p, pixel_size_mm, width_px, height_px, n=11) -> np.ndarray:
    """MF unit vectors of a grid of raster points: ``R_vf_mfᵀ R_vf_cam · dir(x, y; p)`` (n², 3)."""
    return evaluate.mapping_directions(R_vf_cam, p, pixel_size_mm, width_px, height_px, n) @ np.asarray(R_vf_mf)


def raster_to_mf_error_arcsec(R_vf_mf_est, estimated: list[dict], R_vf_mf_true, truth: list[dict], n=11) -> dict:
    """Per camera RMS angle (″) over the sensor grid between estimated and true raster → MF directions,
    nothing removed. Items as evaluate.mapping_error_arcsec's (``id``, ``R_vf_cam``, ``p``, sensor)."""
    out = {}
    for e, t in zip(estimated, truth):
        d_est = raster_to_mf_directions(R_vf_mf_est, e["R_vf_cam"], e["p"], e["pixel_size_mm"], e["width_px"],
                                        e["height_px"], n)
        d_true = raster_to_mf_directions(R_vf_mf_true, t["R_vf_cam"], t["p"], t["pixel_size_mm"], t["width_px"],
                                         t["height_px"], n)
        ang = np.arctan2(np.linalg.norm(np.cross(d_est, d_true), axis=-1), np.sum(d_est * d_true, axis=-1))
        out[e["id"]] = float(np.sqrt(np.mean(ang ** 2)) / ARCSEC_RAD)
    return out


def vf_offset(R_enu_vf_est: list, R_enu_vf_true: list) -> np.ndarray:
    """``D``, the estimated VF in the true one: ``argmin Σ |R_true D − R_est|²_F = polar(Σ R_trueᵀ R_est)``."""
    if not R_enu_vf_est or len(R_enu_vf_est) != len(R_enu_vf_true):
        raise ValueError(f"vf_offset: expected matching non-empty frame lists, got {len(R_enu_vf_est)} estimated "
                         f"and {len(R_enu_vf_true)} true attitudes")
    U, _, Vt = np.linalg.svd(sum(np.asarray(t).T @ np.asarray(e) for e, t in zip(R_enu_vf_est, R_enu_vf_true)))
    D = U @ Vt
    if np.linalg.det(D) < 0:  # the nearest rotation, not a reflection
        D = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return D


def mounting_error_rad(R_vf_mf_est, R_vf_mf_true, D) -> np.ndarray:
    """``Log(R_estᵀ Dᵀ R_true)`` about MF's axes (rad): the truth, moved into the estimated VF, as
    ``R_est·Exp(err)``."""
    return rotations.log_so3(np.asarray(R_vf_mf_est).T @ np.asarray(D).T @ np.asarray(R_vf_mf_true))


def run_statistics(cal, truth, est_items: list[dict], true_items: list[dict]) -> dict | None:
    """The IMU part of one run (None without an IMU block); ``est_items``/``true_items`` are the cameras
    as montecarlo.run_statistics builds them for evaluate.py."""
    if cal.imu is None:
        return None
    if truth is None or "imu" not in truth.extra:
        raise ValueError("imu montecarlo: the session's truth.toml has no [imu] table (rotation_vf_mf, "
                         "gyro_bias_rad_s) to compare the IMU block with")
    t_imu = truth.extra["imu"]
    R_true, R_est = np.array(t_imu["rotation_vf_mf"], dtype=float), np.array(cal.imu["rotation_vf_mf"], dtype=float)
    tf = {f.frame: f.R_enu_vf for f in truth.frames}
    used = [(R, tf[n]) for n, R, _ in cal.frames if n in tf]
    D = vf_offset([e for e, _ in used], [t for _, t in used])
    err = mounting_error_rad(R_est, R_true, D)
    err_total = mounting_error_rad(R_est, R_true, np.eye(3))
    sig = np.sqrt(np.diag(np.array(cal.imu["rotation_covariance_rad2"], dtype=float)))
    b_err = np.array(t_imu["gyro_bias_rad_s"], dtype=float) - np.array(cal.imu["gyro_bias_rad_s"], dtype=float)
    b_sig = np.array(cal.imu["gyro_bias_sigma_rad_s"], dtype=float)
    return {"raster_mf_arcsec": raster_to_mf_error_arcsec(R_est, est_items, R_true, true_items),
            "vf_offset_arcsec": float(rotations.angle_rad(D) / ARCSEC_RAD),
            "rot_error_arcsec": (err / ARCSEC_RAD).tolist(), "rot_sigma_arcsec": (sig / ARCSEC_RAD).tolist(),
            "rot_error_total_arcsec": (err_total / ARCSEC_RAD).tolist(),
            "bias_error_rad_s": b_err.tolist(), "bias_sigma_rad_s": b_sig.tolist(),
            "gyro_variance_factor": float(cal.imu["gyro_variance_factor"]), "mode": cal.imu.get("mode")}


def valid_run(r: dict) -> bool:
    """A run file's IMU block has numbers where ``aggregate`` reads them."""
    def nums(v, n):
        return isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                           for x in v)
    try:
        ok = isinstance(r["raster_mf_arcsec"], dict) and nums(list(r["raster_mf_arcsec"].values()),
                                                              len(r["raster_mf_arcsec"]))
        return bool(ok and all(nums(r[k], 3) for k in ("rot_error_arcsec", "rot_error_total_arcsec", "rot_sigma_arcsec",
                                                       "bias_error_rad_s", "bias_sigma_rad_s")))
    except (KeyError, TypeError, AttributeError):
        return False


def _axis_row(quantity, axis, unit, e, s, bounds) -> dict:
    z = e / s
    return {"quantity": quantity, "axis": axis, "camera": "", "unit": unit, "runs": len(e),
            "actual_rms": float(np.sqrt(np.mean(e ** 2))), "actual_mean": float(np.mean(e)),
            "actual_max": float(np.max(np.abs(e))), "predicted_rms": float(np.sqrt(np.mean(s ** 2))),
            "rms_ratio": float(np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(s ** 2))),
            "z_rms": float(np.sqrt(np.mean(z ** 2))), "z_rms_lo95": bounds[0], "z_rms_hi95": bounds[1],
            "within_3sigma": float(np.mean(np.abs(z) < 3)),
            "within_2arcsec": math.nan}


def aggregate(runs: list[dict], ratio_bounds=None) -> dict | None:
    """Over the IMU blocks of successful runs (``run["imu"]``): rows as COLUMNS, None when no run has one.
    ``ratio_bounds(n)``: the 95 % bounds of RMS(e/σ) over n honest runs (montecarlo.rms_ratio_bounds)."""
    blocks = [r["imu"] for r in runs if r.get("status") == "ok" and r.get("imu")]
    if not blocks:
        return None
    bounds = ratio_bounds(len(blocks)) if ratio_bounds else (math.nan, math.nan)
    rows = []
    for cid in blocks[0]["raster_mf_arcsec"]:
        a = np.array([b["raster_mf_arcsec"][cid] for b in blocks])
        rows.append({"quantity": "raster_mf", "axis": "", "camera": cid, "unit": "arcsec", "runs": len(a),
                     "actual_rms": float(np.sqrt(np.mean(a ** 2))), "actual_mean": float(np.mean(a)),
                     "actual_max": float(np.max(a)), "predicted_rms": math.nan, "rms_ratio": math.nan,
                     "z_rms": math.nan, "z_rms_lo95": math.nan, "z_rms_hi95": math.nan, "within_3sigma": math.nan,
                     "within_2arcsec": float(np.mean(a <= RASTER_MF_LIMIT_ARCSEC))})
    for q, key in (("R_vf_mf", "rot_error_arcsec"), ("R_vf_mf_nothing_removed", "rot_error_total_arcsec")):
        for k, ax in enumerate(AXES):
            rows.append(_axis_row(q, ax, "arcsec", np.array([b[key][k] for b in blocks]),
                                  np.array([b["rot_sigma_arcsec"][k] for b in blocks]), bounds))
    for k, ax in enumerate(AXES):
        rows.append(_axis_row("gyro_bias", ax, "rad/s", np.array([b["bias_error_rad_s"][k] for b in blocks]),
                              np.array([b["bias_sigma_rad_s"][k] for b in blocks]), bounds))
    z_rot = np.array([np.array(b["rot_error_arcsec"]) / np.array(b["rot_sigma_arcsec"]) for b in blocks])
    z_tot = np.array([np.array(b["rot_error_total_arcsec"]) / np.array(b["rot_sigma_arcsec"]) for b in blocks])
    z_b = np.array([np.array(b["bias_error_rad_s"]) / np.array(b["bias_sigma_rad_s"]) for b in blocks])
    return {"runs": len(blocks), "rows": rows, "z_rms_bounds95": list(bounds),
            "R_vf_mf_within_3sigma": float(np.mean(np.abs(z_rot) < 3)),
            "R_vf_mf_nothing_removed_within_3sigma": float(np.mean(np.abs(z_tot) < 3)),
            "gyro_bias_within_3sigma": float(np.mean(np.abs(z_b) < 3)),
            "vf_offset_arcsec_rms": float(np.sqrt(np.mean([b["vf_offset_arcsec"] ** 2 for b in blocks]))),
            "gyro_variance_factor_mean": float(np.mean([b["gyro_variance_factor"] for b in blocks]))}


def runs_rows(runs: list[dict]) -> tuple[list[dict], list[str]]:
    """One row per successful run with an IMU block (imu_runs.csv) and its columns."""
    rows, cams = [], []
    for r in runs:
        b = r.get("imu") if r.get("status") == "ok" else None
        if not b:
            continue
        cams = cams or list(b["raster_mf_arcsec"])
        row = {"seed": r["seed"], "vf_offset_arcsec": b["vf_offset_arcsec"],
               "gyro_variance_factor": b["gyro_variance_factor"]}
        row.update({f"raster_mf_arcsec_{c}": v for c, v in b["raster_mf_arcsec"].items()})
        for k, ax in enumerate(AXES):
            row.update({f"rot_error_arcsec_{ax}": b["rot_error_arcsec"][k], f"rot_sigma_arcsec_{ax}": b["rot_sigma_arcsec"][k],
                        f"rot_error_total_arcsec_{ax}": b["rot_error_total_arcsec"][k],
                        f"bias_error_rad_s_{ax}": b["bias_error_rad_s"][k], f"bias_sigma_rad_s_{ax}": b["bias_sigma_rad_s"][k]})
        rows.append(row)
    cols = ["seed", *[f"raster_mf_arcsec_{c}" for c in cams], "vf_offset_arcsec", "gyro_variance_factor",
            *[f"{q}_{ax}" for q in ("rot_error_arcsec", "rot_error_total_arcsec", "rot_sigma_arcsec", "bias_error_rad_s",
                                    "bias_sigma_rad_s")
              for ax in AXES]]
    return rows, cols


def table_text(stats: dict | None) -> str:
    """The IMU lines of the closing table (empty without IMU blocks)."""
    if not stats:
        return ""
    by = {(r["quantity"], r["camera"] or r["axis"]): r for r in stats["rows"]}
    n = stats["runs"]
    L = ["", f"IMU over {n} runs: raster → MF direction RMS over the sensor (″; intrinsics, R_vf_cam and R_vf_mf "
             f"together, no rotation removed)",
         f"{'camera':<8}{'RMS':>9}{'mean':>9}{'max':>9}{'runs ≤ 2″':>12}"]
    for (q, cid), r in by.items():
        if q == "raster_mf":
            L.append(f"{cid:<8}{r['actual_rms']:>9.3f}{r['actual_mean']:>9.3f}{r['actual_max']:>9.3f}"
                     f"{100 * r['within_2arcsec']:>11.0f}%")
    L.append(f"R_vf_mf error per MF axis (″): 'D removed' Log(R_estᵀ Dᵀ R_true), D the estimated VF's offset from the "
             f"true VF (RMS {stats['vf_offset_arcsec_rms']:.2f}″); 'as is' Log(R_estᵀ R_true), nothing removed; "
             f"σ from rotation_covariance_rad2; gyro bias b_true − b_est (rad/s); 95 % bounds of RMS e/σ for an "
             f"honest covariance {stats['z_rms_bounds95'][0]:.2f} … {stats['z_rms_bounds95'][1]:.2f}")
    L.append(f"{'':<20}{'actual RMS':>12}{'pred. RMS':>12}{'act/pred':>10}{'RMS e/σ':>10}{'|e| < 3σ':>10}")
    for q, label, fmt in (("R_vf_mf", "R_vf_mf D removed", ".3f"), ("R_vf_mf_nothing_removed", "R_vf_mf as is", ".3f"),
                          ("gyro_bias", "gyro bias", ".2e")):
        for ax in AXES:
            r = by[(q, ax)]
            L.append(f"{label + ' ' + ax:<20}{r['actual_rms']:>12{fmt}}{r['predicted_rms']:>12{fmt}}"
                     f"{r['rms_ratio']:>10.2f}{r['z_rms']:>10.2f}{100 * r['within_3sigma']:>9.0f}%")
    L.append(f"within 3σ over {3 * n} (runs × axes): R_vf_mf D removed {100 * stats['R_vf_mf_within_3sigma']:.0f} %, "
             f"as is {100 * stats['R_vf_mf_nothing_removed_within_3sigma']:.0f} %, gyro bias "
             f"{100 * stats['gyro_bias_within_3sigma']:.0f} %; gyro variance factor mean "
             f"{stats['gyro_variance_factor_mean']:.2f}")
    return "\n".join(L) + "\n"
