"""Physics referee: the simulated Munin (ideal profile) against an independent MuJoCo model
generated from the same device file (loops closed with equality constraints)."""

from __future__ import annotations

import numpy as np
import pytest

from munin_cli.model.dynamics import MuninModel
from munin_cli.model.kinematics import forward_jacobian
from munin_cli.model.params import load_device
from munin_cli.sim.plant import SimulatedMunin
from munin_cli.sim.profiles import load_profile

import mujoco  # noqa: E402  (in the test extra: the independent physics referee must not be skipped)

from munin_cli.sim.referee import MujocoReferee, mujoco_xml  # noqa: E402


@pytest.fixture(scope="module")
def device():
    return load_device()


def _tau_for(device, p, acc):
    """Joint torques whose wrench gives the handle acceleration ``acc`` at rest."""
    M = MuninModel(device).mass_matrix(p)
    return forward_jacobian(device.geometry, p).T @ (M @ np.asarray(acc, dtype=float))


def _race(device, p0, pdot0, tau, duration_s=1.0, **plant_kw):
    sim = SimulatedMunin(device, load_profile(device, "ideal"), p0=p0, pdot0=pdot0, **plant_kw)
    ref = MujocoReferee(device, p0, pdot0)
    err = np.zeros(3)
    viol = 0.0
    travel = 0.0
    ws = device.workspace
    for _ in range(int(round(duration_s / device.sample_time))):
        sim.step(tau)
        ref.step(tau, device.sample_time)
        err = np.maximum(err, np.abs(sim.p_true - ref.pose()))
        viol = max(viol, ref.constraint_violation_m())
        travel = max(travel, float(np.linalg.norm(sim.p_true[1:] - np.asarray(p0)[1:])))
        assert ws.contains(sim.p_true), f"trajectory left the workspace at {sim.p_true}"
    return err, viol, sim, ref, travel


def test_model_file_has_every_body(device):
    xml = mujoco_xml(device)
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.nbody == 1 + 8 + 1  # world, 4 x (link 1, link 2), handle
    assert m.njnt == 9 and m.neq == 3
    it = device.inertia
    total = sum(b.mass for b in it.link1 + it.link2) + 4 * (it.joint2_mass + it.joint3_mass) + it.ee.mass
    assert float(np.sum(m.body_mass)) == pytest.approx(total, rel=1e-12)
    assert np.allclose(m.dof_armature[[m.joint(f"q{i}").dofadr[0] for i in range(1, 5)]], device.actuation.joint_inertia)


@pytest.mark.parametrize(
    "p0, pdot0, acc",
    [
        # from rest, a torque set that accelerates all three coordinates
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.4, -0.06, 0.05)),
        # with an initial velocity (Coriolis/centrifugal terms matter), mostly translating
        ((0.05, 0.01, -0.01), (0.2, 0.03, 0.02), (0.0, -0.02, 0.01)),
        # fast: out and back in every coordinate (1.5 rad/s, 0.13 m/s at the start)
        ((0.0, 0.0, 0.0), (1.5, 0.1, -0.08), (-3.0, -0.2, 0.16)),
    ],
)
def test_trajectory_agrees_with_mujoco_over_1s(device, p0, pdot0, acc):
    tau = _tau_for(device, p0, acc)
    err, viol, sim, ref, travel = _race(device, np.array(p0), np.array(pdot0), tau)
    print(
        f"\nreferee p0={p0} pdot0={pdot0} tau={np.round(tau, 6)}: max |sim - mujoco| over 1 s "
        f"theta {err[0]:.3e} rad, x {err[1]:.3e} m, y {err[2]:.3e} m; constraint violation {viol:.2e} m; "
        f"largest excursion {travel * 1e3:.1f} mm, final p {sim.p_true}"
    )
    assert viol < 1e-8
    assert err[0] < 1e-3
    assert err[1] < 1e-4 and err[2] < 1e-4
    # the motion is not trivial: the handle moved by far more than the tolerance
    assert travel > 5e-3


def test_initial_acceleration_within_1_percent(device):
    p0 = np.array([0.05, 0.01, -0.01])
    tau = np.array([0.007, 0.0085, 0.008, 0.0027])
    sim = SimulatedMunin(device, load_profile(device, "ideal"), p0=p0)
    sim.step(tau)  # from rest: the first substep's mean acceleration is the initial one
    a_sim = sim.pddot_true
    ref = MujocoReferee(device, p0, (0.0, 0.0, 0.0))
    ref.step(tau, 0.0)
    a_ref = ref.acceleration_at_rest()
    rel = np.abs(a_sim - a_ref) / np.abs(a_ref)
    print(f"\ninitial acceleration sim {a_sim}, mujoco {a_ref}, relative difference {rel}")
    assert np.all(np.abs(a_ref) > 0.1)
    assert np.all(rel < 0.01)


def test_referee_sees_a_wrong_plant(device):
    """The referee can fail: a plant with 5% more handle mass leaves the tolerance."""
    from dataclasses import replace

    from munin_cli.model.params import Body

    heavy = replace(device, inertia=replace(device.inertia, ee=Body(mass=device.inertia.ee.mass * 1.05, com=0.0, Izz=device.inertia.ee.Izz)))
    p0, pdot0 = np.zeros(3), np.zeros(3)
    tau = _tau_for(device, p0, (0.4, -0.06, 0.05))
    sim = SimulatedMunin(heavy, load_profile(device, "ideal"), p0=p0, pdot0=pdot0)
    ref = MujocoReferee(device, p0, pdot0)
    for _ in range(1000):
        sim.step(tau)
        ref.step(tau, device.sample_time)
    err = np.abs(sim.p_true - ref.pose())
    print(f"\nwrong plant (+5% handle mass): |sim - mujoco| after 1 s {err}")
    assert err[1] > 1e-4 or err[2] > 1e-4
