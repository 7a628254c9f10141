"""``fgcal init``: sessions from one's own folders of frames — FITS headers, times in file names, a CSV
log, two cameras with jittered clocks grouped into frame sets, the errors, links and copies, and the real
ESA frames from FITS copies with headers to a calibration."""

from __future__ import annotations

import json
import os
import tomllib

import numpy as np
import pytest
from astropy.io import fits

import helpers
from factorgraph_cal.cli.main import main
from factorgraph_cal.io.importer import angle_deg, iso_to_us, parse_time_source, us_to_iso
from factorgraph_cal.io.session import read_session

ESA = helpers.SHARED / "data" / "real-sky" / "esa-tetra3"


def _fits(path, header: dict, shape=(48, 64), value=100):
    path.parent.mkdir(parents=True, exist_ok=True)
    h = fits.Header()
    for k, v in header.items():
        h[k] = v
    fits.PrimaryHDU(np.full(shape, value, dtype=np.uint16), header=h).writeto(path)


def _png(path, shape=(48, 64)):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full(shape, 100, dtype=np.uint16))


SITE = {"SITELAT": "+52 04 48", "SITELONG": "4 22 12", "SITEELEV": 5.0}
OPTICS = {"XPIXSZ": 6.9, "YPIXSZ": 6.9, "FOCALLEN": 35.0}


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    errors = [e for e in err if e.startswith("fgcal: error:")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err), err
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


def test_time_helpers():
    assert us_to_iso(iso_to_us("2019-07-29T20:47:26.25")) == "2019-07-29T20:47:26.25Z"
    assert us_to_iso(iso_to_us("2019-07-29T22:47:26+02:00")) == "2019-07-29T20:47:26Z"
    assert angle_deg("-52 30 00") == -52.5 and angle_deg("52:30:00 S") == -52.5 and angle_deg(4.37) == 4.37
    assert angle_deg("4d22m12s") == pytest.approx(4.37)
    with pytest.raises(ValueError, match="named groups"):
        parse_time_source("filename:(\\d+)")
    with pytest.raises(ValueError, match="header, filename:REGEX or csv:FILE"):
        parse_time_source("exif")


def test_fits_headers_make_a_session_with_the_guesses_marked(tmp_path, capsys):
    src = tmp_path / "night"
    for k in range(4):  # DATE-OBS at the start of a 2 s exposure: the frame time is 1 s later
        _fits(src / f"img_{k:03d}.fits", {"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}.000", "EXPTIME": 2.0,
                                          **SITE, **OPTICS, "AMBTEMP": 4.0, "PRESSURE": 995.0})
    before = helpers.tree(src)
    out = tmp_path / "S"
    assert main(["init", str(out), "--camera", f"cam1={src}", "--copy"]) == 0
    stdout = capsys.readouterr().out
    assert "4 frame sets from 4 images" in stdout and "DATE-OBS + EXPTIME/2 (start of exposure)" in stdout
    assert "session     S" in stdout and "still to check" in stdout and "SITEELEV is usually above sea level" in stdout
    s = read_session(out)
    assert s.frames.time_utc == tuple(f"2023-10-03T20:15:{10 * k + 1:02d}Z" for k in range(4))
    assert list(s.frames.exposure_s) == [2.0] * 4
    assert s.site.latitude_deg == pytest.approx(52.08) and s.site.longitude_deg == pytest.approx(4.37)
    assert s.site.height_m == 5.0 and s.weather.pressure_hpa == 995.0 and s.weather.temperature_c == 4.0
    c = s.cameras[0]
    assert (c.width_px, c.height_px, c.pixel_size_um, c.focal_length_mm) == (64, 48, 6.9, 35.0)
    assert c.principal_point_px == (31.5, 23.5) and c.focal_length_sigma_mm == pytest.approx(1.05)
    text = (out / "session.toml").read_text()
    assert "principal_point_px = [31.5, 23.5] # GUESSED" in text and "# GUESSED: 3% of the nominal value" in text
    assert tomllib.loads(text)["camera"][0]["id"] == "cam1"
    for k in range(4):  # copies, named canonically, the bytes of the source
        p = out / "images" / "cam1" / f"{k:06d}.fits"
        assert not p.is_symlink() and p.read_bytes() == (src / f"img_{k:03d}.fits").read_bytes()
    assert helpers.tree(src) == before


def test_header_time_conventions_and_obsgeo(tmp_path, capsys):
    src = tmp_path / "n"
    x, y, z = 3924687.7, 299773.2, 5001900.0  # geocentric, near Noordwijk
    geo = {"OBSGEO-X": x, "OBSGEO-Y": y, "OBSGEO-Z": z, **OPTICS}
    _fits(src / "a.fits", {"DATE-AVG": "2023-10-03T20:15:00.5", "EXPTIME": 1.0, **geo})  # mid-exposure
    _fits(src / "b.fits", {"DATE-OBS": ("2023-10-03T20:15:10.5", "UTC mid-exposure"), "EXPTIME": 1.0, **geo})
    _fits(src / "c.fits", {"DATE-OBS": "2023-10-03", "TIME-OBS": "20:15:20", "EXPTIME": 1.0, **geo})  # old style
    assert main(["init", str(tmp_path / "S"), "--camera", f"c1={src}"]) == 0
    s = read_session(tmp_path / "S")
    assert s.frames.time_utc == ("2023-10-03T20:15:00.5Z", "2023-10-03T20:15:10.5Z", "2023-10-03T20:15:20.5Z")
    assert s.site.latitude_deg == pytest.approx(51.97, abs=0.05)
    assert s.site.longitude_deg == pytest.approx(4.37, abs=0.01)
    for k, name in enumerate("abc"):  # links by default, to the absolute source path
        link = tmp_path / "S" / "images" / "c1" / f"{k:06d}.fits"
        assert link.is_symlink() and os.readlink(link) == str((src / f"{name}.fits").absolute())


def test_file_name_times_tiff_png_need_site_and_optics(tmp_path, capsys):
    src = tmp_path / "pngs"
    for k in range(3):
        _png(src / f"shot_20191003T2015{10 + 10 * k:02d}.250.png")
    before = helpers.tree(src)
    out = tmp_path / "S"
    rx = r"filename:_(?P<time>\d{8}T\d{6}\.\d+)"
    assert main(["init", str(out), "--camera", f"cam1={src}"]) == 2  # a PNG has no time in its header
    _one_line_error(capsys, "shot_20191003T201510.250.png", "--time-source")
    assert main(["init", str(out), "--camera", f"cam1={src}", "--time-source", rx]) == 2
    _one_line_error(capsys, "no site", "--site")
    assert main(["init", str(out), "--camera", f"cam1={src}", "--time-source", rx, "--site", "52.08,4.37,47"]) == 2
    _one_line_error(capsys, "no pixel size", "--pixel-size-um")
    assert main(["init", str(out), "--camera", f"cam1={src}", "--time-source", rx, "--site", "52.08,4.37,47",
                 "--pixel-size-um", "6.9", "--focal-length-mm", "cam1=50"]) == 0
    assert "mid-exposure" in capsys.readouterr().out
    s = read_session(out)
    assert s.frames.time_utc == ("2019-10-03T20:15:10.25Z", "2019-10-03T20:15:20.25Z", "2019-10-03T20:15:30.25Z")
    assert s.cameras[0].focal_length_mm == 50.0 and s.site.height_m == 47.0
    assert sorted(p.name for p in (out / "images" / "cam1").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    # groups year … second in a name
    out2 = tmp_path / "S2"
    rx2 = (r"filename:(?P<year>\d{4})(?P<month>\d\d)(?P<day>\d\d)T(?P<hour>\d\d)(?P<minute>\d\d)(?P<second>\d\d)"
           r"\.(?P<fraction>\d+)")
    assert main(["init", str(out2), "--camera", f"cam1={src}", "--time-source", rx2, "--site", "52.08,4.37,47",
                 "--pixel-size-um", "6.9", "--focal-length-mm", "50", "--quiet"]) == 0
    assert read_session(out2).frames.time_utc == s.frames.time_utc
    assert helpers.tree(src) == before


def test_csv_log_of_frame_times(tmp_path, capsys):
    a, b = tmp_path / "left", tmp_path / "right"
    for k in range(3):
        _fits(a / f"f{k}.fits", OPTICS)
        _fits(b / f"f{k}.fits", OPTICS)
    log = tmp_path / "log.csv"
    rows = [f"{cam},f{k}.fits,2023-10-03T20:15:{10 * k:02d}.{j}Z,0.5" for k in range(3)
            for cam, j in (("L", "00"), ("R", "03"))]
    log.write_text("camera,file,time_utc,exposure_s\n" + "\n".join(rows) + "\nR,gone.fits,2023-10-03T21:00:00Z,0.5\n")
    out = tmp_path / "S"
    args = ["init", str(out), "--camera", f"L={a}", "--camera", f"R={b}", "--time-source", f"csv:{log}",
            "--site", "52.08,4.37,47"]
    assert main(args) == 0
    cap = capsys.readouterr()
    assert "1 row name no image" in cap.err and "gone.fits" in cap.err
    s = read_session(out)
    assert s.frames.time_utc == tuple(f"2023-10-03T20:15:{10 * k:02d}.015Z" for k in range(3))
    assert {k for k in s.images} == {(c, k) for c in "LR" for k in range(3)}
    # a row missing: one line naming the file
    log.write_text("camera,file,time_utc\nL,f0.fits,2023-10-03T20:15:00Z\n")
    assert main(args + ["--copy"]) == 2
    _one_line_error(capsys, "f1.fits", "no row in the CSV log")
    log.write_text("camera,file,time_utc\nL,f0.fits,yesterday\n")
    assert main(args) == 2
    _one_line_error(capsys, "log.csv row 2", "time_utc")


def _jittered_cameras(tmp_path, drop=("cam2", 3)):
    """Two simulated cameras' rendered FITS frames, written as a recorder would: each camera in its own
    folder under its own names, DATE-OBS at the exposure start with ±20 ms of clock jitter, EXPTIME; one
    image missing. Returns the session, the folders and the true times."""
    cfg = tmp_path / "five.toml"
    cfg.write_text("[[position]]\nheading_deg = 30.0\ntilt_deg = 20.0\nduration_s = 40.0\n")
    sim = tmp_path / "sim"
    assert main(["simulate", str(sim), "--preset", "images", "--images", "--config", str(cfg), "--seed", "3",
                 "--quiet"]) == 0
    s = read_session(sim)
    rng = np.random.default_rng(7)
    folders = {"cam1": tmp_path / "rec" / "left", "cam2": tmp_path / "rec" / "right"}
    for f, t in zip(s.frames.frame, s.frames.time_utc):
        for cid, folder in folders.items():
            if (cid, int(f)) == drop:
                continue
            data = fits.getdata(s.images[cid, int(f)])
            start_us = iso_to_us(t) - 100_000 + int(rng.uniform(-20_000, 20_000))
            _fits(folder / f"{cid[-1]}-{int(f) + 1:04d}.fits",
                  {"DATE-OBS": us_to_iso(start_us)[:-1], "EXPTIME": 0.2, **OPTICS, "FOCALLEN": 20.0,
                   "SITELAT": 52.08, "SITELONG": 4.37, "SITEELEV": 5.0}, value=0)
            with fits.open(folder / f"{cid[-1]}-{int(f) + 1:04d}.fits", mode="update") as h:
                h[0].data = data
    return s, folders


def test_two_cameras_with_jittered_clocks_grouped_and_the_orphan_reported(tmp_path, capsys):
    truth, folders = _jittered_cameras(tmp_path)
    out = tmp_path / "S"
    capsys.readouterr()
    assert main(["init", str(out), "--camera", f"cam1={folders['cam1']}", "--camera", f"cam2={folders['cam2']}"]) == 0
    stdout = capsys.readouterr().out
    assert "5 frame sets from 9 images of 2 cameras" in stdout
    assert "1 frame set without an image of every camera, kept" in stdout
    assert "cam1 1-0004.fits; no cam2 within 0.1 s" in stdout
    s = read_session(out)
    assert len(s.frames) == 5
    err_s = [(iso_to_us(a) - iso_to_us(b)) / 1e6 for a, b in zip(s.frames.time_utc, truth.frames.time_utc)]
    assert np.max(np.abs(err_s)) <= 0.020  # the mean of the cameras' jittered mid-exposure times
    for k in range(5):  # every frame set holds the right images, byte for byte the simulator's
        for cid in ("cam1", "cam2"):
            if (cid, k) == ("cam2", 3):
                assert (cid, k) not in s.images
                continue
            assert np.array_equal(fits.getdata(s.images[cid, k]), fits.getdata(truth.images[cid, k]))
    assert [c.id for c in s.cameras] == ["cam1", "cam2"] and s.cameras[1].nominal_sigma_deg == 30.0
    assert "camera cam2: nominal orientation ypr_deg = [0, 0, 0]" in stdout
    # dropped instead
    assert main(["init", str(tmp_path / "S2"), "--camera", f"cam1={folders['cam1']}", "--camera",
                 f"cam2={folders['cam2']}", "--unpaired", "drop", "--quiet"]) == 0
    assert "left out (--unpaired drop)" in capsys.readouterr().out
    assert len(read_session(tmp_path / "S2").frames) == 4
    # a tolerance wider than half the frame interval cannot tell the sets apart: one line
    assert main(["init", str(tmp_path / "S3"), "--camera", f"cam1={folders['cam1']}", "--camera",
                 f"cam2={folders['cam2']}", "--sync-tolerance-s", "6"]) == 2
    _one_line_error(capsys, "--sync-tolerance-s", "cannot be told apart")


def test_a_camera_whose_clock_is_offset_is_named(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for k in range(4):
        _fits(a / f"{k}.fits", {"DATE-AVG": f"2023-10-03T20:15:{10 * k:02d}", **OPTICS, **SITE})
        _fits(b / f"{k}.fits", {"DATE-AVG": f"2023-10-03T20:15:{10 * k + 2:02d}", **OPTICS, **SITE})
    assert main(["init", str(tmp_path / "S"), "--camera", f"a={a}", "--camera", f"b={b}"]) == 0
    cap = capsys.readouterr()
    assert "camera b" in cap.err and "+2.000 s off a's" in cap.err
    assert "8 frame sets" in cap.out


def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys):
    good = {"DATE-OBS": "2023-10-03T20:15:00", **OPTICS, **SITE}
    # mixed sizes
    d = tmp_path / "mixed"
    _fits(d / "a.fits", good)
    _fits(d / "b.fits", {**good, "DATE-OBS": "2023-10-03T20:15:10"})
    _fits(d / "c.fits", {**good, "DATE-OBS": "2023-10-03T20:15:20"}, shape=(40, 64))
    assert main(["init", str(tmp_path / "o1"), "--camera", f"cam1={d}"]) == 2
    _one_line_error(capsys, "c.fits", "64×40 px", "one size")
    # no time in the header
    d = tmp_path / "notime"
    _fits(d / "a.fits", {**OPTICS, **SITE})
    assert main(["init", str(tmp_path / "o2"), "--camera", f"cam1={d}"]) == 2
    _one_line_error(capsys, "a.fits", "no time in its header")
    # an unreadable header
    d = tmp_path / "broken"
    d.mkdir()
    (d / "a.fits").write_bytes(b"SIMPLE  = garbage" + b"\0" * 100)
    assert main(["init", str(tmp_path / "o3"), "--camera", f"cam1={d}"]) == 2
    _one_line_error(capsys, "a.fits", "FITS")
    # two images at one instant
    d = tmp_path / "same"
    _fits(d / "a.fits", good)
    _fits(d / "b.fits", good)
    assert main(["init", str(tmp_path / "o4"), "--camera", f"cam1={d}"]) == 2
    _one_line_error(capsys, "b.fits", "same time", "a.fits")
    # a float FITS
    d = tmp_path / "float"
    d.mkdir()
    fits.PrimaryHDU(np.zeros((8, 8), np.float32), header=fits.Header(good.items())).writeto(d / "a.fits")
    assert main(["init", str(tmp_path / "o5"), "--camera", f"cam1={d}"]) == 2
    _one_line_error(capsys, "a.fits", "BITPIX = -32")
    # an empty folder, a missing one, a bad id
    (tmp_path / "empty").mkdir()
    assert main(["init", str(tmp_path / "o6"), "--camera", f"cam1={tmp_path / 'empty'}"]) == 2
    _one_line_error(capsys, "empty", "no FITS, TIFF or PNG")
    assert main(["init", str(tmp_path / "o7"), "--camera", f"cam1={tmp_path / 'nowhere'}"]) == 2
    _one_line_error(capsys, "nowhere", "does not exist")
    assert main(["init", str(tmp_path / "o8"), "--camera", f"cam/1={tmp_path / 'same'}"]) == 2
    _one_line_error(capsys, "cam/1")
    # a clock jump: a warning naming the file
    d = tmp_path / "jump"
    for k, t in enumerate(["20:15:00", "20:15:10", "20:14:05", "20:15:30"]):
        _fits(d / f"{k}.fits", {**good, "DATE-OBS": f"2023-10-03T{t}"})
    assert main(["init", str(tmp_path / "o9"), "--camera", f"cam1={d}"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "2.fits" in err and "clock jump" in err
    # none of these left an output behind
    assert not any((tmp_path / f"o{k}").exists() for k in range(1, 9))


def test_outputs_links_and_reruns(tmp_path, capsys):
    src = tmp_path / "src"
    for k in range(3):
        _fits(src / f"{k}.fits", {"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}", **OPTICS, **SITE})
    before = helpers.tree(src)
    out = tmp_path / "S"
    args = ["init", str(out), "--camera", f"cam1={src}", "--quiet"]
    assert main(args) == 0
    assert json.loads((out / ".fgcal-output.json").read_text())["kind"] == "session"
    assert all((out / "images" / "cam1" / f"{k:06d}.fits").is_symlink() for k in range(3))
    assert main(args + ["--copy"]) == 0  # the links replaced by copies
    assert not any(p.is_symlink() for p in (out / "images" / "cam1").iterdir())
    assert main(args) == 0  # and back to links
    assert all(p.is_symlink() for p in (out / "images" / "cam1").iterdir())
    assert helpers.tree(src) == before  # the source never written through a link
    assert main(["calibrate", str(out), "-o", str(tmp_path / "c"), "--quiet"]) == 2  # flat frames: no stars
    capsys.readouterr()
    # a foreign non-empty folder, the source itself, a folder inside the source: refused
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    assert main(["init", str(tmp_path / "mine"), "--camera", f"cam1={src}"]) == 2
    _one_line_error(capsys, "not an fgcal output")
    assert main(["init", str(src / "S"), "--camera", f"cam1={src}"]) == 2
    _one_line_error(capsys, "inside the input")
    assert helpers.tree(src) == before and (tmp_path / "mine" / "notes.txt").read_text() == "mine"


@pytest.mark.skipif(not ESA.is_dir(),
                    reason="../shared/data/real-sky is absent (a fresh clone): real-image tests skipped")
def test_esa_frames_from_fits_with_headers_to_a_calibration(tmp_path, capsys):
    """The acceptance: the eight ESA frames written as FITS with DATE-OBS 1 s apart, XPIXSZ = 6.9, FOCALLEN
    = 35 and the data's site (52.08° N, 4.37° E, README); fgcal init, then fgcal calibrate, no hand-written
    file: F within 1 % of 35.3 mm, residual RMS ≤ 5″ per axis."""
    import cv2

    rec = tmp_path / "esa-fits"
    rec.mkdir()
    for k, f in enumerate(sorted(ESA.glob("*.tiff"))):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        h = fits.Header({"DATE-OBS": f"2019-07-29T20:47:{26 + k:02d}", "XPIXSZ": 6.9, "YPIXSZ": 6.9,
                         "FOCALLEN": 35.0, "SITELAT": 52.08, "SITELONG": 4.37})
        fits.PrimaryHDU(img, header=h).writeto(rec / f"{f.stem}.fits")
    session = tmp_path / "esa"
    assert main(["init", str(session), "--camera", f"cam1={rec}"]) == 0
    cal = tmp_path / "cal"
    assert main(["calibrate", str(session), "-o", str(cal), "--quiet", "--no-report"]) == 0
    cam = json.loads((cal / "results.json").read_text())["cameras"][0]
    arcsec_per_px = 6.9e-3 / cam["focal_length_mm"] * 180 / np.pi * 3600
    assert abs(cam["focal_length_mm"] / 35.3 - 1) <= 0.01
    assert cam["residual_rms_px"] * arcsec_per_px <= 5.0


# ============================================================================ issue 30: nothing lost, headers judged


def _links_and_bytes(folder):
    """name → (link target or None, bytes read through it) of every entry of ``folder``."""
    return {p.name: (os.readlink(p) if p.is_symlink() else None, p.read_bytes()) for p in sorted(folder.iterdir())}


def test_sources_that_are_links_into_the_output_are_refused(tmp_path, capsys):
    """Issue 30 item 1: source images that are links to (or through) the output's own images are refused
    before anything is written, in both modes; the output's copies and the links stay readable."""
    src = tmp_path / "src"
    for k in range(3):
        _fits(src / f"{k}.fits", {"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}", **OPTICS, **SITE}, value=100 + k)
    out = tmp_path / "A"
    assert main(["init", str(out), "--camera", f"cam1={src}", "--copy", "--quiet"]) == 0
    s3 = tmp_path / "s3"
    s3.mkdir()
    for p in sorted((out / "images" / "cam1").iterdir()):
        (s3 / p.name).symlink_to(p)
    before_out, before_s3 = helpers.tree(out), _links_and_bytes(s3)
    capsys.readouterr()
    for mode in ("--link", "--copy"):
        assert main(["init", str(out), "--camera", f"cam1={s3}", mode, "--quiet"]) == 2
        _one_line_error(capsys, "s3/000000.fits", "is a link to", str(out / "images" / "cam1" / "000000.fits"),
                        "inputs are never modified")
        assert helpers.tree(out) == before_out and _links_and_bytes(s3) == before_s3
    # a link to a link of a linked session: reached through the output, refused too
    linked = tmp_path / "L"
    assert main(["init", str(linked), "--camera", f"cam1={src}", "--quiet"]) == 0
    s4 = tmp_path / "s4"
    s4.mkdir()
    for p in sorted((linked / "images" / "cam1").iterdir()):
        (s4 / p.name).symlink_to(p)
    before = helpers.tree(linked)
    assert main(["init", str(linked), "--camera", f"cam1={s4}", "--quiet"]) == 2
    _one_line_error(capsys, "s4/000000.fits", "reached through the link")
    assert helpers.tree(linked) == before
    assert [v[1][-2880:] for v in _links_and_bytes(s4).values()] == [
        (src / f"{k}.fits").read_bytes()[-2880:] for k in range(3)]


def test_a_refused_init_leaves_the_earlier_sessions_links(tmp_path, capsys, monkeypatch):
    """Issue 30 item 2: everything is decided before the earlier run's links are removed; a commit refused
    after that (a file changed meanwhile) puts them back."""
    src = tmp_path / "src"
    for k in range(3):
        _fits(src / f"{k}.fits", {"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}", **OPTICS, **SITE}, value=100 + k)
    out = tmp_path / "L"
    args = ["init", str(out), "--camera", f"cam1={src}", "--quiet"]
    assert main(args) == 0
    mine = out / "images" / "cam1" / "000001.fits"
    mine.unlink()
    mine.write_bytes((src / "1.fits").read_bytes())  # the user's own copy in place of one link
    before = helpers.tree(out)
    capsys.readouterr()
    for extra in (["--copy"], []):
        assert main(args + extra) == 2
        _one_line_error(capsys, str(mine), "refusing to overwrite it")
        assert helpers.tree(out) == before
    # refused inside the commit itself (after the links were removed): the links are made again
    mine.unlink()
    assert main(args) == 0
    before = helpers.tree(out)
    from factorgraph_cal.io import outputs

    def refuse(self, **kw):
        raise outputs.OutputPathError(f"{self.path / 'session.toml'}: changed while this run was working")
    monkeypatch.setattr(outputs.OutputDir, "commit", refuse)
    assert main(args + ["--copy"]) == 2
    _one_line_error(capsys, "changed while this run was working")
    assert helpers.tree(out) == before
    assert all((out / "images" / "cam1" / f"{k:06d}.fits").is_symlink() for k in range(3))


def _three(folder, **extra):
    """Three FITS frames 10 s apart with the good headers, ``extra`` overriding them (None: key left out;
    a list: one value per image)."""
    for k in range(3):
        h = {"DATE-OBS": f"2023-10-03T20:15:{10 * k:02d}", **OPTICS, **SITE}
        h.update({key: (v[k] if isinstance(v, list) else v) for key, v in extra.items()})
        _fits(folder / f"{k}.fits", {key: v for key, v in h.items() if v is not None}, value=100 + k)


ABSURD = [  # header values (issue 30 items 5, 8; issue 29 item 13) → what the one line says
    ({"EXPTIME": 1e300}, ("0.fits", "EXPTIME = 1e+300", "an exposure in s in [0, 86400]")),
    ({"EXPTIME": -1.0}, ("0.fits", "EXPTIME = -1.0", "[0, 86400]")),
    ({"EXPTIME": "abc"}, ("0.fits", "EXPTIME = 'abc'", "an exposure in s")),
    ({"DATE-OBS": None, "MJD-OBS": 1e15}, ("0.fits", "MJD-OBS = 1000000000000000.0", "[36934, 88069)")),
    ({"MJD-AVG": -1e12}, ("0.fits", "MJD-AVG = -1000000000000.0", "a modified Julian date")),
    ({"DATE-OBS": "not-a-date"}, ("0.fits", "DATE-OBS = 'not-a-date'", "expected an ISO-8601 time")),
    ({"DATE-OBS": [f"2200-01-01T00:00:{10 * k:02d}" for k in range(3)]},
     ("0.fits", "DATE-OBS = '2200-01-01T00:00:00'", "between 1960-01-01T00:00:00Z and 2100-01-01T00:00:00Z")),
    ({"SITELONG": 1e300}, ("0.fits", "SITELONG = 1e+300", "longitude east in degrees in [-180, 360)")),
    ({"SITELONG": 400}, ("0.fits", "SITELONG = 400", "[-180, 360)")),
    ({"SITELAT": "52 99 99"}, ("0.fits", "SITELAT = '52 99 99'", "minutes and seconds below 60")),
    ({"SITELAT": 91.0}, ("0.fits", "SITELAT = 91.0", "latitude north in degrees in [-90, 90]")),
    ({"SITEELEV": 1e9}, ("0.fits", "SITEELEV = 1000000000.0", "a height in m in [-500, 50000]")),
    ({"SITELAT": None, "SITELONG": None, "OBSGEO-X": 1e300, "OBSGEO-Y": 0.0, "OBSGEO-Z": 0.0},
     ("0.fits", "OBSGEO-X = 1e+300", "geocentric metres")),
    ({"SITELAT": None, "SITELONG": None, "OBSGEO-X": 7e6, "OBSGEO-Y": 0.0, "OBSGEO-Z": 0.0},
     ("0.fits", "OBSGEO-X/Y/Z", "expected a site on the ground")),
    ({"FOCALLEN": -5.0}, ("0.fits", "FOCALLEN = -5.0", "a focal length in mm in (0, 100000]")),
    ({"FOCALLEN": "NaN"}, ("0.fits", "FOCALLEN = 'NaN'", "a focal length in mm")),
    ({"XPIXSZ": 0.0}, ("0.fits", "XPIXSZ = 0.0", "a pixel size in µm in (0, 100]")),
    ({"FOCALLEN": [200.0, 20.0, 20.0]}, ("1.fits", "FOCALLEN = 20 mm, but FOCALLEN = 200 mm in 0.fits",
                                         "1 at 200 mm, 2 at other values", "--focal-length-mm")),
    ({"XPIXSZ": [6.9, 6.9, 3.45]}, ("2.fits", "XPIXSZ = 3.45 µm, but XPIXSZ = 6.9 µm in 0.fits",
                                    "--pixel-size-um")),
]


@pytest.mark.parametrize("header, needles", ABSURD, ids=[",".join(h) + f"-{k}" for k, (h, _) in enumerate(ABSURD)])
def test_absurd_header_values_are_one_line_naming_the_file_and_key(tmp_path, capsys, header, needles):
    src = tmp_path / "src"
    _three(src, **header)
    before = helpers.tree(src)
    assert main(["init", str(tmp_path / "S"), "--camera", f"cam1={src}", "--quiet"]) == 2
    _one_line_error(capsys, str(src / needles[0]), *needles[1:])
    assert not (tmp_path / "S").exists() and helpers.tree(src) == before


def test_header_values_in_range_and_the_options_that_override_them(tmp_path, capsys):
    """A longitude in [180, 360) is taken east (300° → −60°); --site and --focal-length-mm override the
    headers they replace, absurd or disagreeing; MJD-OBS gives the time."""
    src = tmp_path / "src"
    _three(src, SITELONG=300.0, **{"DATE-OBS": None, "MJD-OBS": [60220.84375 + k * 10 / 86400 for k in range(3)]})
    assert main(["init", str(tmp_path / "S"), "--camera", f"cam1={src}", "--quiet"]) == 0
    s = read_session(tmp_path / "S")
    assert s.site.longitude_deg == pytest.approx(-60.0, abs=1e-9)
    assert s.frames.time_utc == ("2023-10-03T20:15:00Z", "2023-10-03T20:15:10Z", "2023-10-03T20:15:20Z")
    bad = tmp_path / "bad"
    _three(bad, SITELONG=1e300, FOCALLEN=[200.0, 20.0, 20.0])
    assert main(["init", str(tmp_path / "S2"), "--camera", f"cam1={bad}", "--site", "52.08,4.37,-400",
                 "--focal-length-mm", "20", "--quiet"]) == 0
    s2 = read_session(tmp_path / "S2")
    assert (s2.site.longitude_deg, s2.site.height_m, s2.cameras[0].focal_length_mm) == (4.37, -400.0, 20.0)


def test_exptime_zero_is_an_unknown_exposure(tmp_path, capsys):
    """Issue 29 item 13: EXPTIME = 0 is taken as unknown (frames.csv wants an exposure > 0 or none): the
    session reads back, its times are DATE-OBS unmoved, its exposure cells empty; a CSV log's 0 likewise."""
    src = tmp_path / "src"
    _three(src, EXPTIME=0.0)
    out = tmp_path / "S"
    assert main(["init", str(out), "--camera", f"cam1={src}"]) == 0
    stdout = capsys.readouterr().out
    assert "EXPTIME = 0, taken as unknown, so not moved to mid-exposure" in stdout
    s = read_session(out)
    assert s.frames.time_utc == ("2023-10-03T20:15:00Z", "2023-10-03T20:15:10Z", "2023-10-03T20:15:20Z")
    assert s.frames.exposure_s is None
    mixed = tmp_path / "mixed"
    _three(mixed, EXPTIME=[0.0, 2.0, 2.0])
    assert main(["init", str(tmp_path / "S2"), "--camera", f"cam1={mixed}", "--quiet"]) == 0
    e = read_session(tmp_path / "S2").frames.exposure_s
    assert np.isnan(e[0]) and list(e[1:]) == [2.0, 2.0]
    log = tmp_path / "log.csv"
    log.write_text("file,time_utc,exposure_s\n" + "".join(f"{k}.fits,2023-10-03T20:15:{10 * k:02d}Z,0\n"
                                                          for k in range(3)))
    _three(tmp_path / "noexp", EXPTIME=None)
    assert main(["init", str(tmp_path / "S3"), "--camera", f"cam1={tmp_path / 'noexp'}", "--time-source",
                 f"csv:{log}", "--quiet"]) == 0
    assert read_session(tmp_path / "S3").frames.exposure_s is None


def test_a_full_disk_names_the_destination_and_control_characters_are_escaped(tmp_path, capsys, monkeypatch):
    """Issue 30 item 9: ENOSPC while copying names the file being written (inside OUT), not the source
    image; names with terminal control characters reach stderr escaped (progress and 'kept' lines)."""
    src = tmp_path / "rec\x1b[31m"
    _three(src)
    out = tmp_path / "S"
    from factorgraph_cal.io import atomic

    real_write = os.write

    def full(fd, data):
        if len(data) == 11520:  # an image, not session.toml
            raise OSError(28, os.strerror(28))
        return real_write(fd, data)

    monkeypatch.setattr(atomic.os, "write", full)
    assert main(["init", str(out), "--camera", f"cam1={src}", "--copy", "--quiet"]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"fgcal: error: {out}/.fgcal-stage-") and "images/cam1/000000.fits" in line
    assert "no space left on device" in line and "rec" not in line and not out.exists()
    monkeypatch.undo()
    assert main(["init", str(out), "--camera", f"cam1={src}"]) == 0
    (out / "notes\x07\x1b]0;x.txt").write_text("mine")
    capsys.readouterr()
    assert main(["init", str(out), "--camera", f"cam1={src}"]) == 0
    err = capsys.readouterr().err
    assert "\x1b" not in err and "\x07" not in err
    assert "rec\\x1b[31m" in err and "kept what is not this output's (notes\\x07\\x1b]0;x.txt)" in err
    assert (out / "notes\x07\x1b]0;x.txt").read_text() == "mine"


def test_a_time_log_that_is_a_pipe_or_endless_is_refused_before_reading(tmp_path):
    """`--time-source csv:` on a FIFO is refused without opening it (a read would block forever), and on
    /dev/zero after reading at most the 64 MB limit and one byte (not until memory runs out)."""
    import resource

    from factorgraph_cal.io.importer import CsvLog
    from factorgraph_cal.io.tables import SessionError

    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    with pytest.raises(SessionError, match="not a regular file"):
        CsvLog.read(fifo)
    if os.path.exists("/dev/zero"):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with pytest.raises(SessionError, match="not a regular file"):
            CsvLog.read("/dev/zero")
        assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200 * 1024  # kB: far below 3 GB
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:
        f.truncate((64 << 20) + 10)
    with pytest.raises(SessionError, match="larger than 64 MB"):
        CsvLog.read(big)
