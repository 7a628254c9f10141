"""Issue 16, the readers: hostile or absurd input gives one line ``fgcal: error: <file>: <row or key>:
<what was expected>`` and exit status 2, never a traceback.

Each case copies a valid input (data/sample-session, data/sample-images, tests/data/valid_session, a
calibration of data/sample-session made once here) and damages one thing: integers beyond Python's
4300-digit limit, nesting beyond the parser's recursion, implausible camera and catalog values, a
results.json the readers cannot use, non-UTF-8 residuals, colour and oversized images, an over-long
CSV cell, camera ids that would leave the session directory.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

import helpers
from factorgraph_cal.cli import main

BIG_INT = "1" * 5000  # beyond sys.get_int_max_str_digits() (4300): int("…") raises ValueError


def error_line(argv, capsys) -> str:
    """Run fgcal in-process; exit 2 and exactly one line on stderr, an ``fgcal: error:``."""
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("fgcal: error: "), err
    return lines[0]


def copy(src: Path, dst: Path) -> Path:
    return Path(shutil.copytree(src, dst))


def sub(path: Path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1), encoding="utf-8", newline="")


def as_if_written_by_fgcal(out: Path) -> None:
    """Record the damaged files in the output's manifest when there is one, so that the damage
    reaches the readers (fgcal refuses to write into an output whose files changed since)."""
    manifest = out / ".fgcal-output.json"
    if not manifest.is_file():
        return
    doc = json.loads(manifest.read_text(encoding="utf-8"))
    for rel in doc.get("files", {}):
        if (out / rel).is_file():
            doc["files"][rel] = hashlib.sha256((out / rel).read_bytes()).hexdigest()
    manifest.write_text(json.dumps(doc), encoding="utf-8")


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    """data/sample-session calibrated once (about 7 s)."""
    out = tmp_path_factory.mktemp("bad-input") / "cal"
    assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet", "--no-report"]) == 0
    return out


def damaged_output(calibration, tmp_path, name, damage) -> Path:
    out = copy(calibration, tmp_path / name)
    damage(out)
    as_if_written_by_fgcal(out)
    return out


def readers_of_results(out: Path, tmp_path: Path) -> list[list[str]]:
    """The commands that read results.json: attitude, study, report."""
    res = str(out / "results.json")
    return [["attitude", str(helpers.SAMPLE_SESSION), "--calibration", res, "-o", str(tmp_path / "att.csv")],
            ["study", str(helpers.SAMPLE_SESSION), "--calibration", res, "-o", str(tmp_path / "study"), "--quiet"],
            ["report", str(out), "--quiet"]]


# ============================================================================ 1. integers beyond 4300 digits


@pytest.mark.parametrize("src, file, old, new, where", [
    (helpers.SAMPLE_SESSION, "session.toml", "width_px = 2048", f"width_px = {BIG_INT}", "session.toml line 17"),
    (helpers.SAMPLE_SESSION, "truth.toml", "seed = 1", f"seed = {BIG_INT}", "truth.toml line 4"),
    (helpers.SAMPLE_SESSION, "frames.csv", "\n1,", f"\n{BIG_INT},", "frames.csv row 2 (line 3) column 'frame'"),
    (helpers.SAMPLE_SESSION, "detections.csv", "HIP 101044", f"HIP {BIG_INT}",
     "detections.csv row 1 (line 2) column 'star_id'"),
    (helpers.VALID_SESSION, "stars.csv", "MY-STAR-1", f"HIP {BIG_INT}", "stars.csv row 2 (line 3) column 'star_id'"),
], ids=["session.toml", "truth.toml", "frames.csv", "detections.csv", "stars.csv"])
def test_an_integer_of_5000_digits_in_a_session_is_named(tmp_path, capsys, src, file, old, new, where):
    s = copy(src, tmp_path / "s")
    sub(s / file, old, new)
    line = error_line(["info", str(s)], capsys)
    assert f"{s / where}:" in line
    assert any(w in line for w in ("64-bit integer", "reasonable size", "at most 64 characters")), line


def test_an_integer_of_5000_digits_in_a_simulation_config_is_named(tmp_path, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f"[scene]\nmag_limit = {BIG_INT}\n", encoding="utf-8")
    line = error_line(["simulate", str(tmp_path / "out"), "--config", str(cfg), "--quiet"], capsys)
    assert f"{cfg}: line 2: expected a 64-bit integer" in line
    assert not (tmp_path / "out").exists()


def test_an_integer_of_5000_digits_in_results_json_is_named(calibration, tmp_path, capsys):
    def damage(out):
        sub(out / "results.json", '"iterations": ', f'"extra": {BIG_INT}, "iterations": ')

    out = damaged_output(calibration, tmp_path, "big-int", damage)
    for argv in readers_of_results(out, tmp_path):
        line = error_line(argv, capsys)
        assert f"{out / 'results.json'}: line " in line and "expected a 64-bit integer" in line, (argv[0], line)
    assert not (tmp_path / "att.csv").exists() and not (tmp_path / "study").exists()


# ============================================================================ 2. nesting


def test_nesting_5000_deep_in_session_toml_is_named(tmp_path, capsys):
    s = copy(helpers.SAMPLE_SESSION, tmp_path / "s")
    n_lines = len((s / "session.toml").read_text().splitlines())
    with (s / "session.toml").open("a", encoding="utf-8") as fh:
        fh.write("a = " + "[" * 5000 + "]" * 5000 + "\n")
    line = error_line(["info", str(s)], capsys)
    assert f"{s / 'session.toml'} line {n_lines + 1}: expected arrays and tables nested at most 32 deep" in line


def test_nesting_deeper_than_the_formats_but_within_the_parser_is_named(tmp_path, capsys):
    """Parsed without a RecursionError, but deeper than any file of the format: refused by key."""
    s = copy(helpers.SAMPLE_SESSION, tmp_path / "s")
    sub(s / "truth.toml", "[simulation]\n", "deep = " + "[" * 40 + "]" * 40 + "\n\n[simulation]\n")
    line = error_line(["info", str(s)], capsys)
    assert f"{s / 'truth.toml'} key 'deep" in line and "nested at most 32 deep" in line


def test_results_json_of_100000_brackets_is_named(calibration, tmp_path, capsys):
    out = damaged_output(calibration, tmp_path, "deep", lambda o: (o / "results.json").write_text("[" * 100_000))
    for argv in readers_of_results(out, tmp_path):
        line = error_line(argv, capsys)
        assert f"{out / 'results.json'}: line 1: expected arrays and tables nested at most 32 deep" in line, line


# ============================================================================ 3. camera values


@pytest.mark.parametrize("old, new, key, expected", [
    ("pixel_size_um = 6.9", "pixel_size_um = 1e-12", "pixel_size_um", "a pixel size of 0.1 … 100 µm"),
    ("pixel_size_um = 6.9", "pixel_size_um = 500.0", "pixel_size_um", "a pixel size of 0.1 … 100 µm"),
    ("focal_length_mm = 106.03727920960324", "focal_length_mm = 1e-6", "focal_length_mm",
     "a focal length of 0.1 … 100000 mm"),
    ("focal_length_sigma_mm = 0.05", "focal_length_sigma_mm = 1e300", "focal_length_sigma_mm",
     "at most the focal length"),
    ("radial_distortion = [-0.06115786158021805, 4.526779333365589]", "radial_distortion = [1e300, 0.0]",
     "radial_distortion", "<= 1e+06"),
    ("principal_point_sigma_px = [1.0, 1.0]", "principal_point_sigma_px = [1e300, 1.0]",
     "principal_point_sigma_px", "<= 2048 px"),
    ("centroid_sigma_px = 0.1", "centroid_sigma_px = 1e300", "centroid_sigma_px", "<= 100 px"),
])
def test_implausible_camera_values_are_refused_at_reading(tmp_path, capsys, old, new, key, expected):
    s = copy(helpers.SAMPLE_SESSION, tmp_path / "s")
    sub(s / "session.toml", old, new)
    line = error_line(["info", str(s)], capsys)
    assert f"{s / 'session.toml'} [[camera]] #1 ('cam1') key '{key}': expected" in line and expected in line, line


def test_the_projects_own_sessions_are_plausible():
    from factorgraph_cal.io.session import read_session

    for s in (helpers.SAMPLE_SESSION, helpers.SAMPLE_IMAGES, helpers.VALID_SESSION):
        read_session(s)


# ============================================================================ 4. stars.csv values


@pytest.mark.parametrize("old, new, column, expected", [
    ("379.21", "1e200", "parallax_mas", "a parallax in [-1000, 1000] mas"),
    ("-546.01", "1e9", "pmra_mas_per_yr", "a proper motion in [-20000, 20000] mas/yr"),
    ("-1223.07", "-1e9", "pmdec_mas_per_yr", "a proper motion in [-20000, 20000] mas/yr"),
    ("-5.5", "3e5", "radial_velocity_km_s", "a radial velocity in [-3000, 3000] km/s"),
    ("-1.46", "99.0", "mag", "a magnitude in [-5, 30]"),
])
def test_implausible_star_values_are_refused_at_reading(tmp_path, capsys, old, new, column, expected):
    s = copy(helpers.VALID_SESSION, tmp_path / "s")
    sub(s / "stars.csv", old, new)
    line = error_line(["info", str(s)], capsys)
    assert f"{s / 'stars.csv'} row 1 (line 2) column '{column}': expected {expected}" in line, line


# ============================================================================ 5. results.json contents


def _edit_results(edit):
    def damage(out):
        res = json.loads((out / "results.json").read_text(encoding="utf-8"))
        edit(res)
        (out / "results.json").write_text(json.dumps(res, indent=1), encoding="utf-8")

    return damage


@pytest.mark.parametrize("name, edit, key", [
    ("no-dot", lambda r: r["covariance"].update(parameters=[p.replace(".", "") for p in r["covariance"]["parameters"]]),
     "'covariance'.parameters[0]"),
    ("unknown-camera", lambda r: r["covariance"]["parameters"].__setitem__(0, "cam9.F_mm"),
     "'covariance'.parameters[0]"),
    ("distortion", lambda r: r["cameras"][1].update(radial_distortion=[1e300, -1e300]),
     "'cameras'[1].radial_distortion"),
    ("folding", lambda r: r["cameras"][1].update(radial_distortion=[-40.0, 0.0]), "'cameras'[1].radial_distortion"),
])
def test_results_json_the_readers_cannot_use_is_named(calibration, tmp_path, capsys, name, edit, key):
    out = damaged_output(calibration, tmp_path, name, _edit_results(edit))
    for argv in readers_of_results(out, tmp_path):
        line = error_line(argv, capsys)
        assert f"{out / 'results.json'}: key {key}: expected" in line, (argv[0], line)


def test_validate_results_names_the_parameter(calibration):
    from factorgraph_cal.io.results import ResultsError, validate_results

    res = json.loads((calibration / "results.json").read_text(encoding="utf-8"))
    validate_results(res, "results.json")
    res["covariance"]["parameters"][-1] = "cam1F"
    with pytest.raises(ResultsError, match=r"results.json: key 'covariance'.parameters\[\d+\]: expected a name"):
        validate_results(res, "results.json")


# ============================================================================ 6. residuals.csv


def test_residuals_csv_that_is_not_utf8_is_named(calibration, tmp_path, capsys):
    def damage(out):
        data = (out / "residuals.csv").read_bytes()
        cut = data.index(b"\n", 1000) + 1  # the start of a row
        (out / "residuals.csv").write_bytes(data[:cut] + b"\xff\xfe" + data[cut:])

    out = damaged_output(calibration, tmp_path, "latin", damage)
    line = error_line(["report", str(out), "--quiet"], capsys)
    assert f"{out / 'residuals.csv'}: line " in line and "expected UTF-8 text, found byte 0xff" in line


def test_residuals_csv_with_a_huge_frame_number_is_named(calibration, tmp_path, capsys):
    def damage(out):
        lines = (out / "residuals.csv").read_text(encoding="utf-8").split("\n")
        lines[3] = BIG_INT + lines[3][lines[3].index(","):]
        (out / "residuals.csv").write_text("\n".join(lines), encoding="utf-8")

    out = damaged_output(calibration, tmp_path, "frame", damage)
    line = error_line(["report", str(out), "--quiet"], capsys)
    assert f"{out / 'residuals.csv'}: row 3 (line 4) column 'frame': expected an integer of reasonable size" in line


# ============================================================================ 7. colour images


def colour_session(tmp_path: Path) -> Path:
    """data/sample-images with its FITS frames as 16-bit 3-channel PNGs (detections.csv kept)."""
    import cv2
    from astropy.io import fits

    s = copy(helpers.SAMPLE_IMAGES, tmp_path / "colour")
    for f in sorted((s / "images").glob("*/*.fits")):
        img = np.asarray(fits.getdata(f)).astype(np.uint16)
        cv2.imwrite(str(f.with_suffix(".png")), np.dstack([img] * 3))
        f.unlink()
    return s


def test_colour_images_are_read_alike_by_detection_and_the_recording(tmp_path, capsys):
    """Detection averages colour frames to mono (README); the rerun recording shows them the same way
    rather than failing at the end of the calibration."""
    from factorgraph_cal.images.detect import read_frame
    from factorgraph_cal.io.session import read_session

    s = colour_session(tmp_path)
    out, rrd = tmp_path / "cal", tmp_path / "colour.rrd"
    rc = main(["calibrate", str(s), "-o", str(out), "--rrd", str(rrd), "--quiet", "--no-report"])
    err = capsys.readouterr().err
    assert rc == 0 and "error" not in err and "Traceback" not in err, err
    assert (out / "results.json").is_file() and rrd.is_file() and rrd.stat().st_size > 0
    img, saturation = read_frame(read_session(s).image_path("cam1", 0), (512, 384))
    assert img.shape == (384, 512) and saturation == 65535


# ============================================================================ 8. image size from the header


def png_header_only(path: Path, width_px: int, height_px: int) -> None:
    """A small PNG whose IHDR declares ``width_px × height_px`` 8-bit grey (a decompression bomb's shape:
    the file is bytes, its image gigabytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width_px, height_px, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(width_px + 1)))
                     + chunk(b"IEND", b""))


def test_an_image_of_another_size_is_refused_from_its_header(tmp_path, capsys, monkeypatch):
    import cv2

    from factorgraph_cal.images.detect import read_frame
    from factorgraph_cal.io.session import SessionError, image_header, read_image

    s = copy(helpers.SAMPLE_IMAGES, tmp_path / "s")
    (s / "images" / "cam1" / "000000.fits").unlink()
    huge = s / "images" / "cam1" / "000000.png"
    png_header_only(huge, 20_000, 20_000)
    assert image_header(huge) == (20_000, 20_000, 1)
    decoded = []
    real_imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda p, *a: decoded.append(Path(p)) or real_imread(p, *a))
    for read in (read_image, read_frame):
        with pytest.raises(SessionError, match="the image is 20000×20000 px; its camera of session.toml is 512×384 px"):
            read(huge, (512, 384))
    line = error_line(["detect", str(s), "-o", str(tmp_path / "detected"), "--quiet"], capsys)
    assert f"{huge}: the image is 20000×20000 px; camera cam1 of session.toml is 512×384 px" in line
    assert huge not in decoded and not (tmp_path / "detected").exists()


def test_image_headers_give_the_size_of_every_format(tmp_path):
    import cv2
    from astropy.io import fits

    from factorgraph_cal.io.session import image_header, read_image

    img = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "a.tif"), img)
    cv2.imwrite(str(tmp_path / "c.tif"), np.dstack([img] * 3))
    fits.PrimaryHDU(img).writeto(tmp_path / "a.fits")
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(img)]).writeto(tmp_path / "ext.fits")
    for name, channels in (("a.png", 1), ("a.tif", 1), ("c.tif", 3), ("a.fits", 1), ("ext.fits", 1)):
        assert image_header(tmp_path / name) == (64, 48, channels), name
    for name in ("a.png", "a.tif", "a.fits", "ext.fits"):
        np.testing.assert_array_equal(read_image(tmp_path / name, (64, 48)), img)


# ============================================================================ 9. over-long CSV cells


def test_an_unquoted_cell_over_the_limit_is_named_as_such(tmp_path, capsys):
    s = copy(helpers.SAMPLE_SESSION, tmp_path / "s")
    sub(s / "detections.csv", "HIP 101044", "X" * 200_000)
    line = error_line(["info", str(s)], capsys)
    assert (f"{s / 'detections.csv'} line 2 column 'star_id': expected a cell of at most 131072 characters, "
            "got one of 200000") in line


def test_a_quoted_cell_over_the_limit_is_named_as_such(tmp_path, capsys):
    s = copy(helpers.SAMPLE_SESSION, tmp_path / "s")
    text = (s / "detections.csv").read_text().split("\n")
    text[4] = text[4].rsplit(",", 1)[0] + ',"' + "a,b\n" * 50_000 + '"'
    (s / "detections.csv").write_text("\n".join(text))
    line = error_line(["info", str(s)], capsys)
    assert f"{s / 'detections.csv'} line 5 column 'star_id': expected a cell of at most 131072 characters, got a " \
           "quoted one of 200000" in line


# ============================================================================ 10. camera ids of a simulation


@pytest.mark.parametrize("kind", ["absolute", "parent"])
def test_simulation_camera_ids_that_leave_the_session_are_refused_first(tmp_path, capsys, kind):
    import tomlkit

    from factorgraph_cal.simulation.simulate import load_preset

    escape = tmp_path / "elsewhere"
    cams = load_preset("paper")["camera"]
    cams[1]["id"] = str(escape) if kind == "absolute" else "../../elsewhere"
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(tomlkit.dumps({"camera": cams}), encoding="utf-8")
    out = tmp_path / "a" / "b" / "sim"
    line = error_line(["simulate", str(out), "--config", str(cfg), "--images"], capsys)  # not --quiet: nothing said
    assert f"{cfg}: key 'camera[1].id': expected an id of letters, digits, '_' and '-' only" in line
    assert not (tmp_path / "a").exists() and not escape.exists()


def test_load_config_checks_camera_ids():
    from factorgraph_cal.simulation.simulate import ConfigError, load_config, simulate

    cfg = load_config("paper")
    cfg["camera"][0]["id"] = "cam 1"
    with pytest.raises(ConfigError, match=r"simulation config: key 'camera\[0\].id': expected an id"):
        simulate(cfg)
