"""The changing rig and the clock offsets in the star equation (estimation/rig.py, stars.py).

* the sky's rate ``w_sky`` against the project's full astrometry (ERFA) 10 s apart;
* the rig columns of the fast path's Jacobian against central differences of its residuals;
* the rig's keys in the calibration vector: a state with rig terms round-trips through gtsam.Values.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from factorgraph_cal.constants import ARCSEC_RAD
from factorgraph_cal.estimation import batched as bt
from factorgraph_cal.estimation import graph as gr
from factorgraph_cal.estimation import rig as rg
from factorgraph_cal.geometry.rotations import exp_so3
from factorgraph_cal.sky import astrometry as am

from helpers import paper_problem


def test_sky_rate_matches_the_astrometry_ten_seconds_apart():
    """Fixed stars 10 s apart at 55.7° N without refraction: ``s(t + 10 s) = Exp(10 w_sky) s(t)`` to 0.01″
    (aberration's change in 10 s is below 1e-4″); with refraction to 0.2″ over the ≈ 150″ the stars move
    (refraction's change with the zenith angle: at a 40 ms clock offset that is below 0.001″)."""
    lat, lon = 55.7, 37.6
    ra = np.array([10.0, 80.0, 200.0, 300.0])
    dec = np.array([60.0, 30.0, 45.0, 70.0])
    z = np.zeros(4)
    args = (ra, dec, z, z, z, np.full(4, 2000.0))
    for pressure_hpa, tol_arcsec in ((0.0, 0.01), (None, 0.2)):
        s0 = am.observed_enu(*args, "2023-10-03T19:00:00", lat, lon, 150.0, pressure_hpa=pressure_hpa)
        s1 = am.observed_enu(*args, "2023-10-03T19:00:10", lat, lon, 150.0, pressure_hpa=pressure_hpa)
        up = s0[:, 2] > 0.3
        assert up.sum() >= 2
        pred = s0 @ exp_so3(10.0 * rg.sky_rate_enu(lat)).T
        err = np.degrees(np.arccos(np.clip(np.sum(pred * s1, axis=1), -1, 1))) * 3600
        moved = np.degrees(np.arccos(np.clip(np.sum(s0 * s1, axis=1), -1, 1))) * 3600
        assert np.all(moved[up] > 30.0)  # the test has something to see: ≥ 30″ of motion
        assert np.all(err[up] < tol_arcsec), (pressure_hpa, err)


@pytest.fixture(scope="module")
def problem():
    return paper_problem(60.0, seed=5)


def _with_rig(pb, kind="temperature"):
    rng = np.random.default_rng(3)
    u = {(int(pb.frame_numbers[n]), i): float(rng.uniform(-4, 4)) for (n, i) in pb.blocks}
    model = rg.build(kind, "K", 8.0, u, pb.n_cameras, pb.reference, [0.0] * pb.n_cameras, [None] * pb.n_cameras,
                     True, 55.7)
    return dataclasses.replace(pb, rig=model)


def test_rig_jacobian_columns_match_central_differences(problem):
    """∂e/∂[a, b, δ, a2, b2] of every star against central differences of the residuals (px): the analytic
    columns neglect only the rig rotation's own right Jacobian (|b u| ≈ 1e-5 rad: relative 1e-5)."""
    pb = _with_rig(problem)
    opts = gr.GraphOptions(True, None, None)
    fg = bt.FastStarGraph(pb, opts)
    st = fg.state_from_values(gr.initial_values(pb, opts))
    st.rig = np.array([[12.0, 0.0, 0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0],
                       [-8.0, 2e-6, -1e-6, 3e-6, 0.02, -2.0, 3e-7, -2e-7, 1e-7],
                       [15.0, -1e-6, 2e-6, -2e-6, -0.03, 0.5, -1e-7, 2e-7, -3e-7]])
    J = fg.stars.rig_jacobian(st)
    steps = [1e-2, 1e-8, 1e-8, 1e-8, 1e-4, 1e-3, 1e-9, 1e-9, 1e-9]  # ppm/K, rad/K, s, ppm/K², rad/K²
    e0 = fg.stars.evaluate(st)[0]
    ok = np.isfinite(e0).all(axis=1)
    for c, h in enumerate(steps):
        for i in range(pb.n_cameras):
            sp, sm_ = st.copy(), st.copy()
            sp.rig[i, c] += h
            sm_.rig[i, c] -= h
            num = (fg.stars.evaluate(sp)[0] - fg.stars.evaluate(sm_)[0]) / (2 * h)
            mine = fg.stars.cam == i
            scale = max(np.max(np.abs(num[mine & ok])), 1e-12)
            assert np.max(np.abs(J[mine & ok, :, c] - num[mine & ok])) <= 1e-4 * scale, (c, i)
            assert np.all(num[~mine & ok] == 0)  # a camera's terms move only its own stars


def test_time_offset_moves_stars_by_the_sky_rate(problem):
    """A 1 s clock offset moves a camera's stars by Ω_E cos δ ≈ 15″ cos δ on the sky: the residual change
    in px over F/a equals the angle the sky turned (within 1 %, the pinhole's off-axis stretch)."""
    pb = _with_rig(problem, "constant")
    opts = gr.GraphOptions(True, None, None)
    fg = bt.FastStarGraph(pb, opts)
    st = fg.state_from_values(gr.initial_values(pb, opts))
    e0 = fg.stars.evaluate(st)[0]
    st1 = st.copy()
    st1.rig[1, 4] = 1.0
    de = fg.stars.evaluate(st1)[0] - e0
    mine = fg.stars.cam == 1
    f_px = pb.prior_p[1][0] / pb.pixel_size_mm[1]
    moved_arcsec = np.linalg.norm(de[mine], axis=1) / f_px / ARCSEC_RAD
    s = fg.stars.s_enu[mine]
    w = rg.sky_rate_enu(55.7)
    expected = np.linalg.norm(np.cross(w, s), axis=1) / ARCSEC_RAD
    ok = np.isfinite(moved_arcsec) & (np.linalg.norm(e0[mine], axis=1) < 50.0)  # the wrong ids (0.5 %) are far off
    assert ok.mean() > 0.98
    assert np.all(np.abs(moved_arcsec[ok] / expected[ok] - 1) < 0.03), np.max(np.abs(moved_arcsec[ok] / expected[ok] - 1))
    assert np.all(np.abs(de[~mine]) == 0)


def test_rig_state_round_trips_through_values(problem):
    pb = _with_rig(problem)
    opts = gr.GraphOptions(True, None, None)
    fg = bt.FastStarGraph(pb, opts)
    st = fg.state_from_values(gr.initial_values(pb, opts))
    st.rig[2] = [5.0, 1e-6, 2e-6, 3e-6, 0.01, 0.0, 0.0, 0.0, 0.0]  # the temperature model: no curvature
    back = fg.state_from_values(fg.values_from_state(st))
    assert np.allclose(back.rig[2], st.rig[2], rtol=0, atol=1e-15)
    assert back.rig[pb.reference, 1:].tolist() == [0.0] * 8  # the reference camera's b and δ are held at 0
    names = [k for k in gr.camera_keys(pb, opts) if k[1] == "rig"]
    assert [i for i, _, _ in names] == [0, 1, 2]
    assert fg.layout.dims[-1] == 5 and fg.layout.Mc == 3 * 2 + 5 * 3 + 1 + 5 + 5
    timed = dataclasses.replace(problem, rig=rg.build("time", "h", "2023-10-03T19:00:00Z", dict(pb.rig.u),
                                                      pb.n_cameras, pb.reference, [0.0] * 3, [None] * 3, True, 55.7))
    lay = bt.FastStarGraph(timed, opts).layout
    assert lay.dims[-1] == 9 and lay.Mc == 3 * 2 + 5 * 3 + 2 + 9 + 9  # a, a2 for the reference; b, b2, δ else
