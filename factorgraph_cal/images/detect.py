"""Star detection in a raw frame: background, threshold, connected components, centroids.

1. Background: the median of each ``mesh_px`` × ``mesh_px`` block (robust to stars), smoothed
   over 3 × 3 blocks and interpolated bilinearly back to full resolution (OpenCV).
2. Noise: σ = 1.4826 × MAD of the background-subtracted image (a 3σ-clipped standard deviation
   where the MAD is 0, as in very faint 8-bit frames).
3. Candidates: 8-connected components of pixels above ``k_sigma`` · σ (OpenCV).
4. Centroid: brightness-weighted mean of the background-subtracted pixels in a
   (2·half + 1)² window about the component's peak, iterated once about the new centre; by default
   ``half = round(2.5 σ_psf)`` (2 … 6 px) with σ_psf from the brightest stars' flux/peak ratio (a
   wider window only adds background noise: on the sharp real ESA frames 5 × 5 gives 0.12 px
   residuals where 7 × 7 gives 0.16 and 9 × 9 0.21);
   raster convention of session-format.md (x along a row, origin at the first pixel's centre).
   Flux: the sum over the window.
5. Rejection (each counted): saturated peaks, hot pixels (fewer than ``min_area`` pixels, or a
   peak more than ``hot_ratio`` × its brightest neighbour), blends that deblending (6) does not
   resolve (a component with a second local maximum above twice the threshold level — two stars in
   one blob centroid between them), elongated blobs (ratio of the second moments' axes above
   ``max_elongation``), and windows that leave the image (edge).
6. Deblending (``deblend=True``, the default): a component with more than one such local maximum
   is fitted with 1, 2, … up to ``deblend_max_stars`` (2) Gaussian PSFs plus a local constant
   (:func:`fit_gaussian_stars`, Levenberg–Marquardt in numpy, on the component's box grown by
   ⌈2σ⌉ + 1 px without other components' pixels; weights from the noise, the shot noise
   ``signal/gain_e_per_adu`` and the PSF model error ε below), started at the peaks, then at the
   smoothed residual's maximum. So is a single-peaked component when the PSF model holds on this
   frame (ε ≤ ``deblend_max_psf_error``, 0) and either its second moments' axis ratio exceeds
   ``deblend_min_axis_ratio`` (1.15; a round PSF has 1, two equal stars 2σ apart √2) or one star
   does not fit it (reduced χ² beyond the limit below). A star is added when

   * χ² drops by at least ``deblend_delta_chi2`` (25: the added star at 5σ, the detection
     threshold's significance),
   * every star's fitted peak ``F / 2πσ²`` is at least ``k_sigma`` × the noise (it would have been
     detected alone),
   * no two stars are closer than ``deblend_min_separation_sigma`` (1.5) × σ (closer pairs are
     degenerate with one wider star),

   and the result is kept when its reduced χ² is within ``deblend_max_chi2_excess`` (5) standard
   deviations of the χ² distribution (``1 + 5·√(2/dof)``); otherwise the component goes the way it
   went without deblending (one star, or rejected as a blend or as elongated). Each star of a kept
   model is a detection with its fitted centroid and flux, ``peak = F / 2πσ²``, the SNR it would
   have alone (the isolated-star formula of step 4, or of the matched filter, with the fitted
   flux), and ``blended = True`` so that identification or calibration can use or drop it. Single
   stars keep step 4 (0.034 px RMS on the rendered frames). The PSF model: σ fitted
   (:func:`fitted_psf_sigma_px`) and ε (:func:`psf_model_error`: the fractional model error at
   which the one-star fits' summed χ² is within 2σ of its degrees of freedom) from the 15 brightest
   round single-peaked components. ε = 0 on the rendered frames; 0.014–0.24 on the real ESA frames,
   whose σ ≈ 0.65 px PSF is undersampled and not a point-sampled Gaussian: there single-peaked
   blobs would be split by the PSF's shape rather than by a second star, so only components with
   separate peaks are deblended (none on those frames).

Options for faint frames (off by default; measured on the openstartracker frames, README):

* ``background_frame``: a frame subtracted before step 1 — typically :func:`median_frame` of a
  stack from the same camera pointed at different fields, which removes what stays in place
  (hot pixels, fixed-pattern offsets, amplifier glow) while the stars, which move, drop out of the
  median.
* ``matched_filter_sigma_px``: candidates (step 3) are found on the frame convolved with a
  Gaussian of this σ (the matched filter of a Gaussian PSF; noise σ re-measured on the filtered
  frame); centroid and flux are still measured on the unfiltered frame, the elongation test on the
  filtered one (second moments of single noisy pixels would reject faint stars). The detection's
  ``snr`` is then the filtered peak over the filtered noise, the statistic the threshold was
  applied to.
* ``keep_saturated``: a saturated peak is kept (flagged in ``saturated``) instead of rejected;
  in short exposures the few bright stars are often the saturated ones and are needed to solve.
* :func:`to_mono`: colour frames (H × W × 3 or 4, e.g. RGBA PNG) → the mean of the colour channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from factorgraph_cal.constants import MAD_SIGMA
from factorgraph_cal.io.session import decode_image, mono_image


@dataclass(frozen=True, eq=False)
class Detection:
    x_px: np.ndarray
    y_px: np.ndarray
    flux: np.ndarray
    peak: np.ndarray  # background-subtracted peak value
    snr: np.ndarray  # flux / its noise (background and shot noise in the window); matched filter: see module
    background: float  # median background level
    noise: float  # σ of the background
    rejected: dict = field(default_factory=dict)  # reason → count
    saturated: np.ndarray | None = None  # per detection: peak at saturation (only with keep_saturated)
    blended: np.ndarray | None = None  # per detection: one of several stars fitted to one component (deblend)

    def __len__(self):
        return len(self.x_px)


def to_mono(image: np.ndarray) -> np.ndarray:
    """A frame as 2-D: mono unchanged; colour H × W × 3 or 4 (alpha dropped) → float mean of the
    colour channels (saturated where all of them are, at the input dtype's maximum)."""
    img = np.asarray(image)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return img[..., :3].astype(np.float64).mean(axis=2)
    raise ValueError(f"to_mono: expected a mono or 3/4-channel colour image, got shape {img.shape}")


def read_frame(path, size_px: tuple[int, int] | None = None):
    """``(2-D frame, saturation level)`` of an image file: mono as the session reader takes it
    (:func:`factorgraph_cal.io.session.read_image`), colour PNG/TIFF through :func:`to_mono`.  With
    ``size_px = (width_px, height_px)`` an image of another size is refused from its header, before
    decoding."""
    raw = decode_image(path, size_px)
    if (raw.ndim == 3 and raw.shape[2] in (3, 4) and raw.dtype in (np.uint8, np.uint16)
            and str(path).lower().endswith((".png", ".tif", ".tiff"))):
        return to_mono(raw), float(np.iinfo(raw.dtype).max)
    img = mono_image(path, raw)
    return img, float(np.iinfo(img.dtype).max)


def median_frame(frames) -> np.ndarray:
    """The per-pixel median of a stack of equally sized frames (float), for ``background_frame``."""
    stack = np.array([np.asarray(f, dtype=np.float64) for f in frames])
    if stack.ndim != 3 or len(stack) < 3:
        raise ValueError("median_frame: expected at least three 2-D frames of one size")
    return np.median(stack, axis=0)


def background_map(image: np.ndarray, mesh_px: int = 32) -> np.ndarray:
    """Mesh-median background, smoothed and bilinearly interpolated to the image size."""
    img = image.astype(np.float32)
    h, w = img.shape
    ny, nx = max(1, h // mesh_px), max(1, w // mesh_px)
    cropped = img[: ny * mesh_px, : nx * mesh_px].reshape(ny, mesh_px, nx, mesh_px)
    meds = np.median(cropped.transpose(0, 2, 1, 3).reshape(ny, nx, -1), axis=2).astype(np.float32)
    if ny >= 3 and nx >= 3:
        meds = cv2.medianBlur(meds, 3)
    return cv2.resize(meds, (w, h), interpolation=cv2.INTER_LINEAR)


def background_noise(sub: np.ndarray) -> float:
    """σ of the background: 1.4826 × MAD; for faint quantized frames whose MAD is 0 (most pixels
    equal), the standard deviation clipped at 3σ (three rounds) instead."""
    mad = MAD_SIGMA * float(np.median(np.abs(sub - np.median(sub))))
    if mad > 0:
        return mad
    v = sub.ravel()
    sd = float(np.std(v))
    for _ in range(3):
        kept = v[np.abs(v - np.median(v)) <= 3 * sd]
        if kept.size == 0 or np.std(kept) == 0:
            break
        sd = float(np.std(kept))
    return max(sd, 1e-12)


def psf_sigma_px(sub: np.ndarray, peaks, n_brightest: int = 15, half: int = 4) -> float:
    """PSF σ (px) of a Gaussian with the brightest candidates' flux/peak ratio,
    ``σ = sqrt(F / (2π · peak))`` (F summed over a 9 × 9 window); the median over the stars."""
    h, w = sub.shape
    sig = []
    for py, px, peak in sorted(peaks, key=lambda t: -t[2])[:n_brightest]:
        if py - half < 0 or px - half < 0 or py + half >= h or px + half >= w or peak <= 0:
            continue
        flux = sub[py - half:py + half + 1, px - half:px + half + 1].sum()
        if flux > 0:
            sig.append(np.sqrt(flux / (2 * np.pi * peak)))
    return float(np.median(sig)) if sig else 1.2


def fit_gaussian_stars(values, x_px, y_px, init, sigma_px: float, var, *, fit_sigma: bool = False,
                       n_iter: int = 40):
    """Weighted least-squares fit of ``K = len(init)`` Gaussian PSFs of a common ``sigma_px`` plus a
    constant to pixel ``values`` at ``(x_px, y_px)`` (1-D arrays, background-subtracted frame),
    Levenberg–Marquardt in numpy. ``init``: ``[(x, y, flux), …]``; ``var``: per-pixel variance.

    The model is ``b + Σ_k F_k exp(−((x − x_k)² + (y − y_k)²) / 2σ²) / (2πσ²)`` (point-sampled, as
    the simulator renders). Returns ``(params, cov, chi2)`` with ``params = [b, x_1, y_1, F_1, …]``
    (and σ last with ``fit_sigma``; else σ is held at ``sigma_px``) and ``cov`` the parameter
    covariance ``(JᵀWJ)⁻¹`` at the solution."""
    w = 1.0 / np.asarray(var, dtype=float)
    n_star = len(init)

    def model_and_jac(p):
        sig = p[-1] if fit_sigma else float(sigma_px)
        s2 = sig * sig
        norm = 1.0 / (2 * np.pi * s2)
        m = np.full(values.shape, p[0])
        J = np.empty((values.size, p.size))
        J[:, 0] = 1.0
        if fit_sigma:
            J[:, -1] = 0.0
        for k in range(n_star):
            xk, yk, fk = p[1 + 3 * k:4 + 3 * k]
            dx, dy = x_px - xk, y_px - yk
            r2 = dx * dx + dy * dy
            g = norm * np.exp(-0.5 * r2 / s2)
            m += fk * g
            J[:, 1 + 3 * k] = fk * g * dx / s2
            J[:, 2 + 3 * k] = fk * g * dy / s2
            J[:, 3 + 3 * k] = g
            if fit_sigma:
                J[:, -1] += fk * g * (r2 / s2 - 2.0) / sig
        return m, J

    p = np.concatenate([[0.0], np.asarray(init, dtype=float).ravel()] + ([[float(sigma_px)]] if fit_sigma else []))
    m, J = model_and_jac(p)
    chi2 = float(np.sum(w * (values - m) ** 2))
    lam = 1e-3
    for _ in range(n_iter):
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * (values - m))
        try:
            step = np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
        except np.linalg.LinAlgError:
            break
        p_new = p + step
        m_new, J_new = model_and_jac(p_new)
        chi2_new = float(np.sum(w * (values - m_new) ** 2))
        if chi2_new < chi2:
            converged = chi2 - chi2_new < 1e-6 * max(chi2, 1.0)
            p, m, J, chi2, lam = p_new, m_new, J_new, chi2_new, lam / 10
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    A = J.T @ (J * w[:, None])
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov = np.full(A.shape, np.inf)
    return p, cov, chi2


def _fit_pixels(sub, labels, lab, box, sigma_px):
    """The pixels a component's PSF fit uses: its bounding box grown by ⌈2σ⌉ + 1 px, without the
    pixels of other components."""
    x0, y0, bw, bh = box
    h, w = sub.shape
    m = int(np.ceil(2 * sigma_px)) + 1
    xa, xb, ya, yb = max(x0 - m, 0), min(x0 + bw + m, w), max(y0 - m, 0), min(y0 + bh + m, h)
    lab_win = labels[ya:yb, xa:xb]
    use = (lab_win == 0) | (lab_win == lab)  # other components' pixels are not modelled
    yy, xx = np.mgrid[ya:yb, xa:xb]
    return (xa, xb, ya, yb), lab_win, use, yy, xx, sub[ya:yb, xa:xb][use], xx[use].astype(float), yy[use].astype(float)


def _variance(vals, noise, gain, psf_error):
    """Per-pixel variance of the fit (from the data, so that every K is weighed alike): background
    noise, shot noise, and the PSF model's fractional error ``psf_error`` times the signal."""
    pos = np.maximum(vals, 0.0)
    return noise**2 + pos / gain + (psf_error * pos) ** 2


def fitted_psf_sigma_px(sub, labels, comps, sigma_px, noise, gain, n_brightest: int = 15) -> float:
    """PSF σ (px) of the point-sampled Gaussian that fits the ``n_brightest`` single-peaked components
    ``(lab, box, py, px, peak)`` best (σ free in :func:`fit_gaussian_stars`, from ``sigma_px``); the
    median over the stars. The flux/peak estimate (:func:`psf_sigma_px`) is biased high by the peak
    pixel's offset from the star's centre: 1.20–1.24 px on the rendered σ = 1.2 px frames."""
    sig = []
    amp = 2 * np.pi * sigma_px**2
    for lab, box, py, px, peak in sorted(comps, key=lambda c: -c[4])[:n_brightest]:
        *_, vals, xs, ys = _fit_pixels(sub, labels, lab, box, sigma_px)
        p, _, _ = fit_gaussian_stars(vals, xs, ys, [(px, py, peak * amp)], sigma_px, _variance(vals, noise, gain, 0.0),
                                     fit_sigma=True)
        if 0.3 * sigma_px < p[-1] < 3 * sigma_px:
            sig.append(p[-1])
    return float(np.median(sig)) if sig else float(sigma_px)


def psf_model_error(sub, labels, comps, sigma_px, noise, gain, n_brightest: int = 15) -> float:
    """The Gaussian PSF's fractional model error ε on this frame, from one-star fits to the
    ``n_brightest`` round single-peaked components ``(lab, box, py, px, peak)``: the ε at which the
    summed χ² of the best-fitting two thirds of them (by reduced χ²: an unresolved blend among them is
    left out), with per-pixel variance ``noise² + signal/gain + (ε·signal)²``, comes down to its
    degrees of freedom plus 2σ of the χ² distribution (0 if it is there already). Pooled, so that the
    bright stars, where a wrong PSF shape shows, dominate. 0 on frames rendered with a Gaussian PSF;
    0.014–0.24 on the real ESA frames, whose sharp (σ ≈ 0.65 px) optical PSF is not a point-sampled
    Gaussian."""
    amp = 2 * np.pi * sigma_px**2
    fits = []
    for lab, box, py, px, peak in sorted(comps, key=lambda c: -c[4])[:n_brightest]:
        *_, vals, xs, ys = _fit_pixels(sub, labels, lab, box, sigma_px)
        var0 = _variance(vals, noise, gain, 0.0)
        p, _, chi2_0 = fit_gaussian_stars(vals, xs, ys, [(px, py, peak * amp)], sigma_px, var0)
        dof = max(vals.size - 4, 1)
        fits.append((chi2_0 / dof, (vals - _stars_model(p, xs, ys, sigma_px)) ** 2, vals, dof))
    if not fits:
        return 0.0
    fits = sorted(fits, key=lambda f: f[0])[:max(1, int(np.ceil(2 * len(fits) / 3)))]
    r2, vals = np.concatenate([f[1] for f in fits]), np.concatenate([f[2] for f in fits])
    dof = sum(f[3] for f in fits)
    limit = dof + 2 * np.sqrt(2.0 * dof)  # χ² beyond 2σ of its distribution is model error
    chi2 = lambda e: float(np.sum(r2 / _variance(vals, noise, gain, e)))  # noqa: E731
    if chi2(0.0) <= limit:
        return 0.0
    lo, hi = 0.0, 1.0
    if chi2(hi) > limit:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2(mid) > limit else (lo, mid)
    return hi


def _deblend(sub, labels, lab, box, peaks, sigma_px, noise, gain, k_sigma, max_stars, delta_chi2_min,
             min_separation_px, max_chi2_excess, psf_error, require_misfit=False):
    """Fit 1 … ``max_stars`` Gaussian PSFs to a component (see :func:`detect_stars`); the accepted
    stars ``[(x, y, flux, σ_x, σ_y)]`` when the best model has at least two, else ``None`` (also,
    with ``require_misfit``, when one star already fits)."""
    (xa, xb, ya, yb), lab_win, use, yy, xx, vals, xs, ys = _fit_pixels(sub, labels, lab, box, sigma_px)
    var = _variance(vals, noise, gain, psf_error)
    amp = 2 * np.pi * sigma_px**2
    py, px = peaks[0]
    p, cov, chi2 = fit_gaussian_stars(vals, xs, ys, [(px, py, sub[py, px] * amp)], sigma_px, var)
    dof1 = max(vals.size - p.size, 1)
    if require_misfit and chi2 / dof1 <= 1 + max_chi2_excess * np.sqrt(2.0 / dof1):
        return None
    best = None
    pending = [(pp[1], pp[0]) for pp in peaks[1:]]  # further peaks, then residual maxima, seed new stars
    for _ in range(1, max_stars):
        k = (p.size - 1) // 3
        if pending:
            sx, sy = pending.pop(0)
        else:  # the residual's maximum (smoothed over the PSF) away from the stars already fitted
            res = vals - _stars_model(p, xs, ys, sigma_px)
            img = np.zeros((yb - ya, xb - xa))
            img[use] = res
            img = cv2.GaussianBlur(img, (0, 0), sigma_px)
            far = np.ones(img.shape, bool)
            for j in range(k):
                far &= np.hypot(xx - p[1 + 3 * j], yy - p[2 + 3 * j]) >= min_separation_px
            far &= use & (lab_win == lab)
            if not far.any():
                break
            iy, ix = np.unravel_index(np.argmax(np.where(far, img, -np.inf)), img.shape)
            sx, sy = float(xx[iy, ix]), float(yy[iy, ix])
        seed = [tuple(p[1 + 3 * j:4 + 3 * j]) for j in range(k)] + [(sx, sy, max(sub[int(sy), int(sx)], noise) * amp)]
        p2, cov2, chi2_2 = fit_gaussian_stars(vals, xs, ys, seed, sigma_px, var)
        k2 = k + 1
        fl = p2[3::3]
        pos = np.stack([p2[1::3], p2[2::3]], axis=1)
        sep = np.where(np.eye(k2, dtype=bool), np.inf, np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1)))
        dof = max(vals.size - p2.size, 1)
        ok = (chi2 - chi2_2 >= delta_chi2_min  # the extra star is significant
              and np.all(fl / amp >= k_sigma * noise)  # each would be detected alone (peak ≥ k σ)
              and sep.min() >= min_separation_px
              and np.all((pos[:, 0] >= xa) & (pos[:, 0] < xb) & (pos[:, 1] >= ya) & (pos[:, 1] < yb)))
        if not ok:
            break
        p, cov, chi2 = p2, cov2, chi2_2
        if chi2 / dof <= 1 + max_chi2_excess * np.sqrt(2.0 / dof):
            best = (p, cov)
            break
    if best is None:
        return None
    p, cov = best
    return [(p[1 + 3 * j], p[2 + 3 * j], p[3 + 3 * j], np.sqrt(cov[1 + 3 * j, 1 + 3 * j]),
             np.sqrt(cov[2 + 3 * j, 2 + 3 * j])) for j in range((p.size - 1) // 3)]


def _stars_model(p, xs, ys, sigma_px):
    s2 = sigma_px**2
    m = np.full(xs.shape, p[0])
    for k in range((p.size - 1) // 3):
        m += p[3 + 3 * k] * np.exp(-0.5 * ((xs - p[1 + 3 * k]) ** 2 + (ys - p[2 + 3 * k]) ** 2) / s2) / (2 * np.pi * s2)
    return m


def detect_stars(image: np.ndarray, *, k_sigma: float = 5.0, mesh_px: int = 32, half_window: int | None = None,
                 min_area: int = 3, hot_ratio: float = 4.0, max_elongation: float = 2.0,
                 saturation: float | None = None, gain_e_per_adu: float = 1.0,
                 background_frame: np.ndarray | None = None, matched_filter_sigma_px: float | None = None,
                 keep_saturated: bool = False, deblend: bool = True, deblend_max_stars: int = 2,
                 deblend_delta_chi2: float = 25.0, deblend_min_separation_sigma: float = 1.5,
                 deblend_max_chi2_excess: float = 5.0, deblend_min_axis_ratio: float = 1.15,
                 deblend_max_psf_error: float = 0.0) -> Detection:
    """Detect stars in a 2-D uint8/uint16 (or float) frame; see the module docstring.

    ``saturation`` defaults to the dtype's maximum (255, 65535; none for float frames)."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"detect_stars: expected a 2-D mono image, got shape {img.shape}")
    if saturation is None:
        saturation = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}.get(img.dtype, np.inf)
    raw = img.astype(np.float64)
    flat = raw
    if background_frame is not None:
        background_frame = np.asarray(background_frame, dtype=np.float64)
        if background_frame.shape != raw.shape:
            raise ValueError(f"detect_stars: background_frame {background_frame.shape} ≠ image {raw.shape}")
        flat = raw - background_frame
    bg = background_map(flat, mesh_px).astype(np.float64)
    sub = flat - bg
    noise = background_noise(sub)
    if matched_filter_sigma_px:
        det_img = cv2.GaussianBlur(sub, (0, 0), float(matched_filter_sigma_px))
        det_noise = background_noise(det_img)
    else:
        det_img, det_noise = sub, noise
    mask = (det_img > k_sigma * det_noise).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    h, w = img.shape
    rejected = {"saturated": 0, "hot_pixel": 0, "blended": 0, "elongated": 0, "edge": 0}
    local_max = det_img >= cv2.dilate(det_img.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.float64)
    out = {"x": [], "y": [], "flux": [], "peak": [], "snr": [], "sat": [], "blended": []}
    candidates = []
    shape_floor = k_sigma * det_noise if matched_filter_sigma_px else 0.0
    for lab in range(1, n):
        x0, y0, bw, bh, area = stats[lab]
        comp = labels[y0:y0 + bh, x0:x0 + bw] == lab
        vals = np.where(comp, det_img[y0:y0 + bh, x0:x0 + bw], -np.inf)
        py, px = np.unravel_index(np.argmax(vals), vals.shape)
        py, px = py + y0, px + x0
        peak = sub[py, px]
        sat = bool(raw[py, px] >= saturation)
        if sat and not keep_saturated:
            rejected["saturated"] += 1
            continue
        if area < min_area:
            rejected["hot_pixel"] += 1
            continue
        neigh = sub[max(py - 1, 0):py + 2, max(px - 1, 0):px + 2].copy()
        neigh[min(py, 1), min(px, 1)] = -np.inf
        if peak > hot_ratio * max(float(np.max(neigh)), noise):
            rejected["hot_pixel"] += 1
            continue
        comp_max = (local_max[y0:y0 + bh, x0:x0 + bw] & comp
                    & (det_img[y0:y0 + bh, x0:x0 + bw] > 2 * k_sigma * det_noise))
        if sat:  # a saturated plateau is one maximum, not a blend of equal ones
            comp_max &= raw[y0:y0 + bh, x0:x0 + bw] < saturation
        peaks = [(py, px)]
        if comp_max.sum() + int(sat) > 1:
            if sat or not deblend:
                rejected["blended"] += 1
                continue
            my, mx = np.nonzero(comp_max)
            order = np.argsort(-det_img[my + y0, mx + x0], kind="stable")
            peaks += [(int(my[i] + y0), int(mx[i] + x0)) for i in order if (my[i] + y0, mx[i] + x0) != (py, px)]
        # shape from the whole component (the centroid window would truncate a trail), on the filtered
        # frame when there is one (the raw pixels of a faint star are too noisy for second moments)
        # (weights: the part above the threshold, so that noise bumps at the isophote hardly count)
        cw = np.where(comp, np.maximum(det_img[y0:y0 + bh, x0:x0 + bw] - shape_floor, 0.0), 0.0)
        cyy, cxx = np.mgrid[y0:y0 + bh, x0:x0 + bw]
        ct = cw.sum()
        mx, my = (cw * cxx).sum() / ct, (cw * cyy).sum() / ct
        mxx = float((cw * (cxx - mx) ** 2).sum() / ct)
        myy = float((cw * (cyy - my) ** 2).sum() / ct)
        mxy = float((cw * (cxx - mx) * (cyy - my)).sum() / ct)
        ev = np.linalg.eigvalsh([[mxx, mxy], [mxy, myy]])
        axis_ratio = np.sqrt(ev[1] / ev[0]) if ev[0] > 0 else np.inf
        candidates.append((x0, y0, bw, bh, comp, py, px, peak, sat, lab, peaks, ev, axis_ratio))
    sigma_psf = psf_sigma_px(sub, [(c[5], c[6], c[7]) for c in candidates if len(c[10]) == 1])
    if half_window is None:  # the window follows the PSF
        half_window = int(np.clip(np.round(2.5 * sigma_psf), 2, 6))
    yy, xx = np.mgrid[-half_window:half_window + 1, -half_window:half_window + 1]
    psf_error, sigma_fit = 0.0, sigma_psf
    if deblend:  # the PSF model for deblending, from the frame's brightest single-peaked stars
        singles = [(c[9], c[:4], c[5], c[6], c[7]) for c in candidates
                   if len(c[10]) == 1 and not c[8] and c[12] <= deblend_min_axis_ratio]  # round, single-peaked
        sigma_fit = fitted_psf_sigma_px(sub, labels, singles, sigma_psf, noise, gain_e_per_adu)
        psf_error = psf_model_error(sub, labels, singles, sigma_fit, noise, gain_e_per_adu)
    mf_peak_scale = (1.0 / (2 * np.pi * (sigma_fit**2 + matched_filter_sigma_px**2) * det_noise)
                     if matched_filter_sigma_px else 0.0)  # a lone star's filtered peak / noise per unit flux
    for x0, y0, bw, bh, comp, py, px, peak, sat, lab, peaks, ev, axis_ratio in candidates:
        if deblend and not sat and (len(peaks) > 1 or psf_error <= deblend_max_psf_error):
            stars = _deblend(sub, labels, lab, (x0, y0, bw, bh), peaks, sigma_fit, noise, gain_e_per_adu, k_sigma,
                             deblend_max_stars, deblend_delta_chi2, deblend_min_separation_sigma * sigma_fit,
                             deblend_max_chi2_excess, psf_error,
                             require_misfit=len(peaks) == 1 and axis_ratio <= deblend_min_axis_ratio)
            if stars is not None:
                for sx_px, sy_px, fl, _, _ in stars:
                    if (sx_px < half_window or sy_px < half_window or sx_px > w - 1 - half_window
                            or sy_px > h - 1 - half_window):
                        rejected["edge"] += 1
                        continue
                    out["x"].append(float(sx_px))
                    out["y"].append(float(sy_px))
                    out["flux"].append(float(fl))
                    out["peak"].append(float(fl) / (2 * np.pi * sigma_fit**2))
                    # the SNR this star would have alone (the statistic of an isolated detection)
                    n_win = (2 * half_window + 1) ** 2
                    out["snr"].append(fl * mf_peak_scale if matched_filter_sigma_px
                                      else fl / np.sqrt(n_win * noise**2 + max(fl, 0.0) / gain_e_per_adu))
                    out["sat"].append(False)
                    out["blended"].append(True)
                continue
        if len(peaks) > 1:
            rejected["blended"] += 1
            continue
        cy, cx = float(py), float(px)
        ok = True
        for _ in range(2):  # window about the peak, then about the first centroid
            iy, ix = int(round(cy)), int(round(cx))
            if iy - half_window < 0 or ix - half_window < 0 or iy + half_window >= h or ix + half_window >= w:
                ok = False
                break
            win = sub[iy - half_window:iy + half_window + 1, ix - half_window:ix + half_window + 1]
            wpos = np.maximum(win, 0.0)
            tot = wpos.sum()
            if tot <= 0:
                ok = False
                break
            cy, cx = iy + float((wpos * yy).sum() / tot), ix + float((wpos * xx).sum() / tot)
        if not ok:
            rejected["edge"] += 1
            continue
        if ev[0] <= 0 or axis_ratio > max_elongation:
            rejected["elongated"] += 1
            continue
        flux = float(win.sum())
        var = win.size * noise**2 + max(flux, 0.0) / gain_e_per_adu
        out["x"].append(cx)
        out["y"].append(cy)
        out["flux"].append(flux)
        out["peak"].append(float(peak))
        out["snr"].append(det_img[py, px] / det_noise if matched_filter_sigma_px else flux / np.sqrt(var))
        out["sat"].append(sat)
        out["blended"].append(False)
    return Detection(np.array(out["x"]), np.array(out["y"]), np.array(out["flux"]), np.array(out["peak"]),
                     np.array(out["snr"]), float(np.median(bg)), noise, rejected,
                     np.array(out["sat"], dtype=bool) if keep_saturated else None, np.array(out["blended"], dtype=bool))
