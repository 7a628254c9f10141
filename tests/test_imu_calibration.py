"""The IMU alignment in `fgcal calibrate` (joint mode, estimation/imu_calibration.py) on the simulator's
paper-imu and paper-imu-static presets, with shortened positions (a minute or two each) to keep the
test short: R_vf_mf and the gyro bias against the truth within 3σ, the results section, the summary,
--no-imu, and the observability warning of a static night."""

import json
import warnings

import numpy as np
import pytest

from factorgraph_cal.cli.main import main
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim


def _session(tmp_path, preset, seconds, seed=2):
    cfg = sim.load_config(preset)
    for p in cfg["position"]:
        p["duration_s"] = seconds
    return read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp_path / preset))


@pytest.fixture(scope="module")
def imu_night(tmp_path_factory):
    return _session(tmp_path_factory.mktemp("imu"), "paper-imu", 120.0)


def test_joint_calibration_finds_the_mounting_and_the_bias(imu_night):
    s = imu_night
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the short night's weak axes are the next tests' subject
        c = cal.calibrate(s, cal.Options())
    im = c.imu
    assert im is not None and im["mode"] == "joint"
    truth = s.truth.extra["imu"]  # truth.toml's [imu], kept verbatim
    R_true = np.array(truth["rotation_vf_mf"])
    # the estimated VF differs from the true one by a constant D (the reference camera's principal point):
    # R_est ≈ Dᵀ R_vf_mf — with D removed, within 3σ per axis of R_vf_mf's covariance
    tf = {f.frame: f.R_enu_vf for f in s.truth.frames}
    U, _, Vt = np.linalg.svd(sum(tf[f].T @ R for f, R, _ in c.frames))
    D = U @ Vt
    R_est = np.array(im["rotation_vf_mf"])
    err = ro.log_so3(R_est.T @ D.T @ R_true)
    sig = np.sqrt(np.diag(np.array(im["rotation_covariance_rad2"])))
    assert np.all(np.abs(err) < 3 * sig), (err, sig)
    b, sb = np.array(im["gyro_bias_rad_s"]), np.array(im["gyro_bias_sigma_rad_s"])
    assert np.all(np.abs(b - np.array(truth["gyro_bias_rad_s"])) < 3 * sb)
    assert 0.5 < im["gyro_variance_factor"] < 2.0  # the gyros' noise as simulated, scale ≈ 1


def test_cli_writes_the_imu_section_and_no_imu_leaves_it_out(imu_night, tmp_path):
    out, plain = tmp_path / "c", tmp_path / "plain"
    assert main(["calibrate", str(imu_night.path), "-o", str(out), "--no-report", "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text(encoding="utf-8"))
    assert set(res["imu"]) >= {"rotation_vf_mf", "ypr_deg", "rotation_covariance_rad2", "gyro_bias_rad_s",
                               "gyro_bias_sigma_rad_s", "gyro_variance_factor", "mode", "observability"}
    assert "IMU R_vf_mf (joint)" in (out / "summary.txt").read_text(encoding="utf-8")
    import yaml
    chain = yaml.safe_load((out / "camchain.yaml").read_text(encoding="utf-8"))
    R_vf_mf = np.array(res["imu"]["rotation_vf_mf"])
    for cam in res["cameras"]:  # Kalibr's T_cam_imu: R_cam_imu = R_vf_camᵀ R_vf_mf
        entry = next(v for k, v in chain.items() if k.startswith("cam") and v["fgcal_id"] == cam["id"])
        np.testing.assert_allclose(np.array(entry["T_cam_imu"])[:3, :3], np.array(cam["rotation"]).T @ R_vf_mf,
                                   atol=1e-12)
    np.testing.assert_allclose(np.array(chain["fgcal_imu"]["T_imu_vf"])[:3, :3], R_vf_mf.T, atol=1e-12)
    assert main(["calibrate", str(imu_night.path), "-o", str(plain), "--no-report", "--quiet", "--no-imu"]) == 0
    assert json.loads((plain / "results.json").read_text(encoding="utf-8"))["imu"] is None


def test_a_static_night_warns_that_the_mounting_is_not_observable(tmp_path):
    s = _session(tmp_path, "paper-imu-static", 240.0)
    with pytest.warns(cal.CalibrationWarning, match="(unobservable|poorly observable) about the axis") as w:
        cal.calibrate(s, cal.Options())
    text = " ".join(str(x.message) for x in w)
    assert "in MF" in text and "would fix it" in text


def test_imu_rows_that_stop_before_the_last_frame_exit_2(imu_night, tmp_path, capsys):
    """A session whose IMU stops before its last frame: the joint calibration needs every frame inside
    the IMU's span, so exit 2 naming imu.csv and its last row (and --no-imu still calibrates)."""
    import shutil

    s = tmp_path / "cut"
    shutil.copytree(imu_night.path, s)
    lines = (s / "imu.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    (s / "imu.csv").write_text("".join(lines[: len(lines) // 2]), encoding="utf-8")
    assert main(["calibrate", str(s), "-o", str(tmp_path / "out"), "--no-report", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "imu.csv" in err and "row" in err and "Traceback" not in err, err
    assert main(["calibrate", str(s), "-o", str(tmp_path / "out2"), "--no-report", "--quiet", "--no-imu"]) == 0
