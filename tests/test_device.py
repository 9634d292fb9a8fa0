"""The device interface: units, signs, clipping and every call out of order (munin_cli/device).

The interface semantics are checked against a recording stand-in plant (so the torques the
adapter hands to the physics can be compared exactly) and against the real simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from munin_cli.device.base import DeviceClosed, DeviceFault, Status
from munin_cli.device.sim_device import TRUTH_COLUMNS, SimDevice, open_sim_device
from munin_cli.errors import InputError, MuninError
from munin_cli.model.kinematics import ik
from munin_cli.sim.environment import Environment, Spring


class Diverged(MuninError):
    pass


class RecordingPlant:
    """Four decoupled joints (double integrators, inertia J) with absolute encoders; records
    every joint torque it is stepped with."""

    def __init__(self, counts_per_rad: float, dt: float, q0=(0.1, 0.2, -0.3, 0.4), J=1e-3, diverge_at: int | None = None):
        self.cpr = counts_per_rad
        self.dt = dt
        self.J = J
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(4)
        self.t = 0.0
        self.torques: list[np.ndarray] = []
        self.diverge_at = diverge_at

    def step(self, tau):
        tau = np.asarray(tau, dtype=float)
        if self.diverge_at is not None and len(self.torques) >= self.diverge_at:
            raise Diverged("state blew up")
        self.torques.append(tau.copy())
        self.qd = self.qd + tau / self.J * self.dt
        self.q = self.q + self.qd * self.dt
        self.t += self.dt

    @property
    def t_s(self):
        return self.t

    @property
    def q_true(self):
        return self.q.copy()

    @property
    def qdot_true(self):
        return self.qd.copy()

    @property
    def tau_fric_true(self):
        return np.zeros(4)

    def encoder_counts(self):
        return np.floor(self.q * self.cpr).astype(np.int64)


@pytest.fixture()
def dev(munin_device):
    counts_per_rad = munin_device.sensing.counts_per_joint_rev(munin_device.actuation.gear_ratio) / (2 * math.pi)
    plant = RecordingPlant(counts_per_rad, munin_device.sample_time)
    return SimDevice(munin_device, plant, decoupled=True)


def test_constants_and_counts_to_angles(dev, munin_device):
    assert dev.sample_time_s == munin_device.sample_time
    assert dev.counts_per_rad == pytest.approx(11780 / (2 * math.pi))
    assert dev.torque_per_amp == pytest.approx(5.89 * 0.0389)
    np.testing.assert_allclose(dev.counts_to_angles([11780, -5890, 0, 1]), [2 * math.pi, -math.pi, 0.0, 2 * math.pi / 11780])
    s = dev.read()
    assert s.counts.dtype == np.int64 and s.counts.shape == (4,)
    np.testing.assert_allclose(s.q_rad, dev.counts_to_angles(s.counts))
    # quantized angle within one count below the true angle (floor encoder of the stand-in)
    assert np.all(s.q_rad <= dev.plant.q_true) and np.all(dev.plant.q_true - s.q_rad < 1 / dev.counts_per_rad)


def test_read_does_not_advance_and_command_advances_one_period(dev):
    s0 = dev.read()
    s1 = dev.read()
    assert s0.t_s == s1.t_s == 0.0
    dev.enable()
    dev.command([0.1, 0, 0, 0])
    assert dev.read().t_s == pytest.approx(dev.sample_time_s)
    assert len(dev.plant.torques) == 1


def test_sign_and_scale_of_torque(dev):
    dev.enable()
    res = dev.command([1.0, -0.5, 0.25, 0.0])
    assert res.enabled and not res.clipped
    np.testing.assert_array_equal(res.applied_A, [1.0, -0.5, 0.25, 0.0])
    np.testing.assert_allclose(dev.plant.torques[-1], dev.torque_per_amp * np.array([1.0, -0.5, 0.25, 0.0]), rtol=0, atol=1e-15)
    for _ in range(20):
        dev.command([1.0, -0.5, 0.25, 0.0])
    q = dev.read().truth.q
    # positive current -> positive (CCW) joint motion
    assert q[0] > 0.1 and q[1] < 0.2 and q[2] > -0.3 and q[3] == pytest.approx(0.4)
    np.testing.assert_array_equal(dev.read().currents_A, [1.0, -0.5, 0.25, 0.0])


def test_clipping_reported(dev):
    lim = dev.current_limit_A
    dev.enable()
    res = dev.command([3.0, -4.0, 2.4, -2.5])
    assert res.clipped and res.enabled
    np.testing.assert_array_equal(res.applied_A, [lim, -lim, 2.4, -2.5])
    np.testing.assert_allclose(dev.plant.torques[-1], dev.torque_per_amp * np.array([lim, -lim, 2.4, -2.5]))
    res = dev.command([lim, -lim, 0, 0])  # exactly at the limit: not clipped
    assert not res.clipped


def test_command_before_enable_gives_no_torque(dev):
    res = dev.command([1.0, 1.0, 1.0, 1.0])
    assert not res.enabled and not res.clipped
    np.testing.assert_array_equal(res.applied_A, np.zeros(4))
    np.testing.assert_array_equal(dev.plant.torques[-1], np.zeros(4))
    assert dev.read().t_s == pytest.approx(dev.sample_time_s)  # time still advances (lockstep)
    assert dev.read().status == Status(enabled=False)
    res = dev.command([9.0, 0, 0, 0])
    assert res.clipped and not res.enabled  # over-limit request is still reported


def test_disable_zeroes_and_is_always_allowed(dev):
    dev.disable()  # before enable
    dev.enable()
    dev.command([1.0, 1.0, 1.0, 1.0])
    dev.disable()
    assert not dev.read().status.enabled
    np.testing.assert_array_equal(dev.read().currents_A, np.zeros(4))
    res = dev.command([1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(res.applied_A, np.zeros(4))
    np.testing.assert_array_equal(dev.plant.torques[-1], np.zeros(4))
    dev.close()
    dev.disable()  # after close


def test_calls_after_close(dev):
    dev.enable()
    dev.close()
    assert dev.closed and not dev.enabled
    with pytest.raises(DeviceClosed):
        dev.read()
    with pytest.raises(DeviceClosed):
        dev.command([0, 0, 0, 0])
    with pytest.raises(DeviceClosed):
        dev.enable()
    dev.close()  # harmless
    assert isinstance(DeviceClosed("x"), MuninError) and DeviceClosed.exit_code == 1


def test_non_finite_command_latches_fault(dev):
    dev.enable()
    res = dev.command([math.nan, 0, 0, 0])
    assert not res.enabled
    np.testing.assert_array_equal(res.applied_A, np.zeros(4))
    np.testing.assert_array_equal(dev.plant.torques[-1], np.zeros(4))
    st = dev.read().status
    assert st.fault and not st.enabled and not st.ok
    with pytest.raises(DeviceFault):
        dev.enable()
    dev.command([math.inf, 0, 0, 0])  # still zero torque
    np.testing.assert_array_equal(dev.plant.torques[-1], np.zeros(4))


def test_estop_and_fault_refuse_enable(dev):
    dev.enable()
    dev.inject_estop()
    st = dev.read().status
    assert st.estop and not st.enabled
    with pytest.raises(DeviceFault):
        dev.enable()
    res = dev.command([1, 1, 1, 1])
    np.testing.assert_array_equal(res.applied_A, np.zeros(4))
    dev.release_estop()
    dev.enable()
    dev.inject_fault()
    with pytest.raises(DeviceFault):
        dev.enable()


def test_divergence_latches_fault_and_stops_time(munin_device):
    cpr = munin_device.sensing.counts_per_joint_rev(munin_device.actuation.gear_ratio) / (2 * math.pi)
    plant = RecordingPlant(cpr, munin_device.sample_time, diverge_at=3)
    dev = SimDevice(munin_device, plant, decoupled=True)
    dev.enable()
    for _ in range(3):
        dev.command([0.1, 0, 0, 0])
    with pytest.raises(Diverged):
        dev.command([0.1, 0, 0, 0])
    st = dev.read().status
    assert st.fault and not st.enabled
    t = dev.read().t_s
    res = dev.command([0.1, 0, 0, 0])  # no exception, no stepping of the broken plant
    np.testing.assert_array_equal(res.applied_A, np.zeros(4))
    assert dev.read().t_s == t


def test_limit_switches(munin_device):
    cpr = munin_device.sensing.counts_per_joint_rev(munin_device.actuation.gear_ratio) / (2 * math.pi)
    plant = RecordingPlant(cpr, munin_device.sample_time, q0=(0.1, 0.2, -0.3, 0.4))
    dev = SimDevice(munin_device, plant, decoupled=True, limit_switch_angles_rad=[0.0, 0.3, -0.2, 0.5], limit_switch_sides=[1, 1, -1, -1])
    assert dev.read().limit_switches == (True, False, True, True)
    with pytest.raises(InputError):
        SimDevice(munin_device, plant, limit_switch_angles_rad=[0, 0, 0, 0])
    assert SimDevice(munin_device, plant).read().limit_switches == (False,) * 4


def test_truth_in_decoupled_mode_has_no_pose(dev):
    s = dev.read()
    assert len(s.truth.values) == len(TRUTH_COLUMNS)
    assert all(math.isnan(v) for v in s.truth.values[:9])
    np.testing.assert_array_equal(s.truth.q, dev.plant.q_true)


# ----------------------------------------------------------------------------- real simulator
def test_real_simulator_adapter(munin_device):
    p0 = np.array([0.1, 0.01, -0.02])
    dev = open_sim_device(munin_device, "ideal", p0=p0, seed=3)
    s = dev.read()
    assert s.t_s == 0.0
    np.testing.assert_allclose(s.truth.p, p0, atol=1e-12)
    np.testing.assert_allclose(s.truth.q, ik(munin_device.geometry, p0), atol=1e-9)
    np.testing.assert_allclose(s.q_rad, s.truth.q, atol=1.0 / dev.counts_per_rad + 1e-12)
    dev.command([1, 1, 1, 1])  # not enabled: no torque, time advances
    s1 = dev.read()
    assert s1.t_s == pytest.approx(dev.sample_time_s)
    np.testing.assert_allclose(s1.truth.p, p0, atol=1e-12)
    dev.enable()
    res = dev.command([5.0, 0.0, 0.0, 0.0])
    assert res.clipped
    for _ in range(30):
        dev.command([1.0, 0.0, 0.0, 0.0])
    assert dev.read().truth.q[0] > s.truth.q[0]  # positive current turns joint 1 CCW
    assert dev.description["profile"] == "ideal"
    dev.close()
    with pytest.raises(DeviceClosed):
        dev.read()


def test_fast_truth_equals_public_properties(munin_device):
    env = Environment(springs=[Spring(80.0, (0.01, -0.01))])
    for kw in (dict(p0=(0.1, 0.01, -0.02), environment=env), dict(p0=(0.0, 0.0, 0.0)), dict(decoupled=True, q0=ik(munin_device.geometry, (0, 0, 0)))):
        dev = open_sim_device(munin_device, "realistic", **kw)
        assert dev._fast_truth
        dev.enable()
        for k in range(40):
            dev.command([0.3, -0.2, 0.1, 0.2])
            s = dev.read()
            fast = s.truth.values
            slow = dev._truth_values_public(dev.plant)
            assert len(fast) == len(slow) == len(TRUTH_COLUMNS)
            np.testing.assert_array_equal(np.array(fast), np.array(slow))
        if not dev.decoupled:
            assert np.any(np.array(fast[9:13]) != 0.0)  # friction acted
        if "environment" in kw:
            assert abs(fast[8]) > 0.5  # the spring's force (y) is in the truth


def test_unknown_profile_is_input_error(munin_device):
    with pytest.raises(InputError, match="^profile: expected"):
        open_sim_device(munin_device, "nope")
