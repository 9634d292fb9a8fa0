"""Known-answer tests (issue 17): each result is checked against an answer computed here,
independently of the code under test.

- closed-chain sliding friction against the friction law of docs/simulator.md, computed from
  the device file's raw profile values, and against the energy balance;
- step-response metrics on synthetic responses with closed-form metrics;
- the controller's thesis-mode Coriolis term, tick by tick, against (M(p_k) - M(p_{k-1})) / Ts
  pdot_hat_k and against the model's ``coriolis_thesis``;
- the friction ``compare`` verdict (Welch + Holm + floor) on both sides of the significance level and of the floor.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pandas as pd
import pytest

from conftest import DEVICE_FILE
from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions
from munin_cli.control.observer import design_observer
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.kinematics import fk, forward_jacobian
from munin_cli.protocols import friction as pf
from munin_cli.protocols import step
from munin_cli.protocols.common import PDOT_HAT_COLUMNS, POSE_COLUMNS, REF_COLUMNS
from munin_cli.sim.plant import SimulatedMunin
from munin_cli.sim.profiles import load_profile


# =============================================================================================
# 1. Sliding friction in the closed chain
# =============================================================================================
def _raw_friction_law(name: str) -> dict:
    """The friction parameters of ``[profiles.<name>]`` read straight from the device file's
    TOML (not through munin_cli.sim.profiles): the ``base`` chain resolved (later keys win) and
    the scales applied, as the profiles.py docstring documents: ``Fc = coulomb * coulomb_scale``,
    ``b = viscous * viscous_scale``."""
    profiles = tomllib.loads(DEVICE_FILE.read_text(encoding="utf-8"))["profiles"]
    chain, n = [], name
    while n is not None:
        chain.append(profiles[n])
        n = profiles[n].get("base")
    tbl: dict = {}
    for t in reversed(chain):
        tbl.update(t)
    cs = tbl.get("coulomb_scale", [1.0] * 4)
    vsc = tbl.get("viscous_scale", [1.0] * 4)
    return {
        "cpos": [c * s for c, s in zip(tbl["coulomb_pos_Nm"], cs)],
        "cneg": [c * s for c, s in zip(tbl["coulomb_neg_Nm"], cs)],
        "r": list(tbl["stribeck_ratio"]),
        "vs": list(tbl["stribeck_velocity_rad_s"]),
        "b": [v * s for v, s in zip(tbl["viscous_Nms_rad"], vsc)],
    }


def _dry_level(law: dict, j: int, u_start: float, direction: float) -> float:
    """docs/simulator.md: a joint sliding in ``direction`` over a substep meets the Stribeck
    level ``Fc (1 + (r - 1) exp(-(w/v_s)^2))`` evaluated at the substep's start rate when it
    was already moving that way, and the static level ``r Fc`` when it starts at rest or
    reverses. Returns the dry friction torque ON the joint (it opposes ``direction``)."""
    fc = law["cpos"][j] if direction > 0 else law["cneg"][j]
    if u_start * direction > 0.0:
        level = fc * (1.0 + (law["r"][j] - 1.0) * math.exp(-((u_start / law["vs"][j]) ** 2)))
    else:
        level = law["r"][j] * fc
    return -direction * level


def _circle_reference(t: float):
    """A 1.2 cm circle at 0.5 Hz with theta swinging 0.15 rad at 0.35 Hz: every joint turns
    both ways, through the Stribeck range (up to about 0.34 rad/s)."""
    w, wt = 2 * math.pi * 0.5, 2 * math.pi * 0.35
    p = np.array([0.15 * math.sin(wt * t), 0.012 * math.cos(w * t) - 0.012, 0.012 * math.sin(w * t)])
    v = np.array([0.15 * wt * math.cos(wt * t), -0.012 * w * math.sin(w * t), 0.012 * w * math.cos(w * t)])
    return p, v


@pytest.mark.parametrize("profile_name", ["realistic", "cable-replaced"])
def test_closed_chain_sliding_friction_follows_the_law(munin_device, profile_name):
    """The assembled mechanism, driven through the motors along a circle by a pose PD on the
    true state (a test input), 1.5 s. Each control period is one substep (the default), so
    ``tau_fric_true`` is the friction torque the plant applied over the period. For each joint
    and tick the expected torque is computed here from the device file's raw numbers:

    - sliding (end rate ``w`` != 0): the dry level of :func:`_dry_level` at the start rate
      ``u`` plus the implicit viscous term ``-b w`` (docs/simulator.md, steps 2-3: ``u`` and
      ``w`` are the joint rates ``J(p_mid) v`` and ``J(p_mid) v+`` at the substep's mid pose
      ``p_mid = p + h/2 v``, from the logged true poses and velocities);
    - stuck (``w`` = 0 to rounding): any torque inside the static box ``[-r Fc+, r Fc-]``.

    Sliding torques must match to 1e-12 N m (rounding of the same arithmetic; the levels are
    1e-2 N m, so a wrong exponent, direction, level or viscous rate is off by 1e-5 N m or much
    more). Independently of the reported torques, the energy balance with the law's torques
    must close: motor work + friction work = change of kinetic energy, per period with the
    true joint displacements (IK), to 1e-7 of the friction work (the scheme's residual on this
    motion, deterministic, is 0.6-1.3e-9 of it; the viscous work alone is about 6 % of it, so
    viscous friction applied 1 % off its reported value is 6000 times the tolerance)."""
    dev = munin_device
    law = _raw_friction_law(profile_name)
    p0, v0 = _circle_reference(0.0)
    plant = SimulatedMunin(dev, load_profile(dev, profile_name), p0=p0, pdot0=v0)
    assert plant.n_substeps == 1
    T = plant.control_period_s
    model = plant.model
    K, D = np.array([0.5, 2000.0, 2000.0]), np.array([0.01, 40.0, 40.0])
    ke0 = plant.kinetic_energy()
    q = plant.q_true
    w_motor = w_fric_law = 0.0
    n_slide = np.zeros(4, int)
    n_stuck = np.zeros(4, int)
    n_reverse = np.zeros(4, int)
    slow = np.zeros(4, bool)  # sliding with |u| < v_s / 2 (the Stribeck hump)
    fast = np.zeros(4, bool)  # sliding with |u| > 1.5 v_s (Coulomb + viscous)
    worst = 0.0
    for k in range(1500):
        p, v = plant.p_true, plant.pdot_true
        pr, vr = _circle_reference(k * T)
        tau = forward_jacobian(dev.geometry, p).T @ (K * (pr - p) + D * (vr - v))
        plant.step(tau)
        f_plant = plant.tau_fric_true
        J = model.inverse_jacobian(p + 0.5 * T * v)
        u, w = J @ v, J @ plant.pdot_true
        dq = plant.q_true - q
        q = plant.q_true
        f_law = np.empty(4)
        for j in range(4):
            if abs(w[j]) <= 1e-12:  # stuck: set-valued, inside the static box
                n_stuck[j] += 1
                assert -law["r"][j] * law["cpos"][j] - 1e-12 <= f_plant[j] <= law["r"][j] * law["cneg"][j] + 1e-12
                f_law[j] = f_plant[j]
                continue
            direction = math.copysign(1.0, w[j])
            f_law[j] = _dry_level(law, j, u[j], direction) - law["b"][j] * w[j]
            worst = max(worst, abs(f_plant[j] - f_law[j]))
            assert f_plant[j] == pytest.approx(f_law[j], abs=1e-12, rel=0), (k, j, u[j], w[j])
            n_slide[j] += 1
            if u[j] * direction <= 0.0:
                n_reverse[j] += 1
            slow[j] |= abs(u[j]) < 0.5 * law["vs"][j] and u[j] * direction > 0.0
            fast[j] |= abs(u[j]) > 1.5 * law["vs"][j]
        w_motor += float(tau @ dq)
        w_fric_law += float(f_law @ dq)
    dke = plant.kinetic_energy() - ke0
    residual = w_motor + w_fric_law - dke
    print(
        f"\n{profile_name}: sliding ticks per joint {n_slide.tolist()}, stuck {n_stuck.tolist()}, "
        f"reversing {n_reverse.tolist()}; worst |tau_fric - law| {worst:.2e} N m; motor work {w_motor:.6e} J, "
        f"friction work (law) {w_fric_law:.6e} J, dKE {dke:.3e} J, residual {residual:.2e} J"
    )
    # the run exercised what it claims: every joint slid both through the Stribeck hump and
    # above it, some joints stuck or reversed within a tick
    assert np.all(n_slide > 1000) and np.all(slow) and np.all(fast)
    assert n_stuck.sum() > 0 and n_reverse.sum() > 0
    assert w_fric_law < -0.01
    assert abs(residual) <= 1e-7 * abs(w_fric_law)


# =============================================================================================
# 2. Step-response metrics on synthetic responses
# =============================================================================================
DT = 0.001
T_STEP = 0.05
DURATION = 1.5
STEP_X = 0.05
MD_X = 0.2


def _step_case(zeta: float, kp: float, settle_band: float = 0.02, steady_window_s: float = 0.2):
    """A parsed step protocol with one x run whose desired dynamics are ``MD_X``, ``kp`` and
    ``kd = 2 zeta sqrt(kp MD_X)``, and its run spec."""
    cfg = step.parse(
        {
            "axes": ["x"],
            "steps": [0.5, STEP_X, 0.05],
            "md": [6.389e-5, MD_X, 0.2],
            "step_at_s": T_STEP,
            "duration_s": DURATION,
            "settle_band": settle_band,
            "steady_window_s": steady_window_s,
            "grid": {"kpd_max": [0.4, kp, kp], "kpd_scales": [1.0], "zetas": [zeta]},
            "comparison": {"variants": []},
        }
    )
    (spec,) = step.plan(cfg)  # opaque here: the run starts at -step/2 and steps to +step/2 (step.py docstring)
    return cfg, spec


def _log(y_of_tau) -> pd.DataFrame:
    """A synthetic step-run log: x = start + step * y(t - t_step) after the jump (start
    before), theta = y = 0, the reference jumping from -step/2 to +step/2 at t_step."""
    n = round(DURATION / DT)
    k = np.arange(n)
    t = k * DT
    tau = (k - round(T_STEP / DT)) * DT  # time since the jump, exact on the grid
    x = np.where(tau >= 0.0, -STEP_X / 2 + STEP_X * y_of_tau(np.maximum(tau, 0.0)), -STEP_X / 2)
    ref_x = np.where(tau >= 0.0, STEP_X / 2, -STEP_X / 2)
    cols = {"t_s": t, POSE_COLUMNS[0]: 0.0 * t, POSE_COLUMNS[1]: x, POSE_COLUMNS[2]: 0.0 * t}
    cols.update({c: 0.0 * t for c in PDOT_HAT_COLUMNS})
    cols.update({REF_COLUMNS[0]: 0.0 * t, REF_COLUMNS[1]: ref_x, REF_COLUMNS[2]: 0.0 * t})
    return pd.DataFrame(cols)


def _underdamped(zeta: float, wn: float):
    """Unit step response of ``s^2 + 2 zeta wn s + wn^2`` (from rest):
    ``1 - exp(-zeta wn t) / sqrt(1 - zeta^2) sin(wd t + acos zeta)``."""
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    phi = math.acos(zeta)
    return lambda tau: 1.0 - np.exp(-zeta * wn * tau) / math.sqrt(1.0 - zeta * zeta) * np.sin(wd * tau + phi)


def _grid_after(t_cross: float) -> float:
    """The first sample time (since the jump) at or after ``t_cross``: where a first-crossing
    metric on 1 kHz samples lands."""
    return math.ceil(t_cross / DT - 1e-9) * DT


def test_step_metrics_second_order_known_overshoot_and_ideal():
    """Zeta 0.3 and wn chosen so the first peak, pi / wd = 0.100 s after the jump, falls on a
    sample: overshoot = 100 exp(-zeta pi / sqrt(1 - zeta^2)) = 37.23 % to rounding (1e-9 %).
    The response is the desired dynamics' own closed-form step response, so the rms from the
    ideal (the protocol's exact ZOH simulation of the same ODE) is 0 to the ODE solution's
    accuracy (1e-9 of the step); and the same response plus a known ripple a sin(2 pi 5 t)
    over a whole number of periods has rms a / sqrt(2) (1e-9 relative)."""
    zeta = 0.3
    wd = math.pi / 0.100
    wn = wd / math.sqrt(1.0 - zeta * zeta)
    cfg, spec = _step_case(zeta, MD_X * wn * wn)
    m = step.step_metrics(_log(_underdamped(zeta, wn)), spec, cfg)
    assert m["kpd"] == pytest.approx(MD_X * wn * wn, rel=1e-12) and m["kdd"] == pytest.approx(2.0 * zeta * wn * MD_X, rel=1e-12)
    expected_overshoot = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta * zeta))
    print(f"\novershoot {m['overshoot_pct']:.9f} % (closed form {expected_overshoot:.9f} %), rms from ideal {m['rms_from_ideal']:.2e} m")
    assert m["overshoot_pct"] == pytest.approx(expected_overshoot, abs=1e-9)
    assert m["rms_from_ideal"] <= 1e-9 * STEP_X
    assert m["cross_theta_peak"] == 0.0 and m["cross_y_peak"] == 0.0 and m["cross_coupling_peak"] == 0.0
    assert m["saturated_pct"] == 0.0

    a = 1e-4
    df = _log(_underdamped(zeta, wn))
    df[POSE_COLUMNS[1]] += a * np.sin(2 * math.pi * 5.0 * df["t_s"].to_numpy())  # sin^2 makes 15 whole periods in 1.5 s: its sample mean is 1/2
    m2 = step.step_metrics(df, spec, cfg)
    assert m2["rms_from_ideal"] == pytest.approx(a / math.sqrt(2.0), rel=1e-9)


def test_step_metrics_first_order_known_rise_settling_and_steady_error():
    """First-order response ``y = g (1 - exp(-t/tau))``, tau = 0.037 s.

    Gain g = 1: rise 10-90 % = tau ln 9; settling into the 2 % band = tau ln 50; no overshoot;
    steady error 0 (the tail exp(-1.25/tau) is 2e-15). Each first crossing lands on the first
    sample at or after it, so rise and settling are the grid times after the closed-form
    crossings exactly (1e-12 s), and within one sample (1 ms) of tau ln 9 and tau ln 50.

    Gain g = 0.99 (a steady offset of 1 % of the step): steady error = 0.01 step (the mean of
    ref - p, positive when short), settling = tau ln(0.99 / (0.02 - 0.01)) = tau ln 99.
    Gain g = 1.01: overshoot 1 % (less the tail), steady error -0.01 step."""
    tau = 0.037
    cfg, spec = _step_case(1.0, 100.0)

    m = step.step_metrics(_log(lambda s: 1.0 - np.exp(-s / tau)), spec, cfg)
    t10, t90, t_settle = tau * math.log(10 / 9), tau * math.log(10), tau * math.log(50)
    print(f"\nrise {m['rise_s']:.6f} s (tau ln 9 = {tau * math.log(9):.6f}), settling {m['settling_s']:.6f} s (tau ln 50 = {t_settle:.6f})")
    assert m["overshoot_pct"] == 0.0
    assert m["rise_s"] == pytest.approx(_grid_after(t90) - _grid_after(t10), abs=1e-12)
    assert abs(m["rise_s"] - tau * math.log(9)) < DT
    assert m["settling_s"] == pytest.approx(_grid_after(t_settle), abs=1e-12)
    assert abs(m["settling_s"] - t_settle) < DT
    assert m["steady_error"] == pytest.approx(0.0, abs=1e-12 * STEP_X)

    short = step.step_metrics(_log(lambda s: 0.99 * (1.0 - np.exp(-s / tau))), spec, cfg)
    assert short["steady_error"] == pytest.approx(0.01 * STEP_X, rel=1e-9)
    assert short["settling_s"] == pytest.approx(_grid_after(tau * math.log(99)), abs=1e-12)
    assert short["overshoot_pct"] == 0.0

    over = step.step_metrics(_log(lambda s: 1.01 * (1.0 - np.exp(-s / tau))), spec, cfg)
    assert over["steady_error"] == pytest.approx(-0.01 * STEP_X, rel=1e-9)
    assert over["overshoot_pct"] == pytest.approx(1.0, abs=1e-9)

    # a narrower band (0.5 %) moves the settling time to tau ln 200
    cfg_narrow, spec_narrow = _step_case(1.0, 100.0, settle_band=0.005)
    narrow = step.step_metrics(_log(lambda s: 1.0 - np.exp(-s / tau)), spec_narrow, cfg_narrow)
    assert narrow["settling_s"] == pytest.approx(_grid_after(tau * math.log(200)), abs=1e-12)


def test_step_metrics_never_settling_is_nan():
    """A response that leaves the band in the last sample never settled: NaN."""
    tau = 0.037
    cfg, spec = _step_case(1.0, 100.0)

    def late_kick(s):
        y = 1.0 - np.exp(-s / tau)
        y[-1] += 0.05
        return y

    assert math.isnan(step.step_metrics(_log(late_kick), spec, cfg)["settling_s"])


# =============================================================================================
# 3. The controller's thesis-mode Coriolis term, tick by tick
# =============================================================================================
def _trajectory(k: int, Ts: float):
    """A smooth pose in all three coordinates, fast enough for a Coriolis term well above
    rounding (0.6 rad/s, 0.1 m/s), and its exact rate."""
    t = k * Ts
    a = (0.25, 0.015, 0.012)
    f = (2.0, 1.3, 1.7)
    p = np.array([a[i] * math.sin(2 * math.pi * f[i] * t + i) for i in range(3)])
    v = np.array([a[i] * 2 * math.pi * f[i] * math.cos(2 * math.pi * f[i] * t + i) for i in range(3)])
    return p, v


def _coriolis_controller(munin_device):
    """Thesis-mode Coriolis, force estimate off, no gains, no friction table: the control
    wrench is then exactly C (eq 5-4 with pddot_d = 0 and W_ext_hat = 0)."""
    model = MuninModel(munin_device)
    ctl = AdmittanceController(
        model,
        design_observer(munin_device.sample_time),
        AdmittanceGains(md=(6.389e-5, 0.2, 0.2)),
        ControllerOptions(force_estimate=False, coriolis="thesis", friction_compensation=False),
    )
    return model, ctl


def test_thesis_coriolis_tick_by_tick_against_the_mass_matrix_difference(munin_device):
    """300 ticks of a 3-D motion fed as encoder angles (``step(q)``, the controller's
    forward kinematics): the control wrench ``w_c`` (what the session logs as ``w_c_*``) must
    be (M(p_k) - M(p_{k-1})) / Ts @ pdot_hat_k, with M from the model at the measured poses
    (fk of the angles) and pdot_hat the observer's estimate of the tick (logged as
    ``pdot_hat_*``); 0 on the first tick (no previous M). The currents must be the
    minimum-norm joint torques of that wrench (pinv(Jinv^T) C) over the torque constant.
    Rounding only: 1e-9 of the largest C of each coordinate."""
    model, ctl = _coriolis_controller(munin_device)
    Ts = munin_device.sample_time
    kt = munin_device.actuation.torque_per_amp
    C_ctl, C_ref, tau_ctl, tau_ref = [], [], [], []
    M_prev = None
    for k in range(300):
        p_traj, _ = _trajectory(k, Ts)
        q = model.ik(p_traj)
        if k == 0:
            ctl.reset(fk(munin_device.geometry, q))
        cur = np.array(ctl.step(q), dtype=float)
        assert ctl.out.saturation_gain == 1.0
        wc = np.array(ctl.out.w_c)
        pdh = np.array(ctl.state.pdot_hat)
        p = fk(munin_device.geometry, q)  # the pose the controller measured
        M = model.mass_matrix(p)
        C = np.zeros(3) if M_prev is None else (M - M_prev) / Ts @ pdh
        M_prev = M
        C_ctl.append(wc)
        C_ref.append(C)
        tau_ctl.append(cur * kt)
        tau_ref.append(np.linalg.pinv(model.inverse_jacobian(p).T) @ C)
    C_ctl, C_ref, tau_ctl, tau_ref = np.array(C_ctl), np.array(C_ref), np.array(tau_ctl), np.array(tau_ref)
    scale = np.abs(C_ref[1:]).max(axis=0)
    print(f"\nthesis Coriolis: largest |C| {scale}, largest |w_c - C| {np.abs(C_ctl - C_ref).max(axis=0)}")
    assert np.all(C_ctl[0] == 0.0)
    assert np.all(scale > (1e-6, 1e-3, 1e-3))  # a real Coriolis term in every coordinate
    assert np.all(np.abs(C_ctl - C_ref) <= 1e-9 * scale), np.abs(C_ctl - C_ref).max(axis=0) / scale
    np.testing.assert_allclose(tau_ctl, tau_ref, rtol=0, atol=1e-9 * np.abs(tau_ref).max())


def test_thesis_coriolis_equals_the_models_coriolis_thesis(munin_device):
    """With the observer's velocity equal to the motion's backward difference, the thesis
    term is exactly the model's ``coriolis_thesis(p_k, pdot_hat_k)`` = (M(p_k) - M(p_k -
    pdot_hat Ts)) / Ts @ pdot_hat. The poses are built as p_k = p_{k-1} + Ts v_k and, before
    each tick, the observer's velocity integrator is set so that its estimate pdot_hat_k =
    v_k + L_pdot e_k is v_k; then p_k - pdot_hat_k Ts = p_{k-1}. 200 ticks, rounding only
    (1e-8 of the largest term of each coordinate: p_k - v_k Ts rounds p_{k-1} to 1e-17 m,
    about 1e-13 of a tick's motion)."""
    model, ctl = _coriolis_controller(munin_device)
    Ts = munin_device.sample_time
    p = _trajectory(0, Ts)[0]
    ctl.reset(p)
    obs = ctl.observer
    err, scale = np.zeros(3), np.zeros(3)
    for k in range(1, 201):
        v = _trajectory(k, Ts)[1]
        p_prev, p = p, p + Ts * v
        if k == 1:
            ctl.step_pose(p_prev)  # first tick: no previous M, C = 0
            assert ctl.out.w_c == [0.0, 0.0, 0.0]
        st = obs.state
        for i in range(3):
            st.v[i] = v[i] - obs.l1[i] * (p[i] - st.p_hat[i])
        ctl.step_pose(p)
        np.testing.assert_allclose(st.pdot_hat, v, rtol=1e-12, atol=1e-15)
        C = model.coriolis_thesis(p, st.pdot_hat, Ts)
        err = np.maximum(err, np.abs(np.array(ctl.out.w_c) - C))
        scale = np.maximum(scale, np.abs(C))
    print(f"\nlargest |coriolis_thesis| {scale}, largest |w_c - coriolis_thesis| {err}")
    assert np.all(scale > (1e-6, 1e-3, 1e-3))
    assert np.all(err <= 1e-8 * scale), err / scale


# =============================================================================================
# 4. Friction compare: the "changed" rule (Welch + Holm + floor), between thresholds
# =============================================================================================
_V = (-1.5, -0.6, 0.6, 1.5)


def _tables(runs_a, runs_b, v_changed=0.6):
    """Rows (kept) and per-run points of two tables of joint 1 at the velocities ``_V``: the
    runs' window means are ``base(v) + runs_a`` in A and ``base(v) + runs_b`` in B at
    ``v_changed``, identical (A's) elsewhere."""
    rows, pa, pb = [], [], []
    for v in _V:
        base = math.copysign(0.012, v) + 0.004 * v
        rows.append({"joint": 1, "velocity_rad_s": v, "torque_Nm": base, "spread_Nm": 1e-4, "kept": True})
        for r, x in enumerate(runs_a):
            pa.append({"run": r + 1, "joint": 1, "velocity_rad_s": v, "torque_Nm": base + x})
        for r, x in enumerate(runs_b if v == v_changed else runs_a):
            pb.append({"run": r + 1, "joint": 1, "velocity_rad_s": v, "torque_Nm": base + x})
    rows = pd.DataFrame(rows)
    return rows, pd.DataFrame(pa), rows, pd.DataFrame(pb)


def test_compare_p_values_are_welch_and_holm():
    # an independent Welch test (scipy) and Holm by hand: four velocities, one differs; the
    # other three have identical runs in A and B (t = 0, p = 1)
    from scipy import stats

    a = np.array([0.0, 1e-4, -1e-4])
    b = np.array([3e-3, 3.3e-3, 2.8e-3])
    cmp = pf.compare(*_tables(a, b))
    (j1,) = cmp["joints"]
    i = j1["velocities_rad_s"].index(0.6)
    p_ref = stats.ttest_ind(b, a, equal_var=False).pvalue
    assert j1["p"][i] == pytest.approx(p_ref, rel=1e-9)
    assert j1["p_holm"][i] == pytest.approx(min(1.0, 4 * p_ref), rel=1e-9)  # smallest of 4: times 4
    assert all(q == pytest.approx(1.0) for k, q in enumerate(j1["p_holm"]) if k != i)
    assert j1["difference_Nm"][i] == pytest.approx(b.mean() - a.mean(), rel=1e-12)
    # the CI of the difference: Welch-Satterthwaite degrees of freedom, Student's t
    va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 3
    df = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)
    half = stats.t.ppf(0.975, df) * math.sqrt(va + vb)
    assert j1["ci95_lo_Nm"][i] == pytest.approx(b.mean() - a.mean() - half, rel=1e-9)
    assert j1["changed"] and j1["n_flagged"] == 1


@pytest.mark.parametrize("scale, expect", [(0.97, False), (1.03, True)])
def test_compare_alpha_boundary_after_holm(scale, expect):
    # the shift that puts the Holm-corrected p exactly at 0.05 (found by bisection on an
    # independent scipy Welch test), then 3 % less and 3 % more: a large shift relative to
    # the floor, so only the significance decides
    from scipy import optimize, stats

    a = np.array([-2e-3, 0.0, 2e-3, 1e-3, -1e-3])
    b0 = np.array([1e-3, -1e-3, 0.0, 2e-3, -2e-3])

    def holm_p(shift):
        return min(1.0, 4 * stats.ttest_ind(b0 + shift, a, equal_var=False).pvalue) - 0.05

    shift = optimize.brentq(holm_p, 1e-4, 0.05, xtol=1e-14)
    assert shift > 0.002  # above the floor on both sides of the test
    (j1,) = pf.compare(*_tables(a, b0 + scale * shift))["joints"]
    assert j1["changed"] is expect


@pytest.mark.parametrize("scale, expect", [(0.95, False), (1.05, True)])
def test_compare_floor_is_two_millinewton_metres(scale, expect):
    # a tiny spread (highly significant either way): the 2 mN m floor decides
    a = np.array([0.0, 1e-6, -1e-6])
    (j1,) = pf.compare(*_tables(a, a + scale * 0.002))["joints"]
    assert j1["changed"] is expect
    assert j1["p_holm_at_max"] < 1e-6


def test_compare_without_repeats_is_not_tested():
    # one run per table: no spread to test against; never called a change
    (j1,) = pf.compare(*_tables(np.array([0.0]), np.array([0.01])))["joints"]
    assert not j1["changed"] and j1["n_tested"] == 0 and j1["max_difference_Nm"] == pytest.approx(0.01)

