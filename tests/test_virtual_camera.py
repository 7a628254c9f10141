"""The virtual camera: each part of P_θ against a known answer or a Monte Carlo of the same
perturbation; P_θ against the empirical error with true attitudes; the two commands."""

import csv

import numpy as np
import pytest

import helpers
from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.analysis import consensus, study
from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.estimation.calibrate import Options, calibrate
from factorgraph_cal.cli import main
from factorgraph_cal.io.results import calibration_files, write_outputs
from factorgraph_cal.io.session import read_session

ARCSEC = vcm.ARCSEC_RAD


def synthetic_vc(cov=None, params=(), sigma_px=0.1, sigma_c_rad=0.0):
    a = 6.9e-3
    cams = {
        "cam1": vcm.CalibratedCamera("cam1", np.eye(3), cm.Intrinsics(106.0, 1023.5, 1023.5, 0.004, 0.0, a), sigma_px),
        "cam2": vcm.CalibratedCamera("cam2", ro.matrix_from_ypr_deg([0, 25, 0]),
                                     cm.Intrinsics(106.0, 1023.0, 1024.0, -0.003, 0.0, a), sigma_px),
    }
    cov = np.zeros((0, 0)) if cov is None else cov
    return vcm.VirtualCamera(cams, list(params), cov, sigma_c_rad, "full", None, True, "cam1", {}, frozenset())


def stars(rng, vc, counts):
    cam, x, y = [], [], []
    for cid, k in counts.items():
        cam += [cid] * k
        x += list(rng.uniform(0, 2047, k))
        y += list(rng.uniform(0, 2047, k))
    return np.array(cam), np.array(x), np.array(y)


def monte_carlo(vc, cam, x, y, perturb, n=3000, seed=0):
    """Empirical covariance of the Wahba attitude error (VF axes) under a perturbation of the directions."""
    rng = np.random.default_rng(seed)
    R_true = ro.exp_so3([0.3, -0.2, 1.0])
    e = np.empty((len(x), 3))
    for cid in np.unique(cam):
        m = cam == cid
        e[m] = vc.directions_vf(cid, x[m], y[m])
    s_enu = e @ R_true.T
    sig = np.array([vc.sigma_rad(c) for c in cam])
    th = []
    for _ in range(n):
        R = vcm.pooled_attitude(perturb(rng, e), s_enu, sig)
        th.append(ro.log_so3(R_true.T @ R))
    th = np.array(th)
    return th.T @ th / n


def test_fluctuation_part_equals_K_and_a_monte_carlo():
    vc = synthetic_vc()
    rng = np.random.default_rng(1)
    cam, x, y = stars(rng, vc, {"cam1": 6, "cam2": 5})
    P = vcm.error_model(vc, cam, x, y)
    for part in ("image_motion", "intrinsics", "orientation", "cross"):
        assert not P[part].any()
    sig = np.array([vc.sigma_rad(c) for c in cam])

    def noise(rng, e):
        d = e + rng.normal(size=e.shape) * sig[:, None]
        return d / np.linalg.norm(d, axis=1, keepdims=True)  # isotropic 3-D noise, normalized: σ per tangent axis

    emp = monte_carlo(vc, cam, x, y, noise)
    # 3000 draws: each element of the covariance to ≈ 3 %·scale; 10 % tolerance on the diagonal
    np.testing.assert_allclose(np.diag(emp), np.diag(P["fluctuation"]), rtol=0.1)


def test_orientation_part_is_the_cameras_covariance_rotated_into_vf():
    """All stars in one camera: P_θ's orientation part = R_vf_cam P_α R_vf_camᵀ (issue 6's known answer)."""
    P_alpha = np.diag([4.0, 1.0, 9.0]) * ARCSEC**2
    P_alpha[0, 2] = P_alpha[2, 0] = 1.5 * ARCSEC**2
    vc = synthetic_vc(P_alpha, ["cam2.rot_x", "cam2.rot_y", "cam2.rot_z"])
    rng = np.random.default_rng(2)
    cam, x, y = stars(rng, vc, {"cam2": 8})
    P = vcm.error_model(vc, cam, x, y)
    R = vc.cameras["cam2"].R_vf_cam
    np.testing.assert_allclose(P["orientation"], R @ P_alpha @ R.T, rtol=1e-9, atol=1e-24)


def test_intrinsics_part_matches_a_monte_carlo_of_the_intrinsics():
    names = ["cam1.F_mm", "cam1.x0_px", "cam1.y0_px", "cam1.k1", "cam1.k2"]
    P_p = np.diag([0.01, 0.5, 0.5, 0.003, 0.3]) ** 2
    vc = synthetic_vc(P_p, names)
    rng = np.random.default_rng(3)
    cam, x, y = stars(rng, vc, {"cam1": 7, "cam2": 6})
    P = vcm.error_model(vc, cam, x, y)
    c1 = vc.cameras["cam1"]
    m = cam == "cam1"
    L = np.linalg.cholesky(P_p)

    def perturb(rng, e):
        p = c1.intrinsics.vector + L @ rng.standard_normal(5)
        out = e.copy()
        out[m] = cm.raster_to_direction(x[m], y[m], cm.Intrinsics.from_vector(p, c1.intrinsics.pixel_size_mm))
        return out

    emp = monte_carlo(vc, cam, x, y, perturb)
    np.testing.assert_allclose(np.diag(emp), np.diag(P["intrinsics"]), rtol=0.1)


def test_image_motion_part_matches_a_monte_carlo_of_common_tilts():
    vc = synthetic_vc(sigma_c_rad=1.0 * ARCSEC)
    rng = np.random.default_rng(4)
    cam, x, y = stars(rng, vc, {"cam1": 6, "cam2": 6})
    P = vcm.error_model(vc, cam, x, y)

    def tilt(rng, e):
        out = e.copy()
        for cid in ("cam1", "cam2"):
            mm = cam == cid
            t = np.r_[rng.normal(scale=vc.image_motion_sigma_rad, size=2), 0.0]
            out[mm] = e[mm] @ ro.exp_so3(vc.cameras[cid].R_vf_cam @ t).T
        return out

    emp = monte_carlo(vc, cam, x, y, tilt)
    np.testing.assert_allclose(np.diag(emp), np.diag(P["image_motion"]), rtol=0.1)


def test_predicted_sigma_matches_the_error_against_true_attitudes(tmp_path):
    """Held true intrinsics (so that VF is the true VF): P_θ's total against the empirical error versus the
    true attitudes, pooled over the frames of two sessions, within ±25 % for every configuration at R = 5,
    10, 17 (configurations with fewer than 40 pooled frames are not judged).

    Pooled as ``sqrt(mean_frames(θ² / tr P_θ))``: the predicted σ varies by 5× between frames (at small R
    the brightest stars of a pair may all lie in one camera), and a ratio of means would rest on those few
    frames (its spread ≈ 25 % on two sessions); normalized per frame, ≈ 270 frames × 3 axes give a
    statistic whose sampling spread is ≈ 5 %, so ±25 % judges the model, not the luck of the draw."""
    cfg = sim.load_config("paper")
    cfg["scene"]["factory_values"] = "truth"
    pooled = {}
    for seed in (201, 202):
        s = read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp_path / f"s{seed}"))
        cal = calibrate(s, Options(fix_intrinsics=True))
        out = write_outputs(tmp_path / f"c{seed}", calibration_files(cal))
        vc = vcm.VirtualCamera.from_results(out / "results.json", s)
        truth = {f.frame: f.R_enu_vf for f in s.truth.frames}
        fs = vcm.frame_stars(s, vc)
        from factorgraph_cal.analysis.study import configurations

        for conf in configurations(vc.cameras):
            for R in (5, 10, 17):
                for f, st in fs.items():
                    a = vcm.attitude_of(vc, st, conf, R)
                    if a is None:
                        continue
                    th2 = ro.angle_rad(truth[f].T @ a[0]) ** 2
                    pooled.setdefault((conf, R), []).append((th2, np.trace(a[1]["total"])))
    judged = 0
    for key, v in pooled.items():
        if len(v) < 40:
            continue
        v = np.array(v)
        ratio = np.sqrt(np.mean(v[:, 0] / v[:, 1]))
        assert 0.75 <= ratio <= 1.25, (key, ratio)
        judged += 1
    assert judged >= 18  # of the 21 (configuration, R) cells


@pytest.fixture(scope="module")
def sample_calibration(tmp_path_factory):
    out = tmp_path_factory.mktemp("vc") / "cal"
    assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet"]) == 0
    return out


def test_attitude_command(sample_calibration, capsys):
    out = sample_calibration / "att.csv"
    assert main(["attitude", str(helpers.SAMPLE_SESSION), "--calibration", str(sample_calibration / "results.json"),
                 "--cameras", "cam1,cam3", "--brightest", "10", "-o", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    session = read_session(helpers.SAMPLE_SESSION)
    assert len(rows) == len(session.frames) and all(r["n_stars"] == "10" for r in rows)
    # against the simulator's true attitudes (no offset removed: the σ includes the calibration's own error,
    # ≈ 10″ here, common to all frames): every frame within 3σ (measured RMS of θ/σ 0.61, max 0.88)
    R_true = {f.frame: f.R_enu_vf for f in session.truth.frames}
    for r in rows:
        R = ro.matrix_from_ypr_deg([float(r["psi_deg"]), float(r["theta_deg"]), float(r["gamma_deg"])])
        assert ro.angle_rad(R_true[int(r["frame"])].T @ R) / ARCSEC < 3 * float(r["sigma_arcsec"]), r["frame"]
    assert main(["attitude", str(helpers.SAMPLE_SESSION), "--calibration", str(sample_calibration / "results.json"),
                 "--cameras", "cam9"]) == 2
    assert "cam9" in capsys.readouterr().err


def test_study_command(sample_calibration, capsys):
    out = sample_calibration / "study"
    assert main(["study", str(helpers.SAMPLE_SESSION), "--calibration", str(sample_calibration / "results.json"),
                 "-o", str(out), "--quiet"]) == 0
    rows = list(csv.DictReader((out / "study.csv").open()))
    # the closing summary states the smallest gain and the worst pair of the written study.csv
    sig = {(r["configuration"], int(r["R"])): float(r["sigma_arcsec"]) for r in rows}
    R6, pairs = range(6, 18), ("cam1+cam2", "cam1+cam3", "cam2+cam3")
    gain = min(min(sig[c, R] for c in ("cam1", "cam2", "cam3")) / max(sig[c, R] for c in (*pairs, "cam1+cam2+cam3"))
               for R in R6)
    excess = max(sig[c, R] / sig["cam1+cam2+cam3", R] - 1 for c in pairs for R in R6)
    text = capsys.readouterr().out
    assert f"at least {gain:.1f}× more accurate" in text and f"is {100 * excess:.0f} % above" in text
    assert list(rows[0]) == ["configuration", "R", "n_frames", "sigma_arcsec", "predicted_sigma_arcsec"]
    confs = {r["configuration"] for r in rows}
    assert confs == {"cam1", "cam2", "cam3", "cam1+cam2", "cam1+cam3", "cam2+cam3", "cam1+cam2+cam3"}
    assert {int(r["R"]) for r in rows} == set(range(4, 18))
    for name in ("figure2.png", "figure3.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # the qualitative result on the sample: at R = 17 every camera pair and the triple beat every single camera
    s17 = {r["configuration"]: float(r["sigma_arcsec"]) for r in rows if r["R"] == "17"}
    assert max(v for k, v in s17.items() if "+" in k) * 2 < min(v for k, v in s17.items() if "+" not in k)


def test_study_against_the_truth_reduces_to_the_published_study_when_psi_is_the_truth(sample_calibration):
    """With the calibrated attitudes replaced by rotations of the true ones by one constant D (a VF
    offset, 20″), truth_reference recovers D to 1e-6″ and the study against the truth equals the
    published study (against ψ_n) number for number."""
    import dataclasses

    from factorgraph_cal.analysis import study

    session = read_session(helpers.SAMPLE_SESSION)
    vc = vcm.VirtualCamera.from_results(sample_calibration / "results.json", session)
    D = ro.exp_so3(np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25) * 20 * ARCSEC)
    vc_true = dataclasses.replace(vc, frames={tf.frame: tf.R_enu_vf @ D for tf in session.truth.frames})
    ref, d_arcsec = study.truth_reference(session, vc_true)
    assert d_arcsec == pytest.approx(20.0, abs=1e-6)
    stars_ = vcm.frame_stars(session, vc_true)
    on_psi, _ = study.run_study(vc_true, stars_, r_range=[5, 17])
    on_truth, _ = study.run_study(vc_true, stars_, r_range=[5, 17], truth=ref)
    assert [r["configuration"] for r in on_psi] == [r["configuration"] for r in on_truth]
    for a, b in zip(on_psi, on_truth):
        assert b["sigma_arcsec"] == pytest.approx(a["sigma_arcsec"], abs=1e-6)  # ″; rounding of the SVD only


def test_study_against_the_truth_matches_its_prediction(sample_calibration, tmp_path):
    """Estimated intrinsics, two simulated sessions (the sample and seed 201): σ_X against the true attitudes
    (VF offset removed) against its prediction (P_fl + P_im)_sub + (J_sub − J̄_all) P_cal (J_sub − J̄_all)ᵀ,
    pooled as sqrt(Σ n σ² / Σ n σ_pred²), within ±25 % for every configuration at R = 10 and 17.

    R = 5 is left out: there a pair's five brightest stars lie in one camera in a few frames, whose
    θ² (10× the others) carry the mean, and the ratio spreads by ±35 % between sessions (measured
    0.62–1.06 for cam1+cam3 over seeds 201–203); at R ≥ 10 it spreads by ≈ ±10 % (measured 0.73–1.10)."""
    from factorgraph_cal.analysis import study

    sessions = [(read_session(helpers.SAMPLE_SESSION), sample_calibration / "results.json")]
    s = read_session(sim.write_simulation(sim.simulate(sim.load_config("paper"), seed=201), tmp_path / "s201"))
    out = write_outputs(tmp_path / "c201", calibration_files(calibrate(s, Options())))
    sessions.append((s, out / "results.json"))
    pooled = {}
    for s, res in sessions:
        vc = vcm.VirtualCamera.from_results(res, s)
        truth, d_arcsec = study.truth_reference(s, vc)
        assert 1.0 < d_arcsec < 60.0  # ″: the reference camera's principal point, ±1 px ≈ 13″, moves VF
        rows, _ = study.run_study(vc, vcm.frame_stars(s, vc), r_range=[10, 17], truth=truth)
        for r in rows:
            p = pooled.setdefault((r["configuration"], r["R"]), [0.0, 0.0])
            p[0] += r["n_frames"] * r["sigma_arcsec"] ** 2
            p[1] += r["n_frames"] * r["predicted_sigma_arcsec"] ** 2
    assert len(pooled) == 14
    for key, (measured, predicted) in pooled.items():
        assert 0.75 <= np.sqrt(measured / predicted) <= 1.25, key


def test_study_against_the_truth_needs_a_simulated_session(sample_calibration, tmp_path, capsys):
    import shutil

    sess = tmp_path / "no-truth"
    shutil.copytree(helpers.SAMPLE_SESSION, sess)
    (sess / "truth.toml").unlink()
    assert main(["study", str(sess), "--calibration", str(sample_calibration / "results.json"),
                 "--reference", "truth", "-o", str(tmp_path / "st"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "truth.toml" in err and "simulated session" in err
    assert not (tmp_path / "st").exists()


def test_select_stars_brightest_and_balanced():
    """Brightest first: cam1 holds the four brightest. 'brightest' takes them; 'balanced' takes every
    camera's brightest, then every camera's second, … (each round in brightness order), and a camera
    that runs out leaves its turns to the others."""
    camera = np.array(["cam1", "cam1", "cam1", "cam1", "cam2", "cam3", "cam2", "cam1"])
    assert vcm.select_stars(camera, 4).tolist() == [0, 1, 2, 3]
    assert vcm.select_stars(camera, 4, "balanced").tolist() == [0, 1, 4, 5]  # ranks 0,0,0 then cam1's second
    assert vcm.select_stars(camera, 6, "balanced").tolist() == [0, 1, 2, 4, 5, 6]
    assert vcm.select_stars(camera, 8, "balanced").tolist() == list(range(8))  # cam3 out: the others fill in
    assert vcm.select_stars(camera[:4], 3, "balanced").tolist() == [0, 1, 2]  # one camera: as brightest
    with pytest.raises(ValueError, match="selection"):
        vcm.select_stars(camera, 3, "faintest")


def test_balanced_selection_spans_the_cameras_on_the_sample(sample_calibration):
    """On the sample, the 6 brightest stars of cam1+cam3 have ≤ 1 star in one camera in most frames
    (the published rule); balanced, every frame has 3 + 3, and the pair's σ_X at R = 6 falls by more than
    20 % (measured 2.66″ → 2.01″; the triple's 1.76″ → 1.71″) while single cameras are unchanged."""
    session = read_session(helpers.SAMPLE_SESSION)
    vc = vcm.VirtualCamera.from_results(sample_calibration / "results.json", session)
    fs_all = vcm.frame_stars(session, vc)
    minority = {"brightest": [], "balanced": []}
    for fs in fs_all.values():
        idx = np.flatnonzero(np.isin(fs.camera, ["cam1", "cam3"]))
        for sel in minority:
            cams = fs.camera[idx[vcm.select_stars(fs.camera[idx], 6, sel)]]
            minority[sel].append(min(np.sum(cams == "cam1"), np.sum(cams == "cam3")))
    assert np.mean(np.array(minority["brightest"]) <= 1) > 0.5
    assert min(minority["balanced"]) == 3
    from factorgraph_cal.analysis import study

    sig = {}
    for sel in ("brightest", "balanced"):
        rows, _ = study.run_study(vc, fs_all, r_range=[6], selection=sel)
        sig[sel] = {r["configuration"]: r["sigma_arcsec"] for r in rows}
    assert sig["balanced"]["cam1+cam3"] < 0.8 * sig["brightest"]["cam1+cam3"]
    for c in ("cam1", "cam2", "cam3"):
        assert sig["balanced"][c] == sig["brightest"][c]


def test_configuration_summary_by_hand():
    """Three cameras, two values of R: the gain is the smallest best-single / worst-multi ratio, the
    excess the largest pair / triple − 1 (numbers chosen so that each extreme sits at a different R)."""
    from factorgraph_cal.analysis import study

    sigma = {}
    for R, singles, pairs, triple in ((6, (14.0, 16.0, 18.0), (2.0, 3.2, 2.2), 2.0),
                                      (7, (8.0, 9.0, 9.5), (1.5, 1.6, 2.1), 1.4)):
        for c, v in zip(("a", "b", "c"), singles):
            sigma[c, R] = v
        for c, v in zip(("a+b", "a+c", "b+c"), pairs):
            sigma[c, R] = v
        sigma["a+b+c", R] = triple
    s = study.configuration_summary(sigma, ["a", "b", "c"], r_range=[6, 7])
    assert s["gain"] == {"value": 8.0 / 2.1, "R": 7, "single": "a", "multi": "b+c"}  # R = 6: 14/3.2 = 4.4
    assert s["excess"] == {"value": pytest.approx(0.6), "R": 6, "configuration": "a+c"}  # 3.2/2; R = 7: 50 %
    assert study.configuration_summary({("a", 6): 1.0, ("b", 6): 2.0, ("a+b", 6): 0.5}, ["a", "b"], [6]) == {
        "gain": {"value": 2.0, "R": 6, "single": "a", "multi": "a+b"}, "excess": None}


def test_truth_prediction_calibration_term_vanishes_for_equal_jacobians():
    """(P_fl + P_im)_sub + (J_sub − J̄_all) P_cal (J_sub − J̄_all)ᵀ: with the subset's calibration Jacobian
    equal to the frames' mean, the calibration error is all in D and the prediction is the noise alone;
    with a difference ΔJ it adds tr(ΔJ P ΔJᵀ)."""
    from factorgraph_cal.analysis import study

    rng = np.random.default_rng(3)
    P_cal = np.diag(rng.uniform(1e-10, 1e-9, 5))
    vc = synthetic_vc(cov=P_cal, params=[f"p{k}" for k in range(5)])
    J = rng.normal(size=(3, 5))
    parts = {"fluctuation": np.diag([1e-12, 2e-12, 3e-12]), "image_motion": np.diag([1e-13, 0.0, 1e-13]),
             "calibration_jacobian": J}
    noise = 6e-12 + 2e-13
    assert study._truth_variance(vc, parts, J) == pytest.approx(noise, rel=1e-12)
    dJ = rng.normal(size=(3, 5))
    assert study._truth_variance(vc, parts, J - dJ) == pytest.approx(noise + np.trace(dJ @ P_cal @ dJ.T), rel=1e-12)


def test_study_with_near_miss_duplicate_ids_matches_its_prediction(tmp_path, capsys):
    """Issue 17: a session whose misidentifications include near misses (the id of the nearest other
    star detected in the same frame and camera, so the id appears twice there, as real identifiers err):
    the calibration excludes both stars of such a pair, and so must the virtual camera. Before, the
    study kept them and reported σ_X of 170–5900″ against predictions of 1–19″ on this session; now
    every configuration's σ_X at R = 5, 10, 17 is within 25 % of its prediction (the issue's bound;
    measured worst 24 %, cam3 at R = 17, the single camera's one-σ pessimism of issue 18)."""

    cfg = sim.load_config("paper")
    cfg["noise"]["wrong_id_fraction"] = 0.02
    cfg["noise"]["wrong_id_near_fraction"] = 0.5
    s = sim.write_simulation(sim.simulate(cfg, seed=3), tmp_path / "s")
    det = read_session(s).detections
    from factorgraph_cal.io.session import duplicate_id_mask

    assert duplicate_id_mask(det.frame, det.camera, det.star_id).sum() >= 100  # the near misses made duplicates
    helpers.study_within_its_prediction(s, tmp_path)


# ----------------------------------------------------------------------------- issue 18: screening, noise model


def _frame_with(vc, counts, seed=0, sigma_rad=None):
    """A synthetic frame: stars of ``counts`` per camera, their catalog directions the true attitude of their
    measured ones plus noise of each camera's sigma (rad); returns FrameStars and the true R_enu_vf."""
    rng = np.random.default_rng(seed)
    cam, x, y = stars(rng, vc, counts)
    e = np.empty((len(x), 3))
    for cid in np.unique(cam):
        m = cam == cid
        e[m] = vc.directions_vf(cid, x[m], y[m])
    R_true = ro.exp_so3([0.3, -0.2, 1.0])
    sig = np.array([vc.sigma_rad(c) for c in cam]) if sigma_rad is None else sigma_rad
    d = np.zeros((len(x), 3))
    d[:, :2] = sig[:, None] * rng.standard_normal((len(x), 2))
    s_enu = np.einsum("kij,kj->ki", ro.exp_so3(d), e) @ R_true.T
    fs = vcm.FrameStars(0, cam, x, y, s_enu, np.linspace(2.0, 1.0, len(x)))
    return fs, R_true


def _plant(fs, rows, offsets_arcsec, seed=1):
    """``fs`` with the catalog directions of ``rows`` moved by ``offsets_arcsec`` (a wrong id's neighbour)."""
    import dataclasses

    rng = np.random.default_rng(seed)
    s = fs.s_enu.copy()
    for r, off in zip(rows, offsets_arcsec):
        axis = np.cross(s[r], rng.normal(size=3))
        s[r] = ro.exp_so3(axis / np.linalg.norm(axis) * off * ARCSEC) @ s[r]
    return dataclasses.replace(fs, s_enu=s)


def test_consensus_rejects_a_planted_wrong_id():
    """Two cameras 25° apart, 15 + 15 stars with σ = 0.1 px (1.34″): a wrong id 0.3° (1080″) off is outside
    every pair rotation's tolerance (10 σ_r,p, 50–75″ here for pairs 15°–25° apart) and is the only star
    consensus drops, whichever pairs it spoils; one 12σ off (16″: inside the coarse consensus tolerance) is
    dropped by the iterative rejection (χ² ≈ 144 ≫ 18.42); none of the 30 good stars is (each has p = 1e-4).
    With 13 of 30 wrong (a minority, 300–3000″ off) all 13 go; with 16 of 30 there is no majority and the
    frame has no stars left."""
    vc = synthetic_vc()
    fs, R_true = _frame_with(vc, {"cam1": 15, "cam2": 15})
    assert consensus.screen_frame(vc, fs).all()
    gross = _plant(fs, [3], [1080.0])
    e = np.concatenate([vc.directions_vf(c, gross.x_px[gross.camera == c], gross.y_px[gross.camera == c])
                        for c in ("cam1", "cam2")])
    sig = gross.sigma_rad(vc)
    mask = consensus.consensus(e, gross.s_enu, sig)
    assert np.flatnonzero(~mask).tolist() == [3]
    both = _plant(fs, [3, 20], [1080.0, 12 * vc.sigma_rad("cam2") / ARCSEC])
    keep = consensus.screen_frame(vc, both)
    assert np.flatnonzero(~keep).tolist() == [3, 20]
    screened = consensus.screen(vc, {0: both})[0]
    assert screened.n_rejected() == 2 and screened.n_rejected(["cam1"]) == 1 and len(screened.camera) == 28
    R = vcm.attitude_of(vc, screened)[0]
    sigma = vcm.sigma_arcsec(vcm.attitude_of(vc, screened)[1]["total"])  # 1.16″: the 28 good stars' P_θ
    assert ro.angle_rad(R_true.T @ R) / ARCSEC < 3 * sigma  # measured 0.18″
    rng = np.random.default_rng(2)
    wrong = np.sort(rng.choice(30, 13, replace=False))
    keep = consensus.screen_frame(vc, _plant(fs, wrong, rng.uniform(300, 3000, 13)))
    assert np.flatnonzero(~keep).tolist() == wrong.tolist()
    wrong = np.sort(rng.choice(30, 16, replace=False))
    assert not consensus.screen_frame(vc, _plant(fs, wrong, rng.uniform(300, 3000, 16))).any()


def test_star_sigmas_come_from_the_noise_model_of_the_right_brightness():
    """With a noise model, each star's σ is σ_px(b)/f_px with b the flux for a "flux" model and 10^(−0.4 Hp)
    for a "catalog" one; without, the camera's one σ; attitude_of weights the stars so (the fluctuation
    part equals K = (Σ w (I − eeᵀ))⁻¹ with w = 1/σ_r²)."""
    import dataclasses

    class Model:  # NoiseModel's interface as the virtual camera uses it: kind and sigma_of (its format is estimation's)
        def __init__(self, kind, scale):
            self.kind, self.scale = kind, scale

        def sigma_of(self, b):
            return self.scale / np.sqrt(np.asarray(b, float))

    vc = synthetic_vc()
    flux_model, cat_model = Model("flux", 0.1 * np.sqrt(500.0)), Model("catalog", 0.2 * np.sqrt(0.01))
    cams = {"cam1": dataclasses.replace(vc.cameras["cam1"], noise_model=flux_model),
            "cam2": dataclasses.replace(vc.cameras["cam2"], noise_model=cat_model)}
    vc_nm = dataclasses.replace(vc, cameras=cams)
    cam = np.array(["cam1", "cam2", "cam2"])
    flux, catalog = np.array([500.0, 4000.0, 4000.0]), np.array([0.01, 0.02, 0.005])
    f_px = vc.cameras["cam1"].intrinsics.focal_length_px
    expect = np.array([0.1, 0.2 * np.sqrt(0.01 / 0.02), 0.2 * np.sqrt(0.01 / 0.005)]) / f_px
    np.testing.assert_allclose(vc_nm.star_sigma_rad(cam, flux, catalog), expect, rtol=1e-12)
    np.testing.assert_allclose(vc.star_sigma_rad(cam, flux, catalog), [vc.sigma_rad(c) for c in cam], rtol=1e-12)
    fs, _ = _frame_with(vc, {"cam1": 8, "cam2": 8})
    fs = dataclasses.replace(fs, catalog_brightness=np.linspace(0.02, 0.002, 16))
    R, parts, n = vcm.attitude_of(vc_nm, fs)
    e = np.concatenate([vc.directions_vf(c, fs.x_px[fs.camera == c], fs.y_px[fs.camera == c]) for c in ("cam1", "cam2")])
    w = 1.0 / fs.sigma_rad(vc_nm) ** 2
    K = np.linalg.inv(np.einsum("r,rij->ij", w, np.eye(3)[None] - e[:, :, None] * e[:, None, :]))
    np.testing.assert_allclose(parts["fluctuation"], K, rtol=1e-9)


def test_study_table_columns_never_run_together():
    """Issue 18: σ_X of 368780″ ran into its neighbour. Every cell is right-aligned in a column two spaces
    wider than its widest cell, so splitting a line on whitespace gives the configuration and its cells."""
    rows = [{"configuration": c, "R": R, "sigma_arcsec": s, "predicted_sigma_arcsec": p}
            for c, s, p in (("cam1", 368780.123, 435.0), ("cam1+cam2", 2.5, 2.4), ("cam1+cam2+cam3", 1e12, 3e11))
            for R in (5, 10, 17)]
    lines = study.table_lines(rows)
    assert lines[0].split()[:4] == ["configuration", "R=5", "R=10", "R=17"]
    assert lines[1].split() == ["cam1"] + ["368780/435.0"] * 3
    assert lines[2].split() == ["cam1+cam2"] + ["2.50/2.4"] * 3
    assert lines[3].split() == ["cam1+cam2+cam3"] + ["1e+12/3e+11"] * 3
    assert len({len(x) for x in lines[1:]}) == 1  # aligned
