"""``compare.html`` of ``fgcal compare``: self-contained like report.html (PNG plots embedded as base64,
matplotlib's Agg backend, inspection/report.py's helpers).

* the nights, the level, the temperature note, the all-cameras test, the reference cameras;
* per camera a table row (RMS, σ, χ²/dof, p, changed, the turn, the rotation and intrinsics differences);
* two nights: per camera the vector field of the mapping difference A − B over the sensor (camera A's
  axes, ″; the rotation common to the reference cameras removed) and a heat map of its size in units of
  its predicted σ at each grid point (analysis/compare.fine_field);
* three or more: the trend of each camera's quantities against the first night, with 1σ error bars,
  against the nights' dates (or their order where a date is unknown), and the stability test.
"""

from __future__ import annotations

import base64
import html

import numpy as np

from factorgraph_cal.analysis import compare as cmp
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.inspection.report import _nice, _plt, _png
from factorgraph_cal.io.model import utc_seconds_since


def field_png(f: dict) -> bytes:
    """One camera: the difference's vector field (arrows, scaled; key above) and |difference| / σ."""
    plt = _plt()
    W, H, n = f["width_px"], f["height_px"], f["n"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.0, 5.0 * H / W + 0.9))
    ref = _nice(float(np.percentile(f["norm_arcsec"], 90)) if np.any(f["norm_arcsec"] > 0) else 1.0)
    scale = 0.08 * W / ref  # an arrow of `ref` ″ spans 8 % of the sensor width
    q = ax.quiver(f["x_px"], f["y_px"], f["dx_arcsec"] * scale, f["dy_arcsec"] * scale, f["norm_arcsec"],
                  angles="xy", scale_units="xy", scale=1, cmap="viridis", width=0.004)
    fig.colorbar(q, ax=ax, fraction=0.046, pad=0.02, label="|A − B| (″)")
    ax.quiverkey(q, 0.15, 1.04, ref * scale, f"{ref:g}″", labelpos="E", coordinates="axes", color="tab:green")
    for a in (ax, bx):
        a.set_xlim(-0.5 - W / (2 * (n - 1)), W - 0.5 + W / (2 * (n - 1)))
        a.set_ylim(H - 0.5 + H / (2 * (n - 1)), -0.5 - H / (2 * (n - 1)))  # raster y down
        a.set_aspect("equal")
        a.set_xlabel("x (px)")
        a.set_ylabel("y (px)")
    ax.set_title(f"{f['id']}: mapping difference A − B (camera axes)", pad=24, fontsize=10)
    z = (f["norm_arcsec"] / np.maximum(f["sigma_arcsec"], 1e-12)).reshape(n, n)
    dx, dy = W / (n - 1), H / (n - 1)
    im = bx.imshow(z, origin="upper", extent=(-0.5 - dx / 2, W - 0.5 + dx / 2, H - 0.5 + dy / 2, -0.5 - dy / 2),
                   cmap="magma", vmin=0, vmax=max(3.0, float(np.max(z))), interpolation="nearest")
    fig.colorbar(im, ax=bx, fraction=0.046, pad=0.02, label="|A − B| / σ at the point")
    bx.set_title(f"{f['id']}: in units of its predicted σ (max {float(np.max(z)):.1f})", pad=24, fontsize=10)
    fig.tight_layout()
    return _png(fig)


TREND_PANELS = (("mapping_difference_rms", "mapping difference RMS (″)", ("mapping_difference_rms",)),
                ("turn", "turn against the reference cameras (″, own axes)", ("turn_x", "turn_y", "turn_z")),
                ("F_mm", "F − F₀ (µm)", ("F_mm",)),
                ("pp", "principal point − first night's (px)", ("x0_px", "y0_px")),
                ("k1", "k1 − first night's", ("k1",)))


def trend_png(result: dict) -> bytes:
    """Per camera (columns) each quantity against the first night (rows), 1σ error bars."""
    plt = _plt()
    rows = cmp.trend_rows(result)
    nights = result["nights"]
    times = [n["time_utc"] for n in nights]
    if all(times) and len(set(times)) == len(times):
        x_of = dict(enumerate(utc_seconds_since(times, [times[0]]) / 86400.0))
        xlabel = f"days since the first night ({times[0][:10]})"
    else:  # a date unknown, or two nights at the same time (simulated nights of one sky)
        x_of = {k: float(k) for k in range(len(nights))}
        xlabel = "night (in the order compared)"
    ids = list(dict.fromkeys(r["camera"] for r in rows))
    fig, axes = plt.subplots(len(TREND_PANELS), len(ids), figsize=(3.8 * len(ids), 2.3 * len(TREND_PANELS)),
                             squeeze=False, sharex=True)
    for j, cid in enumerate(ids):
        for i, (_, title, qs) in enumerate(TREND_PANELS):
            ax = axes[i][j]
            for k, qn in enumerate(qs):
                sel = [r for r in rows if r["camera"] == cid and r["quantity"] == qn]
                if not sel:
                    continue
                f = 1e3 if qn == "F_mm" else 1.0
                x = np.array([x_of[r["night"]] for r in sel]) + 0.01 * k * (max(x_of.values()) or 1.0)
                y = np.array([r["value"] for r in sel]) * f
                e = np.array([np.nan if r["sigma"] is None else r["sigma"] for r in sel]) * f
                ax.errorbar(x, y, yerr=np.nan_to_num(e), fmt="o-", ms=3, capsize=2, lw=0.8,
                            label=qn if len(qs) > 1 else None)
            ax.axhline(0.0, color="0.6", lw=0.6)
            if len(qs) > 1:
                ax.legend(fontsize=6)
            if j == 0:
                ax.set_ylabel(title, fontsize=7)
            if i == 0:
                ax.set_title(cid, fontsize=10)
            ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel(xlabel, fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _fmt(v, f=1.0, spec=".3f"):
    return "—" if v is None else format(v * f, spec)


def build_html(result: dict, say=None) -> str:
    """compare.html as one string (``result``: analysis.compare.compare's, with its figures' fields)."""
    say = say or (lambda m: None)
    e = lambda s: html.escape(str(s))
    arc = 1.0 / ARCSEC_RAD
    H = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>fgcal compare</title><style>"
         "body{font-family:sans-serif;max-width:1200px;margin:1em auto;padding:0 1em}"
         "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;"
         "text-align:right;font-size:90%}.l{text-align:left}.bad{background:#fdd}img{max-width:100%}"
         "</style></head><body>", "<h1>Has the unit changed?</h1>"]
    nights = result.get("nights") or [result["a"], result["b"]]
    H.append('<table id="nights"><tr><th class="l">night</th><th class="l">calibration</th><th class="l">session'
             '</th><th class="l">time</th><th class="l">rig</th><th class="l">results.json</th></tr>')
    for k, n in enumerate(nights):
        tag = "AB"[k] if len(nights) == 2 else str(k)
        H.append(f'<tr><td class="l">{e(tag)}</td><td class="l">{e(n["label"])}</td><td class="l">{e(n["session"])}'
                 f'</td><td class="l">{e(n["time_utc"] or "unknown")}</td><td class="l">{e(n["rig_model"])}</td>'
                 f'<td class="l">{e(n["path"])}</td></tr>')
    H.append("</table>")
    verdict = ("CHANGED" if result["changed"] else "not changed") if len(nights) == 2 else \
        ("NOT stable" if result["changed"] else "stable")
    H.append(f'<p id="verdict"><b>The unit: {e(verdict)}.</b> {e(result["level"]["rule"])}.</p>')
    H.append(f'<p id="temperature">Temperature: {e(result["temperature"]["note"])}.</p>')
    t = result["all_cameras"]
    H.append(f'<p id="all-cameras">All cameras (A to B{" = the first night to the last" if len(nights) > 2 else ""}): '
             f'χ² {t["chi2"]:.1f} on {t["dof"]} dof, p {e(cmp.p_text(t))}. Reference cameras: '
             f'{e(", ".join(result["reference_cameras"]))} — {e(result["attribution"])}.</p>')
    if len(nights) > 2:
        H.append(f'<p>{e(result["cameras_note"])}.</p>')
    H.append('<table id="cameras"><tr><th class="l">camera</th><th>RMS ″</th><th>max ″</th><th>σ ″</th><th>χ²</th>'
             '<th>dof</th><th>p</th><th class="l">changed</th><th>turn x, y, z ± σ (″)</th>'
             '<th>Log(R_Aᵀ R_B) ± σ (″)</th><th>ΔF ± σ (µm)</th><th>Δx0, Δy0 ± σ (px)</th><th>Δk1, Δk2 ± σ</th></tr>')
    for c in result["cameras"]:
        row = ' class="bad"' if c["changed"] else ""
        turn = ", ".join(f"{v * arc:+.2f} ± {s * arc:.2f}" for v, s in zip(c["turn_rad"], c["turn_sigma_rad"]))
        rot = ("held (VF)" if c["rotation_difference_rad"] is None else
               ", ".join(f"{v * arc:+.2f} ± {s * arc:.2f}" for v, s in
                         zip(c["rotation_difference_rad"], c["rotation_difference_sigma_rad"])))
        i = c["intrinsics_difference"]
        H.append(f'<tr{row}><td class="l">{e(c["id"])}</td><td>{c["mapping_difference_rms_arcsec"]:.3f}</td>'
                 f'<td>{c["mapping_difference_max_arcsec"]:.3f}</td><td>{c["mapping_difference_sigma_arcsec"]:.3f}</td>'
                 f'<td>{c["chi2"]:.1f}</td><td>{c["dof"]}</td><td>{e(cmp.p_text(c))}</td>'
                 f'<td class="l">{"CHANGED" if c["changed"] else "no"}</td><td>{e(turn)}</td><td>{e(rot)}</td>'
                 f'<td>{i["F_mm"]["difference"] * 1e3:+.2f} ± {i["F_mm"]["sigma"] * 1e3:.2f}</td>'
                 f'<td>{i["x0_px"]["difference"]:+.3f} ± {i["x0_px"]["sigma"]:.3f}, '
                 f'{i["y0_px"]["difference"]:+.3f} ± {i["y0_px"]["sigma"]:.3f}</td>'
                 f'<td>{i["k1"]["difference"]:+.2e} ± {i["k1"]["sigma"]:.1e}, '
                 f'{i["k2"]["difference"]:+.2e} ± {i["k2"]["sigma"]:.1e}</td></tr>')
    H.append("</table>")
    H.append("<p>RMS, max: the mapping difference over a grid of the sensor (5 × 5 points) with the rotation fitted "
             "on the reference cameras removed; σ: its predicted RMS from both calibrations' covariances. The turn is "
             "the rotation that best explains a camera's difference (its σ is the mapping's); the per-angle σ of "
             "Log(R_Aᵀ R_B) are large because a camera's tilt trades against its principal point (one pixel ≈ a/F "
             "rad of tilt): the mapping test decides, not the angles.</p>")
    if result.get("imu"):
        im = result["imu"]
        H.append(f'<p id="imu">IMU R_vf_mf, {e(im["what"])}: ' + ", ".join(
            f"{v * arc:+.2f} ± {s * arc:.2f}″" for v, s in zip(im["rotation_difference_rad"],
                                                              im["rotation_difference_sigma_rad"])) + "</p>")
    figures = []
    for f in (result.get("_fields") or [[]])[0]:
        say(f"compare: plot field-{f['id']}")
        figures.append((f"field-{f['id']}", f"{f['id']}: left, the mapping difference A − B on an {f['n']} × {f['n']} "
                        "grid of the sensor, in the camera's axes (arrows scaled, key above), the rotation fitted on the "
                        "reference cameras removed; right, its size at each point in units of the σ predicted there "
                        "from both covariances (≈ 1 where nothing changed).", field_png(f)))
    if result.get("stability"):
        st = result["stability"]
        H.append(f'<h2>Stability over {len(nights)} nights</h2><p id="stability">{e(st["what"])}: χ² {st["chi2"]:.1f} '
                 f'on {st["dof"]} dof, p {e(cmp.p_text(st))}; reference cameras {e(", ".join(st["reference_cameras"]))}'
                 f' ({e(st["attribution"])}).</p><table id="stability-cameras"><tr><th class="l">camera</th><th>χ²</th>'
                 '<th>dof</th><th>p</th><th class="l">changed</th></tr>')
        for c in st["cameras"]:
            H.append(f'<tr{" class=bad" if c["changed"] else ""}><td class="l">{e(c["id"])}</td><td>{c["chi2"]:.1f}'
                     f'</td><td>{c["dof"]}</td><td>{e(cmp.p_text(c))}</td><td class="l">'
                     f'{"CHANGED" if c["changed"] else "no"}</td></tr>')
        H.append("</table><table id='pairs'><tr><th class='l'>night</th><th class='l'>against the first</th>"
                 "<th>all cameras p</th></tr>")
        for pr in result["pairs"]:
            ch = [c["id"] for c in pr["cameras"] if c["changed"]]
            H.append(f'<tr><td class="l">{pr["b_index"]} {e(pr["b"]["label"])}</td><td class="l">'
                     f'{e("changed: " + ", ".join(ch) if ch else "not changed")}</td>'
                     f'<td>{e(cmp.p_text(pr["all_cameras"]))}</td></tr>')
        H.append("</table>")
        say("compare: plot trend")
        figures.append(("trend", "Each camera's quantities against the first night (trend.csv), with 1σ error bars: "
                        "the mapping difference's RMS (bars: its predicted σ), the turn against the reference cameras, "
                        "the focal length, the principal point and k1.", trend_png(result)))
    for pid, caption, png in figures:
        H.append(f'<figure id="plot-{e(pid)}"><img alt="{e(pid)}" src="data:image/png;base64,'
                 f'{base64.b64encode(png).decode("ascii")}"><figcaption>{e(caption)}</figcaption></figure>')
    H.append("</body></html>")
    return "\n".join(H) + "\n"
