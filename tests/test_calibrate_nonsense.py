"""Camera-side nonsense (issue 30 item 7) on a short simulated paper night (2-minute positions, ≈ 1900
stars): star ids shuffled within each (frame, camera) and random centroids fit with hundreds of px of
residual and an estimated noise to match — the verdict's noise-level test (adequacy.noise_level_test)
makes them "inadequate" with the cause named and a warning, never a silent "converged"; and cameras with
no detection at all are exit 2 (or marked not estimated with --allow-unestimated), as one with 3 stars."""

import csv
import json
import random
import warnings

import pytest
from test_calibrate import session_of, short_paper

from factorgraph_cal.cli.main import main
from factorgraph_cal.errors import CalibrationError, CalibrationWarning
from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.io.session import read_session


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    return session_of(tmp_path_factory.mktemp("nonsense"), short_paper(), 3)


def _edit_detections(session, out, edit):
    """A copy of the session's directory with detections.csv's rows passed through ``edit(header, rows)``."""
    import shutil

    shutil.copytree(session.path, out)
    with open(out / "detections.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    body = edit(rows[0], rows[1:])
    with open(out / "detections.csv", "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, lineterminator="\n").writerows([rows[0]] + body)
    return out


def _shuffle_ids(h, body):
    rng = random.Random(1)
    f, c, s = h.index("frame"), h.index("camera"), h.index("star_id")
    groups = {}
    for r in body:
        groups.setdefault((r[f], r[c]), []).append(r)
    for g in groups.values():
        ids = [r[s] for r in g]
        rng.shuffle(ids)
        for r, i in zip(g, ids):
            r[s] = i
    return body


def _random_centroids(h, body):
    rng = random.Random(2)
    x, y = h.index("x_px"), h.index("y_px")
    for r in body:
        r[x], r[y] = repr(rng.uniform(0, 2047)), repr(rng.uniform(0, 2047))
    return body


@pytest.mark.parametrize("edit", [_shuffle_ids, _random_centroids], ids=["ids shuffled", "random centroids"])
def test_nonsense_stars_are_an_inadequate_verdict_naming_the_cause(night, tmp_path, edit):
    """The fit "converges" on them (residuals of hundreds of px; sigma0 in the thousands against the stated
    0.1 px), but the noise-level test fails at p < 1e-1000 and the verdict says why, with a warning — or the
    robust loss rejects so many stars that a camera is undetermined, a CalibrationError naming the
    identifications; never a silent "converged"."""
    s = read_session(_edit_detections(night, tmp_path / "s", edit))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            c = cal.calibrate(s, cal.Options(rig="constant"))
        except CalibrationError as exc:  # loud as well: the robust loss left a camera undetermined
            assert "identifications" in str(exc)
            return
    assert any(isinstance(w.message, CalibrationWarning) and str(w.message).startswith(
        "the calibration is inadequate — noise level: sigma0 = ") for w in caught), [str(w.message) for w in caught]
    assert c.sigma0 > 100 and c.residual_rms_after_px > 10
    ad = c.adequacy
    assert ad["verdict"] == "inadequate"
    test = next(t for t in ad["tests"] if t["name"] == "noise_level")
    assert test["log10_p_value"] < -1000 and test["pattern"] == "misidentified stars or wrong centroids"
    assert "misidentified stars or wrong centroids" in ad["advice"]


def test_the_true_night_passes_the_noise_level_test(night):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = cal.calibrate(night, cal.Options())
    test = next(t for t in c.adequacy["tests"] if t["name"] == "noise_level")
    assert c.sigma0 < 3 and test["p_value"] > 0.99  # sigma0 ≈ 1.4 against ≤ 10


def test_cameras_without_any_detection_are_exit_2_or_marked(night, tmp_path, capsys):
    """cam2 and cam3 with no row in detections.csv vanished from results.json and camchain.yaml (exit 0); now
    exit 2 naming them, and with --allow-unestimated they are written marked "estimated": false with their
    priors, 0 stars."""
    d = _edit_detections(night, tmp_path / "s", lambda h, body: [r for r in body if r[h.index("camera")] == "cam1"])
    with pytest.raises(CalibrationError, match=r"cameras cam2, cam3 have no usable identified detection .*"
                                               r"--allow-unestimated"):
        cal.calibrate(read_session(d), cal.Options())
    assert main(["calibrate", str(d), "-o", str(tmp_path / "c"), "--no-report", "--quiet"]) == 2
    assert "fgcal: error: cameras cam2, cam3 have no usable identified detection" in capsys.readouterr().err
    assert main(["calibrate", str(d), "-o", str(tmp_path / "c"), "--no-report", "--quiet", "--allow-unestimated"]) == 0
    res = json.loads((tmp_path / "c" / "results.json").read_text(encoding="utf-8"))
    cams = {c["id"]: c for c in res["cameras"]}
    assert list(cams) == ["cam1", "cam2", "cam3"] and cams["cam1"]["estimated"]
    for cid in ("cam2", "cam3"):
        assert cams[cid]["estimated"] is False and cams[cid]["n_stars"] == 0 and cams[cid]["ypr_sigma_arcsec"] is None
        prior = night.camera(cid)
        assert cams[cid]["focal_length_mm"] == prior.focal_length_mm
    camchain = (tmp_path / "c" / "camchain.yaml").read_text(encoding="utf-8")
    assert camchain.count("camera_model") == 3


def test_a_prior_conflict_counts_its_sigmas_in_few_digits():
    """A prior sigma of 1e-300 (a focal length held "exactly") made the prior-conflict warning print a
    300-digit σ count: 3 significant digits beyond 10 000σ, one decimal below."""
    import dataclasses

    import numpy as np
    from helpers import paper_problem

    from factorgraph_cal.estimation import checks

    pb = paper_problem(60.0)
    sig = pb.prior_p_sigma.copy()
    sig[1, 0] = 1e-300
    pb = dataclasses.replace(pb, prior_p_sigma=sig)
    p = pb.prior_p.copy()
    p[1, 0] += 0.01  # 0.01 mm from the prior: 1e298 σ
    msgs = checks.prior_conflicts(pb, list(pb.nominal_R_vf_cam), list(p), [True] * pb.n_cameras, True)
    assert len(msgs) == 1 and "is 1e+298σ from its prior" in msgs[0] and len(msgs[0]) < 200, msgs
    assert checks.sigmas(7.26) == "7.3" and checks.sigmas(123456.0) == "1.23e+05"
