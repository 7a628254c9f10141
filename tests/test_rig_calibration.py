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
import re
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


def test_the_virtual_camera_applies_each_frames_calibration(thermal, by_temperature):
    """fgcal attitude's and study's cameras (VirtualCamera) at the coldest and the warmest frame: the VF
    directions of a sensor grid through the frame's calibration against the truth's at that frame's true
    temperature, common rotation removed — within 0.3″ RMS per camera (the mapping test above), where the
    calibration at the reference temperature is ≥ 1″ off at one end; and each camera's stars are taken
    at t + δ (its s_enu turned by the estimated offset)."""
    from factorgraph_cal.analysis import evaluate
    from factorgraph_cal.analysis import virtual_camera as vcm
    from factorgraph_cal.geometry import rotations

    vc = vcm.VirtualCamera.from_dict(by_temperature, thermal)
    cov = vc.frame_covariates(thermal)
    row_of = {int(f): k for k, f in enumerate(thermal.frames.frame.tolist())}
    worst_at_reference = 0.0
    for label, f in rev.frames_of_interest(thermal).items():
        if label == "middle":
            continue
        truth = {t["id"]: t for t in rev._truth_items(thermal, row_of[f])}
        est, tru, ref = [], [], []
        for cid, c in vc.cameras.items():
            x, y = evaluate.sensor_grid(c_w := thermal.camera(cid).width_px, thermal.camera(cid).height_px, 7)
            est.append(vc.directions_vf(cid, x, y, cov[f][cid]))
            ref.append(vc.directions_vf(cid, x, y, 0.0))
            t = truth[cid]
            tru.append(evaluate.mapping_directions(t["R_vf_cam"], t["p"], t["pixel_size_mm"], c_w,
                                                   thermal.camera(cid).height_px, 7))
        for dirs in (est, ref):
            Q = rotations.solve_wahba(np.concatenate(dirs), np.concatenate(tru))
            err = [np.sqrt(np.mean(evaluate._angle(d @ Q.T, t) ** 2)) / np.radians(1 / 3600) for d, t in zip(dirs, tru)]
            if dirs is est:
                assert max(err) <= 0.3, (label, err)
            else:
                worst_at_reference = max(worst_at_reference, max(err))
    assert worst_at_reference >= 1.0
    # each camera's stars at t + δ: against the same calibration with its offsets zeroed, cam2's catalog
    # directions turn by |δ w_sky × s| (≈ 0.4″ at 25 ms), cam1's (held at 0) not at all
    import copy
    zero = copy.deepcopy(by_temperature)
    for c in zero["cameras"]:
        c["time_offset_s"] = 0.0
    f = rev.frames_of_interest(thermal)["coldest"]
    fs, fs0 = vcm.frame_stars(thermal, vc)[f], vcm.frame_stars(thermal, vcm.VirtualCamera.from_dict(zero, thermal))[f]
    assert fs.u == cov[f]
    w = np.asarray(by_temperature["rig"]["w_sky_rad_s"])
    for cid in ("cam1", "cam2"):
        m = fs.camera == cid
        turned = np.linalg.norm(np.cross(fs.s_enu[m], fs0.s_enu[m]), axis=1)
        expected = abs(vc.rig_vector(cid)[4]) * np.linalg.norm(np.cross(w, fs0.s_enu[m]), axis=1)
        assert np.allclose(turned, expected, rtol=1e-3, atol=1e-12)
    assert abs(vc.rig_vector("cam2")[4] - 0.025) < 0.015


def test_camchain_carries_the_clock_offsets_and_the_thermal_terms(by_temperature):
    chain = rj.camchain_dict(by_temperature)
    cam2 = next(v for v in chain.values() if v.get("fgcal_id") == "cam2")
    assert cam2["fgcal_time_offset_s"] == pytest.approx(
        next(c for c in by_temperature["cameras"] if c["id"] == "cam2")["time_offset_s"], abs=0)
    assert set(cam2["fgcal_thermal"]) == {"reference_temperature_c", "focal_length_ppm_per_k", "rotation_rad_per_k"}


def test_constant_temperature_with_rig_temperature_is_exit_2(tmp_path, capsys):
    d = tmp_path / "flat"
    cfg = _short_night("thermal")
    cfg["position"] = cfg["position"][:3]
    cfg["rig"]["temperature_end_c"] = cfg["rig"]["temperature_start_c"]
    cfg["rig"]["temperature_noise_k"] = 0.0
    sim.write_simulation(sim.simulate(cfg, seed=1), d)
    rc = main(["calibrate", str(d), "--rig", "temperature", "--no-report", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("fgcal: error: ") and "constant" in err[-1]


def test_report_shows_the_verdict_and_each_position_against_time_and_temperature(thermal, tmp_path):
    """fgcal calibrate --rig constant on the thermal night: report.html has the verdict with its failed tests
    marked, and the figures of each position calibrated alone against time and temperature; results.json's
    positions show the lenses' growth: cam3's F (18 ppm/K truth) rises by ≥ 60 ppm from the warmest to the
    coldest position (8 K: 144 ppm; each position's σ ≈ 35 ppm)."""
    out = tmp_path / "cal"
    assert main(["calibrate", str(thermal.path), "-o", str(out), "--rig", "constant", "--quiet"]) == 0
    html = (out / "report.html").read_text(encoding="utf-8")
    assert 'id="verdict"' in html and '<tr class="bad">' in html
    assert "positions-time" in html and "positions-temperature" in html
    pos = json.loads((out / "results.json").read_text())["adequacy"]["positions"]
    assert len(pos) == 12
    warm, cold = max(pos, key=lambda p: p["temperature_c"]), min(pos, key=lambda p: p["temperature_c"])
    assert warm["cameras"]["cam3"]["F_ppm"] - cold["cameras"]["cam3"]["F_ppm"] >= 60.0


@pytest.mark.parametrize("edit, where", [
    (lambda r: r["adequacy"].update(verdict="maybe"), "'adequacy'.verdict"),
    (lambda r: r["adequacy"]["tests"][0].update(dof=0), "'adequacy'.tests[0].dof"),
    (lambda r: r["adequacy"]["positions"][0]["cameras"]["cam2"].update(turn_arcsec=[1, 2]),
     "'adequacy'.positions[0].cameras.cam2.turn_arcsec"),
    (lambda r: r["rig"].update(w_sky_rad_s="x"), "'rig'.w_sky_rad_s"),
    (lambda r: r["cameras"][1]["thermal"].update(rotation_rad_per_k=[0, 0]), "'cameras'[1].thermal.rotation_rad_per_k"),
])
def test_a_tampered_verdict_or_rig_is_refused_naming_the_key(by_temperature, thermal, tmp_path, edit, where):
    import copy

    res = copy.deepcopy(by_temperature)
    res["adequacy"]["positions"] = res["adequacy"].get("positions") or [
        {"position": 0, "n_frames": 3, "t_h": 0.1, "temperature_c": 8.0, "cameras": {"cam2": {
            "F_ppm": 1.0, "F_ppm_sigma": 2.0, "turn_arcsec": [0, 0, 0], "turn_sigma_arcsec": [1, 1, 1]}}}]
    edit(res)
    p = tmp_path / "results.json"
    p.write_text(json.dumps(res))
    with pytest.raises(rj.ResultsError, match=re.escape(where)):
        rj.read_results(p)


def test_without_a_temperature_auto_finds_the_change_and_fits_the_drift(tmp_path):
    """The same shortened night without temperature_c (thermal-notemp): --rig auto calibrates a constant rig,
    its verdict finds the change, and it calibrates again with the drift model (quadratic in time): worst
    camera ≤ 0.5″ at both ends (the issue's bound; 10 seeds of the full night: docs/calibration.md)."""
    d = tmp_path / "notemp"
    sim.write_simulation(sim.simulate(_short_night("thermal-notemp"), seed=3), d)
    s = read_session(d)
    res = _calibrate(s, "auto")
    assert res["rig"]["model"] == "time" and "chose the drift model" in res["rig"]["notes"][0]
    m = rev.mapping_at_frames(s, res)
    for label in ("coldest", "warmest"):
        assert max(m[label]["actual_arcsec"].values()) <= 0.5, (label, m[label])
    cam3 = next(c for c in res["cameras"] if c["id"] == "cam3")
    assert "focal_length_ppm_per_hour2" in cam3["drift"]
    assert "cam3.F_ppm_per_hour2" in res["covariance"]["parameters"]
