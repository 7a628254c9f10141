"""Rotations: the spec's Euler convention, Exp/Log and quaternions against GTSAM, Wahba."""

from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from factorgraph_cal.geometry import rotations as rot

angles_deg = st.floats(-179.9, 179.9)
pitch_deg = st.floats(-89.9, 89.9)
vec3 = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3)


def random_rotation(rng):
    q = rng.normal(size=4)
    return rot.matrix_from_quaternion_wxyz(q / np.linalg.norm(q))


def test_ypr_convention_matches_the_spec_matrices():
    """session-format.md: R = Rz(-psi) · Rx(theta) · Ry(gamma), matrices typed out from the spec."""
    psi, theta, gamma = np.radians([30.0, 10.0, -20.0])

    def Rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def Rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def Ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    expected = Rz(-psi) @ Rx(theta) @ Ry(gamma)
    np.testing.assert_allclose(rot.matrix_from_ypr_deg([30.0, 10.0, -20.0]), expected, atol=1e-15)
    # heading is clockwise: psi = 90° turns the body's y axis (forward, North at 0) to East
    R = rot.matrix_from_ypr_deg([90.0, 0.0, 0.0])
    np.testing.assert_allclose(R @ [0, 1, 0], [1, 0, 0], atol=1e-15)


@settings(max_examples=300)
@given(psi=angles_deg, theta=pitch_deg, gamma=angles_deg)
def test_euler_matrix_round_trip(psi, theta, gamma):
    R = rot.matrix_from_ypr_deg([psi, theta, gamma])
    assert rot.orthonormality_error(R) < 1e-15 * 10
    back = rot.ypr_deg_from_matrix(R)
    np.testing.assert_allclose(back, [psi, theta, gamma], atol=1e-9)  # deg; 1e-9° ≈ 4e-6″
    np.testing.assert_allclose(rot.matrix_from_ypr_deg(back), R, atol=1e-14)


def test_exp_log_quaternion_against_gtsam():
    rng = np.random.default_rng(7)
    for _ in range(500):
        w = rng.normal(size=3)
        w *= rng.uniform(0, np.pi - 1e-6) / np.linalg.norm(w)
        R = rot.exp_so3(w)
        np.testing.assert_allclose(R, gtsam.Rot3.Expmap(w).matrix(), atol=1e-14)
        np.testing.assert_allclose(rot.log_so3(R), gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=1e-9)
        q = gtsam.Rot3(R).toQuaternion()
        g = np.array([q.w(), q.x(), q.y(), q.z()])
        np.testing.assert_allclose(rot.quaternion_wxyz_from_matrix(R), g * np.sign(g[0]), atol=1e-12)
        np.testing.assert_allclose(rot.matrix_from_quaternion_wxyz(g), R, atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-6, 1e-3, 1.0, np.pi - 1e-9, np.pi])
def test_log_exp_edge_angles(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = rot.exp_so3(axis * angle)
    w = rot.log_so3(R)
    # at exactly π the axis sign is ambiguous: compare the rotations
    np.testing.assert_allclose(rot.exp_so3(w), R, atol=1e-14)
    assert rot.angle_rad(R) == pytest.approx(angle, abs=1e-12)


def test_stacks_are_vectorized():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(50, 3))
    R = rot.exp_so3(w)
    assert R.shape == (50, 3, 3)
    np.testing.assert_allclose(R[17], rot.exp_so3(w[17]), atol=0)
    q = rot.quaternion_wxyz_from_matrix(R)
    np.testing.assert_allclose(rot.matrix_from_quaternion_wxyz(q), R, atol=1e-14)


@settings(max_examples=200)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 40))
def test_wahba_exact_data_recovers_rotation(seed, n):
    rng = np.random.default_rng(seed)
    R_a_b = random_rotation(rng)
    e_b = rng.normal(size=(n, 3))
    e_b /= np.linalg.norm(e_b, axis=1, keepdims=True)
    e_a = e_b @ R_a_b.T
    est = rot.solve_wahba(e_b, e_a, weights=rng.uniform(0.1, 2.0, n))
    assert rot.angle_rad(est.T @ R_a_b) < 1e-12


def _davenport_q(e_b, e_a, w):
    """Davenport's q-method, an independent solution of Wahba's problem."""
    B = (e_a * w[:, None]).T @ e_b
    S = B + B.T
    z = np.array([B[1, 2] - B[2, 1], B[2, 0] - B[0, 2], B[0, 1] - B[1, 0]])
    K = np.zeros((4, 4))
    K[0, 0] = np.trace(B)
    K[0, 1:] = z
    K[1:, 0] = z
    K[1:, 1:] = S - np.trace(B) * np.eye(3)
    vals, vecs = np.linalg.eigh(K)
    q = vecs[:, np.argmax(vals)]  # [q4, q1, q2, q3] in Shuster's convention
    # Shuster: A(q) = (q4² − |v|²) I + 2 v vᵀ − 2 q4 [v×], the transpose of Hamilton's matrix of [q4, v]
    return rot.matrix_from_quaternion_wxyz(q).T


def test_weighted_wahba_with_noise_matches_davenport():
    rng = np.random.default_rng(11)
    for _ in range(50):
        R_a_b = random_rotation(rng)
        n = 12
        e_b = rng.normal(size=(n, 3))
        e_b /= np.linalg.norm(e_b, axis=1, keepdims=True)
        e_a = e_b @ R_a_b.T + rng.normal(scale=1e-3, size=(n, 3))
        e_a /= np.linalg.norm(e_a, axis=1, keepdims=True)
        w = rng.uniform(0.2, 3.0, n)
        svd = rot.solve_wahba(e_b, e_a, w)
        dav = _davenport_q(e_b, e_a, w)
        assert rot.angle_rad(dav.T @ svd) < 1e-10


def test_wahba_rejects_degenerate_input():
    with pytest.raises(ValueError, match="parallel"):
        rot.solve_wahba(np.array([[0, 0, 1.0], [0, 0, 1.0]]), np.array([[0, 0, 1.0], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="at least 2"):
        rot.solve_wahba(np.array([[0, 0, 1.0]]), np.array([[0, 0, 1.0]]))


def test_nearest_rotation_of_a_perturbed_matrix():
    rng = np.random.default_rng(5)
    R = random_rotation(rng)
    M = R + 1e-7 * rng.normal(size=(3, 3))
    P = rot.nearest_rotation(M)
    assert rot.orthonormality_error(P) < 1e-15 * 10 and np.linalg.det(P) > 0
    assert rot.angle_rad(P.T @ R) < 1e-6


def _narrow_field(rng, n, radius_rad):
    """n unit vectors within ``radius_rad`` of +z (one star camera's field)."""
    r = radius_rad * np.sqrt(rng.uniform(size=n))
    phi = rng.uniform(0, 2 * np.pi, n)
    e = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.ones(n)])
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def test_robust_wahba_survives_a_misidentified_star_in_one_narrow_field():
    """12 stars within 4.5° (one paper camera) and one of them given a star 10–60° away, 200 cases: the
    outlier can take over the roll about the boresight of a least-squares start (it did in ≈ 1 % of
    these cases with the plain gated iteration); the least-median start must find the rotation every
    time.  Noise 10 µrad per star; 11 inliers over 4.5° give a roll to ≈ 1e-4 rad: tolerance 1e-3 rad
    (3.4′), far below the degrees of a wrong start."""
    for seed in range(200):
        rng = np.random.default_rng(seed)
        R_a_b = random_rotation(rng)
        e_b = _narrow_field(rng, 12, np.radians(4.5))
        e_a = e_b @ R_a_b.T + rng.normal(scale=1e-5, size=(12, 3))
        axis = rng.normal(size=3)
        e_a[3] = rot.exp_so3(np.radians(rng.uniform(10, 60)) * axis / np.linalg.norm(axis)) @ e_a[3]
        e_a /= np.linalg.norm(e_a, axis=1, keepdims=True)
        R, keep = rot.solve_wahba_robust(e_b, e_a)
        assert rot.angle_rad(R.T @ R_a_b) < 1e-3, seed
        assert not keep[3] and keep.sum() == 11, seed


def test_robust_wahba_on_the_frame_that_broke_the_gated_iteration():
    """tests/data/wahba_frame84_cam1.npz: frame 84 of data/sample-session, cam1's 12 stars through the
    factory intrinsics (e_vf) and their catalog directions (s_enu), one of them misidentified (truth.toml
    lists HIP 111797), 28.9° from where the star is.  The gated least-squares iteration converged to a
    rotation 120° off with all 12 kept; the frame's stars were then all rejected as gross outliers and its
    attitude left unconstrained.  The answer must fit the 11 others to the factory-intrinsics level
    (≤ 0.01°, i.e. 36″: the intrinsics and image motion, not an outlier)."""
    d = np.load(Path(__file__).parent / "data" / "wahba_frame84_cam1.npz")
    R, keep = rot.solve_wahba_robust(d["e_vf"], d["s_enu"])
    angle = np.degrees(np.arccos(np.clip(np.sum((d["e_vf"] @ R.T) * d["s_enu"], axis=1), -1, 1)))
    assert keep.sum() == 11 and angle[keep].max() < 0.01 and angle[~keep].min() > 20


def test_robust_wahba_with_forty_percent_outliers():
    """40 % of the pairs random (below the least median's breakdown point of 50 %); noise 1e-5 rad."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        R_a_b = random_rotation(rng)
        e_b = _narrow_field(rng, 30, np.radians(10.0))
        e_a = e_b @ R_a_b.T + rng.normal(scale=1e-5, size=(30, 3))
        bad = rng.choice(30, 12, replace=False)
        e_a[bad] = rng.normal(size=(12, 3))
        e_a /= np.linalg.norm(e_a, axis=1, keepdims=True)
        R, keep = rot.solve_wahba_robust(e_b, e_a)
        assert rot.angle_rad(R.T @ R_a_b) < 5e-5  # 18 inliers over 10°: ≈ 1e-5 rad roll
        assert not keep[bad].any()


def test_wahba_robust_groups_equals_one_group_at_a_time():
    """The batched gated Wahba (initial values of every frame at once) gives the rotations of
    solve_wahba_robust per group, including groups with a gross outlier and groups half outliers
    (those take the least-median fallback).  Tolerance 1e-12 rad: the same arithmetic summed in another
    order (a start's error is arc-seconds, 5e-6 rad)."""
    rng = np.random.default_rng(3)
    e_b, e_a, start = [], [], [0]
    for g in range(300):
        n = int(rng.integers(3, 40))
        R = rot.exp_so3(rng.normal(size=3))
        b = rng.normal(size=(n, 3)) * 0.1 + np.array([0.0, 0.0, 1.0])
        b /= np.linalg.norm(b, axis=1)[:, None]
        a = b @ R.T + rng.normal(scale=1e-5, size=(n, 3))
        if g % 3 == 0:
            a[0] = rng.normal(size=3)  # one misidentified star
        if g % 20 == 0:
            a[:n // 2 + 1] = rng.normal(size=(n // 2 + 1, 3))  # more than half: the fallback's case
        a /= np.linalg.norm(a, axis=1)[:, None]
        e_b.append(b), e_a.append(a), start.append(start[-1] + n)
    one = np.array([rot.solve_wahba_robust(b, a)[0] for b, a in zip(e_b, e_a)])
    batch = rot.solve_wahba_robust_groups(np.concatenate(e_b), np.concatenate(e_a), start[:-1])
    angle = [np.linalg.norm(rot.log_so3(x.T @ y)) for x, y in zip(one, batch)]
    assert max(angle) < 1e-12
