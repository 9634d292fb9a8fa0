"""Physics of the simulated Munin: energy balance, quantization, determinism, decoupled mode,
springs with moving anchors, divergence, substeps and profiles."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from munin_cli.errors import InputError, MuninError
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.kinematics import forward_jacobian, ik
from munin_cli.model.params import load_device
from munin_cli.sim.environment import ChirpWrench, Environment, HandImpedance, RampWrench, Spring, StepWrench
from munin_cli.sim.plant import SimulatedMunin, SimulationDiverged
from munin_cli.sim.profiles import PROFILE_NAMES, TruthProfile, load_profile


@pytest.fixture(scope="module")
def device():
    return load_device()


def _thesis_springs():
    """Two 59 N/m springs along x and one along y (thesis ch 6-2), anchors near the centre."""
    return Environment([Spring(59.0, (-0.01, 0.0)), Spring(59.0, (0.01, 0.0)), Spring(59.0, (0.0, 0.005))])


def _currents_torque(device, plant, t):
    """Motor torques: a rotational spring-damper on theta plus time-varying forces (what a
    current source could apply); computed from the true state, only as a test input."""
    p, pd = plant.p_true, plant.pdot_true
    W = np.array([-0.004 * p[0] - 1e-4 * pd[0], 0.4 * math.sin(2 * math.pi * 1.3 * t), 0.3 * math.cos(2 * math.pi * 0.9 * t)])
    return forward_jacobian(device.geometry, p).T @ W


# ----------------------------------------------------------------------------- energy
def test_energy_balance_with_motors_springs_and_friction(device):
    """Over 2 s: motor work + friction work (negative) = change of kinetic + spring energy.

    Works are summed per control period as tau . (q(t+T) - q(t)) with the actuated angles of
    the true poses, and the friction torque the plant applied over the period (one substep)
    times the same joint displacement: the integrator holds both constant over a substep, so
    this is its own discrete work, and the residual measures its truncation error and any
    error in M, C, J or the friction's sign. Energies are the true kinetic energy (plant's
    own M) and the springs' potential energy."""
    plant = SimulatedMunin(device, load_profile(device, "realistic"), environment=_thesis_springs(), p0=(0.1, 0.03, -0.02))
    E0 = plant.kinetic_energy() + plant.spring_energy()
    q = plant.q_true
    w_motor = w_fric = 0.0
    stuck_ticks = moving_ticks = 0
    for k in range(2000):
        tau = _currents_torque(device, plant, k * device.sample_time)
        plant.step(tau)
        qn = plant.q_true
        dq = qn - q
        w_motor += float(tau @ dq)
        w_fric += float(plant.tau_fric_true @ dq)
        stuck_ticks += int(np.any(np.abs(plant.qdot_true) == 0.0))
        moving_ticks += int(np.all(plant.qdot_true != 0.0))
        q = qn
    E1 = plant.kinetic_energy() + plant.spring_energy()
    residual = (w_motor + w_fric) - (E1 - E0)
    scale = max(abs(w_motor), abs(w_fric), abs(E1 - E0))
    flows = plant.energy_flows
    U0 = _thesis_springs().potential_energy((0.1, 0.03, -0.02))
    dU = plant.spring_energy() - U0
    print(
        f"\nenergy over 2 s: motor {w_motor:.6f} J, friction {w_fric:.6f} J, d(KE + U) {E1 - E0:.6f} J, "
        f"residual {residual:.3e} J = {abs(residual) / scale:.2e} of the largest term; ticks with a stuck joint "
        f"{stuck_ticks}, all joints moving {moving_ticks}; plant's own spring work {flows['work_external_J']:.6f} J, "
        f"-dU {-dU:.6f} J"
    )
    assert w_fric < -0.01 and abs(w_motor) > 0.01  # every term matters
    assert moving_ticks > 100 and stuck_ticks > 0  # sliding and sticking both happened
    assert abs(residual) <= 1e-3 * scale
    # the plant's substep accounting closes the same balance
    res2 = flows["work_motor_J"] + flows["work_friction_J"] + flows["work_external_J"] - (plant.kinetic_energy() - 0.0)
    assert abs(res2) <= 1e-3 * scale
    assert abs(flows["work_external_J"] + dU) <= 1e-3 * scale


def test_ideal_free_motion_conserves_energy(device):
    """No friction, no input: kinetic + spring energy stays constant (complete Coriolis)."""
    env = _thesis_springs()
    plant = SimulatedMunin(device, load_profile(device, "ideal"), environment=env, p0=(0.2, 0.02, 0.01), pdot0=(1.0, -0.1, 0.15))
    E0 = plant.kinetic_energy() + plant.spring_energy()
    worst = 0.0
    for _ in range(2000):
        plant.step((0.0, 0.0, 0.0, 0.0))
        worst = max(worst, abs(plant.kinetic_energy() + plant.spring_energy() - E0))
    print(f"\nfree motion 2 s: E0 {E0:.6e} J, worst |E - E0| {worst:.3e} J ({worst / E0:.2e} relative)")
    assert worst < 1e-3 * E0


# ----------------------------------------------------------------------------- encoders
def test_encoder_counts_are_integers_with_the_device_step(device):
    plant = SimulatedMunin(device, load_profile(device, "realistic"), decoupled=True)
    step = 2 * math.pi / (device.sensing.encoder_cpr * device.sensing.quadrature * device.actuation.gear_ratio)
    assert 1.0 / plant.counts_per_rad == pytest.approx(step, rel=1e-15)
    seen = set()
    for _ in range(400):
        plant.step((0.03, -0.03, 0.03, -0.03))
        c = plant.encoder_counts()
        assert c.dtype == np.int64
        qm = plant.q_measured()
        assert np.all(np.abs(qm - plant.q_true) <= 0.5 * step + 1e-15)
        np.testing.assert_array_equal(qm, c / plant.counts_per_rad)
        seen.add(tuple(c.tolist()))
    assert len(seen) > 100  # the joints moved through many counts
    # ideal: exact angles (float counts)
    ideal = SimulatedMunin(device, load_profile(device, "ideal"), decoupled=True)
    ideal.step((0.03, 0.0, 0.0, 0.0))
    assert ideal.encoder_counts().dtype == np.float64
    np.testing.assert_array_equal(ideal.q_measured(), ideal.q_true * ideal.counts_per_rad / ideal.counts_per_rad)


# ----------------------------------------------------------------------------- determinism
def _scripted_run(device, seed):
    env = Environment(
        [Spring(59.0, (0.0, 0.0))],
        wrenches=[StepWrench((0.0, 0.3, 0.0), 0.1, 0.3), RampWrench((0.0, 0.0, -0.2), 0.2, 0.4), ChirpWrench((1e-4, 0.1, 0.1), 1.0, 8.0, 0.5, 0.1)],
        hands=[HandImpedance((1e-3, 50.0, 50.0), (1e-5, 1.0, 1.0), lambda t: (0.0, 0.02 * math.sin(3 * t), 0.0))],
    )
    plant = SimulatedMunin(device, load_profile(device, "realistic"), environment=env, p0=(0.05, 0.01, 0.0), seed=seed)
    out = []
    for k in range(600):
        plant.step((0.01 * math.sin(k * 0.01), 0.0, -0.008, 0.004))
        if k == 300:
            env.set_anchor(0, (0.03, 0.0))
        out.append(np.concatenate([plant.p_true, plant.pdot_true, plant.w_ext_true, plant.tau_fric_true, plant.encoder_counts()]))
    return np.array(out)


def test_deterministic_bit_for_bit(device):
    a = _scripted_run(device, 7)
    b = _scripted_run(device, 7)
    assert a.tobytes() == b.tobytes()
    assert np.ptp(a[:, 1]) > 1e-3  # it moved


# ----------------------------------------------------------------------------- decoupled
def test_decoupled_joint_inertia_response(device):
    plant = SimulatedMunin(device, load_profile(device, "ideal"), decoupled=True)
    it, act = device.inertia, device.actuation
    K1 = [act.joint_inertia + it.link1[i].Izz + it.link1[i].mass * it.link1[i].com ** 2 + it.joint2_mass * device.geometry.legs[i].L1 ** 2 for i in range(4)]
    q0 = plant.q_true.copy()
    np.testing.assert_allclose(q0, ik(device.geometry, (0.0, 0.0, 0.0)), atol=1e-15)
    tau = np.array([0.004, -0.006, 0.005, -0.001])
    for _ in range(400):
        plant.step(tau)
    t = plant.t_s
    expect = q0 + tau / np.array(K1) * t * t / 2
    rel = np.abs(plant.q_true - q0 - (expect - q0)) / np.abs(expect - q0)
    relv = np.abs(plant.qdot_true - tau / np.array(K1) * t) / np.abs(tau / np.array(K1) * t)
    print(f"\ndecoupled response after {t} s: relative errors angle {rel}, rate {relv}")
    assert np.all(rel < 1e-6) and np.all(relv < 1e-6)
    assert np.all(np.isnan(plant.p_true)) and np.all(np.isnan(plant.pdot_true)) and np.all(np.isnan(plant.w_ext_true))


def test_decoupled_uses_the_true_instance(device):
    prof = load_profile(device, "realistic")
    plant = SimulatedMunin(device, prof, decoupled=True)
    nominal = MuninModel(device)
    bs = prof.body_scale
    it = device.inertia
    for i in range(4):
        L1 = device.geometry.legs[i].L1
        K = (
            device.actuation.joint_inertia * bs.joint_inertia
            + it.link1[i].Izz * bs.link1_Izz[i]
            + it.link1[i].mass * bs.link1_mass[i] * it.link1[i].com ** 2
            + it.joint2_mass * bs.joint2_mass * L1**2
        )
        assert plant.K1[i] == pytest.approx(K, rel=1e-14)
        assert plant.K1[i] != pytest.approx(nominal._legs[i].K1, rel=1e-4)
    assert plant.model is not nominal and plant.true_device is not device


def test_decoupled_joint_range(device):
    plant = SimulatedMunin(device, load_profile(device, "ideal"), decoupled=True, decoupled_range_rad=0.2)
    with pytest.raises(SimulationDiverged, match="joint 1 left its range"):
        for _ in range(2000):
            plant.step((0.05, 0.0, 0.0, 0.0))
    assert isinstance(SimulationDiverged("x"), MuninError)


# ----------------------------------------------------------------------------- springs
def test_spring_anchor_moved_mid_run(device):
    """One spring (k = 118 N/m) plus a damping hand (no stiffness): the handle settles at the
    anchor, the anchor jumps 3 cm, the force is k * deflection, the handle settles there."""
    k = 118.0
    env = Environment([Spring(k, (0.0, 0.0))], hands=[HandImpedance((0.0, 0.0, 0.0), (2e-4, 3.0, 3.0), lambda t: (0.0, 0.0, 0.0))])
    plant = SimulatedMunin(device, load_profile(device, "ideal"), environment=env, p0=(0.0, 0.01, -0.01))
    for _ in range(1500):
        plant.step((0.0, 0.0, 0.0, 0.0))
    p1 = plant.p_true
    assert np.allclose(p1[1:], (0.0, 0.0), atol=1e-5)
    env.set_anchor(0, (0.03, 0.0))
    w = plant.w_ext_true
    dev = p1[1:] - np.array([0.03, 0.0])
    np.testing.assert_allclose(env.spring_wrench(p1)[1:], -k * dev, rtol=1e-12)
    np.testing.assert_allclose(w[1:], -k * dev, atol=1e-4)  # plus the hand's damping of the residual motion
    assert w[1] == pytest.approx(k * 0.03, rel=1e-3)
    for _ in range(1500):
        plant.step((0.0, 0.0, 0.0, 0.0))
    p2 = plant.p_true
    print(f"\nspring: equilibrium {p1[1:]} -> {p2[1:]} after the anchor moved to (0.03, 0); force at the jump {w[1:]} N")
    assert np.allclose(p2[1:], (0.03, 0.0), atol=1e-5)
    # held off the anchor by a motor force F, the deflection is F / k
    F = np.array([0.0, 0.5, -0.3])
    for _ in range(2500):
        plant.step(forward_jacobian(device.geometry, plant.p_true).T @ F)
    defl = plant.p_true[1:] - np.array([0.03, 0.0])
    np.testing.assert_allclose(k * defl, F[1:], rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(plant.w_ext_true[1:], -F[1:], rtol=2e-3, atol=1e-4)


def test_spring_with_rest_length_and_energy():
    s = Spring(100.0, (0.0, 0.0), rest_length_m=0.02)
    fx, fy = s.force(0.05, 0.0)
    assert (fx, fy) == pytest.approx((-3.0, 0.0))
    assert s.energy(0.05, 0.0) == pytest.approx(0.5 * 100 * 0.03**2)
    env = Environment([s])
    with pytest.raises(InputError, match="spring index"):
        env.set_anchor(3, (0.0, 0.0))


def test_scripted_wrenches():
    assert StepWrench((1.0, 2.0, 3.0), 0.5).wrench(0.4) == (0.0, 0.0, 0.0)
    assert StepWrench((1.0, 2.0, 3.0), 0.5).wrench(0.5) == (1.0, 2.0, 3.0)
    r = RampWrench((0.0, 2.0, -4.0), 1.0, 2.0)
    assert r.wrench(1.5) == pytest.approx((0.0, 1.0, -2.0)) and r.wrench(5.0) == (0.0, 2.0, -4.0)
    c = ChirpWrench((0.0, 1.0, 0.0), 1.0, 1.0, 2.0)
    assert c.wrench(0.25) == pytest.approx((0.0, 1.0, 0.0))  # 1 Hz: a quarter period
    assert c.wrench(3.0) == (0.0, 0.0, 0.0)
    with pytest.raises(InputError):
        RampWrench((0, 0, 0), 2.0, 1.0)
    h = HandImpedance((1.0, 10.0, 20.0), (0.1, 1.0, 2.0), lambda t: (0.0, t, 0.0))
    w = h.wrench_at(1.0, (0.0, 0.5, 0.1), (0.0, 0.0, 0.0))
    assert w == pytest.approx((0.0, 10.0 * 0.5 + 1.0 * 1.0, -2.0), rel=1e-6)


# ----------------------------------------------------------------------------- divergence
def test_divergence_raises_the_typed_error(device):
    plant = SimulatedMunin(device, load_profile(device, "ideal"), p0=(0.0, 0.0, 0.0))
    with pytest.raises(SimulationDiverged, match="diverged"):
        for _ in range(5000):  # a large constant force drives a leg out of reach
            plant.step(forward_jacobian(device.geometry, plant.p_true).T @ np.array([0.0, 5.0, 0.0]))
    with pytest.raises(SimulationDiverged):
        SimulatedMunin(device, load_profile(device, "ideal")).step((math.nan, 0.0, 0.0, 0.0))
    with pytest.raises(SimulationDiverged):
        SimulatedMunin(device, load_profile(device, "ideal"), p0=(0.0, 0.5, 0.0))
    with pytest.raises(SimulationDiverged):
        SimulatedMunin(device, load_profile(device, "ideal"), pdot0=(math.inf, 0.0, 0.0))


def test_substep_must_divide_the_control_period(device):
    prof = load_profile(device, "ideal")
    for bad in (3e-4, 2e-3, 0.0, -1e-4, math.nan, "x"):
        with pytest.raises(InputError, match="substep"):
            SimulatedMunin(device, prof, substep_s=bad)
    good = SimulatedMunin(device, prof, substep_s=2.5e-4)
    assert good.n_substeps == 4 and good.control_period_s == device.sample_time
    good.step((0.001, 0.0, 0.0, 0.0))
    assert good.t_s == pytest.approx(device.sample_time, rel=1e-15)
    with pytest.raises(InputError, match="rk4"):
        SimulatedMunin(device, load_profile(device, "realistic"), integrator="rk4")


def test_substeps_converge(device):
    """Second-order convergence in the substep, on a fast spring oscillation (about 0.7 m/s,
    theta free and driven through the mass coupling); the default substep (1 ms) stays within
    the referee's tolerances (1e-4 m, 1e-3 rad) over 0.5 s."""
    prof = load_profile(device, "ideal")
    env = _thesis_springs()
    runs = {}
    for sub, integ in ((1e-3, "semi-implicit"), (5e-4, "semi-implicit"), (2.5e-4, "semi-implicit"), (1e-4, "rk4")):
        plant = SimulatedMunin(device, prof, environment=env, p0=(0.1, 0.03, -0.02), pdot0=(0.5, 0.0, 0.1), substep_s=sub, integrator=integ)
        for _ in range(500):
            plant.step((0.002, -0.001, 0.001, 0.0))
        runs[sub] = plant.p_true
    ref = runs[1e-4]
    e = {sub: np.abs(runs[sub] - ref) for sub in (1e-3, 5e-4, 2.5e-4)}
    print(
        "\nsubstep convergence over 0.5 s (|p - p_rk4(0.1 ms)|, theta/x/y): "
        + ", ".join(f"{sub * 1e3:g} ms {v[0]:.2e} rad {v[1]:.2e} m {v[2]:.2e} m" for sub, v in e.items())
    )
    for a, b in ((1e-3, 5e-4), (5e-4, 2.5e-4)):
        assert 3.0 < e[a].max() / e[b].max() < 5.5  # second order: about 4
        assert np.all((3.5 < e[a][1:] / e[b][1:]) & (e[a][1:] / e[b][1:] < 4.5))
    assert e[1e-3][1:].max() < 1e-4 and e[1e-3][0] < 1e-3


# ----------------------------------------------------------------------------- profiles
def test_profiles_follow_the_device_description(device):
    real = load_profile(device, "realistic")
    cp, cn = np.array(real.coulomb_pos_Nm), np.array(real.coulomb_neg_Nm)
    assert np.all((cp >= 0.012) & (cp <= 0.018)) and np.all((cn >= 0.012) & (cn <= 0.018))
    assert len(set(cp.tolist())) == 4  # different per joint
    assert np.all(np.abs(cp - cn) / np.maximum(cp, cn) <= 0.10) and np.any(cp != cn)
    assert real.stribeck_ratio == (1.5,) * 4 and all(v <= 0.3 for v in real.stribeck_velocity_rad_s)
    assert real.viscous_Nms_rad == (0.004,) * 4
    f = np.array(real.body_scale.factors())
    assert np.all(np.abs(f - 1.0) <= 0.03 + 1e-12) and np.any(f != 1.0)
    assert real.encoder_quantization and real.current_saturation
    cab = load_profile(device, "cable-replaced")
    for j in range(4):
        s_c, s_v = (1.5, 1.3) if j == 1 else (1.0, 1.0)
        assert cab.coulomb_pos_Nm[j] == pytest.approx(s_c * cp[j]) and cab.coulomb_neg_Nm[j] == pytest.approx(s_c * cn[j])
        assert cab.viscous_Nms_rad[j] == pytest.approx(s_v * 0.004)
    assert cab.body_scale == real.body_scale
    ideal = load_profile(device, "ideal")
    assert not ideal.has_friction and not ideal.encoder_quantization and set(ideal.body_scale.factors()) == {1.0}
    assert set(PROFILE_NAMES) <= set(device.extra["profiles"])


def _with_profiles(device, profiles):
    return replace(device, extra={**device.extra, "profiles": profiles})


def test_profile_loading_errors(device):
    base = dict(device.extra["profiles"])
    with pytest.raises(InputError, match=r"profiles\.nonsense.*available"):
        load_profile(device, "nonsense")
    cases = [
        ({"realistic": {**base["realistic"], "coulomb_pos": [0.1] * 4}}, "realistic", r"profiles\.realistic\.coulomb_pos'"),
        ({"realistic": {**base["realistic"], "coulomb_pos_Nm": [0.1] * 3}}, "realistic", r"profiles\.realistic\.coulomb_pos_Nm'.*4 numbers"),
        ({"realistic": {**base["realistic"], "viscous_Nms_rad": [-1, 0, 0, 0]}}, "realistic", r"viscous_Nms_rad'.*>= 0"),
        ({"realistic": {**base["realistic"], "stribeck_ratio": [0.5] * 4}}, "realistic", r"stribeck_ratio'"),
        ({"realistic": {**base["realistic"], "encoder_quantization": "yes"}}, "realistic", r"encoder_quantization'.*true or false"),
        ({"realistic": {**base["realistic"], "body_scale": {"link3_mass": [1] * 4}}}, "realistic", r"body_scale\.link3_mass'"),
        ({"realistic": {**base["realistic"], "body_scale": {"ee_mass": 5.0}}}, "realistic", r"body_scale\.ee_mass'"),
        ({"a": {"base": "b"}, "b": {"base": "a"}}, "a", r"cycle"),
        ({"a": {"base": "missing"}}, "a", r"profiles\.a\.base'.*no profile 'missing'"),
        ({"a": 3}, "a", r"profiles\.a'.*table"),
    ]
    for profiles, name, pattern in cases:
        with pytest.raises(InputError, match=pattern):
            load_profile(_with_profiles(device, profiles), name)
    # no [profiles] at all: the built-in ideal profile, nothing else
    bare = replace(device, extra={})
    assert load_profile(bare, "ideal") == TruthProfile.ideal()
    with pytest.raises(InputError, match="realistic"):
        load_profile(bare, "realistic")


def test_truth_differs_from_the_model(device):
    """The realistic plant has its own parameters: its M(p) differs from the model's by the
    body factors, within a few percent."""
    plant = SimulatedMunin(device, load_profile(device, "realistic"))
    p = (0.1, 0.02, -0.01)
    Mt = plant.model.mass_matrix(p)
    Mm = MuninModel(device).mass_matrix(p)
    rel = np.abs(np.diag(Mt) - np.diag(Mm)) / np.diag(Mm)
    assert np.all(rel > 1e-4) and np.all(rel < 0.03)


def test_torques_from_currents_saturate(device):
    plant = SimulatedMunin(device, load_profile(device, "realistic"))
    tau, i, sat = plant.torques_from_currents((3.0, -0.5, -4.0, 0.0))
    lim = device.actuation.current_limit
    assert sat and i.tolist() == [lim, -0.5, -lim, 0.0]
    np.testing.assert_allclose(tau, i * device.actuation.torque_per_amp)
    nosat = SimulatedMunin(device, replace(load_profile(device, "realistic"), current_saturation=False))
    tau2, i2, sat2 = nosat.torques_from_currents((3.0, 0.0, 0.0, 0.0))
    assert not sat2 and i2[0] == 3.0
