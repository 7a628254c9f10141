#!/usr/bin/env python3
"""Write a simulated session's rendered frames (data/sample-images) as a FITS-writing recorder would:
one folder per camera under OUT, files named by their start time, each header with DATE-OBS (the UTC
start of the exposure), EXPTIME, XPIXSZ/YPIXSZ, FOCALLEN (the lens's nominal 20 mm, not the truth) and
SITELAT/SITELONG/SITEELEV. The input to docs/own-data.md's worked example.

    python scripts/recorder_fits_from_sample.py data/sample-images recorder

Fails (exit 1, one line) when SESSION has no session.toml, frames.csv or images, or OUT exists.
"""

import csv
import sys
import tomllib
from datetime import datetime, timedelta
from pathlib import Path

from astropy.io import fits

NOMINAL_FOCAL_LENGTH_MM = 20.0  # the lens's label; the calibration measures F


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        sys.exit("usage: recorder_fits_from_sample.py SESSION OUT (e.g. data/sample-images recorder)")
    sample, out = Path(argv[0]), Path(argv[1])
    for need in ("session.toml", "frames.csv"):
        if not (sample / need).is_file():
            sys.exit(f"{sample / need}: not found; expected a session with rendered images, e.g. the "
                     "repository's data/sample-images")
    if out.exists():
        sys.exit(f"{out}: exists; give a new folder")
    cfg = tomllib.loads((sample / "session.toml").read_text(encoding="utf-8"))
    frames = list(csv.DictReader((sample / "frames.csv").open(encoding="utf-8")))
    site = cfg["site"]
    jobs = []
    for cam in cfg["camera"]:
        for row in frames:
            src = sample / "images" / cam["id"] / f"{int(row['frame']):06d}.fits"
            if not src.is_file():
                sys.exit(f"{src}: not found; every frame of frames.csv needs its image per camera")
            jobs.append((cam, row, src))
    if not jobs:
        sys.exit(f"{sample}: no camera or no frame (session.toml, frames.csv): nothing to write")
    for cam, row, src in jobs:
        mid = datetime.fromisoformat(row["time_utc"].replace("Z", "+00:00"))
        start = mid - timedelta(seconds=float(row["exposure_s"]) / 2)  # recorders stamp the start
        header = fits.Header([
            ("DATE-OBS", start.strftime("%Y-%m-%dT%H:%M:%S.%f"), "UTC start of exposure"),
            ("EXPTIME", float(row["exposure_s"]), "exposure time, s"),
            ("XPIXSZ", cam["pixel_size_um"], "pixel size, microns"),
            ("YPIXSZ", cam["pixel_size_um"], "pixel size, microns"),
            ("FOCALLEN", NOMINAL_FOCAL_LENGTH_MM, "nominal focal length, mm"),
            ("SITELAT", site["latitude_deg"], "site latitude, degrees north"),
            ("SITELONG", site["longitude_deg"], "site longitude, degrees east"),
            ("SITEELEV", site["height_m"], "site height, m"),
        ])
        folder = out / cam["id"]
        folder.mkdir(parents=True, exist_ok=True)
        fits.PrimaryHDU(fits.getdata(src), header=header).writeto(folder / f"{start:%Y%m%dT%H%M%S}.fits")
    print(f"wrote {len(jobs)} FITS files into {out}/ ({', '.join(c['id'] for c in cfg['camera'])})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
