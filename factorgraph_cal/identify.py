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

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path

import erfa
import numpy as np

from factorgraph_cal.catalog import default_cache_dir, load_hipparcos

_MAS_RAD = np.pi / (180 * 3600e3)
_DB_PARAMS = dict(patterns_per_lattice_field=200, verification_stars_per_fov=300)
MIN_CENTROIDS = 4


def hipparcos_gdr3_bytes(mag_limit: float = 9.0) -> bytes:
    """The bundled catalog to ``mag_limit`` at J2016.0, in tetra3rs' GDR3 binary layout."""
    cat = load_hipparcos().brighter_than(mag_limit)
    ep1, ep2 = erfa.epj2jd(cat.epoch_jyear)
    e1, e2 = erfa.epj2jd(2016.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", erfa.ErfaWarning)
        ra, dec, *_ = erfa.pmsafe(cat.ra_rad, cat.dec_rad, cat.pmra_mas_per_yr * _MAS_RAD / np.cos(cat.dec_rad),
                                  cat.pmdec_mas_per_yr * _MAS_RAD, cat.parallax_mas * 1e-3, cat.radial_velocity_km_s,
                                  ep1, ep2, e1, e2)
    rec = np.zeros(len(cat), dtype=np.dtype([("id", "<i8"), ("ra", "<f8"), ("dec", "<f8"), ("mag", "<f4"),
                                             ("pmra", "<f4"), ("pmdec", "<f4")]))
    rec["id"] = [int(s.split()[1]) for s in cat.star_id]
    rec["ra"], rec["dec"], rec["mag"] = np.degrees(ra), np.degrees(dec), cat.mag
    rec["pmra"], rec["pmdec"] = cat.pmra_mas_per_yr, cat.pmdec_mas_per_yr
    return b"GDR3" + np.uint32(1).tobytes() + np.uint64(len(rec)).tobytes() + rec.tobytes()


def solver_database(fov_deg: float, year: float, *, mag_limit: float = 9.0, cache_dir: Path | None = None):
    """A tetra3rs database for fields of 0.85–1.15 × ``fov_deg`` at ``year`` (rounded), cached."""
    import tetra3rs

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
    ra_deg: float = float("nan")  # the image centre's direction
    dec_deg: float = float("nan")
    roll_deg: float = float("nan")
    fov_deg: float = float("nan")
    n_matches: int = 0
    rmse_arcsec: float = float("nan")


def identify(x_px, y_px, flux, width_px: int, height_px: int, fov_deg: float, database, *,
             max_centroids: int = 30, fov_max_error_deg: float | None = None) -> Identification:
    """Lost-in-space identification of one frame's detections (brightest ``max_centroids`` used)."""
    import tetra3rs

    x_px, y_px, flux = (np.asarray(v, dtype=float) for v in (x_px, y_px, flux))
    none = np.full(len(x_px), "", dtype=object)
    if len(x_px) < MIN_CENTROIDS:
        return Identification("too_few", none.astype(str))
    order = np.argsort(-flux, kind="stable")[:max_centroids]
    cents = [tetra3rs.Centroid(float(x_px[i] - width_px / 2), float(y_px[i] - height_px / 2), float(flux[i]))
             for i in order]
    res = database.solve_from_centroids(cents, fov_estimate_deg=fov_deg, image_width=int(width_px),
                                        image_height=int(height_px),
                                        fov_max_error_deg=fov_max_error_deg if fov_max_error_deg else 0.05 * fov_deg)
    if not res:
        return Identification("no_match", none.astype(str))
    ids = none.copy()
    for c, cid in zip(np.asarray(res.matched_centroids), np.asarray(res.matched_catalog_ids)):
        if cid > 0:
            ids[order[int(c)]] = f"HIP {int(cid)}"
    return Identification("match_found", ids.astype(str), float(res.ra_deg), float(res.dec_deg),
                          float(res.roll_deg), float(res.fov_deg), int(res.num_matches), float(res.rmse_arcsec))
