"""fgcal montecarlo: χ² bounds, NEES and ratio statistics, and a small end-to-end study."""

import json
import math

import numpy as np
import pytest

from factorgraph_cal.analysis import montecarlo as mc
from factorgraph_cal.cli import main


@pytest.mark.parametrize("q, dof, expected", [
    # published χ² table values (6 significant digits), and the median of χ²(2) = 2 ln 2 exactly
    (0.975, 1, 5.02389), (0.025, 10, 3.24697), (0.975, 10, 20.4832), (0.025, 100, 74.2219),
    (0.975, 100, 129.561), (0.5, 2, 2 * math.log(2)), (0.05, 400, 354.641), (0.95, 400, 447.632)])
def test_chi2_quantiles_match_tables(q, dof, expected):
    assert mc.chi2_ppf(q, dof) == pytest.approx(expected, rel=1e-5)  # the tables' last digit


def test_mean_nees_bounds_are_the_chi2_of_all_runs():
    lo, hi = mc.mean_nees_bounds(50, 8)
    assert mc.chi2_cdf(50 * lo, 400) == pytest.approx(0.025, abs=1e-9)
    assert mc.chi2_cdf(50 * hi, 400) == pytest.approx(0.975, abs=1e-9)
    assert lo < 8 < hi
    assert mc.rms_ratio_bounds(50) == pytest.approx((math.sqrt(mc.chi2_ppf(0.025, 50) / 50),
                                                     math.sqrt(mc.chi2_ppf(0.975, 50) / 50)))


def test_nees_equals_the_quadratic_form_even_for_badly_scaled_correlated_p():
    assert mc._nees(np.array([2.0, 3.0]), np.diag([4.0, 9.0])) == pytest.approx(2.0)
    rng = np.random.default_rng(4)
    scales = np.array([1e-5, 1e-5, 1e-5, 4e-3, 1.0, 1.0, 0.02, 2.0])  # rad, mm, px, px, 1, 1 as in results
    A = rng.standard_normal((8, 8))
    C = A @ A.T + 1e-3 * np.eye(8)  # strong correlations, as tilt and principal point have
    P = C * np.outer(scales, scales)
    e = scales * rng.standard_normal(8)
    assert mc._nees(e, P) == pytest.approx(float(e @ np.linalg.inv(P) @ e), rel=1e-8)


def synthetic_runs(n, inflate=1.0, seed=0):
    """Runs of one camera with errors e = inflate · σ · z, z ~ N(0, I) for a 2-parameter state."""
    rng = np.random.default_rng(seed)
    runs = []
    for k in range(n):
        sig = {"rot_x": 10.0 + k % 3, "F_mm": 0.004}
        z = rng.standard_normal(2)
        err = {"rot_x": inflate * sig["rot_x"] * z[0], "F_mm": inflate * sig["F_mm"] * z[1]}
        nees = float(np.sum((inflate * z) ** 2))
        runs.append({"status": "ok", "seed": k, "cameras": {"camA": {
            "errors": err, "sigmas": sig, "mapping_actual_arcsec": 0.1, "mapping_predicted_arcsec": 0.1,
            "nees": nees, "dof": 2}}, "joint": {"nees": nees, "dof": 2}})
    return runs


def test_aggregate_accepts_an_honest_and_rejects_an_overconfident_covariance():
    honest = mc.aggregate(synthetic_runs(400))
    rot = next(r for r in honest["parameters"] if r["quantity"] == "rot_x")
    z = np.array([r["cameras"]["camA"]["errors"]["rot_x"] / r["cameras"]["camA"]["sigmas"]["rot_x"]
                  for r in synthetic_runs(400)])
    assert rot["ratio_rms"] == pytest.approx(np.sqrt(np.mean(z ** 2)))
    assert rot["ratio_lo95"] <= rot["ratio_rms"] <= rot["ratio_hi95"]
    row = next(r for r in honest["nees"] if r["camera"] == "camA")
    assert row["dof"] == 2 and row["mean_lo95"] <= row["nees_mean"] <= row["mean_hi95"]
    # σ 30 % too small: the errors are 1.3 σ, the NEES 1.69 × dof: far outside the bounds of 400 runs
    over = mc.aggregate(synthetic_runs(400, inflate=1.3))
    row = next(r for r in over["nees"] if r["camera"] == "camA")
    assert row["nees_mean"] > row["mean_hi95"]
    assert next(r for r in over["parameters"] if r["quantity"] == "rot_x")["ratio_rms"] > rot["ratio_hi95"]
    failed = mc.aggregate([*synthetic_runs(3), {"status": "failed", "seed": 9, "error": "x"}])
    assert failed["n_runs"] == 3 and failed["n_failed"] == 1


TINY = """
[[position]]
heading_deg = 0.0
tilt_deg = 10.0
duration_s = 36.0

[[position]]
heading_deg = 120.0
tilt_deg = 15.0
duration_s = 36.0

[[position]]
heading_deg = 240.0
tilt_deg = 5.0
duration_s = 36.0
"""


def test_small_study_end_to_end_and_resumed(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))  # the workers' temporary sessions go here
    out = tmp_path / "mc"
    assert main(["montecarlo", "--preset", "paper", "--config", str(cfg), "--runs", "3", "--jobs", "2",
                 "-o", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "RMS of actual/predicted (e/σ) over 3 runs" in text
    assert list(scratch.iterdir()) == []  # every simulated session removed
    runs = sorted((out / "runs").iterdir())
    assert [p.name for p in runs] == ["seed-001000.json", "seed-001001.json", "seed-001002.json"]
    assert all(p.stat().st_size < 10_000 for p in runs)  # small per-run records, no results.json
    r = json.loads(runs[0].read_text())
    assert r["status"] == "ok" and r["joint"]["dof"] == 21  # 2 × (3 rot + 5 intrinsics) + 5 of the reference
    assert {c: v["dof"] for c, v in r["cameras"].items()} == {"cam1": 5, "cam2": 8, "cam3": 8}
    assert set(r["cameras"]["cam1"]["errors"]) == {"F_mm", "x0_px", "y0_px", "k1", "k2"}
    nees = (out / "nees.csv").read_text().splitlines()
    assert nees[0].split(",")[:6] == ["camera", "dof", "runs", "nees_mean", "mean_lo95", "mean_hi95"]
    joint = dict(zip(nees[0].split(","), next(line for line in nees if line.startswith("joint,")).split(",")))
    lo, hi = mc.mean_nees_bounds(3, 21)
    assert float(joint["mean_lo95"]) == pytest.approx(lo, rel=1e-5) and float(joint["mean_hi95"]) == pytest.approx(hi, rel=1e-5)
    mean = np.mean([json.loads(p.read_text())["joint"]["nees"] for p in runs])
    assert float(joint["nees_mean"]) == pytest.approx(mean, rel=1e-5)
    table = (out / "montecarlo.csv").read_text().splitlines()
    assert len(table) == 1 + (5 + 1) + 2 * (8 + 1)  # header; cam1 5 intrinsics + mapping; cam2, cam3 8 + mapping
    for png in ("normalized_errors.png", "nees.png", "mapping.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in runs}
    assert main(["montecarlo", "--preset", "paper", "--config", str(cfg), "--runs", "4", "--jobs", "1",
                 "-o", str(out), "--skip-done"]) == 0
    err = capsys.readouterr().err
    assert "3 of 4 runs already done" in err and "[1/1] seed 1003" in err
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in runs} == before


def test_bad_montecarlo_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # the parser's own check: statistics need two runs
        main(["montecarlo", "--runs", "1", "-o", str(tmp_path / "m")])
    assert exc.value.code == 2
    assert "argument --runs: expected a whole number ≥ 2" in capsys.readouterr().err
    assert main(["montecarlo", "--runs", "5", "--set", "noise", "-o", str(tmp_path / "m")]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    (tmp_path / "f.toml").write_text("[scene\n")
    assert main(["montecarlo", "--config", str(tmp_path / "f.toml"), "-o", str(tmp_path / "m")]) == 2
    assert str(tmp_path / "f.toml") in capsys.readouterr().err
    assert not (tmp_path / "m").exists()
