"""Issue 25, the session format of a night on which the rig changes: frames.csv ``temperature_c``,
temperatures.csv (per camera, ruling over frames.csv where it lists a cell), ``[[camera]] time_offset_s``
and ``time_offset_sigma_s``; read back, interpolated, written, refused when bad (one line, exit 2, the
file and row or key named), summarized by ``fgcal info``; sessions without them read as before."""

from __future__ import annotations

import shutil
import tomllib
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import helpers
from factorgraph_cal.cli import main
from factorgraph_cal.io.session import SessionError, SessionWarning, Temperatures, read_session, write_session

TOL_K = 1e-12  # kelvin: interpolated temperatures are exact up to double rounding
# valid_session's frames: 0, 1, 2 one second apart from 20:15:07.25, frame 10 at 20:20:00 (292.75 s)
T10_S = 292.75


def session_copy(tmp_path: Path, name: str = "s") -> Path:
    return Path(shutil.copytree(helpers.VALID_SESSION, tmp_path / name))


def set_frame_temperatures(root: Path, cells: list[str]) -> None:
    """Add frames.csv's temperature_c column, one cell per row (as text: '' is empty)."""
    p = root / "frames.csv"
    lines = p.read_text(encoding="utf-8").splitlines()
    assert len(lines) == len(cells) + 1
    out = [lines[0] + ",temperature_c"] + [f"{row},{cell}" for row, cell in zip(lines[1:], cells)]
    p.write_text("\n".join(out) + "\n", encoding="utf-8", newline="")


def put_temperatures(root: Path, rows: list[tuple]) -> None:
    text = "frame,camera,temperature_c\n" + "".join(f"{f},{c},{t}\n" for f, c, t in rows)
    (root / "temperatures.csv").write_text(text, encoding="utf-8", newline="")


def edit_camera(root: Path, camera_id: str, lines: str) -> None:
    p = root / "session.toml"
    text = p.read_text(encoding="utf-8")
    anchor = f'id = "{camera_id}"\n'
    assert anchor in text
    p.write_text(text.replace(anchor, anchor + lines, 1), encoding="utf-8", newline="")


def read_quietly(root: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_session(root)


def error_line(argv, capsys) -> str:
    """fgcal in-process: exit 2 and exactly one line ``fgcal: error: …`` on stderr."""
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("fgcal: warning:")]
    assert rc == 2, (rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("fgcal: error: "), err
    return lines[0]


# ============================================================================ old sessions


def test_a_session_without_temperatures_reads_as_before():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning about unknown columns or keys
        s = read_session(helpers.VALID_SESSION)
    assert s.frames.temperature_c is None and s.temperatures is None
    assert s.rig_temperature_c() is None and s.temperature_note() is None and s.temperature_interpolated() is None
    assert all(c.time_offset_s == 0.0 and c.time_offset_sigma_s is None for c in s.cameras)
    assert s.truth.rig() is None


def test_temperature_c_is_a_known_column_of_frames_csv(tmp_path):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["12.5", "12.25", "12.0", "4.0"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # today's "unknown column(s) temperature_c ignored" would raise
        s = read_session(root)
    assert s.frames.temperature_c.dtype == np.float64
    np.testing.assert_array_equal(s.frames.temperature_c, [12.5, 12.25, 12.0, 4.0])
    T = s.rig_temperature_c()
    assert T.shape == (4, 3)  # (frames, cameras)
    np.testing.assert_array_equal(T, np.repeat([[12.5], [12.25], [12.0], [4.0]], 3, axis=1))
    assert not s.temperature_interpolated().any()


# ============================================================================ read back and write


def test_written_temperatures_and_time_offsets_read_back_and_rewrite_byte_identically(tmp_path):
    base = helpers.make_small_session()
    frames = replace(base.frames, temperature_c=np.array([10.0, np.nan, 9.0, 4.5]))
    cams = list(base.cameras)
    cams[1] = replace(cams[1], time_offset_s=0.025, time_offset_sigma_s=0.01)
    cams[2] = replace(cams[2], time_offset_s=-0.04)
    temps = Temperatures([1, 10], ["cam2", "cam_3"], [9.75, 5.5])
    s = replace(base, frames=frames, cameras=tuple(cams), temperatures=temps)
    for fmt in ("csv", "parquet"):
        a = write_session(s, tmp_path / f"a-{fmt}", table_format=fmt)
        r = read_session(a)
        np.testing.assert_array_equal(r.frames.temperature_c, [10.0, np.nan, 9.0, 4.5])  # NaN as read
        assert [c.time_offset_s for c in r.cameras] == [0.0, 0.025, -0.04]
        assert [c.time_offset_sigma_s for c in r.cameras] == [None, 0.01, None]
        assert r.temperatures.frame.tolist() == [1, 10] and r.temperatures.camera.tolist() == ["cam2", "cam_3"]
        np.testing.assert_array_equal(r.temperatures.temperature_c, [9.75, 5.5])
        b = write_session(r, tmp_path / f"b-{fmt}", table_format=fmt)
        assert helpers.same_tree(a, b)
    text = (tmp_path / "a-csv" / "frames.csv").read_text()
    assert text.splitlines()[0] == "frame,time_utc,exposure_s,position,temperature_c"
    assert text.splitlines()[2].endswith(",")  # the NaN written as an empty cell
    cams_written = tomllib.loads((tmp_path / "a-csv" / "session.toml").read_text())["camera"]
    assert [(c.get("time_offset_s"), c.get("time_offset_sigma_s")) for c in cams_written] == [
        (None, None), (0.025, 0.01), (-0.04, None)]  # the defaults are not written: old sessions stay as they were


# ============================================================================ interpolation and precedence


def test_missing_temperatures_are_interpolated_linearly_in_time_and_held_beyond_the_ends(tmp_path):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["12.0", "", "nan", "4.0"])  # frames at t = 0, 1, 2, 292.75 s
    s = read_quietly(root)
    T = s.rig_temperature_c()
    expected = [12.0, 12.0 - 8.0 * 1 / T10_S, 12.0 - 8.0 * 2 / T10_S, 4.0]
    np.testing.assert_allclose(T[:, 0], expected, rtol=0, atol=TOL_K)
    assert np.isfinite(T).all() and (T[:, 1] == T[:, 0]).all() and (T[:, 2] == T[:, 0]).all()
    np.testing.assert_array_equal(s.temperature_interpolated()[:, 0], [False, True, True, False])
    assert "2 of 4 frames interpolated" in s.temperature_note()

    root2 = session_copy(tmp_path, "ends")
    set_frame_temperatures(root2, ["", "10.0", "9.0", ""])  # nothing recorded before frame 1, after frame 2
    T2 = read_quietly(root2).rig_temperature_c()
    np.testing.assert_allclose(T2[:, 0], [10.0, 10.0, 9.0, 9.0], rtol=0, atol=TOL_K)


def test_temperatures_csv_rules_where_it_lists_a_cell_and_frames_csv_fills_the_rest(tmp_path):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["10.0", "", "9.0", "5.0"])
    put_temperatures(root, [(0, "cam2", 11.0), (10, "cam2", 6.0), (1, "cam_3", 7.5), (2, "cam_3", "")])
    s = read_quietly(root)
    T = s.rig_temperature_c()
    np.testing.assert_allclose(T[:, 0], [10.0, 9.5, 9.0, 5.0], rtol=0, atol=TOL_K)  # cam1: frames.csv
    # cam2: its own at frames 0 and 10, frames.csv's at frame 2, frame 1 interpolated between 11.0 (0 s) and 9.0 (2 s)
    np.testing.assert_allclose(T[:, 1], [11.0, 10.0, 9.0, 6.0], rtol=0, atol=TOL_K)
    # cam_3: its own at frame 1; its empty cell at frame 2 lists nothing: frames.csv's 9.0
    np.testing.assert_allclose(T[:, 2], [10.0, 7.5, 9.0, 5.0], rtol=0, atol=TOL_K)
    np.testing.assert_array_equal(s.temperature_interpolated(), [[0, 0, 0], [1, 1, 0], [0, 0, 0], [0, 0, 0]])
    note = s.temperature_note()
    assert note.startswith("temperature per camera: cam1 10.00 … 5.00 °C") and "cam2 11.00 … 6.00 °C" in note, note


def test_temperatures_csv_alone_gives_each_camera_its_own(tmp_path):
    root = session_copy(tmp_path)
    rows = [(f, cam, 20.0 - f - j) for f in (0, 1, 2, 10) for j, cam in enumerate(("cam1", "cam2", "cam_3"))]
    put_temperatures(root, rows)
    s = read_quietly(root)
    assert s.frames.temperature_c is None
    np.testing.assert_array_equal(s.rig_temperature_c(), [[20 - f - j for j in range(3)] for f in (0, 1, 2, 10)])


def test_a_constant_temperature_is_read_and_said_to_be_constant(tmp_path):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["8.0", "8.0", "", "8.0"])
    s = read_quietly(root)  # not an error of the reader: the calibration decides
    np.testing.assert_array_equal(s.rig_temperature_c(), np.full((4, 3), 8.0))
    note = s.temperature_note()
    assert "constant: nothing to fit a temperature model to" in note and "1 of 4 frames interpolated" in note, note


def test_the_note_gives_the_range_and_the_rate_in_kelvin_per_hour(tmp_path):
    root = session_copy(tmp_path)
    # 12 → 4 °C over 292.75 s: −8 K / (292.75 / 3600 h) = −98.38 K/h; the least-squares line through four
    # points on a line is the line
    set_frame_temperatures(root, [str(12.0 - 8.0 * t / T10_S) for t in (0.0, 1.0, 2.0, T10_S)])
    note = read_quietly(root).temperature_note()
    assert note == f"temperature 12.00 … 4.00 °C, {-8.0 / (T10_S / 3600):+.2f} K/h; recorded in all 4 frames", note


# ============================================================================ bad input


@pytest.mark.parametrize("frames_cells, temperatures, camera_lines, file, where, reason", [
    (["10.0", "warm", "9.0", "8.0"], None, None, "frames.csv", "row 2 (line 3) column 'temperature_c'",
     "expected a temperature in °C within -100 … 100 (or an empty cell), got 'warm'"),
    (["", "nan", " ", "NaN"], None, None, "frames.csv", "column 'temperature_c'",
     "expected at least one temperature in °C, but every cell is empty or NaN"),
    (["10.0", "9.0", "150", "8.0"], None, None, "frames.csv", "row 3 (line 4) column 'temperature_c'",
     "within -100 … 100"),
    (["10.0", "9.0", "8.0", "-273.15"], None, None, "frames.csv", "row 4 (line 5) column 'temperature_c'",
     "within -100 … 100"),
    (["10.0", "9.0", "8.0", "inf"], None, None, "frames.csv", "row 4 (line 5) column 'temperature_c'",
     "got inf"),
    (None, [(0, "cam1", "cold")], None, "temperatures.csv", "row 1 (line 2) column 'temperature_c'",
     "expected a temperature in °C"),
    (None, [(0, "cam1", ""), (1, "cam2", "nan")], None, "temperatures.csv", "column 'temperature_c'",
     "every cell is empty or NaN"),
    (["10.0", "9.0", "8.0", "7.0"], [(0, "cam1", 5.0), (7, "cam1", 5.0)], None, "temperatures.csv",
     "row 2 (line 3) column 'frame'", "frame 7 is not in frames.csv"),
    (["10.0", "9.0", "8.0", "7.0"], [(0, "cam9", 5.0)], None, "temperatures.csv", "row 1 (line 2) column 'camera'",
     "camera 'cam9' is not defined in session.toml (cameras: cam1, cam2, cam_3)"),
    (["10.0", "9.0", "8.0", "7.0"], [(0, "cam2", 5.0), (1, "cam2", 5.0), (0, "cam2", 6.0)], None,
     "temperatures.csv", "row 3 (line 4) column 'camera'", "frame 0 camera cam2 is listed twice: already at row 1 (line 2)"),
    (["10.0", "9.0", "8.0", "7.0"], [(0, "cam2", 101.0)], None, "temperatures.csv",
     "row 1 (line 2) column 'temperature_c'", "within -100 … 100"),
    (None, [(0, "cam1", 5.0), (1, "cam2", 6.0)], None, "temperatures.csv", "column 'camera'",
     "no temperature for camera(s) cam_3, and frames.csv has no temperature_c column"),
    (None, None, "time_offset_s = 1.5\n", "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_s'",
     "time_offset_s = 1.5 is beyond ±1 s"),
    (None, None, "time_offset_s = -2.0\n", "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_s'",
     "time_offset_s = -2 is beyond ±1 s"),
    (None, None, 'time_offset_s = "25 ms"\n', "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_s'",
     "expected a number in s"),
    (None, None, "time_offset_s = nan\n", "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_s'",
     "expected a finite number"),
    (None, None, "time_offset_sigma_s = 0.0\n", "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_sigma_s'",
     "expected a sigma of the time offset > 0"),
    (None, None, "time_offset_sigma_s = -0.01\n", "session.toml",
     "[[camera]] #2 ('cam2') key 'time_offset_sigma_s'", "> 0"),
    (None, None, "time_offset_sigma_s = inf\n", "session.toml", "[[camera]] #2 ('cam2') key 'time_offset_sigma_s'",
     "expected a finite number"),
], ids=["text", "all-empty", "150C", "absolute-zero", "inf", "csv-text", "csv-all-empty", "unknown-frame",
        "unknown-camera", "twice", "csv-101C", "camera-without", "offset-1.5s", "offset-2s", "offset-text",
        "offset-nan", "sigma-0", "sigma-negative", "sigma-inf"])
def test_bad_temperatures_and_time_offsets_are_one_line_exit_2_naming_file_row_or_key(
        tmp_path, capsys, frames_cells, temperatures, camera_lines, file, where, reason):
    root = session_copy(tmp_path)
    if frames_cells is not None:
        set_frame_temperatures(root, frames_cells)
    if temperatures is not None:
        put_temperatures(root, temperatures)
    if camera_lines is not None:
        edit_camera(root, "cam2", camera_lines)
    line = error_line(["info", str(root)], capsys)
    assert f"{root / file} {where}: " in line, line
    assert reason in line, line
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SessionError):
            read_session(root)


def test_temperatures_parquet_is_read_as_the_csv(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["10.0", "", "9.0", "5.0"])
    pq.write_table(pa.table({"frame": [1, 10], "camera": ["cam2", "cam2"], "temperature_c": [float("nan"), 7.0]}),
                   root / "temperatures.parquet")  # a NaN lists nothing
    s = read_quietly(root)
    np.testing.assert_allclose(s.rig_temperature_c()[:, 1], [10.0, 9.5, 9.0, 7.0], rtol=0, atol=TOL_K)


def test_a_session_built_in_code_with_a_camera_lacking_any_temperature_is_refused_by_name():
    base = helpers.make_small_session()
    s = replace(base, temperatures=Temperatures([0], ["cam2"], [5.0]))
    with pytest.raises(ValueError, match="camera 'cam1' has no temperature in any frame"):
        s.rig_temperature_c()


# ============================================================================ fgcal info


def test_info_shows_the_temperature_range_rate_and_the_time_offset_priors(tmp_path, capsys):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, [str(12.0 - 8.0 * t / T10_S) for t in (0.0, 1.0, 2.0)] + [""])
    edit_camera(root, "cam2", "time_offset_s = 0.025\ntime_offset_sigma_s = 0.01\n")
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    # the three recorded frames lie on the line 12 − 8 t / 292.75 s: its slope, −98.38 K/h; frame 10 is held
    assert f"temperature 12.00 … {12.0 - 16.0 / T10_S:.2f} °C, {-8.0 / T10_S * 3600:+.2f} K/h; 1 of 4 frames " \
           "interpolated" in out, out
    assert "from frames.csv temperature_c; a missing cell is interpolated linearly in time per camera, held " \
           "constant beyond the ends" in out
    assert ("time offset prior (mid-exposure − frame time): cam1 +0.0 ms (σ: the calibration's default), "
            "cam2 +25.0 ms ± 10.0 ms, cam_3 +0.0 ms (σ: the calibration's default)") in out, out


def test_info_shows_each_camera_where_temperatures_csv_differs(tmp_path, capsys):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["10.0", "9.0", "8.0", "5.0"])
    put_temperatures(root, [(f, "cam2", t) for f, t in ((0, 11.0), (1, 10.0), (2, 9.0), (10, 6.0))])
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "temperature per camera: cam1 10.00 … 5.00 °C" in out
    assert "from frames.csv temperature_c and temperatures.csv (temperatures.csv rules where it lists a camera)" in out
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("  cam") and "°C" in ln}
    assert "6.00 …   11.00 °C" in lines["cam2"] and "4 of 4 recorded" in lines["cam2"], lines
    assert "5.00 …   10.00 °C" in lines["cam1"], lines


def test_info_says_a_constant_temperature(tmp_path, capsys):
    root = session_copy(tmp_path)
    set_frame_temperatures(root, ["8.0", "8.0", "8.0", "8.0"])
    assert main(["info", str(root)]) == 0
    assert ("temperature 8.00 °C in every frame, constant: nothing to fit a temperature model to"
            in capsys.readouterr().out)


def test_unknown_columns_of_temperatures_csv_are_warned_about(tmp_path):
    root = session_copy(tmp_path)
    (root / "temperatures.csv").write_text("frame,camera,temperature_c,sensor\n0,cam1,5.0,a\n0,cam2,5.0,a\n"
                                           "0,cam_3,5.0,b\n", encoding="utf-8")
    with pytest.warns(SessionWarning, match="temperatures.csv: unknown column"):
        s = read_session(root)
    assert s.rig_temperature_c().shape == (4, 3)
