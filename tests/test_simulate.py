"""The simulator: truth reproduces the detections within the injected noise (an exact χ² test),
determinism, prior draws, rendered images, the committed sample sessions."""

import re
import warnings

import numpy as np
import pytest

import helpers
from factorgraph_cal.sky import astrometry as am
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.simulation import simulate as sim_mod
from factorgraph_cal.cli import main
from factorgraph_cal.io.session import read_image, read_session

ARCSEC = np.pi / (180 * 3600)


def small_paper_config(**noise):
    """The paper preset cut to two 2-minute positions (22 frames, ≈ 1300 detections)."""
    cfg = sim_mod.load_config("paper")
    cfg["position"] = cfg["position"][:2]
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    cfg["noise"].update(noise)
    return cfg


def chi2_of_session(session, noise):
    """rᵀ C⁻¹ r over all correctly identified detections, with the exact covariance of the injected noise:
    per (frame, camera), C = σ_c² A Aᵀ + blockdiag(σ_r² A_j A_jᵀ + σ_j² I), A_j = ∂(raster)/∂δ for a small
    rotation δ = (δx, δy, 0) of the camera-frame direction, σ_j the magnitude-dependent centroid sigma."""
    det = session.detections
    wrong = {tuple(w) for w in session.truth.extra["wrong_identifications"]}
    d = am.session_star_directions(session)
    cat = session.catalog()
    R_enu_vf = {f.frame: f.R_enu_vf for f in session.truth.frames}
    tcam = {c.id: c for c in session.truth.cameras}
    chi2, n, outliers_chi2 = 0.0, 0, []  # outliers: offset (″) between centroid and claimed star
    groups = {}
    for k, row in enumerate(d.detection_index):
        groups.setdefault((int(det.frame[row]), str(det.camera[row])), []).append(k)
    for (frame, cid), ks in groups.items():
        c = session.camera(cid)
        tc = tcam[cid]
        intr = cm.Intrinsics(tc.focal_length_mm, *tc.principal_point_px, *tc.radial_distortion, c.pixel_size_um * 1e-3)
        rows = d.detection_index[ks]
        s_cam = d.s_enu[ks] @ (R_enu_vf[frame] @ tc.R_vf_cam)
        is_wrong = np.array([(frame, cid, str(det.star_id[row])) in wrong for row in rows])
        good = ~is_wrong
        if is_wrong.any():  # a wrong id's catalog star is elsewhere in the sky: compare directions instead
            e_meas = cm.raster_to_direction(det.x_px[rows[is_wrong]], det.y_px[rows[is_wrong]], intr)
            outliers_chi2 += list(np.degrees(np.arccos(np.clip(np.sum(e_meas * s_cam[is_wrong], 1), -1, 1))) * 3600)
        if not good.any():
            continue
        rows, s_cam = rows[good], s_cam[good]
        r = (np.c_[det.x_px[rows], det.y_px[rows]] - cm.direction_to_raster(s_cam, intr))
        J_s, _ = cm.project_ideal_px_jacobians(s_cam, intr)
        A = np.einsum("kij,kjl->kil", J_s, -rotations.skew(s_cam))[:, :, :2]  # (k, 2, 2)
        mag = cat.mag[cat.index_of(det.star_id[rows])]
        sig = np.hypot(noise["centroid_sigma_floor_px"],
                       noise["centroid_sigma_px"] * 10 ** (0.2 * (mag - noise["centroid_mag_ref"])))
        Ag, rg = A.reshape(-1, 2), r.ravel()
        C = (noise["image_motion_common_arcsec"] * ARCSEC) ** 2 * Ag @ Ag.T
        for j, (Aj, sj) in enumerate(zip(A, sig)):
            C[2 * j:2 * j + 2, 2 * j:2 * j + 2] += (noise["image_motion_independent_arcsec"] * ARCSEC) ** 2 * Aj @ Aj.T
            C[2 * j:2 * j + 2, 2 * j:2 * j + 2] += sj**2 * np.eye(2)
        chi2 += float(rg @ np.linalg.solve(C, rg))
        n += len(rows)
    return chi2, n, outliers_chi2


@pytest.mark.parametrize("noise", [
    dict(wrong_id_fraction=0.02),  # the preset's noise, with 2 % wrong ids (excluded through truth.toml)
    dict(image_motion_common_arcsec=3.0, image_motion_independent_arcsec=0.3, centroid_sigma_px=0.1),
])
def test_truth_reproduces_detections_within_the_injected_noise(tmp_path, noise):
    """The noise, not the geometry: truth and detections go through the same astrometry and camera code
    on both sides, so this checks what the simulator adds (its noise model, as a χ²), while the geometry
    itself is checked against ERFA/astropy (test_astrometry.py) and OpenCV (test_camera.py)."""
    cfg = small_paper_config(**noise)
    out = sim_mod.write_simulation(sim_mod.simulate(cfg, seed=5), tmp_path / "s")
    session = read_session(out)
    injected = {k: float(v) for k, v in cfg["noise"].items()}
    chi2, n, outlier_offsets_arcsec = chi2_of_session(session, injected)
    dof = 2 * n
    assert n > 1000
    # χ²_dof has mean dof and sd √(2 dof): 4 sd is a 6e-5 two-sided false-alarm rate
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    if noise.get("wrong_id_fraction"):
        assert len(outlier_offsets_arcsec) == round(0.02 * len(session.detections))
        assert min(outlier_offsets_arcsec) > 60  # a wrong id points at another star, far from the centroid


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    cfg = small_paper_config()
    a = sim_mod.write_simulation(sim_mod.simulate(cfg, seed=3), tmp_path / "a")
    b = sim_mod.write_simulation(sim_mod.simulate(cfg, seed=3), tmp_path / "b")
    c = sim_mod.write_simulation(sim_mod.simulate(cfg, seed=4), tmp_path / "c")
    assert helpers.same_tree(a, b)
    assert (a / "detections.csv").read_bytes() != (c / "detections.csv").read_bytes()
    assert (a / "session.toml").read_bytes() != (c / "session.toml").read_bytes()


def test_factory_priors_and_nominal_orientations_are_drawn_with_their_sigmas():
    """Over 300 seeds, (prior − truth)/σ has unit spread for F, x0, y0, k1 and each nominal rotation axis."""
    cfg = sim_mod.load_config("paper")
    truth = sim_mod._true_cameras(cfg)
    z = {"F": [], "pp": [], "k1": [], "rot": []}
    for seed in range(300):
        cams = sim_mod._session_cameras(cfg, truth, np.random.default_rng(seed))
        for c, t in zip(cams, truth):
            z["F"].append((c.focal_length_mm - t.intrinsics.focal_length_mm) / c.focal_length_sigma_mm)
            z["pp"] += list((np.array(c.principal_point_px) - [t.intrinsics.x0_px, t.intrinsics.y0_px])
                            / c.principal_point_sigma_px)
            z["k1"].append((c.radial_distortion[0] - t.intrinsics.k1) / c.radial_distortion_sigma[0])
            if c.id != "cam1":
                z["rot"] += list(rotations.log_so3(t.R_vf_cam.T @ c.R_vf_cam_nominal) / np.radians(c.nominal_sigma_deg))
            else:
                assert np.array_equal(c.R_vf_cam_nominal, np.eye(3))
    for name, values in z.items():
        v = np.array(values)
        # the sample sd of ≥ 900 unit normals lies within ±0.1 of 1 (over 4 standard errors)
        assert abs(np.std(v) - 1.0) < 0.1, name
        assert abs(np.mean(v)) < 4 / np.sqrt(len(v)), name


def test_paper_preset_geometry_is_the_published_one():
    """3 identical cameras, F = 106 mm, 6.9 µm, 2048², ≈ 30 min near Moscow in early October 2023, axes within
    50° of the zenith, non-overlapping fields, non-coplanar axes."""
    s = read_session(helpers.SAMPLE_SESSION)
    assert [c.id for c in s.cameras] == ["cam1", "cam2", "cam3"]
    assert all(c.width_px == c.height_px == 2048 and c.pixel_size_um == 6.9 for c in s.cameras)
    assert all(abs(c.focal_length_mm - 106.0) < 0.3 for c in s.cameras)
    assert s.frames.time_utc[0].startswith("2023-10-03") and abs(s.site.latitude_deg - 55.75) < 0.1
    t0, t1 = (helpers_seconds(t) for t in (s.frames.time_utc[0], s.frames.time_utc[-1]))
    assert 25 * 60 <= t1 - t0 <= 35 * 60
    R_enu_vf = np.array([f.R_enu_vf for f in s.truth.frames])
    axes_vf = np.array([c.R_vf_cam[:, 2] for c in s.truth.cameras])
    zenith = np.degrees(np.arccos((R_enu_vf @ axes_vf.T)[:, 2, :]))
    assert zenith.max() < 50.0
    fov_diag = np.degrees(2 * np.arctan(np.hypot(2048, 2048) / 2 * 6.9e-3 / 106.0))
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.degrees(np.arccos(axes_vf[i] @ axes_vf[j])) > fov_diag  # fields cannot overlap
    assert abs(np.linalg.det(axes_vf)) > 0.05  # not coplanar
    n = len(s.detections)
    assert 7000 <= n <= 8000  # ≈ 7–8 k identified stars (the publication: 7677)


def helpers_seconds(t):
    from factorgraph_cal.io.tables import parse_utc

    days, ns = parse_utc(t)[1]
    return days * 86400 + ns * 1e-9


def test_sample_session_is_the_paper_preset_seed_1(tmp_path):
    out = sim_mod.write_simulation(sim_mod.simulate(sim_mod.load_config("paper"), seed=1), tmp_path / "s")
    assert helpers.same_session(out, helpers.SAMPLE_SESSION) is None


def test_sample_images_are_the_images_preset_seed_1(tmp_path):
    out = sim_mod.write_simulation(sim_mod.simulate(sim_mod.load_config("images"), seed=1, images=True),
                                   tmp_path / "s")
    assert helpers.same_session(out, helpers.SAMPLE_IMAGES) is None


def test_rendered_images_have_the_configured_background_noise_and_fluxes():
    s = read_session(helpers.SAMPLE_IMAGES)
    cfg = sim_mod.load_config("images")["render"]
    det = s.detections
    for (cam, frame), path in s.images.items():
        img = read_image(path).astype(float)
        assert img.shape == (384, 512) and read_image(path).dtype == np.uint16
        m = (det.camera == cam) & (det.frame == frame)
        yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
        star_free = np.ones(img.shape, bool)
        for x, y in zip(det.x_px[m], det.y_px[m]):
            star_free &= (xx - x) ** 2 + (yy - y) ** 2 > 12**2
        bg = img[star_free]
        assert np.median(bg) == pytest.approx(cfg["background_adu"], abs=1.0)
        expected_sd = np.sqrt(cfg["background_adu"] / cfg["gain_e_per_adu"] + cfg["read_noise_adu"] ** 2)
        assert np.std(bg) == pytest.approx(expected_sd, rel=0.05)
        # the integrated flux of unblended, unclipped stars matches the catalogue-derived flux
        for x, y, f in zip(det.x_px[m], det.y_px[m], det.flux[m]):
            others = m & ((det.x_px - x) ** 2 + (det.y_px - y) ** 2 < 20**2)
            if others.sum() > 1 or not (8 < x < 503 and 8 < y < 375) or f > 2e5:
                continue
            win = (np.abs(xx - x) <= 7) & (np.abs(yy - y) <= 7)
            total = np.sum(img[win] - cfg["background_adu"])
            noise = expected_sd * np.sqrt(win.sum())
            assert abs(total - f) < 5 * noise + 0.01 * f


def test_cli_simulate_with_a_config_file(tmp_path, capsys):
    cfg = tmp_path / "mine.toml"
    cfg.write_text('[scene]\nname = "mine"\n\n[[position]]\nheading_deg = 10.0\ntilt_deg = 5.0\nduration_s = 24.0\n'
                   '\n[noise]\nwrong_id_fraction = 0.1\n')
    out = tmp_path / "s"
    assert main(["simulate", str(out), "--config", str(cfg), "--seed", "2", "--quiet"]) == 0
    assert "wrong identifications" in capsys.readouterr().out
    s = read_session(out)
    assert s.name == "mine" and len(s.frames) == 3
    assert len(s.truth.extra["wrong_identifications"]) == round(0.1 * len(s.detections))
    (out / "notes.txt").write_text("mine")
    assert main(["simulate", str(out), "--quiet"]) == 0  # over its own earlier session: its files replaced
    assert read_session(out).name != "mine" and (out / "notes.txt").read_text() == "mine"
    other = tmp_path / "other"
    other.mkdir()
    (other / "x.txt").write_text("x")
    assert main(["simulate", str(other), "--quiet"]) == 2  # never over someone else's directory
    assert "is not an fgcal output" in capsys.readouterr().err


def test_config_errors_name_the_key(tmp_path, capsys):
    cfg = sim_mod.load_config("paper")
    del cfg["scene"]["frame_period_s"]
    with pytest.raises(sim_mod.ConfigError, match="scene.frame_period_s"):
        sim_mod.simulate(cfg)
    with pytest.raises(sim_mod.ConfigError, match="unknown preset 'nope'"):
        sim_mod.load_preset("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[noise\n")
    assert main(["simulate", str(tmp_path / "x"), "--config", str(bad)]) == 2
    assert "bad.toml: expected a readable TOML file" in capsys.readouterr().err


def test_sample_session_reads_cleanly():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = read_session(helpers.SAMPLE_SESSION)
    assert len(s.truth.frames) == len(s.frames)


@pytest.mark.parametrize("change, message", [
    ({"scene": {"frame_period_s": 0.001}, "position": [{"heading_deg": 0.0, "tilt_deg": 0.0, "duration_s": 1e9}]},
     "frames; expected at most 100000"),  # refused before anything is allocated (counted up to 10⁶)
    ({"noise": {"wrong_id_fraction": 2.0}}, "key 'noise.wrong_id_fraction' expected a finite number in [0, 1]"),
    ({"scene": {"site": {"latitude_deg": 200.0}}}, "key 'scene.site.latitude_deg' expected a finite number in [-90, 90]"),
    ({"scene": {"mag_limit": -5.0}}, "no star brighter than scene.mag_limit -5"),
    ({"position": [{"heading_deg": "north", "tilt_deg": 0.0, "duration_s": 60.0}]},
     "key 'position[0].heading_deg' expected a finite number, got 'north'"),
    ({"position": [{"heading_deg": 0.0, "duration_s": 60.0}]}, "missing key 'position[0].tilt_deg'"),
])
def test_configurations_that_cannot_make_a_session_are_named(change, message):
    cfg = sim_mod.merge_config(small_paper_config(), change)
    with pytest.raises(sim_mod.ConfigError) as exc:
        sim_mod.simulate(cfg, seed=1)
    assert message in str(exc.value)


def test_unknown_configuration_keys_are_warned_about(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[scene]\nfram_period_s = 2.0\n[[camera]]\nid = "cam1"\nfocal_lenght_mm = 106.0\n')
    with pytest.warns(sim_mod.ConfigWarning) as record:
        sim_mod.load_config("paper", f)
    text = " ".join(str(w.message) for w in record)
    assert "unknown key 'scene.fram_period_s'" in text and "unknown key 'camera[0].focal_lenght_mm'" in text
    with warnings.catch_warnings():
        warnings.simplefilter("error", sim_mod.ConfigWarning)
        f.write_text("[scene]\nframe_period_s = 20.0\n")
        sim_mod.load_config("paper", f)  # a known key: silent


def test_camera_tables_and_the_written_session_are_checked(tmp_path):
    """A camera table's values by key (lengths, ranges, types), the rendering's by key, a budget for
    --images, and what is left — rules of the session format — by reading the session back before it
    is renamed into place: a ConfigError naming the key, and nothing written."""
    for key, value, message in (("principal_point_px", [1024.0], "key 'camera[1].principal_point_px' expected 2"),
                                ("ypr_deg", [1, 2], "key 'camera[1].ypr_deg' expected 3 finite numbers"),
                                ("width_px", 0, "key 'camera[1].width_px' expected a finite number in [1, 100000]"),
                                ("centroid_sigma_px", "x", "key 'camera[1].centroid_sigma_px' expected a finite")):
        cfg = small_paper_config()
        cfg["camera"][1][key] = value
        with pytest.raises(sim_mod.ConfigError, match=re.escape(message)):
            sim_mod.simulate(cfg, seed=1)
    cfg = small_paper_config()
    cfg["camera"][1]["id"] = "cam1"  # the format's rule: ids unique
    with pytest.raises(sim_mod.ConfigError, match=r"the session it makes is not valid — session.toml \[\[camera\]\] #2"):
        sim_mod.write_simulation(sim_mod.simulate(cfg, seed=1), tmp_path / "dup")
    assert not (tmp_path / "dup").exists() and list(tmp_path.iterdir()) == []
    cfg = small_paper_config()
    cfg["render"] = {**sim_mod.load_config("images")["render"], "psf_sigma_px": 0.0}
    with pytest.raises(sim_mod.ConfigError, match="key 'render.psf_sigma_px' expected a number > 0"):
        sim_mod.simulate(cfg, seed=1, images=True)
    cfg = small_paper_config()  # 302 frames × 3 cameras × 2048² px × 2 bytes = 7.6 GB, over the 4 GB budget
    cfg["render"] = sim_mod.load_config("images")["render"]
    for p in cfg["position"]:
        p["duration_s"] = 1500.0
    with pytest.raises(sim_mod.ConfigError, match="--images would hold .* GB of 16-bit frames"):
        sim_mod.simulate(cfg, seed=1, images=True)


def test_near_miss_wrong_ids_name_a_neighbour_in_the_same_field():
    """noise.wrong_id_near_fraction = 1: every wrong id is that of the nearest other star detected in the
    same (frame, camera), so it appears twice there; the presets (without the key) draw as before."""
    s, d = _near_miss_session(0.05)
    assert len(s.wrong_rows) >= 30
    for r in s.wrong_rows:
        same = (d.frame == d.frame[r]) & (d.camera == d.camera[r])
        assert np.sum(same & (d.star_id == d.star_id[r])) == 2  # its own row and the neighbour's
        others = np.flatnonzero(same & (np.arange(len(d)) != r))
        dist = np.hypot(d.x_px[others] - d.x_px[r], d.y_px[others] - d.y_px[r])
        nearest = others[np.argmin(dist)]
        assert d.star_id[nearest] == d.star_id[r] or nearest in s.wrong_rows


def _near_miss_session(wrong_fraction: float, undetected: float | None = None):
    """The paper preset with 36-s positions, ``wrong_fraction`` wrong ids all near misses (and that share
    of them undetected ones), seed 4: the simulation and its detections."""
    cfg = sim_mod.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    cfg["noise"]["wrong_id_fraction"] = wrong_fraction
    cfg["noise"]["wrong_id_near_fraction"] = 1.0
    if undetected is not None:
        cfg["noise"]["wrong_id_undetected_fraction"] = undetected
    s = sim_mod.simulate(cfg, seed=4)
    return s, s.session.detections


def test_undetected_near_miss_wrong_ids_name_the_nearest_catalog_star_not_in_the_field():
    """noise.wrong_id_undetected_fraction = 1 (with wrong_id_near_fraction = 1): every wrong id is that of
    the catalog star nearest to the true one (whole bundled catalog, fainter stars included) that is not
    detected in the same (frame, camera): no duplicate betrays it, and it lies within 1° of the true star
    (Hipparcos holds ≈ 2.9 stars per square degree: a nearest neighbour beyond 1° is a 1e-4 event)."""
    s, d = _near_miss_session(0.02, undetected=1.0)
    assert len(s.wrong_rows) >= 10
    for r in s.wrong_rows:
        same = (d.frame == d.frame[r]) & (d.camera == d.camera[r])
        assert np.sum(same & (d.star_id == d.star_id[r])) == 1  # no duplicate in the field betrays it
    _, _, offsets_arcsec = chi2_of_session(s.session, s.session.truth.extra["simulation"]["noise"])
    assert len(offsets_arcsec) == len(s.wrong_rows)
    assert 0 < min(offsets_arcsec) and max(offsets_arcsec) < 3600.0  # a neighbour, not a random star
    # the presets without the key draw as before: a session with the key at 0 is the same session
    s0, _ = _near_miss_session(0.02, undetected=0.0)
    s1, _ = _near_miss_session(0.02)
    assert s0.session.detections.star_id.tolist() == s1.session.detections.star_id.tolist()


def test_another_night_of_the_same_unit(tmp_path):
    """unit_config: the true cameras of an earlier simulation (orientations, intrinsics, sensors, sigmas)
    on a new night; the factory values and nominal orientations are drawn anew (≠ the first night's), and
    fgcal simulate takes --unit through cmd_simulate."""
    import argparse

    from factorgraph_cal.cli.sessions import cmd_simulate
    from factorgraph_cal.simulation.unit import unit_config

    cfg = small_paper_config()
    cfg["camera"][1]["width_px"] = 1536  # a unit unlike the preset's: its cameras must come from the truth
    first = read_session(sim_mod.write_simulation(sim_mod.simulate(cfg, seed=1), tmp_path / "n1"))
    cfg2 = unit_config(small_paper_config(), tmp_path / "n1" / "truth.toml")
    cfg2["scene"]["start_utc"] = "2023-10-04T23:00:00Z"
    second = sim_mod.simulate(cfg2, seed=2).session
    for a, b, ta, tb in zip(first.cameras, second.cameras, first.truth.cameras, second.truth.cameras):
        assert (a.id, a.width_px, a.height_px, a.pixel_size_um) == (b.id, b.width_px, b.height_px, b.pixel_size_um)
        np.testing.assert_allclose(tb.R_vf_cam, ta.R_vf_cam, atol=1e-14)  # ypr round trip: 1e-14 rad
        assert (tb.focal_length_mm, tb.principal_point_px, tb.radial_distortion) == (
            ta.focal_length_mm, ta.principal_point_px, ta.radial_distortion)
        assert a.focal_length_mm != b.focal_length_mm  # factory values drawn anew around the same truth
    assert second.cameras[1].width_px == 1536
    assert second.truth.extra["unit"] == {"session": first.name}
    args = argparse.Namespace(preset="paper", config=None, seed=3, images=False, quiet=True, output=tmp_path / "n3",
                              unit=tmp_path / "n1" / "truth.toml")
    assert cmd_simulate(args) == 0
    third = read_session(tmp_path / "n3")
    assert third.cameras[1].width_px == 1536 and third.truth.extra["unit"] == {"session": first.name}
    with pytest.raises(sim_mod.ConfigError, match="truth.toml"):
        unit_config(cfg, tmp_path / "n1" / "session.toml")


def test_the_simulators_rasters_satisfy_the_models_measurement_equation(monkeypatch):
    """The simulator makes rasters by inverting the camera model (direction → raster, Newton on the radial
    correction); the model's measurement equation, run forward on them (raster → direction, and the
    residual m − q), gives back the simulated directions.  Recorded on every (frame, camera) of a session.

    Tolerances: Newton stops at a step below 1e-9 px and converges quadratically, so what is left is the
    rounding of ~1e3 px coordinates (ulp(2048 px) = 4.5e-13 px, a few of them through m = (x − x0) g):
    1e-9 px bounds it with room.  A direction 1e-9 px off is 1e-9 · a/F = 6.5e-14 rad off for F = 106 mm,
    a = 6.9 µm; the unit vectors' own rounding is ~1e-16: 1e-12 rad bounds both."""
    seen = []
    raster_of = sim_mod._raster_of

    def recording(s_cam, cam):
        xy = raster_of(s_cam, cam)
        seen.append((s_cam, cam, xy))
        return xy

    monkeypatch.setattr(sim_mod, "_raster_of", recording)
    cfg = small_paper_config()
    cfg["position"] = cfg["position"][:1]
    sim = sim_mod.simulate(cfg, seed=2)
    assert len(seen) == 3 * len(sim.session.frames.frame) and sum(len(s) for s, _, _ in seen) > 500
    worst_px, worst_rad = 0.0, 0.0
    for s_cam, cam, xy in seen:
        p, a = cam.intrinsics.vector, cam.intrinsics.pixel_size_mm
        e = cm.CAMERA_MODEL.residual(xy[:, 0], xy[:, 1], s_cam, p, a)
        d = cm.CAMERA_MODEL.raster_to_direction(xy[:, 0], xy[:, 1], p, a)
        worst_px = max(worst_px, float(np.max(np.abs(e))))
        worst_rad = max(worst_rad, float(np.max(np.linalg.norm(d - s_cam / np.linalg.norm(s_cam, axis=1)[:, None],
                                                                axis=1))))
    assert worst_px < 1e-9 and worst_rad < 1e-12, (worst_px, worst_rad)
