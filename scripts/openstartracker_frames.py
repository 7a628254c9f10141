#!/usr/bin/env python3
"""The openstartracker frames against astrometry.net (markdown table; the README's numbers).

    python scripts/openstartracker_frames.py [--k-sigma 5] [--matched-filter-sigma-px 1.0]
        [--max-centroids 20] [--unweighted] [--joint-k1] [--data ../shared/data/real-sky/openstartracker]

Per frame: detect (mono, minus the ten-frame median, matched filter, saturated stars kept), identify lost
in space with tetra3rs and refine (SNR-weighted unless --unweighted); then the image centre (FITS pixel
(w/2 + 1, h/2 + 1)) against astrometry.net's TAN-SIP WCS, against its TAN part alone and against a TAN
refit (astropy's fit_wcs_from_points, 6 parameters) of astrometry.net's own matched stars, how far the
WCS's SIP terms move its own centre (full WCS against its TAN part), the centre's 1σ,
and how many of the stars astrometry.net matched (.corr) we identify with its ids. astrometry.net's files
are only compared with, never an input. --joint-k1: one focal length and a radial k1 fitted over all
solved frames (a check whether lens distortion explains a centre offset).
"""

import argparse
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

from factorgraph_cal.images import identify as idm
from factorgraph_cal.images.detect import detect_stars, median_frame, to_mono

REPO = Path(__file__).resolve().parent.parent
YEAR = 2018.35  # not documented ("may8"; the repository is of 2018)


def _sep_arcsec(ra1, dec1, ra2, dec2):
    a1, d1, a2, d2 = np.radians([ra1, dec1, ra2, dec2])
    c = np.sin(d1) * np.sin(d2) + np.cos(d1) * np.cos(d2) * np.cos(a1 - a2)
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))) * 3600)


def _wcs_centres(path, w, h):
    from astropy.io import fits
    from astropy.wcs import WCS

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hdr = fits.getheader(path)
        full = [float(v) for v in WCS(hdr).pixel_to_world_values(w / 2, h / 2)]  # 0-based = FITS w/2 + 1
        tan = hdr.copy()
        tan["CTYPE1"], tan["CTYPE2"] = "RA---TAN", "DEC--TAN"
        for k in [k for k in tan if k.startswith(("A_", "B_", "AP_", "BP_"))]:
            del tan[k]
        return full, [float(v) for v in WCS(tan).pixel_to_world_values(w / 2, h / 2)]


def _tan_refit_centre(path, w, h, sip_degree=None):
    """astropy's fit_wcs_from_points on astrometry.net's own matches (.corr: 1-based pixels, J2000 index
    positions): TAN alone (6 parameters), or with a SIP of ``sip_degree``; the WCS at the image centre."""
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.table import Table
    from astropy.wcs.utils import fit_wcs_from_points

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        corr = Table.read(path)
        sky = SkyCoord(np.asarray(corr["index_ra"]) * u.deg, np.asarray(corr["index_dec"]) * u.deg)
        wcs = fit_wcs_from_points((np.asarray(corr["field_x"]) - 1, np.asarray(corr["field_y"]) - 1), sky,
                                  proj_point="center", projection="TAN", sip_degree=sip_degree)
        c = wcs.pixel_to_world(w / 2, h / 2)
    return float(c.ra.deg), float(c.dec.deg)


def _corr_agreement(path, det, res):
    from astropy.table import Table

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        corr = Table.read(path)
    U, ids = idm.catalog_vectors(2000.0)  # the index positions are of J2000
    agree = named = 0
    for fx, fy, ra, dec in zip(corr["field_x"], corr["field_y"], corr["index_ra"], corr["index_dec"]):
        d = np.hypot(det.x_px - (fx - 1), det.y_px - (fy - 1))
        k = int(np.argmin(d))
        if d[k] > 1.0 or not res.star_id[k]:
            continue
        a, b = np.radians([ra, dec])
        j = int(np.argmax(U @ np.array([np.cos(b) * np.cos(a), np.cos(b) * np.sin(a), np.sin(b)])))
        named += 1
        agree += res.star_id[k] == ids[j]
    return agree, named, len(corr)


def _joint_k1(solved, w, h):
    """Gauss-Newton over per-frame rotations, one focal length and one k1 (x_d = x_u (1 + k1 r_u²/f²))."""
    U, ids = idm.catalog_vectors(YEAR)
    row = {s: k for k, s in enumerate(ids)}
    data = []
    for i, (det, res) in solved.items():
        k = np.flatnonzero(res.star_id != "")
        X = np.stack([det.x_px[k] - w / 2, det.y_px[k] - h / 2], axis=1)
        sw = np.sqrt(1 / ((1 / det.snr[k]) ** 2 + 0.05**2))
        data.append((i, X, U[[row[s] for s in res.star_id[k]]], sw, res.R_cam_icrs))
    f0 = w / 2 / np.tan(np.radians(next(iter(solved.values()))[1].fov_deg) / 2)

    def resid(p):
        out = []
        for j, (_, X, u, sw, R0) in enumerate(data):
            c = u @ (idm._rodrigues(p[3 * j:3 * j + 3]) @ R0).T
            xu, yu = p[-2] * c[:, 0] / c[:, 2], p[-2] * c[:, 1] / c[:, 2]
            g = 1 + p[-1] * (xu**2 + yu**2) / p[-2] ** 2
            out.append(((X - np.stack([xu * g, yu * g], axis=1)) * sw[:, None]).ravel())
        return np.concatenate(out)

    out = {}
    for free_k1 in (False, True):
        p = np.r_[np.zeros(3 * len(data)), f0, 0.0]
        free = np.arange(len(p)) if free_k1 else np.arange(len(p) - 1)
        for _ in range(8):
            r = resid(p)
            J = np.zeros((len(r), len(free)))
            for q, idx in enumerate(free):
                dp = np.zeros_like(p)
                dp[idx] = 1e-7 * max(1.0, abs(p[idx]))
                J[:, q] = (resid(p + dp) - r) / dp[idx]
            p[free] -= np.linalg.lstsq(J, r, rcond=None)[0]
        r = resid(p)
        chi2_dof = float(r @ r) / (len(r) - len(free))
        cov = np.linalg.pinv(J.T @ J) * chi2_dof
        centres = {}
        for j, (i, *_rest) in enumerate(data):
            c = (idm._rodrigues(p[3 * j:3 * j + 3]) @ data[j][4])[2]
            centres[i] = (np.degrees(np.arctan2(c[1], c[0])) % 360, np.degrees(np.arcsin(c[2])))
        out[free_k1] = (p[-2], p[-1], float(np.sqrt(cov[-1, -1])) if free_k1 else 0.0, chi2_dof, centres)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "real-sky" / "openstartracker")
    ap.add_argument("--k-sigma", type=float, default=5.0)
    ap.add_argument("--matched-filter-sigma-px", type=float, default=1.0)
    ap.add_argument("--max-centroids", type=int, default=20)
    ap.add_argument("--unweighted", action="store_true")
    ap.add_argument("--joint-k1", action="store_true")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"{args.data}: not found", file=sys.stderr)
        return 2
    kv = dict(line.split("=", 1) for line in (args.data / "calibration.txt").read_text().split() if "=" in line)
    w, h, pixscale = int(kv["IMG_X"]), int(kv["IMG_Y"]), float(kv["PIXSCALE"])
    fov_deg = float(np.degrees(2 * np.arctan(w / 2 * np.radians(pixscale / 3600))))
    frames = [to_mono(cv2.imread(str(args.data / "samples" / f"img{i}.png"), cv2.IMREAD_UNCHANGED))
              for i in range(10)]
    med = median_frame(frames)
    db = idm.solver_database(fov_deg, YEAR)
    an = args.data / "astrometry_net"
    print("| frame | candidates | status | stars | false-match p | centre − WCS ″ | − TAN part ″ "
          "| − TAN refit of its matches ″ | WCS SIP moves its centre ″ | centre 1σ ″ | RMSE ″ "
          "| .corr stars: ours/named/matched |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    solved = {}
    for i, img in enumerate(frames):
        det = detect_stars(img, k_sigma=args.k_sigma, background_frame=med,
                           matched_filter_sigma_px=args.matched_filter_sigma_px, keep_saturated=True, saturation=255)
        res = idm.identify(det.x_px, det.y_px, det.snr, w, h, fov_deg, db, max_centroids=args.max_centroids,
                           pattern_checking_stars=args.max_centroids, year=YEAR,
                           snr=None if args.unweighted else det.snr)
        cells = [f"img{i}", str(len(det)), res.status]
        if res.status != "match_found":
            print("| " + " | ".join(cells + [""] * 9) + " |")
            continue
        solved[i] = det, res
        cells += [str(res.n_matches), f"{res.false_match_probability:.0e}"]
        if (an / f"img{i}.wcs").is_file():
            full, tan = _wcs_centres(an / f"img{i}.wcs", w, h)
            cells += [f"{_sep_arcsec(res.ra_deg, res.dec_deg, *full):.1f}",
                      f"{_sep_arcsec(res.ra_deg, res.dec_deg, *tan):.1f}",
                      f"{_sep_arcsec(res.ra_deg, res.dec_deg, *_tan_refit_centre(an / f'img{i}.corr', w, h)):.1f}"
                      if (an / f"img{i}.corr").is_file() else "",
                      f"{_sep_arcsec(*full, *tan):.1f}"]
        else:
            cells += ["(no solution)", "", "", ""]
        cells += [f"{res.centre_sigma_arcsec:.1f}", f"{res.rmse_arcsec:.1f}"]
        if (an / f"img{i}.corr").is_file():
            cells.append("%d/%d/%d" % _corr_agreement(an / f"img{i}.corr", det, res))
        else:
            cells.append("")
        print("| " + " | ".join(cells) + " |")
    if args.joint_k1:
        for free_k1, (f, k1, k1_sd, chi2_dof, centres) in _joint_k1(solved, w, h).items():
            errs = []
            for i, c in centres.items():
                if (an / f"img{i}.wcs").is_file():
                    errs.append(f"img{i} {_sep_arcsec(*c, *_wcs_centres(an / f'img{i}.wcs', w, h)[0]):.1f}″")
            print(f"\njoint fit, k1 {'free' if free_k1 else 'fixed at 0'}: f = {f:.1f} px, k1 = {k1:.3f} ± {k1_sd:.3f}, "
                  f"χ²/dof {chi2_dof:.2f}; centre − WCS: " + ", ".join(errs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
