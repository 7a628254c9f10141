"""Adequacy (issue 25, shared method.md §11): does the model explain the residuals to their noise?  The
residual-structure tests and the verdict, as functions of arrays over the stars a calibration used at full
weight; each test is a χ² against its degrees of freedom and a p-value (``scipy.stats.chi2``).

If the model is right, each star's residual in the ideal image plane, ``e = (ex, ey)`` px, is N(0, σ²) per
axis with σ the noise model's (after the variance components), independently between stars — up to the
leverage of the fitted parameters, which takes a few degrees of freedom out of the sums below and so makes
the tests slightly conservative (fewer false alarms, never more).

**Over the sensor** (``sensor_structure``), per camera: the sensor cut into an ``nx × ny`` grid, in each bin
``b`` the inverse-variance weighted mean residual ``m_b = Σ w e / Σ w`` (``w = 1/σ²``), whose variance per axis
is ``σ_b² = 1/Σ w`` (``Σσ²/n²`` when all σ are equal), and

    χ² = Σ_b |m_b|² / σ_b²,   dof = 2 × (bins used)            (bins with < MIN_STARS_PER_BIN stars skipped)

When a parameter the calibration fitted already absorbs a pattern (``fitted``), its least-squares fit to the
``m_b`` (weights ``1/σ_b²``) is removed first and its coefficients come off the dof.  The pattern named is the
first of PATTERNS (simplest first; OpenCV's model, ``u, v = (x − x0, y − y0) / R``, ``R`` the sensor's
half-diagonal, ``r² = u² + v²``) to whose weighted least-squares fit to the bin means no other pattern adds
significantly (``chi2.sf(Δχ², k) ≥ PATTERN_LEVEL`` for the χ² Δχ² it adds with its ``k`` coefficients; the
patterns are correlated — r² has a mean, so a shift looks partly like a thin prism — and the simplest
sufficient one is the answer), else the one that alone explains most significantly:

    shift        (1, 0), (0, 1)
    rotation     (−v, u)                                   (about the boresight)
    radial       (u, v), r² (u, v)                         (focal length, k1)
    decentering  (2uv, r² + 2v²), (r² + 2u², 2uv)          (p1, p2)
    thin-prism   (r², 0), (0, r²)                          (s1, s3)

and "unexplained" where it explains less than half of the χ² beyond its dof (``χ² − dof``).

**In time** (``time_structure``), per camera: the night cut into up to MAX_TIME_BINS bins of whole frames with
about equal star counts; in each bin ``b`` the weighted least-squares similarity of the residual field about
the principal point,

    e ≈ [tx, ty] + s · (x − x0, y − y0) + ω · (−(y − y0), x − x0)       β_b = (tx, ty, s, ω),  N_b = XᵀWX

of which the tested components (``components``; by default scale and rotation: the per-frame image-motion
tilts of the calibration absorb each frame's shift, so under the model the shifts are not N(0, N_b⁻¹) and
testing them would only dilute the test) have the marginal covariance ``C_b`` (that block of ``N_b⁻¹``).  The
constant part of β over the night is the sensor test's business (and the calibration's focal length and roll
absorb it), so both tests are of the change about the night's weighted mean ``β̄ = (Σ C_b⁻¹)⁻¹ Σ C_b⁻¹ β_b``:

    time_structure:  χ² = Σ_b (β_b − β̄)ᵀ C_b⁻¹ (β_b − β̄),       dof = k (B − 1)
    time_drift:      β_b = c + d (z_b − z̄) by generalized least squares,  χ² = d̂ᵀ Cov(d̂)⁻¹ d̂,  dof = k

(``k`` components, ``B`` bins; ``z_b`` the bin's mean temperature where one is given and varies, else its mean
time in hours).  The first sees any change (steps, a random walk); the second a steady drift, with the power
of k dof instead of k (B − 1).  Each reports the drift per hour (and per kelvin) of scale (ppm), rotation (″)
and shift (px) from straight lines of the bins' values; the pattern is the component with the most
significant share.

**The verdict** (``verdict``): a test fails where ``p < alpha / n`` over its ``n`` tests (Bonferroni).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
from scipy.stats import chi2

from factorgraph_cal.constants import ARCSEC_RAD

ALPHA = 1e-3  # the verdict's false-alarm rate per calibration under the model (≤ 0.1 %), split over the tests
PATTERN_LEVEL = 0.01  # a test's structure is named (pattern) where its p < this; the verdict's levels are lower
P_FLOOR = 1e-300  # p-values below this are reported as this (log10_p_value carries the exact size)
MIN_STARS_PER_BIN = 10  # a sensor bin with fewer stars is skipped (its stars unused)
STARS_PER_SENSOR_BIN = 150  # the sensor grid has about n / this bins ...
MIN_SENSOR_BINS, MAX_SENSOR_BINS = 4, 16  # ... within these: smooth patterns need no finer grid, more bins dilute
MIN_SENSOR_STARS = 50  # a camera with fewer stars is not tested over the sensor (said in a note)
MAX_TIME_BINS = 10  # the night in at most this many bins of whole frames ...
MIN_STARS_PER_TIME_BIN = 50  # ... each with about this many stars at least
MIN_TIME_BINS = 3  # fewer cannot tell a drift from the night's mean: the camera is not tested in time
MAX_CONDITION = 1e10  # a time bin whose similarity fit is worse conditioned is skipped
TIME_COMPONENTS = ("shift", "scale", "rotation")
_COLUMNS = {"shift": (0, 1), "scale": (2,), "rotation": (3,)}  # their places in β = (tx, ty, s, ω)

PATTERNS = ("shift", "rotation", "radial", "decentering", "thin-prism")


@dataclass(frozen=True)
class AdequacyTest:
    """One test: the χ² ``statistic`` on ``dof`` degrees of freedom and its p-value under the model (at least
    P_FLOOR; ``log10_p_value`` exact); ``what`` one sentence for the user; ``camera`` the camera id it is of;
    ``pattern`` the structure it found (named where p < PATTERN_LEVEL), ``detail`` its size in words."""

    name: str
    statistic: float
    dof: int
    p_value: float
    what: str
    camera: str | None = None
    pattern: str | None = None
    detail: str | None = None
    log10_p_value: float = float("nan")

    def __post_init__(self):
        if not math.isfinite(self.log10_p_value):  # given p only: its log as far as a float carries it
            object.__setattr__(self, "log10_p_value", math.log10(max(float(self.p_value), P_FLOOR)))
        object.__setattr__(self, "p_value", max(float(self.p_value), P_FLOOR))

    def to_dict(self) -> dict:
        return {"name": self.name, "statistic": _finite(self.statistic), "dof": int(self.dof),
                "p_value": _finite(self.p_value), "log10_p_value": _finite(self.log10_p_value), "what": self.what,
                "camera": self.camera, "pattern": self.pattern, "detail": self.detail}


class Tests(NamedTuple):
    """What a structure function returns: its tests, and a note for each camera (or bin) it could not test."""

    tests: list
    notes: list


def chi2_test(name: str, statistic: float, dof: int, what: str, camera: str | None = None,
              pattern: str | None = None, detail: str | None = None) -> AdequacyTest:
    """An AdequacyTest of a χ² ``statistic`` on ``dof`` degrees of freedom, its p-value ``chi2.sf``."""
    if math.isnan(statistic):
        raise ValueError(f"{name}: the χ² statistic is NaN")
    lg = log10_chi2_sf(statistic, dof)
    return AdequacyTest(name, float(statistic), int(dof), 10.0 ** lg, what, camera, pattern, detail, lg)


def log10_chi2_sf(statistic: float, dof: int) -> float:
    """log10 of ``chi2.sf(statistic, dof)``, finite however large the statistic: ``chi2.logsf``, and where that
    underflows the leading term of the upper incomplete gamma function's asymptotic series,
    ``log Q(a, z) ≈ (a − 1) log z − z − log Γ(a)`` (a = dof/2, z = statistic/2, z ≫ a)."""
    if dof <= 0:
        raise ValueError(f"a χ² test needs dof ≥ 1, got {dof}")
    x = min(float(statistic), np.finfo(float).max)
    ls = float(chi2.logsf(x, dof))
    if not math.isfinite(ls):
        a, z = dof / 2.0, x / 2.0
        ls = (a - 1.0) * math.log(z) - z - math.lgamma(a)
    return max(ls / math.log(10.0), -np.finfo(float).max)


def _finite(x: float) -> float:
    x = float(x)
    return float(np.clip(np.nan_to_num(x, nan=0.0), -np.finfo(float).max, np.finfo(float).max))


# ---------------------------------------------------------------- inputs


class _Stars(NamedTuple):
    camera: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    ex_px: np.ndarray
    ey_px: np.ndarray
    sigma_px: np.ndarray
    sensor_px: np.ndarray  # (C, 2) width, height
    x0_px: np.ndarray  # (C,)
    y0_px: np.ndarray
    ids: list


def _checked(camera, x_px, y_px, ex_px, ey_px, sigma_px, sensor_px, camera_ids, x0_px, y0_px, **extra) -> tuple:
    """The arrays as float (camera as int), one length; a ValueError naming the array that is not finite, not
    positive (σ, sensor) or out of range (camera)."""
    sensor = np.asarray(sensor_px, dtype=float).reshape(-1, 2)
    n_cam = len(sensor)
    if not np.all(np.isfinite(sensor)) or np.any(sensor <= 0):
        raise ValueError("sensor_px: every camera's width and height must be positive and finite")
    arrays = {"x_px": x_px, "y_px": y_px, "ex_px": ex_px, "ey_px": ey_px, "sigma_px": sigma_px,
              **{k: v for k, v in extra.items() if v is not None}}
    cam = np.asarray(camera)
    n = len(cam)
    out = {}
    for name, a in arrays.items():
        a = np.asarray(a, dtype=float).ravel()
        if len(a) != n:
            raise ValueError(f"{name}: {len(a)} values for {n} stars (camera has {n})")
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(f"{name}: {int(bad.sum())} of {n} values are NaN or infinite (first at star "
                             f"{int(np.argmax(bad))})")
        out[name] = a
    if np.any(out["sigma_px"] <= 0):
        raise ValueError(f"sigma_px: {int(np.sum(out['sigma_px'] <= 0))} of {n} values are not positive; every "
                         "star's noise σ must be > 0")
    if n and (not np.issubdtype(cam.dtype, np.integer) or cam.min() < 0 or cam.max() >= n_cam):
        raise ValueError(f"camera: integer indices 0…{n_cam - 1} into sensor_px expected")
    ids = [f"camera {i}" for i in range(n_cam)] if camera_ids is None else [str(c) for c in camera_ids]
    if len(ids) != n_cam:
        raise ValueError(f"camera_ids: {len(ids)} ids for {n_cam} cameras in sensor_px")
    centre = {}
    for name, given, k in (("x0_px", x0_px, 0), ("y0_px", y0_px, 1)):
        c = sensor[:, k] / 2.0 if given is None else np.asarray(given, dtype=float).ravel()
        if len(c) != n_cam or not np.all(np.isfinite(c)):
            raise ValueError(f"{name}: one finite principal point per camera ({n_cam}) expected")
        centre[name] = c
    stars = _Stars(cam.astype(np.int64), out["x_px"], out["y_px"], out["ex_px"], out["ey_px"], out["sigma_px"],
                   sensor, centre["x0_px"], centre["y0_px"], ids)
    return stars, {k: out[k] for k in extra if extra[k] is not None}


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _signed(x: float, digits: int) -> str:
    """``x`` with its sign, a minus sign for a negative: "+15.2", "−3.0"."""
    return f"{x:+.{digits}f}".replace("-", "−")


# ---------------------------------------------------------------- over the sensor


def sensor_grid(n_stars: int, width_px: float, height_px: float) -> tuple[int, int]:
    """The grid (nx, ny) for a camera's stars: about n_stars / STARS_PER_SENSOR_BIN bins within
    [MIN_SENSOR_BINS, MAX_SENSOR_BINS], their shape close to square (e.g. 4 × 3 for 2000 stars, 4 × 4 from 2400)."""
    cells = int(np.clip(n_stars // STARS_PER_SENSOR_BIN, MIN_SENSOR_BINS, MAX_SENSOR_BINS))
    nx = max(2, int(round(math.sqrt(cells * width_px / height_px))))
    ny = max(2, int(round(cells / nx)))
    return nx, ny


def pattern_basis(name: str, u: np.ndarray, v: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The displacement fields (dx, dy) of a pattern of PATTERNS at normalized coordinates u, v (module docstring)."""
    one, zero, r2 = np.ones_like(u), np.zeros_like(u), u * u + v * v
    if name == "shift":
        return [(one, zero), (zero, one)]
    if name == "rotation":
        return [(-v, u)]
    if name == "radial":
        return [(u, v), (r2 * u, r2 * v)]
    if name == "decentering":
        return [(2 * u * v, r2 + 2 * v * v), (r2 + 2 * u * u, 2 * u * v)]
    if name == "thin-prism":
        return [(r2, zero), (zero, r2)]
    raise ValueError(f"unknown pattern {name!r}; one of {', '.join(PATTERNS)}")


def _wls_chi2(m: np.ndarray, w: np.ndarray, A: np.ndarray | None) -> float:
    """χ² = rᵀ W r of the residual r of the weighted least-squares fit of the columns of A to m (A None: r = m)."""
    if A is None or A.shape[1] == 0:
        return float(np.sum(w * m * m))
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(A * sw[:, None], m * sw, rcond=None)
    r = m - A @ coef
    return float(np.sum(w * r * r))


def sensor_structure(camera, x_px, y_px, ex_px, ey_px, sigma_px, sensor_px, *, camera_ids: Sequence[str] | None = None,
                     x0_px=None, y0_px=None, grid: tuple[int, int] | None = None,
                     fitted: Sequence[str] = ()) -> Tests:
    """Per camera the χ² of the mean residuals in bins over the sensor against their σ (module docstring).

    ``camera`` an index per star into ``sensor_px`` (C × [width, height]) and ``camera_ids``; ``x_px, y_px`` the
    raster centroid, ``ex_px, ey_px`` the residual in the ideal plane, ``sigma_px`` its 1σ per axis; ``x0_px,
    y0_px`` per camera (default the sensor's centre). ``grid`` (nx, ny) overrides ``sensor_grid``; ``fitted``
    names patterns the calibration already fits, removed from the bin means and their coefficients from the
    dof: with free intrinsics the principal point and the tilts make a shift, the roll a rotation, F and k1
    radial, so ``("shift", "rotation", "radial")`` (on 27 calibrations of the paper preset the mean χ²/dof was
    0.97 with it, 0.83 without: the conservative side; with --fix-intrinsics ``("shift", "rotation")``).  A camera with fewer than MIN_SENSOR_STARS stars, or fewer than 2 bins with MIN_STARS_PER_BIN, is
    skipped with a note."""
    st, _ = _checked(camera, x_px, y_px, ex_px, ey_px, sigma_px, sensor_px, camera_ids, x0_px, y0_px)
    for f in fitted:
        pattern_basis(f, np.zeros(1), np.zeros(1))  # an unknown name is a ValueError here
    tests, notes = [], []
    for i, cid in enumerate(st.ids):
        m = st.camera == i
        n = int(m.sum())
        if n < MIN_SENSOR_STARS:
            notes.append(f"{cid}: residuals over the sensor not tested: {_count(n, 'star')}, at least "
                         f"{MIN_SENSOR_STARS} needed")
            continue
        W, H = st.sensor_px[i]
        nx, ny = grid if grid is not None else sensor_grid(n, W, H)
        x, y = st.x_px[m], st.y_px[m]
        bx = np.clip((x / W * nx).astype(np.int64), 0, nx - 1)
        by = np.clip((y / H * ny).astype(np.int64), 0, ny - 1)
        b = by * nx + bx
        counts = np.bincount(b, minlength=nx * ny)
        used = counts >= MIN_STARS_PER_BIN
        if used.sum() < 2:
            notes.append(f"{cid}: residuals over the sensor not tested: fewer than 2 of its {nx} × {ny} bins have "
                         f"{MIN_STARS_PER_BIN} stars")
            continue
        w = 1.0 / st.sigma_px[m] ** 2
        sw = np.bincount(b, weights=w, minlength=nx * ny)[used]
        mean = lambda a: np.bincount(b, weights=w * a, minlength=nx * ny)[used] / sw  # noqa: E731
        mx, my = mean(st.ex_px[m]), mean(st.ey_px[m])
        R = math.hypot(W, H) / 2.0
        u, v = (x - st.x0_px[i]) / R, (y - st.y0_px[i]) / R

        def columns(names):  # each pattern field's weighted bin means, stacked [x bins; y bins]
            cols = [np.concatenate([mean(dx), mean(dy)]) for p in names for dx, dy in pattern_basis(p, u, v)]
            return np.stack(cols, axis=1) if cols else np.zeros((2 * len(sw), 0))

        mb, wb = np.concatenate([mx, my]), np.concatenate([sw, sw])
        A0 = columns(fitted)
        dof = 2 * int(used.sum()) - A0.shape[1]
        if dof < 1:  # the fitted patterns take every degree of freedom these bins have: nothing left to test
            notes.append(f"{cid}: residuals over the sensor not tested: {int(used.sum())} bins with "
                         f"{MIN_STARS_PER_BIN} stars leave no degree of freedom beyond the fitted "
                         f"{', '.join(fitted)}")
            continue
        stat = _wls_chi2(mb, wb, A0)
        skipped = int((~used & (counts > 0)).sum())
        what = (f"{cid}: mean residuals in {int(used.sum())} bins of a {nx} × {ny} grid over the sensor against "
                f"their σ ({n} stars{f'; {skipped} bins with < {MIN_STARS_PER_BIN} stars skipped' if skipped else ''}"
                f"{'; ' + ', '.join(fitted) + ' removed as fitted' if fitted else ''})")
        test = chi2_test("sensor_structure", stat, dof, what, cid)
        if test.p_value < PATTERN_LEVEL:
            corners = ((np.array([0.0, W, 0.0, W]) - st.x0_px[i]) / R, (np.array([0.0, 0.0, H, H]) - st.y0_px[i]) / R)
            pattern, detail = _name_sensor_pattern(mb, wb, A0, stat, dof, fitted, columns, corners)
            test = chi2_test("sensor_structure", stat, dof, f"{what}; {detail}", cid, pattern, detail)
        tests.append(test)
    return Tests(tests, notes)


def _name_sensor_pattern(mb, wb, A0, stat, dof, fitted, columns, corners_uv) -> tuple[str, str]:
    """The pattern that explains the structure (module docstring: the simplest one to which no other adds
    significantly, else the most significant one alone) and its size at the sensor's corners."""
    candidates = [p for p in PATTERNS if p not in fitted]
    base = stat  # χ² after the fitted patterns
    cols = {p: columns([p]) for p in candidates}
    after = lambda *ps: _wls_chi2(mb, wb, np.concatenate([A0] + [cols[q] for q in ps], axis=1))  # noqa: E731
    alone = {p: after(p) for p in candidates}
    lg = {p: log10_chi2_sf(max(base - alone[p], 0.0), cols[p].shape[1]) for p in candidates}

    def sufficient(q):  # no other pattern adds to q's fit at PATTERN_LEVEL
        return all(log10_chi2_sf(max(alone[q] - after(q, p), 0.0), cols[p].shape[1]) >= math.log10(PATTERN_LEVEL)
                   for p in candidates if p != q)

    p = next((q for q in candidates if sufficient(q)), min(candidates, key=lambda q: lg[q]))
    explained = base - alone[p]
    if explained < 0.5 * (stat - dof):
        return "unexplained", (f"no low-order pattern explains it (the best, {p}, explains {explained:.0f} of the "
                               f"χ² {stat:.0f} on {dof} dof)")
    A = np.concatenate([A0, cols[p]], axis=1)
    sw = np.sqrt(wb)
    coef = np.linalg.lstsq(A * sw[:, None], mb * sw, rcond=None)[0][A0.shape[1]:]
    fields = pattern_basis(p, *corners_uv)
    dx = sum(c * f[0] for c, f in zip(coef, fields))
    dy = sum(c * f[1] for c, f in zip(coef, fields))
    size = float(np.max(np.hypot(dx, dy)))
    return p, (f"mostly {p}: {size:.3f} px at the sensor's corners, explaining {explained:.0f} of the χ² {stat:.0f} "
               f"on {dof} dof")


# ---------------------------------------------------------------- in time


def time_bins(frame_time_s: np.ndarray, n_bins: int | None = None) -> np.ndarray:
    """Each star's time bin: whole frames (stars of one frame time together), in time order, about equal star
    counts per bin; ``n_bins`` default ``min(MAX_TIME_BINS, frames, stars // MIN_STARS_PER_TIME_BIN)``.  Bins are
    numbered 0…B−1 (a frame with more than n/B stars can leave a number unused)."""
    t = np.asarray(frame_time_s, dtype=float)
    times, inverse, counts = np.unique(t, return_inverse=True, return_counts=True)
    n = len(t)
    B = n_bins if n_bins is not None else min(MAX_TIME_BINS, len(times), n // MIN_STARS_PER_TIME_BIN)
    B = max(int(B), 1)
    before = np.cumsum(counts) - counts
    frame_bin = np.minimum((before * B) // max(n, 1), B - 1)
    return frame_bin[inverse.ravel()]


def _similarity_fits(u, v, ex, ey, w, b, n_bins):
    """Per bin the weighted least-squares (tx, ty, s', ω') of e ≈ t + s' (u, v) + ω' (−v, u) (u, v normalized) and
    its normal matrix XᵀWX; from sums over the bin's stars."""
    S = lambda a: np.bincount(b, weights=w * a, minlength=n_bins)  # noqa: E731
    sw, su, sv, sr2 = S(np.ones_like(u)), S(u), S(v), S(u * u + v * v)
    N = np.zeros((n_bins, 4, 4))
    N[:, 0, 0] = N[:, 1, 1] = sw
    N[:, 2, 2] = N[:, 3, 3] = sr2
    N[:, 0, 2] = N[:, 2, 0] = su
    N[:, 0, 3] = N[:, 3, 0] = -sv
    N[:, 1, 2] = N[:, 2, 1] = sv
    N[:, 1, 3] = N[:, 3, 1] = su
    g = np.stack([S(ex), S(ey), S(u * ex + v * ey), S(-v * ex + u * ey)], axis=1)
    return N, g


def _gls_line(z: np.ndarray, beta: np.ndarray, info: np.ndarray):
    """β_b = c + d (z_b − z̄) by generalized least squares with the bins' information matrices ``info`` (B × k × k):
    d̂ (k,) and its covariance (k × k)."""
    k = beta.shape[1]
    zc = z - np.mean(z)  # the slope and its covariance do not depend on the centre; it conditions M
    M = np.zeros((2 * k, 2 * k))
    r = np.zeros(2 * k)
    for zb, I, bb in zip(zc, info, beta):
        Z = np.concatenate([np.eye(k), zb * np.eye(k)], axis=1)  # (k, 2k)
        M += Z.T @ I @ Z
        r += Z.T @ I @ bb
    cov = np.linalg.inv(M)
    theta = cov @ r
    return theta[k:], cov[k:, k:]


_UNIT = {"shift": ("px", 1.0, 3), "scale": ("ppm", 1e6, 1), "rotation": ("″", 1 / ARCSEC_RAD, 2)}  # unit, factor, digits


def time_structure(camera, frame_time_s, x_px, y_px, ex_px, ey_px, sigma_px, sensor_px, *,
                   camera_ids: Sequence[str] | None = None, x0_px=None, y0_px=None, temperature_c=None,
                   components: Sequence[str] = ("scale", "rotation"), n_bins: int | None = None) -> Tests:
    """Per camera two tests of the similarity (shift, scale, rotation about the principal point) of the residual
    field in time bins (``time_bins``), each about the night's mean: ``time_structure``, the bins' scatter on
    k (B − 1) dof, and ``time_drift``, a straight line's slope against temperature (``temperature_c`` per star,
    where given and varying) or time, on k dof (module docstring); ``components`` a subset of TIME_COMPONENTS
    (default scale and rotation: add "shift" where the calibration has no per-frame image-motion tilts).
    ``what`` gives the drift per hour (and per K) of each component.  A camera with fewer than MIN_TIME_BINS
    usable bins (≥ MIN_STARS_PER_BIN stars, a well-conditioned fit) is skipped with a note."""
    st, extra = _checked(camera, x_px, y_px, ex_px, ey_px, sigma_px, sensor_px, camera_ids, x0_px, y0_px,
                         frame_time_s=frame_time_s, temperature_c=temperature_c)
    comps = list(components)
    if not comps or any(c not in TIME_COMPONENTS for c in comps) or len(set(comps)) != len(comps):
        raise ValueError(f"components: a subset of {', '.join(TIME_COMPONENTS)}, got {list(components)}")
    idx = sorted(j for c in comps for j in _COLUMNS[c])
    t_all, temp_all = extra["frame_time_s"], extra.get("temperature_c")
    tests, notes = [], []
    for i, cid in enumerate(st.ids):
        m = st.camera == i
        n = int(m.sum())
        b = time_bins(t_all[m], n_bins) if n else np.zeros(0, dtype=np.int64)
        B = int(b.max()) + 1 if n else 0
        W, H = st.sensor_px[i]
        R = math.hypot(W, H) / 2.0
        u, v = (st.x_px[m] - st.x0_px[i]) / R, (st.y_px[m] - st.y0_px[i]) / R
        w = 1.0 / st.sigma_px[m] ** 2
        N, g = _similarity_fits(u, v, st.ex_px[m], st.ey_px[m], w, b, B)
        counts = np.bincount(b, minlength=B)
        ok = counts >= MIN_STARS_PER_BIN
        ok &= np.array([c > 0 and np.linalg.cond(Nb) < MAX_CONDITION for Nb, c in zip(N, counts)], dtype=bool)
        if ok.sum() < MIN_TIME_BINS:
            notes.append(f"{cid}: residuals in time not tested: {_count(n, 'star')} make "
                         f"{_count(int(ok.sum()), 'usable time bin')}, at least {MIN_TIME_BINS} needed (bins of whole "
                         f"frames, {MIN_STARS_PER_TIME_BIN} stars each)")
            continue
        cov = np.linalg.inv(N[ok])
        beta = np.einsum("bij,bj->bi", cov, g[ok])
        # back from normalized coordinates: s = s'/R, ω = ω'/R; the shift in px
        scale = np.array([1.0, 1.0, 1.0 / R, 1.0 / R])
        beta, cov = beta * scale, cov * np.outer(scale, scale)
        beta_k, cov_k = beta[:, idx], cov[:, idx][:, :, idx]
        info = np.linalg.inv(cov_k)
        mean = np.linalg.solve(info.sum(axis=0), np.einsum("bij,bj->i", info, beta_k))
        d = beta_k - mean
        stat = float(np.einsum("bi,bij,bj->", d, info, d))
        k, Bu = len(idx), int(ok.sum())
        hours = np.bincount(b, weights=w * t_all[m], minlength=B)[ok] / np.bincount(b, weights=w, minlength=B)[ok] / 3600
        temps = None
        if temp_all is not None:
            temps = (np.bincount(b, weights=w * temp_all[m], minlength=B)[ok]
                     / np.bincount(b, weights=w, minlength=B)[ok])
            if np.ptp(temps) <= 1e-9:  # no change to regress on
                temps = None
        slope_t, cov_t = _gls_line(hours, beta_k, info)
        slope_T, cov_T = _gls_line(temps, beta_k, info) if temps is not None else (None, None)
        labels = [("shift x", "shift"), ("shift y", "shift"), ("scale", "scale"), ("rotation", "rotation")]
        labels = [labels[j] for j in idx]

        def drifts(slope, cv, per):  # "scale +15.2 ± 3.1 ppm/h, rotation …"
            parts = []
            for j, (lab, comp) in enumerate(labels):
                unit, f, digits = _UNIT[comp]
                parts.append(f"{lab} {_signed(slope[j] * f, digits)} ± {math.sqrt(cv[j, j]) * f:.2g} {unit}/{per}")
            return ", ".join(parts)

        span = f"{_count(Bu, 'time bin')} over {np.ptp(t_all[m]) / 3600:.2f} h ({n} stars)"
        drift_words = drifts(slope_t, cov_t, "h") + (f"; against temperature {drifts(slope_T, cov_T, 'K')}"
                                                     if temps is not None else "")
        comp_words = " and ".join(dict.fromkeys(c for _, c in labels))
        what_bins = (f"{cid}: {comp_words} of the residual field in {span} against the night's mean and their σ; "
                     f"drifts {drift_words}")
        # per component: its marginal share of the scatter, for the pattern
        share = {}
        for j, (_, comp) in enumerate(labels):
            share.setdefault(comp, []).append(float(np.sum(d[:, j] ** 2 / cov_k[:, j, j])))
        bins_test = chi2_test("time_structure", stat, k * (Bu - 1), what_bins, cid)
        if bins_test.p_value < PATTERN_LEVEL:
            comp = min(share, key=lambda c: log10_chi2_sf(sum(share[c]), len(share[c]) * (Bu - 1)))
            pattern, detail = _time_pattern(comp, labels, slope_t, slope_T)
            bins_test = chi2_test("time_structure", stat, k * (Bu - 1), what_bins, cid, pattern, f"{cid}: {detail}")
        tests.append(bins_test)

        slope, cv, per = (slope_T, cov_T, "K") if temps is not None else (slope_t, cov_t, "h")
        stat_d = float(slope @ np.linalg.solve(cv, slope))
        what_drift = (f"{cid}: a steady drift of {comp_words} in {span} against "
                      f"{'the rig temperature' if temps is not None else 'time'}; drifts {drift_words}")
        drift_test = chi2_test("time_drift", stat_d, k, what_drift, cid)
        if drift_test.p_value < PATTERN_LEVEL:
            z = slope / np.sqrt(np.diag(cv))
            comp = labels[int(np.argmax(np.abs(z)))][1]
            pattern, detail = _time_pattern(comp, labels, slope_t, slope_T)
            drift_test = chi2_test("time_drift", stat_d, k, what_drift, cid, pattern, f"{cid}: {detail}")
        tests.append(drift_test)
    return Tests(tests, notes)


def _time_pattern(comp, labels, slope_t, slope_T) -> tuple[str, str]:
    """("scale drifts in time", "scale drifts +15.0 ppm/h (−2.1 ppm/K)") for a component (a shift: its size)."""
    unit, f, digits = _UNIT[comp]
    js = [j for j, (_, c) in enumerate(labels) if c == comp]
    if comp == "shift":
        size = lambda s: f"{math.hypot(*(s[j] for j in js)) * f:.{digits}f} {unit}"  # noqa: E731
    else:
        size = lambda s: f"{_signed(s[js[0]] * f, digits)} {unit}"  # noqa: E731
    words = f"{comp} drifts {size(slope_t)}/h" + (f" ({size(slope_T)}/K)" if slope_T is not None else "")
    return f"{comp} drifts in time", words


# ---------------------------------------------------------------- the noise level

MAX_NOISE_RATIO = 10.0  # sigma0 above this (residuals 10× the stated centroid noise) is not a calibration's noise


def noise_level_test(sigma0: float, dof: int, limit: float = MAX_NOISE_RATIO) -> AdequacyTest:
    """Are the residuals within ``limit`` × the stated centroid noise?  One-sided: under ``σ̂ ≤ limit σ``,
    ``χ² = dof σ̂² / limit²`` (σ̂ = sigma0 in units of the stated noise) is at most χ²(dof); the adequacy tests
    above are relative to the *estimated* noise, which a wrong star identification in every frame (ids
    shuffled) or random centroids inflate to hundreds of px without any structure — this test is the one
    that sees it.  ``dof``: 2 × the stars (the parameters' few hundred leave the one-sided test conservative)."""
    stat = float(dof) * float(sigma0) ** 2 / limit ** 2
    what = (f"noise level: sigma0 = {sigma0:.4g} (residuals {sigma0:.4g}× the centroid noise, at most {limit:g}× "
            "expected)")
    return chi2_test("noise_level", stat, max(int(dof), 1), what,
                     pattern="misidentified stars or wrong centroids" if sigma0 > limit else None)


# ---------------------------------------------------------------- the verdict


@dataclass(frozen=True)
class Verdict:
    """``verdict`` "adequate" or "inadequate"; ``tests`` all tests, ``failed`` those below ``level`` (= alpha / n,
    most significant first); ``advice`` in words what is most likely missing; ``notes`` the tests not made."""

    verdict: str
    tests: tuple
    advice: str
    failed: tuple = ()
    notes: tuple = ()
    alpha: float = ALPHA
    level: float = ALPHA

    def to_json(self) -> dict:
        """results.json's ``adequacy``: every number finite (p-values at least P_FLOOR, their log10 exact)."""
        return {"verdict": self.verdict, "tests": [t.to_dict() for t in self.tests], "advice": self.advice,
                "alpha": _finite(self.alpha), "level": _finite(self.level), "notes": list(self.notes)}


_SENSOR_ADVICE = {
    "decentering": "a smooth non-radial (decentering) pattern over the sensor: try --distortion radial-tangential",
    "thin-prism": "a smooth non-radial (thin-prism) pattern over the sensor: try a lens model with thin-prism "
                  "terms (OpenCV's s1…s4)",
    "radial": "a radial pattern over the sensor: the focal length or the radial distortion is not what the "
              "calibration holds (free the intrinsics, or add a radial term)",
    "shift": "the residuals are shifted over the whole sensor: the principal point or the camera's orientation "
             "is held off (free the intrinsics, check the priors)",
    "rotation": "the residuals turn about the boresight over the whole sensor: the camera's roll is held off "
                "(check its orientation prior)",
    "unexplained": "structure over the sensor that no low-order lens pattern explains: look at the residual map "
                   "for bad stars, a wrong noise model, or a higher-order lens term",
}


def verdict(tests: Sequence[AdequacyTest], alpha: float = ALPHA, notes: Sequence[str] = ()) -> Verdict:
    """The verdict on a calibration from its adequacy tests.

    Multiple-testing rule (Bonferroni): with n tests, a test fails where its p-value is below ``alpha / n``, and
    the verdict is "inadequate" where any test fails.  Whatever the dependence between the tests, the chance
    that a calibration whose model is right is called inadequate is then at most ``alpha``; the default 1e-3
    keeps that false alarm at ≤ 0.1 % per calibration (one in a thousand nights sends its user after a term
    that is not missing), at the price of needing p < 1e-3 / n of a real structure.  With no tests (every one
    skipped, ``notes``) the verdict is "adequate" and the advice says that nothing was tested."""
    tests = tuple(tests)
    if not 0 < alpha < 1:
        raise ValueError(f"alpha: a level in (0, 1) expected, got {alpha}")
    level = alpha / max(len(tests), 1)
    failed = tuple(sorted((t for t in tests if t.log10_p_value < math.log10(level)), key=lambda t: t.log10_p_value))
    skipped = "".join(f"; {n}" for n in notes)
    if not tests:
        return Verdict("adequate", tests, f"nothing tested: no adequacy test could be made{skipped}", (), tuple(notes),
                       alpha, level)
    if not failed:
        advice = (f"the model explains the residuals to their noise: all {len(tests)} tests pass (each p ≥ "
                  f"{level:.2g}, alpha {alpha:g} over {len(tests)} tests){skipped}")
        return Verdict("adequate", tests, advice, (), tuple(notes), alpha, level)
    return Verdict("inadequate", tests, _advice(failed) + skipped, failed, tuple(notes), alpha, level)


def _advice(failed: Sequence[AdequacyTest]) -> str:
    """The failed tests in words: the night's change first (one sentence for all cameras), then each camera's
    sensor pattern, then any other test by its ``what``."""
    parts, said = [], set()
    changes = [t for t in failed if t.name in ("time_structure", "time_drift")]
    if changes:
        per_camera = {}
        for t in changes:
            per_camera.setdefault(t.camera, t.detail or f"{t.camera}: {t.pattern or 'changes'}")
        recorded = any("/K" in (t.detail or "") for t in changes)  # the test had the rig's temperature
        parts.append(f"the calibration changes during the night beyond its uncertainty ({'; '.join(per_camera.values())})"
                     + (": fit it with the rig's temperature (--rig temperature) or in time (--rig time)" if recorded
                        else ": record the rig's temperature, or use --rig time"))
    for t in failed:
        if t.name == "sensor_structure":
            key = (t.camera, t.pattern)
            if key not in said:
                said.add(key)
                parts.append(f"{t.camera}: {_SENSOR_ADVICE.get(t.pattern or 'unexplained')}"
                             f"{f' ({t.detail})' if t.detail else ''}")
        elif t.name == "noise_level":
            parts.append(f"{t.what}: misidentified stars or wrong centroids — the residuals are far above any "
                         "centroid noise; check the star ids (fgcal detect) and the x_px, y_px columns of detections.csv, "
                         "and the cameras' centroid_sigma_px")
        elif t not in changes:
            parts.append(f"{t.what} fails (p = {t.p_value:.2g}): "
                         + ("the parts of the night calibrate differently beyond their uncertainty"
                            if "cross" in t.name else "the model does not explain the data to their noise"))
    return "; ".join(parts)
