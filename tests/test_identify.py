"""Lost-in-space identification with tetra3rs on a database from the bundled Hipparcos catalog:
the real ESA frames against cedar-solve's independent solutions, and rendered frames with truth."""

import json

import numpy as np
import pytest

import helpers
from factorgraph_cal.images import identify as idm
from factorgraph_cal.images.detect import detect_stars
from factorgraph_cal.io.session import read_image, read_session

ESA = helpers.SHARED / "data" / "real-sky" / "esa-tetra3"
POINTING_LIMIT_ARCSEC = 10.0  # issue 7: within 10″ of the reference solutions
ESA_FOV_DEG = 11.4  # the README's field of view for the 35 mm lens on 6.9 µm pixels


@pytest.fixture(scope="module")
def esa_db():
    return idm.solver_database(ESA_FOV_DEG, 2019.6)  # the frames are of 2019-07-29


@pytest.mark.skipif(not ESA.is_dir(), reason="../shared/data/real-sky is absent (a fresh clone): real-image tests skipped")
def test_all_eight_esa_frames_identified_and_pointed(esa_db):
    ref = json.loads((ESA / "reference_solutions_cedar_solve.json").read_text())
    assert len(ref) == 8
    for name, r in ref.items():
        img = read_image(ESA / name)
        det = detect_stars(img)
        h, w = img.shape
        res = idm.identify(det.x_px, det.y_px, det.flux, w, h, ESA_FOV_DEG, esa_db)
        assert res.status == "match_found", name
        assert res.n_matches >= 15, name
        dec0 = np.radians(float(r["Dec"]))
        d_ra = (res.ra_deg - float(r["RA"])) * np.cos(dec0) * 3600
        d_dec = (res.dec_deg - float(r["Dec"])) * 3600
        assert np.hypot(d_ra, d_dec) <= POINTING_LIMIT_ARCSEC, (name, d_ra, d_dec)
        assert abs(res.fov_deg - float(r["FOV"])) < 0.02
        # the star ids we give the centroids cedar matched agree with cedar's (independent database)
        c = np.array(r["matched_centroids"], dtype=float)
        D = np.hypot(det.x_px[:, None] - c[None, :, 1], det.y_px[:, None] - c[None, :, 0])
        k, close = D.argmin(axis=0), D.min(axis=0) < 1.0
        ours = [res.star_id[k[j]] for j in np.flatnonzero(close) if res.star_id[k[j]]]
        theirs = [f"HIP {r['matched_catID'][j]}" for j in np.flatnonzero(close) if res.star_id[k[j]]]
        assert len(ours) >= 15 and ours == theirs
        # refined against every catalog star in the field (SNR-weighted): as close to cedar, ids unchanged
        ref_ = idm.identify(det.x_px, det.y_px, det.flux, w, h, ESA_FOV_DEG, esa_db, year=2019.6, snr=det.snr)
        assert ref_.refined and ref_.n_matches >= res.n_matches, name
        d_ra = (ref_.ra_deg - float(r["RA"])) * np.cos(dec0) * 3600
        assert np.hypot(d_ra, (ref_.dec_deg - float(r["Dec"])) * 3600) <= POINTING_LIMIT_ARCSEC, name
        assert abs(ref_.fov_deg - float(r["FOV"])) < 0.02
        assert [ref_.star_id[k[j]] for j in np.flatnonzero(close) if res.star_id[k[j]]] == ours


def test_rendered_frames_identified_correctly():
    """data/sample-images: every identification agrees with the simulator's truth (≥ 99.5 % required)."""
    s = read_session(helpers.SAMPLE_IMAGES)
    d = s.detections
    cam = s.cameras[0]
    fov = float(np.degrees(2 * np.arctan(cam.width_px * cam.pixel_size_um * 1e-3 / 2 / cam.focal_length_mm)))
    db = idm.solver_database(fov, 2019.6)
    n_ok = n_all = 0
    for (cid, frame), path in sorted(s.images.items()):
        img = read_image(path)
        det = detect_stars(img)
        res = idm.identify(det.x_px, det.y_px, det.flux, img.shape[1], img.shape[0], fov, db)
        assert res.status == "match_found"
        m = (d.camera == cid) & (d.frame == frame)
        D = np.hypot(det.x_px[:, None] - d.x_px[m][None], det.y_px[:, None] - d.y_px[m][None])
        k = D.argmin(axis=1)
        named = (res.star_id != "") & (D.min(axis=1) < 1.0)
        n_all += int(named.sum())
        n_ok += int(np.sum(res.star_id[named] == d.star_id[m][k[named]]))
    assert n_all >= 100 and n_ok >= 0.995 * n_all


def test_too_few_and_no_match_are_statuses(esa_db):
    res = idm.identify([1.0, 2.0], [3.0, 4.0], [10.0, 5.0], 1024, 768, ESA_FOV_DEG, esa_db)
    assert res.status == "too_few" and list(res.star_id) == ["", ""]
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 1024, 25), rng.uniform(0, 768, 25)
    res = idm.identify(x, y, rng.uniform(1, 100, 25), 1024, 768, ESA_FOV_DEG, esa_db)
    assert res.status == "no_match" and not any(res.star_id)


def test_database_is_cached(tmp_path):
    idm.solver_database(10.0, 2020.0, mag_limit=6.0, cache_dir=tmp_path)
    files = list(tmp_path.glob("tetra3rs-hip-*.db"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    idm.solver_database(10.0, 2020.0, mag_limit=6.0, cache_dir=tmp_path)
    assert files[0].stat().st_mtime_ns == stamp and not list(tmp_path.glob("*.bin"))


def test_gdr3_layout():
    raw = idm.hipparcos_gdr3_bytes(3.0)
    assert raw[:4] == b"GDR3" and np.frombuffer(raw[4:8], "<u4")[0] == 1
    n = int(np.frombuffer(raw[8:16], "<u8")[0])
    assert len(raw) == 16 + 36 * n and 150 < n < 250


def _assert_ids_are_the_simulators(det, truth):
    """Every identified detection carries the star id of the simulator's nearest true detection."""
    for i in np.flatnonzero(det.identified):
        m = (truth.camera == det.camera[i]) & (truth.frame == det.frame[i])
        k = np.argmin(np.hypot(truth.x_px[m] - det.x_px[i], truth.y_px[m] - det.y_px[i]))
        assert truth.star_id[m][k] == det.star_id[i]


def test_detect_session_tracks_and_identifies(tmp_path, capsys):
    """fgcal detect on the rendered sample: a new session, ≥ 97 % of detections identified (the rest are
    blends and edge stars), every id the true one, the second frame of each camera tracked."""
    import shutil

    from factorgraph_cal.cli import main

    out = tmp_path / "detected"
    assert main(["detect", str(helpers.SAMPLE_IMAGES), "-o", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "cam1: tracking 1, cross_camera 0, lost_in_space 1" in text
    assert "cam2: tracking 1, cross_camera 1, lost_in_space 0" in text  # frame 0: from cam1, nominal, aligned
    new, truth = read_session(out), read_session(helpers.SAMPLE_IMAGES)
    assert set(new.images) == set(truth.images)
    assert new.detections.identified.mean() >= 0.97
    _assert_ids_are_the_simulators(new.detections, truth.detections)
    # calibrate runs detection itself on a session with images but no detections.csv
    bare = shutil.copytree(helpers.SAMPLE_IMAGES, tmp_path / "bare")
    (bare / "detections.csv").unlink()
    assert main(["calibrate", str(bare), "-o", str(tmp_path / "cal"), "--quiet", "--fix-intrinsics"]) == 0
    assert (tmp_path / "cal" / "results.json").is_file()
    assert main(["detect", str(bare), "-o", str(bare), "--quiet"]) == 2  # never over its input


TURN_CONFIG = """
[scene]
turn_s = 30.0
[[position]]
heading_deg = 30.0
tilt_deg = 20.0
duration_s = 20.0
[[position]]            # a turn of 120° in heading: no track survives it
heading_deg = 150.0
tilt_deg = 25.0
duration_s = 20.0
"""


def test_align_to_hint_brings_a_coarse_hint_within_tetra3rs_reach():
    """A rendered frame of cam2, its lost-in-space attitude as the reference: hints off by 0.5–6° about
    random axes are aligned to within 0.1° (tetra3rs' hinted solve reaches about 0.1–0.3°; measured
    0.03°, the difference between tetra3rs' and our pinhole), and the hinted solve then succeeds;
    hints off by 15° or more (beyond max_error_deg = 6.5°) give None."""
    from factorgraph_cal.geometry import rotations as ro
    from factorgraph_cal.images.detect import read_frame

    session = read_session(helpers.SAMPLE_IMAGES)
    cam = next(c for c in session.cameras if c.id == "cam2")
    img, sat = read_frame(session.image_path("cam2", min(f for (_, f) in session.images)))
    det = detect_stars(img, saturation=sat)
    h, w = img.shape
    fov = float(np.degrees(2 * np.arctan(w * cam.pixel_size_um * 1e-3 / 2 / cam.focal_length_mm)))
    db = idm.solver_database(fov, 2019.6)
    _, R_ref, res = idm._solve(det.x_px, det.y_px, det.flux, w, h, fov, db)
    f_px = float(res.camera_model.focal_length_px)
    rng = np.random.default_rng(7)
    for err_deg in (0.5, 1.0, 2.0, 3.0, 4.5, 6.0, 15.0, 30.0):
        axis = rng.normal(size=3)
        R_hint = ro.exp_so3(np.radians(err_deg) * axis / np.linalg.norm(axis)) @ R_ref
        R = idm.align_to_hint(det.x_px, det.y_px, det.flux, w, h, R_hint, f_px, 2019.6, max_error_deg=6.5)
        if err_deg > 6.5:
            assert R is None, err_deg
            continue
        assert np.degrees(ro.angle_rad(R.T @ R_ref)) < 0.1, err_deg
        assert idm._solve(det.x_px, det.y_px, det.flux, w, h, fov, db, hint=R, hint_deg=0.2) is not None


def test_detect_session_carries_a_turn_through_the_measured_relative_orientation(tmp_path, monkeypatch):
    """Two positions of three rendered frames each, a 120° turn between them. Frame 0: cam1 lost in
    space, cam2 from cam1 through the nominal orientations, aligned to its stars (align_to_hint, the
    only call); frames 1, 2: tracked; after the turn no track holds: cam1 lost in space, cam2 from cam1
    through the relative orientation measured in frame 2 (no alignment needed); then tracked again.
    Every id is the simulator's."""
    from factorgraph_cal.simulation import simulate as sim

    cfg = tmp_path / "turn.toml"
    cfg.write_text(TURN_CONFIG)
    sim.write_simulation(sim.simulate(sim.load_config("images", cfg), seed=3, images=True), tmp_path / "turn")
    aligned, align = [], idm.align_to_hint
    monkeypatch.setattr(idm, "align_to_hint", lambda *a, **k: aligned.append(1) or align(*a, **k))
    det, rep = idm.detect_session(read_session(tmp_path / "turn"))
    assert len(aligned) == 1
    assert rep.counts["cam1"] == {"tracking": 4, "cross_camera": 0, "lost_in_space": 2, "no_match": 0, "too_few": 0}
    assert rep.counts["cam2"] == {"tracking": 4, "cross_camera": 2, "lost_in_space": 0, "no_match": 0, "too_few": 0}
    assert det.identified.mean() >= 0.95
    _assert_ids_are_the_simulators(det, read_session(tmp_path / "turn").detections)


ESA_SESSION_TOML = """format = "factorgraph-cal-session/1"
name = "esa-tetra3"
[site]            # not documented: fitted to the mount's nominal Alt/Az (±0.3°, the data README)
latitude_deg = 52.08
longitude_deg = 4.37
height_m = 0.0
[[camera]]        # FLIR BFS-U3-31S4M, 2 × 2 binned (6.9 µm), Fujifilm 35 mm lens: loose factory priors
id = "cam1"
width_px = 1024
height_px = 768
pixel_size_um = 6.9
focal_length_mm = 35.0
focal_length_sigma_mm = 1.0
principal_point_px = [511.5, 383.5]
principal_point_sigma_px = [30.0, 30.0]
radial_distortion = [0.0, 0.0]
radial_distortion_sigma = [0.5, 5.0]
ypr_deg = [0.0, 0.0, 0.0]
nominal_sigma_deg = 1.0
"""


@pytest.mark.skipif(not ESA.is_dir(), reason="../shared/data/real-sky is absent (a fresh clone): real-image tests skipped")
def test_esa_single_camera_intrinsic_calibration(tmp_path, capsys):
    """The eight real ESA frames as a one-camera session (images only): fgcal calibrate detects, identifies
    and calibrates. All eight share one timestamp in their names; they get 1 s apart here — each frame has
    its own attitude, which absorbs the time. Residual RMS per axis ≤ 5″; principal point and k1 estimated
    with their sigmas.

    The scale against cedar-solve's: its model, r_u = r_d (1 − k (2 r_d / width)²) / (1 − k), leaves the
    radius width/2 undistorted, so FOV/2 is the field angle 512 px from the centre, model-independently.
    cedar-solve fits the observed (refracted) sky, so it is compared with our calibration without refraction:
    the field angle 512 px from our principal point within 3σ of cedar's mean FOV/2 (σ: ours from the joint
    covariance of F, k1, k2, and the mean's standard error from cedar's frame-to-frame scatter; measured
    5.71120° against 5.71107°: 0.5″ apart, σ 0.9″). With refraction modelled, the intrinsics map refracted directions: the field
    angle is smaller by refraction's compression of the field, between A θ (across the vertical) and
    A sec²z θ (along it, z = 50° the lower frames), A from erfa.refco (measured 6.9″; bounds 5.7″, 13.8″)."""
    import shutil

    from factorgraph_cal.cli import main

    root = tmp_path / "esa"
    (root / "images" / "cam1").mkdir(parents=True)
    for k, f in enumerate(sorted(ESA.glob("*.tiff"))):
        shutil.copyfile(f, root / "images" / "cam1" / f"{k}.tiff")
    (root / "session.toml").write_text(ESA_SESSION_TOML)
    (root / "frames.csv").write_text("frame,time_utc\n" + "".join(f"{k},2019-07-29T20:47:{26 + k:02d}Z\n"
                                                                  for k in range(8)))
    out = tmp_path / "cal"
    assert main(["calibrate", str(root), "-o", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    cam = res["cameras"][0]
    arcsec_per_px = 6.9e-3 / cam["focal_length_mm"] * 180 / np.pi * 3600
    assert cam["residual_rms_px"] * arcsec_per_px <= 5.0
    sd = np.sqrt(np.diag(np.array(cam["covariance"])))
    assert np.all(sd[4:7] > 0) and sd[5] < 5.0 and sd[6] < 0.1  # x0, y0 [px]; k1
    assert len(res["frames"]) == 8 and res["n_observations"] >= 8 * 15
    # an archive whose site is not known precisely: refraction skipped (with a warning), attitudes still estimated
    out2 = tmp_path / "cal-no-refraction"
    assert main(["calibrate", str(root), "-o", str(out2), "--no-refraction"]) == 0
    res2 = json.loads((out2 / "results.json").read_text())
    assert res2["refraction"] is False and len(res2["frames"]) == 8
    assert "warning: refraction skipped" in capsys.readouterr().err

    import erfa

    from factorgraph_cal.geometry import camera as cm
    from factorgraph_cal.sky.astrometry import Atmosphere

    def edge_angle_rad(c, dp=np.zeros(5)):
        """Field angle of the point 512 px (width/2) from the principal point, for intrinsics p + dp."""
        p = np.array([c["focal_length_mm"], *c["principal_point_px"], *c["radial_distortion"]]) + dp
        e = cm.raster_to_direction(np.array([p[1] + 512.0]), np.array([p[2]]), cm.Intrinsics.from_vector(p, 6.9e-3))
        e = np.asarray(e).reshape(3)
        return float(np.arctan2(np.hypot(e[0], e[1]), e[2]))

    def edge_angle_sigma_rad(c):
        J = np.array([(edge_angle_rad(c, h) - edge_angle_rad(c, -h)) / (2 * h.sum())
                      for h in np.diag([1e-4, 1e-3, 1e-3, 1e-5, 1e-4])])
        return float(np.sqrt(J @ np.array(c["covariance"])[3:, 3:] @ J))  # [3:]: F, x0, y0, k1, k2

    ref = json.loads((ESA / "reference_solutions_cedar_solve.json").read_text())
    half_fov = np.radians([r["FOV"] for r in ref.values()]) / 2
    no_refr = res2["cameras"][0]
    sigma = np.hypot(edge_angle_sigma_rad(no_refr), half_fov.std(ddof=1) / np.sqrt(len(half_fov)))
    assert abs(edge_angle_rad(no_refr) - half_fov.mean()) <= 3 * sigma
    atm = Atmosphere.at_site(0.0)  # the session gives no weather: the standard atmosphere at sea level
    A, _ = erfa.refco(atm.pressure_hpa, atm.temperature_c, atm.relative_humidity, atm.wavelength_um)
    theta = half_fov.mean()
    shrink = edge_angle_rad(no_refr) - edge_angle_rad(cam)
    assert A * theta <= shrink <= A * theta / np.cos(np.radians(50.0)) ** 2
