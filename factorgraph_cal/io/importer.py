"""Bringing one's own recordings into a session (``fgcal init``): camera folders scanned for FITS, TIFF
and PNG frames, what their headers say (size, time, exposure, pixel size, focal length, site, weather),
times from the FITS header, from the file names or from a CSV log, and the images of the cameras
grouped into synchronized frame sets. Writing the session is :mod:`factorgraph_cal.io.importer_write`.

Times are held as integer microseconds since 1970-01-01 UTC (``t_us``), the instant the frame refers
to (mid-exposure, as frames.csv wants it).
"""

from __future__ import annotations

import csv
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import erfa
import numpy as np
from astropy.io import fits

from factorgraph_cal.io.images import image_header
from factorgraph_cal.io.model import _CAMERA_ID, IMAGE_EXTENSIONS
from factorgraph_cal.io.tables import SessionError, parse_utc

US_PER_S = 1_000_000
_MAX_CSV_BYTES = 64 << 20
# the instants fgcal init takes: from the start of UTC's leap-second table to 2100 (ERFA's ΔAT is
# defined from 1960; beyond its table it is held at its last value)
T_MIN_US = -315_619_200 * US_PER_S  # 1960-01-01T00:00:00Z
T_MAX_US = 4_102_444_800 * US_PER_S  # 2100-01-01T00:00:00Z
_MJD_1970 = 40587.0
MAX_EXPOSURE_S = 86400.0  # an EXPTIME beyond a day is not a star frame's
HEIGHT_RANGE_M = (-500.0, 50_000.0)  # a site above the WGS84 ellipsoid, as session.toml's [site] takes it


class InitWarning(UserWarning):
    """Something about the recordings the user should look at (printed as ``fgcal: warning: …``)."""


def _warn(message: str) -> None:
    warnings.warn(message, InitWarning, stacklevel=3)


# ============================================================================ time sources


@dataclass(frozen=True)
class TimeSource:
    """Where the images' times come from: ``header`` (FITS), ``filename`` (a regex with named groups)
    or ``csv`` (a log with columns file, time_utc[, camera][, exposure_s])."""

    kind: str  # "header" | "filename" | "csv"
    regex: re.Pattern | None = None
    csv_path: Path | None = None

    def describe(self) -> str:
        if self.kind == "filename":
            return f"file names (regex {self.regex.pattern!r})"
        if self.kind == "csv":
            return f"the CSV log {self.csv_path}"
        return "the FITS headers (DATE-AVG, else DATE-OBS + EXPTIME/2)"


_NAME_GROUPS = ({"time"}, {"unix"}, {"year", "month", "day", "hour", "minute", "second"})


def parse_time_source(text: str) -> TimeSource:
    """``header``, ``filename:REGEX`` or ``csv:FILE``; ValueError with the reason."""
    if text == "header":
        return TimeSource("header")
    if text.startswith("filename:"):
        try:
            rx = re.compile(text[len("filename:"):])
        except re.error as exc:
            raise ValueError(f"filename:REGEX: not a valid regular expression ({exc})") from None
        groups = set(rx.groupindex)
        if not any(g <= groups for g in _NAME_GROUPS):
            raise ValueError("filename:REGEX: expected named groups (?P<time>…) (ISO-8601 text), (?P<unix>…) "
                             "(seconds since 1970 UTC), or (?P<year>…)(?P<month>…)(?P<day>…)(?P<hour>…)"
                             f"(?P<minute>…)(?P<second>…) with an optional (?P<fraction>…); got {sorted(groups)}")
        return TimeSource("filename", regex=rx)
    if text.startswith("csv:") and len(text) > 4:
        return TimeSource("csv", csv_path=Path(text[4:]))
    raise ValueError(f"expected header, filename:REGEX or csv:FILE, got {text!r}")


def iso_to_us(text: str) -> int:
    """ISO-8601 (a missing zone is UTC) → microseconds since 1970 UTC; ValueError with the reason."""
    _, (days, ns) = parse_utc(text)
    return days * 86400 * US_PER_S + ns // 1000


def us_to_iso(t_us: int) -> str:
    """Microseconds since 1970 UTC → ``YYYY-MM-DDTHH:MM:SS[.ffffff]Z`` (trailing zeros dropped)."""
    days, us = divmod(int(t_us), 86400 * US_PER_S)
    y, m, d, _ = erfa.jd2cal(2440587.5, float(days))
    s, frac = divmod(us, US_PER_S)
    text = f"{int(y):04d}-{int(m):02d}-{int(d):02d}T{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}"
    return text + (f".{frac:06d}".rstrip("0") if frac else "") + "Z"


_COMPACT = re.compile(r"(\d{4})-?(\d\d)-?(\d\d)[T_ ]?(\d\d):?(\d\d):?(\d\d)([.,]\d+)?(Z|z|[+-]\d\d:?\d\d)?")


def _name_time_us(path: Path, rx: re.Pattern) -> int:
    m = rx.search(path.name)
    if m is None:
        raise SessionError(path, "", f"its name does not match the --time-source regex {rx.pattern!r}")
    g = {k: v for k, v in m.groupdict().items() if v is not None}
    try:
        if "unix" in g:
            return round(float(g["unix"]) * US_PER_S)
        if "time" in g:
            c = _COMPACT.fullmatch(g["time"].strip())
            text = g["time"] if c is None else (f"{c[1]}-{c[2]}-{c[3]}T{c[4]}:{c[5]}:{c[6]}"
                                                f"{(c[7] or '').replace(',', '.')}{c[8] or ''}")
            return iso_to_us(text)
        frac = g.get("fraction", "")
        return iso_to_us(f"{int(g['year']):04d}-{int(g['month']):02d}-{int(g['day']):02d}T{int(g['hour']):02d}:"
                         f"{int(g['minute']):02d}:{int(g['second']):02d}" + (f".{frac}" if frac else "") + "Z")
    except (ValueError, KeyError, OverflowError) as exc:
        raise SessionError(path, "", f"the time in its name ({m.group(0)!r}) is not a valid UTC time: {exc}") from None


@dataclass
class CsvLog:
    """The rows of a CSV log of frame times: (camera or '', file name) → (t_us, exposure_s, row label)."""

    path: Path
    rows: dict = field(default_factory=dict)
    used: set = field(default_factory=set)

    @classmethod
    def read(cls, path) -> "CsvLog":
        p = Path(path)
        try:
            if p.exists() and not p.is_dir() and not p.is_file():  # a FIFO, a device: judged before any read
                raise SessionError(p, "", "is not a regular file (a pipe or a device); expected the CSV log of "
                                          "frame times")
            with open(p, "rb") as f:  # at most the limit and one byte more: /dev/zero-like files stop there
                raw = f.read(_MAX_CSV_BYTES + 1)
            if len(raw) > _MAX_CSV_BYTES:
                raise SessionError(p, "", f"larger than {_MAX_CSV_BYTES >> 20} MB; expected a CSV log of frame times")
            text = raw.decode("utf-8-sig")
        except FileNotFoundError:
            raise SessionError(p, "", "the --time-source CSV log does not exist") from None
        except IsADirectoryError:
            raise SessionError(p, "", "is a directory; expected the CSV log of frame times") from None
        except UnicodeDecodeError as exc:
            raise SessionError(p, "", f"expected UTF-8 text ({exc.reason} at byte {exc.start})") from None
        reader = csv.reader(text.splitlines())
        header = [h.strip() for h in next(reader, [])]
        for need in ("file", "time_utc"):
            if need not in header:
                raise SessionError(p, "row 1", f"expected the columns file, time_utc (optional camera, "
                                               f"exposure_s), got {header}")
        col = {h: i for i, h in enumerate(header)}
        log = cls(p)
        for n, row in enumerate(reader, start=2):
            if not any(c.strip() for c in row):
                continue
            cell = lambda name: row[col[name]].strip() if name in col and col[name] < len(row) else ""  # noqa: E731
            name, cam = Path(cell("file")).name, cell("camera")
            if not name:
                raise SessionError(p, f"row {n}", "column 'file': expected an image file name, the cell is empty")
            try:
                t_us = iso_to_us(cell("time_utc"))
            except ValueError as exc:
                raise SessionError(p, f"row {n}", f"column 'time_utc': {exc}, got {cell('time_utc')!r}") from None
            exp = None
            if cell("exposure_s"):
                try:
                    exp = float(cell("exposure_s"))
                    assert math.isfinite(exp) and 0 <= exp <= MAX_EXPOSURE_S
                except (ValueError, AssertionError):
                    raise SessionError(p, f"row {n}", "column 'exposure_s': expected a length in seconds in "
                                                      f"[0, {MAX_EXPOSURE_S:g}] (0: unknown), got "
                                                      f"{cell('exposure_s')!r}") from None
                exp = exp or None  # 0: unknown (frames.csv takes an exposure > 0 or none)
            key = (cam, name)
            if key in log.rows:
                raise SessionError(p, f"row {n}", f"a second row for {name}" + (f" of camera {cam}" if cam else "")
                                                  + f" (the first is {log.rows[key][2]})")
            log.rows[key] = (t_us, exp, f"row {n}")
        return log

    def time_of(self, camera: str, path: Path) -> tuple[int, float | None]:
        key = (camera, path.name) if (camera, path.name) in self.rows else ("", path.name)
        if key not in self.rows:
            raise SessionError(path, "", f"has no row in the CSV log {self.path} (expected one with file = "
                                         f"{path.name!r} and camera = {camera!r} or empty)")
        self.used.add(key)
        t_us, exp, _ = self.rows[key]
        return t_us, exp

    def unused(self) -> list[str]:
        return [f"{self.rows[k][2]} ({k[1]})" for k in sorted(self.rows, key=lambda k: self.rows[k][2])
                if k not in self.used]


# ============================================================================ headers


def _number(value) -> float | None:
    """A header value as a float: a number, or text holding one; None otherwise."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float)):
        return float(value) if math.isfinite(value) else None
    try:
        v = float(str(value).strip())
        return v if math.isfinite(v) else None
    except ValueError:
        return None


_SEXAGESIMAL = re.compile(r"([+-]?)\s*(\d+(?:\.\d*)?)(?:[\s:d°]+(\d+(?:\.\d*)?))?"
                          r"(?:[\s:m']+(\d+(?:\.\d*)?))?[s\"]?\s*([NSEW]?)", re.IGNORECASE)


def angle_deg(value) -> float | None:
    """An angle from a header: degrees as a number, or text ``±D M S`` / ``±D:M:S`` (with an optional
    N/S/E/W, S and W negative); None when it is neither; ValueError for minutes or seconds ≥ 60."""
    v = _number(value)
    if v is not None:
        return v
    m = _SEXAGESIMAL.fullmatch(str(value).strip())
    if m is None:
        return None
    if any(g is not None and float(g) >= 60 for g in (m[3], m[4])):
        raise ValueError("expected minutes and seconds below 60")
    deg = float(m[2]) + float(m[3] or 0) / 60 + float(m[4] or 0) / 3600
    return -deg if (m[1] == "-") != (m[5].upper() in ("S", "W")) else deg


@dataclass(frozen=True)
class SiteGuess:
    latitude_deg: float
    longitude_deg: float
    height_m: float | None
    source: str  # which keys
    height_note: str = ""  # what the height is (above sea level, not the ellipsoid …)


def header_number(path, hdr: dict, key: str, lo: float, hi: float, what: str, *, lo_open: bool = False,
                  hi_open: bool = False) -> float | None:
    """Header value ``key`` as a float in [lo, hi] (``lo_open``/``hi_open``: that end excluded); None when
    the header lacks it; SessionError naming the file and the key for text or a value outside."""
    if key not in hdr:
        return None
    v = _number(hdr[key])
    if v is None or (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        raise SessionError(path, "", f"{key} = {hdr[key]!r}: expected {what} in {'(' if lo_open else '['}{lo:g}, "
                                     f"{hi:g}{')' if hi_open else ']'}")
    return v


def _header_angle_deg(path, hdr: dict, key: str, lo: float, hi: float, what: str, hi_open: bool) -> float:
    try:
        v = angle_deg(hdr[key])
    except ValueError as exc:
        raise SessionError(path, "", f"{key} = {hdr[key]!r}: {exc} (±D M S)") from None
    if v is None or not lo <= v <= hi or (hi_open and v == hi):
        raise SessionError(path, "", f"{key} = {hdr[key]!r}: expected {what} in degrees in [{lo:g}, {hi:g}"
                                     f"{')' if hi_open else ']'} (a number, or ±D M S)")
    return v


def site_from_header(hdr: dict, path="header") -> SiteGuess | None:
    """The site in a FITS header: SITELAT/SITELONG[/SITEELEV], or OBSGEO-B/L[/H], or OBSGEO-X/Y/Z
    (all zero: none); SessionError naming ``path`` and the key for a value out of its range (latitude
    in [−90, 90]°, longitude in [−180, 360)°, height in [−500, 50000] m, minutes and seconds < 60)."""
    lat_of = lambda k: _header_angle_deg(path, hdr, k, -90.0, 90.0, "a latitude north", False)  # noqa: E731
    lon_of = lambda k: _header_angle_deg(path, hdr, k, -180.0, 360.0, "a longitude east", True)  # noqa: E731
    height_of = lambda k: header_number(path, hdr, k, *HEIGHT_RANGE_M, "a height in m")  # noqa: E731
    if "SITELAT" in hdr and "SITELONG" in hdr:
        lat, lon, h = lat_of("SITELAT"), lon_of("SITELONG"), height_of("SITEELEV")
        note = ("SITEELEV is usually above sea level; height_m is above the WGS84 ellipsoid — add the geoid "
                "height (EGM96) of the site") if h is not None else ""
        return SiteGuess(lat, lon, h, "SITELAT/SITELONG" + ("/SITEELEV" if h is not None else ""), note)
    if "OBSGEO-B" in hdr and "OBSGEO-L" in hdr:
        lat, lon, h = lat_of("OBSGEO-B"), lon_of("OBSGEO-L"), height_of("OBSGEO-H")
        return SiteGuess(lat, lon, h, "OBSGEO-B/L" + ("/H" if h is not None else ""))
    if all(k in hdr for k in ("OBSGEO-X", "OBSGEO-Y", "OBSGEO-Z")):
        xyz = [header_number(path, hdr, k, -1e8, 1e8, "geocentric metres") for k in ("OBSGEO-X", "OBSGEO-Y",
                                                                                     "OBSGEO-Z")]
        if not any(xyz):
            return None  # all zero: a placeholder, not a site
        elong, phi, h = erfa.gc2gd(1, np.array(xyz, dtype=float))  # 1 = WGS84
        if not HEIGHT_RANGE_M[0] <= float(h) <= HEIGHT_RANGE_M[1]:
            raise SessionError(path, "", f"OBSGEO-X/Y/Z = ({xyz[0]:g}, {xyz[1]:g}, {xyz[2]:g}) m: {float(h):.4g} m "
                                         f"above the WGS84 ellipsoid; expected a site on the ground (height in "
                                         f"[{HEIGHT_RANGE_M[0]:g}, {HEIGHT_RANGE_M[1]:g}] m)")
        return SiteGuess(math.degrees(phi), math.degrees(elong), float(h), "OBSGEO-X/Y/Z")
    return None


# the keys fgcal init reads from a FITS header (the primary one, then the image extension's)
FITS_KEYS = ("DATE-OBS", "DATE-BEG", "DATE-AVG", "DATE-MID", "DATE-END", "TIME-OBS", "UT", "UTC", "MJD-OBS",
             "MJD-AVG", "EXPTIME", "EXPOSURE", "XPIXSZ", "YPIXSZ", "PIXSIZE1", "PIXSIZE2", "XBINNING", "YBINNING",
             "FOCALLEN", "SITELAT", "SITELONG", "SITEELEV", "OBSGEO-B", "OBSGEO-L", "OBSGEO-H", "OBSGEO-X",
             "OBSGEO-Y", "OBSGEO-Z", "AMBTEMP", "PRESSURE", "HUMIDITY", "BITPIX", "TIMESYS")


def read_fits_header(path: Path) -> tuple[dict, dict, tuple[int, int, int]]:
    """(values, comments, (width_px, height_px, channels)) of a FITS image from its headers alone."""
    try:
        with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
            data = next((h for h in hdul if h.size > 0), None)
            if data is None:
                raise SessionError(path, "", "expected a FITS file with image data, found none")
            values, comments = {}, {}
            for h in (hdul[0].header, data.header):
                for k in FITS_KEYS:
                    if k in h:
                        values[k], comments[k] = h[k], str(h.comments[k])
            shape = tuple(int(n) for n in data.shape)
            values["BITPIX"] = data.header.get("BITPIX")
            values["BZERO"] = data.header.get("BZERO", 0)
    except SessionError:
        raise
    except Exception as exc:  # astropy raises many types for a damaged header
        raise SessionError(path, "", f"expected a readable FITS header: {' '.join(str(exc).split())}") from None
    if len(shape) < 2:
        raise SessionError(path, "", f"expected a FITS image of 2 axes, got shape {shape}")
    bitpix, bzero = values["BITPIX"], _number(values["BZERO"]) or 0
    if not (bitpix == 8 or (bitpix == 16)):
        raise SessionError(path, "", f"BITPIX = {bitpix}: the session format takes 8- or 16-bit mono frames "
                                     "(convert it, e.g. scaled to uint16)")
    if bitpix == 16 and bzero not in (0, 32768):
        raise SessionError(path, "", f"BITPIX = 16 with BZERO = {bzero}: expected an unsigned 16-bit frame "
                                     "(BZERO 32768) or a signed one without offset")
    return values, comments, (shape[-1], shape[-2], int(np.prod(shape[:-2], dtype=np.int64)))


_MID = re.compile(r"\b(mid|middle|cent(er|re)|average|avg)\b", re.IGNORECASE)
_END = re.compile(r"\bend\b", re.IGNORECASE)


def header_exposure_s(path, hdr: dict) -> float | None:
    """EXPTIME (else EXPOSURE) in s, in [0, 86400]; 0 is taken as unknown (None), as the session format
    wants an exposure > 0 or none; SessionError naming the file and the key otherwise."""
    key = "EXPTIME" if "EXPTIME" in hdr else "EXPOSURE"
    exp = header_number(path, hdr, key, 0.0, MAX_EXPOSURE_S, "an exposure in s")
    return exp if exp else None


def check_time_us(path, what: str, t_us: int) -> int:
    """``t_us`` if it lies in [1960, 2100) UTC, else SessionError naming ``path`` and where it came from."""
    if not T_MIN_US <= t_us < T_MAX_US:
        years = t_us / US_PER_S / 86400 / 365.25
        shown = us_to_iso(t_us) if abs(years) < 3000 else f"{years:+.3g} years from 1970"
        raise SessionError(path, "", f"{what}: {shown} is not a time fgcal can use; expected one between "
                                     f"{us_to_iso(T_MIN_US)} and {us_to_iso(T_MAX_US)} (UTC's leap-second table "
                                     "starts in 1960)")
    return t_us


_DATE_ONLY = re.compile(r"\d{4}-\d\d-\d\d")


def header_time_us(path: Path, hdr: dict, comments: dict) -> tuple[int, float | None, str]:
    """(mid-exposure t_us, exposure_s or None, how it was found) from a FITS header; SessionError
    naming the file and the key when it has no usable time (or one outside [1960, 2100))."""
    exp = header_exposure_s(path, hdr)
    zero = exp is None and _number(hdr.get("EXPTIME", hdr.get("EXPOSURE"))) == 0
    ts = str(hdr.get("TIMESYS", "UTC")).strip().upper()
    if ts not in ("UTC", "UT", ""):
        raise SessionError(path, "", f"TIMESYS = {ts!r}: expected UTC (times in TAI, TT or GPS are not converted)")

    def parse(key):
        text = str(hdr[key]).strip()
        if _DATE_ONLY.fullmatch(text):  # old style: the date here, the time in TIME-OBS / UT
            tk = next((k for k in ("TIME-OBS", "UT", "UTC") if k in hdr), None)
            if tk is None:
                raise SessionError(path, "", f"{key} = {text!r} holds a date only and TIME-OBS is missing")
            text = f"{text}T{str(hdr[tk]).strip()}"
        try:
            t_us = iso_to_us(text)
        except ValueError as exc:
            raise SessionError(path, "", f"{key} = {hdr[key]!r}: {exc}") from None
        return check_time_us(path, f"{key} = {hdr[key]!r}", t_us)

    def mjd(key):
        lo, hi = (_MJD_1970 + t / US_PER_S / 86400 for t in (T_MIN_US, T_MAX_US))
        v = header_number(path, hdr, key, lo, hi, "a modified Julian date (UTC, 1960 … 2100)", hi_open=True)
        return round((v - _MJD_1970) * 86400 * US_PER_S)

    for key in ("DATE-AVG", "DATE-MID"):
        if key in hdr:
            return parse(key), exp, f"{key} (mid-exposure)"
    if "MJD-AVG" in hdr:
        return mjd("MJD-AVG"), exp, "MJD-AVG (mid-exposure)"
    key = next((k for k in ("DATE-OBS", "DATE-BEG") if k in hdr), None)
    if key is None:
        if "MJD-OBS" in hdr:
            t0, key, comment = mjd("MJD-OBS"), "MJD-OBS", ""
        else:
            raise SessionError(path, "", "no time in its header (DATE-OBS, DATE-AVG or MJD-OBS); give "
                                         "--time-source filename:REGEX or csv:FILE")
    else:
        t0, comment = parse(key), comments.get(key, "")
    if _MID.search(comment):
        return t0, exp, f"{key} (its comment says mid-exposure)"
    half_us = 0 if exp is None else round(exp * US_PER_S / 2)
    if _END.search(comment) and key == "DATE-OBS":
        return t0 - half_us, exp, f"{key} − EXPTIME/2 (its comment says end of exposure)"
    if exp is None:
        why = "EXPTIME = 0, taken as unknown" if zero else "no EXPTIME"
        return t0, None, f"{key} (start of exposure; {why}, so not moved to mid-exposure)"
    return t0 + half_us, exp, f"{key} + EXPTIME/2 (start of exposure)"


# ============================================================================ scanning


@dataclass(frozen=True)
class ImageInfo:
    """One image of one camera, as scanned (nothing decoded)."""

    camera: str
    path: Path
    size_px: tuple[int, int]
    channels: int
    t_us: int
    exposure_s: float | None
    time_note: str
    header: dict  # the FITS_KEYS present (FITS only)


def _natural_key(path: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


def image_files(folder: Path, camera: str) -> list[Path]:
    """The FITS, TIFF and PNG files directly in ``folder`` (hidden files and subfolders skipped), in
    natural name order; SessionError when there are none."""
    if not folder.is_dir():
        raise SessionError(folder, "", f"--camera {camera}: expected a folder of images, "
                                       + ("it does not exist" if not folder.exists() else "it is not a folder"))
    files = sorted((p for p in folder.iterdir() if not p.name.startswith(".")
                    and p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()), key=_natural_key)
    if not files:
        raise SessionError(folder, "", f"--camera {camera}: no FITS, TIFF or PNG image in it "
                                       f"({', '.join(IMAGE_EXTENSIONS)})")
    return files


def scan_camera(camera: str, folder, source: TimeSource, log: CsvLog | None = None) -> list[ImageInfo]:
    """Every image of one camera folder with its size and time, in time order. Errors (one line,
    naming the file): unreadable headers, no time, mixed sizes, two images at one instant."""
    if not _CAMERA_ID.fullmatch(camera):
        raise SessionError("--camera", "", f"camera id {camera!r}: expected letters, digits, '_' and '-' only")
    folder = Path(folder)
    out = []
    for p in image_files(folder, camera):
        hdr, comments = {}, {}
        if p.suffix.lower() in (".fits", ".fit"):
            hdr, comments, (w, h, ch) = read_fits_header(p)
        else:
            w, h, ch = image_header(p)
        if source.kind == "header":
            if not hdr:
                raise SessionError(p, "", "a TIFF or PNG header holds no UTC time; give --time-source "
                                          "filename:REGEX (the time in the file names) or csv:FILE (a log)")
            t_us, exp, note = header_time_us(p, hdr, comments)
        elif source.kind == "filename":
            t_us, note = _name_time_us(p, source.regex), "file name"
            check_time_us(p, "the time in its name", t_us)
            exp = header_exposure_s(p, hdr)
        else:
            t_us, exp = log.time_of(camera, p)
            check_time_us(p, f"its time in the CSV log {log.path.name}", t_us)
            exp = exp if exp is not None else header_exposure_s(p, hdr)
            note = f"CSV log {log.path.name}"
        out.append(ImageInfo(camera, p, (int(w), int(h)), int(ch), int(t_us), exp, note, hdr))
    sizes = [i.size_px for i in out]
    common = max(set(sizes), key=sizes.count)
    for i in out:
        if i.size_px != common:
            first = next(j for j in out if j.size_px == common)
            raise SessionError(i.path, "", f"is {i.size_px[0]}×{i.size_px[1]} px, but {sizes.count(common)} other "
                                           f"images of camera {camera} (e.g. {first.path.name}) are {common[0]}×"
                                           f"{common[1]} px; one camera folder must hold images of one size")
    _check_clock(camera, out)
    by_time = sorted(out, key=lambda i: (i.t_us, _natural_key(i.path)))
    for a, b in zip(by_time, by_time[1:]):
        if a.t_us == b.t_us:
            raise SessionError(b.path, "", f"has the same time {us_to_iso(b.t_us)} ({b.time_note}) as {a.path.name} "
                                           f"of camera {camera}; every image of one camera needs its own instant")
    return by_time


def _check_clock(camera: str, images: list[ImageInfo]) -> None:
    """Warnings: a time that goes back in name order, or a gap far longer than the usual interval."""
    orders = [images, sorted(images, key=lambda i: i.path.name)]  # natural and plain name order
    steps = [np.flatnonzero(np.diff([i.t_us for i in o]) < 0) for o in orders]
    if len(steps[0]) and len(steps[1]):
        j = int(len(steps[1]) < len(steps[0]))
        images, back = orders[j], steps[j]
        t = np.array([i.t_us for i in images], dtype=np.int64)
        k = back[0] + 1
        _warn(f"{images[k].path}: its time {us_to_iso(t[k])} is {(t[k - 1] - t[k]) / US_PER_S:.3f} s before that "
              f"of {images[k - 1].path.name}, which comes before it by name (camera {camera}, {len(back)} such "
              "steps): a clock jump, or names out of time order? Frames are ordered by time")
    ts = np.sort([i.t_us for i in images])
    if len(ts) >= 4:
        dt = np.diff(ts)
        med = float(np.median(dt))
        big = np.flatnonzero((dt > 10 * med) & (dt > 600 * US_PER_S))
        if len(big):
            k = big[0] + 1
            name = next(i.path for i in images if i.t_us == ts[k])
            _warn(f"{name}: {dt[k - 1] / US_PER_S / 60:.1f} min after the image before it in time (camera {camera}; "
                  f"usual interval {med / US_PER_S:.3g} s): a clock jump, or a pause in the recording?")


# ============================================================================ grouping


@dataclass(frozen=True)
class FrameSet:
    """One synchronized frame set: its number, its time (the mean of its images'), one image per camera."""

    frame: int
    t_us: int
    images: dict  # camera → ImageInfo

    @property
    def spread_us(self) -> int:
        ts = [i.t_us for i in self.images.values()]
        return max(ts) - min(ts)

    @property
    def exposure_s(self) -> float | None:
        e = [i.exposure_s for i in self.images.values() if i.exposure_s is not None]
        return float(np.mean(e)) if e else None


def group_frames(per_camera: dict, tolerance_s: float) -> list[FrameSet]:
    """Group the cameras' images (each list in time order) into frame sets: all images in time order,
    a set opened by the earliest image not yet taken and joined by every later image of another camera
    within ``tolerance_s`` of it (one per camera). SessionError when two images of one camera are closer
    than twice the tolerance (the sets could not be told apart); warnings for a camera whose clock
    seems offset from the reference camera's (the first)."""
    tol_us = round(tolerance_s * US_PER_S)
    cams = list(per_camera)
    if len(cams) > 1:
        for cam, imgs in per_camera.items():
            for a, b in zip(imgs, imgs[1:]):
                if b.t_us - a.t_us <= 2 * tol_us:
                    raise SessionError(b.path, "", f"is {(b.t_us - a.t_us) / US_PER_S:.3f} s after {a.path.name} "
                                                   f"(camera {cam}), not more than twice the --sync-tolerance-s "
                                                   f"{tolerance_s:g} s: frame sets cannot be told apart — give a "
                                                   "smaller tolerance")
    events = sorted((i.t_us, cams.index(i.camera), i) for imgs in per_camera.values() for i in imgs)
    sets, current, t_open = [], {}, None
    for t_us, _, img in events:
        if current and (t_us - t_open > tol_us or img.camera in current):
            sets.append(current)
            current = {}
        if not current:
            t_open = t_us
        current[img.camera] = img
    if current:
        sets.append(current)
    frames = [FrameSet(n, round(np.mean([i.t_us for i in s.values()])),
                       dict(sorted(s.items(), key=lambda kv: cams.index(kv[0])))) for n, s in enumerate(sets)]
    _check_offsets(per_camera, frames, tolerance_s)
    for a, b in zip(frames, frames[1:]):  # the mean of a set could meet the next one's only with a huge jitter
        if b.t_us == a.t_us:
            raise SessionError(next(iter(b.images.values())).path, "", "two frame sets at one instant; give a "
                                                                       "smaller --sync-tolerance-s")
    return frames


def _check_offsets(per_camera: dict, frames: list[FrameSet], tolerance_s: float) -> None:
    cams = list(per_camera)
    if len(cams) < 2:
        return
    ref = np.array([i.t_us for i in per_camera[cams[0]]], dtype=np.int64)
    for cam in cams[1:]:
        t = np.array([i.t_us for i in per_camera[cam]], dtype=np.int64)
        paired = sum(1 for f in frames if cam in f.images and cams[0] in f.images)
        if paired >= len(t) / 2:
            continue
        k = np.clip(np.searchsorted(ref, t), 1, len(ref) - 1) if len(ref) > 1 else np.zeros(len(t), int)
        near = np.where(np.abs(t - ref[k - 1]) < np.abs(t - ref[k]), ref[k - 1], ref[k]) if len(ref) > 1 else ref[k]
        off_s = float(np.median(t - near)) / US_PER_S
        _warn(f"camera {cam} ({per_camera[cam][0].path.parent}): only {paired} of its {len(t)} images share a frame "
              f"with {cams[0]}; its clock seems {off_s:+.3f} s off {cams[0]}'s (median to the nearest image): set "
              f"the clocks, or give --sync-tolerance-s above {abs(off_s):.3g} s if that is the real spread")


def orphans(frames: list[FrameSet], cameras: list[str]) -> list[FrameSet]:
    """The frame sets that lack some camera's image (with more than one camera)."""
    return [f for f in frames if len(cameras) > 1 and len(f.images) < len(cameras)]
