"""The admittance controller on the simulator: force estimation, rendered stiffness, rendered
mass (against the predicted closed loop), friction compensation, ablations, saturation, the
stable-range guard and the run-admittance command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import curve_fit

from munin_cli.control.admittance import (
    AdmittanceController,
    AdmittanceGains,
    ControllerOptions,
    AdmittanceSession,
    saturate_common,
)
from munin_cli.control.observer import design_observer
from munin_cli.control.predict import coupled_spring_mode
from munin_cli.device.sim_device import open_sim_device
from munin_cli.model.dynamics import MuninModel
from munin_cli.sim.environment import Environment, Spring, StepWrench

THESIS_MD = (6.39e-5, 0.2, 0.2)  # eq 6-7
THESIS_KD = (0.0023, 11.3, 11.3)  # eq 6-6
THESIS_KP = (0.085, 640.0, 640.0)  # eq 6-5


@pytest.fixture(scope="module")
def model(munin_device):
    return MuninModel(munin_device)


@pytest.fixture(scope="module")
def design(munin_device):
    return design_observer(munin_device.sample_time)


def run_loop(device_params, model, design, *, gains, profile="ideal", env=None, p0=(0.0, 0.0, 0.0), T=1.0,
             options=ControllerOptions(), friction=None, references=(), p_ref=(0.0, 0.0, 0.0), seed=0):
    """Lockstep loop: simulator, controller; returns time, true pose, estimated and true wrench."""
    dev = open_sim_device(device_params, profile, p0=p0, environment=env, seed=seed)
    ctl = AdmittanceController(model, design, gains, options, friction=friction)
    sa = AdmittanceSession(ctl, p_ref=p_ref, references=references)
    dev.enable()
    n = int(round(T / device_params.sample_time))
    t = np.empty(n)
    p = np.empty((n, 3))
    w_hat = np.empty((n, 3))
    w_true = np.empty((n, 3))
    sat = np.empty(n)
    for k in range(n):
        s = dev.read()
        t[k] = s.t_s
        p[k] = s.truth.p
        w_true[k] = s.truth.w_ext
        dev.command(sa.step(s))
        w_hat[k] = ctl.observer.state.w_ext_hat
        sat[k] = ctl.out.saturation_gain
    dev.close()
    return t, p, w_hat, w_true, sat


def springs(axis: int):
    """Two 59 N/m zero-length springs on either side: 118 N/m about the origin."""
    if axis == 1:
        return [Spring(59.0, (-0.1, 0.0)), Spring(59.0, (0.1, 0.0))]
    return [Spring(59.0, (0.0, -0.1)), Spring(59.0, (0.0, 0.1))]


def fit_oscillation(t, x, w0, t_skip=0.3):
    """Fit ``A exp(-s t) cos(w t + phi) + c`` after ``t_skip``: (w, s)."""
    sel = t > t_skip
    tt, xx = t[sel] - t_skip, x[sel]

    def f(tt, A, s, w, ph, c):
        return A * np.exp(-s * tt) * np.cos(w * tt + ph) + c

    best = None
    for ph in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        try:
            popt, _ = curve_fit(f, tt, xx, p0=[np.max(np.abs(xx)), 0.01, w0, ph, 0.0], maxfev=20000)
        except RuntimeError:
            continue
        r = float(np.sum((f(tt, *popt) - xx) ** 2))
        if best is None or r < best[0]:
            best = (r, popt)
    assert best is not None
    return abs(best[1][2]), best[1][1]


@pytest.fixture(scope="module")
def identified_friction(munin_device, tmp_path_factory):
    """The friction table identified on the realistic profile by ``identify-friction``
    (default protocol, 3 runs: about 5 s)."""
    from munin_cli import friction_store
    from munin_cli.commands.common import resolve_device
    from munin_cli.jobs.friction import default_protocol_path, identify_friction
    from munin_cli.context import Context

    base = tmp_path_factory.mktemp("friction")
    ctx = Context(data_dir=base / "data", reports_dir=base / "reports")
    spec = resolve_device("sim", None, ctx)
    identify_friction(ctx, spec, default_protocol_path(), profile="realistic", progress=False, write_report=False)
    return friction_store.load_active(ctx.friction_dir).table


# ----------------------------------------------------------------------------- ideal profile
@pytest.mark.parametrize("axis, F", [(1, 1.0), (2, 1.0), (0, 1e-3)])
def test_ideal_force_step_estimated_within_2_percent_and_displacement_is_F_over_KPd(munin_device, model, design, axis, F, capsys):
    w = [0.0, 0.0, 0.0]
    w[axis] = F
    env = Environment(wrenches=[StepWrench(tuple(w), t_on_s=0.05)])
    t, p, w_hat, w_true, _ = run_loop(munin_device, model, design, gains=AdmittanceGains(THESIS_MD, THESIS_KD, THESIS_KP), env=env, T=1.5)
    est = float(np.mean(w_hat[t > 1.2, axis]))
    disp = float(np.mean(p[t > 1.2, axis]))
    with capsys.disabled():
        print(f"\n  ideal, axis {axis}: true {F:g}, estimate {est:.6g} ({100 * (est - F) / F:+.4f} %), "
              f"displacement {disp:.6g} vs F/KPd {F / THESIS_KP[axis]:.6g} ({100 * (disp * THESIS_KP[axis] - F) / F:+.4f} %)")
    assert est == pytest.approx(F, rel=0.02)
    assert disp == pytest.approx(F / THESIS_KP[axis], rel=0.02)


@pytest.mark.parametrize("axis", [1, 2])
def test_ideal_spring_mass_frequency_and_decay_match_the_prediction(munin_device, model, design, axis, capsys):
    """KPd = KDd = 0 in x/y, 118 N/m, released 1 cm off: the simulated oscillation against the
    coupled linear closed loop. At Md = 0.2 kg (about the real mass) the rendered damping is
    almost zero (Q ~ 6000) and at 1 cm the amplitude-dependent (nonlinear) dissipation of the
    mechanism dominates it; its decay is compared at 1 mm, in the linear range, and the 1 cm
    value is printed."""
    M0 = model.mass_matrix([0.0, 0.0, 0.0])
    m_real = float(M0[axis, axis])
    rows = []
    for md, x0, check_decay in ((0.2, 0.01, False), (0.2, 0.001, True), (1.0, 0.01, True), (6.0, 0.01, True), (m_real, 0.01, False)):
        mdv = (6.39e-5, md, md)
        kd, kp = (0.0023, 0.0, 0.0), (0.085, 0.0, 0.0)
        p0 = [0.0, 0.0, 0.0]
        p0[axis] = x0
        pred = coupled_spring_mode(design, M0, axis, md=mdv, kd=kd, kp=kp, k_spring=118.0)
        t, p, *_ = run_loop(munin_device, model, design, gains=AdmittanceGains(mdv, kd, kp), env=Environment(springs=springs(axis)),
                            p0=p0, T=6.0)
        w, s = fit_oscillation(t, p[:, axis], pred.damped_frequency_rad_s)
        rows.append((md, x0, w, pred.damped_frequency_rad_s, s, pred.decay_rate_1_s, math.sqrt(118.0 / md), check_decay))
    with capsys.disabled():
        print(f"\n  axis {'txy'[axis]}: Md kg, release m | sim w, predicted w, sqrt(k/Md) [rad/s] | sim decay, predicted decay [1/s]")
        for md, x0, w, wp, s, sp, wk, _ in rows:
            print(f"    {md:.4f} {x0:.3f} | {w:.4f} {wp:.4f} {wk:.4f} ({100 * (w - wp) / wp:+.3f} %) | {s:.5f} {sp:.5f}")
    for md, x0, w, wp, s, sp, wk, check_decay in rows:
        assert w == pytest.approx(wp, rel=0.01)
        if check_decay:
            assert s == pytest.approx(sp, rel=0.10)
    # Md at the real mass: the control wrench vanishes, the handle is the bare mass on the spring
    md, x0, w, wp, s, sp, wk, _ = rows[-1]
    assert w == pytest.approx(wk, rel=0.01)


# ----------------------------------------------------------------------------- realistic profile
def test_realistic_push_estimated_within_10_percent(munin_device, model, design, identified_friction, capsys):
    fric = identified_friction
    res = {}
    for axis in (1, 2):
        w = [0.0, 0.0, 0.0]
        w[axis] = 3.0
        env = Environment(wrenches=[StepWrench(tuple(w), t_on_s=0.1)])
        t, p, w_hat, w_true, _ = run_loop(munin_device, model, design, gains=AdmittanceGains(THESIS_MD, THESIS_KD, THESIS_KP),
                                          profile="realistic", env=env, T=1.5, friction=fric)
        sel = t > 1.0
        res[axis] = (float(np.mean(w_hat[sel, axis])), float(np.mean(w_true[sel, axis])))
    with capsys.disabled():
        for axis, (est, true) in res.items():
            print(f"\n  realistic 3 N push in {'txy'[axis]}: estimate {est:.4f} N, true {true:.4f} N ({100 * (est - true) / true:+.2f} %)")
    for est, true in res.values():
        assert est == pytest.approx(true, rel=0.10)


def test_realistic_spring_mass_frequencies_within_5_percent_of_prediction(munin_device, model, design, identified_friction, capsys):
    fric = identified_friction
    M0 = model.mass_matrix([0.0, 0.0, 0.0])
    rows = []
    for axis in (1, 2):
        for md in (0.2, 1.0, 6.0):
            mdv = (6.39e-5, md, md)
            kd, kp = (0.0023, 0.0, 0.0), (0.085, 0.0, 0.0)
            pred = coupled_spring_mode(design, M0, axis, md=mdv, kd=kd, kp=kp, k_spring=118.0)
            p0 = [0.0, 0.0, 0.0]
            p0[axis] = 0.01
            t, p, *_ = run_loop(munin_device, model, design, gains=AdmittanceGains(mdv, kd, kp), profile="realistic",
                                env=Environment(springs=springs(axis)), p0=p0, T=4.0, friction=fric)
            w, s = fit_oscillation(t, p[:, axis], pred.damped_frequency_rad_s)
            rows.append((axis, md, w, pred.damped_frequency_rad_s, s, pred.decay_rate_1_s))
    with capsys.disabled():
        print("\n  realistic: axis, Md kg | sim w, predicted w, sqrt(k/Md) [rad/s] | sim decay, predicted decay [1/s]")
        for axis, md, w, wp, s, sp in rows:
            print(f"    {'txy'[axis]} {md:.3f} | {w:.4f} {wp:.4f} {math.sqrt(118 / md):.4f} ({100 * (w - wp) / wp:+.2f} %) | {s:.4f} {sp:.4f}")
    for axis, md, w, wp, s, sp in rows:
        assert w == pytest.approx(wp, rel=0.05)


def test_ablations_make_the_cross_coupling_of_a_5_cm_x_step_worse(munin_device, model, design, identified_friction, capsys):
    """Fig 6-1: force estimate off, 5 cm step on the x reference; cross-coupling = the largest
    excursion in y (and theta) during the step. Full controller vs mass compensation off vs
    mass and friction compensation off, on the realistic profile."""
    fric = identified_friction

    reference = ((0.1, (0.0, 0.05, 0.0), (0.0, 0.0, 0.0)),)  # a 5 cm x step at 0.1 s

    out = {}
    for name, opts in (
        ("full", ControllerOptions(force_estimate=False)),
        ("no friction comp", ControllerOptions(force_estimate=False, friction_compensation=False)),
        ("no mass comp", ControllerOptions(force_estimate=False, mass_compensation=False)),
        ("no mass, no friction comp", ControllerOptions(force_estimate=False, mass_compensation=False, friction_compensation=False)),
    ):
        t, p, *_ = run_loop(munin_device, model, design, gains=AdmittanceGains(THESIS_MD, THESIS_KD, THESIS_KP), profile="realistic",
                            T=0.8, options=opts, friction=fric, references=reference)
        sel = t >= 0.1
        out[name] = (float(np.max(np.abs(p[sel, 2]))), float(np.max(np.abs(p[sel, 0]))), float(p[-1, 1]))
    with capsys.disabled():
        print()
        for name, (ey, eth, xf) in out.items():
            print(f"  5 cm x step, {name:26s}: max |y| {1e3 * ey:.3f} mm, max |theta| {1e3 * eth:.3f} mrad, final x {1e3 * xf:.2f} mm")
    # measured (deterministic, seed 0): every ablation couples more into theta than the full
    # controller, in the order full < no friction comp < no mass comp < no mass and no friction
    # comp; in y, the two without mass compensation are several times worse, while dropping
    # only the friction compensation leaves the y peak about the same (0.119 vs 0.127 mm)
    th = {k: v[1] for k, v in out.items()}
    assert 2 * th["full"] < th["no friction comp"] < th["no mass comp"] < th["no mass, no friction comp"]
    for name in ("no mass comp", "no mass, no friction comp"):
        assert out[name][0] > 5 * out["full"][0], name


def test_complete_coriolis_couples_less_than_the_thesis_approximation(munin_device, model, design, capsys):
    """Ch 7-1: the thesis' Coriolis term (discrete dM/dt times pdot) leaves out
    -1/2 d(pdot^T M pdot)/dp, which shows as a y response to an x step (fig 6-1). Ideal
    profile, force estimate off, 5 cm x step: complete < thesis < none, in y and in theta."""

    reference = ((0.1, (0.0, 0.05, 0.0), (0.0, 0.0, 0.0)),)  # a 5 cm x step at 0.1 s

    out = {}
    for mode in ("complete", "thesis", "none"):
        t, p, *_ = run_loop(munin_device, model, design, gains=AdmittanceGains(THESIS_MD, THESIS_KD, THESIS_KP), T=0.8,
                            options=ControllerOptions(force_estimate=False, coriolis=mode), references=reference)
        sel = t >= 0.1
        out[mode] = (float(np.max(np.abs(p[sel, 2]))), float(np.max(np.abs(p[sel, 0]))))
    with capsys.disabled():
        print()
        for mode, (ey, eth) in out.items():
            print(f"  5 cm x step, Coriolis {mode:8s}: max |y| {1e3 * ey:.3f} mm, max |theta| {1e3 * eth:.3f} mrad")
    for i in (0, 1):
        assert out["complete"][i] < out["thesis"][i] < out["none"][i]


# ----------------------------------------------------------------------------- saturation
def test_common_saturation_gain_keeps_the_direction():
    tau = [0.3, -1.2, 0.6, 0.05]
    before = np.array(tau)
    s = saturate_common(tau, 0.5728)
    assert s == pytest.approx(0.5728 / 1.2)
    np.testing.assert_allclose(np.array(tau), s * before)
    assert max(abs(v) for v in tau) == pytest.approx(0.5728)
    tau2 = [0.1, -0.2, 0.0, 0.3]
    assert saturate_common(tau2, 0.5728) == 1.0 and tau2 == [0.1, -0.2, 0.0, 0.3]


def test_controller_saturation_keeps_the_wrench_direction(munin_device, model, design):
    """A large reference step with stiff gains saturates; the applied wrench is the unsaturated
    one scaled by the common gain (same direction), and no current exceeds the limit."""
    gains = AdmittanceGains(THESIS_MD, (0.01, 50.0, 50.0), (0.4, 3158.0, 3158.0))
    ctl = AdmittanceController(model, design, gains, ControllerOptions(force_estimate=False))
    ctl.reset((0.0, 0.0, 0.0), p_ref=(0.3, 0.05, -0.04))
    ref = AdmittanceController(model, design, gains, ControllerOptions(force_estimate=False))
    ref.reset((0.0, 0.0, 0.0), p_ref=(0.3, 0.05, -0.04))
    ref.torque_limit = 1e9  # the same tick without saturation
    ctl.step_pose((0.0, 0.0, 0.0))
    ref.step_pose((0.0, 0.0, 0.0))
    s = ctl.out.saturation_gain
    assert s < 1.0
    np.testing.assert_allclose(ctl.out.w_c, s * np.array(ref.out.w_c), rtol=1e-12)
    np.testing.assert_allclose(ctl.out.tau, s * np.array(ref.out.tau), rtol=1e-12)
    assert max(abs(c) for c in ctl.out.currents) == pytest.approx(munin_device.actuation.current_limit, rel=1e-12)
    # and the joint torques produce the commanded wrench: Jinv^T tau = W_c
    Jinv = model.inverse_jacobian((0.0, 0.0, 0.0))
    np.testing.assert_allclose(Jinv.T @ np.array(ctl.out.tau), ctl.out.w_c, rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------- command line
def test_run_admittance_writes_the_log_and_report(run_cli, tmp_path):

    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "1.0", "--json")
    assert r.exit_code == 0, r.stderr
    obj = json.loads(r.stdout.strip().splitlines()[-1])
    from munin_cli import logs

    meta, df = logs.read_run(obj["run_dir"])
    for c in ("p_hat_theta_rad", "p_hat_x_m", "p_hat_y_m", "pdot_hat_x_m_s", "w_ext_hat_theta_Nm", "w_ext_hat_x_N", "w_ext_hat_y_N",
              "p_ref_x_m", "pddot_d_x_m_s2", "w_c_x_N", "w_ext_true_x_N", "p_true_x_m", "i1_cmd_A"):
        assert c in df.columns, c
    assert len(df) == 1000
    assert meta["plan"]["labels"]["scenario"] == "push-x" and meta["plan"]["controller"]["kind"] == "admittance"
    rep = obj["report"]
    for f in ("trajectory.png", "wrench.png", "phase.png", "report.md"):
        assert (tmp_path / "r").exists() and __import__("pathlib").Path(rep, f).exists()


def test_stable_range_guard_on_the_command_line(run_cli, tmp_path):
    args = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--md", "6.39e-5,0.2,0.2",
            "--kd", "0.0023,60,11.3", "--kp", "0.085,640,640", "--duration", "0.05", "--no-report")
    r = run_cli(*args, "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2
    assert "Md^-1 KDd = 300" in r.stderr and "--force" in r.stderr
    r = run_cli(*args)
    assert r.exit_code == 0, r.stderr
    assert "warning" in r.stderr and "Md^-1 KDd = 300" in r.stderr
    r = run_cli(*args[:4], "run-admittance", "--md", "0,0.2,0.2", "--duration", "0.05")
    assert r.exit_code == 2 and "--md" in r.stderr


def test_the_adapter_takes_the_sessions_pose_only_for_its_own_geometry(munin_device, model, design):
    """AdmittanceSession uses the pose the session computed for its supervisor (Sample.pose)
    instead of a second FK, but only when it was computed with the controller's geometry (the
    same object, or an equal one): a pose of another geometry is ignored."""
    import dataclasses

    from munin_cli.device.base import Sample
    from munin_cli.model.kinematics import ik

    q = np.asarray(ik(munin_device.geometry, (0.0, 0.01, 0.0)), dtype=float)

    def first_pose(pose, geometry):
        ctl = AdmittanceController(model, design, AdmittanceGains(THESIS_MD, THESIS_KD, THESIS_KP), ControllerOptions())
        sa = AdmittanceSession(ctl, p_ref=(0.0, 0.0, 0.0))
        s = Sample(0.0, np.zeros(4, dtype=np.int64), q, (False,) * 4, None, None, None, pose, geometry)
        sa.step(s)
        return tuple(ctl.out.p)

    marker = (0.001, 0.0123, -0.0045)  # not the FK of q: shows which pose was used
    own = first_pose(None, None)
    assert own[1] == pytest.approx(0.01, abs=1e-9)
    assert first_pose(marker, munin_device.geometry) == marker
    same_values = dataclasses.replace(munin_device.geometry)
    assert same_values is not munin_device.geometry and first_pose(marker, same_values) == marker
    other = dataclasses.replace(munin_device.geometry, ee_half_length=munin_device.geometry.ee_half_length * 1.01)
    assert first_pose(marker, other) == own


def test_the_summary_of_a_run_stopped_before_any_estimate_warns_nothing():
    """A hardware run stopped on its first tick (pose_invalid): every force estimate is NaN; the
    summary says NaN without numpy's 'All-NaN slice' RuntimeWarning on the user's terminal."""
    import warnings

    import pandas as pd

    from munin_cli.report import admittance as ra

    nan = float("nan")
    df = pd.DataFrame({"t_s": [0.0], "saturation_gain": [1.0], **{c: [nan] for c in ra.P_COLS}, **{c: [nan] for c in ra.W_HAT}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = ra.summarize(None, loaded=(df, {}))
    assert all(v != v for v in out["max_abs_w_ext_hat"])
