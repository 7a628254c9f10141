"""The IMU's plausibility layer (estimation/imu_plausibility.py, issue 30 item 3): on a shortened simulated
paper-imu night (120 s per position, seed 2; truth R_vf_mf ψ, ϑ, γ ≈ 90.35°, −0.42°, 0.27°) the true gyros
pass, and each corruption that made the two-stage mode write a badly wrong R_vf_mf with exit 0 — one
sample gyro_z = 100, the gyros negated, x/y swapped, all 0, in deg/s, a 1-day gap, a wrong nominal
R_vf_mf — is one CalibrationError naming its cause, in both modes; the solution's numbers (a variance
factor of 3e8, scale errors of −717 016 ppm) are judged against their priors after the solve.

Tolerances (the module docstring): an increment's misfit may be 60″ + 2 % of its angle + 5σ; the
stars' increments at rest are good to ≈ 5″ (two-stage) and ≈ 50″ about the roll (joint, before the
solve: one camera, prior intrinsics), so the true gyros' misfits stay far inside it and each corruption
(≥ 7° on a turn, ≥ 250″ on a 180″ Earth-rate increment) far outside."""

import dataclasses
import re
import warnings

import numpy as np
import pytest
from helpers import imu_session

from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import imu
from factorgraph_cal.estimation import imu_plausibility as pl
from factorgraph_cal.estimation import imu_two_stage as ts
from factorgraph_cal.geometry import rotations as ro
from factorgraph_cal.io.model import NominalOrientation


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    """The session, its cameras-only calibration (stage 1) and stage 1's frames as StarFrames."""
    s = imu_session(tmp_path_factory.mktemp("plaus"), "paper-imu", 120.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stage1 = cal.calibrate(s, cal.Options(imu=False))
    att, _ = ts.frame_attitudes(s, stage1)
    frames = pl.StarFrames(np.array([a.frame for a in att]), np.array([a.t_s for a in att]), [a.time_utc for a in att],
                           np.array([a.R_enu_vf for a in att]), np.array([a.P_rad2 for a in att]))
    return s, stage1, frames


def _with_gyro(s, gyro=None, t_s=None, time_utc=None, **config):
    """The session with other gyro samples (or times) and [imu] keys, in memory."""
    im = s.imu
    im = dataclasses.replace(im, gyro_rad_s=im.gyro_rad_s if gyro is None else gyro,
                             t_s=im.t_s if t_s is None else t_s, time_utc=im.time_utc if time_utc is None else time_utc,
                             config=dataclasses.replace(im.config, **config))
    return dataclasses.replace(s, imu=im)


def test_the_true_gyros_agree_with_the_stars(night):
    """The angle ratio of the gyros' and the stars' increments at rest is 1 within 1 % (the gyro scale error
    is 3 ppm; the stars' 5″ on a 180″ increment is 3 % each, over ~65 increments 0.4 % for the median), and
    with the true R_vf_mf every increment's misfit is within its tolerance, the largest a fraction of it."""
    s, _, frames = night
    pl.judge_gyros(s, frames, "two-stage")  # no error
    inc = pl.increments(s, frames)
    size_s, size_g = np.linalg.norm(inc.r_s, axis=1), np.linalg.norm(inc.r_g, axis=1)
    rest = (size_s < pl.MIN_TURN_RAD) & (size_s > 10 * inc.sigma)
    assert rest.sum() > 20 and abs(np.median(size_g[rest] / size_s[rest]) - 1.0) < 0.01
    Q = np.array(s.truth.extra["imu"]["rotation_vf_mf"])
    assert np.max(inc.misfit(Q.T) / inc.tolerance()) < 0.5


def _spike(s):
    g = s.imu.gyro_rad_s.copy()
    g[len(g) // 3, 2] = 100.0
    return _with_gyro(s, g), len(g) // 3


@pytest.mark.parametrize("case,pattern", [
    ("negated", r"mirror image of the stars' rotations \(imu.csv's gyros look like \(−x, −y, −z\)"),
    ("x/y swapped", r"mirror image .*look like \(y, x, z\)"),
    ("all zero", r"every gyro sample is 0; expected the IMU's rates in rad/s \(at rest the Earth's 7.29e-05 rad/s"),
    ("deg/s", r"the gyros' angles are 57.\d× the stars' over the \d+ increments at rest .*: deg/s instead of rad/s"),
    ("1e300", r"has gyro_z_rad_s = 1e\+300; expected a rate within ±1000 rad/s"),
    ("gyro noise 1e-2", r"gyro_noise_rad_s_sqrt_hz = 0.01 states 7.15e\+03″ of noise .* overstated more than 100×"),
])
def test_a_corrupted_gyro_is_one_error_naming_the_cause_before_stage_2(night, case, pattern):
    """Two-stage (the mode that wrote 97.5°, 24.2°, 24.7° for negated gyros, −150° for x/y swapped, 86° for
    zeros, 90.6° for deg/s, all exit 0): stage 2 refuses, naming the cause, before it solves."""
    s, stage1, _ = night
    g = s.imu.gyro_rad_s.copy()
    kw = {}
    if case == "negated":
        g = -g
    elif case == "x/y swapped":
        g = g[:, [1, 0, 2]]
    elif case == "all zero":
        g[:] = 0.0
    elif case == "deg/s":
        g = np.degrees(g)
    elif case == "1e300":
        g[len(g) // 3, 2] = 1e300
    elif case == "gyro noise 1e-2":
        kw = dict(gyro_noise_rad_s_sqrt_hz=1e-2)
    with pytest.raises(CalibrationError, match=pattern):
        ts.two_stage(_with_gyro(s, g, **kw), stage1)


def test_a_single_sample_spike_is_named_by_its_row(night):
    """gyro_z = 100 rad/s in one 0.01-s sample: 1 rad (57.3°) in one increment against the stars' 0.05°."""
    s, stage1, _ = night
    bad, row = _spike(s)
    with pytest.raises(CalibrationError, match=rf"1 of \d+ gyro increments disagree .* by 57.3° .*: row {row + 1} \(line {row + 2}\) "
                                               r"has gyro_z_rad_s = 100 rad/s, a single-sample spike"):
        ts.two_stage(bad, stage1)


def test_a_one_day_gap_is_named(night):
    """The samples from the middle on shifted by a day: the frames after the gap start lie inside it, their
    increments a held rate (two-stage wrote 147.9°, −59.9°, −2.0°)."""
    s, stage1, _ = night
    im = s.imu
    k = len(im.t_s) // 2
    t = im.t_s.copy()
    t[k:] += 86400.0
    with pytest.raises(CalibrationError, match=r"the samples stop for 8.64e\+04 s there \(before " + re.escape(im.where(k))):
        ts.two_stage(_with_gyro(s, t_s=t), stage1)


def test_a_wrong_nominal_mounting_is_named_with_what_the_data_say(night):
    """[imu] ypr_deg 0° instead of 90° with ±1°: the gyros and the stars agree on the true R_vf_mf (ψ within
    0.1° of the truth's 90.35°: the Kabsch fit on the turns is good to arc-minutes), and the message says so."""
    s, stage1, frames = night
    wrong = _with_gyro(s, nominal=NominalOrientation("ypr_deg", (0.0, 0.0, 0.0)))
    with pytest.raises(CalibrationError, match=r"agree on R_vf_mf ≈ ψ 90.3\d°, ϑ -0.4\d°, γ 0.2\d°, 90.\d° from "
                                               r"\[imu\]'s nominal ψ 0.00°"):
        ts.two_stage(wrong, stage1)


@pytest.mark.parametrize("case,pattern", [
    ("nominal 0°", r"joint IMU alignment: .* agree on R_vf_mf ≈ ψ 90.3\d°"),
    ("deg/s", r"joint IMU alignment: .*57.\d× the stars'.*deg/s instead of rad/s"),
])
def test_the_joint_mode_judges_the_gyros_before_the_solve(night, case, pattern):
    """The joint mode (which printed a gyro variance factor of 1.2e20 and a bias of 1e-27 for the wrong
    nominal, exit 0, and an AttributeError for deg/s): the same judgement on the reference camera's stars
    before the solve."""
    s, _, _ = night
    bad = (_with_gyro(s, nominal=NominalOrientation("ypr_deg", (0.0, 0.0, 0.0))) if case == "nominal 0°"
           else _with_gyro(s, np.degrees(s.imu.gyro_rad_s)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CalibrationError, match=pattern):
            cal.calibrate(bad, cal.Options())


def test_the_joint_mode_names_a_negated_accelerometer(night):
    """acc columns negated (|f| still g, so the magnitude check passes): the accelerometers' up through the
    nominal R_vf_mf and the stars' attitudes is 180° from the vertical (≤ 6° allowed: 5 × 1° + 1°)."""
    s, _, _ = night
    bad = dataclasses.replace(s, imu=dataclasses.replace(s.imu, acc_m_s2=-s.imu.acc_m_s2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CalibrationError, match=r"up .* is 1[78]\d.\d° from the local vertical .* the "
                                                   r"accelerometers' sign is flipped"):
            cal.calibrate(bad, cal.Options())


def _section(**kw):
    base = {"rotation_vf_mf": ro.matrix_from_ypr_deg([90.35, -0.42, 0.27]).tolist(), "gyro_variance_factor": 0.9,
            "n_increments": 135, "gyro_bias_rad_s": [1e-8, 4e-8, 4e-8], "gyro_scale_ppm": [1.0, 0.6, -2.2]}
    base.update(kw)
    return base


def test_the_solution_is_judged_against_its_priors(night):
    """After the solve: the two-stage numbers of the gyro_z = 100 night (variance factor 1.45e8, scale error
    184 151 ppm) and of negated gyros (−704 097 ppm) are errors; a factor 3 (residuals 1.7× the noise, dof
    405: 1 ± 0.07), a 20-ppm scale error (6.7σ of 3 ppm) and an accelerometer factor of 1000 (their own
    variance component down-weights them) are warnings; the true night's numbers pass."""
    cfg = night[0].imu.config
    with pytest.raises(CalibrationError, match=r"residuals are 1.2e\+04× their stated noise \(variance factor "
                                               r"1.45e\+08, expected 1 ± 0.07\)"):
        pl.judge_solution(_section(gyro_variance_factor=1.45e8), cfg, "two-stage")
    with pytest.raises(CalibrationError, match=r"scale error on z is -7.04e\+05 ppm \(-70.4 %\)"):
        pl.judge_solution(_section(gyro_scale_ppm=[-1.2e5, 1.4e5, -704097.0]), cfg, "two-stage")
    with pytest.warns(CalibrationWarning, match=r"variance factor is 3 \(residuals 1.7× the stated noise"):
        pl.judge_solution(_section(gyro_variance_factor=3.0), cfg, "joint")
    with pytest.warns(CalibrationWarning, match=r"scale error on x is 20 ppm, 6.67σ of \[imu\] gyro_scale_sigma_ppm = 3"):
        pl.judge_solution(_section(gyro_scale_ppm=[20.0, 0.0, 0.0]), cfg, "joint")
    with pytest.warns(CalibrationWarning, match=r"the accelerometers' residuals are 31.6× their stated noise"):
        pl.judge_solution(_section(accel_variance_factor=1e3), cfg, "joint")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pl.judge_solution(_section(accel_variance_factor=1.1), cfg, "joint")


def test_an_imu_variable_the_system_leaves_singular_is_not_blamed_on_the_stars():
    """calibrate's message for a singular system at the gyros' scale errors (it said "variable s0 is not
    determined by the stars" for gyro_noise = 1e-9) and at a frame's attitude with the IMU in the graph."""
    text = pl.indeterminate_message(imu.SCALE(0), "variable s0", True)
    assert text.startswith("s0, the gyro scale errors of the IMU") and "by the stars" not in text
    assert "gyro_noise_rad_s_sqrt_hz" in text
    frame = pl.indeterminate_message(12345, "the attitude of frame 147", True)
    assert "with the IMU's factors in the graph" in frame and "compare --no-imu" in frame
    assert pl.indeterminate_message(imu.SCALE(0), "variable s0", False) is None


def test_stage_2_without_a_unique_solution_is_one_error(night):
    """gyro_noise 1e-10 rad/s/√Hz (5800× below this IMU's; within the reader's bounds): GTSAM's
    "Indeterminate linear system" in stage 2 is a CalibrationError naming the IMU, not a traceback."""
    s, stage1, _ = night
    with pytest.raises(CalibrationError, match=r"two-stage IMU alignment: stage 2 .* has no unique solution|"
                                               r"two-stage IMU alignment: the gyros' residuals are"):
        ts.two_stage(_with_gyro(s, gyro_noise_rad_s_sqrt_hz=1e-10), stage1)


def test_big_numbers_are_short():
    assert pl.big(1e300) == "1e+300" and pl.big(124330673346201124864.0) == "1.24e+20" and pl.big(57.2958) == "57.3"


def test_frames_left_out_with_the_imu_in_the_graph_say_so(monkeypatch):
    """"frame 68: every star was rejected" came of gyros that pulled the frame off its stars (gyro_noise = 1):
    with the IMU's family in the graph the message says the IMU may be the cause."""
    from types import SimpleNamespace

    from factorgraph_cal.estimation import checks

    def fake_fit(problem, gopt, say=None, **kw):
        exc = CalibrationError("frame(s) 68: every star was rejected as a gross outlier")
        exc.frames_rejected = [68]
        raise exc

    monkeypatch.setattr(checks, "fit", fake_fit)
    with pytest.raises(CalibrationError, match=r"frame\(s\) 68: every star was rejected .*; the IMU's factors are in "
                                               r"the graph too: if --no-imu keeps these frames"):
        checks.fit_leaving_out_frames(SimpleNamespace(n_frames=1), None, lambda m: None,
                                      families=(SimpleNamespace(name="imu"),))
    with pytest.raises(CalibrationError, match=r"gross outlier$"):
        checks.fit_leaving_out_frames(SimpleNamespace(n_frames=1), None, lambda m: None, families=())


def test_the_increments_are_the_preintegrations(night):
    """delta_R (the judge's ΔR̃ without the Jacobians) is imu.prefix_increments' ΔR̃ to 1e-12 rad."""
    s, _, frames = night
    a = pl.delta_R(s.imu.t_s, s.imu.gyro_rad_s, frames.t_s)
    b = imu.prefix_increments(s.imu.t_s, s.imu.gyro_rad_s, frames.t_s)[0]
    assert np.max(np.abs(ro.log_so3(np.swapaxes(a, -1, -2) @ b))) < 1e-12


def test_the_two_stage_mode_warns_of_accelerometers_it_does_not_use(night):
    """Stage 2 is gyro-only, so negated accelerometers or ones in g leave its R_vf_mf sound: a warning (the
    joint mode's error) instead of silence; |f| in g is 1.0 against the site's 9.8156 m/s²."""
    s, stage1, _ = night
    for acc, pattern in ((-s.imu.acc_m_s2, r"sign is flipped .*the two-stage mode does not use the accelerometers"),
                         (s.imu.acc_m_s2 / 9.80665, r"force at rest is 1 m/s² .*\(in g instead of m/s²\?\)")):
        bad = dataclasses.replace(s, imu=dataclasses.replace(s.imu, acc_m_s2=acc))
        with pytest.warns(CalibrationWarning, match=pattern):
            out = ts.two_stage(bad, stage1)
        assert out["mode"] == "two-stage"
