"""Predicted rendered dynamics: the linear closed loop of munin_cli.control.predict against the
real controller code (AdmittanceController) running on an exactly discretized linear plant."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import signal

from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions
from munin_cli.control.observer import design_observer
from munin_cli.control.predict import (
    closed_loop,
    dominant_mode,
    force_estimate_loop,
    mass_test_table,
    rendered_dynamics,
)


class DiagonalModel:
    """A decoupled stand-in for MuninModel: constant diagonal mass, no Coriolis, and an
    inverse Jacobian whose three first rows are the identity (tau_i = W_i)."""

    def __init__(self, masses, Ts=0.001):
        self.m = tuple(float(v) for v in masses)
        act = SimpleNamespace(torque_limit=1e9, torque_per_amp=1.0)
        self.device = SimpleNamespace(sample_time=Ts, actuation=act, geometry=None)
        self.rows = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))

    def _core(self, th, x, y, pdot):
        m0, m1, m2 = self.m
        return [0.0] * 4, self.rows, (m0, 0.0, 0.0, m1, 0.0, m2), None if pdot is None else (0.0, 0.0, 0.0)


def _simulate(masses, k_spring, gains, options, x0, n, Ts=0.001, filter_mode="derivative", force=(0.0, 0.0, 0.0)):
    design = design_observer(Ts, filter_mode=filter_mode)
    ctl = AdmittanceController(DiagonalModel(masses, Ts), design, gains, options)
    ctl.reset(x0, p_ref=(0.0, 0.0, 0.0))
    plants = []
    for i in range(3):
        sysd = signal.cont2discrete(
            (np.array([[0, 1], [-k_spring[i] / masses[i], 0]]), np.array([[0], [1 / masses[i]]]), np.eye(2), np.zeros((2, 1))),
            Ts,
            method="zoh",
        )
        plants.append((sysd[0], sysd[1][:, 0]))
    s = [np.array([x0[i], 0.0]) for i in range(3)]
    xs = np.empty((n, 3))
    for k in range(n):
        p = [s[i][0] for i in range(3)]
        xs[k] = p
        ctl.step_pose(p)
        wc = ctl.out.w_c
        for i in range(3):
            Ad, Bd = plants[i]
            s[i] = Ad @ s[i] + Bd * (wc[i] + force[i])
    return xs


CASES = [
    # (Md, KDd, KPd, options, filter mode)
    ((6.4e-5, 1.0, 6.0), (0, 0, 0), (0, 0, 0), ControllerOptions(), "derivative"),
    ((6.4e-5, 1.0, 6.0), (0, 0, 0), (0, 0, 0), ControllerOptions(), "whole"),
    ((1e-4, 0.5, 0.3), (0.002, 8.0, 20.0), (0.05, 300.0, 900.0), ControllerOptions(), "derivative"),
    ((1e-4, 0.5, 0.3), (0.002, 8.0, 20.0), (0.05, 300.0, 900.0), ControllerOptions(mass_compensation=False), "derivative"),
    ((1e-4, 0.5, 0.3), (0.002, 8.0, 20.0), (0.05, 300.0, 900.0), ControllerOptions(force_estimate=False), "whole"),
]


@pytest.mark.parametrize("md, kd, kp, options, mode", CASES)
def test_linear_loop_equals_the_controller_tick_by_tick(md, kd, kp, options, mode):
    masses = (6.4e-5, 0.2, 0.21)
    k_spring = (0.003, 118.0, 59.0)
    x0 = (0.02, 0.01, -0.01)
    n = 800
    xs = _simulate(masses, k_spring, AdmittanceGains(md=md, kd=kd, kp=kp), options, x0, n, filter_mode=mode)
    design = design_observer(0.001, filter_mode=mode)
    for i in range(3):
        loop = closed_loop(
            design, i, m=masses[i], md=md[i], kd=kd[i], kp=kp[i], k_spring=k_spring[i],
            force_estimate=options.force_estimate, mass_compensation=options.mass_compensation,
        )
        s = np.zeros(loop.A.shape[0])
        s[0] = x0[i]
        s[2] = x0[i]  # observer starts at the measured pose
        pred = np.empty(n)
        for k in range(n):
            pred[k] = (loop.C @ s)[0]
            s = loop.A @ s
        np.testing.assert_allclose(xs[:, i], pred, rtol=0, atol=1e-9 * abs(x0[i]))


def test_force_estimate_loop_is_unity_at_dc_and_low_pass():
    d = design_observer(0.001)
    for axis in range(3):
        for mode in ("derivative", "whole"):
            H = force_estimate_loop(d, axis, filter_mode=mode).force_estimate_response([0.1, 2 * math.pi * 400])
            assert abs(H[0]) == pytest.approx(1.0, rel=1e-4)
            assert abs(H[1]) < 0.1


def test_md_at_the_real_mass_renders_the_free_mass(capsys):
    """Md equal to the model mass (perfect model): the control wrench is zero, the handle is
    the bare mass on the spring: sqrt(k/m), undamped."""
    d = design_observer(0.001)
    mo = dominant_mode(closed_loop(d, 1, m=0.2, md=0.2, k_spring=118.0))
    assert mo.damped_frequency_rad_s == pytest.approx(math.sqrt(118.0 / 0.2), rel=1e-4)
    assert abs(mo.decay_rate_1_s) < 1e-6


def test_rendered_dynamics_low_frequency_limits():
    d = design_observer(0.001)
    r = rendered_dynamics(d, 1, m=0.2, md=1.0, kd=5.0, kp=100.0)
    assert r.stiffness == pytest.approx(100.0, rel=1e-4)  # KPd at DC
    r0 = rendered_dynamics(d, 1, m=0.2, md=1.0)
    assert abs(r0.stiffness) < 1e-3
    assert r0.mass[0] == pytest.approx(1.0, rel=1e-3)  # Md at low frequency
    assert abs(r0.damping[0]) < 1e-2


def test_mass_test_prediction_is_below_sqrt_k_over_md(capsys):
    """The thesis measured 4-14% below sqrt(k/Md) for Md = 1 and 6 kg (table 6-2); the
    prediction with the derivative filter lies in that direction; printed beside it."""
    d = design_observer(0.001)
    rows = mass_test_table(d, (6.4e-5, 0.2, 0.2))
    with capsys.disabled():
        print()
        for r in rows:
            print(
                f"  filter on {r['filter_mode']:10s} {r['axis']} Md {r['md_kg']:4g} kg: sqrt(k/Md) {r['expected_rad_s']:7.3f}, "
                f"predicted {r['frequency_rad_s']:7.3f} rad/s ({r['frequency_error_pct']:+6.2f} %), decay {r['decay_rate_1_s']:.4f} 1/s"
            )
    for r in rows:
        if r["filter_mode"] == "derivative" and r["md_kg"] > 0.5:
            assert -15.0 < r["frequency_error_pct"] < -1.0
