"""The session side of the IMU (issue 19): ``[imu]`` and ``imu.csv`` / ``imu.parquet`` read and checked,
frames inside the IMU's span, gaps; the turns seen by the gyros and the observability of R_vf_mf;
``fgcal info``'s IMU section. The IMU tables are written here, from exact constant-rate turns between
static stretches that see the Earth rate."""

import dataclasses
import re
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import helpers
from factorgraph_cal.analysis import imu_trajectory as traj
from factorgraph_cal.cli.main import main
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io.imu import check_frames_inside, find_gaps, frame_times_s, measured_rate_hz
from factorgraph_cal.io.model import Frames, utc_seconds_since
from factorgraph_cal.io.session import SessionError, SessionWarning, read_session, write_session
from factorgraph_cal.io.tables import parse_utc

EARTH = traj.EARTH_RATE_RAD_S
LAT_RAD = np.radians(55.75)  # the small session's site
T0 = np.datetime64("2023-10-03T20:15:00", "ns")
RATE_HZ = 100.0
IMU_TOML = """
[imu]
rate_hz = 100.0
ypr_deg = [1.0, -2.0, 3.0]
nominal_sigma_deg = 1.0
gyro_noise_rad_s_sqrt_hz = 5.8e-7
gyro_bias_sigma_rad_s = 4.8e-8
"""
COLUMNS = ("time_utc", "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2")
# static 40 s; 90° about z at 3 °/s; static 40 s; 60° about x at 2 °/s; static 40 s
TWO_AXES = [("static", 40.0), ("turn", (0, 0, 1), 90.0, 30.0), ("static", 40.0), ("turn", (1, 0, 0), 60.0, 30.0),
            ("static", 40.0)]
ONE_AXIS = [("static", 40.0), ("turn", (0, 0, 1), 90.0, 30.0), ("static", 40.0), ("turn", (0, 0, -1), 45.0, 15.0),
            ("static", 40.0)]


def trajectory(segments, rate_hz=RATE_HZ):
    """Exact samples: in a static stretch the Earth rate in MF (R_enu_mfᵀ Ω_enu) and gravity's reaction,
    in a turn the constant rate ``axis · angle / duration``; sample 0 repeats sample 1. Returns the
    sample times (s from T0), gyros, accelerometers and each turn's (angle_rad, axis)."""
    n = int(round(sum(s[-1] for s in segments) * rate_hz))
    gyro, acc = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    omega_enu = EARTH * np.array([0.0, np.cos(LAT_RAD), np.sin(LAT_RAD)])
    R_enu_mf, k, turns = np.eye(3), 1, []
    for seg in segments:
        m = int(round(seg[-1] * rate_hz))
        acc[k:k + m] = R_enu_mf.T @ [0.0, 0.0, 9.81]
        if seg[0] == "static":
            gyro[k:k + m] = R_enu_mf.T @ omega_enu
        else:
            axis, angle = np.array(seg[1], float), np.radians(seg[2])
            gyro[k:k + m] = axis * angle / seg[3]
            R_enu_mf = R_enu_mf @ rotations.exp_so3(axis * angle)
            turns.append((angle, axis))
        k += m
    gyro[0], acc[0] = gyro[1], acc[1]
    return np.arange(n + 1) / rate_hz, gyro, acc, turns


def imu_columns(t_s, gyro, acc):
    times = np.datetime_as_string(T0 + np.round(t_s * 1e9).astype("m8[ns]"), unit="ms")
    return [f"{x}Z" for x in times], gyro, acc


def write_imu_csv(path, times, gyro, acc):
    body = [",".join(COLUMNS)]
    body += [",".join([t, *(repr(float(v)) for v in g), *(repr(float(v)) for v in a)])
             for t, g, a in zip(times, gyro, acc)]
    path.write_text("\n".join(body) + "\n")


def make_session(root, segments=TWO_AXES, frame_s=(10.0, 20.0, 30.0, 170.0), toml=IMU_TOML, table="csv",
                 edit=None):
    """The small test session with frames at T0 + frame_s, an [imu] table and an IMU table of
    ``segments`` (``edit(times, gyro, acc)`` may change its cells first)."""
    base = helpers.make_small_session()
    times = [str(np.datetime_as_string(T0 + np.timedelta64(int(s * 1e9), "ns"), unit="ms")) + "Z" for s in frame_s]
    frames = Frames(frame=base.frames.frame, time_utc=tuple(parse_utc(t)[0] for t in times),
                    exposure_s=base.frames.exposure_s, position=base.frames.position)
    write_session(dataclasses.replace(base, imu=None, frames=frames), root)
    (root / "imu.csv").unlink(missing_ok=True)
    if toml:
        text = (root / "session.toml").read_text()
        if "[imu]" not in text:
            (root / "session.toml").write_text(text + toml)
    times, gyro, acc = imu_columns(*trajectory(segments)[:3])
    times, gyro, acc = list(times), gyro.copy(), acc.copy()
    if edit is not None:
        edit(times, gyro, acc)
    if table == "csv":
        write_imu_csv(root / "imu.csv", times, gyro, acc)
    else:
        cols = {"time_utc": pa.array(times) if table == "parquet-text" else
                pa.array(np.array([t[:-1] for t in times], dtype="datetime64[ns]"), pa.timestamp("ns", tz="UTC"))}
        for j, c in enumerate(COLUMNS[1:4]):
            cols[c] = gyro[:, j]
        for j, c in enumerate(COLUMNS[4:]):
            cols[c] = acc[:, j]
        pq.write_table(pa.table(cols), root / "imu.parquet")
    return root


def read_quietly(root):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = read_session(root)
    return s, [str(w.message) for w in caught if issubclass(w.category, SessionWarning)]


# ============================================================================ reading


def test_a_valid_imu_session_reads_with_its_config_and_times(tmp_path):
    s, warned = read_quietly(make_session(tmp_path / "s"))
    assert warned == []
    imu, c = s.imu, s.imu.config
    assert len(imu) == 180 * 100 + 1 and imu.gyro_rad_s.shape == imu.acc_m_s2.shape == (18001, 3)
    assert (c.rate_hz, c.nominal_sigma_deg, c.gyro_noise_rad_s_sqrt_hz, c.gyro_bias_sigma_rad_s) == (
        100.0, 1.0, 5.8e-7, 4.8e-8)
    # the optional keys' defaults
    assert (c.gyro_bias_instability_rad_s, c.gyro_scale_sigma_ppm, c.time_offset_s, c.time_offset_sigma_s) == (
        0.0, 0.0, 0.0, 0.0)
    assert c.accel_noise_m_s2_sqrt_hz is None and c.accel_bias_sigma_m_s2 is None
    np.testing.assert_allclose(c.R_vf_mf_nominal, rotations.matrix_from_ypr_deg([1.0, -2.0, 3.0]), atol=1e-15)
    # t_s: elapsed seconds since the first sample, exact on the 10 ms grid; canonical times
    assert imu.time_utc[0] == "2023-10-03T20:15:00Z" and imu.time_utc[1] == "2023-10-03T20:15:00.01Z"
    np.testing.assert_allclose(imu.t_s, np.arange(18001) / 100.0, rtol=0, atol=1e-12)
    assert measured_rate_hz(imu) == pytest.approx(100.0, rel=1e-9) and find_gaps(imu) == []
    np.testing.assert_allclose(frame_times_s(s), [10.0, 20.0, 30.0, 170.0], atol=1e-12)
    check_frames_inside(s)  # no error
    with pytest.raises(ValueError):
        imu.t_s[0] = 1.0  # immutable


def test_every_optional_key_is_read(tmp_path):
    toml = IMU_TOML.replace("rate_hz = 100.0", "rate_hz = 100.0\ngyro_bias_instability_rad_s = 1e-9\n"
                            "gyro_scale_sigma_ppm = 3.0\naccel_noise_m_s2_sqrt_hz = 2.0e-4\n"
                            "accel_bias_sigma_m_s2 = 5.0e-4\ntime_offset_s = -0.25\ntime_offset_sigma_s = 0.01")
    toml = toml.replace("ypr_deg = [1.0, -2.0, 3.0]", "quaternion_wxyz = [0.0, 0.0, 0.0, 1.0]")
    s, _ = read_quietly(make_session(tmp_path / "s", toml=toml))
    c = s.imu.config
    assert (c.gyro_bias_instability_rad_s, c.gyro_scale_sigma_ppm, c.accel_noise_m_s2_sqrt_hz,
            c.accel_bias_sigma_m_s2, c.time_offset_s, c.time_offset_sigma_s) == (1e-9, 3.0, 2e-4, 5e-4, -0.25, 0.01)
    np.testing.assert_allclose(c.R_vf_mf_nominal, np.diag([-1.0, -1.0, 1.0]), atol=1e-15)
    np.testing.assert_allclose(frame_times_s(s), [9.75, 19.75, 29.75, 169.75], atol=1e-12)  # IMU − frame clock


@pytest.mark.parametrize("table", ["parquet", "parquet-text"])
def test_parquet_and_csv_give_the_same_imu(tmp_path, table):
    a, _ = read_quietly(make_session(tmp_path / "csv"))
    b, _ = read_quietly(make_session(tmp_path / "pq", table=table))
    assert (tmp_path / "pq" / "imu.parquet").is_file() and not (tmp_path / "pq" / "imu.csv").exists()
    assert a.imu.time_utc == b.imu.time_utc
    for name in ("t_s", "gyro_rad_s", "acc_m_s2"):
        np.testing.assert_array_equal(getattr(a.imu, name), getattr(b.imu, name))
    assert a.imu.config == b.imu.config


def test_the_fast_time_path_agrees_with_parse_utc_and_leap_seconds_count(tmp_path):
    """Spellings the C-speed path takes (space, no zone, trailing zeros) and one it leaves to the row-by-row
    reader (second 60 of the leap second 2016-12-31): canonical strings as parse_utc's, elapsed SI seconds."""
    from factorgraph_cal.io.imu import _times

    fast = ["2016-12-31 23:59:58.500", "2016-12-31T23:59:59.25", "2017-01-01T00:00:00.000000001"]
    canonical, e_ns = _times(fast, "x", "csv", None)
    assert canonical == tuple(parse_utc(t)[0] for t in fast)
    np.testing.assert_array_equal(np.diff(e_ns), [750_000_000, 750_000_001 + 1_000_000_000])  # the leap second
    slow = ["2016-12-31T23:59:59.5Z", "2016-12-31T23:59:60.5Z", "2017-01-01T00:00:00.5Z"]
    canonical, e_ns = _times(slow, "x", "csv", None)
    assert canonical == tuple(slow) and np.diff(e_ns).tolist() == [1_000_000_000, 1_000_000_000]
    np.testing.assert_allclose(utc_seconds_since(slow, slow[:1]), [0.0, 1.0, 2.0], atol=0)


# ============================================================================ invalid sessions


def _sub(key_line, new):
    return IMU_TOML.replace(key_line, new)


def _set_time(i, text):
    def edit(times, gyro, acc):
        times[i] = text
    return edit


def _set_gyro(i, j, value):
    def edit(times, gyro, acc):
        gyro[i, j] = value
    return edit


CASES = [  # (name, make_session kwargs, file, where, expected)
    ("no [imu]", dict(toml=""), "session.toml", "key 'imu'", "required table is missing: the session holds imu.csv"),
    ("rate as text", dict(toml=_sub("rate_hz = 100.0", 'rate_hz = "100"')), "session.toml", "key 'imu.rate_hz'",
     "expected a number in Hz, got '100'"),
    ("rate zero", dict(toml=_sub("rate_hz = 100.0", "rate_hz = 0.0")), "session.toml", "key 'imu.rate_hz'",
     "expected a sample rate > 0 and <= 100000 Hz, got 0"),
    ("noise missing", dict(toml=_sub("gyro_noise_rad_s_sqrt_hz = 5.8e-7\n", "")), "session.toml",
     "key 'imu.gyro_noise_rad_s_sqrt_hz'", "required key is missing"),
    ("negative bias sigma", dict(toml=_sub("= 4.8e-8", "= -4.8e-8")), "session.toml",
     "key 'imu.gyro_bias_sigma_rad_s'", "expected a sigma >= 0"),
    ("sigma 200 deg", dict(toml=_sub("nominal_sigma_deg = 1.0", "nominal_sigma_deg = 200.0")), "session.toml",
     "key 'imu.nominal_sigma_deg'", "expected a sigma of 1e-06 … 180 deg, got 200"),
    ("two orientations", dict(toml=_sub("ypr_deg = [1.0, -2.0, 3.0]", "ypr_deg = [0, 0, 0]\n"
                                        "rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]")), "session.toml", "[imu]",
     "expected exactly one of ypr_deg, quaternion_wxyz, rotation (the nominal R_vf_mf), got ['ypr_deg', 'rotation']"),
    ("no orientation", dict(toml=_sub("ypr_deg = [1.0, -2.0, 3.0]\n", "")), "session.toml", "[imu]",
     "got none"),
    ("quaternion not unit", dict(toml=_sub("ypr_deg = [1.0, -2.0, 3.0]", "quaternion_wxyz = [1.0, 0.1, 0, 0]")),
     "session.toml", "key 'imu.quaternion_wxyz'", "expected a unit quaternion"),
    ("offset sigma negative", dict(toml=IMU_TOML + "time_offset_sigma_s = -1.0\n"), "session.toml",
     "key 'imu.time_offset_sigma_s'", "expected a sigma >= 0"),
    ("a repeated time", dict(edit=_set_time(5, "2023-10-03T20:15:00.040Z")), "imu.csv",
     "row 6 (line 7) column 'time_utc'",
     "expected times strictly increasing, got 2023-10-03T20:15:00.04Z, which repeats row 5 (line 6)"),
    ("a step back", dict(edit=_set_time(100, "2023-10-03T20:14:59Z")), "imu.csv", "row 101 (line 102) column 'time_utc'",
     "which steps back 1.99 s from row 100 (line 101) (2023-10-03T20:15:00.99Z)"),
    # a year-9999 row: 7976 years overflow int64 ns (the elapsed time wrapped and read "steps back 6.5e9 s")
    ("a year-9999 row", dict(edit=_set_time(50, "9999-01-01T00:00:00Z")), "imu.csv",
     "row 51 (line 52) column 'time_utc'", "expected the times of one recording, got 9999-01-01T00:00:00Z, 7975 years "
     "after row 1 (line 2)"),
    ("a row ahead of both neighbours", dict(edit=_set_time(50, "2023-10-03T21:00:00Z")), "imu.csv",
     "row 51 (line 52) column 'time_utc'", "got 2023-10-03T21:00:00Z, after row 50 (line 51) (2023-10-03T20:15:00.49Z) "
     "and before row 52 (line 53) (2023-10-03T20:15:00.51Z): it jumps ahead of both neighbours"),
    # the noise densities and sigmas within what IMUs have (io/imu.py's bounds): 1e-300 made the alignment's
    # system singular (LinAlgError, GTSAM's "Indeterminate linear system"), 1 left the gyros no weight
    ("gyro noise 1e-300", dict(toml=_sub("gyro_noise_rad_s_sqrt_hz = 5.8e-7", "gyro_noise_rad_s_sqrt_hz = 1e-300")),
     "session.toml", "key 'imu.gyro_noise_rad_s_sqrt_hz'",
     "expected a gyro noise density of 1e-10 … 0.01 rad/s/√Hz, got 1e-300"),
    ("gyro noise 1", dict(toml=_sub("gyro_noise_rad_s_sqrt_hz = 5.8e-7", "gyro_noise_rad_s_sqrt_hz = 1.0")),
     "session.toml", "key 'imu.gyro_noise_rad_s_sqrt_hz'", "got 1"),
    ("accel noise 1e-300", dict(toml=IMU_TOML + "accel_noise_m_s2_sqrt_hz = 1e-300\naccel_bias_sigma_m_s2 = 1e-3\n"),
     "session.toml", "key 'imu.accel_noise_m_s2_sqrt_hz'",
     "expected an accelerometer noise density of 1e-08 … 1 m/s²/√Hz, got 1e-300"),
    ("nominal sigma 1e-300", dict(toml=_sub("nominal_sigma_deg = 1.0", "nominal_sigma_deg = 1e-300")), "session.toml",
     "key 'imu.nominal_sigma_deg'", "expected a sigma of 1e-06 … 180 deg, got 1e-300"),
    ("scale sigma 1e-300", dict(toml=IMU_TOML + "gyro_scale_sigma_ppm = 1e-300\n"), "session.toml",
     "key 'imu.gyro_scale_sigma_ppm'", "expected 0 (held) or a sigma of at least 1e-06, got 1e-300"),
    ("a bad time", dict(edit=_set_time(7, "2023-10-03T25:15:00Z")), "imu.csv", "row 8 (line 9) column 'time_utc'",
     "not a valid date and time (hour must be in 0..23)"),
    ("NaN gyro", dict(edit=_set_gyro(41, 1, np.nan)), "imu.csv", "row 42 (line 43) column 'gyro_y_rad_s'",
     "expected a finite number, got nan"),
    ("inf gyro, parquet", dict(edit=_set_gyro(9, 2, np.inf), table="parquet"), "imu.parquet",
     "row 10 column 'gyro_z_rad_s'", "expected a finite number, got inf"),
]


@pytest.mark.parametrize("name,kwargs,file,where,expected", CASES, ids=[c[0] for c in CASES])
def test_an_invalid_imu_is_refused_naming_file_where_and_what(tmp_path, capsys, name, kwargs, file, where, expected):
    root = make_session(tmp_path / "s", **kwargs)
    with pytest.raises(SessionError) as exc:
        read_quietly(root)
    assert exc.value.file == str(root / file) and exc.value.where == where
    assert expected in exc.value.detail
    assert main(["info", str(root)]) == 2
    assert f"{root / file} {where}: " in capsys.readouterr().err


def test_imu_table_without_imu_csv_and_missing_columns(tmp_path):
    root = make_session(tmp_path / "s")
    (root / "imu.csv").unlink()
    with pytest.raises(SessionError, match=r"imu.csv: required table is missing: session.toml has an \[imu\]"):
        read_quietly(root)
    root = make_session(tmp_path / "t")
    text = (root / "imu.csv").read_text().replace(",acc_z_m_s2", ",acc_zz")
    (root / "imu.csv").write_text(text)
    with pytest.raises(SessionError) as exc:
        read_quietly(root)
    assert exc.value.where == "header" and "missing required column(s) acc_z_m_s2" in exc.value.detail
    (root / "imu.csv").write_text(text.splitlines()[0].replace("acc_zz", "acc_z_m_s2") + "\n" + text.splitlines()[1])
    with pytest.raises(SessionError, match="expected at least 2 samples"):
        read_quietly(root)


def test_frames_outside_the_span_warn_at_read_and_exit_2_from_the_check(tmp_path, capsys):
    """The IMU stops at 180 s, the last frame is at 190 s: read_session warns (the cameras alone can be
    calibrated), check_frames_inside and fgcal info refuse it naming the file, its last row and the frame."""
    root = make_session(tmp_path / "s", frame_s=(10.0, 20.0, 30.0, 190.0))
    s, warned = read_quietly(root)
    assert len(warned) == 1 and "the IMU-alignment step will refuse this session" in warned[0]
    with pytest.raises(SessionError) as exc:
        check_frames_inside(s)
    assert exc.value.file == str(root / "imu.csv") and exc.value.where == "row 18001 (line 18002)"
    assert ("the IMU's samples end at 2023-10-03T20:18:00Z, before frame 10 (frames.csv row 4, "
            "2023-10-03T20:18:10Z); expected every frame inside the IMU's time span") in exc.value.detail
    assert main(["info", str(root)]) == 2
    out, err = capsys.readouterr()
    assert "  frames    1 of 4 OUTSIDE the IMU's time span" in out
    assert f"fgcal: error: {root / 'imu.csv'} row 18001 (line 18002): the IMU's samples end" in err
    # a frame before the first sample, once the clock offset is applied
    root = make_session(tmp_path / "t", toml=IMU_TOML + "time_offset_s = -25.0\n")
    with pytest.raises(SessionError, match=r"row 1 \(line 2\): the IMU's samples begin at 2023-10-03T20:15:00Z, "
                                           r"after frame 0 .* \(2 frames in all\).*time_offset_s = -25"):
        check_frames_inside(read_quietly(root)[0])


def test_a_gap_is_valid_and_reported_with_where_and_how_long(tmp_path, capsys):
    root = make_session(tmp_path / "s")  # then 0.30 s without samples in the first position (rows 1002 … 1031)
    times, gyro, acc = imu_columns(*trajectory(TWO_AXES)[:3])
    times = list(times)
    keep = np.ones(len(times), bool)
    keep[1001:1031] = False
    write_imu_csv(root / "imu.csv", [t for t, k in zip(times, keep) if k], gyro[keep], acc[keep])
    s, warned = read_quietly(root)
    assert len(warned) == 1
    assert re.search(r"1 gap\(s\) longer than 5 sample periods \(0.05 s\), 0.31 s in all: the first before row 1002 "
                     r"\(line 1003\) \(2023-10-03T20:15:10Z … 2023-10-03T20:15:10.31Z, 0.31 s\)", warned[0]), warned[0]
    assert [(g.row, g.duration_s) for g in find_gaps(s.imu)] == [(1001, pytest.approx(0.31))]
    assert main(["info", str(root)]) == 0
    assert "  gaps      1 longer than 5 periods (0.05 s), 0.31 s in all; the longest 0.31 s before row 1002" \
        in capsys.readouterr().out


# ============================================================================ turns and observability


def test_turns_are_found_with_their_angle_and_axis():
    """Exact constant rates: a turn's samples all hold ω = axis·θ/T, so Π Exp(ω Δt) = Exp(axis θ) up to
    rounding (~1e-12 rad); a static sample wrongly counted in would add the Earth rate over 10 ms (0.15″).
    Hence 0.01° (36″) holds with a wide margin."""
    t, gyro, acc, turns = trajectory(TWO_AXES)
    tr = traj.analyze(t, gyro, acc)
    assert len(tr.positions) == 3 and len(tr.turns) == 2 and tr.moving_before_s == tr.moving_after_s == 0.0
    for found, (angle, axis) in zip(tr.turns, turns):
        assert abs(np.degrees(found.angle_rad - angle)) < 0.01
        assert np.degrees(np.arccos(np.clip(found.axis_mf @ axis, -1, 1))) < 0.01
        np.testing.assert_allclose(found.R_mf0_mf1, rotations.exp_so3(axis * angle), atol=1e-9)
    assert [round(x.start_s, 6) for x in tr.turns] == [40.0, 110.0] and tr.turns[0].duration_s == pytest.approx(30)
    for p in tr.positions:  # the static floor: the Earth rate
        assert np.linalg.norm(p.omega_mf_rad_s) == pytest.approx(EARTH, rel=1e-9)
        assert np.linalg.norm(p.f_mf_m_s2) == pytest.approx(9.81)
    assert np.degrees(tr.turns[0].peak_rate_rad_s) == pytest.approx(3.0)
    assert tr.observability.verdict == "observable" and tr.observability.separation_deg == pytest.approx(90.0)


def test_observability_one_axis_two_axes_no_turn():
    one = traj.analyze(*trajectory(ONE_AXIS)[:2]).observability
    assert one.verdict == "one axis" and not one.observable
    np.testing.assert_allclose(one.weak_axis_mf, [0, 0, 1], atol=1e-9)
    assert "about one axis only; the rotation about (+0.0000, +0.0000, +1.0000) (MF)" in one.describe()
    two = traj.analyze(*trajectory(TWO_AXES)[:2]).observability
    assert two.observable and two.relative_strength > 0.3
    none = traj.analyze(*trajectory([("static", 60.0)])[:2])
    assert len(none.positions) == 1 and none.turns == () and none.observability.verdict == "no turn"
    # two axes only 5° apart are one axis for the verdict (the component along them is barely seen)
    near = [("static", 20.0), ("turn", (0, 0, 1), 90.0, 30.0), ("static", 20.0),
            ("turn", (np.sin(np.radians(5)), 0, np.cos(np.radians(5))), 90.0, 30.0), ("static", 20.0)]
    assert traj.analyze(*trajectory(near)[:2]).observability.verdict == "one axis"


def test_noisy_gyros_still_give_the_turns():
    """A navigation gyro's white noise (5.8e-7 rad/s/√Hz at 100 Hz: 5.8e-6 rad/s per sample) leaves the
    positions and turns as they are: the angle to ~N√T ≈ 3e-6 rad."""
    t, gyro, acc, turns = trajectory(TWO_AXES)
    rng = np.random.default_rng(3)
    noisy = gyro + rng.normal(0, 5.8e-7 * np.sqrt(RATE_HZ), gyro.shape)
    tr = traj.analyze(t, noisy, acc, static_rate_rad_s=traj.static_threshold_rad_s(5.8e-7))
    assert len(tr.turns) == 2
    for found, (angle, axis) in zip(tr.turns, turns):
        assert abs(np.degrees(found.angle_rad - angle)) < 0.01


# ============================================================================ fgcal info


def test_info_prints_the_imu_section(tmp_path, capsys):
    root = make_session(tmp_path / "s")
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert ("imu         18001 samples, 100 Hz nominal, 100 Hz measured (median), 2023-10-03T20:15:00Z … "
            "2023-10-03T20:18:00Z (3.0 min)") in out
    assert "  nominal   R_vf_mf ψ, ϑ, γ = 1.00, -2.00, 3.00 deg (σ 1°), time offset 0 s" in out
    assert "  gaps      none longer than 5 periods (0.05 s)" in out
    assert "  frames    all 4 inside the IMU's time span" in out
    assert "  positions 3 static (|ω| < 0.10 °/s over 1 s;" in out
    assert re.search(r"    P1 +0\.00 … +39\.\d\d s \( +39\.\d\d s\), \|ω\| 15\.04 °/h, \|f\| 9\.8100 m/s²", out), out
    assert "  turns     2 (angle about the axis in MF, from the gyros)" in out
    assert "    T1     90.0000° about (+0.0000, +0.0000, +1.0000), 40.00 … 70.00 s (30.00 s), peak 3.000 °/s" in out
    assert "    T2     60.0000° about (+1.0000, +0.0000, +0.0000), 110.00 … 140.00 s (30.00 s), peak 2.000 °/s" in out
    assert "  R_vf_mf   observable: 2 turns about axes up to 90.0° apart" in out
    root = make_session(tmp_path / "one", segments=ONE_AXIS, frame_s=(10.0, 20.0, 30.0, 160.0))
    assert main(["info", str(root)]) == 0
    assert "  R_vf_mf   poorly observable: 2 turn(s) about one axis only" in capsys.readouterr().out


def test_a_csv_the_fast_reader_declines_still_names_the_line(tmp_path):
    """A blank line (or quotes, a BOM, spaces in the header) sends imu.csv to the guarded reader: the same
    Imu, and the rows still named with their file lines."""
    root = make_session(tmp_path / "s")
    plain = read_quietly(root)[0].imu
    lines = (root / "imu.csv").read_text().splitlines()
    (root / "imu.csv").write_text("\n".join(lines[:4] + [""] + lines[4:]) + "\n")
    careful = read_quietly(root)[0].imu
    assert careful.time_utc == plain.time_utc and careful.where(5) == "row 6 (line 8)"
    np.testing.assert_array_equal(careful.t_s, plain.t_s)
    np.testing.assert_array_equal(careful.gyro_rad_s, plain.gyro_rad_s)
    lines[6] = lines[6].replace("20:15:00.050Z", "20:15:00.040Z")
    (root / "imu.csv").write_text("\n".join(lines[:4] + [""] + lines[4:]) + "\n")
    with pytest.raises(SessionError, match=r"row 6 \(line 8\) column 'time_utc': expected times strictly increasing"):
        read_quietly(root)
