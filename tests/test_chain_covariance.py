"""estimation/chain_covariance.py: the band of the covariance of a chain of frames with a dense border,
against the dense inverse of the same information matrix (both ways to the blocks: GTSAM's dense Hessian
and the factor-by-factor sum), and the refusal of a system that is not a chain."""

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


@pytest.mark.parametrize("dense_blocks", [True, False])
def test_the_band_equals_the_dense_inverse(monkeypatch, dense_blocks):
    """Every block a factor can ask for (a frame, two neighbours, a frame with the border, the border)
    equals the dense inverse's to 1e-12 relative: the recursion is exact algebra, only rounding differs."""
    if not dense_blocks:
        monkeypatch.setattr(cc, "DENSE_HESSIAN_MAX_DIM", 0)
    g, dims, frames = _graph()
    ch = cc.chain_covariance(g, dims, frames)
    ref = _dense(g, dims)
    for keys in ([A(0)], [A(5), A(6)], [A(6), A(5), M(0)], [A(11), Z(0), M(0)], [Z(0), M(0)], [A(3), A(4), Z(0)]):
        P, Pr = ch.joint(keys), ref(keys)
        assert np.max(np.abs(P - Pr)) <= 1e-12 * np.max(np.abs(Pr)), keys


@pytest.mark.parametrize("dense_blocks", [True, False])
def test_a_factor_across_two_frames_is_not_a_chain(monkeypatch, dense_blocks):
    if not dense_blocks:
        monkeypatch.setattr(cc, "DENSE_HESSIAN_MAX_DIM", 0)
    g, dims, frames = _graph(skip=True)
    assert cc.chain_covariance(g, dims, frames) is None


def test_frames_that_are_not_neighbours_have_no_block():
    g, dims, frames = _graph()
    with pytest.raises(KeyError, match="neighbouring"):
        cc.chain_covariance(g, dims, frames).joint([A(0), A(2)])
