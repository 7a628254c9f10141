#!/usr/bin/env python3
"""Write the eight ESA tetra3 test frames (16-bit TIFF, github.com/esa/tetra3, test_data/) as a
FITS-writing recorder would have: DATE-OBS 1 s apart (the sequence's true times are not documented;
each frame's own attitude absorbs the time), the camera's 6.9 µm binned pixels, the lens's 35 mm and
the site that the frames' plate solutions imply (52.08° N, 4.37° E, ± 0.3°). docs/own-data.md's
second example.

    python scripts/esa_tiffs_as_fits.py TETRA3/test_data esa-fits

Fails (exit 1, one line) when the folder holds no .tiff, or OUT exists.
"""

import sys
from pathlib import Path

import cv2
from astropy.io import fits


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        sys.exit("usage: esa_tiffs_as_fits.py ESA_FOLDER OUT (e.g. tetra3/test_data esa-fits)")
    esa, out = Path(argv[0]), Path(argv[1])
    tiffs = sorted(esa.glob("*.tiff")) if esa.is_dir() else []
    if not tiffs:
        sys.exit(f"{esa}: no .tiff files; expected ESA's tetra3 test frames (git clone "
                 "https://github.com/esa/tetra3, its test_data/ folder)")
    if out.exists():
        sys.exit(f"{out}: exists; give a new folder")
    out.mkdir(parents=True)
    for k, tiff in enumerate(tiffs):
        image = cv2.imread(str(tiff), cv2.IMREAD_UNCHANGED)
        if image is None:
            sys.exit(f"{tiff}: not readable as an image")
        header = fits.Header([
            ("DATE-OBS", f"2019-07-29T20:47:{26 + k:02d}", "UTC start of exposure"),
            ("XPIXSZ", 6.9, "pixel size in microns, after binning"),
            ("YPIXSZ", 6.9, "pixel size in microns, after binning"),
            ("FOCALLEN", 35.0, "nominal focal length, mm"),
            ("SITELAT", 52.08, "site latitude, degrees north"),
            ("SITELONG", 4.37, "site longitude, degrees east"),
        ])
        fits.PrimaryHDU(image, header=header).writeto(out / f"{tiff.stem}.fits")
    print(f"wrote {len(tiffs)} FITS files into {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
