"""Raw frames of a session: their size from the header before any decoding, 8- or 16-bit mono arrays
from FITS, PNG and TIFF, and FITS writing for simulated frames."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from astropy.io import fits

from factorgraph_cal.io.model import IMAGE_EXTENSIONS
from factorgraph_cal.io.tables import (
    SessionError,
)

# ============================================================================ images


def _write_fits(path: Path, image: np.ndarray):
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: expected a 2-D uint8 or uint16 image, got {img.dtype} {img.shape}")
    fits.PrimaryHDU(img).writeto(path)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type → channels as OpenCV decodes it (palette → BGR)
_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8)}  # SHORT, LONG, LONG8: struct code, bytes


def _png_header(p: Path, head: bytes) -> tuple[int, int, int]:
    if len(head) < 26 or head[12:16] != b"IHDR":
        raise SessionError(p, "", "expected a PNG image: its IHDR header is missing")
    w, h = struct.unpack(">II", head[16:24])
    return w, h, _PNG_CHANNELS.get(head[25], 1)


def _tiff_header(p: Path, fh) -> tuple[int, int, int]:
    """Width, height and SamplesPerPixel of the first image (IFD) of a classic or Big TIFF."""
    fh.seek(0)
    head = fh.read(16)
    order = "<" if head[:2] == b"II" else ">"
    big = struct.unpack(order + "H", head[2:4])[0] == 43
    count_fmt, entry_size, value_size = ("Q", 20, 8) if big else ("H", 12, 4)
    ifd = struct.unpack(order + ("Q" if big else "I"), head[8:16] if big else head[4:8])[0]
    fh.seek(ifd)
    raw_n = fh.read(struct.calcsize(count_fmt))
    if len(raw_n) != struct.calcsize(count_fmt):
        raise SessionError(p, "", "expected a TIFF image: its first directory (IFD) is missing")
    n = min(struct.unpack(order + count_fmt, raw_n)[0], 4096)
    entries = fh.read(n * entry_size)
    tags = {}
    for k in range(len(entries) // entry_size):
        e = entries[k * entry_size:(k + 1) * entry_size]
        tag, typ = struct.unpack(order + "HH", e[:4])
        if tag in (256, 257, 277) and typ in _TIFF_TYPES:
            code, size = _TIFF_TYPES[typ]
            value = e[entry_size - value_size:]
            if size <= value_size:
                tags[tag] = struct.unpack(order + code, value[:size])[0]
    if 256 not in tags or 257 not in tags:
        raise SessionError(p, "", "expected a TIFF image: ImageWidth or ImageLength is missing from its header")
    return tags[256], tags[257], tags.get(277, 1)


def image_header(path) -> tuple[int, int, int]:
    """``(width_px, height_px, channels)`` of a PNG, TIFF or FITS file from its header alone: the
    pixels are not decoded.  SessionError naming the file when there is no such header."""
    p = Path(path)
    ext = p.suffix.lower()
    try:
        if ext in (".fits", ".fit"):
            with fits.open(p, memmap=False, lazy_load_hdus=True) as hdul:
                hdu = next((h for h in hdul if h.size > 0), None)  # h.size: bytes of data, from the header
                if hdu is None:
                    raise SessionError(p, "", "expected a FITS file with image data, found none")
                shape = tuple(int(n) for n in hdu.shape)
            if len(shape) < 2:
                raise SessionError(p, "", f"expected a FITS image of 2 axes, got shape {shape}")
            return shape[-1], shape[-2], int(np.prod(shape[:-2], dtype=np.int64))
        with p.open("rb") as fh:
            head = fh.read(32)
            if head.startswith(_PNG_SIGNATURE):
                return _png_header(p, head)
            if head[:4] in (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"):
                return _tiff_header(p, fh)
        raise SessionError(p, "", f"expected a PNG or TIFF image (by its extension {ext}), its first bytes are "
                                  "neither")
    except SessionError:
        raise
    except Exception as exc:  # astropy and struct raise many types for a damaged header
        raise SessionError(p, "", f"expected a readable image header: {exc}") from None


def check_image_size(path, size_px: tuple[int, int], camera_id: str | None = None) -> None:
    """SessionError unless the header of the image ``path`` gives ``size_px = (width_px, height_px)``."""
    w, h, _ = image_header(path)
    if (w, h) != tuple(size_px):
        cam = f"camera {camera_id}" if camera_id else "its camera"
        raise SessionError(path, "", f"the image is {w}×{h} px; {cam} of session.toml is {size_px[0]}×{size_px[1]} px "
                                     "(width_px × height_px)")


def decode_image(path, size_px: tuple[int, int] | None = None) -> np.ndarray:
    """The pixels of an image file as stored: 2-D (mono) or H × W × channels (PNG, TIFF).

    With ``size_px = (width_px, height_px)`` (its camera's), the header is read first and an image
    of another size is refused before its pixels are decoded (a small file may hold a huge image).
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        raise SessionError(p, "", f"expected one of {', '.join(IMAGE_EXTENSIONS)}")
    if size_px is not None:
        check_image_size(p, size_px)
    try:
        if ext in (".fits", ".fit"):
            with fits.open(p, memmap=False) as hdul:
                hdu = next((h for h in hdul if getattr(h, "data", None) is not None), None)
                if hdu is None:
                    raise SessionError(p, "", "expected a FITS file with image data, found none")
                img = np.array(hdu.data)
        else:
            import cv2  # OpenCV is heavy and only PNG/TIFF frames need it: loaded on the first one

            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # the error below says it
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise SessionError(p, "", "expected a readable PNG or TIFF image")
    except SessionError:
        raise
    except Exception as exc:
        raise SessionError(p, "", f"expected a readable image: {exc}") from None
    return img


def mono_image(path, img: np.ndarray) -> np.ndarray:
    """``img`` (decoded from ``path``) as a 2-D ``uint8`` or ``uint16`` frame, or SessionError."""
    p = Path(path)
    if img.ndim != 2:
        raise SessionError(p, "", f"expected a mono (2-D) image, got shape {img.shape}")
    if img.dtype == np.int16 and img.size and img.min() >= 0:
        img = img.astype(np.uint16)  # BITPIX = 16 without BZERO: signed, but camera data are >= 0
    if img.dtype not in (np.uint8, np.uint16):
        raise SessionError(p, "", f"expected an 8- or 16-bit image, got {img.dtype}")
    return img


def read_image(path, size_px: tuple[int, int] | None = None) -> np.ndarray:
    """A raw frame as a 2-D ``uint8`` or ``uint16`` array (rows = raster y).

    FITS (via astropy; BZERO-offset 16-bit is read as uint16), PNG and TIFF
    (via OpenCV, unchanged depth).  Anything else — colour, float, 32-bit, an
    unreadable file, another size than ``size_px = (width_px, height_px)``
    (checked in the header, before decoding) — is a :class:`SessionError`
    naming the file.
    """
    return mono_image(path, decode_image(path, size_px))

