"""The published configuration study (method.md §7, the source's figures 2 and 3).

For every non-empty subset of cameras and R = 4 … 17, in every frame: the
Wahba attitude from the R brightest stars of the subset *together*, against the
calibrated per-frame attitude ψ_n; ``θ_X`` = angle of ``R̂ᵀ R_ψ`` per frame and
``σ_X(R) = sqrt(mean θ_X²)``.  The prediction of that difference from the same
calibration: the subset's and the all-star attitudes share stars and
calibration, so

    P(θ_sub − θ_all) ≈ (P_fl + P_im)_sub − (P_fl + P_im)_all + (J_sub − J_all) P_cal (J_sub − J_all)ᵀ

(nested weighted least squares; J the calibration Jacobians of virtual_camera.error_model).

On a simulated session the study can also be taken against the truth (``truth_reference``): θ_X the
angle of ``R̂ᵀ R_true D``, D the one constant rotation between the true and the estimated VF, predicted by

    P(θ_sub − mean_n θ_all) ≈ (P_fl + P_im)_sub + (J_sub − J̄_all) P_cal (J_sub − J̄_all)ᵀ

(D absorbs the calibration error's mean effect on the frames' attitudes, J̄_all δc; ψ_n's own noise,
averaged over the frames, is left out). Nested estimates share their errors, so the difference to ψ_n
has the variance Var(sub) − Var(ψ_n) and is not the error of the subset where ψ_n is not much better
than the subset — the case for the multi-camera configurations at ≈ 1″.

The stars are ``virtual_camera.frame_stars``: on the calibrated session the calibration's detection
record (residuals.csv, status ``used``: the misidentified, duplicate-id, beyond-zenith and outlier
stars the calibration excluded stay excluded, no astrometry is run again); on another session one run
of the astrometry under the same rules; the commands screen them first (analysis/consensus.py). On another
night than the calibrated one the calibration's ψ_n are not this night's attitudes: ψ_n is then the
virtual camera's own attitude from all the frame's stars (``reference_attitudes``), which the prediction
above already describes (the all-star attitude is what it calls ψ_n).
"""

from __future__ import annotations

import csv
import io
import itertools
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.tables import SessionError

R_RANGE = range(4, 18)


def configurations(camera_ids) -> list[tuple[str, ...]]:
    ids = list(camera_ids)
    return [c for k in range(1, len(ids) + 1) for c in itertools.combinations(ids, k)]


def _difference_variance(vc, sub_parts, all_parts) -> float:
    P = (sub_parts["fluctuation"] + sub_parts["image_motion"] - all_parts["fluctuation"] - all_parts["image_motion"])
    dJ = sub_parts["calibration_jacobian"] - all_parts["calibration_jacobian"]
    P = P + dJ @ vc.covariance @ dJ.T
    return max(float(np.trace(P)), 0.0)


def _truth_variance(vc, sub_parts, J_mean_all) -> float:
    P = sub_parts["fluctuation"] + sub_parts["image_motion"]
    dJ = sub_parts["calibration_jacobian"] - J_mean_all
    return max(float(np.trace(P + dJ @ vc.covariance @ dJ.T)), 0.0)


REFERENCES = ("calibrated", "truth")


def reference_attitudes(vc: vcm.VirtualCamera, session, stars: dict) -> dict:
    """ψ_n per frame: the calibration's per-frame attitudes on the calibrated night (``vc.frames`` itself),
    else the virtual camera's attitude from all the frame's stars."""
    if vc.is_calibrated_session(session):
        return vc.frames
    out = {}
    for f, fs in stars.items():
        a = vcm.attitude_of(vc, fs)
        if a is not None:
            out[f] = a[0]
    return out


def truth_reference(session, vc: vcm.VirtualCamera, psi: dict | None = None) -> tuple[dict, float]:
    """The simulator's true attitudes carried into the estimated VF, ``{frame: R_true,n D}``, and D's angle (″).

    ``D`` is the rotation nearest to ``Σ_n R_true,nᵀ R_ψ,n`` (SVD): the one constant rotation between the
    true VF and the VF the calibration defines (through the reference camera's estimated orientation and
    principal point), which every configuration shares and which no attitude can see. ``psi``: the ψ_n
    (reference_attitudes; default the calibration's ``vc.frames``)."""
    psi = vc.frames if psi is None else psi
    truth_file = Path(session.path or ".") / "truth.toml"
    if session.truth is None:
        raise SessionError(truth_file, "", "the study against the truth needs a simulated session (truth.toml, "
                                           "as fgcal simulate writes it); this session has none")
    R_true = {tf.frame: np.asarray(tf.R_enu_vf) for tf in session.truth.frames}
    common = [f for f in psi if f in R_true]
    if not common:
        raise SessionError(truth_file, "frames", "no frame of the calibration has a true attitude")
    U, _, Vt = np.linalg.svd(sum(R_true[f].T @ psi[f] for f in common))
    D = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return {f: R_true[f] @ D for f in common}, rotations.angle_rad(D) / vcm.ARCSEC_RAD


def run_study(vc: vcm.VirtualCamera, stars: dict, r_range=R_RANGE, keep_theta_for=5, selection="brightest",
              truth: dict | None = None, psi: dict | None = None):
    """Rows ``{configuration, R, n_frames, sigma_arcsec, predicted_sigma_arcsec}`` and, for
    ``R = keep_theta_for``, θ_X per frame and configuration (figure 3b). ``selection``: which R stars
    (virtual_camera.select_stars; the published rule is ``brightest``). ``truth``: None for the published
    reference ψ_n, or ``truth_reference(...)[0]`` for the error against the true attitudes. ``psi``: the ψ_n
    (reference_attitudes; default the calibration's ``vc.frames``)."""
    rows, theta_series = [], {}
    all_parts = {}
    for f, fs in stars.items():
        a = vcm.attitude_of(vc, fs)
        if a is not None:
            all_parts[f] = a[1]
    reference = (vc.frames if psi is None else psi) if truth is None else truth
    if truth is not None:
        J_mean_all = np.mean([all_parts[f]["calibration_jacobian"] for f in all_parts if f in truth], axis=0)
    for conf in configurations(vc.cameras):
        for R in r_range:
            th, pred, frames = [], [], []
            for f, fs in stars.items():
                if f not in reference or f not in all_parts:
                    continue
                a = vcm.attitude_of(vc, fs, conf, R, selection)
                if a is None:
                    continue
                R_hat, parts, _ = a
                th.append(rotations.angle_rad(R_hat.T @ reference[f]))
                pred.append(_difference_variance(vc, parts, all_parts[f]) if truth is None
                            else _truth_variance(vc, parts, J_mean_all))
                frames.append(f)
            if not th:
                continue
            th = np.array(th)
            rows.append({"configuration": "+".join(conf), "R": R, "n_frames": len(th),
                         "sigma_arcsec": float(np.sqrt(np.mean(th**2))) / vcm.ARCSEC_RAD,
                         "predicted_sigma_arcsec": float(np.sqrt(np.mean(pred))) / vcm.ARCSEC_RAD})
            if R == keep_theta_for:
                theta_series["+".join(conf)] = (np.array(frames), th / vcm.ARCSEC_RAD)
    return rows, theta_series


SUMMARY_R = range(6, 18)


def configuration_summary(sigma: dict, cameras, r_range=SUMMARY_R) -> dict:
    """The source's two claims in numbers, from ``sigma[(configuration, R)]`` (σ_X, ″) over ``r_range``:

    * ``gain`` — the smallest, over R, of (best single camera) / (worst multi-camera configuration),
      with its ``R``, ``single`` and ``multi``;
    * ``excess`` — the largest σ_X(partial) / σ_X(all cameras) − 1 over the multi-camera
      configurations short of all cameras (the pairs, for three cameras), with its ``R`` and
      ``configuration``; ``None`` with fewer than three cameras.
    """
    confs = ["+".join(c) for c in configurations(cameras)]
    singles, multi, everything = confs[:len(cameras)], confs[len(cameras):], "+".join(cameras)
    out = {"gain": None, "excess": None}
    if multi:
        g = [(min(sigma[c, R] for c in singles) / max(sigma[c, R] for c in multi), R,
              min(singles, key=lambda c: sigma[c, R]), max(multi, key=lambda c: sigma[c, R]))
             for R in r_range if all((c, R) in sigma for c in singles + multi)]
        if g:
            v, R, single, worst = min(g)
            out["gain"] = {"value": v, "R": R, "single": single, "multi": worst}
    partial = [c for c in multi if c != everything]
    e = [(sigma[c, R] / sigma[everything, R] - 1, R, c) for c in partial for R in r_range
         if (c, R) in sigma and (everything, R) in sigma]
    if e:
        v, R, c = max(e)
        out["excess"] = {"value": v, "R": R, "configuration": c}
    return out


def study_csv(rows) -> str:
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, ["configuration", "R", "n_frames", "sigma_arcsec", "predicted_sigma_arcsec"],
                       lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({**r, "sigma_arcsec": f"{r['sigma_arcsec']:.4f}",
                    "predicted_sigma_arcsec": f"{r['predicted_sigma_arcsec']:.4f}"})
    return buf.getvalue()


def table_lines(rows, r_show=(5, 10, 17)) -> list[str]:
    """The printed table: per configuration ``σ_X/predicted`` (″) at R = ``r_show``; the columns are as wide
    as their widest cell plus two spaces, so that no two run together whatever the numbers."""
    table = {(r["configuration"], r["R"]): r for r in rows}
    confs = list(dict.fromkeys(r["configuration"] for r in rows))

    def num(v, digits):
        return f"{v:.{digits}f}" if abs(v) < 1e4 else f"{v:.4g}" if abs(v) >= 1e9 else f"{v:.0f}"

    cells = {(c, R): (f"{num(table[c, R]['sigma_arcsec'], 2)}/{num(table[c, R]['predicted_sigma_arcsec'], 1)}"
                      if (c, R) in table else "—") for c in confs for R in r_show}
    w0 = max([len("configuration")] + [len(c) for c in confs]) + 2
    width = {R: max([len(f"R={R}")] + [len(cells[c, R]) for c in confs]) + 2 for R in r_show}
    lines = [f"{'configuration':<{w0}}" + "".join(f"{'R=' + str(R):>{width[R]}}" for R in r_show)
             + "   (σ_X ″ / predicted)"]
    lines += [f"{c:<{w0}}" + "".join(f"{cells[c, R]:>{width[R]}}" for R in r_show) for c in confs]
    return lines


def star_residuals_arcsec(vc: vcm.VirtualCamera, stars: dict, psi: dict | None = None):
    """Figure 2: per-star residual angles (″) after the intrinsic calibration (each camera with its
    own per-frame Wahba attitude) and after the relative orientation (the common ψ_n: ``psi``, default the
    calibration's ``vc.frames``)."""
    psi = vc.frames if psi is None else psi
    own, common = [], []
    for f, fs in stars.items():
        if f not in psi:
            continue
        for cid in np.unique(fs.camera):
            m = fs.camera == cid
            if m.sum() < 3:
                continue
            e_cam = vc.directions_vf(cid, fs.x_px[m], fs.y_px[m], fs.u_of(cid)) @ vc.cameras[cid].R_vf_cam  # camera frame
            R_own = rotations.solve_wahba(e_cam, fs.s_enu[m])  # R_enu_cam of this camera alone
            own.append(_angles(e_cam @ R_own.T, fs.s_enu[m]))
            common.append(_angles(vc.directions_vf(cid, fs.x_px[m], fs.y_px[m], fs.u_of(cid)) @ psi[f].T, fs.s_enu[m]))
    return np.concatenate(own) / vcm.ARCSEC_RAD, np.concatenate(common) / vcm.ARCSEC_RAD


def _angles(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def figures(rows, theta_series, residuals, out_dir, selection="brightest", reference="calibrated") -> list:
    """figure3.png (a: σ_X(R) per configuration; b: θ_X per frame at R = 5) and figure2.png."""
    import matplotlib  # deferred: the figures alone need it, and it is slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for conf in dict.fromkeys(r["configuration"] for r in rows):
        rr = [r for r in rows if r["configuration"] == conf]
        style = "-o" if "+" in conf else "--s"
        ax_a.semilogy([r["R"] for r in rr], [r["sigma_arcsec"] for r in rr], style, ms=3, label=conf)
    ax_a.set_xlabel("R (brightest stars of the configuration)" if selection == "brightest"
                    else "R (stars of the configuration, the cameras taking turns)")
    ax_a.set_ylabel("σ_X (″)")
    ax_a.set_title("a) attitude error against the " + ("calibrated ψ_n" if reference == "calibrated"
                                                      else "true attitudes (VF offset removed)"))
    ax_a.grid(True, which="both", alpha=0.3)
    ax_a.legend(fontsize=8)
    for conf, (frames, th) in theta_series.items():
        ax_b.plot(frames, th, ".", ms=3, label=conf)
    ax_b.set_xlabel("frame")
    ax_b.set_ylabel("θ_X (″), R = 5")
    ax_b.set_title("b) per-frame error at R = 5")
    ax_b.grid(True, alpha=0.3)
    fig.tight_layout()
    p3 = out_dir / "figure3.png"
    fig.savefig(p3, dpi=110)
    plt.close(fig)
    written.append(p3)
    own, common = residuals
    fig, ax = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for a, data, title in ((ax[0], own, "after the intrinsic calibration (own attitudes)"),
                           (ax[1], common, "after the relative orientation (common ψ_n)")):
        a.plot(data, ".", ms=1.5)
        a.set_title(f"{title}: RMS {np.sqrt(np.mean(data**2)):.2f}″")
        a.set_xlabel("star")
        a.grid(True, alpha=0.3)
    ax[0].set_ylabel("residual angle (″)")
    fig.tight_layout()
    p2 = out_dir / "figure2.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    written.append(p2)
    return written
