"""Screw-theory identities (thesis ch 2-1-2)."""

from __future__ import annotations

import numpy as np
import pytest

from munin_cli.model import screw


def random_h(rng):
    # a general 3-D rigid transform from a random rotation vector via the exponential
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    T = np.concatenate([w, rng.normal(size=3)])
    # make it a unit twist: only |omega| = 1 is needed for a revolute screw
    H = screw.unit_twist_exp(T, rng.uniform(-3, 3))
    H[:3, 3] += rng.normal(size=3)
    return H


def test_adjoint_of_product_is_product_of_adjoints():
    rng = np.random.default_rng(1)
    for _ in range(20):
        H1, H2 = random_h(rng), random_h(rng)
        np.testing.assert_allclose(screw.adjoint(H1 @ H2), screw.adjoint(H1) @ screw.adjoint(H2), atol=1e-12)
        np.testing.assert_allclose(screw.adjoint(screw.h_inverse(H1)), np.linalg.inv(screw.adjoint(H1)), atol=1e-10)


def test_h_inverse_eq_2_7():
    rng = np.random.default_rng(2)
    for _ in range(10):
        H = random_h(rng)
        np.testing.assert_allclose(screw.h_inverse(H) @ H, np.eye(4), atol=1e-12)


def test_power_is_frame_invariant():
    rng = np.random.default_rng(3)
    for _ in range(20):
        H_n_k = random_h(rng)  # H_n^k: frame n -> frame k
        T_n = rng.normal(size=6)
        W_k = rng.normal(size=6)
        T_k = screw.twist_change_frame(H_n_k, T_n)
        # the same wrench expressed in frame n (eq 2-16 with m = n)
        W_n = screw.wrench_change_frame(H_n_k, W_k)
        assert screw.power(W_k, T_k) == pytest.approx(screw.power(W_n, T_n), rel=1e-12, abs=1e-12)


def test_exponential_of_z_rotation_twist_is_eq_2_14():
    for q in (-2.0, -0.3, 0.0, 0.7, 3.0):
        H = screw.unit_twist_exp([0, 0, 1, 0, 0, 0], q)
        expected = np.array(
            [[np.cos(q), -np.sin(q), 0, 0], [np.sin(q), np.cos(q), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
        )
        np.testing.assert_allclose(H, expected, atol=1e-15)


def test_exponential_of_rotation_about_a_point_fixes_that_point():
    point = np.array([0.1301, -0.05])
    T = screw.revolute_z_twist_at(point)  # eq 4-18 form [0 0 1 y -x 0]
    H = screw.unit_twist_exp(T, 0.9)
    moved = H @ np.array([point[0], point[1], 0.0, 1.0])
    np.testing.assert_allclose(moved[:2], point, atol=1e-15)
    # and the twist equals the adjoint-transformed joint twist of a frame at that point (eq 4-17)
    np.testing.assert_allclose(screw.twist_change_frame(screw.planar_h(0.4, *point), [0, 0, 1, 0, 0, 0]), T, atol=1e-15)


def test_exponential_matches_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(4)
    for _ in range(10):
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        v = rng.normal(size=3)
        q = rng.uniform(-2, 2)
        Xi = np.zeros((4, 4))
        Xi[:3, :3] = screw.tilde(w)
        Xi[:3, 3] = v
        np.testing.assert_allclose(screw.unit_twist_exp(np.concatenate([w, v]), q), expm(Xi * q), atol=1e-12)
    # prismatic
    Xi = np.zeros((4, 4))
    Xi[:3, 3] = [0, 1, 0]
    np.testing.assert_allclose(screw.unit_twist_exp([0, 0, 0, 0, 1, 0], 0.3), expm(Xi * 0.3), atol=1e-15)


def test_shape_errors_say_what_was_expected():
    with pytest.raises(ValueError, match=r"expected shape \(4, 4\) instead of \(3, 3\)"):
        screw.adjoint(np.eye(3))
