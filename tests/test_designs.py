"""Issue 14: force estimators and admittance laws beyond the thesis (designs.py, estimators.py),
their store, and their predicted closed loop built from the controller code."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from munin_cli.control import observer_store
from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions
from munin_cli.control.designs import make_design
from munin_cli.control.estimators import kalman_gain
from munin_cli.control.predict import LinearAxisModel, closed_loop, design_mass_test, dominant_mode, estimate_response, linear_loop

DESIGNS = {
    "thesis": {},
    "thesis-virtual": {"law": "virtual"},
    "momentum": {"estimator": "momentum", "xy_hz": 40.0, "zeta": 0.7},
    "momentum-virtual": {"estimator": "momentum", "law": "virtual", "xy_hz": 40.0, "zeta": 0.7},
    "kalman": {"estimator": "kalman"},
    "kalman-virtual": {"estimator": "kalman", "law": "virtual"},
}


@pytest.fixture(scope="module")
def designs(munin_device):
    return {k: make_design(munin_device, name=k, **kw) for k, kw in DESIGNS.items()}


def test_the_thesis_design_is_unchanged(munin_device):
    from munin_cli.control.observer import design_observer

    d = make_design(munin_device)
    assert d == dataclasses.replace(design_observer(munin_device.sample_time), name="")
    assert d.is_thesis and d.estimator == "thesis" and d.law == "thesis"


def test_linear_loop_from_the_controller_equals_the_hand_written_thesis_loop(designs):
    d = designs["thesis"]
    for md, kd, kp, k in ((1.0, 0.0, 0.0, 118.0), (0.3, 8.0, 300.0, 59.0)):
        a = closed_loop(d, 1, m=0.2, md=md, kd=kd, kp=kp, k_spring=k)
        b = linear_loop(d, 1, m=0.2, md=md, kd=kd, kp=kp, k_spring=k)
        np.testing.assert_allclose(b.A, a.A, atol=1e-12)
        np.testing.assert_allclose(b.B, a.B, atol=1e-15)
        np.testing.assert_allclose(b.C_w, a.C_w, atol=1e-9)


@pytest.mark.parametrize("key", [k for k in DESIGNS if k != "thesis"])
def test_linear_loop_equals_the_controller_tick_by_tick(designs, key):
    """The controller on an exactly discretized plant (x axis, spring, gains) against the
    linear loop: all state is captured by axis_state (else the two would part)."""
    d = designs[key]
    Ts = d.sample_time_s
    masses, k, md, kd, kp = (6.4e-5, 0.2, 0.21), 118.0, 0.5, 2.0, 50.0
    ctl = AdmittanceController(LinearAxisModel(masses, Ts), d, AdmittanceGains(md=(6.4e-5, md, 0.3), kd=(0, kd, 0), kp=(0, kp, 0)),
                               ControllerOptions(friction_compensation=False, coriolis="none"))
    x0 = 0.01
    ctl.reset((0.0, x0, 0.0), p_ref=(0.0, 0.0, 0.0))
    sysd = signal.cont2discrete((np.array([[0, 1], [-k / 0.2, 0]]), np.array([[0], [1 / 0.2]]), np.eye(2), np.zeros((2, 1))), Ts)
    s = np.array([x0, 0.0])
    loop = linear_loop(d, 1, m=0.2, md=md, kd=kd, kp=kp, k_spring=k)
    z = np.concatenate([[x0, 0.0], ctl.axis_state(1)])
    for n in range(600):
        assert abs(s[0] - z[0]) <= 1e-9 * x0, n
        ctl.step_pose((0.0, s[0], 0.0))
        F = 0.3 if n > 100 else 0.0
        s = sysd[0] @ s + sysd[1][:, 0] * (ctl.out.w_c[1] + F)
        z = loop.A @ z + loop.B[:, 0] * F


@pytest.mark.parametrize("key", list(DESIGNS))
def test_store_round_trip(tmp_path, designs, key):
    d = designs[key]
    observer_store.save(tmp_path, d)
    back = observer_store.load_named(tmp_path, key)
    assert back == d
    assert type(back).from_dict(d.to_dict()) == d


def test_kalman_gain_is_the_steady_state_of_the_covariance_recursion():
    m, Ts, r, f, q = 0.2, 1e-3, 1.3e-5, 0.008, 20.0
    A = np.array([[1.0, Ts, Ts * Ts / (2 * m)], [0.0, 1.0, Ts / m], [0.0, 0.0, 1.0]])
    g = np.array([Ts * Ts / (2 * m), Ts / m, 0.0])
    Q = f * f * np.outer(g, g)
    Q[2, 2] += q * q * Ts
    P = np.eye(3)
    H = np.array([1.0, 0.0, 0.0])
    for _ in range(200000):
        K = P @ H / (H @ P @ H + r * r)
        P = A @ ((np.eye(3) - np.outer(K, H)) @ P) @ A.T + Q
        K_new = P @ H / (H @ P @ H + r * r)
        if np.allclose(K_new, K, rtol=1e-12, atol=0):
            break
    np.testing.assert_allclose(kalman_gain(m, Ts, r, f, q), K_new, rtol=1e-6)


@pytest.mark.parametrize("key", list(DESIGNS))
def test_every_estimate_is_exact_at_dc_and_the_prediction_is_stable(designs, key):
    d = designs[key]
    for axis, m in ((0, 6.4e-5), (1, 0.2)):
        g = estimate_response(d, axis, [2 * math.pi * 1e-3], m=m)[0]
        assert abs(g - 1) < 1e-3
    if d.law == "virtual" and d.estimator != "thesis":
        # within the 1 %: the low-pass on the lead's derivative (designs.DEFAULT_LEAD_HZ)
        # makes the virtual mass look 0.2-0.3 % lighter at 0.2 kg (0.75-0.8 % instead of 0.45-0.54 %)
        for r in design_mass_test(d, (6.4e-5, 0.1998, 0.2001)):
            assert r["decay_rate_1_s"] > 0 and abs(r["frequency_error_pct"]) < 1.0, r


def test_virtual_law_predicted_stable_over_springs_and_masses(designs):
    """With the auto lead the kalman and momentum virtual designs stay damped from the handle's
    own mass to 20 kg and 50-400 N/m (the energy a late estimate injects is given back)."""
    for key in ("kalman-virtual", "momentum-virtual"):
        d = designs[key]
        for k in (50.0, 118.0, 400.0):
            for md in (0.2, 0.5, 1.0, 6.0, 20.0):
                mo = dominant_mode(linear_loop(d, 1, m=0.1998, md=md, k_spring=k))
                assert mo.decay_rate_1_s > 0, (key, k, md, mo)


def test_the_virtual_law_low_passes_the_lead(munin_device):
    """The lead fed to the virtual model is ``lead_s`` times the estimate's backward difference,
    through a first-order low-pass at ``lead_hz``: for a jump of the estimate, ``alpha lead/Ts
    dW (1 - alpha)^n`` on the n-th tick after it, ``alpha = 1 - exp(-2 pi f Ts)``; with
    ``lead_hz = 0`` a single spike ``lead/Ts dW`` (as before the filter)."""
    Ts = munin_device.sample_time
    for f in (0.0, 100.0):
        d = make_design(munin_device, estimator="kalman", law="virtual", lead_hz=f)
        lead = d.law_params["lead_s"][1]
        md = 0.5
        ctl = AdmittanceController(LinearAxisModel((6.4e-5, 0.2, 0.2), Ts), d, AdmittanceGains(md=(6.4e-5, md, 0.3), kd=(0, 0, 0), kp=(0, 0, 0)),
                                   ControllerOptions(friction_compensation=False, coriolis="none"))
        ctl.reset((0.0, 0.0, 0.0))
        seq = [0.0] * 5 + [2.0] * 15  # the estimate in x [N]: a 2 N jump at tick 5
        k = {"n": 0}
        ctl.observer.wrench = lambda M: (0.0, seq[k["n"]], 0.0)
        got = []
        for n in range(len(seq)):
            k["n"] = n
            ctl.step_pose((0.0, 0.0, 0.0))
            got.append(ctl.out.pddot_d[1] * md - seq[n])  # what the lead added to the estimate
        a = 1.0 - math.exp(-2 * math.pi * f * Ts) if f > 0 else 1.0
        want = [0.0] * 5 + [a * lead / Ts * 2.0 * (1 - a) ** j for j in range(15)]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_the_virtual_model_does_not_wind_up_when_the_motors_saturate(munin_device, tmp_path):
    """The step grid's lightly damped 5 cm x step at 0.2 KPd,max saturates the motors for tens of
    ms; the virtual model advancing at the unrealised acceleration ran away from the handle, which
    then overshot to 7.6 cm, out of the workspace (the run stopped). With the saturated part of
    the command taken off the virtual acceleration the handle follows the rendered step."""
    from conftest import run_protocol_plans

    from munin_cli.logs import read_run
    from munin_cli.protocols import step

    d = make_design(munin_device, estimator="kalman", law="virtual", name="kv")
    observer_store.save(tmp_path / "observers", d)
    pf = Path(__file__).resolve().parents[1] / "protocols" / "step.toml"
    cfg = step.load_config(pf)
    plans = [p for p in step.plan(cfg) if p.name == "grid-k0.2-z0.2-x"]
    assert len(plans) == 1
    runs = run_protocol_plans(plans, munin_device, tmp_path, profile="realistic", protocol_file=pf, safety=cfg.safety)
    meta, df = read_run(runs[0])
    assert (df.saturation_gain < 0.9).sum() > 10  # the motors did saturate
    x = df.p_x_m.to_numpy()
    ideal_peak = 0.025 + 0.05 * math.exp(-math.pi * 0.2 / math.sqrt(1 - 0.2**2))  # 5 cm step from -2.5 cm, zeta 0.2
    assert x.max() < ideal_peak + 0.005, (x.max(), ideal_peak)


@pytest.mark.parametrize("args, expected", [
    (("--kalman-q-w", "3"), "--kalman-q-w: not used by --estimator thesis (only by --estimator kalman)"),
    (("--law", "virtual", "--current-noise", "0.01"), "--current-noise: not used by --estimator thesis (only by --estimator kalman)"),
    (("--lead", "0.01"), "--lead: not used by --law thesis (only by --law virtual)"),
    (("--estimator", "kalman", "--inner-hz", "15"), "--inner-hz: not used by --law thesis (only by --law virtual)"),
    (("--estimator", "kalman", "--law", "virtual", "--xy-hz", "30"), "--xy-hz: not used by --estimator kalman (only by --estimator thesis or momentum)"),
    (("--estimator", "momentum", "--filter-hz", "5"), "--filter-hz: not used by --estimator momentum (only by --estimator thesis)"),
    (("--estimator", "kalman", "--kalman-q-w", "-1"), "--kalman-q-w: expected a random-walk intensity > 0 N/sqrt(s), got -1"),
    (("--estimator", "kalman", "--current-noise", "100"), "--current-noise: expected a current in [0, 2.5] A (the device's current limit)"),
])
def test_place_observer_refuses_options_its_design_does_not_use(run_cli, tmp_path, args, expected):
    """An option of another design was stored and silently ignored (--lead with the thesis law,
    --kalman-q-w with the thesis estimator, the poles and filter B with the Kalman filter); a
    negative --kalman-q-w said 'kalman: no steady-state gain ... choose a smaller noise or
    intensity', and a bad --current-noise 'current noise: ...', neither naming the option."""
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "place-observer", "--no-activate", *args)
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("munin: error: " + expected), r.stderr
    assert not (d / "observers").exists() or not list((d / "observers").glob("*.toml"))


def test_place_observer_accepts_the_options_of_its_design(run_cli, tmp_path):
    r = run_cli("--data-dir", tmp_path / "d", "place-observer", "--no-activate", "--estimator", "kalman", "--law", "virtual",
                "--kalman-q-w", "4", "--current-noise", "0.002", "--lead-hz", "80", "--json")
    assert r.exit_code == 0, r.stderr
    import json

    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["estimator_params"]["kalman_q_w"][1] == 4.0 and out["law_params"]["lead_hz"] == [80.0, 80.0, 80.0]


def test_place_observer_prints_what_its_estimator_uses(run_cli, tmp_path):
    """The Kalman design's printout showed the thesis observer's L matrix and filter B (which it
    does not use) and not its own q_w and gains; a mode that does not oscillate (thesis, filter
    on the whole estimate, 6 kg) printed a frequency error of -100.00 %."""
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "place-observer", "--no-activate", "--estimator", "kalman", "--law", "virtual")
    assert r.exit_code == 0, r.stderr
    assert "L_pdot" not in r.stdout and "filter B" not in r.stdout and "poles:" not in r.stdout, r.stdout
    assert "q_w [N m/sqrt(s), N/sqrt(s)]: 0.0125, 5, 5" in r.stdout and "gain k_w" in r.stdout and "current noise: 0.003 A" in r.stdout
    r = run_cli("--data-dir", d, "place-observer", "--no-activate")
    assert r.exit_code == 0 and "L_pdot [1/s]" in r.stdout and "filter B (10 Hz" in r.stdout, r.stdout
    row = next(ln for ln in r.stdout.splitlines() if ln.split()[:3] == ["whole", "x", "6"])
    assert row.split()[4:6] == ["none", "-"] and "-100" not in row, row
