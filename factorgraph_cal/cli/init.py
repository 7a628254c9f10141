"""``fgcal init``: a session from one's own recordings — camera folders of FITS, TIFF or PNG frames, their
times from the FITS headers, the file names or a CSV log, grouped into synchronized frame sets."""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

from factorgraph_cal.cli.common import EXIT_OK, _count, _say, printable
from factorgraph_cal.cli.info import cmd_info
from factorgraph_cal.io.atomic import refuse_input_overlap
from factorgraph_cal.io.importer import (
    HEIGHT_RANGE_M,
    US_PER_S,
    CsvLog,
    InitWarning,
    group_frames,
    orphans,
    parse_time_source,
    scan_camera,
    us_to_iso,
)
from factorgraph_cal.io.importer_write import plan_session, write_init_session
from factorgraph_cal.io.outputs import check_claimable
from factorgraph_cal.io.tables import SessionError

DEFAULT_TOLERANCE_S = 0.1
_MAX_LISTED = 20


# ============================================================================ options


def _camera(text: str) -> tuple[str, Path]:
    cid, sep, folder = text.partition("=")
    if not sep or not cid or not folder:
        raise argparse.ArgumentTypeError(f"expected ID=DIR (e.g. cam1=/data/night1/left), got {text!r}")
    return cid, Path(folder)


def _site(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, h = (float(v) for v in text.split(","))
        assert all(math.isfinite(v) for v in (lat, lon, h)) and -90 <= lat <= 90 and -180 <= lon <= 360
        assert HEIGHT_RANGE_M[0] <= h <= HEIGHT_RANGE_M[1]
    except (ValueError, AssertionError):
        raise argparse.ArgumentTypeError("expected LAT,LON,HEIGHT_M (degrees north in [-90, 90], east in "
                                         "[-180, 360], metres above the WGS84 ellipsoid in "
                                         f"[{HEIGHT_RANGE_M[0]:g}, {HEIGHT_RANGE_M[1]:g}]), got {text!r}") from None
    return lat, (lon if lon < 180.0 else lon - 360.0), h


def _per_camera_value(what: str, letter: str, lo: float, hi: float):
    def parse(text: str) -> tuple[str | None, float]:
        cid, sep, value = text.rpartition("=")
        try:
            v = float(value)
            assert math.isfinite(v) and lo < v <= hi
        except (ValueError, AssertionError):
            raise argparse.ArgumentTypeError(f"expected {what} in ({lo:g}, {hi:g}], or ID={letter} for one "
                                             f"camera, got {text!r}") from None
        return (cid if sep else None), v
    return parse


def _time_source(text: str):
    try:
        return parse_time_source(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _tolerance(text: str) -> float:
    try:
        v = float(text)
        assert math.isfinite(v) and 0 < v <= 3600
    except (ValueError, AssertionError):
        raise argparse.ArgumentTypeError(f"expected a time in s in (0, 3600], got {text!r}") from None
    return v


def add_init_parser(sub) -> argparse.ArgumentParser:
    """``fgcal init`` (cli/main.py registers it with this)."""
    p = sub.add_parser("init", help="make a session from folders of one's own frames",
                       description="Scan each camera's folder of FITS, TIFF or PNG frames, read their times (FITS "
                                   "DATE-OBS, + EXPTIME/2 at the start of exposure; or the file names; or a CSV "
                                   "log), group the cameras' images into synchronized frame sets, and write a new "
                                   "session (session.toml with every guessed value marked, frames.csv, "
                                   "images/<camera>/<frame>.<ext>). The source folders are never modified.")
    p.set_defaults(func=cmd_init)
    p.add_argument("output", type=Path, metavar="OUT", help="the new session directory (new, empty, or an "
                                                           "earlier fgcal session output)")
    p.add_argument("--camera", type=_camera, action="append", required=True, metavar="ID=DIR",
                   help="a camera id ([A-Za-z0-9_-]+) and its folder of frames; repeat for every camera, the "
                        "reference camera first")
    p.add_argument("--site", type=_site, metavar="LAT,LON,HEIGHT_M",
                   help="the site (degrees north, east; metres above the WGS84 ellipsoid); default: the FITS "
                        "headers' SITELAT/SITELONG/SITEELEV or OBSGEO-*")
    p.add_argument("--time-source", type=_time_source, default=parse_time_source("header"),
                   metavar="header|filename:REGEX|csv:FILE",
                   help="header: FITS DATE-AVG, else DATE-OBS (+ EXPTIME/2 unless its comment says mid-exposure; "
                        "default); filename:REGEX: named groups (?P<time>…) ISO-8601, or (?P<unix>…), or year, "
                        "month, day, hour, minute, second [, fraction], UTC; csv:FILE: columns file, time_utc "
                        "[, camera, exposure_s]")
    p.add_argument("--sync-tolerance-s", type=_tolerance, default=DEFAULT_TOLERANCE_S, metavar="S",
                   help=f"images of different cameras within S of a frame set's first image form one frame set "
                        f"(default {DEFAULT_TOLERANCE_S:g})")
    p.add_argument("--pixel-size-um", type=_per_camera_value("a pixel size in µm", "A", 0, 100), action="append",
                   default=[], metavar="[ID=]A", help="pixel pitch (binned), overriding XPIXSZ; ID=A for one camera")
    p.add_argument("--focal-length-mm", type=_per_camera_value("a focal length in mm", "F", 0, 100000),
                   action="append",
                   default=[], metavar="[ID=]F", help="nominal focal length, overriding FOCALLEN; ID=F for one camera")
    p.add_argument("--unpaired", choices=("keep", "drop"), default="keep",
                   help="frame sets lacking some camera's image: keep them (default; they serve the cameras they "
                        "have) or drop them")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--link", dest="copy", action="store_false", default=False,
                      help="images/<camera>/<frame>.<ext> as symbolic links to the absolute source paths (default)")
    mode.add_argument("--copy", dest="copy", action="store_true", help="copy the images instead")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    return p


# ============================================================================ the command


def _per_camera_option(pairs, cam_ids, option: str) -> dict:
    out = {}
    for cid, v in pairs:
        if cid is not None and cid not in cam_ids:
            raise SessionError(option, "", f"{cid}={v:g}: no camera {cid!r} (cameras: {', '.join(cam_ids)})")
        out[cid] = v
    return out


def cmd_init(args) -> int:
    """Scan the camera folders, group their images into frame sets, write the session, summarize it."""
    say = _say(args)
    cams = list(args.camera)
    ids = [c for c, _ in cams]
    for k, (cid, folder) in enumerate(cams):
        if cid in ids[:k]:
            raise SessionError("--camera", "", f"camera id {cid!r} is given twice")
        twin = next((c for c, f in cams[:k] if Path(f).resolve() == Path(folder).resolve()), None)
        if twin is not None:
            raise SessionError(folder, "", f"is the folder of both {twin} and {cid}; each camera needs its own")
    src = args.time_source
    refuse_input_overlap(args.output, [f for _, f in cams] + [src.csv_path], "new session")
    check_claimable(args.output, "session")  # refused now, before any scan
    pixel = _per_camera_option(args.pixel_size_um, ids, "--pixel-size-um")
    focal = _per_camera_option(args.focal_length_mm, ids, "--focal-length-mm")
    log = CsvLog.read(src.csv_path) if src.kind == "csv" else None

    per_camera = {}
    for cid, folder in cams:
        per_camera[cid] = scan_camera(cid, folder, src, log)
        say(f"{cid}: {_count(len(per_camera[cid]), 'image')} in {folder}")
    if log is not None and log.unused():
        left = log.unused()
        warnings.warn(f"{log.path}: {_count(len(left), 'row')} name no image of the cameras' folders "
                      f"({', '.join(left[:3])}{' …' if len(left) > 3 else ''})", InitWarning)
    frames = group_frames(per_camera, args.sync_tolerance_s)
    notes = sorted({i.time_note for imgs in per_camera.values() for i in imgs})
    name = Path(args.output).resolve().name
    plan = plan_session(name, per_camera, frames, site=args.site, pixel_size_um=pixel, focal_length_mm=focal,
                        unpaired=args.unpaired, time_note="; ".join(notes))
    header = ("written by fgcal init from " + ", ".join(f"{cid} = {Path(f).resolve()}" for cid, f in cams)
              + f"\ntimes from {src.describe()}; frame sets within {args.sync_tolerance_s:g} s"
              + "\nvalues marked GUESSED are guesses (loose priors the calibration tightens); "
                "measure them where you can, and look at those marked CHECK")
    session = write_init_session(args.output, plan, link=not args.copy, header=header, say=say)

    out = []
    n_images = sum(len(v) for v in per_camera.values())
    spread_ms = max((f.spread_us for f in frames), default=0) / 1000
    out.append(f"wrote {args.output}: {_count(len(plan.frames), 'frame set')} from {_count(n_images, 'image')} of "
               f"{_count(len(cams), 'camera')} ({'copied' if args.copy else 'linked'}); times from "
               f"{src.describe()}: {', '.join(notes)}")
    if len(cams) > 1:
        out.append(f"grouping: images within {args.sync_tolerance_s:g} s of a frame set's first one, one per camera; "
                   f"largest spread in a set {spread_ms:.1f} ms")
    lone = orphans(frames, ids)
    if lone:
        fate = "kept (each serves the cameras it has)" if args.unpaired == "keep" else "left out (--unpaired drop)"
        out.append(f"{_count(len(lone), 'frame set')} without an image of every camera, {fate}:")
        for f in lone[:_MAX_LISTED]:
            missing = [c for c in ids if c not in f.images]
            have = ", ".join(f"{c} {i.path.name}" for c, i in f.images.items())
            out.append(f"  {us_to_iso(f.t_us)}: {have}; no {', '.join(missing)} within "
                       f"{args.sync_tolerance_s:g} s")
        if len(lone) > _MAX_LISTED:
            out.append(f"  … and {len(lone) - _MAX_LISTED} more")
    for line in plan.found:
        out.append(f"found: {line}")
    print(printable("\n".join(out)))
    print()
    cmd_info(argparse.Namespace(session=args.output))
    print()
    print("still to check (see the comments in session.toml):")
    for c in plan.checks:
        print(printable(f"  - {c}"))
    span_s = (frames[-1].t_us - frames[0].t_us) / US_PER_S if frames else 0.0
    if len(session.frames) < 10 or span_s < 600:
        print(printable(f"  - {len(session.frames)} frame sets over {span_s / 60:.1f} min: a calibration wants "
                        "tens of frames over several positions (docs/own-data.md, recording a good night)"))
    return EXIT_OK
