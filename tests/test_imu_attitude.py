"""The IMU's attitude from the stars (analysis/imu_attitude.py, method.md §10): P_mf by hand for a
diagonal case, against a Monte Carlo of the rotations with a strong cross term, where results.json
keeps the cross-covariance, and end to end on shortened simulated paper-imu nights (`fgcal calibrate`,
`fgcal attitude`) against the simulator's true R_enu_vf · R_vf_mf; a calibration without IMU gives the
attitude CSV as before."""

import contextlib
import csv
import io
import json

import numpy as np
import pytest
from scipy.stats import chi2

from factorgraph_cal.analysis import consensus
from factorgraph_cal.analysis import imu_attitude as ia
from factorgraph_cal.analysis import virtual_camera as vcm
from factorgraph_cal.cli.main import main
from factorgraph_cal.cli.virtual import ATTITUDE_HEADER, ATTITUDE_HEADER_MF
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.results import ResultsError
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim

ARCSEC = vcm.ARCSEC_RAD
X_Z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # MF turned 90° about VF's z


def test_p_mf_by_hand_for_a_diagonal_case():
    """X = Rz(90°): X's columns are (0,1,0), (−1,0,0), (0,0,1), so Xᵀ diag(a,b,c) X = diag(b,a,c) and
    P_mf = diag(b+d, a+e, c+f); a diagonal C_θx = diag(g,h,k) adds XᵀC + CᵀX = [[0,h−g,0],[h−g,0,0],[0,0,2k]]."""
    a, b, c = (1.0 * ARCSEC) ** 2, (2.0 * ARCSEC) ** 2, (3.0 * ARCSEC) ** 2
    d, e, f = (10.0 * ARCSEC) ** 2, (20.0 * ARCSEC) ** 2, (1.5 * ARCSEC) ** 2
    R_enu_vf = ro.matrix_from_ypr_deg([30.0, -20.0, 10.0])
    for X in (X_Z90, ro.Rz(np.pi / 2)):  # exact entries, and the float rotation (cos 90° = 6e-17)
        R_mf, P_mf = ia.imu_attitude(R_enu_vf, np.diag([a, b, c]), X, np.diag([d, e, f]))
        # relative 1e-15: the hand result is exact to one rounding of a sum
        np.testing.assert_allclose(P_mf, np.diag([b + d, a + e, c + f]), rtol=1e-15, atol=1e-15 * (a + e))
        np.testing.assert_allclose(R_mf, R_enu_vf @ X, rtol=0, atol=1e-15)
    g, h, k = 0.5 * a, -0.3 * b, -0.4 * c
    _, P_mf = ia.imu_attitude(R_enu_vf, np.diag([a, b, c]), X_Z90, np.diag([d, e, f]), np.diag([g, h, k]))
    hand = np.diag([b + d, a + e, c + f + 2 * k])
    hand[0, 1] = hand[1, 0] = h - g
    np.testing.assert_allclose(P_mf, hand, rtol=1e-15, atol=1e-15 * (a + e))


def test_p_mf_matches_a_monte_carlo_of_the_composed_rotations_with_a_cross_term():
    """Draw θ ~ N(0, P_θ) (VF) and δx = −ρ Xᵀθ + ε (MF, ε ~ N(0, P_ε)): C_θx = −ρ P_θ X, P_X = ρ² Xᵀ P_θ X + P_ε,
    and by hand P_mf = (1 − ρ)² Xᵀ P_θ X + P_ε; compose R̃ = R_enu_vf Exp(θ) X Exp(δx) and compare the
    sample covariance of Log((R_enu_vf X)ᵀ R̃) with imu_attitude's P_mf."""
    rng = np.random.default_rng(19)
    X, R_enu_vf, rho = ro.exp_so3([0.4, -1.1, 2.0]), ro.exp_so3([0.2, 0.7, -0.5]), 0.8
    A = rng.normal(size=(3, 3))
    P_theta = (A @ A.T + 0.5 * np.eye(3)) * (300.0 * ARCSEC) ** 2  # ≈ 400″ per axis, correlated axes
    P_eps = np.diag([40.0, 60.0, 20.0]) ** 2 * ARCSEC**2
    C, P_x = -rho * P_theta @ X, rho**2 * X.T @ P_theta @ X + P_eps
    R_mf, P_mf = ia.imu_attitude(R_enu_vf, P_theta, X, P_x, C)
    np.testing.assert_allclose(P_mf, (1 - rho) ** 2 * X.T @ P_theta @ X + P_eps, rtol=1e-12)
    n = 20000
    theta = rng.multivariate_normal(np.zeros(3), P_theta, n)
    dx = -rho * theta @ X + rng.multivariate_normal(np.zeros(3), P_eps, n)
    d = np.array([ro.log_so3(R_mf.T @ R_enu_vf @ ro.exp_so3(t) @ X @ ro.exp_so3(x)) for t, x in zip(theta, dx)])
    # whitened by the prediction, Σ d dᵀ / n is Wishart(I, n)/n: entries' sd √(2/n) = 0.010 on the diagonal,
    # √(1/n) = 0.0071 off it; 5 sd (false alarm < 1e-5 over 9 entries). The second order of the composition
    # (½ θ × δx, |θ||δx| ≈ 4e-6 rad against σ ≈ 1e-4 … 1e-3 rad) is far below that.
    L_inv = np.linalg.inv(np.linalg.cholesky(P_mf))
    W = L_inv @ (d.T @ d / n) @ L_inv.T
    sd = np.where(np.eye(3, dtype=bool), np.sqrt(2 / n), np.sqrt(1 / n))
    assert np.all(np.abs(W - np.eye(3)) < 5 * sd), W
    # the check has the power to see a missing cross term: without it the prediction is far off
    _, P_no = ia.imu_attitude(R_enu_vf, P_theta, X, P_x)
    L_no = np.linalg.inv(np.linalg.cholesky(P_no))
    assert np.max(np.abs(L_no @ (d.T @ d / n) @ L_no.T - np.eye(3))) > 0.5


# ----------------------------------------------------------------------------- where C_θx comes from


def _res(parameters, matrix, families=(), imu=True):
    return {"covariance": {"parameters": list(parameters), "matrix": np.asarray(matrix).tolist()},
            "families": list(families),
            "imu": {"rotation_vf_mf": X_Z90.tolist(), "rotation_covariance_rad2": np.diag([4.0, 5.0, 6.0]).tolist()}
            if imu else None}


def test_the_cross_covariance_from_the_joint_covariance_or_the_imu_family():
    """Joint covariance over [cam2.rot_x, imu.rot_x, imu.rot_y, imu.rot_z]: C_θx = J Cov(c, δx) = j · M[0, 1:4]
    for J = [j, 0, 0, 0] (θ does not depend on δx itself); the imu family's cross_covariance (its rows × the
    joint parameters) gives the same; neither: no cross term, and said so."""
    B = np.array([[2.0, 0.3, -0.2, 0.1], [0.3, 4.0, 0.0, 0.0], [-0.2, 0.0, 5.0, 0.0], [0.1, 0.0, 0.0, 6.0]])
    j = np.array([0.5, -1.0, 2.0])
    J = np.column_stack([j, np.zeros((3, 3))])
    m = ia.mount_from_results(_res(["cam2.rot_x", *ia.IMU_JOINT_PARAMETERS], B), "r.json")
    np.testing.assert_array_equal(m.cross_covariance(J), np.outer(j, [0.3, -0.2, 0.1]))
    assert m.cross_source.startswith("from the joint covariance")
    fam = {"name": "imu", "parameters": [*ia.IMU_FAMILY_PARAMETERS, "imu.gyro_bias_rad_s.x"],
           "cross_covariance": [[0.3], [-0.2], [0.1], [7.0]]}
    m = ia.mount_from_results(_res(["cam2.rot_x"], B[:1, :1], [fam]), "r.json")
    np.testing.assert_array_equal(m.cross_covariance(j[:, None]), np.outer(j, [0.3, -0.2, 0.1]))
    assert m.cross_source.startswith("from the imu family")
    m = ia.mount_from_results(_res(["cam2.rot_x"], B[:1, :1]), "r.json")
    assert m.cross_covariance(j[:, None]) is None and m.cross_source.startswith("zero:")
    np.testing.assert_array_equal(m.P_x_mf, np.diag([4.0, 5.0, 6.0]))
    assert ia.mount_from_results(_res(["cam2.rot_x"], B[:1, :1], imu=False)) is None


def test_a_malformed_imu_block_names_the_file_and_key():
    res = _res([], [])
    res["imu"]["rotation_vf_mf"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    with pytest.raises(ResultsError, match=r"r\.json: key 'imu'\.rotation_vf_mf"):
        ia.mount_from_results(res, "r.json")
    res = _res([], [])
    res["imu"]["rotation_vf_mf"] = (2.0 * X_Z90).tolist()
    with pytest.raises(ResultsError, match="orthonormal"):
        ia.mount_from_results(res, "r.json")
    res = _res([], [])
    res["imu"]["rotation_covariance_rad2"] = [[float("nan")] * 3] * 3
    with pytest.raises(ResultsError, match=r"'imu'\.rotation_covariance_rad2"):
        ia.mount_from_results(res, "r.json")


# ----------------------------------------------------------------------------- end to end


SEEDS = (1, 2, 3, 4, 5, 6)  # independent nights: each is one draw of the calibration's common error
P_BAND = 0.001  # two-sided 0.1 % tails of the χ² bands below


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    """Per seed a paper-imu night shortened to 2 min per position (44 frames), `fgcal calibrate` and
    `fgcal attitude`: (session, results.json, the attitude CSV's rows, the command's stdout)."""
    out = []
    for seed in SEEDS:
        base = tmp_path_factory.mktemp(f"imu-att-{seed}")
        cfg = sim.load_config("paper-imu")
        for p in cfg["position"]:
            p["duration_s"] = 120.0
        s = read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), base / "night"))
        assert _run(["calibrate", str(s.path), "-o", str(base / "cal"), "--no-report", "--quiet"])[0] == 0
        rc, text = _run(["attitude", str(s.path), "--calibration", str(base / "cal" / "results.json")])
        assert rc == 0
        with (base / "cal" / "attitude.csv").open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        out.append((s, base / "cal" / "results.json", rows, text))
    return out


def _true_R_enu_mf(session):
    X = np.array(session.truth.extra["imu"]["rotation_vf_mf"])
    return {f.frame: f.R_enu_vf @ X for f in session.truth.frames}


def test_attitude_gives_R_enu_mf_per_frame_within_its_sigma_of_the_truth(nights):
    """Every frame's ψ, ϑ, γ of R_enu_mf (which is free of the estimated VF's offset D: R_enu_vf carries D,
    R_vf_mf its inverse) against the truth within 4.5σ of the CSV's *_mf sigmas: 6 nights × 44 frames × 3
    axes = 792 normal errors, a false alarm < 792 × 6.8e-6 = 0.5 % (union bound, whatever the correlation)."""
    for s, _, rows, text in nights:
        assert list(rows[0]) == ATTITUDE_HEADER.split(",") + ATTITUDE_HEADER_MF.split(",")
        assert "R_enu_mf" in text and "cross terms from the" in text, text
        truth = _true_R_enu_mf(s)
        assert len(rows) == len(s.frames)
        for r in rows:
            ypr_true = ro.ypr_deg_from_matrix(truth[int(r["frame"])])
            ypr = np.array([float(r[k]) for k in ("psi_mf_deg", "theta_mf_deg", "gamma_mf_deg")])
            sig = np.array([float(r[k]) for k in ("psi_mf_sigma_arcsec", "theta_mf_sigma_arcsec",
                                                  "gamma_mf_sigma_arcsec")])
            err_arcsec = (ypr - ypr_true + 180.0) % 360.0 - 180.0
            assert np.all(np.abs(err_arcsec * 3600.0) < 4.5 * sig), (r["frame"], err_arcsec * 3600, sig)


def _per_frame(s, results, rows):
    """Per frame (error δ = Log(R̂_enu_mfᵀ R_true), P_mf, P_θ's per-frame part, ∂θ/∂c), recomputed with the
    library as the command does; the CSV's R_enu_mf is checked to be the same rotation."""
    vc = vcm.VirtualCamera.from_results(results, s)
    mount = ia.mount_from_results(json.loads(results.read_text(encoding="utf-8")), results)
    stars = consensus.screen(vc, vcm.frame_stars(s, vc))
    truth = _true_R_enu_mf(s)
    csv_ypr = {int(r["frame"]): [float(r[k]) for k in ("psi_mf_deg", "theta_mf_deg", "gamma_mf_deg")] for r in rows}
    out = []
    for f in sorted(stars):
        a = vcm.attitude_of(vc, stars[f])
        if a is None:  # as the command, which writes no row then
            continue
        R, parts, _ = a
        R_mf, P_mf = ia.imu_attitude(R, parts["total"], mount.R_vf_mf, mount.P_x_mf,
                                     mount.cross_covariance(parts["calibration_jacobian"]))
        # the CSV prints 8 decimals of a degree: 0.5e-8° = 1.8e-5″
        np.testing.assert_allclose(ro.ypr_deg_from_matrix(R_mf), csv_ypr[f], rtol=0, atol=1e-8)
        out.append((ro.log_so3(R_mf.T @ truth[f]), P_mf, parts["fluctuation"] + parts["image_motion"],
                    parts["calibration_jacobian"]))
    return vc, mount, out


def test_normalized_errors_of_R_enu_mf_follow_chi_square_3(nights):
    """(a) The mean over frames of δᵀ P_mf⁻¹ δ has expectation 3 in every night, but the frames share the
    calibration's error, so one night is about one χ²(3) draw (the fully common case, the widest): the mean
    over K = 6 nights lies within χ²(3K)/K's 0.1 % … 99.9 % quantiles, 0.82 … 7.05. (b) Sharper: the error
    averaged over a night's frames, δ̄, has the covariance of the common part plus Σ P_fl+im / N² (the
    per-frame parts are independent between frames) — imu_attitude with θ's frame-averaged Jacobian J̄ —
    and Σ over nights δ̄ᵀ P̄⁻¹ δ̄ is χ²(3K) exactly under the model: within 4.90 … 42.3. Without the cross
    terms P_mf's σ about MF's x and y is ≈ 17″ instead of ≈ 0.6″ (D cancels in R_enu_mf, not in Xᵀ P_θ X + P_X): both fail."""
    K = len(nights)
    frame_means, mean_chi2 = [], 0.0
    for s, results, rows, _ in nights:
        vc, mount, per = _per_frame(s, results, rows)
        frame_means.append(np.mean([d @ np.linalg.solve(P, d) for d, P, _, _ in per]))
        n = len(per)
        d_bar = np.mean([d for d, _, _, _ in per], axis=0)
        J_bar = np.mean([J for _, _, _, J in per], axis=0)
        P_theta_bar = sum(P for _, _, P, _ in per) / n**2 + J_bar @ vc.covariance @ J_bar.T
        _, P_bar = ia.imu_attitude(np.eye(3), P_theta_bar, mount.R_vf_mf, mount.P_x_mf,
                                   mount.cross_covariance(J_bar))
        mean_chi2 += d_bar @ np.linalg.solve(P_bar, d_bar)
    lo, hi = chi2.ppf([P_BAND, 1 - P_BAND], 3 * K)
    assert lo / K < np.mean(frame_means) < hi / K, frame_means
    assert lo < mean_chi2 < hi, mean_chi2


def test_a_calibration_without_imu_gives_the_attitude_as_before(nights, tmp_path):
    """`fgcal calibrate --no-imu` (results.json's imu: null): the CSV has exactly the header of before,
    no *_mf columns, and the summary says nothing of the IMU."""
    s = nights[0][0]
    assert _run(["calibrate", str(s.path), "-o", str(tmp_path / "plain"), "--no-report", "--quiet", "--no-imu"])[0] == 0
    rc, text = _run(["attitude", str(s.path), "--calibration", str(tmp_path / "plain" / "results.json")])
    assert rc == 0 and "R_enu_mf" not in text and "_mf" not in text
    lines = (tmp_path / "plain" / "attitude.csv").read_text(encoding="utf-8").splitlines()
    assert lines[0] == ATTITUDE_HEADER and len(lines) == len(s.frames) + 1
    assert all(len(line.split(",")) == len(ATTITUDE_HEADER.split(",")) for line in lines)
