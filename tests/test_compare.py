"""fgcal compare (issue 26): has the unit changed? On short simulated nights of one unit (the paper preset
with 60-s positions, ≈ 18 frames and ≈ 1000 stars a night: mapping σ 0.27–0.32″ per camera, so the
difference of two nights ≈ 0.4″ and a turn's σ across the line of sight ≈ 0.1–0.3″).

* two unchanged nights: not changed, every camera's p above the level;
* cam2 turned by 5″ across its line of sight ((3, 4, 0)″: ≈ 9× the σ of cam2's mapping difference against
  the other two cameras on these short nights, 0.6″, and 15–30× its turn's σ across the line of sight):
  changed, cam2 only, the turn within 3σ of the truth on each axis (and Log(R_Aᵀ R_B) too);
* three nights: trend.csv and the stability test (stable without a change; cam2 alone with it); a batch
  folder as input;
* a thermal unit on two nights 6 K apart: compared at A's reference temperature, not changed (each at its
  own reference the thermal change would be called a change);
* a calibration of other cameras, and every other bad input: one line, exit 2; --fail-on-change exit 1;
  compare.json's schema, compare.html self-contained; fgcal simulate --turn/--shift.

Tolerances: the turn in σ (3σ), angles of the simulator's truth in rad (1e-10 rad: the ypr round trip).
"""

from __future__ import annotations

import csv
import json
import shutil
import warnings

import numpy as np
import pytest

from factorgraph_cal.analysis import compare as cmp
from factorgraph_cal.cli.main import main
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation.detections import RESIDUALS_FILE, residual_table
from factorgraph_cal.geometry import rotations
from factorgraph_cal.io import results as rj
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.simulation.unit import move_cameras, unit_config

TURN_ARCSEC = (3.0, 4.0, 0.0)  # cam2's turn on night C: 5″ across its line of sight


def _short(preset: str = "paper", duration_s: float = 60.0) -> dict:
    cfg = sim.load_config(preset)
    for p in cfg["position"]:
        p["duration_s"] = duration_s
    return cfg


def _calibrate_into(session, out, options=cal.Options()):
    """As fgcal calibrate writes it (results.json, residuals.csv, …; no report), into ``out``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(session, options)
    files = rj.calibration_files(c)
    files[RESIDUALS_FILE] = residual_table(session, c).to_csv()
    rj.write_outputs(out, files)
    return out


@pytest.fixture(scope="module")
def unit(tmp_path_factory):
    """Night A of the unit (written, with its truth), nights B and D of the same unit unchanged, night C
    with cam2 turned by TURN_ARCSEC; each calibrated into its own output folder."""
    root = tmp_path_factory.mktemp("unit")
    sim.write_simulation(sim.simulate(_short(), seed=11), root / "A")
    nights = {"A": read_session(root / "A")}
    for name, seed, turn in (("B", 12, None), ("C", 13, {"cam2": TURN_ARCSEC}), ("D", 14, None)):
        cfg = move_cameras(unit_config(_short(), root / "A" / "truth.toml"), turn)
        sim.write_simulation(sim.simulate(cfg, seed=seed), root / name)
        nights[name] = read_session(root / name)
    cals = {k: _calibrate_into(s, root / f"{k}-cal") for k, s in nights.items()}
    return {"root": root, "sessions": nights, "cal": cals}


def _compare(unit, *names, alpha=cmp.ALPHA):
    return cmp.compare([cmp.read_night(unit["cal"][n] / "results.json") for n in names], alpha)


@pytest.fixture(scope="module")
def unchanged(unit):
    return _compare(unit, "A", "B")


@pytest.fixture(scope="module")
def turned(unit):
    return _compare(unit, "A", "C")


def _one_error_line(capsys, needle: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("fgcal: error: "), err
    assert needle in err, err
    return err


# ---------------------------------------------------------------- two nights


def test_two_unchanged_nights_are_not_changed(unchanged):
    r = unchanged
    assert r["changed"] is False and r["reference_cameras"] == ["cam1", "cam2", "cam3"]
    for c in r["cameras"]:
        assert not c["changed"] and c["p_value"] > cmp.ALPHA / 3, c
        assert 4 <= c["dof"] <= 8  # the combinations of its 5 intrinsics and 3 angles the mapping sees
        # the difference is of the size its covariance predicts (factor 3 either way on one pair)
        assert 1 / 3 < c["mapping_difference_rms_arcsec"] / c["mapping_difference_sigma_arcsec"] < 3, c
        assert 0.2 < c["mapping_difference_sigma_arcsec"] < 1.0  # ″: two short nights' mapping σ, √2 × 0.3″
    assert not r["all_cameras"]["changed"] and r["all_cameras"]["dof"] >= 15
    assert r["cameras"][0]["rotation_difference_rad"] is None  # the reference camera: VF's definition


def test_a_camera_turned_by_5_arcsec_is_changed_alone_and_its_turn_within_3_sigma(turned):
    r = turned
    assert r["changed"] is True and r["all_cameras"]["changed"]
    assert [c["id"] for c in r["cameras"] if c["changed"]] == ["cam2"]
    assert r["reference_cameras"] == ["cam1", "cam3"]
    cam2 = r["cameras"][1]
    truth = np.array(TURN_ARCSEC)
    est = np.array(cam2["turn_rad"]) / ARCSEC_RAD
    sig = np.array(cam2["turn_sigma_rad"]) / ARCSEC_RAD
    assert np.all(np.abs(est - truth) <= 3 * sig), (est, sig)
    assert np.all(sig[:2] < 0.5)  # ″ across the line of sight: the mapping's accuracy, not the angles'
    assert cam2["mapping_difference_rms_arcsec"] > 5 * cam2["mapping_difference_sigma_arcsec"]  # σ ≈ 0.6″ here
    rot = np.array(cam2["rotation_difference_rad"]) / ARCSEC_RAD
    rsig = np.array(cam2["rotation_difference_sigma_rad"]) / ARCSEC_RAD
    assert np.all(np.abs(rot - truth) <= 3 * rsig) and rsig.max() > 3  # ″: the tilt trades against x0, y0
    for c in (r["cameras"][0], r["cameras"][2]):
        assert c["p_value"] > cmp.ALPHA / 3 and c["mapping_difference_rms_arcsec"] < 3 * c["mapping_difference_sigma_arcsec"]


def test_with_the_common_rotation_of_all_cameras_the_turn_leaks_into_the_others(unit, turned):
    """Why the reference cameras: fitted on all three, a third of cam2's turn shows in cam1 and cam3."""
    pair = cmp._pair(*(cmp.read_night(unit["cal"][n] / "results.json") for n in ("A", "C")),
                     [n for n in rj.read_results(unit["cal"]["A"] / "results.json")["covariance"]["parameters"]
                      if n.split(".", 1)[1] in rj.JOINT_PARAMETERS])
    lin = cmp._pair_linear(pair)
    proj = lin.project([0, 1, 2])
    leaked = [cmp._camera_numbers(pair, lin, proj, k)["mapping_difference_rms_arcsec"] for k in (0, 2)]
    assert min(leaked) > 1.0  # ″, against 0.3–0.5″ of noise
    assert all(lin.test([0, 1, 2], [k], proj)["p_value"] < cmp.ALPHA / 3 for k in (0, 2))


def test_fgcal_compare_writes_its_outputs_and_exit_codes(unit, tmp_path, capsys):
    a, b, c = (str(unit["cal"][k]) for k in "ABC")
    out = tmp_path / "cmp"
    assert main(["compare", a, c, "-o", str(out), "--quiet"]) == 0
    stdout = capsys.readouterr().out
    lines = stdout.splitlines()
    for cid, changed in (("cam1", "no"), ("cam2", "CHANGED"), ("cam3", "no")):
        row = next(line for line in lines if line.startswith(cid + " "))
        assert row.split()[-1] == changed
    assert "the unit CHANGED" in stdout
    assert sorted(p.name for p in out.iterdir()) == [".fgcal-output.json", "compare.html", "compare.json"]
    assert json.loads((out / ".fgcal-output.json").read_text())["kind"] == "compare"
    r = json.loads((out / "compare.json").read_text())
    assert r["format"] == cmp.COMPARE_FORMAT and r["changed"] is True
    assert r["a"]["path"].endswith("A-cal/results.json") and r["b"]["label"] == "C-cal"
    assert r["level"]["alpha"] == 1e-3 and r["level"]["per_camera"] == pytest.approx(1e-3 / 3)
    for key in ("chi2", "dof", "p_value", "log10_p_value", "changed"):
        assert key in r["all_cameras"]
    assert "note" in r["temperature"]
    for cam in r["cameras"]:
        for key, kind in (("id", str), ("changed", bool), ("p_value", float), ("chi2", float), ("dof", int),
                          ("mapping_difference_rms_arcsec", float), ("mapping_difference_sigma_arcsec", float),
                          ("mapping_difference_max_arcsec", float), ("intrinsics_difference", dict),
                          ("turn_rad", list), ("turn_sigma_rad", list)):
            assert isinstance(cam[key], kind), (key, cam[key])
        if cam["id"] != "cam1":
            assert len(cam["rotation_difference_rad"]) == 3 and len(cam["rotation_difference_sigma_rad"]) == 3
        assert set(cam["intrinsics_difference"]) == {"F_mm", "x0_px", "y0_px", "k1", "k2"}
        assert all(set(v) == {"difference", "sigma"} for v in cam["intrinsics_difference"].values())
    html = (out / "compare.html").read_text()
    assert html.count('src="data:image/png;base64,') == 3 and 'src="http' not in html and "href=" not in html
    for cid in ("cam1", "cam2", "cam3"):
        assert f'id="plot-field-{cid}"' in html
    # the same again replaces its own output; --fail-on-change: 1 when changed, 0 when not
    assert main(["compare", a, c, "-o", str(out), "--quiet", "--fail-on-change"]) == 1
    assert main(["compare", a, b, "-o", str(out), "--quiet", "--fail-on-change"]) == 0
    assert "the unit has not changed" in capsys.readouterr().out
    # the default output: compare-<A>-<B> beside A
    assert main(["compare", a + "/results.json", b, "--quiet"]) == 0
    assert (unit["root"] / "compare-A-cal-B-cal" / "compare.json").is_file()


def test_the_figures_field_has_its_sigma_per_point(unit, turned):
    """compare.html's heat map: |A − B| / σ per grid point, ≈ 1 where nothing changed, ≫ 1 on cam2."""
    f = turned["_fields"][0]
    z = {x["id"]: x["norm_arcsec"] / x["sigma_arcsec"] for x in f}
    assert all(x["x_px"].size == cmp.FIGURE_GRID ** 2 for x in f)
    assert np.median(z["cam2"]) > 10 and np.median(z["cam1"]) < 3 and np.median(z["cam3"]) < 3
    cam2 = f[1]  # a turn about x moves every point along y (camera axes), by ≈ 3″; about y along x, 4″
    assert np.median(np.abs(cam2["dy_arcsec"])) == pytest.approx(3.0, abs=1.0)
    assert np.median(np.abs(cam2["dx_arcsec"])) == pytest.approx(4.0, abs=1.0)


# ---------------------------------------------------------------- three nights, batch


def test_three_nights_give_the_trend_and_the_stability_test(unit, tmp_path, capsys):
    a, b, c, d = (str(unit["cal"][k]) for k in "ABCD")
    out = tmp_path / "three"
    assert main(["compare", a, b, d, "-o", str(out), "--quiet"]) == 0
    r = json.loads((out / "compare.json").read_text())
    st = r["stability"]
    assert r["changed"] is False and st["changed"] is False and st["n_nights"] == 3
    assert st["dof"] >= 2 * 15  # (N − 1) × the combinations the mappings see
    assert [p["b_index"] for p in r["pairs"]] == [1, 2] and len(r["nights"]) == 3
    with open(out / "trend.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(cmp.TREND_HEADER)
    assert {row["night"] for row in rows} == {"0", "1", "2"} and {row["camera"] for row in rows} == {"cam1", "cam2", "cam3"}
    for q in ("mapping_difference_rms", "turn_x", "F_mm", "x0_px", "k1"):
        assert sum(row["quantity"] == q for row in rows) == 9  # 3 nights × 3 cameras
    first = [row for row in rows if row["night"] == "0"]
    assert all(float(row["value"]) == 0.0 and row["sigma"] == "" for row in first)
    assert all(float(row["sigma"]) > 0 for row in rows if row["night"] != "0" and row["quantity"] != "rotation_x")
    html = (out / "compare.html").read_text()
    assert 'id="plot-trend"' in html and 'id="stability"' in html
    # with the turned night among them: unstable, cam2 alone
    assert main(["compare", a, b, c, "-o", str(tmp_path / "three-c"), "--quiet", "--fail-on-change"]) == 1
    r = json.loads((tmp_path / "three-c" / "compare.json").read_text())
    assert r["changed"] and [x["id"] for x in r["stability"]["cameras"] if x["changed"]] == ["cam2"]
    assert [x["id"] for x in r["cameras"] if x["changed"]] == ["cam2"]
    assert [any(x["changed"] for x in p["cameras"]) for p in r["pairs"]] == [False, True]


def test_a_batch_folder_gives_all_its_nights(unit, tmp_path):
    sessions = [str(unit["root"] / k) for k in "ABC"]
    bdir = tmp_path / "batch"
    assert main(["batch", *sessions, "-o", str(bdir), "--jobs", "1", "--quiet"]) == 0
    nights = cmp.load_inputs([bdir])
    assert [n.label for n in nights] == ["A", "B", "C"]  # by time, then name (one sky: the same times)
    assert main(["compare", str(bdir), "-o", str(tmp_path / "cb"), "--quiet"]) == 0
    r = json.loads((tmp_path / "cb" / "compare.json").read_text())
    assert [n["label"] for n in r["nights"]] == ["A", "B", "C"]
    assert [x["id"] for x in r["stability"]["cameras"] if x["changed"]] == ["cam2"]
    # a batch folder and a results.json together
    assert len(cmp.load_inputs([unit["cal"]["D"] / "results.json", bdir])) == 4
    assert main(["compare", str(unit["cal"]["A"]), str(bdir / "B"), "-o", str(tmp_path / "cb2"), "--quiet"]) == 0


# ---------------------------------------------------------------- temperatures


@pytest.fixture(scope="module")
def thermal(tmp_path_factory):
    """The thermal unit (12 positions of 40 s) on a night cooling 12 → 4 °C and on another 18 → 10 °C: the
    reference temperatures (each night's median) 6 K apart, F 12–18 ppm/K and the mounts 0.2–0.4″/K."""
    root = tmp_path_factory.mktemp("thermal")
    sim.write_simulation(sim.simulate(_short("thermal", 40.0), seed=1), root / "A")
    cfg = unit_config(_short("thermal", 40.0), root / "A" / "truth.toml")
    cfg["rig"].update(temperature_start_c=18.0, temperature_end_c=10.0)
    b = sim.simulate(cfg, seed=2).session
    opts = cal.Options(rig="temperature")
    return [cmp.read_night(_calibrate_into(s, root / f"{k}-cal", opts) / "results.json")
            for k, s in (("A", read_session(root / "A")), ("B", b))]


def test_thermal_nights_are_compared_at_one_temperature(thermal, monkeypatch):
    r = cmp.compare(thermal)
    assert not r["changed"], [(c["id"], c["p_value"]) for c in r["cameras"]]
    TA = thermal[0].res["cameras"][0]["thermal"]["reference_temperature_c"]
    assert r["temperature"]["compared_at_c"] == pytest.approx(TA)
    assert "compared at A-cal's reference temperature" in r["temperature"]["note"]
    for c in r["cameras"]:
        assert c["temperature"]["u_k"] == pytest.approx(-6.0, abs=0.5)  # K
    # each at its own reference instead: the 6 K of the thermal model are called a change
    plan = cmp.temperature_plan
    monkeypatch.setattr(cmp, "temperature_plan", lambda a, b: {k: {**v, "u_k": 0.0} for k, v in plan(a, b).items()})
    assert cmp.compare(thermal)["changed"]


# ---------------------------------------------------------------- IMU (a section added to copies)


def test_an_imu_in_both_gives_r_vf_mf_s_difference(unit, tmp_path):
    res = rj.read_results(unit["cal"]["A"] / "results.json")
    R = rotations.matrix_from_ypr_deg([90.35, -0.42, 0.27])
    P = np.diag([1.0, 11.0, 11.0]) ** 2 * ARCSEC_RAD ** 2
    paths = []
    for k, X in enumerate((R, R @ rotations.exp_so3(np.array([0.0, 0.0, 20.0]) * ARCSEC_RAD))):
        res["imu"] = {"rotation_vf_mf": X.tolist(), "rotation_covariance_rad2": P.tolist(), "mode": "two-stage",
                      # the rest of what a calibration writes there (results.json's reader checks it)
                      "ypr_deg": rotations.ypr_deg_from_matrix(X).tolist(), "ypr_sigma_arcsec": [1.0, 11.0, 11.0],
                      "gyro_bias_rad_s": [0.0, 0.0, 0.0], "gyro_bias_sigma_rad_s": [1e-8, 1e-8, 1e-8],
                      "gyro_variance_factor": 1.0}
        d = tmp_path / f"imu{k}"
        d.mkdir()
        (d / "results.json").write_text(json.dumps(res))
        paths.append(d / "results.json")
    r = cmp.compare([cmp.read_night(p) for p in paths])
    im = r["imu"]
    np.testing.assert_allclose(np.array(im["rotation_difference_rad"]) / ARCSEC_RAD, [0, 0, 20], atol=1e-6)
    np.testing.assert_allclose(np.array(im["rotation_difference_sigma_rad"]) / ARCSEC_RAD,
                               np.sqrt(2) * np.array([1.0, 11.0, 11.0]), rtol=1e-9)
    assert r["changed"] is False  # the same cameras: only R_vf_mf differs
    assert cmp.compare([cmp.read_night(unit["cal"]["A"] / "results.json"), cmp.read_night(paths[0])])["imu"] is None


# ---------------------------------------------------------------- refused


def _edited(unit, tmp_path, name, edit):
    res = json.loads((unit["cal"]["B"] / "results.json").read_text())
    edit(res)
    d = tmp_path / name
    d.mkdir()
    (d / "results.json").write_text(json.dumps(res))
    return str(d / "results.json")


def _rename_cam3(res):
    for c in res["cameras"]:
        if c["id"] == "cam3":
            c["id"] = "cam4"
    res["covariance"]["parameters"] = [p.replace("cam3.", "cam4.") for p in res["covariance"]["parameters"]]
    for p in res.get("adequacy", {}).get("positions", []) if res.get("adequacy") else []:
        p["cameras"] = {("cam4" if k == "cam3" else k): v for k, v in p["cameras"].items()}
    for t in (res.get("adequacy") or {}).get("tests", []):
        if t.get("camera") == "cam3":
            t["camera"] = "cam4"


@pytest.mark.parametrize("name, edit, needle", [
    ("other-size", lambda r: r["cameras"][1].update(width_px=1536), "camera 'cam2' is 1536 × 2048 px there"),
    ("other-pixels", lambda r: r["cameras"][2].update(pixel_size_um=5.5), "camera 'cam3' has 5.5 µm pixels"),
    ("other-ids", _rename_cam3, "its cameras are cam1, cam2, cam4"),
    ("other-reference", lambda r: r.update(reference_camera="cam2"), "its reference camera is 'cam2'"),
    ("not-estimated", lambda r: r["cameras"][2].update(estimated=False), "'cameras'[2].estimated"),
])
def test_a_calibration_of_other_cameras_is_refused_in_one_line(unit, tmp_path, capsys, name, edit, needle):
    bad = _edited(unit, tmp_path, name, edit)
    assert main(["compare", str(unit["cal"]["A"]), bad, "-o", str(tmp_path / "out"), "--quiet"]) == 2
    err = _one_error_line(capsys, needle)
    assert bad in err
    assert not (tmp_path / "out").exists()  # refused before the output is claimed


def test_every_bad_input_is_one_line_exit_2(unit, tmp_path, capsys):
    a = str(unit["cal"]["A"])
    cases = [
        ([a, str(tmp_path / "nope")], "nope: not found"),
        ([a, str(tmp_path)], "neither a calibration output"),
        ([a], "needs two or more"),
        ([a, _edited(unit, tmp_path, "no-cov", lambda r: r.pop("covariance"))], "key 'covariance'"),
        ([a, _edited(unit, tmp_path, "bad-rot", lambda r: r["cameras"][1].update(rotation=[[1, 0], [0, 1]]))],
         "key 'cameras'[1].rotation"),
        ([a, str(unit["cal"]["B"]), "-o", str(unit["cal"]["B"] / "inside")], "lies inside the input"),
        ([a, str(unit["cal"]["B"]), "-o", str(unit["cal"]["C"])], "not a compare output"),
    ]
    for args, needle in cases:
        assert main(["compare", *args, "--quiet"]) == 2, args
        _one_error_line(capsys, needle)
    with pytest.raises(SystemExit) as exc:  # the parser's range check, as for every option (README)
        main(["compare", a, str(unit["cal"]["B"]), "--level", "0"])
    assert exc.value.code == 2 and "argument --level: expected a level in (0, 0.5]" in capsys.readouterr().err
    (tmp_path / "ours").mkdir()
    (tmp_path / "ours" / "notes.txt").write_text("mine")
    assert main(["compare", a, str(unit["cal"]["B"]), "-o", str(tmp_path / "ours"), "--quiet"]) == 2
    _one_error_line(capsys, "is not an fgcal output")


def test_a_batch_folder_without_a_calibrated_night_is_refused(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "missing"), "-o", str(tmp_path / "b"), "--quiet"]) == 1
    capsys.readouterr()
    assert main(["compare", str(tmp_path / "b"), str(tmp_path / "b"), "--quiet"]) == 2
    _one_error_line(capsys, "no calibrated session in it")


# ---------------------------------------------------------------- fgcal simulate --turn / --shift


def test_simulate_turns_and_shifts_a_camera_of_the_unit(unit, tmp_path, capsys):
    src = unit["root"] / "A" / "truth.toml"
    base = {c.id: c for c in unit["sessions"]["A"].truth.cameras}
    turned = {c.id: c for c in unit["sessions"]["C"].truth.cameras}
    # night C's truth: cam2 is R Exp(ω) (its own axes), the others as they were
    w = rotations.log_so3(base["cam2"].R_vf_cam.T @ turned["cam2"].R_vf_cam)
    np.testing.assert_allclose(w, np.array(TURN_ARCSEC) * ARCSEC_RAD, atol=1e-10)
    for cid in ("cam1", "cam3"):
        np.testing.assert_allclose(turned[cid].R_vf_cam, base[cid].R_vf_cam, atol=1e-14)
    cfg = move_cameras(unit_config(_short(), src), {"cam3": (0.0, 0.0, -2.0)}, {"cam1": (0.5, -0.25)})
    assert cfg["unit"]["turn_arcsec"] == {"cam3": [0.0, 0.0, -2.0]} and cfg["unit"]["shift_px"] == {"cam1": [0.5, -0.25]}
    pp = {c["id"]: c["principal_point_px"] for c in cfg["camera"]}
    assert pp["cam1"] == pytest.approx([base["cam1"].principal_point_px[0] + 0.5, base["cam1"].principal_point_px[1] - 0.25])
    # the CLI: the moves recorded in truth.toml's [unit]
    out = tmp_path / "moved"
    cfgfile = tmp_path / "short.toml"
    cfgfile.write_text("".join(f"[[position]]\nheading_deg = {h}\ntilt_deg = {t}\nduration_s = 24.0\n"
                               for h, t in ((0.0, -26.0), (120.0, -21.0))))
    assert main(["simulate", str(out), "--config", str(cfgfile), "--unit", str(src), "--turn", "cam2=1,2,3",
                 "--shift", "cam3=0.5,0", "--seed", "3", "--quiet"]) == 0
    s = read_session(out)
    assert s.truth.extra["unit"]["turn_arcsec"] == {"cam2": [1.0, 2.0, 3.0]}
    assert s.truth.extra["unit"]["shift_px"] == {"cam3": [0.5, 0.0]}
    t3 = {c.id: c for c in s.truth.cameras}["cam3"]
    assert t3.principal_point_px == pytest.approx((base["cam3"].principal_point_px[0] + 0.5,
                                                   base["cam3"].principal_point_px[1]))
    capsys.readouterr()
    for args, needle in (
            (["--unit", str(src), "--turn", "cam1=5,0,0"], "cam1 is the reference camera"),
            (["--unit", str(src), "--turn", "cam9=5,0,0"], "no camera 'cam9' in the unit"),
            (["--unit", str(src), "--shift", "cam9=1,0"], "no camera 'cam9' in the unit"),
            (["--unit", str(src), "--turn", "cam2=1,0,0", "--turn", "cam2=0,1,0"], "given twice"),
            (["--turn", "cam2=5,0,0"], "give --unit OTHER/truth.toml")):
        assert main(["simulate", str(tmp_path / "never"), *args, "--quiet"]) == 2, args
        _one_error_line(capsys, needle)
        assert not (tmp_path / "never").exists()
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(tmp_path / "never"), "--unit", str(src), "--turn", "cam2=5,0"])
    assert exc.value.code == 2 and "argument --turn: expected CAM=X,Y,Z" in capsys.readouterr().err
