"""The calibration yardstick (evaluate.py) on cases with a known answer: the mapping error and its
prediction, each against a closed form that does not go through the code's Wahba or its Jacobians."""

import numpy as np
import pytest

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.geometry import rotations as ro

ARCSEC = evaluate.ARCSEC_RAD
A_MM = 6.9e-3
W, H = 2048, 2048
F_MM = 106.0


def cam(cid, R, F=F_MM, x0=(W - 1) / 2, y0=(H - 1) / 2, k1=0.0):
    return {"id": cid, "R_vf_cam": R, "p": [F, x0, y0, k1, 0.0], "pixel_size_mm": A_MM, "width_px": W, "height_px": H}


def two_cameras(**cam2):
    return [cam("cam1", np.eye(3)), cam("cam2", ro.matrix_from_ypr_deg([30.0, 40.0, 10.0]), **cam2)]


def grid_radius_mm(n=11):
    """Radius from the principal point (the sensor centre) of evaluate.sensor_grid's points, in mm."""
    x, y = evaluate.sensor_grid(W, H, n)
    return np.hypot(x - (W - 1) / 2, y - (H - 1) / 2) * A_MM


def test_identical_and_commonly_rotated_calibrations_have_no_mapping_error():
    truth = two_cameras()
    assert max(evaluate.mapping_error_arcsec(truth, truth).values()) < 1e-9
    Q = ro.exp_so3(np.array([2.0, -1.0, 3.0]) * 1e-4)  # VF itself moved by 78″: invisible by construction
    moved = [{**c, "R_vf_cam": Q @ c["R_vf_cam"]} for c in truth]
    assert max(evaluate.mapping_error_arcsec(moved, truth).values()) < 1e-6  # ″


def test_focal_length_error_gives_the_closed_form_rms():
    """cam2's F off by 0.1 %: a point ρ mm from the principal point is seen atan(ρ/F) off the axis, so
    the error is the RMS over the grid of atan(ρ/F') − atan(ρ/F) for cam2 and zero for cam1 (the error is
    symmetric about cam2's axis, so the best common rotation is the identity). To 1e-4 relative: Wahba's
    residual rotation from the grid's asymmetry is below 1e-3″."""
    dF = 1e-3 * F_MM
    got = evaluate.mapping_error_arcsec(two_cameras(F=F_MM + dF), two_cameras())
    rho = grid_radius_mm()
    expect = np.sqrt(np.mean((np.arctan(rho / (F_MM + dF)) - np.arctan(rho / F_MM)) ** 2)) / ARCSEC
    assert expect > 10.0  # ″, not a vanishing case
    assert got["cam2"] == pytest.approx(expect, rel=1e-4)
    assert got["cam1"] < 1e-3


def test_predicted_mapping_sigma_closed_forms():
    """σ_F alone on cam2: the RMS over the grid of |∂ atan(ρ/F)/∂F| σ_F = ρ/(F² + ρ²) σ_F (the common
    rotation projects nothing out of a pattern symmetric about the axis); the same rotation on both
    cameras (one perturbation, fully correlated): nothing, it is the VF ambiguity; a rotation about
    cam2's own axis alone: every grid point moves by θ times its distance from the axis, sin(atan(ρ/F)),
    less the part a common rotation takes, so between 0 and that RMS."""
    est = two_cameras()
    sigma_F = 0.01  # mm
    got = evaluate.predicted_mapping_sigma_arcsec(est, ["cam2.F_mm"], np.array([[sigma_F**2]]))
    rho = grid_radius_mm()
    expect = np.sqrt(np.mean((rho / (F_MM**2 + rho**2) * sigma_F) ** 2)) / ARCSEC
    assert got["cam2"] == pytest.approx(expect, rel=1e-4)  # central differences of a smooth function
    assert got["cam1"] < 1e-6
    names = ["cam1.rot_x", "cam1.rot_y", "cam1.rot_z", "cam2.rot_x", "cam2.rot_y", "cam2.rot_z"]
    # cam1's rot_* perturbs R_vf_cam1 on the right: the same VF rotation ω is R_vf_camᵀ ω in each camera
    R2 = est[1]["R_vf_cam"]
    J = np.vstack([np.eye(3), R2.T])  # (6 × 3): both cameras' body rotations for one VF rotation
    P_common = J @ np.diag([1e-8, 4e-8, 2e-8]) @ J.T
    got = evaluate.predicted_mapping_sigma_arcsec(est, names, P_common)
    assert max(got.values()) < 1e-4  # ″ (for a 40″ rotation)
    sigma_roll = 10 * ARCSEC
    P_roll = np.zeros((6, 6))
    P_roll[5, 5] = sigma_roll**2
    got = evaluate.predicted_mapping_sigma_arcsec(est, names, P_roll)
    unprojected = np.sqrt(np.mean(np.sin(np.arctan(rho / F_MM)) ** 2)) * sigma_roll / ARCSEC
    assert 0.0 < got["cam2"] <= unprojected * (1 + 1e-4)
