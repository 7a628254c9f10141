"""summary.txt: a calibration's results (results.json's dict) in words, the verdict and the accuracy that
counts first, then the published table's form (io/results.py writes it with the other files)."""

from __future__ import annotations

import numpy as np

from factorgraph_cal.geometry import rotations


def _imu_extra_lines(im: dict) -> list[str]:
    """summary.txt's lines for what the IMU block estimated besides R_vf_mf and the gyro bias."""
    L = []
    if im.get("gyro_outliers"):
        worst = min(im["gyro_outliers"], key=lambda o: o[2])
        L.append(f"  {len(im['gyro_outliers'])} gyro increments down-weighted by the robust loss (the worst: frames "
                 f"{worst[0]}–{worst[1]}, weight {worst[2]:.3f})")
    if im.get("accel_outliers"):
        L.append(f"  {len(im['accel_outliers'])} accelerometer intervals down-weighted by the robust loss")
    if "gyro_scale_ppm" in im:
        L.append("  gyro scale errors " + ", ".join(f"{v:+.2f} ± {s:.2f}" for v, s in
                                                zip(im["gyro_scale_ppm"], im["gyro_scale_sigma_ppm"])) + " ppm (x, y, z)")
    if "time_offset_s" in im:
        L.append(f"  clock offset IMU − frames {1e3 * im['time_offset_s']:+.3f} ± {1e3 * im['time_offset_sigma_s']:.3f} ms")
    if "accel_bias_m_s2" in im:
        L.append("  accelerometer bias " + ", ".join(f"{1e6 * v / 9.80665:+.1f} ± {1e6 * s / 9.80665:.1f}" for v, s in
                                                  zip(im["accel_bias_m_s2"], im["accel_bias_sigma_m_s2"])) + " µg")
    obs = im.get("observability") or {}
    if obs.get("axes"):
        L.append(f"  R_vf_mf's axes ({obs.get('basis', 'marginal')}): "
                 + ", ".join(f"{a['sigma_arcsec']:.2f}″" for a in obs["axes"])
                 + (f"; weak: {len(obs['weak'])} (> {obs['weak_arcsec']:g}″)" if obs.get("weak") else ""))
    return L


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _sigma(value, fmt: str, width: int, held: bool) -> str:
    """A 1σ for the tables: "held" for a held (or defining) value, "—" for none."""
    if held:
        return f"{'held':>{width}}"
    return f"{'—':>{width}}" if value is None else f"{value:>{width}{fmt}}"


def _accuracy_lines(res: dict) -> list[str]:
    """What counts first: each camera's mapping accuracy, and why the per-angle sigmas are larger."""
    cams = res["cameras"]
    est = [c for c in cams if c.get("estimated", True) and c.get("mapping_sigma_arcsec") is not None]
    L = ["mapping accuracy (1σ, raster → VF over the sensor): " + (", ".join(
        f"{c['id']} {c['mapping_sigma_arcsec']:.3f}″" for c in est) or "none estimated")]
    missing = [c["id"] for c in cams if not c.get("estimated", True)]
    if missing:
        L.append(f"NOT ESTIMATED (its stars do not determine it; the values shown are its prior): {', '.join(missing)}")
    im = res.get("imu")
    if im:
        y, sy = im["ypr_deg"], im["ypr_sigma_arcsec"]
        L.append(f"IMU R_vf_mf ({im['mode']}): ψ {y[0]:.5f}° ± {sy[0]:.1f}″, ϑ {y[1]:.5f}° ± {sy[1]:.1f}″, γ {y[2]:.5f}° "
                 f"± {sy[2]:.1f}″; gyro bias " + ", ".join(f"{np.degrees(b) * 3600:.4f}" for b in im["gyro_bias_rad_s"])
                 + f" °/h, the gyros' variance factor {im['gyro_variance_factor']:.3f}")
        L.extend(_imu_extra_lines(im))
    L.extend(rig_lines(res))
    vc = res.get("virtual_camera")
    if vc:
        L.append(f"virtual camera attitude (all cameras, the {vc['R']} brightest stars; 1σ, medians over "
                 f"{vc['n_frames']} frames): {vc['per_frame_sigma_arcsec_median']:.2f}″ per frame (star noise and "
                 f"image motion), {vc['total_sigma_arcsec_median']:.2f}″ with the calibration's part (mostly VF's "
                 "own orientation, common to all frames)")
    if res["intrinsics"] == "estimated" and len(cams) > 1:
        L.append("the per-angle sigmas below are larger: with estimated intrinsics a camera's tilts trade against its "
                 "principal point (1 px ≈ a/F rad), which the mapping includes — the mapping is what counts")
    return L


_REASONS = (("misidentified", "misidentified (wrong ids: the catalog star > 1° from its detection)", "misidentified"),
            ("outlier", "outliers (down-weighted by the robust loss)", "outliers"),
            ("beyond_zenith", "beyond the zenith limit", "beyond the zenith limit"),
            ("duplicate_id", "duplicate ids", "duplicate ids"),
            ("frame_excluded", "in frames left out", "in frames left out"),
            ("camera_excluded", "of cameras left out", "of cameras left out"))


def star_accounting(res: dict) -> dict:
    """The one set of star counts that the summary, the report, the progress line and the README give:
    ``identified`` detections, ``used`` at full weight, ``reasons`` {status: count} of the rest, ``in_fit``
    (the stars the fit saw), ``down_weighted`` (those of them below full weight) and ``misidentified_in_fit``.
    From results.json's ``detections`` (the detection record), else (an older results.json) from its
    counts alone."""
    ex = res["excluded"]
    n_fit, n_down = int(res["n_observations"]), int(res["n_outliers"])
    det = res.get("detections")
    if det:
        by = {k: int(v) for k, v in det["by_status"].items()}
        mis_fit = int(det.get("misidentified_in_fit", 0))
        return {"identified": int(det["identified"]), "used": by.get("used", 0),
                "reasons": {k: by[k] for k, _, _ in _REASONS if by.get(k)}, "in_fit": n_fit,
                "down_weighted": n_down, "misidentified_in_fit": mis_fit}
    reasons = {"outlier": n_down, "beyond_zenith": len(ex["beyond_zenith_limit"]),
               "duplicate_id": len(ex["duplicate_star_ids"])}
    reasons = {k: v for k, v in reasons.items() if v}
    return {"identified": n_fit + reasons.get("beyond_zenith", 0) + reasons.get("duplicate_id", 0),
            "used": n_fit - n_down, "reasons": reasons, "in_fit": n_fit, "down_weighted": n_down,
            "misidentified_in_fit": 0}


def left_out_text(res: dict, short: bool = False) -> str:
    """"7870 of 7912 stars used at full weight; 42 left out or down-weighted: 40 misidentified …, 2 outliers …"."""
    a = star_accounting(res)
    rest = a["identified"] - a["used"]
    text = f"{a['used']} of {a['identified']} stars used at full weight"
    if not rest:
        return text + ", none left out"
    words = {k: (s if short else w) for k, w, s in _REASONS}
    return text + f"; {rest} left out or down-weighted: " + ", ".join(
        f"{n} {words[k]}" for k, n in a["reasons"].items())


def fit_stars_text(res: dict) -> str:
    """The stars line's counts, in the same terms: in the fit, and which of them the robust loss down-weighted."""
    a = star_accounting(res)
    out = a["identified"] - a["in_fit"]
    head = f"{_count(a['in_fit'], 'star')} in the fit" + (f" ({out} of the {a['identified']} left out)" if out else "")
    mis, down = a["misidentified_in_fit"], a["down_weighted"]
    split = (f": {mis} misidentified, {down - mis} outlier{'' if down - mis == 1 else 's'}" if mis and down else "")
    return f"{head}, {down} down-weighted by the robust loss{split}"


SIGMA0_NOTE = ("sigma0: the stars' noise in units of the session's centroid_sigma_px (0.1 px when absent): 1 as "
               "stated, > 1 noisier, < 1 better; the covariances use the estimated noise either way")


def converged_advice(res: dict) -> str:
    """What NOT CONVERGED means, its limit, and what to do."""
    limit = res.get("outer_round_limit") or 15
    return (f"  NOT CONVERGED: the outer loop (noise estimation and robust reweighting) stopped at its limit of "
            f"{limit} rounds per noise phase (one noise level, then by brightness) before it settled; log.txt's "
            "last 'outer' rounds show what still moved. The numbers below are the last round's: usable when those "
            "changes are small. What to do: on a short night (a few frames) try --no-image-motion (σ_c rests on few "
            "frames) or --noise-model single; else look at report.html for a camera or frames that do not fit, or "
            "try a fixed --robust THRESH_PX; fgcal calibrate --strict exits 1 here")


def verdict_lines(res: dict) -> list[str]:
    """The one verdict line a newcomer reads first — converged or not, the adequacy verdict, the residuals
    against the stated noise, the stars left out and why — then, when something is wrong, what to do."""
    ad = res.get("adequacy")
    conv = res.get("converged", True)
    state = "converged" if conv else "NOT CONVERGED"
    sigma0 = f"residuals {res['sigma0']:.2f}× the stated centroid noise (sigma0)"
    stars = left_out_text(res, short=True)
    if not ad:
        word, why = "NOT TESTED", "no adequacy tests were made"
    elif not ad["tests"]:
        word, why = "NOT TESTED", ("the night has too few stars for the adequacy tests (each camera needs 50 over "
                                   "its sensor and in time, each half of the night 100): the mapping accuracy "
                                   "below holds only if the model is right")
    elif ad["verdict"] == "adequate":
        word, why = "ADEQUATE", f"the model explains the residuals to their noise ({len(ad['tests'])} tests pass)"
    else:
        failed = [t for t in ad["tests"] if t["log10_p_value"] < np.log10(ad["level"])]
        word, why = "INADEQUATE", f"{len(failed)} of {len(ad['tests'])} tests fail: {ad['advice']}"
    L = [f"verdict: {word}, {state} — {why}; {sigma0}; {stars}"]
    if ad and ad["tests"] and ad["verdict"] != "adequate":
        L.append("  the mapping accuracy below holds only inside the model; tests that failed: " + ", ".join(
            f"{t['name']}{' ' + t['camera'] if t.get('camera') and t['camera'] not in t['name'] else ''} "
            f"(χ² {t['statistic']:.0f} on {t['dof']})" for t in ad["tests"] if t["log10_p_value"] < np.log10(ad["level"])))
    if not conv:
        L.append(converged_advice(res))
    return L


def rig_lines(res: dict) -> list[str]:
    """The rig model and each camera's change terms and clock offset, in the summary's units (ppm, ″, ms)."""
    rig = res.get("rig")
    if not rig:
        return []
    L = []
    kind = rig.get("model")
    if kind in ("temperature", "time"):
        per, unit = ("k", "K") if kind == "temperature" else ("hour", "h")
        sec = "thermal" if kind == "temperature" else "drift"
        ref = (f"T0 = {rig['reference']:.2f} °C" if kind == "temperature" else f"t0 = {rig['reference']}")
        L.append(f"rig model {kind} (every value above and below at {ref}):")
        for c in res["cameras"]:
            t = c.get(sec)
            if not t:
                continue
            sa = t.get(f"focal_length_ppm_per_{per}_sigma")
            rot = t[f"rotation_rad_per_{per}"]
            rs = t.get(f"rotation_rad_per_{per}_sigma") or [None] * 3
            rot_txt = ("" if all(x is None for x in rs) else ", rotation " + ", ".join(
                f"{v / np.radians(1 / 3600):+.3f} ± {sv / np.radians(1 / 3600):.3f}" for v, sv in zip(rot, rs)
                if sv is not None) + f" ″/{unit} (x, y, z)")
            curv = ""
            if t.get(f"focal_length_ppm_per_{per}2") is not None:
                curv = (f"; curvature F {t[f'focal_length_ppm_per_{per}2']:+.2f} ± "
                        f"{t.get(f'focal_length_ppm_per_{per}2_sigma') or 0:.2f} ppm/{unit}²")
            L.append(f"  {c['id']}: F {t[f'focal_length_ppm_per_{per}']:+.2f} ± {sa or 0:.2f} ppm/{unit}{rot_txt}{curv}")
    offs = [c for c in res["cameras"] if c.get("time_offset_estimated")]
    if offs:
        L.append("time offsets (mid-exposure − frame time): " + ", ".join(
            f"{c['id']} {1e3 * c['time_offset_s']:+.1f} ± {1e3 * c['time_offset_sigma_s']:.1f} ms" for c in offs)
            + f" ({next(c['id'] for c in res['cameras'] if c['id'] == res['reference_camera'])} held: "
              "one with the frame attitudes)")
    for note in rig.get("notes", []):
        if note.startswith("time offsets held"):
            L.append(note)
    return L


def summary_text(res: dict) -> str:
    """The accuracy that counts first (each camera's mapping sigma, and why the angles' sigmas are
    larger); then the published table's form: per camera ψ, ϑ, γ ± 1σ, intrinsics ± 1σ ("held" for held
    values), residuals, outliers, exclusions, EOP; a camera not estimated is marked so."""
    L = []
    L.append(f"factorgraph_cal calibration of session {res['session']!r}")
    L.extend(verdict_lines(res))
    L.extend(_accuracy_lines(res))
    L.append(f"mode {res['mode']}, astrometry model {res['model']}, intrinsics {res['intrinsics']}, "
             f"reference camera {res['reference_camera']}")
    thr = "off" if res["robust_threshold_px"] is None else f"{res['robust_threshold_px']:.4f} px"
    sc = res["image_motion_sigma_arcsec"]
    motion = ("not estimable with one camera (it moves with the frame's attitude)" if sc is None and
              len(res["cameras"]) == 1 else "not modelled" if sc is None else f"{sc:.3f}″")
    L.append(f"{fit_stars_text(res)} (robust threshold {thr}), sigma0 {res['sigma0']:.4f}, image motion σ_c "
             f"{motion}, {_count(res['iterations'], 'LM iteration')}"
             + ("" if res.get("converged", True) else " — NOT CONVERGED (see the verdict)"))
    L.append(f"residual RMS per axis: {res['residual_rms_before_px']:.4f} px before, "
             f"{res['residual_rms_after_px']:.4f} px after")
    L.extend(_noise_lines(res))
    L.append("")
    L.append(f"{'camera':<8} {'ψ (deg)':>13} {'±″':>7} {'ϑ (deg)':>13} {'±″':>7} {'γ (deg)':>13} {'±″':>7} "
             f"{'mapping ±″':>11} {'stars':>6} {'RMS px':>8}")
    for c in res["cameras"]:
        y, s = c["ypr_deg"], c["ypr_sigma_arcsec"] or [None] * 3
        ref = c["id"] == res["reference_camera"]  # its orientation is VF's definition (identity): not a sigma
        rms = "—" if c["residual_rms_px"] is None else f"{c['residual_rms_px']:.4f}"
        L.append(f"{c['id']:<8} " + " ".join(f"{y[k]:>13.6f} {_sigma(s[k], '.2f', 7, ref)}" for k in range(3))
                 + f" {_sigma(c['mapping_sigma_arcsec'], '.3f', 11, False)} {c['n_stars']:>6} {rms:>8}"
                 + ("" if c.get("estimated", True) else "  not estimated (prior)"))
    L.append("")
    L.append(f"{'camera':<8} {'F (mm)':>12} {'±':>8} {'x0 (px)':>10} {'±':>6} {'y0 (px)':>10} {'±':>6} "
             f"{'k1':>10} {'±':>8} {'k2':>9} {'±':>7}")
    for c in res["cameras"]:
        sd = np.sqrt(np.maximum(np.diag(np.array(c["covariance"]))[3:], 0))
        held = [res["intrinsics"] == "fixed" or sd[k] == 0 for k in range(5)]
        L.append(f"{c['id']:<8} {c['focal_length_mm']:>12.5f} {_sigma(sd[0], '.5f', 8, held[0])} "
                 f"{c['principal_point_px'][0]:>10.3f} {_sigma(sd[1], '.3f', 6, held[1])} "
                 f"{c['principal_point_px'][1]:>10.3f} {_sigma(sd[2], '.3f', 6, held[2])} "
                 f"{c['radial_distortion'][0]:>10.6f} {_sigma(sd[3], '.6f', 8, held[3])} "
                 f"{c['radial_distortion'][1]:>9.4f} {_sigma(sd[4], '.4f', 7, held[4])}"
                 + ("" if c.get("estimated", True) else "  not estimated (prior)"))
    if res.get("intrinsic_step_rms_px"):
        L.append("")
        L.append("sequential mode, residual RMS after the intrinsic step: " + ", ".join(
            f"{k} {v:.4f} px" for k, v in res["intrinsic_step_rms_px"].items()))
    ex = res["excluded"]
    L.append("")
    L.append(f"excluded before the fit: {_count(len(ex['beyond_zenith_limit']), 'star')} beyond the zenith limit, "
             f"{_count(len(ex['duplicate_star_ids']), 'duplicate id')}, "
             f"{_count(len(ex['frames_with_too_few_stars']), 'frame')} with too few stars, "
             + (f"{_count(len(ex['frames_all_stars_rejected']), 'frame')} whose every star was rejected "
                f"({', '.join(map(str, ex['frames_all_stars_rejected'][:10]))}), "
                if ex.get("frames_all_stars_rejected") else "")
             + f"cameras without stars: {', '.join(ex['cameras_without_stars']) or 'none'}")
    if res["outliers"]:
        shown = "; ".join(f"frame {f} {c} {s}" for f, c, s in res["outliers"][:20])
        L.append(f"down-weighted stars: {shown}{' …' if len(res['outliers']) > 20 else ''}")
    e = res["earth_orientation"]
    L.append(f"Earth orientation: {e['source']}; UT1−UTC {e['dut1_s'][0]:+.5f} … {e['dut1_s'][1]:+.5f} s, "
             f"xp {e['xp_arcsec'][0]:.4f} … {e['xp_arcsec'][1]:.4f}″, yp {e['yp_arcsec'][0]:.4f} … "
             f"{e['yp_arcsec'][1]:.4f}″")
    L.extend(family_lines(res.get("families", [])))
    L.append("mapping ±″: RMS over the sensor of the direction error that the joint covariance implies, "
             "with the rotation common to all cameras (VF) removed; held: a value held, not estimated (or VF's "
             "definition, the reference camera's orientation)")
    L.append(SIGMA0_NOTE)
    return "\n".join(L) + "\n"


def _noise_lines(res: dict) -> list[str]:
    """The star noise per camera: σ per axis from the brightest to the faintest class (noise model)."""
    L = []
    for c in res["cameras"]:
        nm = c.get("noise_model")
        if not nm or not nm.get("sigma_px"):
            continue
        sig = [x for x in nm["sigma_px"] if x is not None]
        if not sig:
            continue
        if len(sig) == 1:
            L.append(f"star noise {c['id']}: {sig[0]:.3f} px per axis, one level for all stars")
        else:
            by = "flux" if nm["brightness"] == "flux" else "catalog magnitude"
            L.append(f"star noise {c['id']}: {sig[-1]:.3f} px per axis (brightest class) … {sig[0]:.3f} px "
                     f"(faintest), {len(sig)} classes of 1 mag by {by}")
    return L


def family_lines(fams) -> list[str]:
    """Per extra factor family: its variables ± 1σ (a rotation as ψ, ϑ, γ with ″), χ² per residual and
    its noise scale."""
    L = []
    for f in fams:
        L.append("")
        own = "estimated (its own variance component)" if f["own_variance_component"] else "as stated"
        L.append(f"family {f['name']}: {f['n_residuals']} residuals, χ² {f['chi2']:.1f}, noise scale "
                 f"{f['noise_scale']:.4f} ({own})")
        sd = np.sqrt(np.maximum(np.diag(np.array(f["covariance"], dtype=float)), 0))
        k = 0
        for v in f["variables"]:
            val, n = np.array(v["value"], dtype=float), len(v["components"])
            if val.shape == (3, 3):
                y = rotations.ypr_deg_from_matrix(val)
                s = rotations.ypr_sigma_arcsec(val, np.array(f["covariance"], dtype=float)[k:k + 3, k:k + 3])
                L.append(f"  {v['name']}: ψ {y[0]:.6f}° ± {s[0]:.2f}″, ϑ {y[1]:.6f}° ± {s[1]:.2f}″, "
                         f"γ {y[2]:.6f}° ± {s[2]:.2f}″")
            else:
                L.append(f"  {v['name']}: " + ", ".join(f"{c} {x:.6g} ± {e:.2g}" for c, x, e in
                                                       zip(v["components"], val.ravel(), sd[k:k + n])))
            k += n
    return L
