"""Issue 29, items 3, 5 and 8: the summary opens with one verdict line a newcomer can read, with one set of
star counts shared by the summary, the progress line and the report; NOT CONVERGED names its limit and what
to do; ``--strict`` exits 1 for scripts."""

import csv
import json
import tomllib
import warnings
from collections import Counter

import numpy as np
import pytest

import helpers
from factorgraph_cal.cli import calibrate as cli_calibrate
from factorgraph_cal.cli.main import main
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io.results import results_dict
from factorgraph_cal.io.summary import summary_text
from factorgraph_cal.simulation import simulate as sim


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("verdict") / "out"
    assert main(["calibrate", str(helpers.SAMPLE_SESSION), "-o", str(out), "--quiet", "--strict"]) == 0
    res = json.loads((out / "results.json").read_text())
    rows = list(csv.DictReader((out / "residuals.csv").open()))
    return out, res, rows


def test_one_verdict_line_with_the_records_counts(sample):
    """The first line after the title: converged, the adequacy verdict, sigma0 as a ratio to the stated
    centroid noise, and the stars not used at full weight — each count equal to residuals.csv's rows and,
    for the misidentified, to the simulation's 40 wrong ids."""
    out, res, rows = sample
    lines = (out / "summary.txt").read_text().splitlines()
    status = Counter(r["status"] for r in rows)
    n_det = sum(1 for _ in csv.DictReader((helpers.SAMPLE_SESSION / "detections.csv").open()))
    wrong = tomllib.loads((helpers.SAMPLE_SESSION / "truth.toml").read_text())["wrong_identifications"]
    assert status == {"used": 7870, "misidentified": 40, "outlier": 2} and len(wrong) == 40 and n_det == 7912
    head = lines[1]
    assert head.startswith("verdict: ADEQUATE, converged — the model explains the residuals to their noise "
                           f"({len(res['adequacy']['tests'])} tests pass)")
    assert f"residuals {res['sigma0']:.2f}× the stated centroid noise (sigma0)" in head
    assert abs(res["sigma0"] - 1.37) < 0.01  # the sample's star noise, 1.37 × centroid_sigma_px (0.1 px)
    assert head.endswith("7870 of 7912 stars used at full weight; 42 left out or down-weighted: 40 misidentified, "
                         "2 outliers")
    assert lines[2].startswith("mapping accuracy")
    assert any(line.startswith("sigma0: the stars' noise in units of the session's centroid_sigma_px") for line in lines)


def test_the_fit_counts_agree_with_the_record(sample):
    """7887 in the fit = the rows with a weight = the cameras' star counts; 17 down-weighted = the rows of
    weight < 1 = results.json's outliers, of which 15 are misidentified (weight 0) and 2 outliers."""
    out, res, rows = sample
    in_fit = [r for r in rows if r["weight"] not in ("", "nan")]
    down = [r for r in in_fit if float(r["weight"]) < 1]
    assert len(in_fit) == res["n_observations"] == sum(c["n_stars"] for c in res["cameras"]) == 7887
    assert len(down) == res["n_outliers"] == len(res["outliers"]) == 17
    assert Counter(r["status"] for r in down) == {"misidentified": 15, "outlier": 2}
    assert res["detections"] == {"identified": 7912, "by_status": {"used": 7870, "outlier": 2, "misidentified": 40},
                                 "misidentified_in_fit": 15}
    text = (out / "summary.txt").read_text()
    assert ("7887 stars in the fit (25 of the 7912 left out), 17 down-weighted by the robust loss: 15 misidentified, "
            "2 outliers") in text
    report = (out / "report.html").read_text()  # the report gives the same counts
    assert "7870 of 7912 stars used at full weight; 42 left out or down-weighted: 40 misidentified" in report
    assert "7887 stars in the fit (25 of the 7912 left out), 17 down-weighted by the robust loss" in report


def _short_paper():
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    return cfg


def test_not_converged_names_the_limit_it_hit_and_what_to_do():
    """Stopped by a limit of 2 rounds per noise phase: the warning names the rounds run (the log's count,
    which may exceed 2: two phases) and the limit; the summary's verdict says NOT CONVERGED and what to do."""
    s = sim.simulate(_short_paper(), seed=5).session
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = cal.calibrate(s, cal.Options(max_outer=2))
    assert not c.converged
    rounds = sum(1 for line in c.log if str(line).startswith("outer "))
    msg = [str(w.message) for w in caught if "outer loop stopped" in str(w.message)]
    assert len(msg) == 1 and f"stopped after {rounds} rounds, at its limit of 2 rounds per noise phase" in msg[0]
    lines = summary_text(results_dict(c)).splitlines()
    assert lines[1].startswith("verdict: ") and ", NOT CONVERGED — " in lines[1]
    assert lines[2].startswith("  NOT CONVERGED: the outer loop") and "limit of 2 rounds per noise phase" in lines[2]
    assert "What to do:" in lines[2] and "--strict exits 1" in lines[2]


def test_strict_exits_1_when_not_converged(tmp_path, monkeypatch, capsys):
    """``--strict``: every output written, exit 1 and one line on stderr; without it, exit 0."""
    session = tmp_path / "s"
    sim.write_simulation(sim.simulate(_short_paper(), seed=5), session)
    real = cli_calibrate.calibration_options
    monkeypatch.setattr(cli_calibrate, "calibration_options",
                        lambda args: __import__("dataclasses").replace(real(args), max_outer=1))
    for strict, rc in ((False, 0), (True, 1)):
        out = tmp_path / f"out{int(strict)}"
        args = ["calibrate", str(session), "-o", str(out), "--no-report", "--quiet"] + ["--strict"] * strict
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(args) == rc
        assert json.loads((out / "results.json").read_text())["converged"] is False
        assert (out / "summary.txt").is_file()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "fgcal: --strict: the calibration is not converged (see the summary's verdict); exit 1"


def test_strict_judges_results(sample):
    """The rule itself: inadequate or unconverged exit 1, NOT TESTED and adequate 0."""
    ns = type("A", (), {"strict": True})()
    res = sample[1]
    assert cli_calibrate._strict_exit(ns, res) == 0
    assert cli_calibrate._strict_exit(ns, {**res, "adequacy": {**res["adequacy"], "verdict": "inadequate"}}) == 1
    assert cli_calibrate._strict_exit(ns, {**res, "converged": False}) == 1
    assert cli_calibrate._strict_exit(ns, {**res, "adequacy": {"verdict": "adequate", "tests": []}}) == 0
    assert np.isfinite(res["sigma0"])


def test_camchain_says_its_ids_and_the_k1_sign(sample):
    """Item 10: camchain.yaml opens with Kalibr's ids against the session's and the radtan k1 sign; the
    radtan k1 is minus the summary's k1 to 1e-3 of itself on the sample (a first-order identity)."""
    import yaml

    out, res, _ = sample
    text = (out / "camchain.yaml").read_text()
    assert "cam0 = cam1, cam1 = cam2, cam2 = cam3" in text.splitlines()[1]
    assert "radtan's k1 has the opposite sign of the summary's" in text
    chain = yaml.safe_load(text)
    for n, c in enumerate(res["cameras"]):
        entry = chain[f"cam{n}"]
        assert entry["fgcal_id"] == c["id"]
        k1_radtan, k1 = entry["distortion_coeffs"][0], c["radial_distortion"][0]
        assert abs(k1_radtan + k1) <= 1e-3 * abs(k1), (k1_radtan, k1)


def test_the_readme_shows_the_samples_output_as_measured(sample, capsys):
    """The README's annotated output is what fgcal calibrate and fgcal evaluate print on the sample."""
    out, _, _ = sample
    readme = (helpers.REPO / "README.md").read_text(encoding="utf-8")
    lines = (out / "summary.txt").read_text().splitlines()
    for line in lines[:5]:
        assert line in readme, line
    stars = next(line for line in lines if " stars in the fit " in line)
    assert stars.split(" (robust threshold")[0] in readme.replace("\n", " ")
    capsys.readouterr()
    assert main(["evaluate", str(helpers.SAMPLE_SESSION), str(out)]) == 0
    for line in capsys.readouterr().out.splitlines()[:5]:
        assert line in readme, line
