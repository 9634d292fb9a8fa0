"""Stiction and friction of the simulated Munin: hold exactly below break-away, release above
it, no chatter at zero velocity, the friction law on a steady slide, in decoupled mode (every
joint, both directions) and in the closed chain."""

from __future__ import annotations

import numpy as np
import pytest

from munin_cli.model.kinematics import forward_jacobian
from munin_cli.model.params import load_device
from munin_cli.sim.environment import Environment, StepWrench
from munin_cli.sim.friction import levels, solve_coupled, solve_scalar
from munin_cli.sim.plant import SimulatedMunin
from munin_cli.sim.profiles import load_profile


@pytest.fixture(scope="module")
def device():
    return load_device()


@pytest.fixture(scope="module")
def realistic(device):
    return load_profile(device, "realistic")


@pytest.mark.parametrize("joint", [0, 1, 2, 3])
@pytest.mark.parametrize("direction", [1, -1])
def test_decoupled_stiction_holds_and_releases(device, realistic, joint, direction):
    static = (realistic.static_pos_Nm if direction > 0 else realistic.static_neg_Nm)[joint]
    # below break-away: the joint does not move at all, for 0.5 s
    plant = SimulatedMunin(device, realistic, decoupled=True)
    q0 = plant.q_true.copy()
    tau = np.zeros(4)
    tau[joint] = direction * 0.98 * static
    for _ in range(500):
        plant.step(tau)
        assert plant.qdot_true[joint] == 0.0
    assert plant.q_true.tobytes() == q0.tobytes()  # no drift, bit for bit
    assert plant.tau_fric_true[joint] == pytest.approx(-tau[joint], rel=1e-12)  # friction holds it
    # above break-away: it moves in the direction of the torque, and keeps moving
    plant = SimulatedMunin(device, realistic, decoupled=True)
    tau[joint] = direction * 1.02 * static
    for _ in range(200):
        plant.step(tau)
    assert direction * plant.qdot_true[joint] > 0.0
    assert direction * (plant.q_true[joint] - q0[joint]) > 1e-4
    others = [i for i in range(4) if i != joint]
    assert np.all(plant.qdot_true[others] == 0.0)


def test_break_away_torque_on_a_slow_ramp(device, realistic):
    """A torque ramping at 0.01 N m/s starts the joint exactly when it crosses the static level."""
    for joint in range(4):
        for direction in (1, -1):
            static = (realistic.static_pos_Nm if direction > 0 else realistic.static_neg_Nm)[joint]
            plant = SimulatedMunin(device, realistic, decoupled=True)
            tau = np.zeros(4)
            rate = 0.01 * device.sample_time
            k = 0
            while plant.qdot_true[joint] == 0.0:
                k += 1
                tau[joint] = direction * rate * k
                plant.step(tau)
                assert k < 10000
            assert static <= abs(tau[joint]) <= static + rate + 1e-15, (joint, direction, tau[joint], static)


def test_no_chatter_when_a_sliding_joint_stops(device, realistic):
    """Coasting with no torque, friction brings the joint to rest in finite time; then it
    stays exactly at rest: the velocity never changes sign and is exactly zero after."""
    for joint in range(4):
        plant = SimulatedMunin(device, realistic, decoupled=True)
        plant.set_joint_state(plant.q_true, np.where(np.arange(4) == joint, 0.8, 0.0))
        rates = []
        for _ in range(600):
            plant.step(np.zeros(4))
            rates.append(plant.qdot_true[joint])
        rates = np.array(rates)
        stop = int(np.argmax(rates == 0.0))
        assert rates[stop] == 0.0 and stop > 5
        assert np.all(rates[:stop] > 0.0)  # monotone approach, no sign flip
        assert np.all(rates[stop:] == 0.0)  # and no chatter after
        # below the static level with a constant torque it also sticks and stays
        plant = SimulatedMunin(device, realistic, decoupled=True)
        plant.set_joint_state(plant.q_true, np.where(np.arange(4) == joint, -0.5, 0.0))
        tau = np.where(np.arange(4) == joint, 0.5 * realistic.static_pos_Nm[joint], 0.0)
        for _ in range(600):
            plant.step(tau)
        assert plant.qdot_true[joint] == 0.0
        q_rest = plant.q_true.copy()
        for _ in range(100):
            plant.step(tau)
        assert plant.q_true.tobytes() == q_rest.tobytes()


@pytest.mark.parametrize("joint", [0, 1, 2, 3])
def test_steady_slide_follows_the_friction_law(device, realistic, joint):
    """Sliding under a constant torque between the Coulomb and the static level, the joint
    settles where the friction law (Coulomb + Stribeck + viscous) balances the torque."""
    from scipy.optimize import brentq

    plant = SimulatedMunin(device, realistic, decoupled=True, decoupled_range_rad=3.0)
    plant.set_joint_state(plant.q_true, np.where(np.arange(4) == joint, -0.6, 0.0))
    tau = np.zeros(4)
    tau[joint] = -1.2 * realistic.coulomb_neg_Nm[joint]
    for _ in range(1500):
        plant.step(tau)
    w = plant.qdot_true[joint]
    expect = brentq(lambda v: tau[joint] + realistic.friction_torque(joint, v), -5.0, -0.4, xtol=1e-14)  # the stable root
    print(f"\njoint {joint + 1}: steady rate {w:.6f} rad/s, friction law {expect:.6f} rad/s")
    assert w == pytest.approx(expect, rel=1e-4)
    assert plant.tau_fric_true[joint] == pytest.approx(-tau[joint], rel=1e-4)


def test_stribeck_levels():
    lo, hi = levels(0.01, 0.02, 1.5, 0.1, 0.0)
    assert (lo, hi) == (-0.015, 0.03)
    lo, hi = levels(0.01, 0.02, 1.5, 0.1, 0.1)
    assert lo == pytest.approx(-0.01 * (1 + 0.5 * np.exp(-1))) and hi == 0.03
    lo, hi = levels(0.01, 0.02, 1.5, 0.1, -10.0)
    assert lo == -0.015 and hi == pytest.approx(0.02)
    assert solve_scalar(0.5, 1.0, -1.0, 1.0) == (0.0, -0.5)  # held exactly
    assert solve_scalar(2.0, 1.0, -1.0, 1.0) == (1.0, -1.0)  # slides


def test_coupled_wrench_below_break_away_leaves_the_handle_still(device, realistic):
    """In the closed chain (4 friction joints, 3 DOF) a small wrench on the resting handle is
    held by the joints' static friction: pose unchanged bit for bit, velocity exactly zero,
    and the friction torques balance it (J^T (tau_fric) + W = 0) within the static levels."""
    p0 = (0.1, 0.02, -0.01)
    W = (2e-4, 0.05, -0.04)
    env = Environment(wrenches=[StepWrench(W, 0.0)])
    plant = SimulatedMunin(device, realistic, environment=env, p0=p0)
    start = plant.p_true.copy()
    for _ in range(1000):
        plant.step(np.zeros(4))
        assert np.all(plant.pdot_true == 0.0)
    assert plant.p_true.tobytes() == start.tobytes()
    f = plant.tau_fric_true
    Jinv = plant.model.inverse_jacobian(start)
    np.testing.assert_allclose(Jinv.T @ f + np.array(W), 0.0, atol=1e-12)
    assert np.all(f >= -np.array(realistic.static_pos_Nm) - 1e-15) and np.all(f <= np.array(realistic.static_neg_Nm) + 1e-15)
    # the same holds when the motors push instead of the environment
    plant = SimulatedMunin(device, realistic, p0=p0)
    tau = forward_jacobian(device.geometry, start).T @ np.array(W)
    for _ in range(500):
        plant.step(tau)
    assert plant.p_true.tobytes() == start.tobytes()


def test_coupled_wrench_above_break_away_moves_and_then_sticks(device, realistic):
    p0 = (0.0, 0.0, 0.0)
    env = Environment(wrenches=[StepWrench((0.0, 0.6, 0.0), 0.0, 0.05)])
    plant = SimulatedMunin(device, realistic, environment=env, p0=p0)
    for _ in range(50):
        plant.step(np.zeros(4))
    assert plant.pdot_true[1] > 0.01 and plant.p_true[1] > 1e-4
    # the push ends: friction stops the handle in finite time, and it stays exactly still
    for _ in range(1000):
        plant.step(np.zeros(4))
    assert np.all(plant.pdot_true == 0.0)
    rest = plant.p_true.copy()
    for _ in range(200):
        plant.step(np.zeros(4))
    assert plant.p_true.tobytes() == rest.tobytes()
    print(f"\ncoupled: pushed 50 ms with 0.6 N, came to rest at {rest}")


def test_coupled_break_away_is_where_no_static_torques_hold(device, realistic):
    """The largest x force the joints hold at rest (a linear programme over the static boxes,
    solved by scipy) separates 'held' from 'moves' in the simulator."""
    from scipy.optimize import linprog

    p0 = np.array([0.0, 0.0, 0.0])
    plant = SimulatedMunin(device, realistic, p0=p0)
    Jinv = plant.model.inverse_jacobian(p0)
    lo, hi = -np.array(realistic.static_pos_Nm), np.array(realistic.static_neg_Nm)
    # max F such that J^T g = -(0, F, 0) for some lo <= g <= hi
    res = linprog(
        c=np.r_[np.zeros(4), -1.0],
        A_eq=np.c_[Jinv.T, np.array([0.0, 1.0, 0.0])],
        b_eq=np.zeros(3),
        bounds=[(lo[i], hi[i]) for i in range(4)] + [(0, None)],
    )
    F_max = res.x[4]
    print(f"\ncoupled break-away force in +x at p = 0: {F_max:.5f} N")
    for factor, moves in ((0.99, False), (1.01, True)):
        env = Environment(wrenches=[StepWrench((0.0, factor * F_max, 0.0), 0.0)])
        plant = SimulatedMunin(device, realistic, environment=env, p0=p0)
        for _ in range(20):
            plant.step(np.zeros(4))
        assert bool(np.any(plant.pdot_true != 0.0)) == moves, factor


def test_active_set_solver_matches_a_brute_force_qp():
    """solve_coupled against scipy on random problems: the same joint rates u+ = u* + G g."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    for _ in range(30):
        A = rng.normal(size=(4, 3)) * 10
        Mt = np.eye(3) * 0.2 + 0.01 * np.diag(rng.random(3))
        h = 1e-3
        G = h * A @ np.linalg.inv(Mt) @ A.T
        vstar = rng.normal(size=3) * 0.005 * rng.choice([0.1, 1.0, 10.0])
        us = A @ vstar
        lo, hi = -rng.uniform(0.01, 0.03, 4), rng.uniform(0.01, 0.03, 4)
        b = -(Mt @ vstar) / h
        g, s, locked = solve_coupled(list(us), G.tolist(), list(lo), list(hi), [tuple(r) for r in A], tuple(b))
        g = np.array(g)
        assert np.all(g >= lo - 1e-12) and np.all(g <= hi + 1e-12)
        ref = minimize(lambda x: 0.5 * x @ G @ x + x @ us, np.zeros(4), jac=lambda x: G @ x + us, bounds=list(zip(lo, hi)), method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-14})
        u_ours = us + G @ g
        u_ref = us + G @ ref.x
        obj = lambda x: 0.5 * x @ G @ x + x @ us  # noqa: E731
        assert obj(g) <= obj(ref.x) + 1e-12
        np.testing.assert_allclose(u_ours, u_ref, atol=1e-6)
