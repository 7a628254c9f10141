"""Writing the session that ``fgcal init`` made of scanned recordings (:mod:`factorgraph_cal.io.importer`):
session.toml with every guessed value marked (a comment saying so and what to measure), loose priors
that the calibration tightens, frames.csv, and ``images/<camera>/<frame>.<ext>`` as copies or as
symbolic links to the absolute source paths; written through :class:`~factorgraph_cal.io.outputs.OutputDir`
and read back with :func:`~factorgraph_cal.io.session.read_session` before the commit.

The links are not part of the output's manifest (a manifest lists regular files only): they are named,
with their targets, in the session's hidden file ``.init-links.json``, which is in the manifest; a later
``fgcal init`` into the same output removes exactly those links that still point where they did.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath

import numpy as np
import tomlkit

from factorgraph_cal.io.atomic import OutputPathError, _inside, refuse_files_inside, safe_relpath
from factorgraph_cal.io.importer import (
    FrameSet,
    ImageInfo,
    SiteGuess,
    _number,
    header_number,
    site_from_header,
    us_to_iso,
)
from factorgraph_cal.io.model import SESSION_FORMAT, Camera, Frames, NominalOrientation, Session, Site, Weather
from factorgraph_cal.io.outputs import JOURNAL, OutputDir
from factorgraph_cal.io.session import read_session, write_session_files
from factorgraph_cal.io.tables import SessionError, SessionWarning

LINKS_FILE = ".init-links.json"
LINKS_FORMAT = "factorgraph-cal-init-links/1"
F_SIGMA_FRACTION = 0.03  # a lens's nominal focal length: a few per cent; the stars give it to ~1e-4
PP_SIGMA_FRACTION = 0.03  # of the larger sensor side: a principal point is rarely further off the centre
K_SIGMA = (0.5, 5.0)  # radial distortion [k1, k2]: loose
REF_NOMINAL_SIGMA_DEG = 1.0
OTHER_NOMINAL_SIGMA_DEG = 30.0  # an unknown design orientation: the stars find it (Wahba), the prior barely holds
SITE_AGREE_DEG = 0.01  # ≈ 1 km: images whose headers' sites differ more are named
AGREE_FRACTION = 0.01  # a camera's images whose headers' pixel size or focal length differ more are refused


def _warn(message: str) -> None:
    warnings.warn(message, SessionWarning, stacklevel=3)


@dataclass
class Plan:
    """The session to write, what each guessed value's comment says, and what the user must check."""

    session: Session
    comments: dict = field(default_factory=dict)  # ("site"|"weather"|camera id, key) → comment
    checks: list = field(default_factory=list)
    found: list = field(default_factory=list)  # what the headers gave, for the report
    frames: list = field(default_factory=list)  # FrameSet, as written
    left_out: list = field(default_factory=list)  # FrameSet dropped (--unpaired drop)


def _first(images: list[ImageInfo], keys) -> tuple[float | None, ImageInfo | None, str]:
    """The first image whose header has one of ``keys`` as a number: (value, image, key)."""
    for img in images:
        for k in keys:
            v = _number(img.header.get(k))
            if v is not None:
                return v, img, k
    return None, None, ""


def _agreed(cam_id: str, images: list[ImageInfo], keys, hi: float, noun: str, unit: str, option: str):
    """(value, image, key) of a camera's headers (the first of ``keys`` each has), every one checked to be
    in (0, hi] and all to agree within AGREE_FRACTION; SessionError naming the files and the values."""
    found = []
    for img in images:
        k = next((k for k in keys if k in img.header), None)
        if k is not None:
            found.append((header_number(img.path, img.header, k, 0.0, hi, f"a {noun} in {unit}", lo_open=True),
                          img, k))
    if not found:
        return None, None, ""
    v0, img0, k0 = found[0]
    odd = [(v, img, k) for v, img, k in found if abs(v - v0) > AGREE_FRACTION * v0]
    if odd:
        v1, img1, k1 = odd[0]
        raise SessionError(img1.path, "", f"{k1} = {v1:g} {unit}, but {k0} = {v0:g} {unit} in {img0.path.name} "
                                          f"(of camera {cam_id}'s {len(found)} images, {len(found) - len(odd)} at "
                                          f"{v0:g} {unit}, {len(odd)} at other values): one camera has one {noun} — "
                                          f"give {option} (the value to use)")
    return v0, img0, k0


def _plan_site(plan: Plan, all_images: list[ImageInfo], site_arg) -> Site:
    if site_arg is not None:
        lat, lon, h = site_arg
        plan.found.append(f"site {lat}, {lon}, {h} m from --site")
        plan.checks.append("height_m (--site) is above the WGS84 ellipsoid, not above sea level (add the geoid "
                           "height to an altitude above sea level)")
        return Site(float(lat), float(lon), float(h))
    guesses = [(img, g) for img in all_images if (g := site_from_header(img.header, img.path)) is not None]
    if not guesses:
        first = all_images[0].path
        raise SessionError(first.parent, "", "no site: the images' headers have no SITELAT/SITELONG or OBSGEO-* "
                                             "(and TIFF/PNG have none); give --site LAT,LON,HEIGHT_M (degrees "
                                             "north and east, metres above the WGS84 ellipsoid)")
    img0, g0 = guesses[0]
    for img, g in guesses[1:]:
        if (abs(g.latitude_deg - g0.latitude_deg) > SITE_AGREE_DEG or
                abs((g.longitude_deg - g0.longitude_deg + 180) % 360 - 180) > SITE_AGREE_DEG):
            _warn(f"{img.path}: its site ({g.latitude_deg:.4f}, {g.longitude_deg:.4f}) differs from "
                  f"{img0.path.name}'s ({g0.latitude_deg:.4f}, {g0.longitude_deg:.4f}) by more than "
                  f"{SITE_AGREE_DEG}°; the session uses the latter (one site per session)")
            break
    lon = g0.longitude_deg if -180.0 <= g0.longitude_deg < 180.0 else (g0.longitude_deg + 180.0) % 360.0 - 180.0
    src = f"{g0.source} of {img0.path.name}"
    plan.found.append(f"site from {src}")
    plan.comments["site", "latitude_deg"] = f"from {src}"
    plan.comments["site", "longitude_deg"] = f"from {src} (east positive)"
    if g0.height_m is None:
        height = 0.0
        plan.comments["site", "height_m"] = ("GUESSED: not in the headers — measure the height above the WGS84 "
                                             "ellipsoid (GNSS); 100 m off changes refraction by ~1 %")
        plan.checks.append("site height_m: guessed 0 m (no SITEELEV / OBSGEO-H in the headers)")
    else:
        height = float(g0.height_m)
        plan.comments["site", "height_m"] = f"from {src}" + (f" — CHECK: {g0.height_note}" if g0.height_note else "")
        if g0.height_note:
            plan.checks.append(f"site height_m: {g0.height_note}")
    plan.checks.append(f"the site ({g0.latitude_deg:.5f}°, {lon:.5f}°) from the headers is where the rig stood "
                       "(to ~0.01°, 1 km: refraction and the sky's motion between frames use it)")
    return Site(float(g0.latitude_deg), lon, height)


def _plan_weather(plan: Plan, all_images: list[ImageInfo]) -> Weather:
    def mean(key, lo, hi):
        v = [x for img in all_images if (x := _number(img.header.get(key))) is not None and lo <= x <= hi]
        return float(np.mean(v)) if v else None

    t_c, p_hpa, rh_pct = mean("AMBTEMP", -80, 60), mean("PRESSURE", 300, 1100), mean("HUMIDITY", 0, 100)
    w = Weather(p_hpa, t_c, None if rh_pct is None else rh_pct / 100.0, None)
    for key, v in (("pressure_hpa", p_hpa), ("temperature_c", t_c), ("relative_humidity", rh_pct)):
        if v is not None:
            plan.comments["weather", key] = "mean of the headers' " + {"pressure_hpa": "PRESSURE", "temperature_c":
                                                                        "AMBTEMP", "relative_humidity": "HUMIDITY"}[key]
    if p_hpa is None or t_c is None:
        plan.checks.append("weather: " + ("no" if all(v is None for v in vars(w).values()) else "incomplete")
                           + " [weather] (PRESSURE, AMBTEMP in the headers): the standard atmosphere at height_m is "
                             "used; a measured pressure and temperature make refraction right "
                             "(10 hPa or 3 °C ≈ 1 %)")
    return w


def _plan_camera(plan: Plan, cam_id: str, images: list[ImageInfo], reference: bool, pixel_size_um,
                 focal_length_mm) -> Camera:
    w, h = images[0].size_px
    c = lambda key, text: plan.comments.__setitem__((cam_id, key), text)  # noqa: E731
    if pixel_size_um is not None:
        a_um, a_src = float(pixel_size_um), "--pixel-size-um"
        hdr_a, img, key = _first(images, ("XPIXSZ", "PIXSIZE1"))
        if hdr_a is not None and abs(hdr_a - a_um) > 0.01 * a_um:
            _warn(f"{img.path}: {key} = {hdr_a:g} µm, but --pixel-size-um gives {a_um:g} µm for camera {cam_id} "
                  "(the option is used)")
    else:
        a_um, img, key = _agreed(cam_id, images, ("XPIXSZ", "PIXSIZE1"), 100.0, "pixel size", "µm",
                                 "--pixel-size-um")
        if a_um is None:
            raise SessionError(images[0].path, "", f"camera {cam_id}: no pixel size (XPIXSZ or PIXSIZE1) in the "
                                                   "headers; give --pixel-size-um (the sensor's pitch, times the "
                                                   "binning)")
        a_src = f"{key} of {img.path.name}"
        binning = _number(img.header.get("XBINNING"))
        if binning is not None and binning > 1:
            plan.checks.append(f"camera {cam_id}: XBINNING = {binning:g}; {key} is taken as the binned pixel size "
                               "(the MaxIm DL / ASCOM convention); if your software writes the unbinned size, "
                               "multiply it by the binning")
        ya, _, _ = _first(images, ("YPIXSZ", "PIXSIZE2"))
        if ya is not None and abs(ya - a_um) > 1e-3 * a_um:
            _warn(f"{img.path}: non-square pixels ({a_um:g} × {ya:g} µm); the camera model takes square ones "
                  f"({a_um:g} µm)")
    c("pixel_size_um", f"from {a_src}")
    if focal_length_mm is not None:
        f_mm, f_src = float(focal_length_mm), "--focal-length-mm"
    else:
        f_mm, img, key = _agreed(cam_id, images, ("FOCALLEN",), 100000.0, "focal length", "mm",
                                 "--focal-length-mm")
        if f_mm is None:
            raise SessionError(images[0].path, "", f"camera {cam_id}: no focal length (FOCALLEN) in the headers; "
                                                   "give --focal-length-mm (the lens's nominal value: the "
                                                   "calibration measures it)")
        f_src = f"FOCALLEN of {img.path.name}"
    f_sig = round(F_SIGMA_FRACTION * f_mm, 6)
    c("focal_length_mm", f"nominal, from {f_src}")
    c("focal_length_sigma_mm", f"GUESSED: {F_SIGMA_FRACTION:.0%} of the nominal value, loose; the calibration "
                               "measures F")
    pp = ((w - 1) / 2.0, (h - 1) / 2.0)
    pp_sig = round(PP_SIGMA_FRACTION * max(w, h), 3)
    c("principal_point_px", "GUESSED: the sensor's centre")
    c("principal_point_sigma_px", f"GUESSED: {PP_SIGMA_FRACTION:.0%} of the larger side, loose")
    c("radial_distortion", "GUESSED: none; the calibration estimates k1, k2")
    c("radial_distortion_sigma", "GUESSED: loose")
    if reference:
        c("ypr_deg", "the reference camera: VF is its own frame")
        sigma = REF_NOMINAL_SIGMA_DEG
    else:
        sigma = OTHER_NOMINAL_SIGMA_DEG
        c("ypr_deg", "GUESSED: the design orientation in the reference camera's frame is unknown — put the "
                     "drawing's [heading, pitch, roll] here")
        c("nominal_sigma_deg", f"GUESSED: {sigma:g}° (unknown design orientation); with the drawing's value, "
                               "its tolerance")
        plan.checks.append(f"camera {cam_id}: nominal orientation ypr_deg = [0, 0, 0] ± {sigma:g}° guessed; the "
                           "stars determine it, but the design value (and its tolerance) lets fgcal detect predict "
                           "this camera from the reference camera and names swapped labels")
    plan.found.append(f"camera {cam_id}: {len(images)} images {w}×{h} px, pixel {a_um:g} µm ({a_src}), "
                      f"F {f_mm:g} mm ({f_src})")
    return Camera(id=cam_id, width_px=int(w), height_px=int(h), pixel_size_um=float(a_um),
                  focal_length_mm=float(f_mm), focal_length_sigma_mm=float(f_sig), principal_point_px=pp,
                  principal_point_sigma_px=(pp_sig, pp_sig), radial_distortion=(0.0, 0.0),
                  radial_distortion_sigma=K_SIGMA, nominal=NominalOrientation("ypr_deg", (0.0, 0.0, 0.0)),
                  nominal_sigma_deg=float(sigma))


def plan_session(name: str, per_camera: dict, frames: list[FrameSet], *, site=None, pixel_size_um=None,
                 focal_length_mm=None, unpaired: str = "keep", time_note: str = "") -> Plan:
    """The session of the scanned cameras (``per_camera``: id → images in time order) and their frame
    sets. ``pixel_size_um``, ``focal_length_mm``: id → value (None: all cameras) overriding the headers;
    ``unpaired``: 'keep' or 'drop' the frame sets that lack a camera."""
    pixel_size_um, focal_length_mm = pixel_size_um or {}, focal_length_mm or {}
    all_images = [i for imgs in per_camera.values() for i in imgs]
    plan = Plan(session=None)  # type: ignore[arg-type]
    site_ = _plan_site(plan, all_images, site)
    weather = _plan_weather(plan, all_images)
    cams = [_plan_camera(plan, cid, imgs, k == 0, pixel_size_um.get(cid, pixel_size_um.get(None)),
                         focal_length_mm.get(cid, focal_length_mm.get(None)))
            for k, (cid, imgs) in enumerate(per_camera.items())]
    n_cams = len(cams)
    kept = [f for f in frames if unpaired == "keep" or len(f.images) == n_cams]
    plan.left_out = [f for f in frames if f not in kept]
    if not kept:
        raise SessionError(all_images[0].path.parent, "", "no frame set has an image of every camera (with "
                                                          "--unpaired drop, nothing is left); check the clocks and "
                                                          "--sync-tolerance-s")
    plan.frames = [replace(f, frame=n) for n, f in enumerate(kept)]
    exposures = [f.exposure_s for f in plan.frames]
    frames_tab = Frames(np.arange(len(kept), dtype=np.int64), tuple(us_to_iso(f.t_us) for f in plan.frames),
                        None if all(e is None for e in exposures)
                        else np.array([np.nan if e is None else e for e in exposures]))
    images = {(cid, f.frame): img.path for f in plan.frames for cid, img in f.images.items()}
    plan.session = Session(name=name, site=site_, cameras=cams, frames=frames_tab, weather=weather, images=images)
    if "file name" in time_note or "CSV" in time_note:
        plan.checks.append("times: those of the file names / the CSV log are taken as UTC at mid-exposure; if "
                           "they mark the start, they are half an exposure early (at 15″/s of sky motion, 0.1 s "
                           "is 1.5″: absorbed by each frame's attitude, but not across cameras of one set)")
    if "not moved to mid-exposure" in time_note:
        plan.checks.append("times: DATE-OBS is the exposure start and no EXPTIME (or EXPTIME = 0) was found, so "
                           "the frame times are not moved to mid-exposure (half an exposure early)")
    plan.checks.append("frames.csv has no position column: add the calibration position p of each frame "
                       "(the mount static within one) if you recorded it")
    return plan


# ============================================================================ session.toml with comments


def _clean(text: str) -> str:
    """One line of comment text: whitespace runs as one space, other control characters escaped."""
    return "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in " ".join(str(text).split()))


def _comment(item, text: str | None) -> None:
    if text:
        item.comment(_clean(text))


def session_toml(plan: Plan, header: str) -> str:
    """session.toml of ``plan.session`` in the format, each value followed by its comment."""
    s, com = plan.session, plan.comments
    doc = tomlkit.document()
    for line in header.splitlines():
        doc.add(tomlkit.comment(_clean(line)))
    doc.add("format", SESSION_FORMAT)
    doc.add("name", s.name)
    site = tomlkit.table()
    for key in ("latitude_deg", "longitude_deg", "height_m"):
        site.add(key, float(getattr(s.site, key)))
        _comment(site[key], com.get(("site", key)))
    doc.add("site", site)
    weather = {k: float(v) for k, v in vars(s.weather).items() if v is not None}
    if weather:
        wt = tomlkit.table()
        for key, v in weather.items():
            wt.add(key, v)
            _comment(wt[key], com.get(("weather", key)))
        doc.add("weather", wt)
    else:
        doc.add(tomlkit.nl())
        doc.add(tomlkit.comment("[weather] not given: the standard atmosphere at height_m is used; measured values "
                                "make refraction right:"))
        doc.add(tomlkit.comment("[weather]  pressure_hpa = …, temperature_c = …, relative_humidity = … (0..1), "
                                "wavelength_um = …"))
    aot = tomlkit.aot()
    for c in s.cameras:
        t = tomlkit.table()
        values = {"id": c.id, "width_px": c.width_px, "height_px": c.height_px, "pixel_size_um": c.pixel_size_um,
                  "focal_length_mm": c.focal_length_mm, "focal_length_sigma_mm": c.focal_length_sigma_mm,
                  "principal_point_px": [float(v) for v in c.principal_point_px],
                  "principal_point_sigma_px": [float(v) for v in c.principal_point_sigma_px],
                  "radial_distortion": [float(v) for v in c.radial_distortion],
                  "radial_distortion_sigma": [float(v) for v in c.radial_distortion_sigma],
                  "ypr_deg": [float(v) for v in c.nominal.values], "nominal_sigma_deg": c.nominal_sigma_deg}
        for key, v in values.items():
            t.add(key, v)
            _comment(t[key], com.get((c.id, key)) or ("measured from the images' headers" if key in
                                                         ("width_px", "height_px") else None))
        aot.append(t)
    doc.add("camera", aot)
    return tomlkit.dumps(doc)


# ============================================================================ writing


def _previous_links(od: OutputDir) -> dict:
    """The links an earlier ``fgcal init`` made in this output (its record, if the manifest vouches for it)."""
    if LINKS_FILE not in od.previous:
        return {}
    try:
        rec = json.loads((od.path / LINKS_FILE).read_text("utf-8"))
        assert rec.get("format") == LINKS_FORMAT and isinstance(rec.get("links"), dict)
        return {str(safe_relpath(r)): str(t) for r, t in rec["links"].items()}
    except (OSError, ValueError, AssertionError, OutputPathError):
        raise OutputPathError(f"{od.path / LINKS_FILE}: damaged record of fgcal init's links; remove the output "
                              "yourself, or choose another") from None


def _is_our_link(root: Path, rel: str, target: str) -> bool:
    p = _inside(root, PurePosixPath(rel), make_parents=False)
    return os.path.islink(p) and os.readlink(p) == target


def _remove_links(root: Path, links: dict, removed: list | None = None) -> list[str]:
    """Remove the links of ``links`` (rel → target) that still point at their target; never follow one.
    Returns the names removed (appended to ``removed`` as it goes)."""
    removed = [] if removed is None else removed
    for rel, target in links.items():
        p = _inside(root, PurePosixPath(rel), make_parents=False)
        if _is_our_link(root, rel, target):
            os.unlink(p)
            removed.append(rel)
            d = p.parent
            while d != root and d.is_dir() and not d.is_symlink() and not os.listdir(d):
                os.rmdir(d)
                d = d.parent
    return removed


def _make_links(root: Path, links: dict) -> None:
    for rel, target in links.items():
        os.symlink(target, _inside(root, PurePosixPath(rel), make_parents=True))


def _image_rel(cam: str, frame: int, src: Path) -> str:
    return str(safe_relpath(f"images/{cam}/{int(frame):06d}{src.suffix.lower()}", "image"))


def write_init_session(out, plan: Plan, *, link: bool = True, header: str = "", say=None) -> Session:
    """Write the planned session into ``out`` (an OutputDir of kind 'session'), images linked (absolute
    targets) or copied; the staged session is read back with read_session before the commit (any warning
    is an error there: the written session must be clean). Returns the session read from ``out``."""
    s = plan.session
    refuse_files_inside(out, sorted(s.images.values()), "session")
    links = {_image_rel(c, f, p): os.path.abspath(p) for (c, f), p in sorted(s.images.items())}
    with OutputDir(out, "session", say=say) as od:
        write_session_files(replace(s, images={}) if link else s, od)
        staged = od.file("session.toml")
        staged.unlink()
        od.write("session.toml", session_toml(plan, header))
        if link:
            od.write(LINKS_FILE, json.dumps({"format": LINKS_FORMAT, "links": links}, indent=1) + "\n")
            _make_links(od.stage, links)  # for the read-back only: a commit takes regular files
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", SessionWarning)
                back = read_session(od.stage)
        except (SessionError, SessionWarning) as exc:
            raise SessionError(Path(out) / "session.toml", "", "the session fgcal init made does not read back: "
                               + str(exc).replace(str(od.stage), str(out))) from None
        finally:
            if link:
                _remove_links(od.stage, links)
        if back.site != s.site or back.cameras != s.cameras or back.frames.time_utc != s.frames.time_utc:
            raise SessionError(Path(out) / "session.toml", "", "the session read back differs from the one planned "
                                                               "(a bug of fgcal init)")
        # everything is decided before anything is removed: a refusal leaves the earlier session whole
        old = _previous_links(od)
        ours = {rel for rel, target in old.items() if _is_our_link(od.path, rel, target)}
        for rel in links if link else ():
            p = _inside(od.path, PurePosixPath(rel), make_parents=False)
            if os.path.lexists(p) and rel not in od.previous and rel not in ours:
                raise OutputPathError(f"{p}: exists and was not written by fgcal into this output; refusing to "
                                      "overwrite it (move it away)")
        od.check_commit(ours)
        removed: list = []
        try:
            _remove_links(od.path, old, removed)
            od.commit()
        except BaseException:
            if not os.path.lexists(od.path / JOURNAL):  # refused before the commit was decided: links back
                _make_links(od.path, {r: old[r] for r in removed
                                      if not os.path.lexists(_inside(od.path, PurePosixPath(r), make_parents=False))})
            raise
        if link:
            _make_links(od.path, links)
        od.kept = [k for k in od.kept if not (link and k == "images/")]
        if od.kept and say:
            say(f"{od.path}: kept what is not this output's ({', '.join(od.kept[:5])}"
                f"{' …' if len(od.kept) > 5 else ''})")
    return read_session(out)


__all__ = ["Plan", "plan_session", "session_toml", "write_init_session", "SiteGuess", "LINKS_FILE"]
