"""Kinematics of the Munin: reference values, independent cross-checks and properties."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from munin_cli.model import kinematics as kin
from munin_cli.model.params import load_device

DEVICE_FILE = Path(__file__).resolve().parents[1] / "data" / "devices" / "munin.toml"


@pytest.fixture(scope="module")
def device():
    return load_device(DEVICE_FILE)


@pytest.fixture(scope="module")
def geom(device):
    return device.geometry


def grid(n_theta=7, n_xy=7):
    th = np.linspace(-0.8, 0.8, n_theta)
    xy = np.linspace(-0.06, 0.06, n_xy)
    return [np.array([t, x, y]) for t in th for x in xy for y in xy]


def test_reference_angles_at_centre(geom):
    # device-munin.md: at p = 0, q = (126.25, 48.16, 53.75, 131.84) degrees
    q_deg = np.degrees(kin.ik(geom, [0.0, 0.0, 0.0]))
    np.testing.assert_allclose(q_deg, [126.25, 48.16, 53.75, 131.84], atol=0.006)


def test_fk_of_ik_is_identity_on_grid(geom):
    worst = 0.0
    for p in grid():
        back = kin.fk(geom, kin.ik(geom, p))
        worst = max(worst, float(np.max(np.abs(back - p))))
    print(f"max |FK(IK(p)) - p| over the grid: {worst:.2e}")
    assert worst < 1e-10


def test_all_joint_angles_close_each_leg(geom):
    # sum of the relative joint angles of each leg is the handle angle (mod 2 pi), and the
    # chain base -> E -> D computed from them lands on the distal joint
    for p in grid(5, 5):
        q_all = kin.ik_all(geom, p)
        DA, DB = kin.distal_points(geom, p)
        for i, leg in enumerate(geom.legs):
            s = q_all[i].sum()
            assert abs(math.remainder(s - p[0], 2 * math.pi)) < 1e-12
            a1 = q_all[i, 0]
            a2 = a1 + q_all[i, 1]
            D = np.array(leg.base) + leg.L1 * np.array([math.cos(a1), math.sin(a1)]) + leg.L2 * np.array([math.cos(a2), math.sin(a2)])
            np.testing.assert_allclose(D, DA if i < 2 else DB, atol=1e-13)


def _fd_jacobian(geom, p, h=1e-6):
    J = np.zeros((4, 3))
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        qp, qm = kin.ik(geom, p + dp), kin.ik(geom, p - dp)
        J[:, k] = np.array([math.remainder(a - b, 2 * math.pi) for a, b in zip(qp, qm)]) / (2 * h)
    return J


def test_inverse_jacobian_matches_finite_difference_of_ik(geom):
    worst = 0.0
    for p in grid():
        Jinv = kin.inverse_jacobian(geom, p)
        Jfd = _fd_jacobian(geom, p)
        rel = np.linalg.norm(Jinv - Jfd) / np.linalg.norm(Jfd)
        worst = max(worst, rel)
        J = kin.forward_jacobian(geom, p, Jinv)
        np.testing.assert_allclose(J @ Jinv, np.eye(3), atol=1e-12)
    print(f"max relative |Jinv - FD(IK)|: {worst:.2e}")
    assert worst < 1e-6


def test_planar_rows_equal_literal_6d_screw_construction(geom):
    for p in grid(3, 5):
        np.testing.assert_allclose(kin.inverse_jacobian(geom, p), kin.inverse_jacobian_screw6(geom, p), rtol=1e-12, atol=1e-12)


def test_leg_jacobian_and_leg_inverse_jacobian_are_inverses(geom):
    for p in grid(3, 3):
        for r in range(4):
            Jr = kin.leg_jacobian(geom, p, r)
            Jr_inv = kin.leg_inverse_jacobian(geom, p, r)
            np.testing.assert_allclose(Jr @ Jr_inv, np.eye(3), atol=1e-10)


def test_leg_inverse_jacobian_matches_finite_difference(geom):
    p = np.array([0.3, 0.02, -0.03])
    h = 1e-6
    for r in range(4):
        fd = np.zeros((3, 3))
        for k in range(3):
            dp = np.zeros(3)
            dp[k] = h
            a, b = kin.ik_all(geom, p + dp)[r], kin.ik_all(geom, p - dp)[r]
            fd[:, k] = [math.remainder(x - y, 2 * math.pi) / (2 * h) for x, y in zip(a, b)]
        np.testing.assert_allclose(kin.leg_inverse_jacobian(geom, p, r), fd, rtol=1e-6, atol=1e-7)


def test_mirror_symmetry_of_the_layout(geom):
    # legs 3, 4 mirror legs 1, 2 (x -> -x): the pose (theta, x, y) mirrors to (-theta, -x, y)
    # and the actuated angles map q3 = pi - q1, q4 = pi - q2
    for p in grid(3, 3):
        q = kin.ik(geom, p)
        qm = kin.ik(geom, [-p[0], -p[1], p[2]])
        assert abs(math.remainder(qm[2] - (math.pi - q[0]), 2 * math.pi)) < 1e-12
        assert abs(math.remainder(qm[3] - (math.pi - q[1]), 2 * math.pi)) < 1e-12


def test_min_norm_joint_torques(geom):
    p = np.array([-0.4, 0.03, 0.01])
    Jinv = kin.inverse_jacobian(geom, p)
    J = kin.forward_jacobian(geom, p, Jinv)
    W = np.array([0.01, 1.5, -2.0])
    tau = kin.joint_torques_from_wrench(J, W)
    np.testing.assert_allclose(kin.wrench_from_joint_torques(Jinv, tau), W, atol=1e-12)
    # independent: scipy's least-squares minimum-norm solution of Jinv^T tau = W
    from scipy.linalg import lstsq

    tau_ref = lstsq(Jinv.T, W)[0]
    np.testing.assert_allclose(tau, tau_ref, rtol=1e-10, atol=1e-12)
    # adding an internal (null-space) torque changes nothing at the handle
    null = np.linalg.svd(Jinv.T)[2][-1]
    np.testing.assert_allclose(kin.wrench_from_joint_torques(Jinv, tau + 0.1 * null), W, atol=1e-12)
    assert np.linalg.norm(tau + 0.1 * null) > np.linalg.norm(tau)


def test_fk_raises_typed_error_not_nan(geom):
    with pytest.raises(kin.AssemblyError):
        kin.fk(geom, [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(kin.AssemblyError):
        kin.fk(geom, [float("nan"), 0.0, 0.0, 0.0])
    # each five-bar closes but the two distal joints are not a handle length apart
    q = kin.ik(geom, [0.0, 0.0, 0.0])
    q_bad = q + np.array([0.0, 0.0, 0.05, 0.05])
    with pytest.raises(kin.AssemblyError):
        kin.fk(geom, q_bad)


def test_ik_out_of_reach_raises(geom):
    with pytest.raises(kin.AssemblyError):
        kin.ik(geom, [0.0, 0.0, 0.5])


def test_one_count_resolution_matches_device_notes(device, geom):
    # device-munin.md: one encoder count moves (x, y) by about 32 um and theta by 1.3-2.9 mrad
    counts_per_rad = device.sensing.counts_per_joint_rev(device.actuation.gear_ratio) / (2 * math.pi)
    step = 1.0 / counts_per_rad
    J = kin.forward_jacobian(geom, [0.0, 0.0, 0.0])
    dxy = [np.hypot(*(J[1:, k] * step)) for k in range(4)]
    dth = [abs(J[0, k] * step) for k in range(4)]
    print(f"one count: |dxy| = {np.round(np.array(dxy) * 1e6, 1)} um, |dtheta| = {np.round(np.array(dth) * 1e3, 2)} mrad")
    assert 20e-6 < max(dxy) < 45e-6
    assert 1.0e-3 < max(dth) < 3.5e-3
