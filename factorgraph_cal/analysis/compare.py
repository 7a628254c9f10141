"""Has the unit changed? Calibrations of one unit side by side, with the uncertainty of their difference
(``fgcal compare``, issue 26; docs/compare.md).

**Two calibrations A, B.** Per camera the raster → VF mapping on a grid of its sensor, the rotation common
to all cameras removed (mrcal's projection difference; ``cross_validation.mapping_difference``):

    d = Π (Q g_A − g_B),   A_d = Π D,   C_d = A_d (P_A + P_B) A_dᵀ,   χ² = dᵀ C_d⁺ d on rank C_d dof

(``cross_validation.chi2_in_range``: in the range of the k parameters, not of the grid's rows). ``P_A``,
``P_B``: results.json's joint covariances (already scaled by the variance factor) over the cameras' own
parameters (rot_*, F, x0, y0, k1, k2; a changing rig's rows and the IMU's left out), aligned by name —
a parameter one calibration held has zero variance there. The two nights' data are independent; both
carry the factory priors, so where those are the same numbers on both nights ``P_A + P_B``
over-estimates the difference's covariance (the test is conservative there, never the reverse).

**Which camera moved.** A turn of one camera also moves the rotation common to all cameras, so with the
common rotation fitted on all of them the turn leaks into every camera's difference (a third of it with
three cameras). The common rotation is therefore fitted on the cameras that did not change (the
*reference cameras*): start with all; while a reference camera fails its test, leave out the camera
whose removal leaves the most consistent rest (the largest p of the rest's joint test); every camera is
then tested against the rotation fitted on the reference cameras (``_Linear.project``:
``X − E E_S⁺ X_S``, E = −[g×] on the grid). A camera changed where ``p < α / n_cameras`` (Bonferroni:
the family-wise false-alarm rate ≤ α whatever the tests' dependence); the unit changed if any camera did.
The all-cameras test (every camera's rows, the common rotation of all removed) is reported beside it.
With one reference camera left (a two-camera unit), which camera moved is not observable: a turn of one
against the other is the opposite turn of the other — said in ``attribution``.

Per camera also: the turn that best explains its mapping difference (``ω = −E_c⁺ d_c``, its own axes;
its σ is the mapping's, ≈ 0.1–0.4″), the rotation difference ``Log(R_Aᵀ R_B)`` in its own axes with σ
from ``P_A,rot + P_B,rot`` (large: the tilt trades against the principal point, method.md §5 — the
mapping test decides), the intrinsics' differences with σ; with an IMU in both, ``Log(R_vf_mf,Aᵀ
R_vf_mf,B)`` with σ from both ``imu.rotation_covariance_rad2``.

**Temperatures.** Where both calibrations have a thermal model (results.json cameras[].thermal) and the
reference temperatures differ, B is evaluated at A's, ``u = T_A − T_B`` (``rig.camera_at``), and B's rig
rows (F_ppm_per_k, rot_*_per_k) enter its covariance through ``evaluate._param_vector_effect(…, u)``.
A drift model (per hour) holds at its night's reference time: each night is compared there.

**Three or more.** Each night against the first (the trend), and one test of stability: every night's
difference to the first, stacked with the joint covariance of all nights' parameters (the first night's
enters every difference), ``χ²`` in the range (dof = rank, ≈ (N − 1) × the combinations each mapping
sees) — the same statistic as each night's mapping against the weighted mean; per camera the same, with
the reference cameras chosen as above.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re
from pathlib import Path

import numpy as np

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.analysis.imu_attitude import mount_from_results
from factorgraph_cal.analysis.virtual_camera import PIXEL_SIZE_RTOL, CalibrationMismatch
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import cross_validation as cv
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.estimation.adequacy import log10_chi2_sf
from factorgraph_cal.estimation.detections import RESIDUALS_FILE
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io import outputs
from factorgraph_cal.io.results import JOINT_PARAMETERS, ResultsError, read_results
from factorgraph_cal.io.tables import parse_utc

COMPARE_FORMAT = "factorgraph-cal-compare/1"
OUTPUT_KIND = "compare"
COMPARE_JSON, COMPARE_HTML, TREND_CSV = "compare.json", "compare.html", "trend.csv"
ALPHA = 1e-3  # default level: a camera changed where p < ALPHA / n_cameras
FIGURE_GRID = 11  # grid points per side of each sensor in compare.html's figures
INTRINSICS = cm.INTRINSICS_NAMES  # F_mm, x0_px, y0_px, k1, k2
RIG_TEMPERATURE_ROWS = ("F_ppm_per_k", "rot_x_per_k", "rot_y_per_k", "rot_z_per_k")

assert OUTPUT_KIND in outputs.KINDS  # an output kind of its own (io/outputs.py lists it)


class CompareError(ResultsError):
    """An input fgcal compare cannot compare (names the file and the key or what is missing)."""


# ============================================================================ inputs


@dataclasses.dataclass
class Night:
    path: Path  # its results.json
    label: str  # the calibration output's folder name
    res: dict
    time_utc: str | None  # the first detection's time (residuals.csv beside), else a drift model's reference


def _night_time(path: Path, res: dict) -> str | None:
    t = None
    try:
        with (path.parent / RESIDUALS_FILE).open(newline="", encoding="utf-8") as f:
            t = (next(csv.DictReader(f), None) or {}).get("time_utc")
    except (OSError, UnicodeDecodeError, csv.Error):
        t = None
    if not t:
        t = next((c["drift"].get("reference_time_utc") for c in res["cameras"] if isinstance(c.get("drift"), dict)),
                 None)
    try:
        return parse_utc(str(t))[0] if t else None
    except ValueError:
        return None


def read_night(results_path, label: str | None = None) -> Night:
    """One calibration: its results.json, read and validated (io.results.read_results)."""
    p = Path(results_path)
    outputs.refuse_interrupted(p.parent, "calibration output")
    res = read_results(p)
    return Night(p, label or (p.parent.name if p.name == "results.json" else p.stem) or str(p), res,
                 _night_time(p, res))


def _batch_nights(d: Path) -> list[Night]:
    """The calibrated sessions of an ``fgcal batch`` output: DIR/<session>/ with results.json and the
    completion marker batch.json (runs/batch.py), in the order of their nights' times (then names)."""
    found = []
    for sub in sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if (sub / "results.json").is_file() and (sub / "batch.json").is_file():
            found.append(read_night(sub / "results.json", sub.name))
    if not found:
        raise CompareError(f"{d}: an fgcal batch output with no calibrated session in it (a finished session's "
                           "folder holds results.json and batch.json)")
    return sorted(found, key=lambda n: (n.time_utc is None, n.time_utc or "", n.label))


def load_inputs(paths) -> list[Night]:
    """The nights of the inputs, in the order given: a results.json, a calibration output folder (its
    results.json), or an ``fgcal batch`` output folder (all its calibrated sessions, by time)."""
    nights = []
    for p in map(Path, paths):
        if p.is_file():
            nights.append(read_night(p))
        elif p.is_dir():
            m = outputs.read_manifest(p)
            if m is not None and m["kind"] == "batch":
                nights += _batch_nights(p)
            elif (p / "results.json").is_file():
                nights.append(read_night(p / "results.json"))
            else:
                raise CompareError(f"{p}: neither a calibration output (no results.json in it) nor an fgcal batch "
                                   "output; expected a results.json of fgcal calibrate, its output folder, or a "
                                   "folder of fgcal batch")
        else:
            raise FileNotFoundError(f"{p}: not found; expected a results.json of fgcal calibrate, its output folder, "
                                    "or a folder of fgcal batch")
    return nights


def check_same_unit(nights: list[Night]) -> None:
    """Every calibration is of the first one's cameras: the same ids, reference camera and sensors (width,
    height, pixel size), every camera estimated; else CalibrationMismatch / CompareError (exit 2) naming the
    file, the camera and the two values (as virtual_camera.check_calibration_matches does for a session)."""
    a = nights[0]
    cams_a = {c["id"]: c for c in a.res["cameras"]}
    for n in nights:
        for k, c in enumerate(n.res["cameras"]):
            if not c.get("estimated", True):
                raise CompareError(f"{n.path}: key 'cameras'[{k}].estimated: camera {c['id']!r} is not estimated "
                                   "there (its values are its prior): nothing to compare")
            if c.get("pixel_size_um") is None:
                raise CompareError(f"{n.path}: key 'cameras'[{k}].pixel_size_um: expected the pixel size (µm), which "
                                   "the mapping needs (fgcal calibrate writes it)")
    for n in nights[1:]:
        head = (f"{n.path}: the calibration of session {n.res.get('session')!r} is not of the unit of {a.path} "
                f"(session {a.res.get('session')!r})")
        ids = [c["id"] for c in n.res["cameras"]]
        if sorted(ids) != sorted(cams_a):
            raise CalibrationMismatch(f"{head}: its cameras are {', '.join(ids)}, there {', '.join(cams_a)}; "
                                      "calibrations of other cameras cannot be compared")
        if n.res["reference_camera"] != a.res["reference_camera"]:
            raise CalibrationMismatch(f"{head}: its reference camera is {n.res['reference_camera']!r}, there "
                                      f"{a.res['reference_camera']!r} (VF is defined otherwise)")
        for c in n.res["cameras"]:
            o = cams_a[c["id"]]
            here, there = (int(c["width_px"]), int(c["height_px"])), (int(o["width_px"]), int(o["height_px"]))
            if here != there:
                raise CalibrationMismatch(f"{head}: camera {c['id']!r} is {here[0]} × {here[1]} px there, "
                                          f"{there[0]} × {there[1]} px in {a.path} (another camera)")
            x, y = float(c["pixel_size_um"]), float(o["pixel_size_um"])
            if abs(x - y) > PIXEL_SIZE_RTOL * max(abs(x), abs(y)):
                raise CalibrationMismatch(f"{head}: camera {c['id']!r} has {x:g} µm pixels there, {y:g} µm in "
                                          f"{a.path} (another camera)")


# ============================================================================ parameters


def _joint(res: dict) -> tuple[list, np.ndarray]:
    names = list(res["covariance"]["parameters"])
    n = len(names)
    M = np.array(res["covariance"]["matrix"], dtype=float).reshape(n, n) if n else np.zeros((0, 0))
    return names, M


def _own_names(res: dict, ids: list) -> list:
    names = set(res["covariance"]["parameters"])
    return [f"{c}.{p}" for c in ids for p in JOINT_PARAMETERS if f"{c}.{p}" in names]


def _padded(res: dict, names: list) -> np.ndarray:
    """results.json's joint covariance over ``names`` (zeros for a parameter it does not have: held)."""
    have, M = _joint(res)
    idx = {p: k for k, p in enumerate(have)}
    sel = [idx.get(p) for p in names]
    out = np.zeros((len(names), len(names)))
    ok = [j for j, s in enumerate(sel) if s is not None]
    src = [sel[j] for j in ok]
    out[np.ix_(ok, ok)] = M[np.ix_(src, src)]
    return out


def _thermal(c: dict) -> dict | None:
    t = c.get("thermal")
    return t if isinstance(t, dict) else None


def _rig_vector(c: dict) -> np.ndarray:
    """A camera's temperature terms as rig.py's vector [a, b_x, b_y, b_z, δ, a2, b2] (zeros without them)."""
    v = np.zeros(rg.N_COMPONENTS)
    t = _thermal(c)
    if t is not None:
        v[0] = float(t["focal_length_ppm_per_k"])
        v[1:4] = np.asarray(t["rotation_rad_per_k"], dtype=float)
    return v


def _item(c: dict, u: float = 0.0) -> dict:
    """The camera as evaluate's mapping item, at temperature offset ``u`` (K) from its reference."""
    R = np.array(c["rotation"], dtype=float)
    p = np.array([c["focal_length_mm"], *c["principal_point_px"], *c["radial_distortion"]], dtype=float)
    if u:
        R, p = rg.camera_at(R, p, _rig_vector(c), u)
    return {"id": c["id"], "R_vf_cam": R, "p": p, "pixel_size_mm": float(c["pixel_size_um"]) * 1e-3,
            "width_px": int(c["width_px"]), "height_px": int(c["height_px"])}


def temperature_plan(a: Night, b: Night) -> dict:
    """Per camera: A's and B's reference temperatures (None without a thermal model) and u = T_A − T_B (K)
    at which B is evaluated (0: each at its own reference)."""
    cams_b = {c["id"]: c for c in b.res["cameras"]}
    out = {}
    for c in a.res["cameras"]:
        ta, tb = _thermal(c), _thermal(cams_b[c["id"]])
        TA = float(ta["reference_temperature_c"]) if ta else None
        TB = float(tb["reference_temperature_c"]) if tb else None
        u = TA - TB if TA is not None and TB is not None and abs(TA - TB) > 1e-9 else 0.0
        out[c["id"]] = {"a_reference_c": TA, "b_reference_c": TB, "u_k": u}
    return out


def _temperature_note(plan: dict, a: Night, b: Night) -> str:
    us = [v["u_k"] for v in plan.values()]
    both = all(v["a_reference_c"] is not None and v["b_reference_c"] is not None for v in plan.values())
    some = any(v["a_reference_c"] is not None or v["b_reference_c"] is not None for v in plan.values())
    drift = [n.label for n in (a, b) if any(isinstance(c.get("drift"), dict) for c in n.res["cameras"])]
    if any(us):
        TA = next(v["a_reference_c"] for v in plan.values() if v["u_k"])
        return (f"compared at {a.label}'s reference temperature {TA:.2f} °C: {b.label}'s thermal model evaluated "
                f"there (u = {min(us):+.2f} … {max(us):+.2f} K), its temperature rows in its covariance")
    if both:
        return "both thermal models hold at the same reference temperature: compared there"
    note = "each calibration at its own reference (constant rigs)"
    if some:
        note = ("each calibration at its own reference temperature: only one has a thermal model, so the other "
                "holds at its night's temperatures, which results.json does not record")
    if drift:
        note += f"; {', '.join(drift)}: a drift model, compared at its night's reference time"
    return note


def night_summary(n: Night) -> dict:
    rig = n.res.get("rig") or {}
    return {"path": str(n.path.resolve()), "label": n.label, "session": n.res.get("session"), "time_utc": n.time_utc,
            "reference_camera": n.res["reference_camera"], "rig_model": rig.get("model", "constant"),
            "variance_factor": n.res.get("variance_factor"), "intrinsics": n.res.get("intrinsics"),
            "mapping_sigma_arcsec": {c["id"]: c.get("mapping_sigma_arcsec") for c in n.res["cameras"]},
            "imu": bool(n.res.get("imu"))}


# ============================================================================ the linear problem


@dataclasses.dataclass
class _Linear:
    """Differences ``d`` (blocks of rows: one per night compared with the first; in each, ``size`` rows per
    camera) with ``δd = J δΘ`` over the stacked parameters Θ of the nights (covariance P), and the grid's
    ``E = −[g×]`` (every block has the first night's grid)."""

    d: np.ndarray
    J: np.ndarray
    P: np.ndarray
    E: np.ndarray
    size: int
    n_cams: int

    @property
    def n_blocks(self) -> int:
        return len(self.d) // len(self.E)

    def rows(self, cams) -> np.ndarray:
        m = len(self.E)
        per = np.concatenate([np.arange(k * self.size, (k + 1) * self.size) for k in cams]) if len(cams) else \
            np.zeros(0, dtype=int)
        return np.concatenate([b * m + per for b in range(self.n_blocks)])

    def project(self, ref) -> tuple[np.ndarray, np.ndarray]:
        """(d, J) with the rotation fitted on the reference cameras' rows removed, block by block."""
        m = len(self.E)
        rs = self.rows(ref)[: len(ref) * self.size]
        L = self.E @ np.linalg.pinv(self.E[rs])
        d, J = self.d.copy(), self.J.copy()
        for b in range(self.n_blocks):
            s = slice(b * m, (b + 1) * m)
            d[s] -= L @ self.d[s][rs]
            J[s] -= L @ self.J[s][rs]
        return d, J

    def test(self, ref, cams, projected=None) -> dict:
        d, J = projected if projected is not None else self.project(ref)
        r = self.rows(cams)
        chi2, dof = cv.chi2_in_range(J[r], self.P, d[r])
        return _test(chi2, dof)


def _test(chi2: float, dof: int) -> dict:
    lg = log10_chi2_sf(chi2, dof) if dof >= 1 else 0.0
    return {"chi2": float(chi2), "dof": int(dof), "p_value": float(10.0 ** lg), "log10_p_value": float(lg)}


def _attribute(lin: _Linear, alpha: float) -> tuple[list, dict, tuple, list]:
    """The reference cameras (module docstring), every camera's test against them, the projection, and the
    alternatives: per camera left out, the others whose leaving out would have left a consistent rest as
    well (the data do not decide between them: a turn about an axis the other cameras see poorly)."""
    n = lin.n_cams
    lg_level = math.log10(alpha / n)
    ref = list(range(n))
    alternatives = []
    while True:
        proj = lin.project(ref)
        tests = {k: lin.test(ref, [k], proj) for k in range(n)}
        if len(ref) <= 1 or all(tests[k]["log10_p_value"] >= lg_level for k in ref):
            return ref, tests, proj, alternatives
        cand = {}
        for k in ref:
            rest = [j for j in ref if j != k]
            pr = lin.project(rest)
            ok = all(lin.test(rest, [j], pr)["log10_p_value"] >= lg_level for j in rest)
            cand[k] = (ok, lin.test(rest, rest, pr)["log10_p_value"], tests[k]["chi2"])
        drop = max(ref, key=lambda k: cand[k])  # a consistent rest first, then the most consistent one
        if cand[drop][0]:
            alternatives.append((drop, [k for k in ref if k != drop and cand[k][0]]))
        ref.remove(drop)


@dataclasses.dataclass
class _Pair:
    """Night ``b`` against night ``a``: their mapping difference and its Jacobian over [θ_a; θ_b; B's rig rows]."""

    a: Night
    b: Night
    ids: list
    names: list  # the cameras' own parameters (aligned by name)
    rig_names: list  # B's temperature rows in its covariance (where it is evaluated at A's temperature)
    plan: dict
    items_a: list
    items_b: list
    md: cv.MappingDifference
    A_rig: np.ndarray
    P_a: np.ndarray  # over names
    P_b: np.ndarray  # over names + rig_names


def _pair(a: Night, b: Night, names: list) -> _Pair:
    ids = [c["id"] for c in a.res["cameras"]]
    cams_b = {c["id"]: c for c in b.res["cameras"]}
    plan = temperature_plan(a, b)
    items_a = [_item(c) for c in a.res["cameras"]]
    items_b = [_item(cams_b[cid], plan[cid]["u_k"]) for cid in ids]
    md = cv.mapping_difference(items_a, items_b, names)
    have_b = set(b.res["covariance"]["parameters"])
    rig_names = [f"{cid}.{r}" for cid in ids if plan[cid]["u_k"] for r in RIG_TEMPERATURE_ROWS
                 if f"{cid}.{r}" in have_b]
    E = -rotations.skew(md.g).reshape(-1, 3)
    Pi = np.eye(len(E)) - E @ np.linalg.pinv(E)
    D = np.zeros((len(md.d), len(rig_names)))
    for j, full in enumerate(rig_names):
        cid, pname = full.split(".", 1)
        k = ids.index(cid)
        D[k * md.size:(k + 1) * md.size, j] = evaluate._param_vector_effect(items_a[k], pname, 0.0, cv.CV_GRID,
                                                                            plan[cid]["u_k"])
    return _Pair(a, b, ids, names, rig_names, plan, items_a, items_b, md, Pi @ D,
                 _padded(a.res, names), _padded(b.res, names + rig_names))


def _pair_linear(p: _Pair) -> _Linear:
    q, r = len(p.names), len(p.rig_names)
    J = np.hstack([p.md.A, -p.md.A, -p.A_rig])
    P = np.zeros((2 * q + r, 2 * q + r))
    P[:q, :q] = p.P_a
    P[q:, q:] = p.P_b
    return _Linear(p.md.d, J, P, -rotations.skew(p.md.g).reshape(-1, 3), p.md.size, len(p.ids))


def _stacked_linear(pairs: list[_Pair]) -> _Linear:
    """Every night's difference to the first, stacked: ``J`` over [θ_0; θ_1, rig_1; θ_2, rig_2; …]."""
    q = len(pairs[0].names)
    widths = [q + len(p.rig_names) for p in pairs]
    Q = q + sum(widths)
    m = len(pairs[0].md.d)
    J = np.zeros((m * len(pairs), Q))
    P = np.zeros((Q, Q))
    P[:q, :q] = pairs[0].P_a
    at = q
    for b, (p, w) in enumerate(zip(pairs, widths)):
        s = slice(b * m, (b + 1) * m)
        J[s, :q] = p.md.A
        J[s, at:at + q] = -p.md.A
        J[s, at + q:at + w] = -p.A_rig
        P[at:at + w, at:at + w] = p.P_b
        at += w
    return _Linear(np.concatenate([p.md.d for p in pairs]), J, P, -rotations.skew(pairs[0].md.g).reshape(-1, 3),
                   pairs[0].md.size, len(pairs[0].ids))


# ============================================================================ the comparison of two


def _sig(var) -> float:
    return float(np.sqrt(max(float(var), 0.0)))


def _differences(p: _Pair) -> dict:
    """Per camera the rotation difference Log(R_Aᵀ R_B) (its axes) and the intrinsics' (B − A), each with σ
    from the pair's covariance (B's temperature rows through u)."""
    q, r = len(p.names), len(p.rig_names)
    P = np.zeros((2 * q + r, 2 * q + r))
    P[:q, :q] = p.P_a
    P[q:, q:] = p.P_b
    col_a = {n: j for j, n in enumerate(p.names)}
    col_b = {n: q + j for j, n in enumerate(p.names + p.rig_names)}
    ref = p.a.res["reference_camera"]
    cams_b = {c["id"]: c for c in p.b.res["cameras"]}
    out = {}
    for k, cid in enumerate(p.ids):
        u = p.plan[cid]["u_k"]
        a_item, b_item = p.items_a[k], p.items_b[k]

        def sigma(name, jb=1.0, rig=None, rig_factor=0.0):
            g = np.zeros(len(P))
            if f"{cid}.{name}" in col_a:
                g[col_a[f"{cid}.{name}"]] -= 1.0
                g[col_b[f"{cid}.{name}"]] += jb
            if rig is not None and f"{cid}.{rig}" in col_b:
                g[col_b[f"{cid}.{rig}"]] += rig_factor
            return _sig(g @ P @ g)

        entry = {}
        if cid != ref:
            dr = rotations.log_so3(a_item["R_vf_cam"].T @ b_item["R_vf_cam"])
            entry["rotation_difference_rad"] = [float(x) for x in dr]
            entry["rotation_difference_sigma_rad"] = [sigma(f"rot_{ax}", rig=f"rot_{ax}_per_k", rig_factor=u)
                                                      for ax in "xyz"]
        else:
            entry["rotation_difference_rad"] = None  # VF's definition: the identity in both
            entry["rotation_difference_sigma_rad"] = None
        a_ppm = _rig_vector(cams_b[cid])[0]
        intr = {}
        for j, name in enumerate(INTRINSICS):
            diff = float(b_item["p"][j] - a_item["p"][j])
            if name == "F_mm":
                s = sigma(name, jb=1.0 + 1e-6 * a_ppm * u, rig="F_ppm_per_k",
                          rig_factor=float(cams_b[cid]["focal_length_mm"]) * 1e-6 * u)
            else:
                s = sigma(name)
            intr[name] = {"difference": diff, "sigma": s}
        entry["intrinsics_difference"] = intr
        out[cid] = entry
    return out


def _camera_numbers(p: _Pair, lin: _Linear, proj, k: int) -> dict:
    """Camera k's mapping difference against the reference cameras: RMS, max (″), its predicted σ (RMS of
    the grid's σ), and the turn that best explains it (its own axes) with σ."""
    d, J = proj
    r = lin.rows([k])
    vec = d[r].reshape(-1, 3)
    C = J[r] @ lin.P @ J[r].T
    n_pts = len(vec)
    L = -np.linalg.pinv(lin.E[k * lin.size:(k + 1) * lin.size])
    R = p.items_a[k]["R_vf_cam"]
    w = R.T @ (L @ d[r])
    Cw = R.T @ L @ C @ L.T @ R
    return {"mapping_difference_rms_arcsec": float(np.sqrt(np.mean(np.sum(vec ** 2, axis=1))) / ARCSEC_RAD),
            "mapping_difference_max_arcsec": float(np.max(np.linalg.norm(vec, axis=1)) / ARCSEC_RAD),
            "mapping_difference_sigma_arcsec": float(np.sqrt(max(np.trace(C), 0.0) / n_pts) / ARCSEC_RAD),
            "turn_rad": [float(x) for x in w], "turn_sigma_rad": [_sig(Cw[i, i]) for i in range(3)]}


def _alternatives(ids, alternatives) -> list[dict]:
    """compare.json ``alternatives``: per camera left out of the reference cameras, the others that would
    have explained the difference as well (leaving them out instead also left a consistent rest)."""
    return [{"left_out": ids[k], "as_well": [ids[j] for j in alt]} for k, alt in alternatives if alt]


def _attribution_note(ids, ref, changed, alternatives=()) -> str:
    names = [ids[k] for k in ref]
    if len(ids) == 1:
        return "one camera: only its own mapping's shape can change (its rotation is VF's)"
    if len(ref) == len(ids):
        return "the common rotation fitted on all cameras"
    note = f"the common rotation fitted on {', '.join(names)}, which did not change; the others tested against it"
    if len(ref) == 1:
        note += (f" — with one reference camera left, which cameras moved is not observable (a turn of one against "
                 f"{names[0]} is the opposite turn of {names[0]}); changed against it: "
                 f"{', '.join(c for c in changed if c) or 'none'}")
    amb = [(ids[k], [ids[j] for j in alt]) for k, alt in alternatives if alt]
    if amb and len(ids) > 2:
        note += "; not decided by these calibrations: " + "; ".join(
            f"{' or '.join(a)} instead of {k} would explain the difference as well" for k, a in amb) + \
            " (a turn about an axis the other cameras see poorly, or a change near the noise)"
    return note


def _imu_difference(a: Night, b: Night) -> dict | None:
    ma, mb = mount_from_results(a.res, a.path), mount_from_results(b.res, b.path)
    if ma is None or mb is None:
        return None
    dr = rotations.log_so3(ma.R_vf_mf.T @ mb.R_vf_mf)
    P = np.asarray(ma.P_x_mf) + np.asarray(mb.P_x_mf)
    return {"rotation_difference_rad": [float(x) for x in dr],
            "rotation_difference_sigma_rad": [_sig(P[i, i]) for i in range(3)],
            "what": "Log(R_vf_mf,Aᵀ R_vf_mf,B) in MF's axes; σ from both calibrations' rotation_covariance_rad2 "
                    "(VF's own uncertainty, ≈ 10″ about the horizontal axes, is in it)"}


def _compare_pair(p: _Pair, alpha: float) -> dict:
    lin = _pair_linear(p)
    n = len(p.ids)
    ref, tests, proj, alternatives = _attribute(lin, alpha)
    lg_level = math.log10(alpha / n)
    all_test = lin.test(list(range(n)), list(range(n)))
    all_test["changed"] = all_test["log10_p_value"] < math.log10(alpha)
    diffs = _differences(p)
    cams = []
    for k, cid in enumerate(p.ids):
        t = tests[k]
        entry = {"id": cid, "changed": bool(t["log10_p_value"] < lg_level), "p_value": t["p_value"],
                 "log10_p_value": t["log10_p_value"], "chi2": t["chi2"], "dof": t["dof"],
                 **_camera_numbers(p, lin, proj, k), **diffs[cid],
                 "temperature": p.plan[cid]}
        cams.append(entry)
    changed_ids = [c["id"] for c in cams if c["changed"]]
    return {"changed": bool(changed_ids), "a": night_summary(p.a), "b": night_summary(p.b),
            "temperature": {"note": _temperature_note(p.plan, p.a, p.b),
                            "compared_at_c": next((v["a_reference_c"] for v in p.plan.values() if v["u_k"]), None)},
            "all_cameras": all_test, "reference_cameras": [p.ids[k] for k in ref],
            "alternatives": _alternatives(p.ids, alternatives),
            "attribution": _attribution_note(p.ids, ref, changed_ids, alternatives), "cameras": cams,
            "imu": _imu_difference(p.a, p.b), "_ref": ref}


# ============================================================================ the figures' fields


def fine_field(p: _Pair, ref_ids: list, n: int = FIGURE_GRID) -> list[dict]:
    """Per camera on an n × n grid of its sensor: the raster points, the mapping difference A − B (camera
    A's axes, ″; the rotation fitted on the reference cameras removed) and its predicted σ per point
    (``sqrt tr`` of the point's 3 × 3 block of J P Jᵀ, ″): compare.html's vector field and heat map."""
    dA = [evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
          for c in p.items_a]
    dB = [evaluate.mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
          for c in p.items_b]
    gA, gB = np.concatenate(dA), np.concatenate(dB)
    Q = rotations.solve_wahba(gA, gB)
    d = (gA @ Q.T - gB).ravel()
    size = 3 * n * n
    D = np.zeros((len(d), len(p.names)))
    for j, full in enumerate(p.names):
        cid, pname = full.split(".", 1)
        k = p.ids.index(cid)
        D[k * size:(k + 1) * size, j] = evaluate._param_vector_effect(p.items_a[k], pname, evaluate._STEP[pname], n)
    Dr = np.zeros((len(d), len(p.rig_names)))
    for j, full in enumerate(p.rig_names):
        cid, pname = full.split(".", 1)
        k = p.ids.index(cid)
        Dr[k * size:(k + 1) * size, j] = evaluate._param_vector_effect(p.items_a[k], pname, 0.0, n,
                                                                       p.plan[cid]["u_k"])
    lin0 = _pair_linear(p)
    lin = _Linear(d, np.hstack([D, -D, -Dr]), lin0.P, -rotations.skew(gA).reshape(-1, 3), size, len(p.ids))
    dd, J = lin.project([p.ids.index(c) for c in ref_ids])
    var = np.einsum("ij,jk,ik->i", J, lin.P, J)
    out = []
    for k, c in enumerate(p.items_a):
        s = slice(k * size, (k + 1) * size)
        x, y = evaluate.sensor_grid(c["width_px"], c["height_px"], n)
        vec = dd[s].reshape(-1, 3) @ c["R_vf_cam"]  # VF → camera axes (rows: Rᵀ v)
        sig = np.sqrt(np.maximum(var[s].reshape(-1, 3).sum(axis=1), 0.0))
        out.append({"id": c["id"], "x_px": x, "y_px": y, "width_px": c["width_px"], "height_px": c["height_px"],
                    "dx_arcsec": vec[:, 0] / ARCSEC_RAD, "dy_arcsec": vec[:, 1] / ARCSEC_RAD,
                    "norm_arcsec": np.linalg.norm(dd[s].reshape(-1, 3), axis=1) / ARCSEC_RAD,
                    "sigma_arcsec": sig / ARCSEC_RAD, "n": n})
    return out


# ============================================================================ all of it


def _stability(pairs: list[_Pair], alpha: float) -> dict:
    lin = _stacked_linear(pairs)
    ids = pairs[0].ids
    n = len(ids)
    ref, tests, _, alternatives = _attribute(lin, alpha)
    lg_level = math.log10(alpha / n)
    all_test = lin.test(list(range(n)), list(range(n)))
    cams = [{"id": cid, "changed": bool(tests[k]["log10_p_value"] < lg_level), **tests[k]} for k, cid in enumerate(ids)]
    changed_ids = [c["id"] for c in cams if c["changed"]]
    return {"changed": bool(changed_ids), **all_test, "n_nights": len(pairs) + 1,
            "reference_cameras": [ids[k] for k in ref], "alternatives": _alternatives(ids, alternatives),
            "attribution": _attribution_note(ids, ref, changed_ids, alternatives), "cameras": cams,
            "what": "every night's mapping difference to the first, stacked with the joint covariance of all nights' "
                    "parameters (the first night's in every difference): the χ² of the nights' mappings about their "
                    "weighted mean, dof = rank (≈ (N − 1) × the parameter combinations each mapping sees)"}


def compare(nights: list[Night], alpha: float = ALPHA) -> dict:
    """compare.json's content (docs/compare.md), with the figures' fields under ``_fields`` (not written):
    two nights A, B; or with three or more, each against the first, the trend and the stability test."""
    if len(nights) < 2:
        raise CompareError("fgcal compare needs two or more calibrations, got "
                           f"{len(nights)}{f' ({nights[0].path})' if nights else ''}")
    check_same_unit(nights)
    ids = [c["id"] for c in nights[0].res["cameras"]]
    names = [f"{c}.{p}" for c in ids for p in JOINT_PARAMETERS
             if any(f"{c}.{p}" in set(_own_names(n.res, ids)) for n in nights)]
    pairs = [_pair(nights[0], n, names) for n in nights[1:]]
    results = [_compare_pair(p, alpha) for p in pairs]
    n = len(ids)
    level = {"alpha": alpha, "per_camera": alpha / n, "n_cameras": n,
             "rule": f"a camera changed where its test's p < {alpha:g} / {n} (Bonferroni over the cameras: a unit that "
                     f"did not change is called changed in at most {100 * alpha:g} % of comparisons); the unit changed "
                     "if any camera did"}
    last = results[-1]
    out = {"format": COMPARE_FORMAT, "changed": last["changed"], "level": level,
           "grid": {"points_per_side": cv.CV_GRID, "figure_points_per_side": FIGURE_GRID},
           **{k: v for k, v in last.items() if k not in ("changed", "_ref")}}
    out["_fields"] = [fine_field(pairs[-1], last["reference_cameras"])]  # A − B (the first night to the last)
    if len(nights) >= 3:
        st = _stability(pairs, alpha)
        out["changed"] = st["changed"]
        out["stability"] = st
        out["nights"] = [night_summary(x) for x in nights]
        out["pairs"] = [{"a_index": 0, "b_index": j + 1, **{k: v for k, v in r.items() if k != "_ref"}}
                        for j, r in enumerate(results)]
        by_id = {c["id"]: c for c in st["cameras"]}
        out["cameras"] = [{**c, **{k: by_id[c["id"]][k] for k in ("changed", "p_value", "log10_p_value", "chi2",
                                                                   "dof")}} for c in last["cameras"]]
        out["cameras_note"] = ("changed, p_value, chi2, dof: the stability test over all nights; the differences: "
                               "the first night to the last")
    return out


def public(result: dict) -> dict:
    """compare.json's content (without the figures' fields)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


# ============================================================================ the trend


TREND_HEADER = ("night", "label", "time_utc", "camera", "quantity", "value", "sigma", "unit")


def trend_rows(result: dict) -> list[dict]:
    """Each night against the first, per camera and quantity (trend.csv; the first night's rows are 0)."""
    nights = result.get("nights") or [result["a"], result["b"]]
    pairs = result.get("pairs") or [{"b_index": 1, **{k: result[k] for k in ("cameras",)}}]
    rows = []
    ids = [c["id"] for c in pairs[0]["cameras"]]
    first = {"night": 0, "label": nights[0]["label"], "time_utc": nights[0]["time_utc"]}
    for cid in ids:
        for qn, unit in _QUANTITIES:
            rows.append({**first, "camera": cid, "quantity": qn, "value": 0.0, "sigma": None, "unit": unit})
    for pr in pairs:
        nb = nights[pr["b_index"]]
        base = {"night": pr["b_index"], "label": nb["label"], "time_utc": nb["time_utc"]}
        for c in pr["cameras"]:
            for qn, unit in _QUANTITIES:
                v, s = _quantity(c, qn)
                if v is not None:
                    rows.append({**base, "camera": c["id"], "quantity": qn, "value": v, "sigma": s, "unit": unit})
    return rows


_QUANTITIES = (("mapping_difference_rms", "arcsec"), ("turn_x", "arcsec"), ("turn_y", "arcsec"),
               ("turn_z", "arcsec"), ("rotation_x", "arcsec"), ("rotation_y", "arcsec"), ("rotation_z", "arcsec"),
               ("F_mm", "mm"), ("x0_px", "px"), ("y0_px", "px"), ("k1", "1"), ("k2", "1"))


def _quantity(c: dict, q: str):
    if q == "mapping_difference_rms":
        return c["mapping_difference_rms_arcsec"], c["mapping_difference_sigma_arcsec"]
    if q.startswith("turn_"):
        i = "xyz".index(q[-1])
        return c["turn_rad"][i] / ARCSEC_RAD, c["turn_sigma_rad"][i] / ARCSEC_RAD
    if q.startswith("rotation_"):
        if c["rotation_difference_rad"] is None:
            return None, None
        i = "xyz".index(q[-1])
        return c["rotation_difference_rad"][i] / ARCSEC_RAD, c["rotation_difference_sigma_rad"][i] / ARCSEC_RAD
    d = c["intrinsics_difference"][q]
    return d["difference"], d["sigma"]


def trend_csv(result: dict) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TREND_HEADER)
    for r in trend_rows(result):
        w.writerow([r["night"], r["label"], r["time_utc"] or "", r["camera"], r["quantity"], f"{r['value']:.9g}",
                    "" if r["sigma"] is None else f"{r['sigma']:.9g}", r["unit"]])
    return buf.getvalue()


# ============================================================================ names and text


def default_output(first_input, nights: list[Night]) -> Path:
    """``compare-<A>-<B>`` beside the first input (A, B: the first and last nights' labels)."""
    p = Path(first_input).resolve()
    beside = p.parent.parent if p.is_file() else p.parent

    def safe(s):
        s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(s)).lstrip(".") or "night"
        return s[:60]

    return beside / f"compare-{safe(nights[0].label)}-{safe(nights[-1].label)}"


def p_text(t: dict) -> str:
    lg = t["log10_p_value"]
    return f"{t['p_value']:.2g}" if lg > -300 else f"1e{lg:.0f}"


def table_lines(result: dict) -> list[str]:
    """stdout: the nights, one line per camera (id, RMS ″, σ ″, χ²/dof, p, changed), the all-cameras test
    and the verdict; with three or more nights the stability test per camera and each night's line."""
    L = []
    nights = result.get("nights") or [result["a"], result["b"]]
    for k, n in enumerate(nights):
        tag = "AB"[k] if len(nights) == 2 else f"{k}"
        L.append(f"{tag}  {n['label']}  session {n['session']}, {n['time_utc'] or 'time unknown'}  ({n['path']})")
    L.append(f"temperature: {result['temperature']['note']}")
    if len(nights) >= 3:
        st = result["stability"]
        L.append(f"stability over {len(nights)} nights (χ²/dof, p, changed: each camera's mappings about their "
                 "weighted mean; RMS, σ: the first night to the last):")
        L += _camera_table(result["pairs"][-1]["cameras"], st["cameras"])
        L.append(f"all cameras: χ² {st['chi2']:.1f} on {st['dof']} dof, p {p_text(st)}; reference cameras "
                 f"{', '.join(st['reference_cameras'])}")
        for pr in result["pairs"]:
            ch = [c["id"] for c in pr["cameras"] if c["changed"]]
            L.append(f"  night {pr['b_index']} ({pr['b']['label']}) against night 0: "
                     + (f"CHANGED: {', '.join(ch)}" if ch else "not changed")
                     + f" (all cameras p {p_text(pr['all_cameras'])})")
        verdict = "the unit was NOT stable" if result["changed"] else "the unit was stable"
    else:
        L += _camera_table(result["cameras"])
        t = result["all_cameras"]
        L.append(f"all cameras: χ² {t['chi2']:.1f} on {t['dof']} dof, p {p_text(t)}; {result['attribution']}")
        if result.get("imu"):
            im = result["imu"]
            L.append("IMU R_vf_mf: " + ", ".join(f"{v / ARCSEC_RAD:+.2f} ± {s / ARCSEC_RAD:.2f}″" for v, s in
                                                 zip(im["rotation_difference_rad"], im["rotation_difference_sigma_rad"])))
        verdict = "the unit CHANGED" if result["changed"] else "the unit has not changed"
    lv = result["level"]
    L.append(f"{verdict} (a camera changed where p < {lv['alpha']:g}/{lv['n_cameras']}, Bonferroni)")
    return L


def _camera_table(cams: list, tests: list | None = None) -> list[str]:
    tests = tests or cams
    w = max(6, *(len(c["id"]) for c in cams))
    L = [f"{'camera':<{w}}  {'RMS ″':>8}  {'σ ″':>7}  {'χ²/dof':>14}  {'p':>8}  changed"]
    for c, t in zip(cams, tests):
        L.append(f"{c['id']:<{w}}  {c['mapping_difference_rms_arcsec']:8.3f}  {c['mapping_difference_sigma_arcsec']:7.3f}"
                 f"  {t['chi2']:9.1f}/{t['dof']:<4d}  {p_text(t):>8}  {'CHANGED' if t['changed'] else 'no'}")
    return L
