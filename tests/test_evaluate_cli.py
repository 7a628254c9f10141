"""Issue 29 item 11: ``fgcal evaluate SESSION RESULTS`` — the mapping error against the truth per camera with
the predicted one, and the IMU's R_vf_mf and gyro bias errors, printed and in ``--json``; checked against
the studies' own computation on the calibration object (analysis/montecarlo.run_statistics,
analysis/imu_montecarlo.run_statistics)."""

import json
import shutil
import warnings

import numpy as np
import pytest

import helpers
from factorgraph_cal.analysis import montecarlo as mc
from factorgraph_cal.cli.main import main
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim

TOL_ARCSEC = 1e-6  # the same computation from results.json's numbers as from the calibration object's


def _short(preset, seconds):
    cfg = sim.load_config(preset)
    for p in cfg["position"]:
        p["duration_s"] = seconds
    return cfg


def _calibrate_both(session_dir, out):
    """The CLI's calibration (results.json) and the API's of the same session (the calibration object)."""
    assert main(["calibrate", str(session_dir), "-o", str(out), "--no-report", "--quiet"]) == 0
    session = read_session(session_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(session, cal.Options())
    return session, c


def test_mapping_against_the_truth_equals_the_studies(tmp_path, capsys):
    s = sim.write_simulation(sim.simulate(_short("paper", 60.0), seed=7), tmp_path / "s")
    out = tmp_path / "out"
    session, c = _calibrate_both(s, out)
    direct = mc.run_statistics(c, session.truth)["cameras"]
    capsys.readouterr()
    assert main(["evaluate", str(s), str(out), "--json", str(tmp_path / "ev.json")]) == 0
    printed = capsys.readouterr().out.splitlines()
    got = json.loads((tmp_path / "ev.json").read_text())
    assert got["format"] == "factorgraph-cal-evaluate/1" and got["imu"] is None
    assert set(got["cameras"]) == set(direct) == {"cam1", "cam2", "cam3"}
    for cid, d in direct.items():
        g = got["cameras"][cid]
        assert abs(g["actual_arcsec"] - d["mapping_actual_arcsec"]) < TOL_ARCSEC
        assert abs(g["predicted_arcsec"] - d["mapping_predicted_arcsec"]) < TOL_ARCSEC
        assert abs(g["ratio"] - d["mapping_actual_arcsec"] / d["mapping_predicted_arcsec"]) < 1e-6
        assert 0.01 < g["actual_arcsec"] < 2.0  # a minute a position: tenths of an arc-second
        row = next(line for line in printed if line.startswith(cid + " "))
        assert row.split()[1:3] == [f"{g['actual_arcsec']:.3f}", f"{g['predicted_arcsec']:.3f}"]
    # the predicted error is the summary's mapping accuracy (the same covariance, the same grid)
    res = json.loads((out / "results.json").read_text())
    for c_res in res["cameras"]:
        assert abs(c_res["mapping_sigma_arcsec"] - got["cameras"][c_res["id"]]["predicted_arcsec"]) < 1e-6


def test_imu_errors_equal_the_imu_studies(tmp_path, capsys):
    from factorgraph_cal.analysis import imu_montecarlo as imu_mc

    s = sim.write_simulation(sim.simulate(_short("paper-imu", 60.0), seed=2), tmp_path / "s")
    out = tmp_path / "out"
    session, c = _calibrate_both(s, out)
    tru = {t.id: t for t in session.truth.cameras}
    est = [{"id": r.id, "R_vf_cam": r.R_vf_cam, "p": r.intrinsics, "pixel_size_mm": r.pixel_size_mm,
            "width_px": r.width_px, "height_px": r.height_px} for r in c.cameras]
    true_items = [dict(e, R_vf_cam=tru[e["id"]].R_vf_cam, p=mc._truth_vector(tru[e["id"]])) for e in est]
    direct = imu_mc.run_statistics(c, session.truth, est, true_items)
    capsys.readouterr()
    assert main(["evaluate", str(s), str(out / "results.json"), "--json", str(tmp_path / "ev.json")]) == 0
    text = capsys.readouterr().out
    im = json.loads((tmp_path / "ev.json").read_text())["imu"]
    np.testing.assert_allclose(im["rotation_error_arcsec"], direct["rot_error_arcsec"], atol=TOL_ARCSEC)
    np.testing.assert_allclose(im["rotation_sigma_arcsec"], direct["rot_sigma_arcsec"], atol=TOL_ARCSEC)
    deg_h = 180 / np.pi * 3600
    np.testing.assert_allclose(im["gyro_bias_error_deg_h"], np.array(direct["bias_error_rad_s"]) * deg_h,
                               atol=1e-9)
    for cid, v in direct["raster_mf_arcsec"].items():
        assert abs(im["raster_mf_arcsec"][cid] - v) < TOL_ARCSEC
    assert max(abs(e) / s for e, s in zip(im["rotation_error_arcsec"], im["rotation_sigma_arcsec"])) < 4
    assert "IMU R_vf_mf (joint) error" in text and "gyro bias error (true − estimated)" in text


def test_no_truth_is_one_line_naming_truth_toml(tmp_path, capsys):
    s = shutil.copytree(helpers.SAMPLE_SESSION, tmp_path / "s")
    (s / "truth.toml").unlink()
    res = tmp_path / "results.json"
    res.write_text("{}")
    assert main(["evaluate", str(s), str(res)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fgcal: error: ") and str(res) in err[0]  # results.json read first
    out = tmp_path / "cal"
    assert main(["calibrate", str(s), "-o", str(out), "--no-report", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(s), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"fgcal: error: {s}/truth.toml: not found; fgcal evaluate scores a calibration of a simulated "
                   "session (fgcal simulate writes its truth.toml)"]


@pytest.mark.parametrize("name", ["ev.json"])
def test_json_never_overwrites_a_foreign_file(tmp_path, capsys, name):
    foreign = tmp_path / name
    foreign.write_text("my notes\n")
    assert main(["evaluate", str(helpers.SAMPLE_SESSION), str(tmp_path / "none"), "--json", str(foreign)]) == 2
    assert "is not an fgcal evaluate JSON" in capsys.readouterr().err and foreign.read_text() == "my notes\n"
