"""Lost-in-space identification of detected stars with tetra3rs, its database built from the
bundled Hipparcos catalog.

* Database: the Hipparcos stars to ``mag_limit`` carried by ERFA ``pmsafe`` to J2016.0 (the
  epoch tetra3rs assumes of its input, Gaia DR3's) and written in the ``GDR3`` binary layout that
  ``tetra3rs.SolverDatabase.generate_from_gaia`` reads (``b'GDR3'``, u32 version 1, u64 count, then
  per star i64 id, f64 RA, f64 Dec [deg], f32 mag, f32 pmRA·cos δ, f32 pmDec [mas/yr]); tetra3rs
  then propagates to the observation year.  The database is generated once per field-of-view
  range and year and cached beside the catalog cache.
* Centroids are given to tetra3rs relative to the image centre, ``x − w/2, y − h/2`` in our
  raster convention: measured on the eight real ESA frames, this reproduces the independent
  cedar-solve pointings to 1–3″ while ``x − (w − 1)/2`` is off by about half a pixel (20″).
* A failed frame is a status (``no_match``, ``too_few``), not an exception.
"""

from __future__ import annotations

import functools
import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import erfa
import numpy as np
import tetra3rs

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry.rotations import solve_wahba
from factorgraph_cal.images.detect import detect_stars, median_frame, read_frame
from factorgraph_cal.io.session import Detections, check_image_size
from factorgraph_cal.sky.astrometry import tt_parts, utc_parts, as_utc_time
from factorgraph_cal.sky.catalog import default_cache_dir, load_hipparcos

_MAS_RAD = ARCSEC_RAD / 1e3
_DB_PARAMS = dict(patterns_per_lattice_field=200, verification_stars_per_fov=300)
MIN_CENTROIDS = 4


def _hipparcos_at(epoch_jyear: float, mag_limit: float):
    """(catalog, RA, Dec [rad]) of the bundled catalog to ``mag_limit`` carried to ``epoch_jyear``."""
    cat = load_hipparcos().brighter_than(mag_limit)
    ep1, ep2 = erfa.epj2jd(cat.epoch_jyear)
    e1, e2 = erfa.epj2jd(float(epoch_jyear))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra, dec, *_ = erfa.pmsafe(cat.ra_rad, cat.dec_rad, cat.pmra_mas_per_yr * _MAS_RAD / np.cos(cat.dec_rad),
                                  cat.pmdec_mas_per_yr * _MAS_RAD, cat.parallax_mas * 1e-3, cat.radial_velocity_km_s,
                                  ep1, ep2, e1, e2)
    return cat, ra, dec


@functools.lru_cache(maxsize=4)
def catalog_vectors(year: float, mag_limit: float = 9.0):
    """ICRS unit vectors (n × 3) and ids ("HIP n") of the bundled catalog to ``mag_limit`` at ``year``
    (rounded to 0.1 yr), for the refinement."""
    cat, ra, dec = _hipparcos_at(round(float(year), 1), mag_limit)
    xyz = np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=1)
    xyz.setflags(write=False)
    return xyz, np.array(cat.star_id)


@functools.lru_cache(maxsize=4)
def catalog_magnitudes(mag_limit: float = 9.0) -> np.ndarray:
    """Hp of the stars of :func:`catalog_vectors` (same rows)."""
    mag = np.array(load_hipparcos().brighter_than(mag_limit).mag, dtype=float)
    mag.setflags(write=False)
    return mag


def align_to_hint(x_px, y_px, rank, width_px: int, height_px: int, R_hint, focal_length_px: float, year: float, *,
                  max_error_deg: float, n_detections: int = 20, n_stars: int = 40, radius_px: float | None = None,
                  roll_step_deg: float = 0.25, min_votes: int = 5):
    """Bring a coarse attitude hint (off by up to ``max_error_deg``, e.g. a nominal camera orientation)
    within reach of tetra3rs' hinted solve (≈ 0.1°).

    Away from the boresight a small attitude error moves the whole star pattern by one shift plus a
    roll about the image centre.  For each roll ``γ`` on a grid over ±max_error_deg, the ``n_stars``
    brightest catalog stars predicted from the hint (``p = f (c_x, c_y)/c_z``, ``c = R_hint u``) are
    rolled about the centre, and every pair (detection i of the ``n_detections`` highest ``rank``,
    star j) votes for the shift ``d = x_i − R(γ) p_j``; the shift with the most votes within
    ``radius_px`` (≥ ``min_votes``) wins.  The shift is not quite one: a tilt ε moves a star at field
    angle φ by ``f ε sec²φ``, so by default ``radius_px = max(4, 1.5 f tan ε_max tan²φ_max)`` (φ_max the
    half-diagonal field angle) covers the corners.  Its pairs (one per detection, nearest to the winning shift)
    then give the attitude by Wahba (``c_i ∝ (x_i, y_i, f)``).  Returns ``R_cam_icrs`` or ``None``;
    the caller verifies it (tetra3rs' hinted solve, with its false-match probability)."""
    X = np.stack([np.asarray(x_px, float) - width_px / 2, np.asarray(y_px, float) - height_px / 2], axis=1)
    X = X[np.argsort(-np.asarray(rank, float), kind="stable")[:n_detections]]
    f = float(focal_length_px)
    U, _ = catalog_vectors(year)
    mag = catalog_magnitudes()
    R_hint = np.asarray(R_hint, float)
    c = U @ R_hint.T
    reach = np.arctan(0.5 * np.hypot(width_px, height_px) / f) + np.radians(max_error_deg)
    cone = np.flatnonzero(c[:, 2] > np.cos(min(reach, np.radians(80.0))))
    if len(cone) < 3 or len(X) < 3:
        return None
    shift_max = f * np.tan(np.radians(max_error_deg))
    if radius_px is None:
        radius_px = max(4.0, 1.5 * shift_max * (0.5 * np.hypot(width_px, height_px) / f) ** 2)
    p = f * c[cone, :2] / c[cone, 2:3]
    keep = (np.abs(p[:, 0]) <= width_px / 2 + shift_max) & (np.abs(p[:, 1]) <= height_px / 2 + shift_max)
    cone, p = cone[keep], p[keep]
    order = np.argsort(mag[cone], kind="stable")[:n_stars]
    cone, p = cone[order], p[order]
    best = (0, None, None)
    for g in np.radians(np.arange(-max_error_deg, max_error_deg + 1e-9, roll_step_deg)):
        cg, sg = np.cos(g), np.sin(g)
        q = p @ np.array([[cg, sg], [-sg, cg]])  # p rolled by γ about the centre
        d = (X[:, None, :] - q[None, :, :]).reshape(-1, 2)
        d = d[np.hypot(d[:, 0], d[:, 1]) <= shift_max + radius_px]
        if len(d) == 0:
            continue
        near = np.hypot(d[:, None, 0] - d[None, :, 0], d[:, None, 1] - d[None, :, 1]) <= radius_px
        k = int(np.argmax(near.sum(axis=1)))
        if near[k].sum() > best[0]:
            best = (int(near[k].sum()), d[near[k]].mean(axis=0), q)
    votes, shift, q = best
    if votes < min_votes:
        return None
    D = np.hypot(*(X[:, None, :] - q[None, :, :] - shift).transpose(2, 0, 1))
    j = D.argmin(axis=1)
    ok = D[np.arange(len(X)), j] <= 2 * radius_px
    if ok.sum() < 3:
        return None
    v = np.column_stack([X[ok], np.full(ok.sum(), f)])
    return solve_wahba(U[cone[j[ok]]], v / np.linalg.norm(v, axis=1, keepdims=True))


def hipparcos_gdr3_bytes(mag_limit: float = 9.0) -> bytes:
    """The bundled catalog to ``mag_limit`` at J2016.0, in tetra3rs' GDR3 binary layout."""
    cat, ra, dec = _hipparcos_at(2016.0, mag_limit)
    rec = np.zeros(len(cat), dtype=np.dtype([("id", "<i8"), ("ra", "<f8"), ("dec", "<f8"), ("mag", "<f4"),
                                             ("pmra", "<f4"), ("pmdec", "<f4")]))
    rec["id"] = [int(s.split()[1]) for s in cat.star_id]
    rec["ra"], rec["dec"], rec["mag"] = np.degrees(ra), np.degrees(dec), cat.mag
    rec["pmra"], rec["pmdec"] = cat.pmra_mas_per_yr, cat.pmdec_mas_per_yr
    return b"GDR3" + np.uint32(1).tobytes() + np.uint64(len(rec)).tobytes() + rec.tobytes()


def solver_database(fov_deg: float, year: float, *, mag_limit: float = 9.0, cache_dir: Path | None = None):
    """A tetra3rs database for fields of 0.85–1.15 × ``fov_deg`` at ``year`` (rounded), cached."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    lo, hi = round(0.85 * fov_deg, 2), round(1.15 * fov_deg, 2)
    yr = round(float(year), 0)
    catalog_bin = hipparcos_gdr3_bytes(mag_limit)
    key = hashlib.sha256(catalog_bin + repr((lo, hi, yr, sorted(_DB_PARAMS.items()))).encode()).hexdigest()[:16]
    db_path = cache / f"tetra3rs-hip-{key}.db"
    if db_path.is_file():
        try:
            return tetra3rs.SolverDatabase.load_from_file(str(db_path))
        except Exception:  # a damaged cache is rebuilt
            pass
    cache.mkdir(parents=True, exist_ok=True)
    bin_path = cache / f"hip-gdr3-{key}.bin"
    bin_path.write_bytes(catalog_bin)
    db = tetra3rs.SolverDatabase.generate_from_gaia(str(bin_path), max_fov_deg=hi, min_fov_deg=lo,
                                                   epoch_proper_motion_year=yr, **_DB_PARAMS)
    tmp = db_path.with_suffix(".tmp")
    db.save_to_file(str(tmp))
    tmp.replace(db_path)
    bin_path.unlink(missing_ok=True)
    return db


@dataclass(frozen=True, eq=False)
class Identification:
    status: str  # "match_found" | "no_match" | "too_few"
    star_id: np.ndarray  # per detection: "HIP n" or ""
    ra_deg: float = float("nan")  # the image centre's direction (x − w/2 = y − h/2 = 0)
    dec_deg: float = float("nan")
    roll_deg: float = float("nan")
    fov_deg: float = float("nan")
    n_matches: int = 0
    rmse_arcsec: float = float("nan")
    false_match_probability: float = float("nan")  # tetra3rs' probability that the match is chance
    refined: bool = False  # star ids, centre, FOV and RMSE from :func:`refine_attitude`
    R_cam_icrs: np.ndarray | None = None
    centre_sigma_arcsec: float = float("nan")  # refined: 1σ of the centre's direction (per axis, the larger)


def identify(x_px, y_px, flux, width_px: int, height_px: int, fov_deg: float, database, *,
             max_centroids: int = 30, fov_max_error_deg: float | None = None,
             pattern_checking_stars: int | None = None, year: float | None = None, snr=None,
             refine_mag_limit: float = 9.0) -> Identification:
    """Lost-in-space identification of one frame's detections (brightest ``max_centroids`` by
    ``flux`` used — any brightness ranking, e.g. a matched filter's SNR).

    With ``year`` the tetra3rs solution is refined by :func:`refine_attitude` against every catalog
    star in the field (all detections, weighted by their ``snr`` if given); without, tetra3rs' own
    matches and centre are returned."""
    x_px, y_px, flux = (np.asarray(v, dtype=float) for v in (x_px, y_px, flux))
    if len(x_px) < MIN_CENTROIDS:
        return Identification("too_few", np.full(len(x_px), ""))
    solved = _solve(x_px, y_px, flux, width_px, height_px, fov_deg, database, max_centroids=max_centroids,
                    fov_max_error_deg=fov_max_error_deg, pattern_checking_stars=pattern_checking_stars)
    if solved is None:
        return Identification("no_match", np.full(len(x_px), ""))
    ids, R, res = solved
    out = Identification("match_found", ids.astype(str), float(res.ra_deg), float(res.dec_deg),
                         float(res.roll_deg), float(res.fov_deg), int(res.num_matches), float(res.rmse_arcsec),
                         float(res.probability), False, R)
    if year is None:
        return out
    ref = refine_attitude(x_px, y_px, width_px, height_px, R, float(res.camera_model.focal_length_px), year,
                          snr=snr, mag_limit=refine_mag_limit)
    if ref is None:
        return out
    ids, R, f, rms_px, n, centre_sigma_px = ref
    ra, dec = np.degrees(np.arctan2(R[2, 1], R[2, 0])) % 360.0, np.degrees(np.arcsin(np.clip(R[2, 2], -1, 1)))
    return Identification("match_found", ids.astype(str), float(ra), float(dec), out.roll_deg,
                          float(np.degrees(2 * np.arctan(width_px / 2 / f))), n,
                          float(rms_px / f / ARCSEC_RAD), out.false_match_probability, True, R,
                          float(centre_sigma_px / f / ARCSEC_RAD))


def _solve(x_px, y_px, flux, w, h, fov_deg, db, *, hint=None, max_centroids: int = 30, hint_deg: float = 1.0,
           fov_max_error_deg: float | None = None, pattern_checking_stars: int | None = None):
    """One tetra3rs solve (lost in space, or tracking from ``hint`` = R_cam_icrs with ``strict_hint``):
    ``(star ids per detection, R_cam_icrs, result)`` or ``None``."""
    order = np.argsort(-np.asarray(flux), kind="stable")[:max_centroids]
    cents = [tetra3rs.Centroid(float(x_px[i] - w / 2), float(y_px[i] - h / 2), float(flux[i])) for i in order]
    kw = dict(fov_estimate_deg=fov_deg, image_width=int(w), image_height=int(h),
              fov_max_error_deg=fov_max_error_deg if fov_max_error_deg else 0.05 * fov_deg)
    if pattern_checking_stars:
        kw["pattern_checking_stars"] = int(pattern_checking_stars)
    if hint is not None:
        kw.update(attitude_hint=np.asarray(hint), hint_uncertainty_deg=hint_deg, strict_hint=True)
    res = db.solve_from_centroids(cents, **kw)
    if not res:
        return None
    ids = np.full(len(x_px), "", dtype=object)
    for c, cid in zip(np.asarray(res.matched_centroids), np.asarray(res.matched_catalog_ids)):
        if cid > 0:
            ids[order[int(c)]] = f"HIP {int(cid)}"
    return ids, np.asarray(res.rotation_matrix_icrs_to_camera), res


def refine_attitude(x_px, y_px, width_px: int, height_px: int, R_cam_icrs, focal_length_px: float, year: float, *,
                    snr=None, gates_px=(3.0, 2.0, 2.0), mag_limit: float = 9.0, fit_focal_length: bool = True):
    """Nearest-neighbour refinement of a solved frame against every catalog star in the field.

    From the attitude ``R_cam_icrs`` (tetra3rs' camera frame: +z the boresight through the image
    centre ``x − w/2 = y − h/2 = 0``, x right, y down) and ``focal_length_px`` (pinhole), every
    catalog star to ``mag_limit`` is projected; each detection is paired with its nearest projected
    star within the gate, pairs sharing a star dropped; then the rotation (and, with at least six
    pairs, the focal length) is fitted by least squares of the pixel residuals (Gauss-Newton),
    weighted by the inverse centroid variance ``1 / ((1/SNR)² + 0.05²)`` [px⁻²] when ``snr`` is given
    (centroid error ≈ σ_psf / SNR for a PSF σ of about a pixel, with a 0.05 px floor for bright and
    saturated stars), else equally.  Repeated once per gate.

    Returns ``(star ids per detection, R_cam_icrs, focal_length_px, rms_px, n_pairs, centre_sigma_px)``
    or ``None`` when fewer than three pairs are found.  The image centre's direction is
    ``R_cam_icrs[2]``; ``centre_sigma_px`` is its 1σ uncertainty (per axis, the larger one) from the
    fit's covariance scaled by the weighted residuals.
    """
    X = np.stack([np.asarray(x_px, float) - width_px / 2, np.asarray(y_px, float) - height_px / 2], axis=1)
    wts = np.ones(len(X)) if snr is None else 1.0 / ((1.0 / np.maximum(np.asarray(snr, float), 1e-3)) ** 2 + 0.05**2)
    U, ids = catalog_vectors(year, mag_limit)
    R, f = np.asarray(R_cam_icrs, dtype=float).copy(), float(focal_length_px)
    half_diag = 0.5 * np.hypot(width_px, height_px)
    a = b = np.zeros(0, int)
    for gate in gates_px:
        c = U @ R.T
        near = np.flatnonzero(c[:, 2] > np.cos(np.arctan(1.2 * half_diag / f)))
        p = f * c[near, :2] / c[near, 2:3]
        inside = (np.abs(p[:, 0]) <= width_px / 2 + gate) & (np.abs(p[:, 1]) <= height_px / 2 + gate)
        near, p = near[inside], p[inside]
        if len(near) == 0 or len(X) == 0:
            return None
        D = np.hypot(X[:, None, 0] - p[None, :, 0], X[:, None, 1] - p[None, :, 1])
        j = D.argmin(axis=1)
        ok = D[np.arange(len(X)), j] < gate
        ok &= np.bincount(j[ok], minlength=len(near))[j] == 1  # a star claimed by one detection only
        a, b = np.flatnonzero(ok), near[j[ok]]
        if len(a) < 3:
            return None
        fit_f = fit_focal_length and len(a) >= 6
        for _ in range(4):
            c = U[b] @ R.T
            xp, yp = f * c[:, 0] / c[:, 2], f * c[:, 1] / c[:, 2]
            r = np.concatenate([X[a, 0] - xp, X[a, 1] - yp])
            # d(camera vector)/dω = −[c]×  for R ← exp([ω]×) R
            zero = np.zeros(len(a))
            dcx = np.stack([zero, c[:, 2], -c[:, 1]], axis=1)  # rows of −[c]×
            dcy = np.stack([-c[:, 2], zero, c[:, 0]], axis=1)
            dcz = np.stack([c[:, 1], -c[:, 0], zero], axis=1)
            Jx = f / c[:, 2:3] * (dcx - c[:, 0:1] / c[:, 2:3] * dcz)
            Jy = f / c[:, 2:3] * (dcy - c[:, 1:2] / c[:, 2:3] * dcz)
            J = np.concatenate([Jx, Jy])
            if fit_f:
                J = np.concatenate([J, np.concatenate([xp, yp])[:, None] / f], axis=1)
            sw = np.sqrt(np.concatenate([wts[a], wts[a]]))
            Jw, rw = J * sw[:, None], r * sw
            step = np.linalg.lstsq(Jw, rw, rcond=None)[0]
            R = _rodrigues(step[:3]) @ R
            if fit_f:
                f += step[3]
    c = U[b] @ R.T
    res = np.hypot(X[a, 0] - f * c[:, 0] / c[:, 2], X[a, 1] - f * c[:, 1] / c[:, 2])
    dof = max(len(rw) - Jw.shape[1], 1)
    cov = np.linalg.pinv(Jw.T @ Jw) * float(np.sum((rw - Jw @ step) ** 2)) / dof
    centre_sigma_px = f * float(np.sqrt(max(cov[0, 0], cov[1, 1])))  # rotation about x, y moves the centre
    out = np.full(len(X), "", dtype=object)
    out[a] = ids[b]
    return out, R, f, float(np.sqrt(np.mean(res**2))), len(a), centre_sigma_px


def _rodrigues(w) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


# ----------------------------------------------------------------------------- whole sessions


@dataclass
class DetectReport:
    """Per camera: frames solved by tracking, from another camera, by lost in space, failed (status → count)."""

    counts: dict  # camera → {"tracking": n, "cross_camera": n, "lost_in_space": n, "no_match": n, "too_few": n}
    n_detections: int = 0
    n_identified: int = 0

    def lines(self) -> list[str]:
        out = [f"{self.n_detections} detections, {self.n_identified} identified"]
        for cam, c in self.counts.items():
            out.append(f"{cam}: " + ", ".join(f"{k} {v}" for k, v in c.items()))
        return out


def _R_itrs_icrs(time_utc) -> np.ndarray:
    """ICRS → ITRS (UT1 ≈ UTC, no polar motion: good to ~15″, enough for a tracking hint)."""
    utc1, utc2 = utc_parts(as_utc_time(time_utc))
    tt1, tt2 = tt_parts(utc1, utc2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        return erfa.c2t06a(tt1[0], tt2[0], utc1[0], utc2[0], 0.0, 0.0)


def detect_session(session, *, say=None, k_sigma: float = 5.0, matched_filter_sigma_px: float | None = None,
                   median_background: bool = False, keep_saturated: bool = False, max_centroids: int = 30,
                   deblend: bool = True):
    """Detect and identify the stars of every image of a session.

    Faint frames (README): ``median_background`` subtracts from each image the per-pixel median of
    all its camera's images (at least three; the mount must move between them);
    ``matched_filter_sigma_px``, ``keep_saturated`` and ``deblend`` go to :func:`detect_stars` (deblended
    stars of close pairs are identified and written like the others); with the matched
    filter the candidates are ranked by its SNR (else by flux) and the brightest ``max_centroids``
    go to tetra3rs.  Colour images are averaged to mono (:func:`read_frame`).

    Frames are taken in time order, and each camera tries, in turn: **tracking** — solved in its
    previous frame, the attitude carried by the Earth's rotation (``R_cam_icrs(t₂) = R_cam_icrs(t₁)
    R_itrs_icrs(t₁)ᵀ R_itrs_icrs(t₂)`` for a mount static on the Earth) as a hint to tetra3rs;
    **cross-camera** — a camera solved in the same frame predicts it (``R_cam_j,icrs = R_j_i R_cam_i,icrs``)
    with the relative orientation ``R_j_i`` measured in the last frame where both were solved
    (``R_cam_j,icrs R_cam_i,icrsᵀ``; the rig is rigid), else the nominal one (``R_vf_cam,jᵀ R_vf_cam,i``);
    **lost in space**.  A tracking hint fails after a turn of the mount: then the first camera solved
    lost in space carries the others.  tetra3rs' hinted solve needs a hint within about 0.1–0.3°
    whatever its stated uncertainty (measured on the rendered sample), so a nominal prediction (off
    by up to 3 (σ_i + σ_j) + 0.5° of the cameras' ``nominal_sigma_deg``) is first aligned to the
    detected stars by :func:`align_to_hint`.  Returns ``(Detections, DetectReport)``.
    """
    say = say or (lambda m: None)
    cams = {c.id: c for c in session.cameras}
    for (cid, _), path in sorted(session.images.items()):  # from the headers, before the databases and decoding
        check_image_size(path, (cams[cid].width_px, cams[cid].height_px), cid)
    fov = {c.id: float(np.degrees(2 * np.arctan(c.width_px * c.pixel_size_um * 1e-3 / 2 / c.focal_length_mm)))
           for c in session.cameras}
    times = dict(zip(session.frames.frame.tolist(), session.frames.time_utc))
    year = 2000.0 + (float(np.mean([_jd(t) for t in session.frames.time_utc])) - 2451545.0) / 365.25
    dbs = {}
    for cid in cams:
        key = round(fov[cid], 1)
        if key not in dbs:
            say(f"tetra3rs database for a {fov[cid]:.2f}° field (built once, then cached)")
            dbs[key] = solver_database(fov[cid], year)
    order = sorted({f for (_, f) in session.images}, key=lambda f: _jd(times[f]))
    background = {}
    if median_background:
        for cid in cams:
            paths = [p for (c, _), p in sorted(session.images.items()) if c == cid]
            if len(paths) >= 3:
                say(f"{cid}: median of {len(paths)} images subtracted from each")
                size_px = (cams[cid].width_px, cams[cid].height_px)
                background[cid] = median_frame([read_frame(p, size_px)[0] for p in paths])
            else:
                say(f"{cid}: only {len(paths)} images, no median background (at least 3 needed)")
    last = {}  # camera → (frame, R_cam_icrs, R_itrs_icrs)
    relative = {}  # (camera j, camera i) → R_j_i = R_cam_j,icrs R_cam_i,icrsᵀ, measured
    counts = {cid: {"tracking": 0, "cross_camera": 0, "lost_in_space": 0, "no_match": 0, "too_few": 0}
              for cid in cams}
    rows = {"frame": [], "camera": [], "x": [], "y": [], "flux": [], "star": []}
    for k, f in enumerate(order):
        R_ei = _R_itrs_icrs(times[f])
        solved_now = {}
        for cid in sorted(cams, key=lambda c: (c not in last, c)):  # cameras with a track first
            path = session.image_path(cid, f)
            if path is None:
                continue
            cam = session.camera(cid)
            img, saturation = read_frame(path, (cam.width_px, cam.height_px))  # the size checked before decoding
            det = detect_stars(img, k_sigma=k_sigma, saturation=saturation, background_frame=background.get(cid),
                               matched_filter_sigma_px=matched_filter_sigma_px, keep_saturated=keep_saturated,
                               deblend=deblend)
            rank = det.snr if matched_filter_sigma_px else det.flux
            h, w = img.shape
            hints = []  # (mode, R_cam_icrs hint, its uncertainty in degrees, coarse?), tried in this order
            if cid in last:
                _, R_prev, R_ei_prev = last[cid]
                hints.append(("tracking", R_prev @ R_ei_prev.T @ R_ei, 1.0, False))
            if solved_now:
                other = next((o for o in solved_now if (cid, o) in relative), next(iter(solved_now)))
                if (cid, other) in relative:
                    hints.append(("cross_camera", relative[cid, other] @ solved_now[other], 0.2, False))
                else:  # nominal: too coarse for tetra3rs until aligned to the stars (align_to_hint)
                    nominal = cams[cid].R_vf_cam_nominal.T @ cams[other].R_vf_cam_nominal @ solved_now[other]
                    hints.append(("cross_camera", nominal,
                                  3 * (cams[cid].nominal_sigma_deg + cams[other].nominal_sigma_deg) + 0.5, True))
            res, mode = None, None
            db = dbs[round(fov[cid], 1)]
            for hint_mode, hint, hint_deg, coarse in hints if len(det) >= 3 else ():
                if coarse:
                    hint = align_to_hint(det.x_px, det.y_px, rank, w, h, hint,
                                         cams[cid].focal_length_mm / (cams[cid].pixel_size_um * 1e-3), year,
                                         max_error_deg=hint_deg)
                    if hint is None:
                        continue
                    hint_deg = 0.2
                res = _solve(det.x_px, det.y_px, rank, w, h, fov[cid], db, hint=hint, hint_deg=hint_deg,
                             max_centroids=max_centroids)
                if res is not None:
                    mode = hint_mode
                    break
            if res is None:
                if len(det) < MIN_CENTROIDS:
                    counts[cid]["too_few"] += 1
                    last.pop(cid, None)
                    _append(rows, f, cid, det, np.full(len(det), ""))
                    continue
                res = _solve(det.x_px, det.y_px, rank, w, h, fov[cid], db, max_centroids=max_centroids,
                             pattern_checking_stars=min(max_centroids, 24))
                mode = "lost_in_space"
            if res is None:
                counts[cid]["no_match"] += 1
                last.pop(cid, None)
                _append(rows, f, cid, det, np.full(len(det), ""))
                continue
            counts[cid][mode] += 1
            # refinement: every detection against the catalog stars predicted from the solved attitude
            # (nearest neighbour within a gate, SNR-weighted fit of rotation and focal length)
            refined = refine_attitude(det.x_px, det.y_px, w, h, res[1], float(res[2].camera_model.focal_length_px),
                                      year, snr=det.snr)
            ids, R_ci = (refined[0], refined[1]) if refined is not None else (res[0], res[1])
            last[cid] = (f, R_ci, R_ei)
            for other, R_other in solved_now.items():
                relative[cid, other], relative[other, cid] = R_ci @ R_other.T, R_other @ R_ci.T
            solved_now[cid] = R_ci
            _append(rows, f, cid, det, ids)
        if (k + 1) % 50 == 0:
            say(f"detect: {k + 1}/{len(order)} frames")
    star = np.concatenate(rows["star"]) if rows["star"] else np.zeros(0, str)
    dets = Detections(rows["frame"], rows["camera"], _cat(rows["x"]), _cat(rows["y"]), _cat(rows["flux"]),
                      star.astype(str))
    rep = DetectReport(counts, len(dets), int((star != "").sum()))
    return dets, rep


def _jd(t: str) -> float:
    return float(as_utc_time(t).jd)


def _cat(parts):
    return np.concatenate(parts) if parts else np.zeros(0)


def _append(rows, frame, cid, det, ids):
    n = len(det)
    rows["frame"] += [int(frame)] * n
    rows["camera"] += [cid] * n
    rows["x"].append(det.x_px)
    rows["y"].append(det.y_px)
    rows["flux"].append(det.flux)
    rows["star"].append(np.asarray(ids, dtype=object))
