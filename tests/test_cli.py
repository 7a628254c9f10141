"""The fgcal command line."""

import os
import subprocess
import sys

import pytest

import helpers
from factorgraph_cal.cli import main
from factorgraph_cal.io.session import read_session


@pytest.fixture(scope="module")
def sample_calibration(tmp_path_factory):
    """The sample session calibrated here (data/sample-session-calibration is an output, not committed)."""
    out = tmp_path_factory.mktemp("cli") / "sample-session-calibration"
    assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet"]) == 0
    return out


def test_info_on_the_format_example(capsys):
    assert main(["info", str(helpers.VALID_SESSION)]) == 0
    out = capsys.readouterr().out
    assert "cameras     3 (reference: cam1)" in out
    assert "frames      4, 2023-10-03T20:15:07.25Z … 2023-10-03T20:20:00Z (4.9 min), 2 positions" in out
    assert "detections  24, identified 20 (83.3 %)" in out
    # per camera: 8 detections, 6 or 7 identified; magnitudes from stars.csv / Hipparcos Hp
    assert "cam1                8      75.0 %" in out


def test_console_script_and_module_agree():
    """The installed ``fgcal`` entry point (beside this interpreter) and ``python -m factorgraph_cal``
    print the same ``info`` and the same help."""
    import shutil
    from pathlib import Path

    fgcal = shutil.which("fgcal", path=str(Path(sys.executable).parent)) or shutil.which("fgcal")
    assert fgcal, "the fgcal console script is not installed (pip install -e .)"
    for args in (["info", str(helpers.VALID_SESSION)], ["--help"]):
        a = subprocess.run([sys.executable, "-m", "factorgraph_cal", *args], capture_output=True, text=True)
        b = subprocess.run([fgcal, *args], capture_output=True, text=True)
        assert a.returncode == 0 and b.returncode == 0, (a.stderr, b.stderr)
        assert a.stdout == b.stdout and len(a.stdout) > 100
    assert "info" in a.stdout


def test_missing_directory_is_bad_input(capsys, tmp_path):
    assert main(["info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fgcal: error: ") and "expected a session directory" in err


def test_info_reports_eop_from_the_tables_or_why_not(capsys, tmp_path):
    import shutil

    root = shutil.copytree(helpers.VALID_SESSION, tmp_path / "s")
    toml = (root / "session.toml").read_text()
    toml = toml.replace("[earth_orientation]\ndut1_s = 0.0115\nxp_arcsec = 0.3\nyp_arcsec = 0.329\n", "")
    (root / "session.toml").write_text(toml)
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "EOP         astropy bundled IERS-B (final): UT1−UTC +0.0115" in out  # IERS value for 2023-10-03
    for name in ("frames.csv", "imu.csv"):
        (root / name).write_text((root / name).read_text().replace("2023-10-03", "2035-10-03"))
    assert main(["info", str(root)]) == 0
    assert "EOP         NOT AVAILABLE: time 2035-10-03" in capsys.readouterr().out


def test_info_on_the_sample_session_shows_the_paper_preset(capsys):
    """fgcal info on data/sample-session: 3 cameras, 138 frames over 29 min, stars per camera, Hp ≤ 6.8,
    all optical axes within 50° of the zenith (the paper preset's promises)."""
    import re

    assert main(["info", str(helpers.SAMPLE_SESSION)]) == 0
    out = capsys.readouterr().out
    assert "cameras     3 (reference: cam1)" in out
    assert "frames      138, 2023-10-03T19:00:00Z … 2023-10-03T19:29:00Z (29.0 min), 3 positions" in out
    per_cam = re.findall(r"^  (cam\d)\s+(\d+)\s+100\.0 %\s+([\d.]+)\s+138\s+(-?[\d.]+) … ([\d.]+)$", out, re.M)
    assert [c[0] for c in per_cam] == ["cam1", "cam2", "cam3"]
    assert sum(int(c[1]) for c in per_cam) == len(read_session(helpers.SAMPLE_SESSION).detections.frame)
    assert all(float(c[4]) <= 6.8 for c in per_cam)  # the preset's magnitude limit
    axes = re.findall(r"^  (cam\d)\s+([\d.]+)° …\s+([\d.]+)°$", out, re.M)
    assert len(axes) == 3 and all(float(hi) < 50.0 for _, _, hi in axes)


def test_outputs_never_land_on_or_inside_their_inputs(tmp_path, capsys):
    """Every command that writes refuses, before any work, an output that is one of its inputs or lies
    inside an input session (exit 2, the path named); the inputs stay byte for byte as they were."""
    import hashlib
    import shutil

    s = tmp_path / "s"
    shutil.copytree(helpers.SAMPLE_SESSION, s)
    img = tmp_path / "img"
    shutil.copytree(helpers.SAMPLE_IMAGES, img)
    cal = tmp_path / "cal"
    cal.mkdir()
    results = cal / "results.json"
    results.write_text('{"format": "factorgraph-cal-results/1"}')  # never read: refused before

    def digest():
        return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(tmp_path.rglob("*")) if p.is_file()}

    before = digest()
    cases = [
        (["attitude", str(s), "--calibration", str(results), "-o", str(s / "frames.csv")], "lies inside the input"),
        (["attitude", str(s), "--calibration", str(results), "-o", str(results)], "is the input"),
        (["study", str(s), "--calibration", str(results), "-o", str(s / "study")], "lies inside the input"),
        (["calibrate", str(s), "-o", str(s / "cal")], "lies inside the input"),
        (["calibrate", str(s), "-o", str(tmp_path / "out"), "--rrd", str(s / "x.rrd")], "lies inside the input"),
        (["calibrate", str(s), "-o", str(tmp_path / "out"), "--rrd", str(tmp_path)], "names a directory"),
        (["detect", str(img), "-o", str(img / "images" / "new")], "lies inside the input"),
        (["batch", str(s), "-o", str(s)], "lies inside the input"),  # DIR/s lands inside s
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and argv[argv.index("-o") + 1] in err or "--rrd" in argv, (argv, err)
        assert message in err, (argv, err)
    assert digest() == before
    assert not (tmp_path / "out").exists()


def test_sigterm_during_calibrate_leaves_nothing_half_written(tmp_path):
    """SIGTERM (a scheduler's kill) at several moments of ``fgcal calibrate … --rrd``: the run either
    finishes (exit 0, all outputs) or stops as Ctrl-C does (exit 130) and leaves no output and no staging
    file — or, while Python itself still starts (before fgcal's handler), dies of the signal with nothing
    written yet; at least one of the moments must interrupt a running fgcal (130)."""
    import signal
    import time

    interrupted = 0
    for k, delay in enumerate((2.5, 4.0, 5.5)):
        out, rrd = tmp_path / f"out{k}", tmp_path / f"rec{k}.rrd"
        p = subprocess.Popen([sys.executable, "-m", "factorgraph_cal", "calibrate", str(helpers.SAMPLE_SESSION),
                              "-o", str(out), "--rrd", str(rrd), "--quiet"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=120)
        leftovers = [x.name for x in tmp_path.iterdir() if x.name.startswith(".")]
        assert leftovers == [], (delay, leftovers)
        if p.returncode == 130:
            interrupted += 1
            assert "interrupted" in err and "Traceback" not in err, err
            assert not out.exists() and not rrd.exists()
        elif p.returncode == -signal.SIGTERM:
            # killed before fgcal's handler was in place (the interpreter starting: nothing begun) or after it
            # was gone (the interpreter exiting, the run done: every output whole, no staging left)
            if out.exists():
                assert (out / "results.json").is_file() and rrd.is_file(), (delay, sorted(os.listdir(out)))
                assert not [x for x in os.listdir(out) if x.startswith(".fgcal-stage")], delay
            else:
                assert not rrd.exists()
        else:
            assert p.returncode == 0, err
            assert (out / "results.json").is_file() and rrd.is_file()
    assert interrupted >= 1


@pytest.mark.parametrize("argv", [
    ["detect", str(helpers.SAMPLE_IMAGES), "--k-sigma", "0"],
    ["detect", str(helpers.SAMPLE_IMAGES), "--k-sigma", "nan"],
    ["detect", str(helpers.SAMPLE_IMAGES), "--matched-filter-sigma-px", "-2"],
    ["detect", str(helpers.SAMPLE_IMAGES), "--matched-filter-sigma-px", "1e6"],
    ["detect", str(helpers.SAMPLE_IMAGES), "--max-centroids", "2"],
    ["simulate", "never-written", "--seed", "-1"],
    ["montecarlo", "--runs", "1"],
])
def test_out_of_range_options_are_refused_by_name(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert f"argument {argv[-2]}: expected" in capsys.readouterr().err


def test_damaged_calibration_outputs_are_named(sample_calibration, tmp_path, capsys):
    """attitude and report on a damaged results.json / residuals.csv: exit 2 with the file and the key or
    row, never a traceback (the committed sample calibration, copied and damaged one way per case)."""
    import json
    import shutil

    good = sample_calibration
    base = json.loads((good / "results.json").read_text())
    cam0 = base["cameras"][0]
    cases = {
        "top_level_list": ([1, 2], "key (top level): expected a JSON object"),
        "no_cameras": ({k: v for k, v in base.items() if k != "cameras"}, "key 'cameras': expected it to be present"),
        "empty_cameras": ({**base, "cameras": []}, "key 'cameras': expected a non-empty list"),
        "rotation_text": ({**base, "cameras": [{**cam0, "rotation": "abc"}] + base["cameras"][1:]},
                          "key 'cameras'[0].rotation: expected a rotation"),
        "focal_text": ({**base, "cameras": [{**cam0, "focal_length_mm": "x"}] + base["cameras"][1:]},
                       "key 'cameras'[0].focal_length_mm: expected a finite number in [0.001, 100000]"),
        "focal_huge": ({**base, "cameras": [{**cam0, "focal_length_mm": 1e300}] + base["cameras"][1:]},
                       "key 'cameras'[0].focal_length_mm: expected a finite number in [0.001, 100000]"),
        "duplicate_ids": ({**base, "cameras": [cam0, cam0] + base["cameras"][2:]},
                          "key 'cameras'[1].id: expected a camera id not used before"),
        "no_ypr": ({**base, "cameras": [{k: v for k, v in cam0.items() if k != "ypr_deg"}] + base["cameras"][1:]},
                   "key 'cameras'[0].ypr_deg: expected three angles"),
        "outlier_types": ({**base, "outliers": [[None, {}, [1]]]}, "key 'outliers': expected a list of [frame"),
        "no_frames": ({**base, "frames": []}, "key 'frames': expected a non-empty list"),
        "sigma0_huge": ({**base, "sigma0": 1e308}, "key 'sigma0': expected a finite number in [0, 1e+06]"),
        "covariance_shape": ({**base, "covariance": {"parameters": ["a"], "matrix": [[1, 2]]}},
                             "key 'covariance'.matrix: expected a square matrix"),
    }
    for name, (content, message) in cases.items():
        d = tmp_path / name
        shutil.copytree(good, d)
        (d / "results.json").write_text(json.dumps(content))
        for argv in (["attitude", str(helpers.SAMPLE_SESSION), "--calibration", str(d / "results.json"),
                      "-o", str(tmp_path / f"{name}.csv")], ["report", str(d), "--quiet"]):
            assert main(argv) == 2, (name, argv)
            err = capsys.readouterr().err
            assert str(d / "results.json") in err and message in err, (name, err)
        assert not (tmp_path / f"{name}.csv").exists()
    d = tmp_path / "truncated"
    shutil.copytree(good, d)
    (d / "residuals.csv").write_bytes((good / "residuals.csv").read_bytes()[:20000])
    assert main(["report", str(d), "--quiet"]) == 2
    assert "residuals.csv: row " in capsys.readouterr().err
    (d / "residuals.csv").write_text((good / "residuals.csv").read_text().splitlines()[0] + "\n")
    assert main(["report", str(d), "--quiet"]) == 2
    assert "no row with status 'used'" in capsys.readouterr().err
    d = tmp_path / "report_dir"
    shutil.copytree(good, d)
    (d / "report.html").unlink(missing_ok=True)
    (d / "report.html").mkdir()
    assert main(["report", str(d), "--quiet"]) == 2
    assert "report.html: is a directory" in capsys.readouterr().err  # (fgcal wrote a file there)


def test_a_session_without_identifications_is_named_by_the_virtual_camera(sample_calibration, tmp_path, capsys):
    import csv
    import shutil

    s = tmp_path / "s"
    shutil.copytree(helpers.SAMPLE_SESSION, s)
    rows = list(csv.reader((helpers.SAMPLE_SESSION / "detections.csv").open()))
    assert rows[0][-1] == "star_id"
    with (s / "detections.csv").open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(r[:-1] for r in rows)
    cal = sample_calibration / "results.json"
    assert main(["study", str(s), "--calibration", str(cal), "-o", str(tmp_path / "st"), "--quiet"]) == 2
    assert "detections.csv: no identified stars" in capsys.readouterr().err
    assert not (tmp_path / "st").exists()


def test_detect_refuses_an_image_of_another_size_than_its_camera(tmp_path, capsys):
    import shutil

    import numpy as np
    from astropy.io import fits

    s = tmp_path / "img"
    shutil.copytree(helpers.SAMPLE_IMAGES, s)
    first = sorted((s / "images" / "cam1").iterdir())[0]
    data = fits.getdata(first)
    fits.writeto(first, np.ascontiguousarray(data.T), overwrite=True)  # transposed: h × w swapped
    assert main(["detect", str(s), "-o", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{first}: the image is {data.shape[0]}×{data.shape[1]} px; camera cam1" in err
    assert not (tmp_path / "out").exists()


def test_overlap_guard_sees_batch_subdirectories_and_symlinks(tmp_path, capsys):
    """batch writes DIR/<session name>: DIR = the sessions' parent would put each result on its session;
    a symlink inside a session pointing elsewhere would still stage inside the session."""
    import shutil

    parent = tmp_path / "sessions"
    s = parent / "s1"
    shutil.copytree(helpers.SAMPLE_SESSION, s)
    assert main(["batch", str(s), "-o", str(parent), "--quiet"]) == 2
    assert "is the input" in capsys.readouterr().err
    (s / "link").symlink_to(tmp_path / "elsewhere")  # dangling: calibrate would create it
    assert main(["calibrate", str(s), "-o", str(s / "link"), "--quiet"]) == 2
    assert "lies inside the input" in capsys.readouterr().err
    assert not (tmp_path / "elsewhere").exists()


def test_an_output_that_would_replace_its_input_is_refused(sample_calibration, tmp_path, capsys):
    """An output directory is replaced whole, so one that contains an input would delete it: calibrate
    -o the session's parent, study -o the directory holding the session and results.json, batch where
    DIR/<name> holds another session. Each refused, the inputs still there; batch's DIR itself may
    hold the sessions only if it is a batch output of fgcal's."""
    import shutil

    anc = tmp_path / "anc"
    shutil.copytree(helpers.SAMPLE_SESSION, anc / "sess")
    shutil.copy(sample_calibration / "results.json", anc / "results.json")
    (anc / "study.csv").write_text("configuration\n")  # looks like a study directory
    cases = [["calibrate", str(anc / "sess"), "-o", str(anc), "--quiet"],
             ["study", str(anc / "sess"), "--calibration", str(anc / "results.json"), "-o", str(anc), "--quiet"]]
    b2 = tmp_path / "b2"
    shutil.copytree(helpers.SAMPLE_SESSION, b2 / "s" / "inner")
    s = tmp_path / "s"
    shutil.copytree(helpers.SAMPLE_SESSION, s)
    cases.append(["batch", str(s), str(b2 / "s" / "inner"), "-o", str(b2), "--quiet"])
    for argv in cases:
        assert main(argv) == 2, argv
        assert "contains the input" in capsys.readouterr().err
    assert (anc / "sess" / "session.toml").is_file() and (anc / "results.json").is_file()
    assert (b2 / "s" / "inner" / "session.toml").is_file()
    # DIR itself holding the sessions is not an fgcal output: refused as well (issue 16), nothing written
    assert main(["batch", str(b2 / "s" / "inner"), "-o", str(b2), "--quiet", "--jobs", "1"]) == 2
    assert "is not an fgcal output" in capsys.readouterr().err
    assert sorted(p.name for p in b2.iterdir()) == ["s"] and (b2 / "s" / "inner" / "session.toml").is_file()


def test_results_without_joint_parameters_are_valid(sample_calibration):
    """One camera with held intrinsics estimates nothing jointly: results.json then has
    ``"covariance": {"parameters": [], "matrix": []}``, which the readers accept."""
    import json

    from factorgraph_cal.io.results import validate_results

    res = json.loads((sample_calibration / "results.json").read_text())
    validate_results({**res, "covariance": {"parameters": [], "matrix": []}}, "results.json")


def test_one_camera_with_held_intrinsics_goes_through_attitude_and_study(tmp_path):
    """Nothing estimated jointly (one camera, --fix-intrinsics): results.json's empty covariance is read
    as 0 × 0 and the virtual camera's calibration parts are zero (was an IndexError)."""
    import csv

    s = tmp_path / "one"
    s.mkdir()
    toml = (helpers.SAMPLE_SESSION / "session.toml").read_text()
    (s / "session.toml").write_text(toml.split("[[camera]]")[0] + "[[camera]]" + toml.split("[[camera]]")[1])
    (s / "frames.csv").write_bytes((helpers.SAMPLE_SESSION / "frames.csv").read_bytes())
    lines = (helpers.SAMPLE_SESSION / "detections.csv").read_text().splitlines()
    (s / "detections.csv").write_text("\n".join([lines[0]] + [x for x in lines[1:] if ",cam1," in x]) + "\n")
    out = tmp_path / "cal"
    assert main(["calibrate", str(s), "-o", str(out), "--fix-intrinsics", "--no-report", "--quiet"]) == 0
    assert main(["attitude", str(s), "--calibration", str(out / "results.json"), "-o", str(tmp_path / "a.csv")]) == 0
    rows = list(csv.DictReader((tmp_path / "a.csv").open()))
    assert len(rows) == 138 and all(float(r["sigma_arcsec"]) > 0 for r in rows)
    assert main(["study", str(s), "--calibration", str(out / "results.json"), "-o", str(tmp_path / "st"),
                 "--quiet"]) == 0


def test_detect_warns_when_nothing_is_identified(tmp_path, capsys):
    assert main(["detect", str(helpers.SAMPLE_IMAGES), "-o", str(tmp_path / "d"), "--k-sigma", "1000",
                 "--quiet"]) == 0  # a valid, if useless, request: the session is written, and said to be empty
    assert "warning: no star was identified in any image (0 detections)" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["attitude", "s", "--calibration", "r.json", "--brightest", "1"],
                                  ["view", "x", "--port", "99999"]])
def test_more_out_of_range_options(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and f"argument {argv[-2]}: expected a whole number" in capsys.readouterr().err


def test_a_noise_free_calibration_is_read_back(tmp_path):
    """data/sample-images' detections.csv holds the simulator's exact centroids (its images carry the
    noise): the calibration fits them to sigma0 ≈ 1e-12, and attitude and report must accept what
    calibrate wrote (the reader refused sigma0 < 1e-6)."""
    import json

    out = tmp_path / "out"
    assert main(["calibrate", str(helpers.SAMPLE_IMAGES), "-o", str(out), "--no-report", "--quiet"]) == 0
    assert json.loads((out / "results.json").read_text())["sigma0"] < 1e-6
    assert main(["attitude", str(helpers.SAMPLE_IMAGES), "--calibration", str(out / "results.json")]) == 0
    assert main(["report", str(out), "--quiet"]) == 0
