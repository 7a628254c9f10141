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
from factorgraph_cal.images import identify as idm
from factorgraph_cal.images.detect import detect_stars, median_frame, to_mono

OST = helpers.SHARED / "data" / "real-sky" / "openstartracker"
pytestmark = pytest.mark.skipif(not OST.is_dir(), reason="../shared/data/real-sky is absent (a fresh clone): "
                                                         "real-image tests skipped")
CENTRE_LIMIT_ARCSEC = 5.0  # issue 7: image centres within 5″ of the astrometry.net WCS
# The date is not documented ("may8" in the directory name; the repository is of 2018): 2018.35 is assumed;
# a few years of proper motion move these stars by < 1″ (all but a handful of nearby ones).
YEAR = 2018.35
MATCHED_FILTER_SIGMA_PX = 1.0
IMG7_REASON = ("img7: astrometry.net's WCS is a TAN-SIP fit (12 parameters) to 7 stars; its SIP terms alone move "
               "the image centre by 33″; fitted to the 6 of them we detect, our pinhole predicts the 3 others we identify "
               "to 0.5–1.0 px, its WCS misses them by 1.1–2.3 px. Our centre is 27″ from it (σ 1.7″).")


def _calibration():
    kv = dict(line.split("=", 1) for line in (OST / "calibration.txt").read_text().split() if "=" in line)
    return int(kv["IMG_X"]), int(kv["IMG_Y"]), float(kv["PIXSCALE"])


@pytest.fixture(scope="module")
def solved():
    """Per frame 0, 3, 7, 9: (detections, identification)."""
    w, h, pixscale_arcsec = _calibration()
    # openstartracker's calibration.txt gives the nominal focal length: f = 1 / PIXSCALE [px]; pinhole FOV
    fov_deg = float(np.degrees(2 * np.arctan(w / 2 * np.radians(pixscale_arcsec / 3600))))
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


@pytest.mark.parametrize("i", [0, 3, pytest.param(7, marks=pytest.mark.xfail(strict=True, raises=AssertionError, reason=IMG7_REASON)), 9])
def test_image_centre_within_5_arcsec_of_astrometry_net(solved, i):
    """The image centre's direction from the refined attitude against the full TAN-SIP WCS at FITS pixel
    (w/2 + 1, h/2 + 1). 5″ is the issue's limit: about 3× the 1σ of our centre (1–2″ from the fit) and of the
    reference's own extrapolation (its SIP terms move its centre by 0.3–2.6″ on img0, 3, 9)."""
    _, res = solved[i]
    ra, dec = _wcs_centre_deg(_wcs(i))
    assert res.centre_sigma_arcsec < 2.5
    assert _sep_arcsec(res.ra_deg, res.dec_deg, ra, dec) <= CENTRE_LIMIT_ARCSEC


def test_img7_reference_is_poorly_constrained(solved):
    """Why img7 misses: its WCS's SIP terms alone move its image centre by > 20″ (on img0, 3, 9 by < 3″); and
    with both models fitted to the same stars — our pinhole (rotation + focal length) refined from only the
    detections astrometry.net used — ours predicts the stars it did not use to < 1.2 px, its WCS misses them
    by > 1.5 px RMS: the reference, not our solution, extrapolates poorly across this frame. (Evidence for
    a decision, not a specification: the 1.2 px and 1.5 px are pins just beyond what was measured, ours
    0.5–1.0 px, its 1.1–2.3 px per star; they hold the finding in place, the README gives the numbers.)"""
    from astropy.wcs import WCS

    moves = {i: _sep_arcsec(*_wcs_centre_deg(_wcs(i)), *_wcs_centre_deg(_wcs(i), tan_only=True)) for i in (0, 3, 7, 9)}
    assert moves[7] > 20.0 and all(moves[i] < 3.0 for i in (0, 3, 9)), moves
    det, res = solved[7]
    w_px, h_px, _ = _calibration()
    corr = _corr(7)
    used = np.array([np.min(np.hypot(corr["field_x"] - 1 - x, corr["field_y"] - 1 - y)) < 1.5
                     for x, y in zip(det.x_px, det.y_px)])
    f0_px = w_px / 2 / np.tan(np.radians(res.fov_deg) / 2)
    _, R, f_px, *_ = idm.refine_attitude(det.x_px[used], det.y_px[used], w_px, h_px, res.R_cam_icrs, f0_px, YEAR,
                                         snr=det.snr[used])
    U, ids = idm.catalog_vectors(YEAR)
    row = {s: k for k, s in enumerate(ids)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wcs = WCS(_wcs(7))
    ours, theirs = [], []
    for k in np.flatnonzero((res.star_id != "") & ~used):
        u = U[row[res.star_id[k]]]
        c = R @ u
        ours.append(np.hypot(det.x_px[k] - w_px / 2 - f_px * c[0] / c[2], det.y_px[k] - h_px / 2 - f_px * c[1] / c[2]))
        wx, wy = wcs.world_to_pixel_values(np.degrees(np.arctan2(u[1], u[0])) % 360, np.degrees(np.arcsin(u[2])))
        theirs.append(np.hypot(det.x_px[k] - wx, det.y_px[k] - wy))
    assert len(ours) >= 3 and max(ours) < 1.2 and np.sqrt(np.mean(np.square(theirs))) > 1.5, (ours, theirs)


def test_img7_centre_agrees_with_a_tan_refit_of_astrometry_nets_own_matches(solved):
    """astropy's fit_wcs_from_points on astrometry.net's 7 img7 matches (its .corr: pixels and index stars):
    with a SIP of order 2 (12 parameters on 14 coordinates, as its solve-field did) it reproduces the
    reference's image centre (< 1″; measured 0.2″), but TAN alone (6 parameters) puts the centre within
    the issue's 5″ of ours (measured 3.5″; our 1σ is 1.7″, and the index positions are of J2000 while ours
    are of 2018.35). Astrometry.net's own star matches agree with us; only its SIP extrapolation does not."""
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.wcs.utils import fit_wcs_from_points

    _, res = solved[7]
    w_px, h_px, _ = _calibration()
    corr = _corr(7)
    sky = SkyCoord(np.asarray(corr["index_ra"]) * u.deg, np.asarray(corr["index_dec"]) * u.deg)
    xy = (np.asarray(corr["field_x"]) - 1, np.asarray(corr["field_y"]) - 1)  # 1-based FITS → 0-based
    centres = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for sip in (None, 2):
            c = fit_wcs_from_points(xy, sky, proj_point="center", projection="TAN", sip_degree=sip).pixel_to_world(
                w_px / 2, h_px / 2)
            centres[sip] = float(c.ra.deg), float(c.dec.deg)
    assert _sep_arcsec(*centres[2], *_wcs_centre_deg(_wcs(7))) < 1.0
    assert _sep_arcsec(*centres[None], res.ra_deg, res.dec_deg) <= CENTRE_LIMIT_ARCSEC
    assert _sep_arcsec(*centres[2], res.ra_deg, res.dec_deg) > 20.0


def test_img7_tetra3rs_own_solution_is_also_far_from_the_wcs(solved):
    """A second voice: tetra3rs' own fit to its own 7 matches (identify without the refinement) lands where
    ours does (within 5″; measured 1.9″) and, like ours, > 20″ from the img7 WCS (measured 25.7″), while on
    img0, 3, 9 it is within 6″ of their WCSs (measured 4.2″, 2.9″, 5.3″: fewer stars than our refinement).
    The 6″ is a pin just beyond the measured 5.3″ (evidence held in place, not a specification)."""
    w_px, h_px, pixscale_arcsec = _calibration()
    fov_deg = float(np.degrees(2 * np.arctan(w_px / 2 * np.radians(pixscale_arcsec / 3600))))
    db = idm.solver_database(fov_deg, YEAR)
    for i in (0, 3, 7, 9):
        det, res = solved[i]
        raw = idm.identify(det.x_px, det.y_px, det.snr, w_px, h_px, fov_deg, db, max_centroids=20,
                           pattern_checking_stars=20)
        assert raw.status == "match_found" and not raw.refined
        to_wcs = _sep_arcsec(raw.ra_deg, raw.dec_deg, *_wcs_centre_deg(_wcs(i)))
        if i == 7:
            assert _sep_arcsec(raw.ra_deg, raw.dec_deg, res.ra_deg, res.dec_deg) <= CENTRE_LIMIT_ARCSEC
            assert to_wcs > 20.0
        else:
            assert to_wcs < 6.0


OST_SESSION_TOML = """format = "factorgraph-cal-session/1"
name = "openstartracker"
[site]            # not documented (UB Nanosatellite Laboratory, Buffalo NY assumed); detection uses only the times
latitude_deg = 43.0
longitude_deg = -78.8
height_m = 200.0
[[camera]]        # 1392 × 1040; pixel size and lens not documented: 6.45 µm and the focal length that gives
id = "cam1"       # calibration.txt's 15.7768″/px
width_px = 1392
height_px = 1040
pixel_size_um = 6.45
focal_length_mm = 84.327
focal_length_sigma_mm = 1.0
principal_point_px = [695.5, 519.5]
principal_point_sigma_px = [30.0, 30.0]
radial_distortion = [0.0, 0.0]
radial_distortion_sigma = [0.5, 5.0]
ypr_deg = [0.0, 0.0, 0.0]
nominal_sigma_deg = 1.0
"""


def test_fgcal_detect_with_the_faint_frame_options(tmp_path, capsys):
    """fgcal detect on the ten RGBA frames as a one-camera session, with --median-background,
    --matched-filter-sigma-px 1.0, --keep-saturated and --max-centroids 20: img0, 3, 7, 9 identified, and
    every star id on a star astrometry.net matched (within 1 px) is astrometry.net's."""
    import shutil

    from factorgraph_cal.cli import main
    from factorgraph_cal.io.session import read_session

    root = tmp_path / "ost"
    (root / "images" / "cam1").mkdir(parents=True)
    for i in range(10):
        shutil.copyfile(OST / "samples" / f"img{i}.png", root / "images" / "cam1" / f"{i}.png")
    (root / "session.toml").write_text(OST_SESSION_TOML)
    (root / "frames.csv").write_text("frame,time_utc\n" + "".join(f"{i},2018-05-08T04:00:{i:02d}Z\n"
                                                                  for i in range(10)))
    out = tmp_path / "detected"
    assert main(["detect", str(root), "-o", str(out), "--quiet", "--median-background",
                 "--matched-filter-sigma-px", "1.0", "--keep-saturated", "--max-centroids", "20"]) == 0
    text = capsys.readouterr().out
    det = read_session(out).detections
    U, ids = idm.catalog_vectors(2000.0)
    for i in (0, 3, 7, 9):
        m = det.frame == i
        assert det.identified[m].sum() >= 7, (i, text)
        corr, agree = _corr(i), 0
        for fx, fy, ra, dec in zip(corr["field_x"], corr["field_y"], corr["index_ra"], corr["index_dec"]):
            d = np.hypot(det.x_px[m] - (fx - 1), det.y_px[m] - (fy - 1))
            k = int(np.argmin(d))
            if d[k] > 1.0 or not det.star_id[m][k]:
                continue
            a, b = np.radians([ra, dec])
            j = int(np.argmax(U @ np.array([np.cos(b) * np.cos(a), np.cos(b) * np.sin(a), np.sin(b)])))
            assert det.star_id[m][k] == ids[j], (i, fx, fy)
            agree += 1
        assert agree >= min(6, len(corr) - 1), i
