"""The IMU alignment in `fgcal calibrate` (joint mode, estimation/imu_calibration.py) on the simulator's
paper-imu and paper-imu-static presets, with shortened positions (a minute or two each) to keep the
test short: R_vf_mf and the gyro bias against the truth within 3σ, the results section, the summary,
--no-imu, and the observability warning of a static night."""

import json
import warnings

import numpy as np
import pytest
from helpers import imu_session

from factorgraph_cal.cli.main import main
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.imu import frame_times_s
from factorgraph_cal.io.session import read_session
from factorgraph_cal.simulation import simulate as sim

_session = imu_session  # a shortened IMU night (tests/helpers.py)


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
    # before the solve, from the gyros alone: the preset's turns (120° about the vertical, 26° about a
    # horizontal axis, 120° back; the Earth's 15″/s during each turn is below the 0.5° tolerance)
    before = res["imu"]["observability"]["before_solve"]
    assert before["verdict"] == "observable"
    assert np.allclose([t["angle_deg"] for t in before["turns"]], [120.0, 26.0, 120.0], atol=0.5)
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
        c = cal.calibrate(s, cal.Options())
    assert c.imu["observability"]["before_solve"]["verdict"] == "no turn"  # the gyros said so before the solve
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


def _clock_session(tmp_path, wobble_deg, seed=2):
    cfg = sim.load_config("paper-imu")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    cfg["scene"]["wobble_deg"], cfg["scene"]["wobble_period_s"] = wobble_deg, 40.0
    cfg["imu"]["clock_offset_s"], cfg["imu"]["time_offset_sigma_s"] = 0.005, 0.05
    return read_session(sim.write_simulation(sim.simulate(cfg, seed=seed), tmp_path / f"clock{wobble_deg}"))


def test_a_5_ms_clock_offset_is_recovered_when_the_frames_see_the_mount_move(tmp_path):
    """The IMU's clock 5 ms ahead of the frames', time_offset_sigma_s = 50 ms: a constant offset shifts an
    increment by (ω_b − Dᵀ ω_a) δt, nothing when the mount is still at both frames (the turns between
    positions are then wholly inside one increment).  With the mount rocking 0.3° (period 40 s) while the
    frames are taken, the offset comes back within 3σ and σ is well below 5 ms (0.5 ms here); still, the
    same night leaves it to its prior (σ > 10 ms)."""
    s = _clock_session(tmp_path, 0.3)
    assert s.imu.config.time_offset_sigma_s == 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        im = cal.calibrate(s, cal.Options()).imu
    assert abs(im["time_offset_s"] - 0.005) < 3 * im["time_offset_sigma_s"], im["time_offset_s"]
    assert im["time_offset_sigma_s"] < 1.5e-3
    assert s.truth.extra["imu"]["time_offset_s"] == 0.005
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        still = cal.calibrate(_clock_session(tmp_path, 0.0), cal.Options()).imu
    assert still["time_offset_sigma_s"] > 10e-3


def test_a_random_walk_bias_is_followed_frame_by_frame(tmp_path):
    """gyro_bias_instability_rad_s q = 2e-9 rad/s/√s (the bias wanders ≈ its own size, 2e-8 rad/s, over
    the night): the family estimates one bias per increment linked by the walk; against the true bias at
    each increment's first frame the normalized errors have an RMS near 1 (band 0.5–1.5 for 43 strongly
    correlated values: a handful of independent ones) and none beyond 4σ."""
    cfg = sim.load_config("paper-imu")
    for p in cfg["position"]:
        p["duration_s"] = 120.0
    cfg["imu"]["gyro_bias_instability_rad_s"] = 2e-9
    s = read_session(sim.write_simulation(sim.simulate(cfg, seed=2), tmp_path / "walk"))
    assert s.imu.config.gyro_bias_instability_rad_s == 2e-9
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(s, cal.Options())
    walk, sig = np.array(c.imu["gyro_bias_walk_rad_s"]), np.array(c.imu["gyro_bias_walk_sigma_rad_s"])
    assert walk.shape == (len(c.frames) - 1, 3) and np.allclose(walk[0], c.imu["gyro_bias_rad_s"])
    truth = np.array(s.truth.extra["imu"]["gyro_bias_at_frames_rad_s"])
    row = {int(f): k for k, f in enumerate(s.frames.frame)}
    z = (walk - truth[[row[f] for f, _, _ in c.frames[:-1]]]) / sig
    assert 0.5 < np.sqrt(np.mean(z ** 2)) < 1.5 and np.max(np.abs(z)) < 4, z


def test_a_gyro_glitch_is_down_weighted_by_the_robust_loss(imu_night, tmp_path):
    """A 1-s glitch of 5e-5 rad/s on gyro x inside the first position (10″ in one increment, ≈ 23σ of its
    angle random walk): the robust loss down-weights that increment alone (Huber at 4σ; the frames'
    attitudes take up part of an increment's error — the gyros' redundancy is about a third of their
    residuals here — so its residual is ≈ 13σ: weight < 0.5) and the bias stays within 3σ of the truth; plain least squares lets it pull the bias off by more
    than 3σ (5e-5 rad spread over ≈ 500 s of increments: ≈ 1e-7 rad/s against σ ≈ 1.5e-8)."""
    import shutil

    s_dir = tmp_path / "glitch"
    shutil.copytree(imu_night.path, s_dir)
    lines = (s_dir / "imu.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    for k in range(3001, 3101):  # samples 3000–3099 (t ≈ 29–30 s after the IMU's start), line 1 the header
        cols = lines[k].rstrip("\n").split(",")
        cols[1] = repr(float(cols[1]) + 5e-5)
        lines[k] = ",".join(cols) + "\n"
    (s_dir / "imu.csv").write_text("".join(lines), encoding="utf-8")
    s = read_session(s_dir)
    truth = np.array(s.truth.extra["imu"]["gyro_bias_rad_s"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        robust = cal.calibrate(s, cal.Options())
        plain = cal.calibrate(s, cal.Options(robust=False))
    out = robust.imu["gyro_outliers"]
    assert len(out) == 1 and out[0][2] < 0.5, out
    t_glitch = s.imu.t_s[3000]
    row = next(r for r in robust.imu_residuals if r["frame_a"] == out[0][0])
    assert row["t_a_s"] <= t_glitch <= row["t_b_s"]
    b, sb = np.array(robust.imu["gyro_bias_rad_s"]), np.array(robust.imu["gyro_bias_sigma_rad_s"])
    assert np.all(np.abs(b - truth) < 3 * sb)
    # plain least squares: no outlier named, the glitch in the bias (≈ 6e-8 rad/s on x, ≥ 10 × the robust
    # error) and in the gyros' variance factor (≈ 4.6 against ≈ 0.7: the down-weighted increment is left
    # out of the robust fit's variance component, as a down-weighted star is of the stars')
    bp = np.array(plain.imu["gyro_bias_rad_s"])
    assert not plain.imu["gyro_outliers"]
    assert abs(bp[0] - truth[0]) > 10 * abs(b[0] - truth[0]) and abs(bp[0] - truth[0]) > 3e-8
    assert plain.imu["gyro_variance_factor"] > 3 * robust.imu["gyro_variance_factor"]


def test_gtsams_preintegration_gives_the_same_calibration(imu_night):
    """--imu-preintegration gtsam (GTSAM's PreintegratedRotation/AhrsMeasurements per sample) against the
    default numpy engine: the increments agree to 1e-12 (tests/test_imu_family.py), so R_vf_mf and the
    bias agree far inside their σ (1e-6 σ: the outer loop's iterates may differ in the last bits)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = cal.calibrate(imu_night, cal.Options()).imu
        g = cal.calibrate(imu_night, cal.Options(imu_preintegration="gtsam")).imu
    sig = np.sqrt(np.diag(np.array(a["rotation_covariance_rad2"])))
    d = ro.log_so3(np.array(a["rotation_vf_mf"]).T @ np.array(g["rotation_vf_mf"]))
    assert np.all(np.abs(d) < 1e-6 * sig)
    assert np.all(np.abs(np.array(a["gyro_bias_rad_s"]) - g["gyro_bias_rad_s"]) < 1e-6 * np.array(a["gyro_bias_sigma_rad_s"]))


def test_an_accelerometer_glitch_is_down_weighted_by_the_robust_loss(imu_night, tmp_path):
    """+0.01 m/s² on acc x for 1 s inside the first position: the mean specific force of that 12-s
    interval turns by ≈ 0.01/9.8/12 rad ≈ 18″ against its σ ≈ 1.2″; the accelerometers' robust loss
    (the stars', Huber at 4σ) down-weights that interval alone and the accelerometer bias stays within 3σ."""
    import shutil

    s_dir = tmp_path / "acc-glitch"
    shutil.copytree(imu_night.path, s_dir)
    lines = (s_dir / "imu.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    for k in range(3001, 3101):  # samples 3000–3099, t ≈ 29–30 s after the IMU's start
        cols = lines[k].rstrip("\n").split(",")
        cols[4] = repr(float(cols[4]) + 0.01)
        lines[k] = ",".join(cols) + "\n"
    (s_dir / "imu.csv").write_text("".join(lines), encoding="utf-8")
    s = read_session(s_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        im = cal.calibrate(s, cal.Options()).imu
    out = im["accel_outliers"]
    assert len(out) == 1 and out[0][2] < 0.5, out
    t = dict(zip(s.frames.frame.tolist(), frame_times_s(s)))  # s on the IMU's axis
    assert t[out[0][0]] < s.imu.t_s[3000] <= t[out[0][1]]
    b, sb = np.array(im["accel_bias_m_s2"]), np.array(im["accel_bias_sigma_m_s2"])
    assert np.all(np.abs(b - np.array(s.truth.extra["imu"]["accel_bias_m_s2"])) < 3 * sb)
    assert not im["gyro_outliers"]
