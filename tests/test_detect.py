"""Star detection: rendered frames with known positions, the real ESA frames against an
independent solver's centroids, and each rejection rule on a constructed frame."""

import json

import numpy as np
import pytest

import helpers
from factorgraph_cal.images.detect import detect_stars
from factorgraph_cal.io.session import read_image, read_session

ESA = helpers.SHARED / "data" / "real-sky" / "esa-tetra3"


def _pairs(det, tx, ty):
    D = np.hypot(det.x_px[:, None] - tx[None], det.y_px[:, None] - ty[None])
    return D


def _rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


def test_rendered_frames_completeness_false_detections_and_centroids():
    """data/sample-images (simulator, Gaussian PSF σ = 1.2 px, shot + read noise, every catalog star to the
    scene's magnitude limit 7.5 rendered): ALL rendered stars 5 px inside the edge, close pairs included
    (2.35, 3.07 and 4.32 px apart, deblended), must be found within 1 px (≥ 99 %, issue 7); detections not within
    1.5 px of a rendered star are false (≤ 1 %); the radial centroid error of stars with SNR ≥ 50 must be
    ≤ 0.05 px RMS over all of them (issue 7) and over the isolated ones. The deblended ones are held to
    0.10 px RMS: in a pair 2–3 px apart the Cramér–Rao bound of a position is up to ~2× that of the same star
    alone (the Fisher matrices of test_deblending_two_gaussians_at_2_to_5_px), so twice the isolated limit.
    Measured (README): 174/174 found, 0 false of 177, RMS 0.033 px all, 0.034 isolated, 0.022 deblended."""
    s = read_session(helpers.SAMPLE_IMAGES)
    d = s.detections
    n_all = n_found = n_det = n_false = n_pair = n_pair_found = 0
    err_iso, err_bl = [], []
    for (cam, frame), path in sorted(s.images.items()):
        img = read_image(path)
        det = detect_stars(img)
        m = (d.camera == cam) & (d.frame == frame)
        tx, ty = d.x_px[m], d.y_px[m]
        dd = np.hypot(tx[:, None] - tx[None], ty[:, None] - ty[None])
        np.fill_diagonal(dd, np.inf)
        h, w = img.shape
        inside = (tx > 4) & (tx < w - 5) & (ty > 4) & (ty < h - 5)
        pair = inside & (dd.min(axis=1) <= 6)  # closer pairs merge into one blob
        D = _pairs(det, tx, ty)
        found = D.min(axis=0) < 1.0
        n_all += int(inside.sum())
        n_found += int((inside & found).sum())
        n_pair += int(pair.sum())
        n_pair_found += int((pair & found).sum())
        n_det += len(det)
        n_false += int((D.min(axis=1) > 1.5).sum())
        j = D.argmin(axis=1)
        ok = (D.min(axis=1) < 1.0) & inside[j] & (det.snr >= 50)
        e = np.hypot(det.x_px - tx[j], det.y_px - ty[j])
        err_iso += list(e[ok & ~det.blended])
        err_bl += list(e[ok & det.blended])
    assert n_all > 170 and n_pair >= 12
    assert n_found >= 0.99 * n_all
    assert n_pair_found == n_pair  # the close pairs themselves, not only the total
    assert n_false <= 0.01 * n_det
    assert len(err_iso) > 40 and len(err_bl) >= 4
    assert _rms(err_iso + err_bl) <= 0.05 and _rms(err_iso) <= 0.05
    assert _rms(err_bl) <= 0.10


def _crb_px(x, y, flux, shape, bg_var, sigma):
    """Cramér–Rao bound (1σ per axis, px) of each star's position in a point-sampled Gaussian model of
    ``len(x)`` stars plus a constant, pixel variance ``bg_var + signal`` (Poisson, gain 1): rows (σ_x, σ_y)."""
    yy, xx = np.mgrid[: shape[0], : shape[1]].astype(float)
    m = np.zeros(shape)
    cols = [np.ones(shape)]
    for xk, yk, fk in zip(x, y, flux):
        g = np.exp(-0.5 * ((xx - xk) ** 2 + (yy - yk) ** 2) / sigma**2) / (2 * np.pi * sigma**2)
        m += fk * g
        cols += [fk * g * (xx - xk) / sigma**2, fk * g * (yy - yk) / sigma**2, g]
    J = np.stack([c.ravel() for c in cols], axis=1)
    wgt = 1.0 / (bg_var + m.ravel())
    sd = np.sqrt(np.diag(np.linalg.inv(J.T @ (J * wgt[:, None]))))
    return np.stack([sd[1::3], sd[2::3]], axis=1)


def test_deblending_two_gaussians_at_2_to_5_px():
    """Two Gaussian stars (σ = 1.2 px, fluxes 6000 and 3000 or 6000 ADU, i.e. SNR ≈ 40–80, on 300 ADU of
    sky with Poisson and 4 ADU read noise, as the simulator renders) 2, 2.5, 3, 4 and 5 px apart in four
    directions, with four isolated stars in the frame (from which σ is measured): both found, flagged
    ``blended``, and nothing else. Each position within 4σ per axis of its Cramér–Rao bound (computed here
    from the Fisher matrix: 0.03 px at 5 px, 0.04–0.12 px at 2 px, so 0.12–0.48 px) and within 0.25 px
    radially, and the errors over all 80 stars ≤ 1.5 × the bound RMS (the fit is near-efficient).
    Without deblending the 3 px pairs are not both found."""
    rng = np.random.default_rng(3)
    h, w, sig = 120, 160, 1.2
    yy, xx = np.mgrid[:h, :w]
    iso = [(25.2, 20.3, 8000.0), (135.7, 25.8, 6000.0), (30.4, 100.6, 10000.0), (130.1, 95.2, 5000.0)]
    z, errs, n_missed_plain = [], [], 0
    for sep_px in (2.0, 2.5, 3.0, 4.0, 5.0):
        for ang in (0.3, 1.1, 2.0, 2.7):
            for f2 in (3000.0, 6000.0):
                x1, y1 = 80.3 + rng.uniform(-0.5, 0.5), 60.6 + rng.uniform(-0.5, 0.5)
                x = np.array([x1, x1 + sep_px * np.cos(ang)])
                y = np.array([y1, y1 + sep_px * np.sin(ang)])
                flux = np.array([6000.0, f2])
                img = np.full((h, w), 300.0)
                for a, b, f in list(zip(x, y, flux)) + iso:
                    img += f * np.exp(-0.5 * ((xx - a) ** 2 + (yy - b) ** 2) / sig**2) / (2 * np.pi * sig**2)
                img = np.clip(np.round(rng.poisson(img) + 4.0 * rng.standard_normal(img.shape)), 0, 65535)
                img = img.astype(np.uint16)
                det = detect_stars(img)
                D = _pairs(det, x, y)
                assert len(det) == 6 and np.all(D.min(axis=1)[det.blended] < 1.0), (sep_px, ang, f2)
                j = D.argmin(axis=0)
                assert D[j, [0, 1]].max() < 1.0 and det.blended[j].all() and det.blended.sum() == 2
                crb = _crb_px(x, y, flux, (h, w), 300.0 + 16.0, sig)
                e = np.stack([det.x_px[j] - x, det.y_px[j] - y], axis=1)
                assert np.all(np.abs(e) <= 4 * crb), (sep_px, ang, f2, e, crb)
                z += list((e / crb).ravel())
                errs += list(np.hypot(e[:, 0], e[:, 1]))
                if sep_px == 3.0:
                    plain = detect_stars(img, deblend=False)
                    n_missed_plain += int((_pairs(plain, x, y).min(axis=0) >= 0.5).sum()) if len(plain) else 2
    assert max(errs) <= 0.25
    assert _rms(z) <= 1.5
    assert n_missed_plain >= 8  # of the 16 stars of the 3 px pairs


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
    from factorgraph_cal.images.detect import median_frame, to_mono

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


def test_deblending_a_triple_needs_three_stars():
    """Three stars 2.2–3.0 px apart in one blob (fluxes 8000, 5000, 5000 ADU; rendered as above): with the
    default ``deblend_max_stars = 2`` no model fits (reduced χ² too high), so the blob is not split wrongly: it
    goes the way it went before deblending (here one single-peaked blob, measured as one star, not flagged);
    with 3 all three are found, each within 4σ per axis of its Cramér–Rao bound."""
    rng = np.random.default_rng(8)
    h, w, sig = 120, 160, 1.2
    yy, xx = np.mgrid[:h, :w]
    x, y, flux = np.array([70.2, 73.0, 71.0]), np.array([60.1, 60.9, 63.2]), np.array([8000.0, 5000.0, 5000.0])
    img = np.full((h, w), 300.0)
    for a, b, f in zip(x, y, flux):
        img += f * np.exp(-0.5 * ((xx - a) ** 2 + (yy - b) ** 2) / sig**2) / (2 * np.pi * sig**2)
    for a, b in ((25.2, 20.3), (135.7, 25.8), (30.4, 100.6), (130.1, 95.2)):  # σ is measured on these
        img += 7000.0 * np.exp(-0.5 * ((xx - a) ** 2 + (yy - b) ** 2) / sig**2) / (2 * np.pi * sig**2)
    img = np.clip(np.round(rng.poisson(img) + 4.0 * rng.standard_normal(img.shape)), 0, 65535).astype(np.uint16)
    two = detect_stars(img)
    assert not two.blended.any() and len(two) + two.rejected["blended"] == 5  # 4 isolated + the blob, one way
    three = detect_stars(img, deblend_max_stars=3)
    assert len(three) == 7 and three.blended.sum() == 3
    D = _pairs(three, x, y)
    j = D.argmin(axis=0)
    assert three.blended[j].all()
    e = np.stack([three.x_px[j] - x, three.y_px[j] - y], axis=1)
    assert np.all(np.abs(e) <= 4 * _crb_px(x, y, flux, (h, w), 300.0 + 16.0, sig))
