"""The IMU block of fgcal montecarlo (analysis/imu_montecarlo.py): the raster → MF direction error, VF's
offset D removed from R_vf_mf, the normalized errors over runs — against hand-made cases with closed-form
answers — and a 2-seed study of a shortened paper-imu night end to end."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from factorgraph_cal.analysis import evaluate
from factorgraph_cal.analysis import imu_montecarlo as imc
from factorgraph_cal.cli.main import main
from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.geometry import rotations as ro

PIX_MM = 6.9e-3
W = H = 2048
# two cameras as paper-imu's (F ≈ 106 mm, axes 45° apart); cam2 with distortion, so the grid is not symmetric
CAMS = [{"id": "cam1", "R_vf_cam": np.eye(3), "p": np.array([106.02, 1024.3, 1022.6, 0.0, 0.0])},
        {"id": "cam2", "R_vf_cam": ro.matrix_from_ypr_deg([32.72565, 45.0, 0.0]),
         "p": np.array([105.97, 1022.9, 1024.8, -0.003, 0.0])}]
for _c in CAMS:
    _c.update(pixel_size_mm=PIX_MM, width_px=W, height_px=H)
R_VF_MF = ro.matrix_from_ypr_deg([90.35, -0.42, 0.27])


def _with(cams, **changes):
    return [dict(c, **changes.get(c["id"], {})) for c in cams]


def test_a_small_mf_rotation_gives_the_closed_form_angle_at_every_grid_point():
    """R_est = R_true·Exp(θ a): d_est = Exp(−θ a) d_true, whose angle from d_true is 2 asin(sin(θ/2) |a × d|)
    (Rodrigues) — the RMS of that over each camera's grid, to 1e-6″ (double round-off on unit vectors
    is ~1e-16 rad = 2e-11″)."""
    theta = 5.0 * ARCSEC_RAD
    a = np.array([0.3, -0.5, 0.81])
    a /= np.linalg.norm(a)
    R_est = R_VF_MF @ ro.exp_so3(theta * a)
    got = imc.raster_to_mf_error_arcsec(R_est, CAMS, R_VF_MF, CAMS)
    for c in CAMS:
        d_true = evaluate.mapping_directions(c["R_vf_cam"], c["p"], PIX_MM, W, H) @ R_VF_MF  # R_vf_mfᵀ e_vf
        ang = 2 * np.arcsin(np.sin(theta / 2) * np.linalg.norm(np.cross(a, d_true), axis=-1))
        assert got[c["id"]] == pytest.approx(np.sqrt(np.mean(ang ** 2)) / ARCSEC_RAD, abs=1e-6)
        assert 0.2 * 5.0 < got[c["id"]] < 5.0  # below θ (sin β < 1); a is oblique to both boresights


def test_a_focal_length_error_gives_the_closed_form_radial_angle():
    """Without distortion a pixel at ρ px from the principal point is atan(ρ a/F) from the axis; with F
    changed by 0.1 mm the angle per grid point is |atan(ρ a/F) − atan(ρ a/F')| (the two directions lie in
    one plane with the axis)."""
    cam = _with(CAMS[:1])
    est = _with(cam, cam1={"p": cam[0]["p"] + [0.1, 0, 0, 0, 0]})
    got = imc.raster_to_mf_error_arcsec(R_VF_MF, est, R_VF_MF, cam)["cam1"]
    x, y = evaluate.sensor_grid(W, H)
    rho = np.hypot(x - 1024.3, y - 1022.6) * PIX_MM
    ang = np.abs(np.arctan(rho / 106.02) - np.arctan(rho / 106.12))
    assert got == pytest.approx(np.sqrt(np.mean(ang ** 2)) / ARCSEC_RAD, abs=1e-6)
    assert got > 10  # ≈ 1e-3 relative of a 5.5° half-diagonal: tens of ″, not a vanishing effect


def _planted(D, delta_rad):
    """An estimate in a VF turned by D: every VF quantity is Dᵀ·(true), R_vf_mf additionally by Exp(−δ) so
    that Log(R_estᵀ Dᵀ R_true) = δ."""
    est = [dict(c, R_vf_cam=D.T @ c["R_vf_cam"]) for c in CAMS]
    return est, D.T @ R_VF_MF @ ro.exp_so3(-np.asarray(delta_rad))


def test_vf_offset_cancels_in_raster_to_mf_and_its_removal_recovers_a_planted_mounting_error():
    D = ro.exp_so3(np.array([4.0, -7.0, 2.5]) * ARCSEC_RAD)
    delta = np.array([0.6, -1.1, 2.0]) * ARCSEC_RAD
    est, R_est = _planted(D, np.zeros(3))
    # the same physical mounting in another VF: the raster → MF directions are identical (1e-9″: round-off)
    assert max(imc.raster_to_mf_error_arcsec(R_est, est, R_VF_MF, CAMS).values()) < 1e-9
    rng = np.random.default_rng(3)
    R_enu_vf_true = [ro.exp_so3(rng.normal(size=3)) for _ in range(20)]
    D_got = imc.vf_offset([R @ D for R in R_enu_vf_true], R_enu_vf_true)
    assert ro.angle_rad(D_got.T @ D) / ARCSEC_RAD < 1e-9
    est, R_est = _planted(D, delta)
    np.testing.assert_allclose(imc.mounting_error_rad(R_est, R_VF_MF, D_got) / ARCSEC_RAD,
                               delta / ARCSEC_RAD, atol=1e-8)
    # without D removed the error would be D's (≈ 8.4″), not the planted one: the removal matters here
    assert np.linalg.norm(imc.mounting_error_rad(R_est, R_VF_MF, np.eye(3)) - delta) / ARCSEC_RAD > 5


def _fake_run(D, delta_rad, sigma_arcsec, bias_err, bias_sigma):
    est, R_est = _planted(D, delta_rad)
    rng = np.random.default_rng(5)
    R_true_frames = [ro.exp_so3(rng.normal(size=3)) for _ in range(8)]
    b_true = np.array([-6.8e-8, -2.2e-8, -1.2e-8])
    cal = SimpleNamespace(
        frames=[(10 + k, R @ D, 40) for k, R in enumerate(R_true_frames)],
        imu={"rotation_vf_mf": R_est.tolist(), "gyro_bias_rad_s": (b_true - bias_err).tolist(),
             "rotation_covariance_rad2": np.diag((np.asarray(sigma_arcsec) * ARCSEC_RAD) ** 2).tolist(),
             "gyro_bias_sigma_rad_s": list(bias_sigma), "gyro_variance_factor": 1.1, "mode": "joint"})
    truth = SimpleNamespace(frames=[SimpleNamespace(frame=10 + k, R_enu_vf=R) for k, R in enumerate(R_true_frames)]
                            + [SimpleNamespace(frame=99, R_enu_vf=np.eye(3))],  # a frame the calibration left out
                            extra={"imu": {"rotation_vf_mf": R_VF_MF.tolist(), "gyro_bias_rad_s": b_true.tolist()}})
    return imc.run_statistics(cal, truth, est, CAMS)


def test_run_statistics_and_aggregate_give_the_planted_normalized_errors():
    D = ro.exp_so3(np.array([3.0, 1.0, -6.0]) * ARCSEC_RAD)
    sig = [2.0, 10.0, 10.0]
    bsig = [1.5e-8] * 3
    runs = [{"status": "ok", "seed": 1, "imu": _fake_run(D, np.array([1.0, -5.0, 35.0]) * ARCSEC_RAD, sig,
                                                         np.array([1.5e-8, 0, -3e-8]), bsig)},
            {"status": "ok", "seed": 2, "imu": _fake_run(D, np.array([-7.0, 15.0, 5.0]) * ARCSEC_RAD, sig,
                                                         np.array([-1.5e-8, 6e-8, 0]), bsig)},
            {"status": "failed", "seed": 3, "error": "x"}]
    b = runs[0]["imu"]
    assert imc.valid_run(b) and not imc.valid_run({**b, "rot_error_arcsec": [1, 2]})
    np.testing.assert_allclose(b["rot_error_arcsec"], [1.0, -5.0, 35.0], atol=1e-7)
    # nothing removed: Log(Exp(δ)·R_trueᵀ D R_true) = δ + R_trueᵀ Log(D) to first order; the BCH term
    # |δ||Log D|/2 = 35.5″ · 6.8″/2 in rad is 6e-4″: 1e-2″ allowed
    np.testing.assert_allclose(b["rot_error_total_arcsec"],
                               [1.0, -5.0, 35.0] + R_VF_MF.T @ ro.log_so3(D) / ARCSEC_RAD, atol=1e-2)
    np.testing.assert_allclose(b["rot_sigma_arcsec"], sig, rtol=1e-12)
    np.testing.assert_allclose(b["bias_error_rad_s"], [1.5e-8, 0, -3e-8], atol=1e-20)
    assert b["vf_offset_arcsec"] == pytest.approx(math.sqrt(46), abs=1e-6)
    # raster → MF: the planted MF rotation only (D cancels): above 0, below its size 35.5″ (sin β < 1)
    assert all(1 < v < np.linalg.norm([1, 5, 35]) for v in b["raster_mf_arcsec"].values())
    s = imc.aggregate(runs, lambda n: (0.5 / n, 2.0 * n))
    rows = {(r["quantity"], r["axis"] or r["camera"]): r for r in s["rows"]}
    assert s["runs"] == 2 and len(rows) == 2 + 2 * 3 + 3
    x, z = rows[("R_vf_mf", "x")], rows[("R_vf_mf", "z")]
    assert x["actual_rms"] == pytest.approx(5.0, abs=1e-6)  # errors 1″, −7″: √((1 + 49)/2)
    assert x["rms_ratio"] == pytest.approx(2.5, abs=1e-6)  # against σ 2″
    assert x["within_3sigma"] == 0.5 and z["within_3sigma"] == 0.5  # x: 0.5σ in, 3.5σ out; z: 3.5σ out, 0.5σ in
    # runs × axes within 3σ: rot x 1/2, y 2/2 (0.5σ, 1.5σ), z 1/2 → 4/6; bias z-scores 1, 0, 2 | 1, 4, 0 → 5/6
    assert s["R_vf_mf_within_3sigma"] == pytest.approx(4 / 6) and s["gyro_bias_within_3sigma"] == pytest.approx(5 / 6)
    assert rows[("gyro_bias", "y")]["z_rms"] == pytest.approx(math.sqrt(8), abs=1e-9)
    assert (x["z_rms_lo95"], x["z_rms_hi95"]) == (0.25, 4.0)  # the bounds function, called with n = 2 runs
    text = imc.table_text(s)
    assert "no rotation removed" in text and "D the estimated VF's offset" in text and "nothing removed" in text
    assert "R_vf_mf D removed z" in text and "R_vf_mf as is z" in text
    assert imc.aggregate([runs[2]]) is None and imc.table_text(None) == ""


def test_run_statistics_without_an_imu_block_or_without_its_truth():
    assert imc.run_statistics(SimpleNamespace(imu=None), None, [], []) is None
    with pytest.raises(ValueError, match=r"truth.toml has no \[imu\]"):
        imc.run_statistics(SimpleNamespace(imu={}), SimpleNamespace(extra={}, frames=()), [], [])


SHORT = """# paper-imu's four positions, two minutes each (the turns as the preset's)
[[position]]
heading_deg = 0.0
tilt_deg = -26.0
duration_s = 120.0
[[position]]
heading_deg = 120.0
tilt_deg = -26.0
duration_s = 120.0
[[position]]
heading_deg = 120.0
tilt_deg = 0.0
duration_s = 120.0
[[position]]
heading_deg = 240.0
tilt_deg = 0.0
duration_s = 120.0
"""


def test_montecarlo_of_a_short_imu_night_reports_the_imu_block(tmp_path, capsys):
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    out = tmp_path / "mc"
    assert main(["montecarlo", "--preset", "paper-imu", "--config", str(cfg), "--runs", "2", "--jobs", "2",
                 "-o", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "IMU over 2 runs: raster → MF direction RMS" in text and "within 3σ over 6 (runs × axes)" in text
    for seed in (1000, 1001):
        r = json.loads((out / "runs" / f"seed-{seed:06d}.json").read_text())
        b = r["imu"]
        assert set(b["raster_mf_arcsec"]) == {"cam1", "cam2", "cam3"}
        vals = [*b["raster_mf_arcsec"].values(), *b["rot_error_arcsec"], *b["rot_sigma_arcsec"]]
        assert np.all(np.isfinite(vals))
        z = np.array(b["rot_error_total_arcsec"]) / np.array(b["rot_sigma_arcsec"])
        zb = np.array(b["bias_error_rad_s"]) / np.array(b["bias_sigma_rad_s"])
        # an honest covariance: |e/σ| > 4 has probability 6e-5 per axis (12 values here)
        assert np.all(np.abs(z) < 4) and np.all(np.abs(zb) < 4), (z, zb)
        # D removed the error can only be smaller than the σ (which carries VF's own uncertainty) allows
        assert np.all(np.abs(np.array(b["rot_error_arcsec"])) < 4 * np.array(b["rot_sigma_arcsec"]))
        # the R_vf_mf σ of a short night: above the full night's 1.6″ (fewer increments), below the 1° prior
        assert np.all(np.array(b["rot_sigma_arcsec"]) > 1) and np.all(np.array(b["rot_sigma_arcsec"]) < 3600)
        # raster → MF ≈ R_vf_mf's error (D removed) composed with the camera's own mapping error (common
        # rotation removed): by the triangle inequality at most their sum, plus the gap between Wahba's
        # common rotation of the mapping and D of the frames (a few tenths of ″ on such a night: 1″ allowed)
        for cid, v in b["raster_mf_arcsec"].items():
            assert 0 < v <= np.linalg.norm(b["rot_error_arcsec"]) + r["cameras"][cid]["mapping_actual_arcsec"] + 1.0
    table = (out / "imu.csv").read_text().splitlines()
    assert table[0].split(",") == imc.COLUMNS and len(table) == 1 + 3 + 2 * 3 + 3  # cameras, R_vf_mf twice, bias
    assert len((out / "imu_runs.csv").read_text().splitlines()) == 1 + 2
    study = json.loads((out / "study.json").read_text())
    assert study["statistics"]["imu"]["runs"] == 2
    # the run files with their IMU block are valid records: --skip-done reuses both and does one more
    assert main(["montecarlo", "--preset", "paper-imu", "--config", str(cfg), "--runs", "3", "--jobs", "1",
                 "-o", str(out), "--skip-done"]) == 0
    captured = capsys.readouterr()
    assert "2 of 3 runs already done" in captured.err and "IMU over 3 runs" in captured.out
