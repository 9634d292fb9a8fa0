"""Dynamics of the Munin: mass matrix and Coriolis wrench checked three ways."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from munin_cli.model import kinematics as kin
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.params import load_device

DEVICE_FILE = Path(__file__).resolve().parents[1] / "data" / "devices" / "munin.toml"


@pytest.fixture(scope="module")
def device():
    return load_device(DEVICE_FILE)


@pytest.fixture(scope="module")
def model(device):
    return MuninModel(device)


def grid(n_theta=5, n_xy=5):
    th = np.linspace(-0.8, 0.8, n_theta)
    xy = np.linspace(-0.06, 0.06, n_xy)
    return [np.array([t, x, y]) for t in th for x in xy for y in xy]


# --------------------------------------------------- independent kinetic-energy computation
def body_coordinates(device, p):
    """Positions and angles of every body at pose p, from the IK alone (no Jacobians).
    Returns a list of (mass, Izz, x, y, angle)."""
    g, it, act = device.geometry, device.inertia, device.actuation
    out = []
    for i, lk in enumerate(kin.ik_legs(g, p)):
        leg = g.legs[i]
        bx, by = leg.base
        eq = (math.cos(lk.q), math.sin(lk.q))
        ep = (math.cos(lk.psi), math.sin(lk.psi))
        l1, l2 = it.link1[i], it.link2[i]
        out.append((0.0, act.joint_inertia, bx, by, lk.q))  # actuator inertia, rotating with q
        out.append((l1.mass, l1.Izz, bx + l1.com * eq[0], by + l1.com * eq[1], lk.q))
        out.append((l2.mass, l2.Izz, lk.elbow[0] + l2.com * ep[0], lk.elbow[1] + l2.com * ep[1], lk.psi))
        out.append((it.joint2_mass, 0.0, lk.elbow[0], lk.elbow[1], 0.0))
        out.append((it.joint3_mass, 0.0, lk.distal[0], lk.distal[1], 0.0))
    ee = it.ee
    out.append((ee.mass, ee.Izz, p[1] + ee.com * math.cos(p[0]), p[2] + ee.com * math.sin(p[0]), p[0]))
    return out


def kinetic_energy_fd(device, p, pdot, h=1e-6):
    """T = 1/2 sum m v^2 + 1/2 I w^2 with every body velocity from central differences."""
    plus = body_coordinates(device, p + h * pdot)
    minus = body_coordinates(device, p - h * pdot)
    T = 0.0
    for (m, I, x1, y1, a1), (_, _, x0, y0, a0) in zip(plus, minus):
        vx, vy = (x1 - x0) / (2 * h), (y1 - y0) / (2 * h)
        w = math.remainder(a1 - a0, 2 * math.pi) / (2 * h)
        T += 0.5 * m * (vx * vx + vy * vy) + 0.5 * I * w * w
    return T


def mass_matrix_by_polarization(device, p):
    E = np.eye(3)
    T = [kinetic_energy_fd(device, p, E[i]) for i in range(3)]
    M = np.zeros((3, 3))
    for i in range(3):
        M[i, i] = 2.0 * T[i]
        for j in range(i + 1, 3):
            M[i, j] = M[j, i] = kinetic_energy_fd(device, p, E[i] + E[j]) - T[i] - T[j]
    return M


# ------------------------------------------------------------------------------- tests
def test_reference_mass_matrix_at_centre(model):
    # device-munin.md (checked numerically): M(0) in (theta, x, y) order
    M = model.mass_matrix([0.0, 0.0, 0.0])
    ref = np.array([[6.401e-5, 7.05e-5, 0.0], [7.05e-5, 0.1998, 0.0], [0.0, 0.0, 0.2001]])
    np.testing.assert_allclose(M, ref, rtol=1e-3, atol=1e-12)
    # thesis appendix B: diag(6.389e-5, 0.2, 0.2) is "close to the real mass matrix"
    assert M[0, 0] == pytest.approx(6.389e-5, rel=0.01)
    assert M[1, 1] == pytest.approx(0.2, rel=0.01) and M[2, 2] == pytest.approx(0.2, rel=0.01)


def test_translational_mass_range_over_the_box(model):
    # device-munin.md: over the box M_xx and M_yy range 0.18-0.27 kg; average ~0.21 kg
    vals = np.array([[model.mass_matrix(p)[1, 1], model.mass_matrix(p)[2, 2]] for p in grid(5, 7)])
    print(f"M_xx, M_yy over the box: {vals.min():.4f} .. {vals.max():.4f} kg, mean {vals.mean():.4f}")
    assert vals.min() == pytest.approx(0.185, abs=0.005) and vals.max() == pytest.approx(0.265, abs=0.005)
    assert 0.19 < vals.mean() < 0.23


def test_mass_matrix_symmetric_positive_definite_on_grid(model):
    for p in grid():
        M = model.mass_matrix(p)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


def test_mass_matrix_equals_kinetic_energy_computation(device, model):
    worst = 0.0
    for p in grid(3, 3) + [np.array([0.37, -0.021, 0.043])]:
        M = model.mass_matrix(p)
        Mke = mass_matrix_by_polarization(device, p)
        scale = np.sqrt(np.outer(np.diag(M), np.diag(M)))
        worst = max(worst, float(np.max(np.abs(M - Mke) / scale)))
    print(f"max relative |M - M_kinetic_energy|: {worst:.2e}")
    assert worst < 1e-6


def _projection_eq_2_32(device, p):
    """M(p) assembled literally as eqs 2-31..2-35: for every body of leg r, its twist Jacobian
    J_L (the unit twists of the joints between the base and the body, zeros for the others,
    taken at the body's centre of mass), times the leg's inverse Jacobian J_r^-1, projected
    with the body's inertia diag(Izz, m, m); plus the handle once."""
    g, it, act = device.geometry, device.inertia, device.actuation
    M = np.zeros((3, 3))

    def twist_at(c, a):
        # unit rotation about point a, as a planar twist (omega, v) at point c
        return np.array([1.0, -(c[1] - a[1]), c[0] - a[0]])

    for r, lk in enumerate(kin.ik_legs(g, p)):
        leg = g.legs[r]
        base, E, D = np.array(leg.base), np.array(lk.elbow), np.array(lk.distal)
        Jr_inv = kin.leg_inverse_jacobian(g, p, r)
        eq = np.array([math.cos(lk.q), math.sin(lk.q)])
        ep = np.array([math.cos(lk.psi), math.sin(lk.psi)])
        c1 = base + it.link1[r].com * eq
        c2 = E + it.link2[r].com * ep
        bodies = [
            # (joints moving the body, point, Izz, mass)
            (1, base, act.joint_inertia, 0.0),  # actuator inertia
            (1, c1, it.link1[r].Izz, it.link1[r].mass),
            (1, E, 0.0, it.joint2_mass),  # elbow joint mass
            (2, c2, it.link2[r].Izz, it.link2[r].mass),
            (3, D, 0.0, it.joint3_mass),  # distal joint mass
        ]
        for n_joints, c, Izz, m in bodies:
            J_L = np.zeros((3, 3))
            for k, a in enumerate((base, E, D)[:n_joints]):
                J_L[:, k] = twist_at(c, a)
            B = J_L @ Jr_inv
            M += B.T @ np.diag([Izz, m, m]) @ B
    ee = it.ee
    c_ee = np.array([p[1] + ee.com * math.cos(p[0]), p[2] + ee.com * math.sin(p[0])])
    B = np.eye(3)
    B[:, 0] = twist_at(c_ee, (p[1], p[2]))  # rotation of the handle about P, seen at its com
    M += B.T @ np.diag([ee.Izz, ee.mass, ee.mass]) @ B
    return M


def test_mass_matrix_matches_thesis_projection_eq_2_32(device, model):
    # the one-pass core (reciprocal rows, bodies grouped per leg) against the literal
    # projection of every body through its leg's Jacobians (eq 2-32)
    for p in grid(3, 3) + [np.array([0.37, -0.021, 0.043])]:
        np.testing.assert_allclose(model.mass_matrix(p), _projection_eq_2_32(device, p), rtol=1e-10, atol=1e-16)


def _dM(model, p, h=1e-6):
    return [
        (model.mass_matrix(p + h * e) - model.mass_matrix(p - h * e)) / (2 * h) for e in np.eye(3)
    ]


def test_complete_coriolis_equals_euler_lagrange_by_finite_differences(model):
    rng = np.random.default_rng(5)
    worst = 0.0
    for p in grid(3, 3):
        pdot = rng.normal(size=3) * np.array([2.0, 0.2, 0.2])
        dM = _dM(model, p)
        Mdot = sum(dM[k] * pdot[k] for k in range(3))
        C_el = Mdot @ pdot - 0.5 * np.array([pdot @ dM[k] @ pdot for k in range(3)])
        C = model.coriolis_complete(p, pdot)
        worst = max(worst, float(np.max(np.abs(C - C_el) / (np.abs(C_el).max() + 1e-30))))
        np.testing.assert_allclose(C, C_el, rtol=1e-5, atol=1e-8 * np.abs(C_el).max())
    print(f"max |C - C_EL| / max|C_EL|: {worst:.2e}")


def test_coriolis_is_quadratic_in_velocity(model):
    p = np.array([0.1, 0.02, 0.01])
    v = np.array([0.5, 0.1, -0.07])
    np.testing.assert_allclose(model.coriolis_complete(p, 3.0 * v), 9.0 * model.coriolis_complete(p, v), rtol=1e-12)
    np.testing.assert_array_equal(model.coriolis_complete(p, np.zeros(3)), np.zeros(3))


def test_power_of_coriolis_is_half_mdot(model):
    # property of the Euler-Lagrange form: pdot^T C = 1/2 pdot^T Mdot pdot
    p = np.array([-0.3, -0.02, 0.03])
    v = np.array([0.8, -0.15, 0.05])
    dM = _dM(model, p)
    Mdot = sum(dM[k] * v[k] for k in range(3))
    assert v @ model.coriolis_complete(p, v) == pytest.approx(0.5 * v @ Mdot @ v, rel=1e-6)


def _rk4_energy_drift(model, coriolis, p0, v0, duration_s, dt):
    def f(p, v):
        return v, np.linalg.solve(model.mass_matrix(p), -coriolis(p, v))

    p, v = p0.copy(), v0.copy()
    T0 = model.kinetic_energy(p, v)
    worst = 0.0
    for _ in range(int(round(duration_s / dt))):
        k1p, k1v = f(p, v)
        k2p, k2v = f(p + 0.5 * dt * k1p, v + 0.5 * dt * k1v)
        k3p, k3v = f(p + 0.5 * dt * k2p, v + 0.5 * dt * k2v)
        k4p, k4v = f(p + dt * k3p, v + dt * k3v)
        p = p + dt / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        worst = max(worst, abs(model.kinetic_energy(p, v) - T0) / T0)
    return worst, p


def test_free_motion_conserves_energy_only_with_complete_coriolis(model, device):
    p0 = np.array([-0.3, -0.03, -0.02])
    v0 = np.array([0.6, 0.025, 0.02])
    drift_complete, p_end = _rk4_energy_drift(model, model.coriolis_complete, p0, v0, 2.0, 1e-3)
    assert device.workspace.contains(p_end)
    Ts = device.sample_time
    drift_thesis, _ = _rk4_energy_drift(model, lambda p, v: model.coriolis_thesis(p, v, Ts), p0, v0, 2.0, 1e-3)
    print(f"relative kinetic-energy drift over 2 s: complete {drift_complete:.2e}, thesis {drift_thesis:.2e}")
    assert drift_complete < 1e-6
    assert drift_thesis > 100 * drift_complete
    assert drift_thesis > 1e-4


def test_thesis_coriolis_leaves_out_half_gradient_term(model):
    # C_thesis -> Mdot pdot as dt -> 0; the difference to the complete term is
    # -1/2 d(pdot^T M pdot)/dp (ch 7-1)
    p = np.array([0.2, 0.03, -0.01])
    v = np.array([0.4, 0.1, 0.05])
    dM = _dM(model, p)
    half_grad = 0.5 * np.array([v @ dM[k] @ v for k in range(3)])
    diff = model.coriolis_thesis(p, v, 1e-7) - model.coriolis_complete(p, v)
    np.testing.assert_allclose(diff, half_grad, rtol=1e-4, atol=1e-9)
    assert np.linalg.norm(half_grad) > 0.1 * np.linalg.norm(model.coriolis_complete(p, v))


def test_forward_dynamics_inverts_inverse_dynamics(model):
    p = np.array([0.1, -0.01, 0.02])
    v = np.array([0.3, 0.05, -0.04])
    acc = np.array([2.0, 0.5, -1.0])
    W = model.mass_matrix(p) @ acc + model.coriolis_complete(p, v)
    np.testing.assert_allclose(model.forward_dynamics(p, v, W), acc, rtol=1e-10)


def test_model_is_deterministic_and_pure(model):
    p = np.array([0.11, 0.012, -0.034])
    v = np.array([0.2, 0.1, 0.3])
    a = model.evaluate(p, v)
    b = model.evaluate(p.copy(), v.copy())
    np.testing.assert_array_equal(a.mass_matrix, b.mass_matrix)
    np.testing.assert_array_equal(a.coriolis, b.coriolis)
    np.testing.assert_array_equal(p, [0.11, 0.012, -0.034])


def test_mirror_symmetry_of_mass_matrix(model):
    S = np.diag([-1.0, -1.0, 1.0])
    for p in grid(3, 3):
        Mm = model.mass_matrix([-p[0], -p[1], p[2]])
        np.testing.assert_allclose(Mm, S @ model.mass_matrix(p) @ S, rtol=1e-10, atol=1e-16)
