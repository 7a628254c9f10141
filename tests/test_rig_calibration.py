"""A night on which the rig changes, end to end (issue 25): the thermal preset shortened to 12 positions
of 3 min (≈ 170 frames, ≈ 8 000 stars; the same 8 K cooling over a night of ≈ 47 min, so the change per
frame is 2.5× the full night's).

* the temperature model recovers the mapping at the coldest and the warmest frame: worst camera ≤ 0.3″
  (the constant model's error there is ≥ 1″), actual/predicted ≤ 2.5 on one seed (10 seeds in
  docs/calibration.md are the statistic); the clock offsets within 3σ of the truth (+25, −40 ms);
* the constant model's verdict is "inadequate" and says the calibration changes during the night;
* results.json has the thermal sections and their rows in the joint covariance, and reads back;
* --rig temperature without a temperature is exit 2 with one line.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from factorgraph_cal.analysis import rig_evaluate as rev
from factorgraph_cal.cli import main
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io import results as rj
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim


def _short_night(preset: str):
    cfg = sim.load_config(preset)
    for p in cfg["position"]:
        p["duration_s"] = 180.0
    return cfg


@pytest.fixture(scope="module")
def thermal(tmp_path_factory):
    d = tmp_path_factory.mktemp("thermal") / "night"
    sim.write_simulation(sim.simulate(_short_night("thermal"), seed=3), d)
    return read_session(d)


def _calibrate(session, rig):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rj.results_dict(cal.calibrate(session, cal.Options(rig=rig)))


@pytest.fixture(scope="module")
def by_temperature(thermal):
    return _calibrate(thermal, "temperature")


def test_temperature_model_holds_at_both_ends_of_the_night(thermal, by_temperature):
    m = rev.mapping_at_frames(thermal, by_temperature)
    for label in ("coldest", "warmest"):
        worst = max(m[label]["actual_arcsec"].values())
        assert worst <= 0.3, (label, m[label])
        for cid, a in m[label]["actual_arcsec"].items():
            assert a / m[label]["predicted_arcsec"][cid] <= 2.5, (label, cid)
    for cid, (err, sig) in rev.time_offset_errors_s(thermal, by_temperature).items():
        assert abs(err) <= 3 * sig, (cid, err, sig)
    assert by_temperature["rig"]["model"] == "temperature"
    cam2 = next(c for c in by_temperature["cameras"] if c["id"] == "cam2")
    a_true = thermal.truth.rig().camera("cam2").focal_length_ppm_per_k
    t = cam2["thermal"]
    assert abs(t["focal_length_ppm_per_k"] - a_true) <= 3 * t["focal_length_ppm_per_k_sigma"] + 0.5


def test_constant_model_is_inadequate_on_that_night(thermal):
    res = _calibrate(thermal, "constant")
    m = rev.mapping_at_frames(thermal, res)
    assert max(max(m[k]["actual_arcsec"].values()) for k in ("coldest", "warmest")) >= 1.0
    assert res["adequacy"]["verdict"] == "inadequate"
    assert "changes during the night" in res["adequacy"]["advice"]
    text = rj.summary_text(res)
    assert "verdict: INADEQUATE" in text.splitlines()[1]


def test_results_carry_the_rig_and_read_back(by_temperature, tmp_path):
    names = by_temperature["covariance"]["parameters"]
    for n in ("cam1.F_ppm_per_k", "cam2.rot_x_per_k", "cam3.rot_z_per_k", "cam2.time_offset_s"):
        assert n in names
    assert "cam1.rot_x_per_k" not in names and "cam1.time_offset_s" not in names  # VF's definition, held
    p = tmp_path / "results.json"
    p.write_text(rj.results_json(by_temperature))
    back = rj.read_results(p)
    assert back["cameras"][1]["thermal"]["reference_temperature_c"] == pytest.approx(
        by_temperature["rig"]["reference"], abs=1e-9)
    assert json.loads(p.read_text())["adequacy"]["verdict"] in ("adequate", "inadequate")


def test_rig_temperature_without_temperatures_is_exit_2(tmp_path, capsys):
    d = tmp_path / "notemp"
    cfg = _short_night("thermal-notemp")
    cfg["position"] = cfg["position"][:3]
    sim.write_simulation(sim.simulate(cfg, seed=1), d)
    rc = main(["calibrate", str(d), "--rig", "temperature", "--no-report", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("fgcal: error: ") and "records no temperature" in err[-1]
    assert not (tmp_path / "notemp-calibration" / "results.json").exists()
