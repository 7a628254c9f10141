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
   peak more than ``hot_ratio`` × its brightest neighbour), blends (a component with a second
   local maximum above half the threshold level — two stars in one blob centroid between them),
   elongated blobs (ratio of the second moments' axes above ``max_elongation``), and windows that
   leave the image (edge).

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


def read_frame(path):
    """``(2-D frame, saturation level)`` of an image file: mono via the session reader
    (:func:`factorgraph_cal.session.read_image`), colour PNG/TIFF through :func:`to_mono`."""
    from factorgraph_cal.session import SessionError, read_image

    try:
        img = read_image(path)
        return img, {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}.get(img.dtype, np.inf)
    except SessionError:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 3 or raw.dtype not in (np.uint8, np.uint16):
            raise
        return to_mono(raw), float(np.iinfo(raw.dtype).max)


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
    mad = 1.4826 * float(np.median(np.abs(sub - np.median(sub))))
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


def detect_stars(image: np.ndarray, *, k_sigma: float = 5.0, mesh_px: int = 32, half_window: int | None = None,
                 min_area: int = 3, hot_ratio: float = 4.0, max_elongation: float = 2.0,
                 saturation: float | None = None, gain_e_per_adu: float = 1.0,
                 background_frame: np.ndarray | None = None, matched_filter_sigma_px: float | None = None,
                 keep_saturated: bool = False) -> Detection:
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
    out = {"x": [], "y": [], "flux": [], "peak": [], "snr": [], "sat": []}
    candidates = []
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
        if comp_max.sum() + int(sat) > 1:
            rejected["blended"] += 1
            continue
        candidates.append((x0, y0, bw, bh, comp, py, px, peak, sat))
    if half_window is None:  # the window follows the PSF
        half_window = int(np.clip(np.round(2.5 * psf_sigma_px(sub, [(c[5], c[6], c[7]) for c in candidates])), 2, 6))
    yy, xx = np.mgrid[-half_window:half_window + 1, -half_window:half_window + 1]
    shape_floor = k_sigma * det_noise if matched_filter_sigma_px else 0.0
    for x0, y0, bw, bh, comp, py, px, peak, sat in candidates:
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
        if ev[0] <= 0 or np.sqrt(ev[1] / ev[0]) > max_elongation:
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
    return Detection(np.array(out["x"]), np.array(out["y"]), np.array(out["flux"]), np.array(out["peak"]),
                     np.array(out["snr"]), float(np.median(bg)), noise, rejected,
                     np.array(out["sat"], dtype=bool) if keep_saturated else None)
