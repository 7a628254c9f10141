"""Session reader and writer: contents, round trips, Parquet, warnings, times, images."""

import shutil
import warnings

import numpy as np
import pytest

import helpers
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.session import (
    SessionError,
    SessionWarning,
    read_image,
    read_session,
    write_session,
)
from factorgraph_cal.io.tables import parse_utc


def test_valid_session_contents():
    s = read_session(helpers.VALID_SESSION)
    assert s.name == "small-test-session"
    assert (s.site.latitude_deg, s.site.longitude_deg, s.site.height_m) == (55.75, 37.62, 180.0)
    assert s.weather.pressure_hpa == 995.0 and s.weather.relative_humidity == 0.7
    assert s.earth_orientation.xp_arcsec == 0.3
    assert s.reference_camera.id == "cam1"
    cam2 = s.camera("cam2")
    assert cam2.principal_point_px == (1020.25, 1030.75)
    assert cam2.intrinsics_prior.vector.tolist() == [106.0, 1020.25, 1030.75, 1e-3, 0.0]
    assert cam2.intrinsics_sigma.tolist() == [0.05, 1.0, 1.0, 0.05, 5.0]
    # the three nominal forms give the rotations they were written from
    np.testing.assert_allclose(s.camera("cam2").R_vf_cam_nominal, rotations.matrix_from_ypr_deg([40, 0, -20]),
                               atol=1e-15)
    np.testing.assert_allclose(s.camera("cam_3").R_vf_cam_nominal, rotations.matrix_from_ypr_deg([-30, 5, 20]),
                               atol=1e-15)
    assert s.frames.frame.tolist() == [0, 1, 2, 10]
    assert s.frames.position.tolist() == [0, 0, 0, 1]
    assert len(s.detections) == 24
    assert s.detections.identified.sum() == 20
    assert s.stars.star_id == ("HIP 32349", "MY-STAR-1")
    assert s.imu.gyro_rad_s.shape == (3, 3)
    assert s.truth.cameras[0].focal_length_mm == 106.01
    # immutable
    with pytest.raises(ValueError):
        s.detections.x_px[0] = 1.0
    with pytest.raises(AttributeError):
        s.name = "other"  # type: ignore[misc]


def test_stars_csv_overrides_and_extends_the_catalog():
    s = read_session(helpers.VALID_SESSION)
    cat = s.catalog()
    i = cat.index_of(["HIP 32349", "MY-STAR-1", "HIP 30438"])
    assert np.all(i >= 0)
    assert cat.mag[i[0]] == -1.46  # stars.csv's V, not the Hipparcos Hp -1.0876
    assert cat.radial_velocity_km_s[i[0]] == -5.5
    assert cat.epoch_jyear[i[1]] == 2016.0
    assert np.degrees(cat.dec_rad[i[1]]) == pytest.approx(45.25, abs=1e-12)


@pytest.mark.parametrize("table_format", ["csv", "parquet"])
def test_write_read_write_is_byte_identical(tmp_path, table_format):
    first = write_session(helpers.make_small_session(), tmp_path / "a", table_format=table_format)
    second = write_session(read_session(first), tmp_path / "b", table_format=table_format)
    assert helpers.same_tree(first, second)


def test_parquet_session_reads_the_same_as_csv(tmp_path):
    pq = write_session(read_session(helpers.VALID_SESSION), tmp_path / "pq", table_format="parquet")
    assert (pq / "detections.parquet").is_file() and not (pq / "detections.csv").exists()
    a, b = read_session(helpers.VALID_SESSION), read_session(pq)
    assert a.frames.time_utc == b.frames.time_utc
    np.testing.assert_array_equal(a.detections.x_px, b.detections.x_px)
    np.testing.assert_array_equal(a.detections.star_id, b.detections.star_id)
    np.testing.assert_array_equal(a.imu.acc_m_s2, b.imu.acc_m_s2)
    assert a.stars.star_id == b.stars.star_id


def test_writer_refuses_to_overwrite_and_leaves_nothing_on_failure(tmp_path):
    s = read_session(helpers.VALID_SESSION)
    out = write_session(s, tmp_path / "out")
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(FileExistsError):
        write_session(s, out)
    bad = np.zeros((4, 4), dtype=np.float32)  # not a valid image: the write fails midway
    with pytest.raises(ValueError):
        write_session(s, tmp_path / "half", image_arrays={("cam1", 0): bad})
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no half-written directory, no temp left


def test_unknown_keys_columns_and_files_warn_and_are_ignored(tmp_path):
    root = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    toml = (root / "session.toml").read_text()
    toml = toml.replace("[site]\n", "[site]\naltitude_note = 'x'\n").replace('name = "small-test-session"\n',
                                                                              'name = "small-test-session"\nowner = "me"\n')
    (root / "session.toml").write_text(toml)
    det = (root / "detections.csv").read_text().splitlines()
    det = [det[0] + ",snr"] + [line + ",12.5" for line in det[1:]]
    (root / "detections.csv").write_text("\n".join(det) + "\n")
    (root / "notes.txt").write_text("observer's notes")
    with pytest.warns(SessionWarning) as record:
        s = read_session(root)
    text = " | ".join(str(w.message) for w in record)
    assert "site.altitude_note" in text and "'owner'" in text and "snr" in text and "notes.txt" in text
    assert len(s.detections) == 24


def test_duplicate_star_in_one_frame_camera_warns(tmp_path):
    root = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    lines = (root / "detections.csv").read_text().splitlines()
    lines.append("0,cam1,900.5,900.5,10.0,HIP 32349")  # HIP 32349 is already in frame 0, cam1
    (root / "detections.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(SessionWarning, match="misidentification"):
        read_session(root)


@pytest.mark.parametrize("text, canonical", [
    ("2023-10-03T20:15:07.250Z", "2023-10-03T20:15:07.25Z"),
    ("2023-10-03T20:15:07", "2023-10-03T20:15:07Z"),  # missing zone: UTC
    ("2023-10-03 20:15:07.5", "2023-10-03T20:15:07.5Z"),
    ("2023-10-04T00:15:07.25+04:00", "2023-10-03T20:15:07.25Z"),
    ("2023-10-03T17:15:07-0300", "2023-10-03T20:15:07Z"),
    ("2016-12-31T23:59:60.5Z", "2016-12-31T23:59:60.5Z"),  # a real leap second
    ("2017-01-01T02:59:60.5+03:00", "2016-12-31T23:59:60.5Z"),
])
def test_parse_utc(text, canonical):
    assert parse_utc(text)[0] == canonical


def test_parse_utc_orders_the_leap_second():
    keys = [parse_utc(t)[1] for t in ("2016-12-31T23:59:59.9Z", "2016-12-31T23:59:60.5Z", "2017-01-01T00:00:00Z")]
    assert keys == sorted(keys) and len(set(keys)) == 3


@pytest.mark.parametrize("text", ["2023-10-03T23:59:60Z", "2023-13-03T20:15:07Z", "2023-10-03T24:00:00Z",
                                  "03/10/2023 20:15", "2023-10-03T20:15:07.1234567891Z", ""])
def test_parse_utc_rejects(text):
    with pytest.raises(ValueError):
        parse_utc(text)


def test_images_are_indexed_and_read(tmp_path):
    import cv2
    from astropy.io import fits

    root = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    (root / "images" / "cam1").mkdir(parents=True)
    (root / "images" / "cam2").mkdir(parents=True)
    img16 = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 20)
    cv2.imwrite(str(root / "images" / "cam1" / "000001.png"), img16)
    cv2.imwrite(str(root / "images" / "cam1" / "2.tif"), img16)
    fits.PrimaryHDU(img16).writeto(root / "images" / "cam2" / "0010.fits")
    s = read_session(root)
    assert set(s.images) == {("cam1", 1), ("cam1", 2), ("cam2", 10)}
    for key in s.images:
        img = read_image(s.images[key])
        assert img.dtype == np.uint16 and img.shape == (48, 64)
        np.testing.assert_array_equal(img, img16)
    # written canonically and read back identical
    out = write_session(s, tmp_path / "copy")
    assert (out / "images" / "cam2" / "000010.fits").is_file()
    assert set(read_session(out).images) == set(s.images)


def test_read_image_rejects_colour_and_float(tmp_path):
    import cv2

    colour = tmp_path / "c.png"
    cv2.imwrite(str(colour), np.zeros((8, 8, 3), dtype=np.uint8))
    with pytest.raises(SessionError, match="mono"):
        read_image(colour)
    junk = tmp_path / "j.fits"
    junk.write_bytes(b"not a fits file at all")
    with pytest.raises(SessionError, match="j.fits"):
        read_image(junk)
    from astropy.io import fits

    floating = tmp_path / "f.fits"
    fits.PrimaryHDU(np.zeros((8, 8), dtype=np.float32)).writeto(floating)
    with pytest.raises(SessionError, match=r"f\.fits: expected an 8- or 16-bit image"):
        read_image(floating)


def test_missing_session_directory():
    with pytest.raises(SessionError, match="expected a session directory"):
        read_session(helpers.DATA / "no-such-session")


def test_images_only_session_is_valid(tmp_path):
    import cv2

    root = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    (root / "detections.csv").unlink()
    (root / "images" / "cam1").mkdir(parents=True)
    cv2.imwrite(str(root / "images" / "cam1" / "0.png"), np.zeros((8, 8), dtype=np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = read_session(root)
    assert s.detections is None and len(s.images) == 1


def test_a_directory_where_a_toml_file_belongs_is_named(tmp_path):
    import shutil

    for name, message in (("session.toml", "is a directory; expected the session's TOML file"),
                          ("truth.toml", "is a directory; expected the simulator's TOML file")):
        s = tmp_path / name.split(".")[0]
        shutil.copytree(helpers.SAMPLE_SESSION, s)
        (s / name).unlink()
        (s / name).mkdir()
        with pytest.raises(SessionError, match=message) as exc:
            read_session(s)
        assert str(s / name) in str(exc.value)


def test_an_unclosed_quote_is_named_where_it_opens(tmp_path):
    """csv reports an unclosed quote where the field limit or the file ends; the error names the line
    where the quoted field opened (the line after the last complete row)."""
    import shutil

    for table, line in (("detections.csv", 11), ("frames.csv", 4)):
        s = tmp_path / table.split(".")[0]
        shutil.copytree(helpers.SAMPLE_SESSION, s)
        lines = (s / table).read_text().split("\n")
        lines[line - 1] = lines[line - 1].replace(",", ',"', 1)
        (s / table).write_text("\n".join(lines))
        with pytest.raises(SessionError, match=rf"{table} line {line}: malformed CSV: a quoted field opened here"):
            read_session(s)


def _detections_both_ways(root):
    """(columnar reader's Detections or None, the guarded reader's, the warnings of each)."""
    from factorgraph_cal.io import columnar
    from factorgraph_cal.io import session as sess
    from factorgraph_cal.io.tables import read_csv
    from factorgraph_cal.sky.catalog import load_hipparcos

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = sess.read_session(helpers.SAMPLE_SESSION)
    known = sess._KnownIds(load_hipparcos(), None)
    said_fast, said_slow = [], []
    fast = columnar.detections(root / "detections.csv", base.cameras, base.frames, known, said_fast.append,
                               sess.MAX_STAR_ID_CHARS)
    slow = sess._parse_detections(read_csv(root / "detections.csv", str(root / "detections.csv")), base.cameras,
                                  base.frames, known, said_slow.append)
    return fast, slow, said_fast, said_slow


def test_columnar_detections_equal_the_guarded_reader(tmp_path):
    """The C-speed reader of a plain detections.csv (io/columnar.py) gives the guarded reader's arrays and
    warnings exactly: on the sample, and on a copy with spelling variants of HIP ids, empty flux cells,
    a duplicated star and an unknown column.  Exact equality: both parse the same decimal text."""
    root = tmp_path / "s"
    shutil.copytree(helpers.SAMPLE_SESSION, root)
    fast, slow, wf, ws = _detections_both_ways(root)
    assert fast is not None
    for name in ("frame", "camera", "x_px", "y_px", "flux", "star_id"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
    lines = (root / "detections.csv").read_text().splitlines()
    head, rows = lines[0] + ",note", [r + ",x" for r in lines[1:]]
    f, c, x, y, flux, sid = rows[0].split(",")[:6]
    rows[1] = ",".join(rows[1].split(",")[:4] + ["", rows[1].split(",")[5], "x"])  # empty flux
    rows[2] = ",".join(rows[2].split(",")[:5] + [rows[2].split(",")[5].replace("HIP ", "HIP00"), "x"])
    rows.append(",".join([f, c, str(float(x) + 1), y, flux, sid, "x"]))  # the same star twice in (frame, camera)
    (root / "detections.csv").write_text("\n".join([head] + rows) + "\n")
    fast, slow, wf, ws = _detections_both_ways(root)
    assert fast is not None
    for name in ("frame", "camera", "x_px", "y_px", "flux", "star_id"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
    assert np.isnan(fast.flux[1]) and "HIP 00" not in fast.star_id[2]
    assert wf == ws and any("appear twice" in w for w in wf) and any("note" in w for w in wf)


def test_columnar_detections_leave_a_bad_file_to_the_guarded_reader(tmp_path):
    """A cell the guarded reader refuses (an unknown frame, a camera not in session.toml, a centroid off
    the sensor, a NaN) makes the columnar reader give up (None), so the row is named as before."""
    root = tmp_path / "s"
    shutil.copytree(helpers.SAMPLE_SESSION, root)
    text = (root / "detections.csv").read_text()
    first = text.splitlines()[1]
    f, c, x, y = first.split(",")[:4]
    for bad in (first.replace(f"{f},{c}", f"999999,{c}", 1), first.replace(c, "cam9", 1),
                first.replace(x, "1e9", 1), first.replace(y, "nan", 1)):
        (root / "detections.csv").write_text(text.replace(first, bad, 1))
        from factorgraph_cal.io import columnar
        from factorgraph_cal.io import session as sess
        from factorgraph_cal.sky.catalog import load_hipparcos
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            base = sess.read_session(helpers.SAMPLE_SESSION)
        assert columnar.detections(root / "detections.csv", base.cameras, base.frames,
                                   sess._KnownIds(load_hipparcos(), None), lambda m: None, 64) is None
        with pytest.raises(sess.SessionError, match="row 1 "):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sess.read_session(root)
