"""Extra factor families on both solvers (estimation/families.py): a family linking consecutive frames
— a second sensor's attitude increments, with its mounting R_vf_mf unknown — runs on the fast path and
gives the reference path's result; its variable is estimated against the truth; its noise scale as a
variance component; its terms in the parameter count, χ², redundancy and the variance factor; its
section in results.json with the covariance joint with the cameras'.

Tolerances: as tests/test_batched.py (the two paths evaluate the same equations in a different
order): the solutions within the 1e-9 rad convergence threshold, covariances 1e-7 relative to the
diagonal, scales 1e-7 relative."""

import numpy as np
import pytest

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import families as fm
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io import results as rs
from factorgraph_cal.simulation import simulate as sim
from factorgraph_cal.sky import astrometry as am

SIGMA_SENSOR_RAD = 2 * ARCSEC_RAD  # the second sensor's increment noise per axis
R_VF_MF = ro.matrix_from_ypr_deg([3.0, -1.5, 0.7])  # its true mounting (2° prior around the identity)


@pytest.fixture(scope="module")
def night():
    """The paper preset with 100-s positions (4 positions, turns between them) and the increments a
    second sensor on the base would report between consecutive frames, with 2″ noise."""
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 100.0
    s = sim.simulate(cfg, seed=7).session
    truth = {f.frame: f.R_enu_vf for f in s.truth.frames}
    frames = sorted(truth)
    rng = np.random.default_rng(3)
    inc = {}
    for a, b in zip(frames[:-1], frames[1:]):
        R_a, R_b = truth[a] @ R_VF_MF, truth[b] @ R_VF_MF
        inc[(a, b)] = R_a.T @ R_b @ ro.exp_so3(rng.normal(scale=SIGMA_SENSOR_RAD, size=3))
    return s, inc


def _problem(s):
    pb, _ = cal.build_problem(s, am.session_star_directions(s, "full", None))
    return pb


def _fit(s, family, fast):
    pb = _problem(s)
    return pb, cal.fit(pb, gr.GraphOptions(True, ARCSEC_RAD, None), families=(family,), fast=fast)


def _rot_diff_rad(R1, R2):
    return float(np.max(np.abs(R1.T @ R2 - np.eye(3))))


@pytest.mark.parametrize("own_noise", [False, True])
def test_family_on_the_fast_path_equals_the_reference_path(night, own_noise):
    s, inc = night
    family = fm.RelativeRotationFamily(inc, SIGMA_SENSOR_RAD, prior_sigma_rad=np.radians(2), own_noise=own_noise)
    pb, fa = _fit(s, family, fast=True)
    _, fr = _fit(s, family, fast=False)
    assert fa.outer_iterations == fr.outer_iterations
    assert fa.scale == pytest.approx(fr.scale, rel=1e-7)
    assert fa.sigma_c_rad == pytest.approx(fr.sigma_c_rad, rel=1e-7)
    assert fa.variance_factor == pytest.approx(fr.variance_factor, rel=1e-7)
    assert fa.family_scales[family.name] == pytest.approx(fr.family_scales[family.name], rel=1e-7)
    for n in range(pb.n_frames):  # rad: both stop once the last correction is below 1e-9 rad
        assert _rot_diff_rad(fa.values.atRot3(gr.A(n)).matrix(), fr.values.atRot3(gr.A(n)).matrix()) < 1e-9
    for i, kind, key in gr.camera_keys(pb, fa.options):
        if kind == "rot":
            assert _rot_diff_rad(fa.values.atRot3(key).matrix(), fr.values.atRot3(key).matrix()) < 1e-9
        else:  # as the effect on a direction at the sensor corner, rad
            d = (fa.values.atVector(key) - fr.values.atVector(key)) * gr.key_scale_rad(pb, key, 5)
            assert np.max(np.abs(d)) < 1e-9
    key = fm.MF(0)
    assert _rot_diff_rad(fa.values.atRot3(key).matrix(), fr.values.atRot3(key).matrix()) < 1e-9
    keys = [k for _, _, k in gr.camera_keys(pb, fa.options)] + [key]
    Pa, Pr = fa.joint_covariance(keys), fr.joint_covariance(keys)
    d = np.sqrt(np.outer(np.diag(Pr), np.diag(Pr)))
    assert np.max(np.abs(Pa - Pr) / d) < 1e-7


def test_family_variable_against_the_truth_and_its_bookkeeping(night):
    """R_vf_mf is seen through the estimated VF, which differs from the true one by a constant D (the
    reference camera's principal point): R_est ≈ Dᵀ R_vf_mf.  With D removed, the error must be within
    3σ of the family's own covariance."""
    s, inc = night
    family = fm.RelativeRotationFamily(inc, SIGMA_SENSOR_RAD, prior_sigma_rad=np.radians(2))
    pb, f = _fit(s, family, fast=True)
    R_est = f.values.atRot3(fm.MF(0)).matrix()
    truth = {fr.frame: fr.R_enu_vf for fr in s.truth.frames}
    U, _, Vt = np.linalg.svd(sum(truth[int(pb.frame_numbers[n])].T @ f.values.atRot3(gr.A(n)).matrix()
                                 for n in range(pb.n_frames)))
    D = U @ Vt
    err = ro.log_so3(R_est.T @ D.T @ R_VF_MF)
    P = f.joint_covariance([fm.MF(0)]) * f.variance_factor
    assert float(err @ np.linalg.solve(P, err)) < 3.0**2 * 3  # χ²(3) well inside its 3σ-per-axis region
    assert ro.angle_rad(R_est.T @ R_VF_MF) < np.radians(0.1)  # moved from its 3.5° start to the truth
    # the bookkeeping: 3 more parameters; its residuals (3 per increment + 3 of the prior) in the dof
    terms, = f.family_terms
    n_pairs = sum(1 for a, b in inc if a in set(pb.frame_numbers.tolist()) and b in set(pb.frame_numbers.tolist()))
    assert terms.n_residuals == 3 * n_pairs + 3 and terms.n_variables == 3
    M0 = 3 * pb.n_frames + 3 * (pb.n_cameras - 1) + 5 * pb.n_cameras
    assert f.n_parameters == M0 + 3
    # χ² of the family at its true noise: ≈ its redundancy (3 · pairs), within 4σ of a χ² of that size
    r = terms.n_residuals - 3
    assert abs(terms.chi2 - r) < 4 * np.sqrt(2 * r)


def test_own_variance_component_recovers_a_wrongly_stated_noise(night):
    """The family states 4× its true noise; with its own variance component the estimated scale is ¼
    within the estimate's relative standard deviation 1/√(2 r_f) (r_f ≈ 3 · pairs), ×4."""
    s, inc = night
    family = fm.RelativeRotationFamily(inc, 4 * SIGMA_SENSOR_RAD, prior_sigma_rad=np.radians(2), own_noise=True)
    pb, f = _fit(s, family, fast=True)
    terms, = f.family_terms
    rel_sd = 1 / np.sqrt(2 * (terms.n_residuals - 6))
    assert f.family_scales[family.name] == pytest.approx(0.25, rel=4 * rel_sd)
    assert "relative rotations noise scale" in " ".join(f.log)


def test_fixed_noise_family_keeps_its_scale_and_the_stars_redundancy(night):
    """A family without its own variance component keeps its stated noise (scale 1), and the stars'
    noise scale is the one of the calibration without the family (its r_f = m_f − u_f cancels)."""
    s, inc = night
    family = fm.RelativeRotationFamily(inc, 4 * SIGMA_SENSOR_RAD, prior_sigma_rad=np.radians(2))
    _, f = _fit(s, family, fast=True)
    assert f.family_scales[family.name] == 1.0
    pb = _problem(s)
    f0 = cal.fit(pb, gr.GraphOptions(True, ARCSEC_RAD, None))
    # the family moves the frames by a fraction of their star-determined sigma: the scale stays within 1 %
    assert f.scale == pytest.approx(f0.scale, rel=0.01)


def test_family_section_in_results(night):
    s, inc = night
    family = fm.RelativeRotationFamily(inc, SIGMA_SENSOR_RAD, prior_sigma_rad=np.radians(2))
    c = cal.calibrate(s, cal.Options(families=(family,)))
    res = rs.results_dict(c)
    sec, = res["families"]
    assert sec["name"] == "relative rotations"
    var, = sec["variables"]
    assert var["name"] == "R_vf_mf"
    R = np.array(var["value"])
    assert np.allclose(R, c.values.atRot3(fm.MF(0)).matrix(), atol=1e-15)
    assert sec["parameters"] == ["relative rotations.R_vf_mf.rot_x", "relative rotations.R_vf_mf.rot_y",
                                 "relative rotations.R_vf_mf.rot_z"]
    P = np.array(sec["covariance"])
    X = np.array(sec["cross_covariance"])  # rows: the family's, columns: res["covariance"]["parameters"]
    assert P.shape == (3, 3) and X.shape == (3, len(res["covariance"]["parameters"]))
    assert np.all(np.linalg.eigvalsh(P) > 0)
    # the full joint matrix [cameras, family] is a covariance: positive definite
    C = np.array(res["covariance"]["matrix"])
    J = np.block([[C, X.T], [X, P]])
    assert np.linalg.eigvalsh(J)[0] > 0
    calibrated = {f for f, _, _ in c.frames}
    assert sec["n_residuals"] == 3 * sum(1 for a, b in inc if a in calibrated and b in calibrated) + 3
    assert res["variance_factor"] == pytest.approx(c.variance_factor)
    rs.validate_results(res, "results.json")  # the reader accepts the section
    # the summary and the report show it
    text = rs.summary_text(res)
    assert "family relative rotations:" in text and "R_vf_mf: ψ" in text
    from factorgraph_cal.inspection import report
    page = report.build_html(res, c.detections)
    assert 'id="families"' in page and "R_vf_mf: ψ" in page

