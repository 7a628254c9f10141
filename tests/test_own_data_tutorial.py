"""Issue 29 item 2: docs/own-data.md's worked example runs from a clone — the repository's rendered frames
written as a recorder would (scripts/recorder_fits_from_sample.py), fgcal init, fgcal calibrate, fgcal
evaluate against the frames' truth — and its scripts fail loudly when they find nothing."""

import json
import subprocess
import sys
import warnings

import pytest

import helpers
from factorgraph_cal.cli.main import main

SCRIPTS = helpers.REPO / "scripts"


def _script(name, *args):
    return subprocess.run([sys.executable, str(SCRIPTS / name), *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_the_worked_example_end_to_end(tmp_path, capsys):
    rec = tmp_path / "recorder"
    r = _script("recorder_fits_from_sample.py", helpers.SAMPLE_IMAGES, rec)
    assert r.returncode == 0 and r.stdout.strip() == f"wrote 4 FITS files into {rec}/ (cam1, cam2)"
    session, out = tmp_path / "session", tmp_path / "session-calibration"
    assert main(["init", str(session), "--camera", f"cam1={rec / 'cam1'}", "--camera", f"cam2={rec / 'cam2'}",
                 "--quiet"]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["calibrate", str(session), "-o", str(out), "--no-image-motion", "--no-report", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(helpers.SAMPLE_IMAGES), str(out), "--json", str(tmp_path / "ev.json")]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["converged"] and res["adequacy"]["verdict"] == "adequate"
    assert res["detections"]["identified"] == 177  # every rendered star found and identified
    for c in res["cameras"]:  # the truth: F = 20 mm both, cam2 pitched 20°
        sd_f = res["covariance"]["matrix"][res["covariance"]["parameters"].index(f"{c['id']}.F_mm")]
        sigma_f = sd_f[res["covariance"]["parameters"].index(f"{c['id']}.F_mm")] ** 0.5
        assert abs(c["focal_length_mm"] - 20.0) <= 3 * sigma_f, (c["id"], c["focal_length_mm"], sigma_f)
    cam2 = next(c for c in res["cameras"] if c["id"] == "cam2")
    assert abs(cam2["ypr_deg"][1] - 20.0) * 3600 <= 3 * cam2["ypr_sigma_arcsec"][1]
    score = json.loads((tmp_path / "ev.json").read_text())["cameras"]
    for cid, s in score.items():
        assert s["actual_arcsec"] <= 2 * s["predicted_arcsec"], (cid, s)


@pytest.mark.parametrize("name", ["recorder_fits_from_sample.py", "esa_tiffs_as_fits.py"])
def test_the_scripts_fail_loudly_on_nothing(tmp_path, name):
    empty = tmp_path / "empty"
    empty.mkdir()
    r = _script(name, empty, tmp_path / "out")
    assert r.returncode != 0 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and str(empty) in r.stderr
    assert not (tmp_path / "out").exists()
