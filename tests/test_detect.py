"""Star detection: rendered frames with known positions, the real ESA frames against an
independent solver's centroids, and each rejection rule on a constructed frame."""

import json

import numpy as np
import pytest

import helpers
from factorgraph_cal.detect import detect_stars
from factorgraph_cal.session import read_image, read_session

ESA = helpers.SHARED / "data" / "real-sky" / "esa-tetra3"


def _pairs(det, tx, ty):
    D = np.hypot(det.x_px[:, None] - tx[None], det.y_px[:, None] - ty[None])
    return D


def test_rendered_frames_completeness_false_detections_and_centroids():
    """data/sample-images (simulator, Gaussian PSF σ = 1.2 px, shot + read noise): stars that are isolated
    (no other rendered star within 6 px — closer pairs merge into one blob) and 5 px inside the edge must
    all be found; detections not within 1.5 px of a rendered star are false; the centroid error of stars
    with SNR ≥ 50 must be ≤ 0.05 px RMS (radial)."""
    s = read_session(helpers.SAMPLE_IMAGES)
    d = s.detections
    n_iso = n_found = n_det = n_false = 0
    errs = []
    for (cam, frame), path in sorted(s.images.items()):
        img = read_image(path)
        det = detect_stars(img)
        m = (d.camera == cam) & (d.frame == frame)
        tx, ty = d.x_px[m], d.y_px[m]
        dd = np.hypot(tx[:, None] - tx[None], ty[:, None] - ty[None])
        np.fill_diagonal(dd, np.inf)
        h, w = img.shape
        iso = (dd.min(axis=1) > 6) & (tx > 4) & (tx < w - 5) & (ty > 4) & (ty < h - 5)
        D = _pairs(det, tx, ty)
        n_iso += int(iso.sum())
        n_found += int((iso & (D.min(axis=0) < 1.0)).sum())
        n_det += len(det)
        n_false += int((D.min(axis=1) > 1.5).sum())
        j = D.argmin(axis=1)
        ok = (D.min(axis=1) < 1.0) & iso[j] & (det.snr >= 50)
        errs += list(np.hypot(det.x_px[ok] - tx[j[ok]], det.y_px[ok] - ty[j[ok]]))
    assert n_iso > 150
    assert n_found >= 0.99 * n_iso
    assert n_false <= 0.01 * n_det
    assert len(errs) > 40 and np.sqrt(np.mean(np.square(errs))) <= 0.05


@pytest.mark.skipif(not ESA.is_dir(), reason="../shared/data/real-sky is absent (a fresh clone): real-image tests skipped")
@pytest.mark.parametrize("name", sorted(p.name for p in ESA.glob("*.tiff")) if ESA.is_dir() else [])
def test_real_esa_frames_against_cedar_centroids(name):
    """The eight ESA frames (16-bit TIFF, 1024 × 768): our centroids against those the independent
    cedar-solve matched to catalog stars (given as (y, x), the same pixel-centre convention): at least 15
    of them recovered within 1 px per frame, at least 85 % of them, and no systematic offset (median
    ≤ 0.15 px per axis)."""
    ref = json.loads((ESA / "reference_solutions_cedar_solve.json").read_text())[name]
    c = np.array(ref["matched_centroids"], dtype=float)
    cy, cx = c[:, 0], c[:, 1]
    det = detect_stars(read_image(ESA / name))
    D = _pairs(det, cx, cy)
    hit = D.min(axis=0) < 1.0
    k = D.argmin(axis=0)
    assert hit.sum() >= 15 and hit.mean() >= 0.85
    assert abs(np.median(det.x_px[k][hit] - cx[hit])) <= 0.15
    assert abs(np.median(det.y_px[k][hit] - cy[hit])) <= 0.15


def _frame(dtype=np.uint16, bg=300.0, rn=4.0, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(bg, rn, (120, 160)), rng


def _star(img, x, y, flux, sigma=1.2, sx=None):
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    sx = sigma if sx is None else sx
    img += flux * np.exp(-0.5 * (((xx - x) / sx) ** 2 + ((yy - y) / sigma) ** 2)) / (2 * np.pi * sx * sigma)


def test_each_rejection_rule():
    img, _ = _frame()
    _star(img, 40.3, 30.7, 20000)  # a good star
    img[80, 120] += 3000  # a hot pixel
    _star(img, 100.0, 60.0, 5e6)  # saturated
    _star(img, 60.0, 90.0, 30000, sx=4.0)  # elongated (a satellite trail, or wind shake)
    _star(img, 1.2, 50.0, 20000)  # at the edge
    det = detect_stars(np.clip(img, 0, 65535).astype(np.uint16))
    assert len(det) == 1
    assert det.x_px[0] == pytest.approx(40.3, abs=0.05) and det.y_px[0] == pytest.approx(30.7, abs=0.05)
    assert det.rejected["hot_pixel"] >= 1 and det.rejected["saturated"] == 1
    assert det.rejected["elongated"] == 1 and det.rejected["edge"] == 1


def test_8_bit_frames():
    img, _ = _frame(bg=20.0, rn=2.0)
    _star(img, 70.6, 50.2, 2000)
    det = detect_stars(np.clip(img, 0, 255).astype(np.uint8))
    assert len(det) == 1 and abs(det.x_px[0] - 70.6) < 0.1 and abs(det.y_px[0] - 50.2) < 0.1


def test_faint_quantized_frame_uses_a_clipped_noise_estimate():
    """Most pixels 0 (a 50 ms 8-bit exposure): the MAD is 0, the clipped σ is used, the star is found."""
    rng = np.random.default_rng(5)
    img = rng.poisson(0.3, (100, 140)).astype(float)
    _star(img, 70.4, 40.6, 800)
    det = detect_stars(np.clip(img, 0, 255).astype(np.uint8))
    assert 0.3 < det.noise < 1.5  # ≈ √0.3 for Poisson(0.3) counts
    assert len(det) >= 1
    k = np.argmax(det.flux)
    assert abs(det.x_px[k] - 70.4) < 0.2 and abs(det.y_px[k] - 40.6) < 0.2


def test_faint_frame_options_on_a_constructed_stack():
    """background_frame = median of a stack removes a fixed hot pixel and a fixed-pattern bump while the
    moving star survives; the matched filter (σ = the PSF's) finds a star too faint per pixel for the plain
    threshold; keep_saturated keeps and flags a saturated star; colour frames average to mono."""
    from factorgraph_cal.detect import median_frame, to_mono

    rng = np.random.default_rng(11)
    pattern = np.zeros((120, 160))
    pattern[30:34, 100:104] += 6.0  # a fixed-pattern bump (amplifier glow, a warm cluster)
    pattern[90, 20] += 60.0  # a hot pixel
    stack = []
    for k in range(5):
        img = rng.normal(10.0, 1.0, (120, 160)) + pattern
        _star(img, 40.0 + 15 * k, 60.3, 150.0)  # the star moves between frames, the pattern does not
        stack.append(img)
    med = median_frame(stack)
    frame = stack[2]  # its star at (70.0, 60.3)
    plain = detect_stars(frame, k_sigma=5.0)
    faint = detect_stars(frame, k_sigma=5.0, background_frame=med, matched_filter_sigma_px=1.2)
    near = lambda d, x, y: np.hypot(d.x_px - x, d.y_px - y).min() if len(d) else np.inf  # noqa: E731
    assert near(faint, 70.0, 60.3) < 0.3 and len(faint) == 1  # neither the bump nor the hot pixel
    assert near(plain, 101.5, 31.5) < 2.0  # without the median the bump is a detection
    # a star whose peak is only ~3σ per pixel: the plain threshold misses it, the matched filter does not
    img = rng.normal(10.0, 1.0, (120, 160))
    _star(img, 80.4, 50.6, 25.0)
    assert near(detect_stars(img, k_sigma=5.0), 80.4, 50.6) > 1.0
    mf = detect_stars(img, k_sigma=5.0, matched_filter_sigma_px=1.2)
    assert len(mf) == 1 and near(mf, 80.4, 50.6) < 0.5 and mf.snr[0] > 5.0
    # saturation: rejected by default, kept and flagged on request
    img8 = np.clip(rng.normal(20.0, 2.0, (120, 160)), 0, 255)
    _star(img8, 50.2, 40.7, 6000)
    img8 = np.clip(img8, 0, 255).astype(np.uint8)
    assert len(detect_stars(img8)) == 0
    kept = detect_stars(img8, keep_saturated=True)
    assert len(kept) == 1 and kept.saturated[0] and near(kept, 50.2, 40.7) < 0.2
    rgba = np.dstack([img8, img8, img8, np.full_like(img8, 255)])
    assert np.array_equal(to_mono(rgba), img8.astype(float))
    with pytest.raises(ValueError):
        median_frame(stack[:2])
