"""The openstartracker frames (../shared/data/real-sky/openstartracker/): faint 50 ms 8-bit RGBA PNGs
with about ten stars each, identified lost in space and compared with astrometry.net's independent
solutions (its WCS, and the star matches in its .corr files), which are never an input to our solve.

Pipeline, all general options of detect/identify (README, "Star detection and identification"):
colour → mono (mean of R, G, B); the per-pixel median of the ten frames subtracted (the camera moved
between frames, so stars drop out of the median and the fixed pattern stays); a Gaussian matched filter
of σ 1.0 px (the PSF σ that the detector's own flux/peak estimate gives on these frames: 0.8–1.0 px);
saturated bright stars kept; the 20 highest-SNR candidates to tetra3rs; then the nearest-neighbour
refinement against every catalog star in the field, SNR-weighted.
"""

import warnings

import cv2
import numpy as np
import pytest

import helpers
from factorgraph_cal import identify as idm
from factorgraph_cal.detect import detect_stars, median_frame, to_mono

OST = helpers.SHARED / "data" / "real-sky" / "openstartracker"
pytestmark = pytest.mark.skipif(not OST.is_dir(), reason="../shared/data/real-sky is absent (a fresh clone): "
                                                         "real-image tests skipped")
CENTRE_LIMIT_ARCSEC = 5.0  # issue 7: image centres within 5″ of the astrometry.net WCS
# The date is not documented ("may8" in the directory name; the repository is of 2018): 2018.35 is assumed;
# a few years of proper motion move these stars by < 1″ (all but a handful of nearby ones).
YEAR = 2018.35
MATCHED_FILTER_SIGMA_PX = 1.0
IMG7_REASON = ("img7: astrometry.net's WCS for img7 is a TAN-SIP fit to 7 stars whose SIP terms (order 2, "
               "CRPIX 400 px from the centre) move the image centre by 33″; on the stars it did not use it is "
               "off by 1–2 px where our pinhole fit is within 0.8 px. Our centre is ~27″ from it.")


def _calibration():
    kv = dict(line.split("=", 1) for line in (OST / "calibration.txt").read_text().split() if "=" in line)
    return int(kv["IMG_X"]), int(kv["IMG_Y"]), float(kv["PIXSCALE"])


@pytest.fixture(scope="module")
def solved():
    """Per frame 0, 3, 7, 9: (detections, identification)."""
    w, h, pixscale_arcsec = _calibration()
    fov_deg = w * pixscale_arcsec / 3600  # openstartracker's calibration.txt: the nominal focal length
    frames = [to_mono(cv2.imread(str(OST / "samples" / f"img{i}.png"), cv2.IMREAD_UNCHANGED)) for i in range(10)]
    assert all(f.shape == (h, w) for f in frames)
    med = median_frame(frames)
    db = idm.solver_database(fov_deg, YEAR)
    out = {}
    for i in (0, 3, 7, 9):
        det = detect_stars(frames[i], background_frame=med, matched_filter_sigma_px=MATCHED_FILTER_SIGMA_PX,
                           keep_saturated=True, saturation=255)
        res = idm.identify(det.x_px, det.y_px, det.snr, w, h, fov_deg, db, max_centroids=20,
                           pattern_checking_stars=20, year=YEAR, snr=det.snr)
        out[i] = det, res
    return out


def _wcs(i):
    from astropy.io import fits
    from astropy.wcs import WCS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fits.getheader(OST / "astrometry_net" / f"img{i}.wcs")


def _wcs_centre_deg(header, tan_only=False):
    """The WCS at the image centre: FITS pixel (w/2 + 1, h/2 + 1), i.e. 0-based (w/2, h/2) — the pixel that
    tetra3rs' and our centroids put at x − w/2 = y − h/2 = 0."""
    from astropy.wcs import WCS

    w, h, _ = _calibration()
    if tan_only:
        header = header.copy()
        header["CTYPE1"], header["CTYPE2"] = "RA---TAN", "DEC--TAN"
        for k in [k for k in header if k.startswith(("A_", "B_", "AP_", "BP_"))]:
            del header[k]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ra, dec = WCS(header).pixel_to_world_values(w / 2, h / 2)  # astropy's pixel origin is 0
    return float(ra), float(dec)


def _sep_arcsec(ra1, dec1, ra2, dec2):
    a1, d1, a2, d2 = np.radians([ra1, dec1, ra2, dec2])
    c = np.sin(d1) * np.sin(d2) + np.cos(d1) * np.cos(d2) * np.cos(a1 - a2)
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))) * 3600)


def _corr(i):
    from astropy.table import Table

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Table.read(OST / "astrometry_net" / f"img{i}.corr")


@pytest.mark.parametrize("i", [0, 3, 7, 9])
def test_identified_and_star_ids_agree_with_astrometry_net(solved, i):
    """Each frame identified with a tiny false-match probability; every star astrometry.net matched that we
    detect (within 1 px: its .corr pixels are 1-based) carries the Hipparcos id of astrometry.net's index star
    (the nearest Hipparcos star at J2000 within 10″: the index is Tycho-2-based; for the double Algieba the
    two catalogues' photocentres differ by several arcseconds)."""
    det, res = solved[i]
    assert res.status == "match_found" and res.refined
    assert res.false_match_probability < 1e-8
    assert res.n_matches >= 7  # astrometry.net matched 7 (img7) to 12
    corr = _corr(i)
    U, ids = idm.catalog_vectors(2000.0)  # astrometry.net's index (Tycho-2) positions are of J2000
    agree = 0
    for fx, fy, ra, dec in zip(corr["field_x"], corr["field_y"], corr["index_ra"], corr["index_dec"]):
        d = np.hypot(det.x_px - (fx - 1), det.y_px - (fy - 1))
        k = int(np.argmin(d))
        if d[k] > 1.0 or not res.star_id[k]:
            continue
        a, b = np.radians([ra, dec])
        u = np.array([np.cos(b) * np.cos(a), np.cos(b) * np.sin(a), np.sin(b)])
        j = int(np.argmax(U @ u))
        assert np.degrees(np.arccos(min(1.0, float(U[j] @ u)))) * 3600 < 10.0
        assert res.star_id[k] == ids[j], (i, fx, fy)
        agree += 1
    assert agree >= min(6, len(corr) - 1)


@pytest.mark.parametrize("i", [0, 3, pytest.param(7, marks=pytest.mark.xfail(strict=True, reason=IMG7_REASON)), 9])
def test_image_centre_within_5_arcsec_of_astrometry_net(solved, i):
    """The image centre's direction from the refined attitude against the full TAN-SIP WCS at FITS pixel
    (w/2 + 1, h/2 + 1). 5″ is the issue's limit: about 3× the 1σ of our centre (1–2″ from the fit) and of the
    reference's own extrapolation (its SIP terms move its centre by 0.3–2.6″ on img0, 3, 9)."""
    _, res = solved[i]
    ra, dec = _wcs_centre_deg(_wcs(i))
    assert res.centre_sigma_arcsec < 2.5
    assert _sep_arcsec(res.ra_deg, res.dec_deg, ra, dec) <= CENTRE_LIMIT_ARCSEC


def test_img7_reference_centre_rests_on_extrapolated_distortion():
    """Why img7 misses: its WCS's SIP terms alone move its image centre by > 20″ (on img0, 3, 9 by < 3″)."""
    moves = {i: _sep_arcsec(*_wcs_centre_deg(_wcs(i)), *_wcs_centre_deg(_wcs(i), tan_only=True)) for i in (0, 3, 7, 9)}
    assert moves[7] > 20.0 and all(moves[i] < 3.0 for i in (0, 3, 9)), moves
