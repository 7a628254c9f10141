"""The one outer loop of the estimator (calibrate.fit, issue 17): both solver paths behind it, and the
warning of a loop that stops at its limit unconverged."""

import warnings

import numpy as np
import pytest

import helpers

from factorgraph_cal.estimation import calibrate as cal
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.simulation import simulate as sim

ARCSEC = np.pi / (180 * 3600)


@pytest.fixture(scope="module")
def problem():
    return helpers.paper_problem()


def _fresh(problem):
    return problem  # fit() leaves its problem as it was (test_fit_leaves_its_problem_unchanged)


@pytest.mark.parametrize("fast", [True, False])
def test_fit_leaves_its_problem_unchanged(problem, fast):
    """The problem is input only: the IRLS weights and rescaled sigmas live in the Fit (Fit.weights,
    Fit.sigma_px), the blocks keep the session's values (the same arrays, the same numbers)."""
    before = {k: (b.weight, b.weight.copy(), b.sigma_px, b.sigma_px.copy()) for k, b in problem.blocks.items()}
    f = cal.fit(problem, gr.GraphOptions(True, ARCSEC, None), fast=fast)
    for k, b in problem.blocks.items():
        w, w0, s, s0 = before[k]
        assert b.weight is w and b.sigma_px is s and np.array_equal(w, w0) and np.array_equal(s, s0)
    assert any(np.any(w < 1) for w in f.weights.values())  # the paper problem's wrong ids are down-weighted
    scale = {float(np.median(f.sigma_px[k] / b.sigma_px)) for k, b in problem.blocks.items()}
    assert len(scale) == 1 and scale.pop() == pytest.approx(f.scale, rel=1e-12)  # one noise scale for all stars


@pytest.mark.parametrize("fast", [True, False])
def test_a_loop_stopped_at_its_limit_warns_and_says_what_moved(problem, fast):
    opts = gr.GraphOptions(True, ARCSEC, None)
    with pytest.warns(cal.CalibrationWarning) as caught:
        f = cal.fit(_fresh(problem), opts, max_outer=2, fast=fast, label="test session")
    text = str(caught[0].message)
    assert ("test session: the outer loop stopped after 2 rounds, at its limit of 2 rounds per noise phase, before "
            "it settled") in text  # the rounds run and the limit (issue 29: it named 15 after 25 rounds)
    assert "image motion σ_c" in text and "noise scale" in text and '"converged": false' in text
    assert f.converged is False and f.outer_iterations == 2


def test_a_settled_loop_is_converged_and_silent(problem):
    with warnings.catch_warnings():
        warnings.simplefilter("error", cal.CalibrationWarning)
        f = cal.fit(_fresh(problem), gr.GraphOptions(True, ARCSEC, None))
    assert f.converged is True and f.outer_iterations < 15


def test_results_json_records_whether_the_loop_converged(problem):
    """results.json's "converged": true for a settled calibration, false (and said in the summary) when
    the outer loop hit its limit."""
    from factorgraph_cal.io.results import results_dict, summary_text

    s = sim.simulate(_short_paper(), seed=5).session
    for max_outer, expected in ((15, True), (1, False)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = results_dict(cal.calibrate(s, cal.Options(max_outer=max_outer)))
        assert res["converged"] is expected
        assert ("NOT CONVERGED" in summary_text(res)) is (not expected)


def _short_paper():
    cfg = sim.load_config("paper")
    for p in cfg["position"]:
        p["duration_s"] = 36.0
    return cfg
