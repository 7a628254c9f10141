"""Calibration against simulations with known truth, and the fgcal calibrate command."""

import json
import shutil

import gtsam
import numpy as np
import pytest
import yaml

import helpers
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.analysis import evaluate
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.analysis import montecarlo as mc
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.cli import main
from factorgraph_cal.io.session import read_session

ARCSEC = np.pi / (180 * 3600)
MAPPING_LIMIT_ARCSEC = 1.0  # issue 5's acceptance limit for the raster → VF mapping


def short_paper(**changes):
    """The paper preset with 2-minute positions (33 frames, ≈ 1900 stars): seconds, not minutes, to calibrate."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    for dotted, value in changes.items():
        node = cfg
        *head, last = dotted.split("__")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = value
    return cfg


def session_of(tmp_path, cfg, seed, name="s"):
    return read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp_path / name))


def mapping(c, s):
    truth = {t.id: t for t in s.truth.cameras}
    est = [{"id": r.id, "R_vf_cam": r.R_vf_cam, "p": r.intrinsics, "pixel_size_mm": r.pixel_size_mm,
            "width_px": r.width_px, "height_px": r.height_px} for r in c.cameras]
    tru = [dict(e, R_vf_cam=truth[e["id"]].R_vf_cam, p=np.array([truth[e["id"]].focal_length_mm,
                                                                 *truth[e["id"]].principal_point_px,
                                                                 *truth[e["id"]].radial_distortion])) for e in est]
    return (evaluate.mapping_error_arcsec(est, tru),
            evaluate.predicted_mapping_sigma_arcsec(est, c.joint_parameters, c.joint_covariance))


def test_mapping_within_one_arcsec_and_honest_over_seeds(tmp_path):
    ratios = []
    for seed in (21, 22, 23):
        # 1″ of common image motion (the preset has 0.3″), so that σ_c is well above the star noise
        # that each (frame, camera) averages (≈ 2″/√17 ≈ 0.5″) and its estimate can be checked
        s = session_of(tmp_path, short_paper(noise__image_motion_common_arcsec=1.0), seed, f"s{seed}")
        c = cal.calibrate(s)
        actual, predicted = mapping(c, s)
        assert max(actual.values()) <= MAPPING_LIMIT_ARCSEC
        ratios += [actual[k] / predicted[k] for k in actual]
        # the common image-motion sigma (1″ injected) is estimated, not assumed: 33 frames × 3 cameras × 2
        # tilt axes = 198 block tilts, each seen with variance σ_c² + σ_n² (σ_n ≈ 0.5″, the block's star
        # noise), so the variance-component estimate has SE(σ_c²) ≈ √(2/198) · 1.25″² = 0.13″², 0.063″ in
        # σ_c: ±0.25″ is 4 SE (measured 1.02–1.08″)
        assert c.image_motion_sigma_arcsec == pytest.approx(1.0, abs=0.25)
    # 9 ratios actual/predicted; each actual² is a quadratic form of Gaussian errors whose expectation is
    # predicted² if the covariance is honest. With one dominant mode per camera (the worst case) the mean of
    # the 9 squared ratios is χ²₉/9: its two-sided 99 % interval bounds their RMS (0.44 … 1.62)
    lo, hi = (np.sqrt(mc.chi2_ppf(q, 9) / 9) for q in (0.005, 0.995))
    assert lo <= np.sqrt(np.mean(np.square(ratios))) <= hi


def test_fixed_true_intrinsics_rotation_errors_within_3_sigma(tmp_path):
    z = []
    for seed in (31, 32):
        s = session_of(tmp_path, short_paper(scene__factory_values="truth"), seed, f"s{seed}")
        c = cal.calibrate(s, cal.Options(fix_intrinsics=True))
        truth = {t.id: t for t in s.truth.cameras}
        for r in c.cameras:
            if r.reference:
                assert not r.covariance.any()
                continue
            err = ro.log_so3(truth[r.id].R_vf_cam.T @ r.R_vf_cam)
            sd = np.sqrt(np.diag(r.covariance[:3, :3]))
            assert np.all(np.abs(err) <= 3 * sd), (r.id, err / ARCSEC, sd / ARCSEC)
            assert np.all(r.covariance[3:, 3:] == 0)  # intrinsics held: no intrinsics uncertainty
            z += list(err / sd)
    # and not over-cautious: 2 seeds × 2 cameras × 3 axes = 12 normalized errors, whose RMS is √(χ²₁₂/12)
    # for an honest covariance: inside its two-sided 99 % interval (0.51 … 1.54; measured 0.82)
    lo, hi = (np.sqrt(mc.chi2_ppf(q, len(z)) / len(z)) for q in (0.005, 0.995))
    assert len(z) == 12 and lo <= np.sqrt(np.mean(np.square(z))) <= hi


def test_two_percent_wrong_ids_robust_vs_not(tmp_path):
    clean = session_of(tmp_path, short_paper(noise__wrong_id_fraction=0.0), 41, "clean")
    dirty = session_of(tmp_path, short_paper(noise__wrong_id_fraction=0.02), 41, "dirty")
    e_clean = max(mapping(cal.calibrate(clean), clean)[0].values())
    c_robust = cal.calibrate(dirty)
    e_robust = max(mapping(c_robust, dirty)[0].values())
    with pytest.warns(cal.CalibrationWarning, match=r"least squares without the robust loss: \d+ stars .* frame \d+ "
                      r"camera cam\d HIP \d+"):
        e_plain = max(mapping(cal.calibrate(dirty, cal.Options(robust=False)), dirty)[0].values())
    import warnings

    with pytest.warns(cal.CalibrationWarning, match=r"the robust threshold --robust 1e\+06 px: \d+ stars with full"):
        cal.calibrate(dirty, cal.Options(robust_px=1e6))  # a threshold so wide it is least squares
    with warnings.catch_warnings():  # no misidentifications: least squares is fine and says nothing
        warnings.simplefilter("error", cal.CalibrationWarning)
        cal.calibrate(clean, cal.Options(robust=False))
    assert e_robust <= 1.2 * e_clean + 0.02  # 0.02″: the 2 % fewer stars alone change the realization
    assert e_plain > 3 * e_robust  # least squares is dragged by the misidentifications
    wrong = {tuple(w) for w in dirty.truth.extra["wrong_identifications"]}
    flagged = {tuple(o) for o in c_robust.outliers}
    in_graph = wrong - {tuple(b) for b in c_robust.exclusions.beyond_zenith}
    assert in_graph <= flagged  # every misidentification that reached the graph is reported


@pytest.mark.parametrize("n_cameras", [2, 4])
def test_two_and_four_cameras_calibrate_as_well(tmp_path, n_cameras):
    cfg = short_paper()
    if n_cameras == 2:
        cfg["camera"] = cfg["camera"][:2]
    else:
        cam4 = dict(cfg["camera"][1], id="cam4", ypr_deg=[0.0, -25.0, 0.0], focal_length_mm=106.01)
        cfg["camera"] = cfg["camera"] + [cam4]
    s = session_of(tmp_path, cfg, 51)
    c = cal.calibrate(s)
    actual, predicted = mapping(c, s)
    assert len(actual) == n_cameras
    assert max(actual.values()) <= MAPPING_LIMIT_ARCSEC
    # one realization per camera: with one dominant error mode actual/predicted is |N(0, 1)|, and
    # P(|N| > 3.5) = 5e-4 — a bound a dishonest (3.5× too small) covariance fails and an honest one keeps
    assert all(actual[k] < 3.5 * predicted[k] for k in actual)


def test_sequential_mode_residuals_bounded_by_the_intrinsic_step(tmp_path):
    s = session_of(tmp_path, short_paper(), 61)
    with pytest.warns(cal.CalibrationWarning, match="sequential mode: the orientations' covariance is conditional"):
        c = cal.calibrate(s, cal.Options(mode="sequential"))
    assert set(c.intrinsic_step_rms_px) == {"cam1", "cam2", "cam3"}
    for r in c.cameras:
        step1 = c.intrinsic_step_rms_px[r.id]
        # the second step has fewer freedoms (one attitude per frame for all cameras): a little more residual,
        # and not more than 5 % (the source's claim: bounded by the first step's)
        assert step1 * 0.999 <= r.residual_rms_px <= 1.05 * step1
    assert max(mapping(c, s)[0].values()) <= MAPPING_LIMIT_ARCSEC
    # sigma0 is relative to the session's centroid sigmas in both modes (the first step must not leave
    # its rescaled sigmas behind for the second): sigma0 is the residual RMS over the centroid sigma, and
    # the two modes' residuals differ by < 5 % (above), so 5 %; sigmas left rescaled by the first step's
    # sigma0 (≈ 1.34 here) would put it 25 % off (measured 1.338 against 1.341)
    joint = cal.calibrate(s)
    assert joint.sigma0 > 1.2  # the check below can tell a rescaled run from a right one
    assert c.sigma0 == pytest.approx(joint.sigma0, rel=0.05)


def test_exclusions_are_reported(tmp_path):
    s = session_of(tmp_path, short_paper(), 71)
    root = tmp_path / "s"
    det = (root / "detections.csv").read_text().splitlines()
    frame0 = [l for l in det[1:] if l.startswith("0,")]
    keep = [det[0]] + [l for l in det[1:] if not l.startswith("0,")] + frame0[:2]  # frame 0: 2 stars left
    keep = [l for l in keep if ",cam3," not in l]  # cam3 loses all its stars
    (root / "detections.csv").write_text("\n".join(keep) + "\n")
    # a camera left without stars is not calibrated: exit 2 (issue 30: it vanished from the outputs), or with
    # allow_unestimated written marked, with its prior
    with pytest.raises(cal.CalibrationError, match=r"camera cam3 has no usable identified detection"):
        cal.calibrate(read_session(root))
    with pytest.warns(cal.CalibrationWarning, match=r"camera cam3 has no usable identified detection .*marked"):
        c = cal.calibrate(read_session(root), cal.Options(allow_unestimated=True))
    assert c.exclusions.frames_too_few_stars == [0]
    assert c.exclusions.cameras_without_stars == ["cam3"]
    assert [(r.id, r.estimated, r.n_stars) for r in c.cameras][2] == ("cam3", False, 0)
    assert [r.id for r in c.cameras if r.estimated] == ["cam1", "cam2"]
    assert s.frames.frame[0] == 0 and 0 not in [f for f, _, _ in c.frames]


def test_preflight_names_the_camera(tmp_path):
    session_of(tmp_path, short_paper(), 72)
    root = tmp_path / "s"
    det = (root / "detections.csv").read_text().splitlines()
    # cam2 keeps only frames where cam1 has no stars: no shared frame
    frames_cam1 = {l.split(",")[0] for l in det[1:] if ",cam1," in l}
    keep = [det[0]] + [l for l in det[1:] if ",cam2," not in l or l.split(",")[0] not in frames_cam1]
    keep = [l for l in keep if not (",cam1," in l and l.split(",")[0] in {"0", "1", "2"})]
    keep += [l for l in det[1:] if ",cam2," in l and l.split(",")[0] in {"0", "1", "2"}]
    (root / "detections.csv").write_text("\n".join(keep) + "\n")
    with pytest.raises(cal.CalibrationError, match="camera cam2 shares no frame with the reference camera cam1"):
        cal.calibrate(read_session(root))
    no_ref = [det[0]] + [l for l in det[1:] if ",cam1," not in l]
    (root / "detections.csv").write_text("\n".join(no_ref) + "\n")
    with pytest.raises(cal.CalibrationError, match="reference camera cam1 has no usable identified stars"):
        cal.calibrate(read_session(root))


class ImuStandIn(gr.FactorFamily):
    """A later step's own variable (R_vf_mf, key M(0)) and factors, added without touching the star
    factors: per frame an 'IMU attitude' Z_n = R_enu_mf, with error Log(Z_nᵀ R_enu_vf R_vf_mf)."""

    name = "imu stand-in"

    def __init__(self, Z, sigma_rad, start):
        self.Z, self.sigma, self.start = Z, sigma_rad, start

    def variables(self, problem, options):
        return [gr.FamilyVariable(gtsam.symbol_shorthand.M(0), "R_vf_mf", gtsam.Rot3(self.start), (1.0, 1.0, 1.0),
                                  ("rot_x", "rot_y", "rot_z"))]

    def factors(self, problem, options, sigma_scale=1.0):
        M = gtsam.symbol_shorthand.M(0)
        graph = gtsam.NonlinearFactorGraph()
        for n in range(problem.n_frames):
            Z = self.Z[int(problem.frame_numbers[n])]

            def error(this, v, H, Z=Z, n=n):
                A_, M_ = v.atRot3(gr.A(n)).matrix(), v.atRot3(M).matrix()
                if H is not None:  # first order about a small residual: δ ≈ M_ᵀ a + m
                    H[0], H[1] = M_.T.copy(), np.eye(3)
                return ro.log_so3(Z.T @ A_ @ M_)

            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, self.sigma * sigma_scale),
                                         gtsam.KeyVector([gr.A(n), M]), error))
        return graph


def test_graph_takes_an_extra_factor_family(tmp_path):
    s = session_of(tmp_path, short_paper(), 81)
    R_vf_mf = ro.matrix_from_ypr_deg([1.0, -2.0, 0.5])
    rng = np.random.default_rng(0)
    Z = {f.frame: f.R_enu_vf @ R_vf_mf @ ro.exp_so3(rng.normal(scale=20 * ARCSEC, size=3)) for f in s.truth.frames}
    family = ImuStandIn(Z, 20 * ARCSEC, np.eye(3))
    c = cal.calibrate(s, cal.Options(families=(family,)))
    assert max(mapping(c, s)[0].values()) <= MAPPING_LIMIT_ARCSEC  # the star part is unchanged in quality
    # the family's own variable is estimated jointly: it is the mean of A_nᵀ Z_n over the frames (the star
    # attitudes are sub-arcsecond, the 'IMU' 20″): 33 frames → ≈ 3.5″ per axis; and far from its start (2.3°)
    R_est = c.values.atRot3(gtsam.symbol_shorthand.M(0)).matrix()
    rel = [R.T @ Z[f] for f, R, _ in c.frames]
    R_mean = ro.exp_so3(np.mean([ro.log_so3(R_est.T @ r) for r in rel], axis=0))
    assert ro.angle_rad(R_mean) < 0.5 * ARCSEC  # R_est is the least-squares mean
    # against the truth: the estimated VF differs from the true VF by one rotation D (the reference camera's
    # principal-point error), R_n ≈ R_true,n D, so R_est ≈ Dᵀ R_vf_mf; with D removed what is left is the
    # 'IMU' noise averaged over the frames, 20″/√33 = 3.5″ per axis: 3 × 3.5″ × √3 bounds the angle
    R_true = {f.frame: f.R_enu_vf for f in s.truth.frames}
    U, _, Vt = np.linalg.svd(sum(R_true[f].T @ R for f, R, _ in c.frames))
    D = U @ Vt
    n = len(c.frames)
    assert ro.angle_rad(R_vf_mf.T @ D @ R_est) < 3 * (20 / np.sqrt(n)) * np.sqrt(3) * ARCSEC
    assert ro.angle_rad(D) > 1 * ARCSEC  # D is real (so removing it matters), and the raw error is larger


# ----------------------------------------------------------------------------- the command


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cal") / "out"
    assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet"]) == 0
    return out


def test_cli_outputs_and_schema(sample_run):
    import os

    mask = os.umask(0)
    os.umask(mask)
    # staged outputs get the modes plain mkdir/open would give (tempfile's are private)
    assert sample_run.stat().st_mode & 0o777 == 0o777 & ~mask
    assert (sample_run / "results.json").stat().st_mode & 0o777 == 0o666 & ~mask
    res = json.loads((sample_run / "results.json").read_text())
    assert res["format"] == "factorgraph-cal-results/1" and res["reference_camera"] == "cam1"
    assert res["mode"] == "joint" and res["model"] == "full"
    for key in ("sigma0", "n_observations", "n_outliers", "outliers", "earth_orientation", "cameras", "covariance",
                "frames"):
        assert key in res
    assert set(res["earth_orientation"]) >= {"dut1_s", "xp_arcsec", "yp_arcsec", "source"}
    names, P = res["covariance"]["parameters"], np.array(res["covariance"]["matrix"])
    assert names[:5] == ["cam1.F_mm", "cam1.x0_px", "cam1.y0_px", "cam1.k1", "cam1.k2"]
    assert names[5:8] == ["cam2.rot_x", "cam2.rot_y", "cam2.rot_z"] and P.shape == (len(names), len(names))
    for cam in res["cameras"]:
        B = np.array(cam["covariance"])
        assert B.shape == (8, 8)
        idx = [names.index(f"{cam['id']}.{n}") for n in ("rot_x", "rot_y", "rot_z", "F_mm", "x0_px", "y0_px", "k1",
                                                           "k2") if f"{cam['id']}.{n}" in names]
        sub = B if cam["id"] != "cam1" else B[3:, 3:]
        np.testing.assert_allclose(sub, P[np.ix_(idx, idx)], rtol=1e-12, atol=0)
        if cam["id"] == "cam1":
            assert not B[:3].any() and not B[:, :3].any()
        R = np.array(cam["rotation"])
        np.testing.assert_allclose(ro.matrix_from_ypr_deg(cam["ypr_deg"]), R, atol=1e-12)
    assert len(res["frames"]) == 138 and res["n_observations"] == sum(f["n_stars"] for f in res["frames"])
    # against the truth of the sample session
    s = read_session(helpers.SAMPLE_SESSION)
    truth = {t.id: t for t in s.truth.cameras}
    est = [{"id": c["id"], "R_vf_cam": np.array(c["rotation"]),
            "p": np.array([c["focal_length_mm"], *c["principal_point_px"], *c["radial_distortion"]]),
            "pixel_size_mm": 6.9e-3, "width_px": 2048, "height_px": 2048} for c in res["cameras"]]
    tru = [dict(e, R_vf_cam=truth[e["id"]].R_vf_cam, p=np.array([truth[e["id"]].focal_length_mm,
                                                                 *truth[e["id"]].principal_point_px,
                                                                 *truth[e["id"]].radial_distortion])) for e in est]
    assert max(evaluate.mapping_error_arcsec(est, tru).values()) <= MAPPING_LIMIT_ARCSEC


def test_cli_summary_and_camchain(sample_run):
    text = (sample_run / "summary.txt").read_text()
    assert "residual RMS per axis" in text and "Earth orientation: astropy bundled IERS-B (final)" in text
    assert "cam3" in text and "down-weighted" in text
    log = (sample_run / "log.txt").read_text()  # the iteration log: every LM step and every outer round
    assert "LM   1:" in log and "outer 1:" in log and "accepted" in log
    chain = yaml.safe_load((sample_run / "camchain.yaml").read_text())
    assert list(chain) == ["cam0", "cam1", "cam2"]
    c1 = chain["cam1"]
    assert c1["camera_model"] == "pinhole" and c1["distortion_model"] == "radtan"
    T = np.array(c1["T_cn_cnm1"])
    R_prev, R_this = np.array(chain["cam0"]["T_vf_cn"])[:3, :3], np.array(c1["T_vf_cn"])[:3, :3]
    np.testing.assert_allclose(T[:3, :3], R_this.T @ R_prev, atol=1e-12)
    assert np.all(T[:3, 3] == 0) and c1["fgcal_radtan_max_error_px"] < 1e-3


def test_cli_failure_leaves_no_output(tmp_path, capsys):
    root = shutil.copytree(helpers.SAMPLE_SESSION, tmp_path / "s")
    det = (root / "detections.csv").read_text().splitlines()
    (root / "detections.csv").write_text("\n".join([det[0]] + [l for l in det[1:] if ",cam1," not in l]) + "\n")
    out = tmp_path / "out"
    assert main(["calibrate", str(root), "-o", str(out), "--quiet"]) == 2
    assert "reference camera cam1 has no usable identified stars" in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_cli_refuses_to_replace_a_foreign_directory(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    session_of(tmp_path, short_paper(), 91)  # a valid session at tmp_path/s
    assert main(["calibrate", str(tmp_path / "s"), "-o", str(out), "--quiet", "--model", "paper"]) == 2
    assert (out / "precious.txt").read_text() == "keep me"
    assert "is not an fgcal output" in capsys.readouterr().err


def test_a_frame_with_every_star_rejected_is_named(tmp_path):
    """If every star of a frame ends with weight 0, its attitude is undetermined: a CalibrationError that
    names the session frame number, not GTSAM's indeterminate-system exception."""
    from factorgraph_cal.sky import astrometry as am

    s = session_of(tmp_path, short_paper(), 41)
    problem, _ = cal.build_problem(s, am.session_star_directions(s))
    for b in problem.blocks.values():
        b.weight = np.ones(len(b))
    cal._check_every_frame_has_weight(problem)  # all weights 1: silent
    n = 5
    for (m, _), b in problem.blocks.items():
        if m == n:
            b.weight = np.zeros(len(b))
    with pytest.raises(cal.CalibrationError, match=rf"frame\(s\) {problem.frame_numbers[n]}: every star was rejected"):
        cal._check_every_frame_has_weight(problem)


def test_gtsam_indeterminate_system_becomes_an_error_with_its_key():
    """A Rot3 that its only factor constrains in two of three axes (as a frame with one star would be):
    GTSAM's Marginals throws its indeterminate-system exception; ours carries the key."""
    import gtsam

    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.estimation.solve import IndeterminateError, marginals

    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(gr.A(0), gtsam.Rot3())
    v.insert(gr.A(1), gtsam.Rot3())
    g.add(gtsam.PriorFactorRot3(gr.A(0), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))

    def two_axes(this, values, H):
        if H is not None:
            H[0] = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        return gtsam.Rot3.Logmap(values.atRot3(gr.A(1)))[:2]

    g.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2), [gr.A(1)], two_axes))
    with pytest.raises(IndeterminateError) as info:
        marginals(g, v)
    assert info.value.key == gr.A(1)


def test_fast_path_names_a_frame_whose_attitude_is_undetermined():
    """batched._check_determined: a frame whose 3 × 3 attitude information has rank 2 (one star left)
    raises IndeterminateError with that frame's key; well-determined frames pass."""
    from factorgraph_cal.estimation import batched
    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.estimation.solve import IndeterminateError

    rng = np.random.default_rng(0)
    J = rng.normal(size=(4, 20, 3))
    Haa = np.swapaxes(J, 1, 2) @ J  # four full-rank frames
    batched._check_determined(Haa)
    # one star along z: a small rotation about z does not move it (∂(δe)/∂θ = −[e×] has a zero third column)
    Jr = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # ∂(δe)/∂θ = −[e×], its two non-zero rows
    Haa[2] = Jr.T @ Jr * 1e6
    with pytest.raises(IndeterminateError) as info:
        batched._check_determined(Haa)
    assert info.value.key == gr.A(2)


def test_a_singular_system_names_the_frame(tmp_path, monkeypatch):
    """calibrate() turns an undetermined frame (found by the fast path at the covariance, or by GTSAM on
    the reference path) into a CalibrationError naming the session frame number of the key."""
    from factorgraph_cal.estimation import batched
    from factorgraph_cal.estimation import graph as gr
    from factorgraph_cal.estimation.solve import IndeterminateError

    s = session_of(tmp_path, short_paper(), 42)
    frame_numbers = []

    def singular(*a, **k):
        raise IndeterminateError(gr.A(7), "singular")

    real_build = cal.build_problem

    def build(*a, **k):
        problem, ex = real_build(*a, **k)
        frame_numbers.append(int(problem.frame_numbers[7]))
        return problem, ex

    monkeypatch.setattr(batched, "_check_determined", singular)
    from factorgraph_cal.estimation import estimator

    monkeypatch.setattr(estimator, "marginals", singular)  # the reference path's covariance
    monkeypatch.setattr(cal, "build_problem", build)
    with pytest.raises(cal.CalibrationError) as info:
        cal.calibrate(s)
    assert str(info.value).startswith(f"the attitude of frame {frame_numbers[-1]} is not determined by the stars")


def test_sessions_that_cannot_be_calibrated_are_named(tmp_path, capsys):
    """Each a clear exit 2 that says why, never a traceback: one identified star in all; every star of
    the reference camera beyond the zenith limit; a pixel size 10× too large (the fit then folds the
    distortion over the sensor, and the intrinsics are refused as not physical)."""
    one = tmp_path / "one"
    shutil.copytree(helpers.SAMPLE_SESSION, one)
    lines = (one / "detections.csv").read_text().splitlines(keepends=True)
    (one / "detections.csv").write_text("".join(lines[:2]))
    wide = tmp_path / "pixel"
    shutil.copytree(helpers.SAMPLE_SESSION, wide)
    toml = (wide / "session.toml").read_text()
    assert "pixel_size_um = 6.9\n" in toml
    (wide / "session.toml").write_text(toml.replace("pixel_size_um = 6.9\n", "pixel_size_um = 69.0\n", 1))
    wide3 = tmp_path / "pixel3"  # sequential: its first step's intrinsics, 3× the pixel, fold the image
    shutil.copytree(helpers.SAMPLE_SESSION, wide3)
    (wide3 / "session.toml").write_text(toml.replace("pixel_size_um = 6.9\n", "pixel_size_um = 20.0\n", 1))
    cases = [([str(one)], "no frame has at least 3 usable identified stars"),
             ([str(helpers.SAMPLE_SESSION), "--zenith-limit", "1"],
              "reference camera cam1 has no usable identified stars (2286 identified: 2286 beyond the zenith limit 1°)"),
             ([str(wide)], "camera cam1: the estimated intrinsics are not physical — the radial distortion"),
             ([str(wide3), "--mode", "sequential"], "camera cam1: the estimated intrinsics are not physical")]
    for k, (argv, message) in enumerate(cases):
        out = tmp_path / f"out{k}"
        assert main(["calibrate", *argv, "-o", str(out), "--quiet"]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists()


@pytest.mark.parametrize("argv", [["--robust", "-1"], ["--robust", "nan"], ["--robust", "inf"],
                                  ["--zenith-limit", "0"], ["--zenith-limit", "200"], ["--zenith-limit", "nan"]])
def test_calibration_options_out_of_range_are_refused(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(tmp_path / "o"), *argv])
    assert exc.value.code == 2
    assert f"argument {argv[0]}: expected" in capsys.readouterr().err
