"""Monte Carlo study of a calibration's error model: simulate and calibrate many seeds.

Per run (``run_seed``, one job; the simulated session lives in a temporary
directory that is removed when the run ends, and only a small dict comes back):

* the raster → VF **mapping** error against the truth and as predicted by the joint
  covariance, per camera (``evaluate.py``: RMS over an 11 × 11 grid of the sensor,
  after the rotation common to all cameras);
* the error of every **estimated parameter** against the truth, in the tangent
  space of results.json's covariance — rotation ``d = Log(R_estᵀ R_true)`` (the right
  perturbation ``R_true = R_est·Exp(d)``, about the camera's x, y, z axes; ″), then
  ``F_true − F`` (mm), ``x0``, ``y0`` (px), ``k1``, ``k2`` — and its predicted σ
  (the square root of the covariance's diagonal);
* the **NEES** ``eᵀ P⁻¹ e`` of each camera's parameter vector (dof = its number of
  estimated parameters: 8 for a camera with free intrinsics, 5 for the reference
  camera, whose rotation is the identity by definition) and of all cameras' together
  (``joint``).

Over N runs (``aggregate``): per camera and parameter, the RMS actual error, the
RMS predicted σ and the RMS of their ratio ``z = e/σ``, which is 1 for an honest
covariance, with its 95 % two-sided bounds ``√(χ²_{0.025, 0.975}(N)/N)``; the mean
NEES with its 95 % two-sided bounds ``χ²_{0.025, 0.975}(N·dof)/N`` (the sum of N
independent NEES of an honest, Gaussian estimator is χ² with N·dof degrees of
freedom), and the fraction of runs whose NEES lies within ``χ²_{0.025, 0.975}(dof)``.

A session with an IMU adds the IMU block (``imu_montecarlo.py``): the raster → MF direction per camera
(nothing removed), the R_vf_mf error per MF axis (VF's offset removed) and the gyro bias, against their σ.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import tempfile
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from factorgraph_cal import __version__
from factorgraph_cal.analysis import evaluate
from factorgraph_cal.analysis import imu_montecarlo as imu_mc
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as calmod
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.atomic import read_regular_file
from factorgraph_cal.io.outputs import OutputDir
from factorgraph_cal.io.session import read_session
from factorgraph_cal.runs import engines
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.simulation.simulate import OPTIONAL_KEYS, ConfigError

RUN_FORMAT = "factorgraph-cal-montecarlo-run/1"
PARAMS = ("rot_x", "rot_y", "rot_z", "F_mm", "x0_px", "y0_px", "k1", "k2")
UNITS = {"rot_x": "arcsec", "rot_y": "arcsec", "rot_z": "arcsec", "F_mm": "mm", "x0_px": "px", "y0_px": "px",
         "k1": "1", "k2": "1", "mapping": "arcsec"}


# ============================================================================ χ² quantiles (no SciPy dependency)


def _regularized_gamma_p(a: float, x: float) -> float:
    """P(a, x), the regularized lower incomplete gamma function (series / Lentz continued fraction)."""
    if x <= 0:
        return 0.0
    log_pre = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1:
        term = s = 1.0 / a
        n = a
        for _ in range(100000):
            n += 1
            term *= x / n
            s += term
            if abs(term) < abs(s) * 1e-16:
                break
        return min(1.0, s * math.exp(log_pre))
    tiny = 1e-300
    b = x + 1 - a
    c, d = 1 / tiny, 1 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-16:
            break
    return max(0.0, 1.0 - math.exp(log_pre) * h)


def chi2_cdf(x: float, dof: float) -> float:
    return _regularized_gamma_p(dof / 2, x / 2)


def chi2_ppf(q: float, dof: float) -> float:
    """The q-quantile of χ²(dof), by bisection on the CDF (to 1e-12 relative)."""
    if not 0 < q < 1 or dof <= 0:
        raise ValueError(f"chi2_ppf: expected 0 < q < 1 and dof > 0, got q={q}, dof={dof}")
    lo, hi = 0.0, max(1.0, dof)
    while chi2_cdf(hi, dof) < q:
        lo, hi = hi, 2 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def mean_nees_bounds(n_runs: int, dof: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean NEES over ``n_runs`` independent runs of ``dof`` each."""
    a = (1 - level) / 2
    return chi2_ppf(a, n_runs * dof) / n_runs, chi2_ppf(1 - a, n_runs * dof) / n_runs


def rms_ratio_bounds(n_runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of RMS(e/σ) over ``n_runs`` independent Gaussian errors with honest σ."""
    lo, hi = mean_nees_bounds(n_runs, 1, level)
    return math.sqrt(lo), math.sqrt(hi)


# ============================================================================ one run


def set_key(cfg: dict, assignment: str) -> None:
    """``--set a.b=value``: the value as JSON (numbers, strings in quotes, arrays) or a bare string. The key
    must be one of the configuration's (a misspelt key would silently run the default)."""
    if "=" not in assignment or not assignment.split("=", 1)[0]:
        raise ConfigError(f"--set {assignment!r}: expected KEY=VALUE with a dotted key, e.g. noise.wrong_id_fraction=0.02")
    key, value = assignment.split("=", 1)
    node = cfg
    parts = key.split(".")
    if key in OPTIONAL_KEYS:  # known to the simulator, absent from the presets
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = None
        node = cfg
    for j, p in enumerate(parts):
        if not isinstance(node, dict):
            raise ConfigError(f"--set {assignment!r}: {'.'.join(parts[:j])!r} is not a table")
        if p not in node:
            known = ", ".join(sorted(node)) or "none"
            where = f"in {'.'.join(parts[:j])!r}" if j else "at the top level"
            raise ConfigError(f"--set {assignment!r}: unknown key {p!r} {where} (known: {known})")
        if j < len(parts) - 1:
            node = node[p]
    if isinstance(node[parts[-1]], dict):
        raise ConfigError(f"--set {assignment!r}: {key!r} is a table; set one of its keys "
                          f"({', '.join(sorted(node[parts[-1]]))})")
    try:
        node[parts[-1]] = json.loads(value)
    except json.JSONDecodeError:
        node[parts[-1]] = value  # a bare string
    except (ValueError, RecursionError) as exc:
        raise ConfigError(f"--set {assignment[:60]!r}: the value is not usable ({str(exc)[:80]})") from None


def _truth_vector(truth_cam) -> np.ndarray:
    return np.array([truth_cam.focal_length_mm, *truth_cam.principal_point_px, *truth_cam.radial_distortion])


def _nees(e: np.ndarray, P: np.ndarray) -> float:
    """eᵀ P⁻¹ e, solved on the correlation matrix (P's scales differ by orders of magnitude)."""
    s = np.sqrt(np.diag(P))
    C = P / np.outer(s, s)
    z = e / s
    return float(z @ np.linalg.solve(C, z))


def run_statistics(cal, truth) -> dict:
    """Errors of a calibration against a simulated session's truth, and what its covariance predicts."""
    tru = {t.id: t for t in truth.cameras}
    est = [{"id": r.id, "R_vf_cam": r.R_vf_cam, "p": r.intrinsics, "pixel_size_mm": r.pixel_size_mm,
            "width_px": r.width_px, "height_px": r.height_px} for r in cal.cameras]
    true_items = [dict(e, R_vf_cam=tru[e["id"]].R_vf_cam, p=_truth_vector(tru[e["id"]])) for e in est]
    actual = evaluate.mapping_error_arcsec(est, true_items)
    # the cameras' own parameters (a changing rig's terms and clock offsets, rig.py, are left out: the truth's
    # camera values hold at its reference, and the mapping at u = 0 does not depend on them)
    keep = [j for j, n in enumerate(cal.joint_parameters) if n.split(".", 1)[1] in PARAMS]
    names = [cal.joint_parameters[j] for j in keep]
    P_all = np.asarray(cal.joint_covariance)
    P = P_all[np.ix_(keep, keep)] if keep else np.zeros((0, 0))
    predicted = (evaluate.predicted_mapping_sigma_arcsec(est, names, P) if names
                 else {e["id"]: 0.0 for e in est})
    by_id = {r.id: r for r in cal.cameras}
    err = np.zeros(len(names))
    for j, full in enumerate(names):
        cid, name = full.split(".", 1)
        r = by_id[cid]
        if name.startswith("rot_"):
            err[j] = rotations.log_so3(r.R_vf_cam.T @ tru[cid].R_vf_cam)["xyz".index(name[-1])]
        else:
            k = PARAMS.index(name) - 3
            err[j] = _truth_vector(tru[cid])[k] - r.intrinsics[k]
    sig = np.sqrt(np.diag(P)) if names else np.zeros(0)
    scale = np.array([1 / ARCSEC_RAD if n.split(".", 1)[1].startswith("rot_") else 1.0 for n in names])
    cams = {}
    for r in cal.cameras:
        idx = [j for j, n in enumerate(names) if n.split(".", 1)[0] == r.id]
        cams[r.id] = {
            "mapping_actual_arcsec": actual[r.id],
            "mapping_predicted_arcsec": predicted[r.id],
            "errors": {names[j].split(".", 1)[1]: float(err[j] * scale[j]) for j in idx},
            "sigmas": {names[j].split(".", 1)[1]: float(sig[j] * scale[j]) for j in idx},
            "nees": _nees(err[idx], P[np.ix_(idx, idx)]) if idx else None,
            "dof": len(idx),
        }
    imu = imu_mc.run_statistics(cal, truth, est, true_items)  # None without an IMU block
    return {"cameras": cams, "joint": {"nees": _nees(err, P) if names else None, "dof": len(names)},
            **({"imu": imu} if imu is not None else {})}


def run_seed(cfg: dict, seed: int, options) -> dict:
    """One job: simulate ``seed`` into a temporary directory, calibrate, compare with the truth.

    Returns a small JSON-able dict; the session is removed. A seed that cannot be
    simulated or calibrated returns ``{"status": "failed", "error": ...}``.
    """
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught, \
                tempfile.TemporaryDirectory(prefix=f"fgcal-mc-{seed}-") as tmp:
            warnings.simplefilter("always")
            out = sim.write_simulation(sim.simulate(cfg, seed=seed), Path(tmp) / f"s{seed}")
            s = read_session(out)
            t1 = time.perf_counter()
            c = calmod.calibrate(s, options)
            secs = time.perf_counter() - t1
            stats = run_statistics(c, s.truth)
    except Exception as exc:
        return {"format": RUN_FORMAT, "seed": seed, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "seconds_total": time.perf_counter() - t0}
    return {"format": RUN_FORMAT, "seed": seed, "status": "ok", **stats, "sigma0": c.sigma0,
            "image_motion_sigma_arcsec": c.image_motion_sigma_arcsec, "n_observations": c.n_observations,
            "n_outliers": len(c.outliers), "seconds": secs, "seconds_total": time.perf_counter() - t0,
            "warnings": sorted({str(w.message) for w in caught})}


def study_key(cfg: dict, options) -> str:
    """What a run depends on besides its seed: the configuration, the options, the software version."""
    text = json.dumps({"config": cfg, "options": _options_dict(options), "software": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


# ============================================================================ over runs


def aggregate(runs: list[dict]) -> dict:
    """Per camera and parameter statistics over the successful runs, and the NEES per camera and joint."""
    ok = [r for r in runs if r.get("status") == "ok"]
    n = len(ok)
    out = {"n_runs": n, "n_failed": len(runs) - n, "parameters": [], "nees": [], "imu": None}
    if n == 0:
        return out
    cams = list(ok[0]["cameras"])
    z_lo, z_hi = rms_ratio_bounds(n) if n >= 1 else (math.nan, math.nan)
    for cid in cams:
        c0 = ok[0]["cameras"][cid]
        for name in [p for p in PARAMS if p in c0["errors"]]:
            e = np.array([r["cameras"][cid]["errors"][name] for r in ok])
            s = np.array([r["cameras"][cid]["sigmas"][name] for r in ok])
            out["parameters"].append({
                "camera": cid, "quantity": name, "unit": UNITS[name], "runs": n,
                "actual_rms": float(np.sqrt(np.mean(e ** 2))), "actual_mean": float(np.mean(e)),
                "predicted_rms": float(np.sqrt(np.mean(s ** 2))),
                "ratio_rms": float(np.sqrt(np.mean((e / s) ** 2))), "ratio_lo95": z_lo, "ratio_hi95": z_hi})
        a = np.array([r["cameras"][cid]["mapping_actual_arcsec"] for r in ok])
        p = np.array([r["cameras"][cid]["mapping_predicted_arcsec"] for r in ok])
        # the mapping RMS over the grid is not one Gaussian variable: no χ² bounds for its ratio
        out["parameters"].append({
            "camera": cid, "quantity": "mapping", "unit": "arcsec", "runs": n, "actual_rms": float(np.sqrt(np.mean(a ** 2))),
            "actual_mean": float(np.mean(a)), "predicted_rms": float(np.sqrt(np.mean(p ** 2))),
            "ratio_rms": float(np.sqrt(np.mean((a / p) ** 2))) if np.all(p > 0) else math.nan,
            "ratio_lo95": math.nan, "ratio_hi95": math.nan})
    for cid in [*cams, "joint"]:
        vals = [(r["joint"] if cid == "joint" else r["cameras"][cid]) for r in ok]
        dof = vals[0]["dof"]
        if not dof:
            continue
        nees = np.array([v["nees"] for v in vals])
        lo, hi = mean_nees_bounds(n, dof)
        one_lo, one_hi = chi2_ppf(0.025, dof), chi2_ppf(0.975, dof)
        out["nees"].append({"camera": cid, "dof": dof, "runs": n, "nees_mean": float(nees.mean()),
                            "mean_lo95": lo, "mean_hi95": hi,
                            "within_run_bounds": float(np.mean((nees >= one_lo) & (nees <= one_hi))),
                            "run_lo95": one_lo, "run_hi95": one_hi})
    out["imu"] = imu_mc.aggregate(ok, rms_ratio_bounds)
    return out


def _options_dict(options) -> dict:
    """The options as recorded (their ``families``, the code of a caller, left out)."""
    opts = asdict(options)
    opts.pop("families", None)
    return opts


def _csv(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if (isinstance(r.get(c), float) and math.isnan(r[c])) else
                    (f"{r[c]:.6g}" if isinstance(r.get(c), float) else r.get(c, "")) for c in columns])
    return buf.getvalue()


PARAM_COLUMNS = ["camera", "quantity", "unit", "runs", "actual_rms", "actual_mean", "predicted_rms", "ratio_rms",
                 "ratio_lo95", "ratio_hi95"]
NEES_COLUMNS = ["camera", "dof", "runs", "nees_mean", "mean_lo95", "mean_hi95", "within_run_bounds", "run_lo95",
                "run_hi95"]


def runs_csv(runs: list[dict]) -> str:
    rows = []
    for r in runs:
        if r.get("status") != "ok":
            rows.append({"seed": r["seed"], "status": r.get("status"), "error": r.get("error", "")})
            continue
        for cid, c in r["cameras"].items():
            rows.append({"seed": r["seed"], "status": "ok", "camera": cid, "sigma0": r["sigma0"],
                         "seconds": r["seconds"], "mapping_actual_arcsec": c["mapping_actual_arcsec"],
                         "mapping_predicted_arcsec": c["mapping_predicted_arcsec"],
                         "nees": c["nees"] if c["nees"] is not None else "", "dof": c["dof"],
                         **{f"error_{k}": v for k, v in c["errors"].items()},
                         **{f"sigma_{k}": v for k, v in c["sigmas"].items()}})
    cols = ["seed", "status", "camera", "sigma0", "seconds", "mapping_actual_arcsec", "mapping_predicted_arcsec",
            "nees", "dof", *[f"error_{p}" for p in PARAMS], *[f"sigma_{p}" for p in PARAMS], "error"]
    return _csv(rows, cols)


def plots(runs: list[dict], stats: dict, out_dir: Path) -> list[str]:
    """normalized_errors.png (e/σ per camera and parameter, against N(0, 1)), nees.png, mapping.png."""
    import matplotlib  # heavy (≈ 0.7 s with pyplot) and only the study's last step draws: loaded here

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in runs if r.get("status") == "ok"]
    if not ok:
        return []
    cams = list(ok[0]["cameras"])
    written = []
    fig, axes = plt.subplots(len(cams), len(PARAMS), figsize=(2.2 * len(PARAMS), 2.0 * len(cams)), squeeze=False)
    xs = np.linspace(-4, 4, 200)
    for i, cid in enumerate(cams):
        for j, name in enumerate(PARAMS):
            ax = axes[i, j]
            if name not in ok[0]["cameras"][cid]["errors"]:
                ax.set_axis_off()
                continue
            z = np.array([r["cameras"][cid]["errors"][name] / r["cameras"][cid]["sigmas"][name] for r in ok])
            ax.hist(z, bins=np.linspace(-4, 4, 17), density=True, color="tab:blue", alpha=0.7)
            ax.plot(xs, np.exp(-xs ** 2 / 2) / np.sqrt(2 * np.pi), "k-", lw=1)
            ax.set_title(f"{cid} {name}: RMS {np.sqrt(np.mean(z ** 2)):.2f}", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"normalized errors e/σ over {len(ok)} runs (black: N(0, 1))", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "normalized_errors.png", dpi=80)
    plt.close(fig)
    written.append("normalized_errors.png")

    rows = stats["nees"]
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3.0), squeeze=False)
    for ax, row in zip(axes[0], rows):
        cid = row["camera"]
        v = np.array([(r["joint"] if cid == "joint" else r["cameras"][cid])["nees"] for r in ok])
        ax.plot([r["seed"] for r in ok], v, ".", ms=4)
        ax.axhline(row["run_lo95"], color="gray", ls=":", lw=1)
        ax.axhline(row["run_hi95"], color="gray", ls=":", lw=1, label="one run, 95 %")
        ax.axhline(row["nees_mean"], color="tab:red", lw=1, label=f"mean {row['nees_mean']:.2f}")
        ax.axhspan(row["mean_lo95"], row["mean_hi95"], color="tab:green", alpha=0.3, label="mean, 95 %")
        ax.set_title(f"{cid}: NEES, dof {row['dof']}", fontsize=9)
        ax.set_xlabel("seed", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out_dir / "nees.png", dpi=80)
    plt.close(fig)
    written.append("nees.png")

    fig, ax = plt.subplots(figsize=(4.5, 4.0))
    top = 0.0
    for cid in cams:
        a = np.array([r["cameras"][cid]["mapping_actual_arcsec"] for r in ok])
        p = np.array([r["cameras"][cid]["mapping_predicted_arcsec"] for r in ok])
        ax.plot(p, a, ".", ms=4, label=cid)
        top = max(top, a.max(), p.max())
    ax.plot([0, top], [0, top], "k-", lw=0.8)
    ax.set_xlabel("predicted mapping σ (″)")
    ax.set_ylabel("actual mapping RMS error (″)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "mapping.png", dpi=80)
    plt.close(fig)
    written.append("mapping.png")
    return written


def table_text(stats: dict) -> str:
    """The closing table: ratio RMS(e/σ) per camera and parameter, the mapping, and the NEES."""
    L = []
    n = stats["n_runs"]
    if not n:
        return "no successful run\n"
    lo, hi = rms_ratio_bounds(n)
    L.append(f"RMS of actual/predicted (e/σ) over {n} runs; 95 % bounds for an honest covariance {lo:.2f} … {hi:.2f}")
    by = {}
    for row in stats["parameters"]:
        by.setdefault(row["camera"], {})[row["quantity"]] = row
    cols = [*PARAMS, "mapping"]
    L.append(f"{'camera':<8}" + "".join(f"{c:>9}" for c in cols))
    for cid, rows in by.items():
        L.append(f"{cid:<8}" + "".join(f"{rows[c]['ratio_rms']:>9.2f}" if c in rows else f"{'—':>9}" for c in cols))
    L.append("")
    L.append(f"{'NEES':<8}{'dof':>5}{'mean':>9}{'95 % bounds of the mean':>26}{'runs within 95 %':>18}")
    for row in stats["nees"]:
        bounds = f"{row['mean_lo95']:.2f} … {row['mean_hi95']:.2f}"
        L.append(f"{row['camera']:<8}{row['dof']:>5}{row['nees_mean']:>9.2f}{bounds:>26}"
                 f"{100 * row['within_run_bounds']:>17.0f}%")
    return "\n".join(L) + "\n" + imu_mc.table_text(stats.get("imu"))


# ============================================================================ the study


def _imu_progress(b) -> str:
    if not b:
        return ""
    z = [" ".join(f"{e / s:+.1f}" for e, s in zip(b[k], b["rot_sigma_arcsec"]))
         for k in ("rot_error_arcsec", "rot_error_total_arcsec")]
    return ("; raster → MF " + ", ".join(f"{v:.2f}″" for v in b["raster_mf_arcsec"].values())
            + f", R_vf_mf e/σ {z[0]} (D removed), {z[1]} (as is)")


def _run_name(seed: int) -> str:
    return f"runs/seed-{seed:06d}.json"


def _number(v, allow_none=False) -> bool:
    return (v is None and allow_none) or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _valid_run(r: dict) -> bool:
    """A run file's numbers are numbers where aggregate reads them (a hand-edited file is redone)."""
    try:
        cams = r["cameras"]
        ok = isinstance(cams, dict) and bool(cams) and isinstance(r["joint"], dict)
        ok = ok and _number(r["joint"]["nees"], True) and isinstance(r["joint"]["dof"], int)
        for c in cams.values():
            ok = ok and all(_number(c[k]) for k in ("mapping_actual_arcsec", "mapping_predicted_arcsec"))
            ok = ok and _number(c["nees"], True) and isinstance(c["dof"], int)
            ok = ok and all(isinstance(c[t], dict) and all(k in PARAMS and _number(v) for k, v in c[t].items())
                            for t in ("errors", "sigmas")) and set(c["errors"]) == set(c["sigmas"])
        ok = ok and ("imu" not in r or imu_mc.valid_run(r["imu"]))
        return bool(ok) and all(_number(r.get(k)) for k in ("sigma0", "seconds_total"))
    except (KeyError, TypeError, AttributeError):
        return False


def _load_run(out: Path, rel: str, key: str, listed: dict):
    """A finished run of this study, only if the output's manifest lists it as written."""
    if rel not in listed:
        return None
    try:
        r = json.loads(read_regular_file(out / rel, 64 << 20).decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(r, dict) or r.get("format") != RUN_FORMAT or r.get("key") != key or r.get("status") != "ok":
        return None
    return r if _valid_run(r) else None


def study(cfg: dict, options, seeds: list[int], out, *, engine="local", jobs=None, scheduler=None,
          skip_done=False, say=None, label="") -> dict:
    """Run (or, with ``skip_done``, reuse) one job per seed; write runs/, the CSVs and the plots into ``out``.

    ``out`` is a montecarlo output (outputs.OutputDir, claimed before the first run): each run's file is
    committed as it finishes, so an interrupted study keeps the runs it finished (``--skip-done`` reuses
    them when configuration, options and software version are the same); the tables and plots last.
    """
    say = say or (lambda m: None)
    engines.validate(engine, jobs, scheduler)
    with OutputDir(Path(out), "montecarlo", say=say) as od:
        return _study(cfg, options, seeds, od, engine, jobs, scheduler, skip_done, say, label)


def _study(cfg, options, seeds, od, engine, jobs, scheduler, skip_done, say, label) -> dict:
    out = od.path
    key = study_key(cfg, options)
    runs: dict[int, dict] = {}
    if skip_done:
        for seed in seeds:
            r = _load_run(out, _run_name(seed), key, od.previous)
            if r is not None:
                runs[seed] = r
        if runs:
            say(f"montecarlo: {len(runs)} of {len(seeds)} runs already done (same configuration and options): skipped")
    todo = [s for s in seeds if s not in runs]
    n_done = [0]

    def done(k, res):
        seed = todo[k]
        res = dict(res, seed=seed, key=key)
        runs[seed] = res
        n_done[0] += 1
        if res.get("status") == "ok":
            od.write(_run_name(seed), json.dumps(res, indent=1) + "\n")
            od.commit(keep=True)
            say(f"montecarlo: [{n_done[0]}/{len(todo)}] seed {seed}: joint NEES {res['joint']['nees']:.1f} "
                f"(dof {res['joint']['dof']}), mapping " + ", ".join(
                    f"{cid} {c['mapping_actual_arcsec']:.3f}/{c['mapping_predicted_arcsec']:.3f}″"
                    for cid, c in res["cameras"].items()) + _imu_progress(res.get("imu"))
                + f" ({res['seconds_total']:.1f} s)")
        else:
            od.commit(keep=True, remove=[_run_name(seed)])  # a failed run leaves no stale success behind
            say(f"montecarlo: [{n_done[0]}/{len(todo)}] seed {seed}: FAILED: {res.get('error')}")

    if todo:
        say(f"montecarlo: {len(todo)} runs {label}")
        with engines.executor(engine, jobs, scheduler, say=say) as ex:
            engines.run_jobs(ex, run_seed, [(cfg, seed, options) for seed in todo], on_done=done)
    ordered = [runs[s] for s in seeds]
    stats = aggregate(ordered)
    stats["failed"] = [{"seed": r["seed"], "error": r.get("error")} for r in ordered if r.get("status") != "ok"]
    opts = _options_dict(options)
    files = {
        "montecarlo.csv": _csv(stats["parameters"], PARAM_COLUMNS),
        "nees.csv": _csv(stats["nees"], NEES_COLUMNS),
        "runs.csv": runs_csv(ordered),
        "study.json": json.dumps({"format": "factorgraph-cal-montecarlo/1", "key": key, "label": label,
                                  "seeds": [seeds[0], seeds[-1]] if seeds else [], "options": opts, "config": cfg,
                                  "statistics": stats}, indent=1, default=str) + "\n",
    }
    if stats["imu"]:
        files["imu.csv"] = _csv(stats["imu"]["rows"], imu_mc.COLUMNS)
        files["imu_runs.csv"] = _csv(*imu_mc.runs_rows(ordered))
    for name, text in files.items():
        od.write(name, text)
    plots(ordered, stats, od.stage)
    od.commit(keep=True)
    return stats
