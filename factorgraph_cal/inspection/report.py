"""The calibration report: ``report.html``, self-contained (PNG plots embedded as base64).

Reads only an output directory of ``fgcal calibrate``: ``results.json``, ``residuals.csv`` (the
calibration's detection record, residuals.py: one row per identified detection with its weight and
status; a file of an earlier version, without weights or the status ``misidentified``, is read too),
``gyro_residuals.csv`` for a session with an IMU (inspection/gyro.py) and, when ``fgcal study`` has
written them, ``study/figure2.png`` and ``study/figure3.png``.
Contents, in the order a navigation engineer signs a calibration off:

* summary (session, mode, σ0, residual RMS before and after, outliers, exclusions, the detections
  per status of the record);
* the parameter table with 1σ (every number is also in a ``data-value`` attribute, full precision);
* with an IMU: R_vf_mf, the gyro bias, the gyros' variance factor, the observability axes, the
  gyro-increment residuals over time and per turn (inspection/gyro.py);
* per camera: residual quiver over the sensor (arrows from the predicted to the measured position,
  ideal-plane residual m − q, scaled up; binned means bold) and the coverage map;
* residual histograms; residual RMS against radius, magnitude and time; per-frame RMS against UTC;
* the correlation matrix of each camera's [rotation, intrinsics];
* figures 2 and 3 of the configuration study when present;
* the down-weighted and the misidentified stars by frame, camera and id;
* the Earth orientation and software versions used.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from factorgraph_cal.estimation.detections import (
    MISIDENTIFIED_DEG,
    RESIDUALS_FILE,
    DetectionTable,
    OutputError,
    per_frame_rms_px,
    read_residuals,
)
from factorgraph_cal.estimation import noise
from factorgraph_cal.inspection import gyro as gyro_section
from factorgraph_cal.io.atomic import staged_file
from factorgraph_cal.io.results import ResultsError, read_results, software_versions
from factorgraph_cal.io.summary import family_lines, fit_stars_text, left_out_text

REPORT_FILE = "report.html"
STUDY_FIGURES = (("figure2", "study/figure2.png", "Figure 2 of the configuration study: per-star residual angles "
                  "after the intrinsic calibration and after the relative orientation"),
                 ("figure3", "study/figure3.png", "Figure 3 of the configuration study: σ_X(R) per camera "
                  "configuration and θ_X per frame at R = 5"))
ROT_NAMES = ("rot_x", "rot_y", "rot_z")
INTR_NAMES = ("F_mm", "x0_px", "y0_px", "k1", "k2")
DPI = 90


# ============================================================================ inputs


def load_output(out_dir) -> tuple[dict, DetectionTable]:
    """results.json and residuals.csv of ``out_dir``; a clear error naming the file when either is
    missing or not what fgcal calibrate writes."""
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: not a directory; expected the output directory of fgcal calibrate")
    rp = out / "results.json"
    if not rp.exists():
        raise FileNotFoundError(f"{rp}: not found; expected the results.json that fgcal calibrate writes "
                                f"(is {out} a calibration output?)")
    try:
        res = read_results(rp)
    except ResultsError as exc:
        raise OutputError(str(exc)) from None
    table = read_residuals(out / RESIDUALS_FILE)
    return res, table


# ============================================================================ plots


def _plt():
    import matplotlib  # deferred: only the plots need it, and it is slow to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    _plt().close(fig)
    return buf.getvalue()


def _nice(x: float) -> float:
    """The 1-2-5 number nearest below ``x`` (> 0)."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    e = np.floor(np.log10(x))
    m = x / 10**e
    return float((5 if m >= 5 else 2 if m >= 2 else 1) * 10**e)


def quiver_png(cam: dict, t: DetectionTable) -> bytes:
    """Residual arrows over the sensor: per star (coloured by |e|), binned means (black, 10× longer)."""
    plt = _plt()
    W, H = cam["width_px"], cam["height_px"]
    used = t.status == "used"
    out = t.status == "outlier"
    fig, ax = plt.subplots(figsize=(6.4, 6.0 * H / W + 0.6))
    norm = t.norm_px[used]
    ref = _nice(float(np.percentile(norm, 90))) if used.any() else 0.1
    scale = 0.04 * W / ref  # an arrow of length `ref` px spans 4 % of the sensor width
    if used.any():
        q = ax.quiver(t.x_pred_px[used], t.y_pred_px[used], t.ex_px[used] * scale, t.ey_px[used] * scale, norm,
                      angles="xy", scale_units="xy", scale=1, cmap="viridis", width=0.002)
        fig.colorbar(q, ax=ax, fraction=0.046, pad=0.02, label="|residual| (px)")
        ax.quiverkey(q, 0.12, 1.03, ref * scale, f"{ref:g} px (star)", labelpos="E", coordinates="axes",
                     color="tab:green")
        # binned means: 8 × 8 cells, 10× the scale, where a cell holds ≥ 5 stars
        nb = 8
        ix = np.clip((t.x_px[used] + 0.5) / W * nb, 0, nb - 1).astype(int)
        iy = np.clip((t.y_px[used] + 0.5) / H * nb, 0, nb - 1).astype(int)
        cx, cy, mx, my = [], [], [], []
        for a in range(nb):
            for b in range(nb):
                m = (ix == a) & (iy == b)
                if m.sum() >= 5:
                    cx.append((a + 0.5) * W / nb - 0.5)
                    cy.append((b + 0.5) * H / nb - 0.5)
                    mx.append(np.mean(t.ex_px[used][m]))
                    my.append(np.mean(t.ey_px[used][m]))
        if cx:
            qm = ax.quiver(cx, cy, np.array(mx) * 10 * scale, np.array(my) * 10 * scale, angles="xy",
                           scale_units="xy", scale=1, color="black", width=0.006)
            ax.quiverkey(qm, 0.62, 1.03, ref / 10 * 10 * scale, f"{ref / 10:g} px (cell mean)", labelpos="E",
                         coordinates="axes")
    if out.any():
        ax.plot(t.x_px[out], t.y_px[out], "x", color="red", ms=6, label=f"outliers ({int(out.sum())})")
    mis = t.status == "misidentified"  # at the measured centroid: the catalog star lies far off
    if mis.any():
        ax.plot(t.x_px[mis], t.y_px[mis], "+", color="magenta", ms=8, label=f"misidentified ({int(mis.sum())})")
    if out.any() or mis.any():
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)  # raster y down
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(f"{cam['id']}: residuals m − q over the sensor, {int(used.sum())} stars", pad=22, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def coverage_png(cam: dict, t: DetectionTable) -> bytes:
    """Where the used stars fell: counts per cell of a 16 × 16 grid over the sensor."""
    plt = _plt()
    W, H = cam["width_px"], cam["height_px"]
    used = t.status == "used"
    nb = 16
    counts, xe, ye = np.histogram2d(t.x_px[used], t.y_px[used], bins=nb, range=[[-0.5, W - 0.5], [-0.5, H - 0.5]])
    fig, ax = plt.subplots(figsize=(6.0, 5.6 * H / W + 0.6))
    im = ax.imshow(counts.T, origin="upper", extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="magma",
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="stars per cell")
    empty = int(np.sum(counts == 0))
    ax.set_title(f"{cam['id']}: coverage, {int(used.sum())} stars; {empty} of {nb * nb} cells empty", fontsize=10)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    fig.tight_layout()
    return _png(fig)


def histograms_png(cams: list[dict], t: DetectionTable) -> bytes:
    plt = _plt()
    fig, axes = plt.subplots(1, len(cams), figsize=(4.2 * len(cams), 3.4), squeeze=False)
    for ax, cam in zip(axes[0], cams):
        m = (t.status == "used") & (t.camera == cam["id"])
        ex, ey = t.ex_px[m], t.ey_px[m]
        lim = float(np.percentile(np.abs(np.concatenate([ex, ey])), 99.5)) if m.any() else 1.0
        bins = np.linspace(-lim, lim, 41)
        ax.hist(ex, bins, histtype="step", label=f"x: RMS {np.sqrt(np.mean(ex**2)):.4f} px")
        ax.hist(ey, bins, histtype="step", label=f"y: RMS {np.sqrt(np.mean(ey**2)):.4f} px")
        ax.set_title(f"{cam['id']} ({int(m.sum())} stars)", fontsize=10)
        ax.set_xlabel("residual (px)")
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("stars")
    fig.tight_layout()
    return _png(fig)


def _binned_rms(x, ex, ey, nbins=12):
    if len(x) < 2:
        return np.zeros(0), np.zeros(0)
    edges = np.quantile(x, np.linspace(0, 1, nbins + 1))
    cx, r = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (x >= a) & (x <= b)
        if m.sum() >= 3:
            cx.append(np.median(x[m]))
            r.append(np.sqrt(np.mean((ex[m] ** 2 + ey[m] ** 2) / 2)))
    return np.array(cx), np.array(r)


def noise_png(cams: list[dict]) -> bytes:
    """The star noise by brightness per camera (results.json's noise_model): each 1-mag class's measured
    σ at its centre (points) and the interpolation the calibration used between them (lines)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    kind = "flux"
    for k, cam in enumerate(cams):
        nm = cam.get("noise_model")
        if not nm:
            continue
        m = noise.NoiseModel.from_dict(nm)
        kind = m.kind
        c = np.array(m.centres, dtype=float)
        c = c[np.isfinite(c)]
        if not len(c):
            continue
        b = np.geomspace(c.min() / 2, c.max() * 2, 200)
        ax.plot(b, m.sigma_of(b), "-", color=f"C{k}", label=f"{cam['id']} model")
        ax.plot(m.centres, m.sigma_px, "o", ms=4, color=f"C{k}", label=f"{cam['id']} measured per class")
    ax.set_xscale("log")
    ax.set_xlabel("flux (ADU)" if kind == "flux" else "10^(−0.4 Hp)")
    ax.set_ylabel("star noise σ per axis (px)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _png(fig)


def against_png(cams: list[dict], t: DetectionTable, column: str, xlabel: str) -> bytes:
    """|residual| per star (dots) and the RMS per axis in bins of equal counts (lines), per camera."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    for k, cam in enumerate(cams):
        m = (t.status == "used") & (t.camera == cam["id"])
        x = getattr(t, column)[m]
        color = f"C{k}"
        ax.plot(x, t.norm_px[m], ".", ms=1.5, alpha=0.25, color=color)
        bx, br = _binned_rms(x, t.ex_px[m], t.ey_px[m])
        ax.plot(bx, br, "-o", ms=3, color=color, label=f"{cam['id']} RMS per axis")
    used_norm = t.norm_px[t.status == "used"]
    top = 1.2 * float(np.percentile(used_norm, 99.5)) if len(used_norm) else 1.0
    ax.set_ylim(0, top)
    out = t.status == "outlier"
    if out.any():  # misidentified stars lie far off: those beyond the axis are drawn at its top
        above = int(np.sum(t.norm_px[out] > top))
        ax.plot(getattr(t, column)[out], np.minimum(t.norm_px[out], 0.97 * top), "^", color="red", ms=4,
                label=f"outliers ({int(out.sum())}; {above} beyond the axis, at its top)")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("|residual| (px)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _png(fig)


def positions_png(res: dict, against: str) -> bytes:
    """Each position calibrated alone (results.json adequacy.positions), per camera (columns): its focal
    length's change (ppm, top) and, for a non-reference camera, its turn against the other cameras (″, VF x,
    y, z; bottom), with 1σ error bars, against the position's mean time (h) or temperature (°C); with a
    changing rig the values are at its reference, so a right model leaves them flat."""
    plt = _plt()
    pos = res["adequacy"]["positions"]
    ids = [c["id"] for c in res["cameras"]]
    x = np.array([p["t_h"] if against == "time" else p["temperature_c"] for p in pos], dtype=float)
    xlabel = "mean time of the position (h)" if against == "time" else "mean temperature of the position (°C)"
    fig, axes = plt.subplots(2, len(ids), figsize=(3.0 * len(ids) + 0.6, 5.0), squeeze=False, sharex=True)
    dx = 0.012 * max(float(np.ptp(x)), 1e-9)
    for k, cid in enumerate(ids):
        top, bottom = axes[0, k], axes[1, k]
        F = np.array([p["cameras"][cid]["F_ppm"] for p in pos])
        sF = np.array([p["cameras"][cid]["F_ppm_sigma"] or 0.0 for p in pos])
        top.errorbar(x, F, sF, fmt="o", ms=3, color="k", capsize=2)
        top.set_title(cid, fontsize=9)
        top.set_ylabel("F − the night's F (ppm)", fontsize=8)
        if "turn_arcsec" in pos[0]["cameras"][cid]:
            for j, axis in enumerate("xyz"):
                w = np.array([p["cameras"][cid]["turn_arcsec"][j] for p in pos])
                sw = np.array([p["cameras"][cid]["turn_sigma_arcsec"][j] for p in pos])
                bottom.errorbar(x + (j - 1) * dx, w, sw, fmt="s", ms=2.5, color=f"C{j}", capsize=2,
                                label=f"about VF {axis}")
            bottom.legend(fontsize=7)
            bottom.set_ylabel("turn against the other cameras (″)", fontsize=8)
        else:
            bottom.text(0.5, 0.5, "the reference camera:\nVF is its frame", ha="center", va="center",
                        transform=bottom.transAxes, fontsize=8, color="0.4")
            bottom.set_yticks([])
        for ax in (top, bottom):
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.grid(True, alpha=0.3)
        bottom.set_xlabel(xlabel, fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _datetimes(start_utc: str, t_s: np.ndarray):
    """UTC datetimes of ``start + t_s`` (canonical UTC strings end in Z)."""
    base = np.datetime64(start_utc.rstrip("Z").replace(" ", "T")[:29], "ns")
    return (base + (np.asarray(t_s) * 1e9).astype("timedelta64[ns]")).astype("datetime64[ms]").astype(object)


def frame_rms_png(cams: list[dict], t: DetectionTable) -> bytes:
    plt = _plt()
    import matplotlib.dates as mdates  # deferred with matplotlib (_plt)

    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    start = t.time_utc[int(np.argmin(t.t_s))] if len(t) else None  # the earliest frame with a star
    for k, cam in enumerate(cams):
        frames, ts, rms = per_frame_rms_px(t, cam["id"])
        if len(frames):
            # no line across a gap (a turn of the mount, excluded frames): NaN where the step is > 2 × the median
            step = np.diff(ts)
            gap = np.flatnonzero(step > 2 * np.median(step)) + 1 if len(step) else np.zeros(0, dtype=int)
            ts_l, rms_l = np.insert(ts, gap, ts[gap - 1]), np.insert(rms, gap, np.nan)
            ax.plot(_datetimes(start, ts_l - t.t_s.min()), rms_l, ".-", ms=3, lw=0.7, color=f"C{k}",
                    label=f"{cam['id']} ({len(frames)} frames)")
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%H:%M"))
    ax.set_xlabel(f"UTC on {start[:10]}" if start else "UTC")
    ax.set_ylabel("RMS per axis (px)")
    ax.set_title("per-frame residual RMS (used stars)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def correlation(cam: dict) -> tuple[np.ndarray, list[str]]:
    """Correlation matrix of the camera's [rotation, intrinsics] from its 8 × 8 covariance; parameters
    with zero variance (the reference camera's rotation, held intrinsics) are left out."""
    P = np.asarray(cam["covariance"], dtype=float)
    names = [f"rot {a[-1]}" for a in ROT_NAMES] + list(INTR_NAMES)
    d = np.diag(P)
    keep = np.flatnonzero(d > 0)
    s = np.sqrt(d[keep])
    C = P[np.ix_(keep, keep)] / np.outer(s, s)
    return C, [names[k] for k in keep]


def correlation_png(cam: dict) -> bytes:
    plt = _plt()
    C, names = correlation(cam)
    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    if len(names):
        im = ax.imshow(C, vmin=-1, vmax=1, cmap="RdBu_r")
        for a in range(len(names)):
            for b in range(len(names)):
                ax.text(b, a, f"{C[a, b]:+.2f}", ha="center", va="center", fontsize=7,
                        color="white" if abs(C[a, b]) > 0.6 else "black")
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(names)), names, fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
    else:
        ax.text(0.5, 0.5, "no estimated parameter", ha="center", va="center")
    ax.set_title(f"{cam['id']}: correlation of [rotation, intrinsics]", fontsize=10)
    fig.tight_layout()
    return _png(fig)


# ============================================================================ HTML


def _sigma_intrinsics(cam: dict) -> np.ndarray:
    return np.sqrt(np.maximum(np.diag(np.asarray(cam["covariance"], dtype=float))[3:], 0))


def parameter_rows(res: dict) -> list[list[tuple[str, str, float, str]]]:
    """Per camera the cells ``(key, header, value, format)`` of the parameter table."""
    rows = []
    for cam in res["cameras"]:
        cid = cam["id"]
        y, s = cam["ypr_deg"], cam["ypr_sigma_arcsec"]
        si = _sigma_intrinsics(cam)
        cells = [("psi_deg", "ψ (°)", y[0], ".6f"), ("psi_sigma_arcsec", "±ψ (″)", s[0], ".2f"),
                 ("theta_deg", "ϑ (°)", y[1], ".6f"), ("theta_sigma_arcsec", "±ϑ (″)", s[1], ".2f"),
                 ("gamma_deg", "γ (°)", y[2], ".6f"), ("gamma_sigma_arcsec", "±γ (″)", s[2], ".2f"),
                 ("mapping_sigma_arcsec", "mapping ±″", cam["mapping_sigma_arcsec"], ".3f"),
                 ("F_mm", "F (mm)", cam["focal_length_mm"], ".5f"), ("F_sigma_mm", "±F (mm)", si[0], ".5f"),
                 ("x0_px", "x0 (px)", cam["principal_point_px"][0], ".3f"), ("x0_sigma_px", "±x0", si[1], ".3f"),
                 ("y0_px", "y0 (px)", cam["principal_point_px"][1], ".3f"), ("y0_sigma_px", "±y0", si[2], ".3f"),
                 ("k1", "k1", cam["radial_distortion"][0], ".6f"), ("k1_sigma", "±k1", si[3], ".6f"),
                 ("k2", "k2", cam["radial_distortion"][1], ".4f"), ("k2_sigma", "±k2", si[4], ".4f"),
                 ("n_stars", "stars", cam["n_stars"], "d"),
                 ("residual_rms_before_px", "RMS before (px)", cam["residual_rms_before_px"], ".4f"),
                 ("residual_rms_px", "RMS after (px)", cam["residual_rms_px"], ".4f")]
        rows.append([(f"{cid}.{k}", h, v, f) for k, h, v, f in cells])
    return rows


def _td(key, value, fmt) -> str:
    shown = format(int(value), fmt) if fmt == "d" else format(float(value), fmt)
    return f'<td data-key="{html.escape(key)}" data-value="{float(value)!r}">{shown}</td>'


CSS = """body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;
text-align:right}th{background:#eee}td.l,th.l{text-align:left}figure{display:inline-block;margin:0.5em;
vertical-align:top}figcaption{font-size:0.8em;max-width:640px}img{max-width:100%}h2{border-bottom:1px solid #ccc}
tr.bad td{background:#fdd}"""


def build_html(res: dict, table: DetectionTable, out_dir=None, say=None, gyro=None) -> str:
    """The report as one HTML string; ``out_dir`` is searched for the study figures; ``gyro``: the
    gyro_section.GyroResiduals of an IMU calibration (its section shows without the plot when None)."""
    say = say or (lambda m: None)
    cams = res["cameras"]
    plots: list[tuple[str, str, bytes]] = []  # (id, caption, png)

    def add(pid, caption, make):
        say(f"report: plot {pid}")
        plots.append((pid, caption, make()))

    for cam in cams:
        t = table.select(table.camera == cam["id"])
        add(f"quiver-{cam['id']}", f"{cam['id']}: residuals m − q (ideal plane, px) drawn at the predicted "
            f"positions, arrows from predicted to measured, scaled up (key above); black: means of 8 × 8 sensor "
            f"cells, another 10× longer; red ×: down-weighted stars; magenta +: misidentified stars (their catalog "
            f"star more than {MISIDENTIFIED_DEG:g}° off), at the measured centroid.",
            lambda c=cam, t=t: quiver_png(c, t))
        add(f"coverage-{cam['id']}", f"{cam['id']}: where the used stars fell on the sensor (16 × 16 cells). "
            f"Empty corners leave the distortion unobserved there.", lambda c=cam, t=t: coverage_png(c, t))
    add("histograms", "Residual histograms per camera and axis (used stars, px).", lambda: histograms_png(cams, table))
    add("vs-radius", "|residual| against the distance from the principal point; lines: RMS per axis in bins of "
        "equal counts. A trend means distortion left in the residuals.",
        lambda: against_png(cams, table, "radius_px", "radius from the principal point (px)"))
    if any(c.get("noise_model") for c in cams):
        add("vs-noise", "The star noise by brightness per camera: the residuals' σ in each 1-mag class of "
            "brightness, corrected for the parameters' share (points), and the variance interpolated between "
            "them in log brightness (lines) that the weights, the covariance and the virtual camera's P_θ use.",
            lambda: noise_png(cams))
    add("vs-magnitude", "|residual| against catalog magnitude (Hipparcos Hp): faint stars have noisier centroids.",
        lambda: against_png(cams, table, "mag", "magnitude (Hp)"))
    add("vs-time", "|residual| against time since the first frame: a trend means the mount or the optics moved.",
        lambda: against_png(cams, table, "t_s", "time since the first frame (s)"))
    add("frame-rms", "Per-frame residual RMS per camera against UTC.", lambda: frame_rms_png(cams, table))
    positions = (res.get("adequacy") or {}).get("positions") or []
    if len(positions) >= 2:
        note = ("the rig model's terms held, so the values are at its reference and a right model leaves them flat"
                if res.get("rig") and res["rig"].get("model") in ("temperature", "time") else
                "a constant rig: a trend means the calibration changes during the night")
        add("positions-time", f"Each of the {len(positions)} positions calibrated alone (what the night shares held; "
            f"{note}): the focal length's change and each non-reference camera's turn against the others, 1σ "
            "error bars, against the position's mean time.", lambda: positions_png(res, "time"))
        if all(p.get("temperature_c") is not None for p in positions):
            add("positions-temperature", "The same against the position's mean temperature.",
                lambda: positions_png(res, "temperature"))
    for cam in cams:
        if not correlation(cam)[1]:
            say(f"report: {cam['id']} has no estimated parameter: no correlation plot")
            continue
        add(f"correlation-{cam['id']}", f"{cam['id']}: correlations of the rotation (right perturbation, rad) and "
            f"intrinsics [F, x0, y0, k1, k2] from the joint covariance; parameters held or defining VF are left out.",
            lambda c=cam: correlation_png(c))
    if out_dir is not None:
        for pid, rel, caption in STUDY_FIGURES:
            p = Path(out_dir) / rel
            if p.is_file():
                plots.append((pid, caption + f" ({rel}).", p.read_bytes()))

    e = lambda s: html.escape(str(s))  # noqa: E731
    H = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
         f"<title>fgcal report: {e(res['session'])}</title><style>{CSS}</style></head><body>"]
    H.append(f"<h1>Calibration report: {e(res['session'])}</h1>")
    thr = res.get("robust_threshold_px")
    sc = res.get("image_motion_sigma_arcsec")
    ex = res["excluded"]
    counted = res if res.get("detections") else {**res, "detections": table.accounting()}  # the summary's counts
    H.append('<table id="summary">')
    for k, v in (("mode", res["mode"]), ("astrometry model", res["model"]), ("intrinsics", res["intrinsics"]),
                 ("reference camera", res["reference_camera"]), ("refraction", res.get("refraction", True)),
                 ("stars", left_out_text(counted)), ("in the fit", fit_stars_text(counted)),
                 ("robust threshold", "off" if thr is None else f"{thr:.4f} px"),
                 ("image motion σ_c", "not modelled" if sc is None else f"{sc:.3f}″"),
                 ("sigma0", f"{res['sigma0']:.4f} (the stars' noise in units of the stated centroid_sigma_px; 1 as "
                            "stated)"), ("variance factor", f"{res['variance_factor']:.4f}"),
                 ("LM iterations", res["iterations"]),
                 ("residual RMS per axis", f"{res['residual_rms_before_px']:.4f} px before, "
                                           f"{res['residual_rms_after_px']:.4f} px after"),
                 ("excluded", f"{len(ex['beyond_zenith_limit'])} beyond the zenith limit "
                              f"({res['zenith_limit_deg']:g}°), {len(ex['duplicate_star_ids'])} duplicate ids, "
                              f"{len(ex['frames_with_too_few_stars'])} frames with too few stars, "
                              f"{ex['unidentified_detections']} unidentified detections, cameras without stars: "
                              f"{', '.join(ex['cameras_without_stars']) or 'none'}"),
                 ("detections by status (residuals.csv)", ", ".join(f"{n} {st.replace('_', ' ')}"
                                                                    for st, n in table.counts().items()))):
        H.append(f'<tr><th class="l">{e(k)}</th><td class="l">{e(v)}</td></tr>')
    H.append("</table>")

    H += _adequacy_html(res, e)
    H.append("<h2>Parameters (1σ, scaled by the variance factor)</h2>")
    rows = parameter_rows(res)
    H.append('<table id="parameters"><tr><th class="l">camera</th>' + "".join(f"<th>{e(h)}</th>"
                                                                               for _, h, _, _ in rows[0]) + "</tr>")
    for cam, cells in zip(cams, rows):
        H.append(f'<tr><td class="l">{e(cam["id"])}{" (reference)" if cam["id"] == res["reference_camera"] else ""}'
                 "</td>" + "".join(_td(k, v, f) for k, _, v, f in cells) + "</tr>")
    H.append("</table><p>ψ, ϑ, γ: R_vf_cam (maps camera coordinates into VF) as heading, pitch, roll; "
             "mapping ±″: RMS over the sensor of the direction error the joint covariance implies, with the "
             "rotation common to all cameras removed (with estimated intrinsics the tilts trade against the "
             "principal points, so judge the mapping).</p>")

    if res.get("families"):
        H.append("<h2>Extra factor families</h2><pre id=\"families\">"
                 + e("\n".join(family_lines(res["families"])).strip("\n")) + "</pre>")
    H += gyro_section.section_html(res, gyro, say)

    sections = (("Per camera: residuals and coverage over the sensor", ("quiver-", "coverage-")),
                ("Residual distributions", ("histograms", "vs-")),
                ("Per frame", ("frame-rms",)),
                ("The night's positions calibrated alone", ("positions-",)),
                ("Correlations", ("correlation-",)),
                ("Configuration study (fgcal study)", ("figure",)))
    for title, prefixes in sections:
        chosen = [p for p in plots if p[0].startswith(prefixes)]
        if not chosen:
            if title.startswith("Configuration"):
                H.append(f"<h2>{e(title)}</h2><p>Not present: run <code>fgcal study SESSION --calibration "
                         "OUT/results.json</code>, then <code>fgcal report OUT</code>.</p>")
            continue
        H.append(f"<h2>{e(title)}</h2>")
        if title == "Correlations":
            held = [c["id"] for c in cams if not correlation(c)[1]]
            if held:
                H.append("<p>No estimated parameter (reference camera with held intrinsics): "
                         f"{e(', '.join(held))}.</p>")
        for pid, caption, png in chosen:
            H.append(f'<figure id="plot-{e(pid)}"><img alt="{e(pid)}" src="data:image/png;base64,'
                     f'{base64.b64encode(png).decode("ascii")}"><figcaption>{e(caption)}</figcaption></figure>')

    if res["outliers"]:
        shown = res["outliers"][:200]
        H.append(f"<h2>Down-weighted stars ({len(res['outliers'])})</h2><p>" + "; ".join(
            f"frame {e(f)} {e(c)} {e(s)}" for f, c, s in shown) + (" …" if len(res["outliers"]) > 200 else "") +
            "</p>")
    mis = np.flatnonzero(table.status == "misidentified")
    if mis.size:
        shown = mis[:200]
        H.append(f"<h2>Misidentified stars ({mis.size})</h2><p>The catalog star lies more than "
                 f"{MISIDENTIFIED_DEG:g}° from the detection through the calibrated solution: a wrong id, "
                 "excluded whatever its weight.</p><p>" +
                 "; ".join(f"frame {e(table.frame[k])} {e(table.camera[k])} {e(table.star_id[k])}" for k in shown) +
                 (" …" if mis.size > 200 else "") + "</p>")
    eo = res["earth_orientation"]
    H.append('<h2>Earth orientation and software</h2><table id="provenance">')
    H.append(f'<tr><th class="l">Earth orientation</th><td class="l">{e(eo.get("source"))}: UT1−UTC '
             f'{eo["dut1_s"][0]:+.5f} … {eo["dut1_s"][1]:+.5f} s, xp {eo["xp_arcsec"][0]:.4f} … '
             f'{eo["xp_arcsec"][1]:.4f}″, yp {eo["yp_arcsec"][0]:.4f} … {eo["yp_arcsec"][1]:.4f}″</td></tr>')
    H.append(f'<tr><th class="l">calibrated with</th><td class="l">{e(res.get("software"))}</td></tr>')
    versions = res.get("software_versions") or {}
    if versions:
        for k, v in versions.items():
            H.append(f'<tr><th class="l">{e(k)}</th><td class="l">{e(v)}</td></tr>')
    else:
        H.append('<tr><th class="l">versions</th><td class="l">not recorded in results.json</td></tr>')
    import matplotlib  # deferred: see _plt

    now = software_versions()
    H.append(f'<tr><th class="l">report made with</th><td class="l">factorgraph_cal {e(now["factorgraph_cal"])}, '
             f'matplotlib {e(matplotlib.__version__)}</td></tr></table>')
    H.append("</body></html>")
    return "\n".join(H) + "\n"


def _adequacy_html(res: dict, e) -> list[str]:
    """The verdict, its advice and a table of its tests (name, χ², dof, p, what)."""
    ad = res.get("adequacy")
    if not ad:
        return []
    H = [f'<h2>Verdict: {e(ad["verdict"])}</h2><p id="verdict">{e(ad["advice"])}</p>',
         '<table id="adequacy"><tr><th class="l">test</th><th>χ²</th><th>dof</th><th>p</th>'
         '<th class="l">what</th></tr>']
    for t in ad["tests"]:
        row = ' class="bad"' if t["log10_p_value"] < np.log10(ad["level"]) else ""
        H.append(f'<tr{row}><td class="l">{e(t["name"])}</td>'
                 f'<td>{t["statistic"]:.1f}</td><td>{t["dof"]}</td><td>{t["p_value"]:.3g}</td>'
                 f'<td class="l">{e(t["what"])}</td></tr>')
    H.append("</table>")
    return H


def write_report(out_dir, say=None) -> Path:
    """``fgcal report OUT``: OUT/report.html from OUT's results.json and residuals.csv, atomically."""
    path = Path(out_dir) / REPORT_FILE
    if path.is_dir():
        raise OutputError(f"{path}: is a directory; fgcal report writes the file report.html there (move it away)")
    res, table = load_output(out_dir)
    text = build_html(res, table, out_dir, say, gyro=gyro_section.load(out_dir, res))
    with staged_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
