"""The corpus of invalid sessions: each case breaks exactly one rule of
session-format.md in a copy of ``tests/data/valid_session``.

``python tests/invalid_cases.py`` regenerates ``tests/data/valid_session`` and
``tests/data/invalid_sessions/<case>/``; ``test_invalid_corpus.py`` checks that
the committed corpus equals a fresh generation and that every case is rejected
with the expected file, location and reason.
"""

from __future__ import annotations

import shutil
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))

import helpers  # noqa: E402

# a 1×1 8-bit PNG (the reader only indexes images; pixels are read lazily)
TINY_PNG = bytes.fromhex(
    "89504e470d0a1a0a0000000d4948445200000001000000010800000000"
    "3a7e9b550000000a4944415478da63600000000200015fa2c6a90000000049454e44ae426082"
)


@dataclass(frozen=True)
class Case:
    name: str
    mutate: Callable[[Path], None]
    file: str  # the file the message must name (relative to the session)
    where: str  # the row / key fragment the message must contain ("" if none)
    reason: str  # a fragment of what was expected


def sub(name: str, old: str, new: str, count: int = 1):
    def mutate(root: Path):
        p = root / name
        text = p.read_text(encoding="utf-8")
        if old not in text:
            raise AssertionError(f"{name}: {old!r} not found")
        p.write_text(text.replace(old, new, count), encoding="utf-8", newline="")

    return mutate


def remove(name: str):
    return lambda root: (root / name).unlink()


def put(name: str, data: bytes):
    def mutate(root: Path):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(data)

    return mutate


def both(*mutations):
    def mutate(root: Path):
        for m in mutations:
            m(root)

    return mutate


def replace_line(name: str, line_no: int, new: str):
    """Replace 1-based line ``line_no`` of a text file."""
    def mutate(root: Path):
        p = root / name
        lines = p.read_text(encoding="utf-8").split("\n")
        lines[line_no - 1] = new
        p.write_text("\n".join(lines), encoding="utf-8", newline="")

    return mutate


T, F, D, S, I_, TR = "session.toml", "frames.csv", "detections.csv", "stars.csv", "imu.csv", "truth.toml"

CASES = [
    Case("format_version", sub(T, 'format = "factorgraph-cal-session/1"', 'format = "factorgraph-cal-session/2"'),
         T, "key 'format'", "expected exactly 'factorgraph-cal-session/1'"),
    Case("format_missing", sub(T, 'format = "factorgraph-cal-session/1"\n', ""), T, "key 'format'",
         "required key is missing"),
    Case("toml_syntax", sub(T, "[site]", "[site"), T, "", "expected valid TOML"),
    Case("not_utf8", lambda root: (root / T).write_bytes((root / T).read_bytes().replace(
        b'name = "small-test-session"', b'name = "small-test-session-\xff"')), T, "line 2", "expected UTF-8 text"),
    Case("site_missing", sub(T, "[site]\nlatitude_deg = 55.75\nlongitude_deg = 37.62\nheight_m = 180.0\n", ""),
         T, "key 'site'", "required key is missing"),
    Case("latitude_missing", sub(T, "latitude_deg = 55.75\n", ""), T, "key 'site.latitude_deg'",
         "required key is missing"),
    Case("latitude_95", sub(T, "latitude_deg = 55.75", "latitude_deg = 95.0"), T, "key 'site.latitude_deg'",
         "<= 90"),
    Case("latitude_text", sub(T, "latitude_deg = 55.75", 'latitude_deg = "55.75"'), T,
         "key 'site.latitude_deg'", "expected a number"),
    Case("humidity_1_5", sub(T, "relative_humidity = 0.7", "relative_humidity = 1.5"), T,
         "key 'weather.relative_humidity'", "<= 1"),
    Case("eop_incomplete", sub(T, "yp_arcsec = 0.329\n", ""), T, "key 'earth_orientation.yp_arcsec'",
         "required key is missing"),
    Case("camera_not_array", sub(T, '[[camera]]\nid = "cam1"', '[camera]\nid = "cam1"'), T, "",
         "expected valid TOML"),
    Case("duplicate_camera_id", sub(T, 'id = "cam2"', 'id = "cam1"'), T, "[[camera]] #2", "already used"),
    Case("camera_id_characters", sub(T, 'id = "cam2"', 'id = "cam 2"'), T, "[[camera]] #2", "letters, digits"),
    Case("two_reference_cameras", sub(T, 'id = "cam2"\n', 'id = "cam2"\nreference = true\n'), T,
         "key 'reference'", "at most one camera"),
    Case("width_not_integer", sub(T, "width_px = 2048", "width_px = 2048.5"), T, "key 'width_px'",
         "expected an integer"),
    Case("negative_focal_length", sub(T, "focal_length_mm = 106.0", "focal_length_mm = -106.0"), T,
         "key 'focal_length_mm'", "a focal length > 0"),
    Case("negative_pixel_size", sub(T, "pixel_size_um = 6.9", "pixel_size_um = -6.9"), T,
         "key 'pixel_size_um'", "a pixel size > 0"),
    Case("folding_distortion", sub(T, "radial_distortion = [0.0, 0.0]", "radial_distortion = [-40.0, 0.0]"), T,
         "[[camera]] #1", "folds the image"),
    Case("field_wider_than_a_pinhole", sub(T, "focal_length_mm = 106.0", "focal_length_mm = 0.5"), T,
         "[[camera]] #1", "half-diagonal"),
    Case("negative_sigma", sub(T, "focal_length_sigma_mm = 0.05", "focal_length_sigma_mm = -0.05"), T,
         "key 'focal_length_sigma_mm'", ">= 0"),
    Case("principal_point_outside", sub(T, "principal_point_px = [1020.25, 1030.75]",
                                         "principal_point_px = [2100.0, 1030.75]"), T,
         "('cam2') key 'principal_point_px'", "a point on the 2048×2048 sensor"),
    Case("principal_point_length", sub(T, "principal_point_px = [1020.25, 1030.75]",
                                        "principal_point_px = [1020.25]"), T,
         "key 'principal_point_px'", "an array of 2 numbers"),
    Case("ypr_and_rotation", sub(T, "ypr_deg = [0.0, 0.0, 0.0]\n",
                                  "ypr_deg = [0.0, 0.0, 0.0]\nrotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], "
                                  "[0.0, 0.0, 1.0]]\n"), T, "('cam1')", "exactly one of ypr_deg"),
    Case("no_orientation", sub(T, "ypr_deg = [0.0, 0.0, 0.0]\n", ""), T, "('cam1')", "exactly one of ypr_deg"),
    Case("non_orthonormal_rotation", sub(T, "rotation = [[0.", "rotation = [[0.1"), T,
         "('cam_3') key 'rotation'", "a proper rotation matrix"),
    Case("quaternion_not_unit", sub(T, "quaternion_wxyz = [0.9", "quaternion_wxyz = [0.8"), T,
         "('cam2') key 'quaternion_wxyz'", "a unit quaternion"),
    Case("frames_missing", remove(F), F, "", "required table is missing"),
    Case("frames_both_formats", put("frames.parquet", b"PAR1"), "frames", "", "expected one of them"),
    Case("duplicate_frame_id", replace_line(F, 3, "0,2023-10-03T20:15:08.25Z,0.2,0"), F,
         "row 2 (line 3) column 'frame'", "duplicate frame 0"),
    Case("negative_frame_id", replace_line(F, 2, "-1,2023-10-03T20:15:07.25Z,0.2,0"), F,
         "row 1 (line 2) column 'frame'", ">= 0"),
    Case("unparseable_timestamp", replace_line(F, 3, "1,2023-10-03 bad time,0.2,0"), F,
         "row 2 (line 3) column 'time_utc'", "expected an ISO-8601 time"),
    Case("impossible_date", replace_line(F, 3, "1,2023-02-30T20:15:08.25Z,0.2,0"), F,
         "row 2 (line 3) column 'time_utc'", "not a valid date"),
    Case("duplicate_timestamp", replace_line(F, 3, "1,2023-10-03T23:15:07.250+03:00,0.2,0"), F,
         "row 2 (line 3) column 'time_utc'", "duplicate time"),
    Case("invalid_leap_second", replace_line(F, 5, "10,2023-10-03T23:59:60Z,0.2,1"), F,
         "row 4 (line 5) column 'time_utc'", "leap second"),
    Case("frames_short_row", replace_line(F, 4, "2,2023-10-03T20:15:09.25Z"), F, "row 3 (line 4)",
         "expected 4 fields"),
    Case("detections_missing_column", sub(D, "frame,camera,x_px,y_px,", "frame,camera,x_px,ypx,"),
         D, "header", "missing required column(s) y_px"),
    Case("unknown_camera_in_detections", replace_line(D, 4, "0,cam4,110.5,1793.25,1000.0,"), D,
         "row 3 (line 4) column 'camera'", "camera 'cam4' is not defined in session.toml (cameras: cam1, cam2, cam_3)"),
    Case("detection_unknown_frame", replace_line(D, 2, "7,cam1,100.5,1800.25,1000.0,HIP 32349"), D,
         "row 1 (line 2) column 'frame'", "frame 7 is not in frames.csv"),
    Case("nan_centroid", replace_line(D, 3, "0,cam1,nan,1550.25,2000.0,HIP 30438"), D,
         "row 2 (line 3) column 'x_px'", "a finite raster coordinate"),
    Case("infinite_centroid", replace_line(D, 3, "0,cam1,400.5,inf,2000.0,HIP 30438"), D,
         "row 2 (line 3) column 'y_px'", "a finite raster coordinate"),
    Case("centroid_off_sensor", replace_line(D, 3, "0,cam1,5000.5,1550.25,2000.0,HIP 30438"), D,
         "row 2 (line 3) column 'x_px'", "on the sensor of cam1"),
    Case("unknown_star_id", replace_line(D, 3, "0,cam1,400.5,1550.25,2000.0,HIP 999999"), D,
         "row 2 (line 3) column 'star_id'", "'HIP 999999' is in neither the bundled catalog nor stars.csv"),
    Case("no_detections_no_images", remove(D), D, "", "no detections and no images"),
    Case("detections_header_only", put(D, b"frame,camera,x_px,y_px\n"), D, "", "no detections and no images"),
    Case("stars_dec_95", sub(S, "MY-STAR-1,10.5,45.25", "MY-STAR-1,10.5,95.25"), S, "row 2 (line 3) column 'dec_deg'",
         "a declination in [-90, 90]"),
    Case("stars_duplicate_id", sub(S, "MY-STAR-1,", "HIP 32349,"), S, "row 2 (line 3) column 'star_id'",
         "already defined"),
    Case("imu_nan", sub(I_, "2023-10-03T20:17:37Z,1e-05", "2023-10-03T20:17:37Z,nan"), I_,
         "row 2 (line 3) column 'gyro_x_rad_s'", "a finite number"),
    Case("truth_bad_rotation", sub(TR, "rotation = [[1.0, 0.0, 0.0]", "rotation = [[2.0, 0.0, 0.0]"), TR,
         "[[camera]] #1 key 'rotation'", "a proper rotation matrix"),
    Case("image_unknown_camera", put("images/cam9/000000.png", TINY_PNG), "images/cam9", "",
         "camera 'cam9' is not defined"),
    Case("image_unknown_frame", put("images/cam1/000099.png", TINY_PNG), "images/cam1/000099.png", "",
         "frame 99 is not in frames.csv"),
    Case("image_twice", both(put("images/cam1/000000.png", TINY_PNG), put("images/cam1/0.fits", TINY_PNG)),
         "images/cam1", "", "a second image of frame 0"),
    Case("session_toml_missing", remove(T), T, "", "required file is missing"),
]

def generate(dest: Path):
    """Write the valid session and every invalid case under ``dest``."""
    from factorgraph_cal.io.session import write_session

    valid = dest / "valid_session"
    corpus = dest / "invalid_sessions"
    for d in (valid, corpus):
        if d.exists():
            shutil.rmtree(d)
    write_session(helpers.make_small_session(), valid)
    corpus.mkdir(parents=True)
    for case in CASES:
        target = corpus / case.name
        shutil.copytree(valid, target)
        case.mutate(target)


if __name__ == "__main__":
    warnings.simplefilter("error")
    generate(helpers.DATA)
    print(f"wrote {helpers.VALID_SESSION} and {len(CASES)} invalid sessions in {helpers.INVALID_CORPUS}")
