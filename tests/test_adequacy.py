"""Adequacy's residual-structure tests and verdict (estimation/adequacy.py) on synthetic residuals: under the
model (Gaussian residuals with the stated σ) their p-values are uniform and the verdict "adequate"; each
missing term the tests are built for — a scale or rotation drifting in time, a shift drifting, a decentering,
radial, shifted or rotated pattern over the sensor — fails them and is named, camera and pattern, in the
advice; bad input is refused by name.

The layout: stars uniform over the sensor, frames every 60 s over 2 h, each star in a random frame, σ per star
uniform in 0.08–0.20 px (brightness classes; the sample session's are 0.10–0.14 px); a drift or pattern on
cam2 only."""

import json
import math
import re

import numpy as np
import pytest
from scipy.stats import binom, kstest

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import adequacy as aq

NIGHT_S = 7200.0
IDS = ["cam1", "cam2", "cam3"]


def night(seed, n_stars=(2000, 5000, 8000), sensor_px=1024, temperature=False):
    """Residuals under the model: (keyword arrays for the structure functions, frame times, cam2's mask)."""
    rng = np.random.default_rng(seed)
    cam = np.concatenate([np.full(k, i) for i, k in enumerate(n_stars)])
    n = len(cam)
    t = rng.choice(np.arange(0.0, NIGHT_S, 60.0), n)
    sigma = rng.uniform(0.08, 0.20, n)
    a = dict(camera=cam, x_px=rng.uniform(0, sensor_px, n), y_px=rng.uniform(0, sensor_px, n),
             ex_px=rng.normal(0.0, sigma), ey_px=rng.normal(0.0, sigma), sigma_px=sigma,
             sensor_px=[(sensor_px, sensor_px)] * len(n_stars), camera_ids=IDS[:len(n_stars)])
    if temperature:  # the rig cools 4 K/h
        a["temperature_c"] = 12.0 - 4.0 * t / 3600.0
    return a, t, cam == 1


def all_tests(a, t, **time_options):
    s = aq.sensor_structure(**{k: v for k, v in a.items() if k != "temperature_c"})
    tt = aq.time_structure(frame_time_s=t, **a, **time_options)
    return s.tests + tt.tests, s.notes + tt.notes


def number(pattern, text):
    """The numbers a regular expression finds in a message ("−" as a minus)."""
    return [float(g.replace("−", "-")) for g in re.search(pattern, text).groups()]


def centred(a, sensor_px):
    return a["x_px"] - sensor_px / 2, a["y_px"] - sensor_px / 2


def test_under_the_model_the_p_values_are_uniform_and_the_verdict_adequate():
    draws = 200
    p = {}
    adequate = 0
    for seed in range(draws):
        a, t, _ = night(seed, temperature=seed % 2 == 1)  # half the nights regress on temperature, half on time
        tests, notes = all_tests(a, t)
        assert not notes
        adequate += aq.verdict(tests).verdict == "adequate"
        for x in tests:
            p.setdefault(x.name, []).append(x.p_value)
    assert set(p) == {"sensor_structure", "time_structure", "time_drift"}
    for name, values in p.items():
        values = np.array(values)
        n = len(values)  # 600: 3 cameras × 200 draws
        # the count below 0.05 within its binomial 99.9 % interval (B(600, 0.05): 30 ± 5.3, interval 14–49)
        lo, hi = binom.ppf(0.0005, n, 0.05), binom.ppf(0.9995, n, 0.05)
        assert lo <= np.sum(values < 0.05) <= hi, (name, np.sum(values < 0.05))
        assert kstest(values, "uniform").pvalue > 1e-3, name  # and the whole distribution uniform
    # Bonferroni at alpha 1e-3 over 9 tests: a false "inadequate" in ≤ 0.1 % of nights (0.2 of 200 expected);
    # ≥ 99 % adequate allows 2
    assert adequate >= 0.99 * draws


def test_the_grid_and_the_time_bins_follow_the_rules():
    assert aq.sensor_grid(2000, 1024, 1024) == (4, 3)
    assert aq.sensor_grid(8000, 1024, 1024) == (4, 4)  # at most MAX_SENSOR_BINS
    assert aq.sensor_grid(100, 1024, 1024) == (2, 2)  # at least MIN_SENSOR_BINS
    assert aq.sensor_grid(2000, 2048, 1024) == (5, 3)  # a wide sensor: wider bins in x
    _, t, _ = night(0)
    b = aq.time_bins(t)
    assert b.max() + 1 == aq.MAX_TIME_BINS
    for tf in np.unique(t):  # whole frames, in time order
        assert len(np.unique(b[t == tf])) == 1
    order = np.argsort(t, kind="stable")
    assert np.all(np.diff(b[order]) >= 0)
    counts = np.bincount(b)
    assert counts.max() - counts.min() <= 2 * np.max(np.unique(t, return_counts=True)[1])  # equal up to a frame


@pytest.mark.parametrize("temperature", [False, True])
def test_a_scale_drift_fails_the_time_test_and_is_named_with_its_rate(temperature):
    # 60 ppm over the night on cam2 (residual = s(t)·r): 0.087 px at the corners of the sample session's
    # 2048 × 2048 sensor; 2500 stars per camera. With σ_s ≈ 10 ppm per time bin its slope is ~6σ (χ² ~ 36 on
    # 2 dof against the level 1e-3/9): inadequate in 19–20 of 20 nights measured
    size = 2048
    hits = 0
    for seed in range(20):
        a, t, cam2 = night(100 + seed, (2500, 2500, 2500), size, temperature)
        x, y = centred(a, size)
        s = 60e-6 * (t / NIGHT_S - 0.5)
        a["ex_px"] = a["ex_px"] + cam2 * s * x
        a["ey_px"] = a["ey_px"] + cam2 * s * y
        v = aq.verdict(all_tests(a, t)[0])
        if v.verdict == "inadequate":
            hits += 1
            assert {f.camera for f in v.failed} == {"cam2"}
            assert all(f.name in ("time_drift", "time_structure") and "scale" in f.pattern for f in v.failed)
            assert "cam2: scale drifts +" in v.advice and "--rig time" in v.advice
            assert ("--rig temperature" in v.advice) == temperature
            # the rate, 30 ppm/h (and −7.5 ppm/K at −4 K/h), within 4 of its σ (stated in `what`)
            what = v.failed[0].what
            rate, sd = number(r"scale ([+−][\d.]+) ± ([\d.e+-]+) ppm/h", what)
            assert abs(rate - 30.0) < 4 * sd
            if temperature:
                rate, sd = number(r"scale ([+−][\d.]+) ± ([\d.e+-]+) ppm/K", what)
                assert abs(rate + 7.5) < 4 * sd
                assert "ppm/K" in v.failed[0].detail and "the rig temperature" in v.failed[0].what
    assert hits >= 17


def test_a_rotation_drift_fails_the_time_test_and_is_named():
    # 20″ about cam2's boresight over the night: 0.14 px at the 2048-px sensor's corners (σ_ω ≈ 2″ per bin)
    size = 2048
    hits = 0
    for seed in range(10):
        a, t, cam2 = night(200 + seed, (2500, 2500, 2500), size)
        x, y = centred(a, size)
        w = 20 * ARCSEC_RAD * (t / NIGHT_S - 0.5)
        a["ex_px"] = a["ex_px"] - cam2 * w * y
        a["ey_px"] = a["ey_px"] + cam2 * w * x
        v = aq.verdict(all_tests(a, t)[0])
        hits += v.verdict == "inadequate"
        assert all(f.camera == "cam2" and f.pattern == "rotation drifts in time" for f in v.failed)
        if v.failed:
            assert "cam2: rotation drifts +" in v.advice and "″/h" in v.advice
    assert hits >= 9


def test_a_shift_drift_is_tested_only_where_asked_and_named():
    # 0.06 px over the night in x: the per-frame image-motion tilts of the calibration would absorb it, so the
    # default leaves shifts out (dof 2 per bin); components with "shift" test it (dof 4 per bin)
    a, t, cam2 = night(300, (2500, 2500, 2500), 2048)
    a["ex_px"] = a["ex_px"] + cam2 * 0.06 * (t / NIGHT_S - 0.5)
    default = aq.time_structure(frame_time_s=t, **a).tests
    assert aq.verdict(default).verdict == "adequate"
    assert {x.dof for x in default if x.name == "time_structure"} == {2 * 9}
    tests = aq.time_structure(frame_time_s=t, components=aq.TIME_COMPONENTS, **a).tests
    assert {x.dof for x in tests if x.name == "time_structure"} == {4 * 9}
    v = aq.verdict(tests)
    assert v.verdict == "inadequate"
    assert all(f.camera == "cam2" and f.pattern == "shift drifts in time" for f in v.failed)
    assert "cam2: shift drifts" in v.advice and "px/h" in v.advice


def _wide_field_decentering(a, size, p1):
    """OpenCV's p1 decentering on a wide-field camera's normalized coordinate (the sensor's corners at
    radius 0.5, a 53° diagonal field: a meteor camera's): dx = 2 p1 u v, dy = p1 (r² + 2 v²), in px."""
    x, y = centred(a, size)
    f_px = math.hypot(size, size) / 2 / 0.5
    u, v = x / f_px, y / f_px
    return f_px * 2 * p1 * u * v, f_px * p1 * (u * u + v * v + 2 * v * v)


def sensor_case(seed, kind):
    """cam2 with a pattern over the 1024-px sensor; the other two cameras under the model."""
    size = 1024
    a, t, cam2 = night(seed, (2500, 5000, 2500), size)
    x, y = centred(a, size)
    if kind == "decentering":  # p1 = 1e-4: 0.09 px at the corners
        dx, dy = _wide_field_decentering(a, size, 1e-4)
    elif kind == "shift":  # 0.02 px in x and y: 0.03 px
        dx, dy = np.full_like(x, 0.02), np.full_like(x, 0.02)
    elif kind == "radial":  # a third-order radial term (k1) of 0.05 px at the corners
        k = 0.05 / 724.0 ** 3
        dx, dy = k * x * (x * x + y * y), k * y * (x * x + y * y)
    elif kind == "rotation":  # 14″ about the boresight (a roll held off): 0.05 px at the corners
        w = 0.05 / 724.0
        dx, dy = -w * y, w * x
    a["ex_px"] = a["ex_px"] + cam2 * dx
    a["ey_px"] = a["ey_px"] + cam2 * dy
    return a, t


@pytest.mark.parametrize("kind", ["decentering", "shift", "radial", "rotation"])
def test_a_pattern_over_the_sensor_fails_the_sensor_test_and_is_named(kind):
    for seed in range(5):
        a, t = sensor_case(400 + seed, kind)
        tests, _ = all_tests(a, t)
        v = aq.verdict(tests)
        assert v.verdict == "inadequate", (kind, seed)
        sensor = [f for f in v.failed if f.name == "sensor_structure"]
        assert [f.camera for f in sensor] == ["cam2"]
        assert sensor[0].pattern == kind, (seed, sensor[0].detail)
        assert "cam2: " in v.advice and kind in v.advice
        if kind == "decentering":
            assert "--distortion radial-tangential" in v.advice


def test_the_decentering_size_is_reported_at_the_corners():
    a, t = sensor_case(450, "decentering")
    dx, dy = _wide_field_decentering({"x_px": np.array([0.0, 1024, 0, 1024]), "y_px": np.array([0.0, 0, 1024, 1024])},
                                     1024, 1e-4)
    true = np.max(np.hypot(dx, dy))  # 0.092 px
    (test,) = [x for x in aq.sensor_structure(**a).tests if x.camera == "cam2"]
    size = float(re.search(r"([\d.]+) px at the sensor's corners", test.detail).group(1))
    # the fit's σ at the corners is ~0.01 px (2500 stars of σ 0.14 px against a 2-coefficient pattern)
    assert size == pytest.approx(true, abs=0.03)


def test_a_fitted_pattern_is_removed_with_its_dof():
    a, t = sensor_case(500, "shift")
    plain = aq.sensor_structure(**a, fitted=("shift",)).tests
    a0, _, _ = night(500, (2500, 5000, 2500), 1024)  # the same draw without the shift
    again = aq.sensor_structure(**a0, fitted=("shift",)).tests
    for p, q in zip(plain, again):  # a shift is no structure once the shift is fitted: the χ² is the same
        assert p.statistic == pytest.approx(q.statistic, rel=1e-9)
        assert p.dof == 2 * 16 - 2
    assert aq.verdict(plain).verdict == "adequate"
    with pytest.raises(ValueError, match="unknown pattern"):
        aq.sensor_structure(**a, fitted=("wobble",))


def test_the_verdict_is_bonferroni_and_its_json_finite():
    mk = lambda p, cam="cam1": aq.AdequacyTest("sensor_structure", 10.0, 4, p, "w", cam)  # noqa: E731
    # 10 tests: each at alpha/10 = 1e-4
    assert aq.verdict([mk(1e-4)] + [mk(0.5)] * 9).verdict == "adequate"
    v = aq.verdict([mk(0.9e-4)] + [mk(0.5)] * 9)
    assert v.verdict == "inadequate" and len(v.failed) == 1 and v.level == pytest.approx(1e-4)
    assert aq.verdict([mk(5e-4)]).verdict == "inadequate"  # one test: at alpha itself
    assert aq.verdict([mk(5e-4)], alpha=1e-4).verdict == "adequate"
    d = v.to_json()
    assert set(d) >= {"verdict", "tests", "advice"}
    assert set(d["tests"][0]) >= {"name", "statistic", "dof", "p_value", "what", "camera", "pattern"}
    with pytest.raises(ValueError, match="alpha"):
        aq.verdict([mk(0.5)], alpha=0.0)
    other = aq.chi2_test("cross_validation", 80.0, 6, "cam3: halves of the night against their covariance", "cam3")
    v = aq.verdict([other])
    assert v.verdict == "inadequate" and "parts of the night calibrate differently" in v.advice


def test_a_huge_chi2_has_a_finite_p_value_and_log():
    a, t, cam2 = night(600, (2500, 2500, 2500), 1024)
    a["ex_px"] = a["ex_px"] + cam2 * 100 * a["sigma_px"]  # 100σ in every star: χ² ~ 2500 × 10⁴
    tests, _ = all_tests(a, t)
    (sensor,) = [x for x in tests if x.name == "sensor_structure" and x.camera == "cam2"]
    assert sensor.p_value == aq.P_FLOOR and math.isfinite(sensor.log10_p_value) and sensor.log10_p_value < -1e6
    v = aq.verdict(tests)
    assert v.verdict == "inadequate" and v.failed[0] is sensor and sensor.pattern == "shift"
    json.dumps(v.to_json(), allow_nan=False)  # finite floats only
    # the asymptotic tail joins chi2.logsf: within 2 % in log where both are finite, monotone beyond
    from scipy.stats import chi2
    exact = chi2.logsf(1400.0, 24) / math.log(10)
    a_, z = 12.0, 700.0
    approx = ((a_ - 1) * math.log(z) - z - math.lgamma(a_)) / math.log(10)
    assert approx == pytest.approx(exact, rel=0.02)
    assert aq.log10_chi2_sf(1e4, 24) < aq.log10_chi2_sf(1400.0, 24) < aq.log10_chi2_sf(100.0, 24) < 0
    assert math.isfinite(aq.log10_chi2_sf(1e308, 24)) and math.isfinite(aq.log10_chi2_sf(float("inf"), 24))


@pytest.mark.parametrize("name", ["ex_px", "sigma_px", "x_px", "temperature_c", "frame_time_s"])
def test_nan_input_is_refused_naming_the_array(name):
    a, t, _ = night(700, (500, 500, 500), temperature=True)
    arrays = dict(a, frame_time_s=t)
    arrays[name] = arrays[name].copy()
    arrays[name][7] = np.nan
    with pytest.raises(ValueError, match=name):
        aq.time_structure(**arrays)
    if name not in ("temperature_c", "frame_time_s"):
        with pytest.raises(ValueError, match=name):
            aq.sensor_structure(**{k: v for k, v in arrays.items() if k not in ("temperature_c", "frame_time_s")})


def test_zero_sigma_and_bad_shapes_are_refused():
    a, t, _ = night(701, (500, 500, 500))
    a["sigma_px"] = a["sigma_px"].copy()
    a["sigma_px"][3] = 0.0
    with pytest.raises(ValueError, match="sigma_px"):
        aq.sensor_structure(**a)
    a, t, _ = night(701, (500, 500, 500))
    with pytest.raises(ValueError, match="ey_px"):
        aq.sensor_structure(**dict(a, ey_px=a["ey_px"][:-1]))
    with pytest.raises(ValueError, match="camera_ids"):
        aq.sensor_structure(**dict(a, camera_ids=["cam1"]))
    with pytest.raises(ValueError, match="components"):
        aq.time_structure(frame_time_s=t, components=("zoom",), **a)


def test_a_camera_with_too_few_stars_is_skipped_with_a_note_not_failed():
    a, t, _ = night(800, (2000, 30, 2000))  # cam2: 30 stars
    tests, notes = all_tests(a, t)
    assert {x.camera for x in tests} == {"cam1", "cam3"}
    assert len(notes) == 2 and all(n.startswith("cam2: ") and "not tested" in n for n in notes)
    v = aq.verdict(tests, notes=notes)
    assert v.verdict == "adequate" and "cam2" in v.advice and "not tested" in v.advice
    assert v.to_json()["notes"] == notes
    # a night of one frame: no time test for anyone, the sensor still tested
    s = aq.time_structure(frame_time_s=np.zeros_like(t), **a)
    assert not s.tests and len(s.notes) == 3
    assert aq.verdict([], notes=s.notes).verdict == "adequate"  # nothing tested: said, never failed
    assert "nothing tested" in aq.verdict([]).advice
    with pytest.raises(ValueError, match="NaN"):
        aq.chi2_test("cross_validation", float("nan"), 3, "w")


def test_the_principal_point_centres_the_patterns():
    # a third-order radial pattern about an off-centre principal point (600, 400) px: radial about it
    a, t, cam2 = night(900, (2500, 5000, 2500), 1024)
    x0, y0 = np.array([512.0, 600.0, 512.0]), np.array([512.0, 400.0, 512.0])
    x, y = a["x_px"] - 600.0, a["y_px"] - 400.0
    k = 0.05 / 724.0 ** 3
    a["ex_px"] = a["ex_px"] + cam2 * k * x * (x * x + y * y)
    a["ey_px"] = a["ey_px"] + cam2 * k * y * (x * x + y * y)
    (test,) = [x for x in aq.sensor_structure(**a, x0_px=x0, y0_px=y0).tests if x.camera == "cam2"]
    assert test.pattern == "radial"
    with pytest.raises(ValueError, match="x0_px"):
        aq.sensor_structure(**a, x0_px=x0[:2], y0_px=y0)


def test_fitted_patterns_that_take_every_dof_skip_the_camera_with_a_note():
    """Two bins (stars in two corners, as a 25° zenith limit leaves them) and the fitted shift, rotation and
    radial terms (6 coefficients against 4 bin means): nothing left to test — a note, never a χ² on dof ≤ 0
    (the calibration once stopped on it)."""
    rng = np.random.default_rng(5)
    n = 400
    corner = rng.integers(0, 2, n)
    x = np.where(corner == 0, rng.uniform(0, 100, n), rng.uniform(900, 1000, n))
    y = np.where(corner == 0, rng.uniform(0, 100, n), rng.uniform(900, 1000, n))
    sig = np.full(n, 0.1)
    s = aq.sensor_structure(np.zeros(n, dtype=int), x, y, rng.normal(0, sig), rng.normal(0, sig), sig,
                            [(1000, 1000)], camera_ids=["cam1"], grid=(4, 4),
                            fitted=("shift", "rotation", "radial"))
    assert not s.tests and len(s.notes) == 1 and "no degree of freedom" in s.notes[0]


# ---------------------------------------------------------------- the noise level (issue 30 item 7)


def test_the_noise_level_test_holds_the_residuals_to_ten_times_the_centroid_noise():
    """sigma0 against MAX_NOISE_RATIO = 10 (one-sided χ² on 2 × the stars): the paper nights' 1.4 passes with
    p ≈ 1; 7967 (star ids shuffled within each frame and camera: 785 px RMS) fails with the named cause, and
    the verdict is inadequate with it; 10.5 on 15 000 dof (χ²/dof 1.1025, 8.9σ of its spread √(2/dof)) fails,
    10 itself sits at p ≈ 0.5."""
    ok = aq.noise_level_test(1.367, 15380)
    assert ok.p_value > 0.999 and ok.pattern is None
    bad = aq.noise_level_test(7967.0, 15380)
    assert bad.log10_p_value < -1e6 and bad.pattern == "misidentified stars or wrong centroids"
    assert bad.what == "noise level: sigma0 = 7967 (residuals 7967× the centroid noise, at most 10× expected)"
    assert aq.noise_level_test(10.5, 15000).log10_p_value < -15
    assert 0.4 < aq.noise_level_test(10.0, 15000).p_value < 0.6
    v = aq.verdict([ok, bad])
    assert v.verdict == "inadequate" and v.failed == (bad,)
    assert v.advice.startswith("noise level: sigma0 = 7967") and "misidentified stars or wrong centroids" in v.advice
