"""estimation/chain_covariance.py: the band of the covariance of a chain of frames with a dense border,
and tr(P H_g) for a part of the graph, against the dense inverse of the same information matrix (GTSAM's
dense Hessian), and the refusal of a system that is not a chain."""

import gtsam
import numpy as np
import pytest

from factorgraph_cal.estimation import chain_covariance as cc

A = gtsam.symbol_shorthand.A
Z = gtsam.symbol_shorthand.Z
M = gtsam.symbol_shorthand.M
UNIT = gtsam.noiseModel.Unit.Create


def _graph(N=12, nz=5, seed=4, skip=False):
    """Random factors: a prior per frame, frame–frame links between neighbours (and one across two frames
    when ``skip``), frame–border and border factors; returns the graph, its (key, dim) and the frames."""
    rng = np.random.default_rng(seed)
    g = gtsam.GaussianFactorGraph()
    for n in range(N):
        g.add(A(n), rng.normal(size=(3, 3)) + 3 * np.eye(3), rng.normal(size=3), UNIT(3))
        g.add(A(n), rng.normal(size=(3, 3)), Z(0), rng.normal(size=(3, nz)), rng.normal(size=3), UNIT(3))
    for n in range(N - 1):
        g.add(A(n), rng.normal(size=(3, 3)), A(n + 1), rng.normal(size=(3, 3)), M(0), rng.normal(size=(3, 3)),
              rng.normal(size=3), UNIT(3))
    if skip:
        g.add(A(0), np.eye(3), A(2), np.eye(3), np.zeros(3), UNIT(3))
    g.add(Z(0), 2 * np.eye(nz), np.zeros(nz), UNIT(nz))
    g.add(M(0), 2 * np.eye(3), np.zeros(3), UNIT(3))
    frames = [A(n) for n in range(N)]
    return g, [(k, 3) for k in frames] + [(Z(0), nz), (M(0), 3)], frames


def _dense(g, dims):
    order = gtsam.Ordering()
    for k, _ in dims:
        order.push_back(k)
    H, _ = g.hessian(order)
    P = np.linalg.inv(H)
    at = dict(zip([k for k, _ in dims], np.cumsum([0] + [d for _, d in dims])[:-1]))
    return lambda keys: P[np.ix_(*(2 * [np.concatenate([np.arange(at[k], at[k] + dict(dims)[k]) for k in keys])]))]


def test_the_band_equals_the_dense_inverse():
    """Every block a factor can ask for (a frame, two neighbours, a frame with the border, the border)
    equals the dense inverse's to 1e-12 relative: the recursion is exact algebra, only rounding differs."""
    g, dims, frames = _graph()
    ch = cc.chain_covariance(g, dims, frames)
    ref = _dense(g, dims)
    for keys in ([A(0)], [A(5), A(6)], [A(6), A(5), M(0)], [A(11), Z(0), M(0)], [Z(0), M(0)], [A(3), A(4), Z(0)]):
        P, Pr = ch.joint(keys), ref(keys)
        assert np.max(np.abs(P - Pr)) <= 1e-12 * np.max(np.abs(Pr)), keys


def test_a_factor_across_two_frames_is_not_a_chain():
    g, dims, frames = _graph(skip=True)
    assert cc.chain_covariance(g, dims, frames) is None


def test_frames_that_are_not_neighbours_have_no_block():
    g, dims, frames = _graph()
    with pytest.raises(KeyError, match="neighbouring"):
        cc.chain_covariance(g, dims, frames).joint([A(0), A(2)])


def test_trace_with_a_part_of_the_graph_equals_the_dense_product():
    """tr(P H_g) — Förstner's absorbed part of a family's redundancy — for the frame–frame factors alone
    (and for the whole graph, where it is the number of unknowns), against P and H_g dense: 1e-12 relative."""
    g, dims, frames = _graph()
    ch = cc.chain_covariance(g, dims, frames)
    part = gtsam.GaussianFactorGraph()
    for j in range(g.size()):
        if len(g.at(j).keys()) == 3:  # the A(n), A(n+1), M(0) factors
            part.push_back(g.at(j))
    order = gtsam.Ordering()
    for k, _ in dims:
        order.push_back(k)
    H, _ = g.hessian(order)
    P = np.linalg.inv(H)
    Hp, _ = _dense_part(part, dims)
    ref = float(np.sum(P * Hp))
    assert abs(cc.trace_with(ch, part) - ref) <= 1e-12 * abs(ref)
    assert cc.trace_with(ch, g) == pytest.approx(sum(d for _, d in dims), rel=1e-12)


def _dense_part(part, dims):
    """H of ``part`` over all of ``dims`` (GTSAM's hessian drops the keys a graph does not hold)."""
    keys = [k for k, _ in dims]
    at = dict(zip(keys, np.cumsum([0] + [d for _, d in dims])[:-1]))
    n = sum(d for _, d in dims)
    H = np.zeros((n, n))
    for j in range(part.size()):
        f = part.at(j)
        A, _ = f.jacobian()
        cols = np.concatenate([np.arange(at[k], at[k] + dict(dims)[k]) for k in f.keys()])
        H[np.ix_(cols, cols)] += A.T @ A
    return H, None
