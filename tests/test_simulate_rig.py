"""Issue 25, the simulator's changing rig (``[rig]``, simulation/rig.py): without noise every detection is
the truth's model — F(T), R_vf_cam(T), the sky at the camera's mid-exposure t + δ — to 1e-6 px, and each
of the three terms moves it; truth.toml holds the rig's truth; write_temperature = false writes no
column and the same stars; temperatures.csv for cameras with their own temperature; the presets thermal
and thermal-notemp; --unit keeps the unit's rig; a zero rig leaves the session byte for byte as without."""

from __future__ import annotations

import copy
import tomllib
import warnings

import numpy as np
import pytest
from astropy import units as u

from factorgraph_cal.cli import main
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.simulation.rig import profile_c
from factorgraph_cal.simulation.unit import unit_config
from factorgraph_cal.sky import astrometry as am

MODEL_TOL_PX = 1e-6  # the simulator's detections against the truth's model, no noise (Newton's inverse ≪ 1e-6 px)
EFFECT_PX = 0.005  # each term of the rig moves a detection by more than this (0.07″) somewhere in a frame
NOISELESS = dict(image_motion_independent_arcsec=0.0, image_motion_common_arcsec=0.0, centroid_sigma_px=0.0,
                 centroid_sigma_floor_px=0.0, wrong_id_fraction=0.0)


def small_thermal(noise=True, **rig):
    """The thermal preset cut to 3 positions (its three orientations) of 60 s: 18 frames, 8 K of cooling
    over 7 minutes; ``noise=False`` without image motion, centroid noise or wrong ids."""
    cfg = sim.load_config("thermal")
    cfg["position"] = cfg["position"][:3]
    for p in cfg["position"]:
        p["duration_s"] = 60.0
    if not noise:
        cfg["noise"].update(NOISELESS)
        cfg["rig"]["temperature_noise_k"] = 0.0
    cfg["rig"].update(rig)
    return cfg


def write_read(cfg, path, seed=3):
    result = sim.simulate(cfg, seed=seed)
    sim.write_simulation(result, path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return result, read_session(path)


@pytest.fixture(scope="module")
def noiseless(tmp_path_factory):
    return write_read(small_thermal(noise=False), tmp_path_factory.mktemp("rig") / "s")


def predicted_px(session, frame_row: int, camera_id: str, *, temperature=True, time_offset=True):
    """The truth's raster position of the camera's detections in frame ``frame_row`` (index in frames.csv):
    the stars' apparent directions at t + δ (full astrometry, computed at that time), R_enu_vf of the
    frame, R_vf_cam(T) = R_vf_cam Exp(b (T − T_ref)), F(T) = F (1 + a 1e-6 (T − T_ref))."""
    truth, rig = session.truth, session.truth.rig()
    tc = next(c for c in truth.cameras if c.id == camera_id)
    rc = rig.camera(camera_id)
    cam = session.camera(camera_id)
    frame = int(session.frames.frame[frame_row])
    det = session.detections
    rows = np.flatnonzero((det.frame == frame) & (det.camera == camera_id))
    cat = session.catalog()
    star = cat.index_of(det.star_id[rows])
    t = am.as_utc_time(session.frames.time_utc[frame_row]) + (rc.time_offset_s if time_offset else 0.0) * u.s
    times = t.reshape(1)
    w = session.weather
    atm = am.Atmosphere.at_site(session.site.height_m, w.pressure_hpa, w.temperature_c, w.relative_humidity,
                                w.wavelength_um)
    s_enu = am.apparent_enu_pairs(cat, star, times, np.zeros(len(star), int), session.site, atm,
                                  am.earth_orientation(times), "full")
    R_enu_vf = next(f.R_enu_vf for f in truth.frames if f.frame == frame)
    T = rig.temperature_c(camera_id)[frame_row] if temperature else rig.reference_temperature_c
    R_vf_cam = rc.R_vf_cam(tc.R_vf_cam, T, rig.reference_temperature_c)
    F = float(rc.focal_length_mm(tc.focal_length_mm, T, rig.reference_temperature_c))
    intr = cm.Intrinsics(F, *tc.principal_point_px, *tc.radial_distortion, cam.pixel_size_um * 1e-3)
    xy = cm.direction_to_raster(s_enu @ (R_enu_vf @ R_vf_cam), intr)
    return xy, np.c_[det.x_px[rows], det.y_px[rows]]


@pytest.mark.parametrize("frame_row", [0, 17])  # the warmest and the coldest frame
def test_noiseless_detections_are_the_truths_model_of_a_changing_rig(noiseless, frame_row):
    _, s = noiseless
    for cid in ("cam1", "cam2", "cam3"):
        xy, measured = predicted_px(s, frame_row, cid)
        assert len(xy) >= 5
        assert np.abs(xy - measured).max() < MODEL_TOL_PX, (cid, np.abs(xy - measured).max())


def test_each_term_of_the_rig_moves_the_stars(noiseless):
    """Without the temperature's terms (at the reference temperature) or without the time offset, the
    prediction misses the detections by more than EFFECT_PX: the simulator applies all three."""
    _, s = noiseless
    for cid in ("cam2", "cam3"):
        xy_noT, measured = predicted_px(s, 0, cid, temperature=False)
        assert np.abs(xy_noT - measured).max() > EFFECT_PX, cid
        xy_nodt, measured = predicted_px(s, 0, cid, time_offset=False)  # the temperature's terms applied
        shift = np.abs(xy_nodt - measured).max()
        # δ moves the stars by Ω_E cos(dec) δ: 25 ms and 40 ms are 0.37″ and 0.60″ at most, ≈ 13.4″/px (in
        # position 0 cam2 looks south of the pole: 0.31″; in position 1 near it, 0.07″)
        assert EFFECT_PX < shift < 15.05 * abs(s.truth.rig().camera(cid).time_offset_s) / 13.0, (cid, shift)
    xy_noT, measured = predicted_px(s, 0, "cam1", temperature=False)  # the reference camera: its lens only
    assert np.abs(xy_noT - measured).max() > EFFECT_PX


def test_truth_toml_holds_the_rig_truth_and_frames_csv_the_temperature(noiseless, tmp_path):
    result, s = noiseless
    rig = s.truth.rig()
    cfg = small_thermal(noise=False)
    for entry in cfg["rig"]["camera"]:
        c = rig.camera(entry["id"])
        assert c.focal_length_ppm_per_k == entry["focal_length_ppm_per_k"]
        np.testing.assert_allclose(c.rotation_rad_per_k, np.array(entry["rotation_arcsec_per_k"]) * ARCSEC_RAD,
                                   rtol=1e-15, atol=0)
        assert c.time_offset_s == entry["time_offset_s"]
    T_true = rig.temperature_at_frames_c
    assert len(T_true) == len(s.frames) == 18
    assert T_true[0] == 12.0 and abs(T_true[-1] - 4.0) < 1e-12  # kelvin
    assert rig.reference_temperature_c == np.median(T_true)
    np.testing.assert_allclose(s.frames.temperature_c, T_true, rtol=0, atol=0.5e-4)  # rounded to 0.1 mK
    np.testing.assert_array_equal(s.rig_temperature_c(), np.repeat(s.frames.temperature_c[:, None], 3, axis=1))
    doc = tomllib.loads((s.path / "truth.toml").read_text())
    assert doc["simulation"]["rig"]["stream"] == [3, 25]
    assert doc["simulation"]["rig"]["temperature_profile"] == "exponential"
    assert set(doc["rig"]) == {"reference_temperature_c", "temperature_at_frames_c", "camera"}
    # no time-offset prior unless asked for
    assert all(c.time_offset_sigma_s is None and c.time_offset_s == 0.0 for c in s.cameras)


def test_the_exponential_profile_is_a_cooling_curve_through_both_ends():
    t = np.array([0.0, 1800.0, 3600.0, 7200.0])
    T = profile_c("exponential", 12.0, 4.0, t, 3600.0)
    e = np.exp(-2.0)
    np.testing.assert_allclose(T, [12.0, 4.0 + 8.0 * (np.exp(-0.5) - e) / (1 - e), 4.0 + 8.0 * (np.exp(-1) - e) / (1 - e),
                                   4.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(profile_c("linear", 12.0, 4.0, t, 1.0), [12.0, 10.0, 8.0, 4.0], rtol=0, atol=1e-12)
    assert np.all(np.diff(T) < 0) and np.all(np.diff(np.diff(T)) > 0)  # cooling, ever more slowly


def test_without_written_temperature_the_same_night_has_no_column(tmp_path):
    cfg = small_thermal()
    _, with_t = write_read(cfg, tmp_path / "with")
    cfg_no = copy.deepcopy(cfg)
    cfg_no["rig"]["write_temperature"] = False
    _, without = write_read(cfg_no, tmp_path / "without")
    header = (tmp_path / "without" / "frames.csv").read_text().splitlines()[0]
    assert header == "frame,time_utc,exposure_s,position"
    assert without.frames.temperature_c is None and without.rig_temperature_c() is None
    assert not (tmp_path / "without" / "temperatures.csv").exists()
    # the same stars: the rig's changes are in the detections either way, its truth in truth.toml
    assert (tmp_path / "with" / "detections.csv").read_bytes() == (tmp_path / "without" / "detections.csv").read_bytes()
    np.testing.assert_array_equal(without.truth.rig().temperature_at_frames_c, with_t.truth.rig().temperature_at_frames_c)


def test_a_camera_with_its_own_temperature_gets_temperatures_csv_and_the_prior_sigma_is_written(tmp_path):
    cfg = small_thermal(time_offset_prior_sigma_s=0.05)
    cfg["rig"]["camera"][2]["temperature_offset_k"] = 1.5  # cam3 runs 1.5 K warmer
    _, s = write_read(cfg, tmp_path / "s")
    assert (tmp_path / "s" / "temperatures.csv").read_text().splitlines()[0] == "frame,camera,temperature_c"
    assert set(s.temperatures.camera.tolist()) == {"cam3"} and len(s.temperatures) == len(s.frames)
    T = s.rig_temperature_c()
    rig = s.truth.rig()
    noise_k = cfg["rig"]["temperature_noise_k"]
    for j, cid in enumerate(s.camera_ids):
        assert np.abs(T[:, j] - rig.temperature_c(cid)).max() < 5 * noise_k  # kelvin: the sensor's 0.02 K, 5σ
    assert abs(np.mean(T[:, 2] - T[:, 0]) - 1.5) < 5 * noise_k
    assert "temperature per camera" in s.temperature_note()
    assert [c.time_offset_sigma_s for c in s.cameras] == [0.05, 0.05, 0.05]
    assert [c.time_offset_s for c in s.cameras] == [0.0, 0.0, 0.0]  # the prior: the offsets are unknown


def test_a_rig_that_does_not_change_leaves_the_session_byte_for_byte(tmp_path):
    """[rig] with a = b = δ = 0 and no temperature written: the same session as without [rig] (the rig's
    generator is its own; the stars' draws are not touched)."""
    cfg = sim.load_config("paper")
    cfg["position"] = cfg["position"][:2]
    for p in cfg["position"]:
        p["duration_s"] = 60.0
    sim.write_simulation(sim.simulate(cfg, seed=4), tmp_path / "plain")
    cfg["rig"] = {"temperature_start_c": 10.0, "temperature_end_c": 2.0, "write_temperature": False,
                  "temperature_noise_k": 0.5,
                  "camera": [{"id": c["id"], "focal_length_ppm_per_k": 0.0, "rotation_arcsec_per_k": [0.0, 0.0, 0.0],
                              "time_offset_s": 0.0} for c in cfg["camera"]]}
    sim.write_simulation(sim.simulate(cfg, seed=4), tmp_path / "rig")
    for name in ("detections.csv", "frames.csv", "session.toml"):
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "rig" / name).read_bytes(), name


@pytest.fixture(scope="module")
def thermal_nights(tmp_path_factory):
    root = tmp_path_factory.mktemp("thermal")
    for preset in ("thermal", "thermal-notemp"):
        assert main(["simulate", str(root / preset), "--preset", preset, "--seed", "1", "--quiet"]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return root, read_session(root / "thermal"), read_session(root / "thermal-notemp")


def test_the_thermal_preset_is_issue_25s_night(thermal_nights):
    _, s, _ = thermal_nights
    t_h = am.as_utc_time(list(s.frames.time_utc))
    hours = float((t_h[-1] - t_h[0]).to_value(u.h))
    assert 1.9 < hours < 2.1 and 300 <= len(s.frames) <= 700 and len(set(s.frames.position.tolist())) == 12
    rig = s.truth.rig()
    T = rig.temperature_at_frames_c
    assert T[0] == 12.0 and abs(T[-1] - 4.0) < 1e-12  # kelvin: cooling by 8 K
    assert [rig.camera(c).focal_length_ppm_per_k for c in s.camera_ids] == [15.0, 12.0, 18.0]
    assert [rig.camera(c).time_offset_s for c in s.camera_ids] == [0.0, 0.025, -0.040]
    assert not np.any(rig.camera("cam1").rotation_rad_per_k)
    for cid in ("cam2", "cam3"):
        b_arcsec = np.linalg.norm(rig.camera(cid).rotation_rad_per_k) / ARCSEC_RAD
        assert 0.4 < b_arcsec < 0.7  # ≈ 0.4″/K per axis
    assert abs(np.std(s.frames.temperature_c - T) - 0.02) < 0.005  # kelvin: the sensor's noise
    note = s.temperature_note()
    assert note.startswith("temperature 1") and " K/h; recorded in all " in note, note
    rate = float(note.split(", ")[1].split(" K/h")[0])
    assert -4.5 < rate < -3.5, note  # K/h: 8 K in 2 h


def test_thermal_notemp_is_the_same_night_without_the_column(thermal_nights):
    root, s, s_no = thermal_nights
    assert s_no.frames.temperature_c is None and s_no.temperature_note() is None
    assert (root / "thermal" / "detections.csv").read_bytes() == (root / "thermal-notemp" / "detections.csv").read_bytes()
    np.testing.assert_array_equal(s_no.truth.rig().temperature_at_frames_c, s.truth.rig().temperature_at_frames_c)


def test_another_night_of_the_unit_keeps_its_rig(thermal_nights, tmp_path):
    root, s, _ = thermal_nights
    for preset in ("thermal", "paper"):
        cfg = unit_config(sim.load_config(preset), root / "thermal" / "truth.toml")
        cfg["position"] = cfg["position"][:2]
        for p in cfg["position"]:
            p["duration_s"] = 24.0
        _, night2 = write_read(cfg, tmp_path / preset, seed=9)
        a, b = s.truth.rig(), night2.truth.rig()
        assert b.reference_temperature_c == a.reference_temperature_c  # the unit's F, R_vf_cam hold there
        for cid in s.camera_ids:
            assert b.camera(cid) == a.camera(cid), cid  # a, b (rad/K, exactly), δ
        if preset == "paper":  # no [rig] of its own: the night at the reference temperature, none recorded
            assert night2.frames.temperature_c is None
            assert np.all(b.temperature_at_frames_c == a.reference_temperature_c)


@pytest.mark.parametrize("change, message", [
    (lambda r: r["camera"][0].update(rotation_arcsec_per_k=[0.1, 0.0, 0.0]), "is the reference"),
    (lambda r: r["camera"][1].update(time_offset_s=1.5), "rig.camera[1].time_offset_s' expected a finite number in [-1, 1]"),
    (lambda r: r.update(temperature_profile="cubic"), "rig.temperature_profile' expected one of 'linear', 'exponential'"),
    (lambda r: r["camera"][1].update(id="cam7"), "rig.camera[1].id' expected one of the cameras"),
    (lambda r: r.update(temperature_start_c=150.0), "rig.temperature_start_c' expected a finite number in [-100, 100]"),
    (lambda r: r.update(write_temperature="yes"), "rig.write_temperature' expected true or false"),
    (lambda r: r.update(time_offset_prior_sigma_s=0.0), "rig.time_offset_prior_sigma_s' expected a finite number > 0"),
], ids=["reference-b", "offset-1.5s", "profile", "camera-id", "start-150C", "write-yes", "sigma-0"])
def test_bad_rig_configurations_name_the_key(change, message):
    cfg = small_thermal()
    change(cfg["rig"])
    with pytest.raises(sim.ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        sim.simulate(cfg, seed=1)


def test_unknown_rig_keys_are_warned_about():
    cfg = small_thermal()
    cfg["rig"]["temperature_star_c"] = 12.0
    with pytest.warns(sim.ConfigWarning, match=r"unknown key\(s\) rig\.temperature_star_c"):
        sim.simulate(cfg, seed=1)


def test_a_principal_point_drift_moves_the_principal_point_in_the_truth_and_the_simulation():
    """[[rig.camera]] principal_point_px_per_k: the simulator's camera at the frame has x0 + p_x (T − T_ref),
    y0 + p_y (T − T_ref) (exactly), and truth.toml's [rig] keeps it (Truth.rig reads it back)."""
    from factorgraph_cal.simulation import rig as srig
    from factorgraph_cal.geometry import camera as cm

    cfg = sim.load_config("thermal")
    cfg["rig"]["camera"][1]["principal_point_px_per_k"] = [0.05, -0.02]
    r = srig.rig_of(cfg, ["cam1", "cam2", "cam3"], np.array([0.0, 3600.0, 7200.0]), seed=1)
    true = cm.Intrinsics(106.0, 1024.0, 1023.0, 0.0, 0.0, 6.9e-3)
    dT = r.temperature_c("cam2") - r.reference_temperature_c
    for k in range(3):
        c = r.intrinsics("cam2", true, k)
        assert c.x0_px == pytest.approx(1024.0 + 0.05 * dT[k], abs=1e-12)
        assert c.y0_px == pytest.approx(1023.0 - 0.02 * dT[k], abs=1e-12)
    cam2 = next(c for c in r.truth_table["camera"] if c["id"] == "cam2")
    assert cam2["principal_point_px_per_k"] == [0.05, -0.02]
    assert "principal_point_px_per_k" not in next(c for c in r.truth_table["camera"] if c["id"] == "cam1")
