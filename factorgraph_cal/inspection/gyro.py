"""The gyro residuals of an IMU calibration (issue 19): ``gyro_residuals.csv`` and the report's IMU section.

One row per gyro increment at the solution (``Calibration.imu_residuals``), the factor's residual of
estimation/imu.py in MF axes,

    e = Log(ΔR̃(b)ᵀ Qᵀ R_aᵀ E_ab R_b Q)          (″; Q = R_vf_mf, b the gyro bias)

with σ per axis of the increment's noise at the solution's scale (the preintegrated covariance times the
gyros' variance factor), so e/σ is ~N(0, 1) where the model holds. Columns (``COLUMNS``): ``frame_a``,
``frame_b`` (frame numbers), ``t_a_s``, ``t_b_s`` (s since the first IMU sample), ``turn_deg`` (the
rotation angle of the increment ΔR̃), ``e_mf_{x,y,z}_arcsec``, ``sigma_mf_{x,y,z}_arcsec``.

A *turn* is an increment of more than ``TURN_DEG`` (1°): the Earth turns 15″/s, so an increment between
frames of one position (12 s apart in the paper presets, a minute across a gap) stays below 0.3°, while
the mount's turns between positions are tens of degrees.
"""

from __future__ import annotations

import base64
import csv
import html
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from factorgraph_cal.estimation.detections import OutputError
from factorgraph_cal.io.tables import float_column, int_column, read_csv

GYRO_FILE = "gyro_residuals.csv"
TURN_DEG = 1.0  # an increment turning more than this is a turn of the mount (module docstring)
AXES = ("x", "y", "z")
COLUMNS = ("frame_a", "frame_b", "t_a_s", "t_b_s", "turn_deg") + tuple(
    f"e_mf_{a}_arcsec" for a in AXES) + tuple(f"sigma_mf_{a}_arcsec" for a in AXES)
ROW_KEYS = ("frame_a", "frame_b", "t_a_s", "t_b_s", "turn_deg", "e_arcsec", "sigma_arcsec")  # imu_residuals' dicts
RAD_S_TO_DEG_H = 180.0 / np.pi * 3600.0
MAX_RESIDUAL_ARCSEC = 648000.0  # π rad: the largest angle of a rotation's residual
MAX_SIGMA_ARCSEC = 1e9


@dataclass
class GyroResiduals:
    """Column arrays, one row per gyro increment (see the module docstring)."""

    frame_a: np.ndarray  # int64
    frame_b: np.ndarray  # int64
    t_a_s: np.ndarray  # s since the first IMU sample
    t_b_s: np.ndarray
    turn_deg: np.ndarray  # angle of the increment ΔR̃
    e_arcsec: np.ndarray  # (n, 3) residual, MF axes
    sigma_arcsec: np.ndarray  # (n, 3) σ per axis at the solution's scale

    def __len__(self) -> int:
        return len(self.frame_a)

    @property
    def normalized(self) -> np.ndarray:
        """e / σ per axis, (n, 3)."""
        return self.e_arcsec / self.sigma_arcsec

    @property
    def is_turn(self) -> np.ndarray:
        return self.turn_deg > TURN_DEG

    @classmethod
    def from_rows(cls, rows: list[dict]) -> "GyroResiduals":
        """From ``Calibration.imu_residuals`` (dicts with ``ROW_KEYS``)."""
        for k, r in enumerate(rows):
            missing = [key for key in ROW_KEYS if key not in r]
            if missing:
                raise ValueError(f"imu_residuals[{k}]: missing key(s) {', '.join(missing)} (expected {ROW_KEYS})")
        n = len(rows)
        col = lambda key: np.array([r[key] for r in rows], dtype=float).reshape(n, -1)  # noqa: E731
        e, s = col("e_arcsec"), col("sigma_arcsec")
        if n and (e.shape[1] != 3 or s.shape[1] != 3):
            raise ValueError("imu_residuals: e_arcsec and sigma_arcsec must have 3 components (MF x, y, z)")
        return cls(np.array([int(r["frame_a"]) for r in rows], dtype=np.int64),
                   np.array([int(r["frame_b"]) for r in rows], dtype=np.int64),
                   col("t_a_s")[:, 0] if n else np.zeros(0), col("t_b_s")[:, 0] if n else np.zeros(0),
                   col("turn_deg")[:, 0] if n else np.zeros(0), e.reshape(n, 3), s.reshape(n, 3))

    def to_csv(self) -> str:
        buf = io.StringIO(newline="")
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        for k in range(len(self)):
            w.writerow([str(int(self.frame_a[k])), str(int(self.frame_b[k]))]
                       + [repr(float(v)) for v in (self.t_a_s[k], self.t_b_s[k], self.turn_deg[k])]
                       + [repr(float(v)) for v in self.e_arcsec[k]] + [repr(float(v)) for v in self.sigma_arcsec[k]])
        return buf.getvalue()


def read_gyro_residuals(path) -> GyroResiduals:
    """Read ``gyro_residuals.csv``; a malformed file is OutputError naming the file, the row and what was
    expected (a missing one FileNotFoundError)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; expected the gyro residuals that fgcal calibrate writes "
                                "beside results.json for a session with an IMU")
    raw = read_csv(path, str(path), lambda where, message: OutputError(f"{path}: {where + ': ' if where else ''}"
                                                                      f"{message} (re-run fgcal calibrate)"))
    if tuple(raw.columns) != COLUMNS:
        raise OutputError(f"{path}: expected the header {','.join(COLUMNS)}, got {','.join(raw.columns)[:200]!r}")
    if raw.n_rows == 0:
        raise OutputError(f"{path}: no row; expected one row per gyro increment of the calibration")
    fa, fb = int_column(raw, "frame_a"), int_column(raw, "frame_b")
    ta, tb = float_column(raw, "t_a_s"), float_column(raw, "t_b_s")
    turn = float_column(raw, "turn_deg", what="a rotation angle in [0, 180] degrees", check=lambda v: 0 <= v <= 180)
    # a rotation's residual is at most π rad (648 000″) per axis; a σ beyond 1e9″ is no gyro's (1e308 overflowed)
    e = np.stack([float_column(raw, f"e_mf_{a}_arcsec", what=f"a residual within ±{MAX_RESIDUAL_ARCSEC:g}″ (π rad)",
                               check=lambda v: abs(v) <= MAX_RESIDUAL_ARCSEC) for a in AXES], 1)
    s = np.stack([float_column(raw, f"sigma_mf_{a}_arcsec", what="a positive sigma in arc-seconds",
                               check=lambda v: 0 < v <= MAX_SIGMA_ARCSEC) for a in AXES], 1)
    back = np.flatnonzero(tb <= ta)
    if back.size:
        raise raw.error(int(back[0]), "t_b_s", f"expected the increment's end after its start t_a_s = "
                                               f"{ta[back[0]]!r}, got {tb[back[0]]!r}")
    return GyroResiduals(fa, fb, ta, tb, turn, e, s)


def load(out_dir, res: dict) -> GyroResiduals | None:
    """OUT's gyro_residuals.csv when present (None when absent: no IMU, or an output of an earlier version);
    one beside a results.json without an ``imu`` section is refused."""
    path = Path(out_dir) / GYRO_FILE
    if not path.exists():
        return None
    if not res.get("imu"):
        raise OutputError(f"{path}: present, but results.json has no imu section; expected gyro_residuals.csv "
                          "only beside the results of a session with an IMU (re-run fgcal calibrate)")
    return read_gyro_residuals(path)


# ============================================================================ the report's IMU section


def residuals_png(gyro: GyroResiduals) -> bytes:
    """e/σ per MF axis against time (top) and |e| against time with σ (bottom); turns shaded and marked."""
    from factorgraph_cal.inspection import report as rp  # deferred: report.py imports this module

    plt = rp._plt()
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7.5, 5.4), sharex=True)
    t = 0.5 * (gyro.t_a_s + gyro.t_b_s)
    z = gyro.normalized
    turn = gyro.is_turn
    for k, a in enumerate(AXES):
        rms = float(np.sqrt(np.mean(z[:, k] ** 2)))
        ax.plot(t, z[:, k], ".", ms=4, color=f"C{k}", label=f"MF {a}: RMS {rms:.2f}")
        ax.plot(t[turn], z[turn, k], "*", ms=11, color=f"C{k}", markeredgecolor="black", markeredgewidth=0.5)
    norm = np.linalg.norm(gyro.e_arcsec, axis=1)
    bx.plot(t[~turn], norm[~turn], ".", ms=4, color="0.3", label="|e|, within a position")
    bx.plot(t[turn], norm[turn], "*", ms=11, color="tab:red", markeredgecolor="black", markeredgewidth=0.5,
            label="|e|, a turn")
    bx.plot(t, np.linalg.norm(gyro.sigma_arcsec, axis=1), "_", ms=8, color="tab:green", label="|σ| (3 axes)")
    for x in (ax, bx):
        for k in np.flatnonzero(turn):
            x.axvspan(gyro.t_a_s[k], gyro.t_b_s[k], color="0.85", zorder=0)
        x.grid(True, alpha=0.3)
    for k in np.flatnonzero(turn):
        ax.annotate(f"{gyro.turn_deg[k]:.0f}°", (t[k], 1.0), xycoords=("data", "axes fraction"), ha="center",
                    va="bottom", fontsize=8)
    ax.axhline(0, color="black", lw=0.6)
    for s in (-3, 3):
        ax.axhline(s, color="0.5", lw=0.6, ls="--")
    ax.set_ylabel("e / σ")
    ax.set_title(f"gyro-increment residuals ({len(gyro)} increments, {int(turn.sum())} turns shaded, ★)",
                 fontsize=10, pad=14)
    ax.legend(fontsize=7, ncol=3, loc="lower left")
    bx.set_ylabel("|e| (″)")
    bx.set_xlabel("time since the first IMU sample (s)")
    bx.legend(fontsize=7, ncol=3, loc="upper left")
    fig.tight_layout()
    return rp._png(fig)


def parameter_cells(im: dict) -> list[tuple[str, str, float, str]]:
    """The cells ``(key, header, value, format)`` of the IMU parameter table (results.json's ``imu``)."""
    y, s = im["ypr_deg"], im["ypr_sigma_arcsec"]
    b, sb = im["gyro_bias_rad_s"], im["gyro_bias_sigma_rad_s"]
    cells = [("imu.psi_deg", "ψ (°)", y[0], ".6f"), ("imu.psi_sigma_arcsec", "±ψ (″)", s[0], ".2f"),
             ("imu.theta_deg", "ϑ (°)", y[1], ".6f"), ("imu.theta_sigma_arcsec", "±ϑ (″)", s[1], ".2f"),
             ("imu.gamma_deg", "γ (°)", y[2], ".6f"), ("imu.gamma_sigma_arcsec", "±γ (″)", s[2], ".2f")]
    for k, a in enumerate(AXES):
        cells += [(f"imu.bias_{a}_rad_s", f"b{a} (rad/s)", b[k], ".4e"),
                  (f"imu.bias_{a}_sigma_rad_s", f"±b{a} (rad/s)", sb[k], ".2e"),
                  (f"imu.bias_{a}_deg_h", f"b{a} (°/h)", b[k] * RAD_S_TO_DEG_H, ".5f"),
                  (f"imu.bias_{a}_sigma_deg_h", f"±b{a} (°/h)", sb[k] * RAD_S_TO_DEG_H, ".5f")]
    cells.append(("imu.gyro_variance_factor", "gyro variance factor", im["gyro_variance_factor"], ".4f"))
    if "n_increments" in im:
        cells.append(("imu.n_increments", "increments", im["n_increments"], "d"))
    return cells


def optional_cells(im: dict) -> list[tuple[str, str, float, str]]:
    """The estimated extras when results.json has them: gyro scale errors, clock offset, accelerometers."""
    cells = []
    for key, unit, fmt in (("gyro_scale", "ppm", ".3f"), ("accel_bias", "m_s2", ".3e")):
        if im.get(f"{key}_{unit}") is not None:
            shown, name = unit.replace("_s2", "/s²"), key.replace("_", " ")
            for k, a in enumerate(AXES):
                cells += [(f"imu.{key}_{a}_{unit}", f"{name} {a} ({shown})", im[f"{key}_{unit}"][k], fmt),
                          (f"imu.{key}_{a}_sigma_{unit}", f"± ({shown})", im[f"{key}_sigma_{unit}"][k], fmt)]
    if im.get("time_offset_s") is not None:
        cells += [("imu.time_offset_s", "clock offset (s)", im["time_offset_s"], ".6f"),
                  ("imu.time_offset_sigma_s", "± (s)", im.get("time_offset_sigma_s", float("nan")), ".6f")]
    if im.get("accel_variance_factor") is not None:
        cells.append(("imu.accel_variance_factor", "accel variance factor", im["accel_variance_factor"], ".4f"))
    return cells


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def section_html(res: dict, gyro: GyroResiduals | None, say=None) -> list[str]:
    """The report's IMU section (HTML lines); empty without results.json's ``imu``."""
    from factorgraph_cal.inspection import report as rp  # deferred: report.py imports this module

    im = res.get("imu")
    if not im:
        return []
    say = say or (lambda m: None)
    e = lambda x: html.escape(str(x))  # noqa: E731
    H = [f'<h2 id="imu-section">IMU alignment ({e(im.get("mode", "joint"))} mode; 1σ)</h2>']
    cells = parameter_cells(im)
    H.append('<table id="imu"><tr>' + "".join(f"<th>{e(h)}</th>" for _, h, _, _ in cells) + "</tr><tr>"
             + "".join(rp._td(k, v, f) for k, _, v, f in cells) + "</tr></table>")
    H.append("<p>ψ, ϑ, γ: R_vf_mf (maps the IMU's measurement frame MF into VF) as heading, pitch, roll; "
             "b: the constant gyro bias in MF; the gyro variance factor scales the gyros' noise density "
             "(1: as configured in session.toml [imu]).</p>")
    extra = optional_cells(im)
    if extra:
        H.append('<table id="imu-extra"><tr>' + "".join(f"<th>{e(h)}</th>" for _, h, _, _ in extra) + "</tr><tr>"
                 + "".join(rp._td(k, v, f) for k, _, v, f in extra) + "</tr></table>")
    obs = im.get("observability")
    if obs:
        limit = float(obs["weak_arcsec"])
        basis = f", {obs['basis']}" if obs.get("basis") else ""
        H.append(f'<h3>Observability of R_vf_mf (weak: σ above {limit:g}″{e(basis)})</h3>'
                 '<table id="imu-observability"><tr><th>σ (″)</th><th class="l">axis in MF</th>'
                 '<th class="l">axis in VF</th><th class="l">weak: what would fix it</th></tr>')
        for k, a in enumerate(obs["axes"]):
            weak = a["sigma_arcsec"] > limit  # imu.observability's rule for its "weak" list
            H.append("<tr>" + rp._td(f"imu.axis{k}.sigma_arcsec", a["sigma_arcsec"], ".2f")
                     + f'<td class="l">{_vec(a["axis_mf"])}</td><td class="l">{_vec(a["axis_vf"])}</td>'
                     + f'<td class="l">{e(a["fix"]) if weak else "—"}</td></tr>')
        H.append("</table><p>The principal axes of R_vf_mf's covariance (right perturbation, MF axes; given the "
                 "cameras' calibration where the heading says so, which removes the uncertainty of VF itself: it "
                 "cancels in raster → MF and no turn reduces it). A turn about an axis leaves the mounting error "
                 "about that axis unseen: turns about two non-parallel axes make all three observable.</p>")
    if gyro is None:
        H.append(f"<p>No {GYRO_FILE} in this output (written by fgcal calibrate since the gyro residuals were "
                 "recorded): no residual plot.</p>")
        return H
    say("report: plot gyro-residuals")
    png = residuals_png(gyro)
    z = gyro.normalized
    rms = np.sqrt(np.mean(z**2, axis=0))
    H.append(f'<figure id="plot-gyro-residuals"><img alt="gyro-residuals" src="data:image/png;base64,'
             f'{base64.b64encode(png).decode("ascii")}"><figcaption>The residual e of each gyro increment (MF '
             f"axes) over time, divided by its σ at the solution's scale (top; dashed ±3) and as |e| in ″ "
             f"(bottom); shaded and ★: the turns (increments over {TURN_DEG:g}°), labelled with their angle. "
             f"RMS of e/σ: x {rms[0]:.2f}, y {rms[1]:.2f}, z {rms[2]:.2f} ({GYRO_FILE}).</figcaption></figure>")
    turns = np.flatnonzero(gyro.is_turn)
    H.append(f"<h3>Turns ({turns.size})</h3>")
    if not turns.size:
        H.append(f"<p>No increment turns more than {TURN_DEG:g}°: the gyros saw only the Earth's rotation, "
                 "which leaves R_vf_mf unobservable about the axes it did not turn about.</p>")
        return H
    H.append('<table id="imu-turns"><tr><th>frames</th><th>t_a (s)</th><th>t_b (s)</th><th>turn (°)</th>'
             + "".join(f"<th>e{a} (″)</th>" for a in AXES) + "".join(f"<th>σ{a} (″)</th>" for a in AXES)
             + "<th>|e/σ| max</th></tr>")
    for k in turns:
        H.append(f'<tr><td class="l">{int(gyro.frame_a[k])} → {int(gyro.frame_b[k])}</td>'
                 + rp._td(f"imu.turn{k}.t_a_s", gyro.t_a_s[k], ".1f")
                 + rp._td(f"imu.turn{k}.t_b_s", gyro.t_b_s[k], ".1f")
                 + rp._td(f"imu.turn{k}.turn_deg", gyro.turn_deg[k], ".2f")
                 + "".join(rp._td(f"imu.turn{k}.e_{a}_arcsec", gyro.e_arcsec[k, j], ".3f") for j, a in enumerate(AXES))
                 + "".join(rp._td(f"imu.turn{k}.sigma_{a}_arcsec", gyro.sigma_arcsec[k, j], ".3f")
                           for j, a in enumerate(AXES))
                 + rp._td(f"imu.turn{k}.max_abs_normalized", float(np.max(np.abs(z[k]))), ".2f") + "</tr>")
    H.append("</table>")
    return H
