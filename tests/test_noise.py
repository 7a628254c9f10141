"""Star noise by brightness (estimation/noise.py): the model's pieces against their definitions, and the estimator's model against the simulator's true per-star noise
on a session to the faint limit (the `faint` preset: centroid σ 0.05 px at Hp 4 doubling every
1.5 mag, 0.8″ image motion per star)."""

import numpy as np
import pytest

import helpers

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import noise
from factorgraph_cal.io import results as rs
from factorgraph_cal.simulation import simulate as sim


def test_model_interpolates_the_class_variances_and_has_a_file_form():
    m = noise.NoiseModel("flux", (-np.inf, 500.0, 2000.0, np.inf), (250.0, 1000.0, 4000.0), (0.2, 0.1, 0.06),
                         (40, 50, 60))
    # at the centres the classes' σ; between them σ² linear in log b; beyond them flat
    np.testing.assert_allclose(m.sigma_of(np.array([250.0, 1000.0, 4000.0])), [0.2, 0.1, 0.06], rtol=1e-15)
    mid = np.sqrt(250.0 * 1000.0)
    assert m.sigma_of(np.array([mid]))[0] == pytest.approx(np.sqrt((0.2**2 + 0.1**2) / 2), rel=1e-12)
    np.testing.assert_allclose(m.sigma_of(np.array([10.0, 1e6])), [0.2, 0.06], rtol=1e-15)
    back = noise.NoiseModel.from_dict(m.to_dict())
    assert back == m
    assert m.to_dict()["edges"][0] is None and m.to_dict()["edges"][-1] is None  # JSON has no infinities


def test_class_edges_are_magnitude_steps_with_enough_stars():
    rng = np.random.default_rng(2)
    mag = rng.uniform(3, 9.5, size=4000) ** 1.0
    b = noise.brightness_from_magnitude(mag)
    e = noise.class_edges(b)
    k = noise.class_of(b, e)
    counts = np.bincount(k)
    assert np.all(counts >= noise.MIN_STARS_PER_CLASS)
    inner = e[1:-1]
    ratios = inner[1:] / inner[:-1]  # consecutive inner edges: whole 1-mag steps (a factor 10^0.4 each)
    steps = np.log10(ratios) / 0.4
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert noise.class_edges(b[:10]).tolist() == [-np.inf, np.inf]  # too few stars: one class


@pytest.fixture(scope="module")
def faint_session(tmp_path_factory):
    cfg = sim.load_config("faint")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    cfg["noise"]["wrong_id_fraction"] = 0.0
    out = sim.simulate(cfg, seed=4)
    return out.session, cfg


def _true_sigma_px(mag, cfg):
    """The simulator's per-star, per-axis noise on the ideal plane: the centroid's
    hypot(floor, σ_ref 10^(0.2 (mag − ref))) and the independent image motion (″ → px at a/F)."""
    n = cfg["noise"]
    cam = cfg["camera"][0]
    px_rad = cam["pixel_size_um"] * 1e-3 / cam["focal_length_mm"]
    centroid = np.hypot(n["centroid_sigma_floor_px"], n["centroid_sigma_px"] * 10 ** (0.2 * (mag - n["centroid_mag_ref"])))
    motion = n["image_motion_independent_arcsec"] * ARCSEC_RAD / px_rad
    return np.hypot(centroid, motion)


def test_brightness_model_recovers_the_simulated_noise(faint_session):
    """Per class with ≥ 300 stars the measured σ and the model's σ at the class's stars agree with the
    simulator's RMS σ of those stars within 10 % (the estimate's own relative sd is 1/√(4n) ≤ 3 % for a
    per-axis σ from n stars; the rest is the model's three-parameter smoothness and the common image
    motion, 0.3″, which the tilts take)."""
    s, cfg = faint_session
    c = cal.calibrate(s, cal.Options(noise_model="brightness"))
    cat = s.catalog()
    det = s.detections
    for cam in c.cameras:
        m = cam.noise_model
        assert m.kind == "flux"
        rows = np.flatnonzero(det.camera == cam.id)
        mag = cat.mag[cat.index_of(det.star_id[rows])]
        flux = det.flux[rows]
        k = noise.class_of(flux, m.edges)
        checked = 0
        for j, n in enumerate(m.n_stars):
            if n < 300:
                continue
            sel = k == j
            true_rms = float(np.sqrt(np.mean(_true_sigma_px(mag[sel], cfg) ** 2)))
            model_rms = float(np.sqrt(np.mean(m.sigma_of(flux[sel]) ** 2)))
            assert m.sigma_px[j] == pytest.approx(true_rms, rel=0.10), (cam.id, j)
            assert model_rms == pytest.approx(true_rms, rel=0.10), (cam.id, j)
            checked += 1
        assert checked >= 3  # the faint preset spans several magnitudes with hundreds of stars each
        # faint stars are noisier than bright ones by more than 3× over the session's range
        assert m.sigma_of(np.array([np.min(flux)]))[0] > 3 * m.sigma_of(np.array([np.max(flux)]))[0]


def test_brightness_model_is_in_results_and_no_worse_than_one_level(faint_session):
    s, _ = faint_session
    one = cal.calibrate(s, cal.Options(noise_model="single"))
    by_b = cal.calibrate(s, cal.Options(noise_model="brightness"))
    res = rs.results_dict(by_b)
    for c in res["cameras"]:
        back = noise.NoiseModel.from_dict(c["noise_model"])
        assert len(back.sigma_px) == len(back.edges) - 1 >= 3
    rs.validate_results(res, "results.json")
    # the covariance: with the faint stars weighted as they are, the predicted mapping is tighter
    pred_one = {c["id"]: c["mapping_sigma_arcsec"] for c in rs.results_dict(one)["cameras"]}
    for c in res["cameras"]:
        assert c["mapping_sigma_arcsec"] < pred_one[c["id"]]
    with pytest.raises(ValueError, match="noise_model"):
        cal.calibrate(s, cal.Options(noise_model="per-star"))


def test_report_plots_the_noise_model(faint_session, tmp_path):
    from factorgraph_cal.inspection import report

    s, _ = faint_session
    c = cal.calibrate(s, cal.Options(noise_model="brightness"))
    page = report.build_html(rs.results_dict(c), c.detections)
    assert 'id="vs-noise"' in page or "vs-noise" in page
    assert report.noise_png(rs.results_dict(c)["cameras"])[:8] == b"\x89PNG\r\n\x1a\n"


def test_faint_limit_study_matches_its_prediction(tmp_path):
    """Issue 18's faint-limit session (the `faint` preset as it is: 138 frames, ≈ 70 k stars; about a
    minute): with the noise by brightness every configuration's σ_X at R = 5, 10, 17 is within
    25 % of its prediction (the issue's bound; with one noise level the predictions are 3–4× too
    pessimistic, set by the faint stars while the study uses the brightest), and every multi-camera
    configuration is ≥ 3× more accurate than every single camera for R ≥ 6."""
    s = sim.write_simulation(sim.simulate(sim.load_config("faint"), seed=3), tmp_path / "s")
    sigma = helpers.study_within_its_prediction(s, tmp_path)
    singles = [c for c in {k[0] for k in sigma} if "+" not in c]
    multis = [c for c in {k[0] for k in sigma} if "+" in c]
    for R in range(6, 18):
        worst_multi = max(sigma[(c, R)] for c in multis if (c, R) in sigma)
        best_single = min(sigma[(c, R)] for c in singles if (c, R) in sigma)
        assert best_single >= 3 * worst_multi, R


def test_summary_opens_with_the_virtual_cameras_accuracy(tmp_path):
    """The summary's first lines: each camera's mapping, then the virtual camera's predicted attitude
    accuracy at R = 10 (all cameras) — its per-frame part between the all-star attitude's and a single
    camera's (R = 10 stars of three cameras against more stars, or one camera's), below the total."""
    import json

    from factorgraph_cal.analysis import virtual_camera as vcm
    from factorgraph_cal.cli.main import main

    out = tmp_path / "cal"
    assert main(["calibrate", "data/sample-session", "-o", str(out), "--no-report", "--quiet"]) == 0
    lines = (out / "summary.txt").read_text(encoding="utf-8").splitlines()
    assert lines[1].startswith("verdict: ADEQUATE") and lines[2].startswith("mapping accuracy")
    assert lines[3].startswith("time offsets (mid-exposure − frame time): cam2 ")  # 3 positions: estimated
    assert lines[4].startswith("virtual camera attitude")
    vc = json.loads((out / "results.json").read_text(encoding="utf-8"))["virtual_camera"]
    assert vc["R"] == 10 and vc["n_frames"] == 138
    assert 0.3 < vc["per_frame_sigma_arcsec_median"] < vc["total_sigma_arcsec_median"]
    assert f"{vc['per_frame_sigma_arcsec_median']:.2f}″ per frame" in lines[4]
    # the same numbers from the analysis function itself, on the written results
    from factorgraph_cal.io.session import read_session
    s = read_session("data/sample-session")
    res = json.loads((out / "results.json").read_text(encoding="utf-8"))
    again = vcm.attitude_accuracy(res, s, vcm.VirtualCamera.from_results(out / "results.json", s).detections)
    assert again["per_frame_sigma_arcsec_median"] == pytest.approx(vc["per_frame_sigma_arcsec_median"], rel=1e-9)
