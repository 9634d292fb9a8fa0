"""The session loop (munin_cli/session.py) on the real simulator: ticks and log rows, the
safety supervisor, timed actions, Ctrl-C, errors, determinism and ``munin simulate``."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal

import numpy as np
import pandas as pd
import pytest

from munin_cli import logs
from munin_cli.device.sim_device import TRUTH_COLUMNS, open_sim_device
from munin_cli.errors import InputError
from munin_cli.model.kinematics import fk, forward_jacobian, ik, joint_torques_from_wrench
from munin_cli.session import (
    BASE_COLUMNS,
    Action,
    ConstantCurrents,
    MeasuredPose,
    SafetyLimits,
    Supervisor,
    log_columns,
    run_session,
    start_run,
)
from munin_cli.sim.environment import Environment, Spring


def currents_for_wrench(params, p, W):
    """Motor currents [A] that exert the wrench W (theta, x, y) on the handle at pose p."""
    J = forward_jacobian(params.geometry, p)
    return joint_torques_from_wrench(J, np.asarray(W, float)) / params.actuation.torque_per_amp


def _run(tmp_path, params, controller, duration_s, *, profile="ideal", p0=(0.0, 0.0, 0.0), supervisor=None, actions=(), environment=None, decoupled=False, q0=None):
    dev = open_sim_device(params, profile, p0=p0, environment=environment, decoupled=decoupled, q0=q0)
    w = start_run(tmp_path, "test", dev, controller, seed=0, command_line=["test"])
    res = run_session(dev, controller, duration_s=duration_s, writer=w, supervisor=supervisor, actions=actions)
    meta, df = logs.read_run(w.run_dir)
    return dev, res, meta, df


class Scripted:
    """Constant currents, then something at tick ``at``: NaN, an exception, a SIGINT."""

    columns = ("tick_count",)

    def __init__(self, currents, at=None, what="nan"):
        self.c = np.asarray(currents, float)
        self.at, self.what, self.k = at, what, 0

    def step(self, sample):
        k = self.k
        self.k += 1
        if k == self.at:
            if self.what == "nan":
                return np.array([math.nan, 0.0, 0.0, 0.0])
            if self.what == "keyboard":
                raise KeyboardInterrupt
            if self.what == "sigint":
                os.kill(os.getpid(), signal.SIGINT)
            if self.what in ("sigterm", "sighup"):
                os.kill(os.getpid(), getattr(signal, self.what.upper()))
            if self.what == "error":
                raise RuntimeError("controller bug")
        return self.c

    def log_values(self):
        return (float(self.k),)


def test_completed_run_rows_and_provenance(tmp_path, munin_device):
    p0 = (0.1, 0.01, -0.02)
    i = currents_for_wrench(munin_device, p0, (0.0, 0.3, 0.0))
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents(i), 0.25, p0=p0)
    assert (res.end_reason, res.exit_code, res.n_ticks) == ("completed", 0, 250)
    assert list(df.columns) == [c for c, _ in BASE_COLUMNS] + list(TRUTH_COLUMNS)
    assert len(df) == 250 and meta["n_samples"] == 250 and meta["end_reason"] == "completed" and meta["exit_code"] == 0
    np.testing.assert_allclose(df["t_s"].to_numpy(), np.arange(250) * 1e-3, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(df[[f"i{j}_cmd_A" for j in range(1, 5)]].to_numpy(), np.tile(i, (250, 1)))
    np.testing.assert_array_equal(df[[f"i{j}_A" for j in range(1, 5)]].to_numpy(), np.tile(i, (250, 1)))
    assert not df["saturated"].any() and df["enabled"].all()
    # ideal profile: no quantization, so the measured pose equals the true pose
    np.testing.assert_allclose(df[["p_theta_rad", "p_x_m", "p_y_m"]].to_numpy(), df[["p_true_theta_rad", "p_true_x_m", "p_true_y_m"]].to_numpy(), atol=1e-9)
    # measured pose = FK of the logged measured angles
    row = df.iloc[200]
    np.testing.assert_allclose([row.p_theta_rad, row.p_x_m, row.p_y_m], fk(munin_device.geometry, [row.q1_rad, row.q2_rad, row.q3_rad, row.q4_rad]), atol=1e-15)
    # 0.3 N in +x moved the handle in +x (row 0 is the start pose)
    np.testing.assert_allclose(df[["p_true_theta_rad", "p_true_x_m", "p_true_y_m"]].iloc[0], p0, atol=1e-12)
    assert df["p_true_x_m"].iloc[-1] > p0[1] + 1e-3
    assert not dev.enabled
    for key in ("run_id", "start_utc", "end_utc", "package_version", "git_revision", "command_line", "seed", "device", "sim"):
        assert key in meta
    assert meta["device"]["sha256"] == munin_device.sha256 and meta["sim"]["profile"] == "ideal"
    assert meta["sim"]["substep_s"] > 0


def test_saturation_is_logged(tmp_path, munin_device):
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents([3.0, -3.0, 3.0, -3.0]), 0.01)
    assert df["saturated"].all()
    np.testing.assert_array_equal(df["i1_A"].to_numpy(), 2.5)
    np.testing.assert_array_equal(df["i1_cmd_A"].to_numpy(), 3.0)
    assert logs.summarize_samples(df)["saturated_share"] == 1.0


def test_nan_currents_stop_the_run(tmp_path, munin_device):
    ctl = Scripted([0.0, 0.0, 0.0, 0.0], at=50, what="nan")
    dev, res, meta, df = _run(tmp_path, munin_device, ctl, 1.0)
    assert (res.end_reason, res.exit_code) == ("nan", 1)
    assert meta["end_reason"] == "nan" and meta["exit_code"] == 1 and "non-finite" in meta["end_detail"]
    assert len(df) == 51 == meta["n_samples"]
    last = df.iloc[-1]
    assert math.isnan(last.i1_cmd_A) and last.i1_A == 0.0 and not last.enabled
    assert not dev.enabled and not dev.read().status.fault  # stopped before the device saw the NaN
    t = dev.read().t_s
    assert t == pytest.approx(0.05)  # the NaN was never commanded: no step after tick 50
    assert list(df.columns)[-1] == "tick_count"


def test_overspeed_stops_the_run_with_motors_disabled(tmp_path, munin_device):
    p0 = (0.0, -0.05, 0.0)
    i = currents_for_wrench(munin_device, p0, (0.0, 6.0, 0.0))
    sup = Supervisor(munin_device, SafetyLimits(max_speed_m_s=0.3))
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents(i), 1.0, p0=p0, supervisor=sup)
    assert (res.end_reason, res.exit_code) == ("overspeed", 1), res.detail
    assert "handle speed" in res.detail
    assert not dev.enabled and np.all(dev.read().currents_A == 0.0)
    # the supervisor's speed: measured positions finite-differenced over 5 ticks
    xy = df[["p_x_m", "p_y_m"]].to_numpy()
    v_fd = np.hypot(*(xy[5:] - xy[:-5]).T) / 0.005
    assert v_fd[-1] > 0.3 >= v_fd[-2]  # stopped at the first tick above the limit
    v_true = np.hypot(df["pdot_true_x_m_s"], df["pdot_true_y_m_s"]).to_numpy()
    assert 0.3 < v_true[-1] < 0.3 + 3 * 30.0 * 1e-3  # lag of the 5-tick window at 30 m/s^2: < 3 ticks
    assert df["i1_A"].iloc[-1] == 0.0 and df["i1_A"].iloc[-2] != 0.0
    assert df["p_x_m"].max() < munin_device.workspace.x[1]


def test_workspace_stop(tmp_path, munin_device):
    p0 = (0.0, 0.05, 0.0)
    i = currents_for_wrench(munin_device, p0, (0.0, 2.0, 0.0))
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents(i), 1.0, p0=p0)
    assert (res.end_reason, res.exit_code) == ("workspace", 1), res.detail
    assert df["p_x_m"].iloc[-1] > 0.06 and (df["p_x_m"].iloc[:-1] <= 0.06).all()
    assert not dev.enabled


def test_workspace_margin_and_divergence(tmp_path, munin_device):
    """With the supervisor's limits wide open the handle is driven out of reach: the
    simulator's divergence check ends the run (typed error -> simulation_diverged, exit 1)."""
    p0 = (0.0, 0.05, 0.0)
    i = currents_for_wrench(munin_device, p0, (0.0, 8.0, 0.0))
    wide = SafetyLimits(workspace_margin_m=1.0, workspace_margin_rad=10.0, max_speed_m_s=1e3, max_angular_speed_rad_s=1e4, max_joint_speed_rad_s=1e4)
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents(i), 2.0, p0=p0, supervisor=Supervisor(munin_device, wide))
    assert res.exit_code == 1
    assert res.end_reason in ("simulation_diverged", "pose_invalid"), res.detail
    assert meta["end_reason"] == res.end_reason and not dev.enabled
    assert df["t_s"].is_monotonic_increasing and len(df) == meta["n_samples"]


def test_estop_action_and_spring_anchor_action(tmp_path, munin_device):
    env = Environment(springs=[Spring(100.0, (0.0, 0.0))])
    actions = [
        Action(0.100, lambda d: d.environment.set_anchor(0, (0.01, 0.0)), "move anchor"),
        Action(0.200, lambda d: d.inject_estop(), "e-stop"),
    ]
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents([0, 0, 0, 0]), 1.0, actions=actions, environment=env)
    assert (res.end_reason, res.exit_code) == ("estop", 1)
    assert len(df) == 201  # the e-stop is seen in the sample of t = 0.2 s
    # spring force: zero before the anchor moved, 100 N/m * 0.01 m = 1 N towards +x after
    k_move = int(np.argmax(df["w_ext_true_x_N"].to_numpy() > 0.5))
    assert df["t_s"].iloc[k_move] == pytest.approx(0.100)
    assert np.all(np.abs(df["w_ext_true_x_N"].iloc[:100]) < 1e-12)
    assert df["w_ext_true_x_N"].iloc[100] == pytest.approx(1.0, abs=1e-3)
    assert df["p_true_x_m"].iloc[-1] > 1e-4  # and the handle started to follow
    assert not dev.enabled and dev.read().status.estop


def test_keyboard_interrupt_ends_with_130_and_all_samples(tmp_path, munin_device):
    ctl = Scripted([0.0, 0.0, 0.0, 0.0], at=100, what="keyboard")
    dev, res, meta, df = _run(tmp_path, munin_device, ctl, 1.0)
    assert (res.end_reason, res.exit_code) == ("interrupted", 130)
    assert meta["end_reason"] == "interrupted" and meta["n_samples"] == len(df) == 100
    assert not dev.enabled


def test_sigint_is_turned_into_a_clean_stop(tmp_path, munin_device):
    ctl = Scripted([0.0, 0.0, 0.0, 0.0], at=100, what="sigint")
    old = signal.getsignal(signal.SIGINT)
    dev, res, meta, df = _run(tmp_path, munin_device, ctl, 1.0)
    assert signal.getsignal(signal.SIGINT) is old  # handler restored
    assert (res.end_reason, res.exit_code) == ("interrupted", 130)
    # the tick in progress completed and was logged, then the stop row: zero currents, disabled
    assert len(df) == 102 == meta["n_samples"]
    last = df.iloc[-1]
    assert last["t_s"] == pytest.approx(df["t_s"].iloc[-2] + 1e-3)
    assert [last[f"i{j}_cmd_A"] for j in range(1, 5)] == [0.0] * 4 and [last[f"i{j}_A"] for j in range(1, 5)] == [0.0] * 4
    assert not last["enabled"]
    assert not dev.enabled


@pytest.mark.parametrize("sig", ["sigterm", "sighup"])
def test_sigterm_and_sighup_stop_the_run_like_ctrl_c(tmp_path, munin_device, sig):
    """kill (SIGTERM) and a closed terminal (SIGHUP) are orderly stops too: the run ends
    interrupted with the signal's name, a zero-current disabled last row, the log closed, the
    motors off, and the handlers restored (their default action ended the process with the
    motors on until the device's watchdog and the log unfinished)."""
    num = getattr(signal, sig.upper())
    old = signal.getsignal(num)
    ctl = Scripted([0.0, 0.0, 0.0, 0.0], at=100, what=sig)
    dev, res, meta, df = _run(tmp_path, munin_device, ctl, 1.0)
    assert signal.getsignal(num) is old
    assert (res.end_reason, res.exit_code, res.detail) == ("interrupted", 130, sig.upper())
    assert meta["end_reason"] == "interrupted" and meta["n_samples"] == len(df) == 102
    assert not df.iloc[-1]["enabled"] and not dev.enabled


def test_unexpected_error_is_recorded_and_reraised(tmp_path, munin_device):
    ctl = Scripted([0.0, 0.0, 0.0, 0.0], at=10, what="error")
    dev = open_sim_device(munin_device, "ideal")
    w = start_run(tmp_path, "test", dev, ctl)
    with pytest.raises(RuntimeError, match="controller bug"):
        run_session(dev, ctl, duration_s=1.0, writer=w)
    meta, df = logs.read_run(w.run_dir)
    assert meta["end_reason"] == "error" and "controller bug" in meta["end_detail"] and len(df) == 10
    assert not dev.enabled


def test_enable_refused_is_a_device_fault(tmp_path, munin_device):
    dev = open_sim_device(munin_device, "ideal")
    dev.inject_fault()
    ctl = ConstantCurrents([0, 0, 0, 0])
    w = start_run(tmp_path, "test", dev, ctl)
    res = run_session(dev, ctl, duration_s=0.1, writer=w)
    assert (res.end_reason, res.exit_code, res.n_ticks) == ("device_fault", 1, 0)
    assert logs.read_meta(w.run_dir)["end_reason"] == "device_fault"


def test_device_error_on_read_is_a_device_fault(tmp_path, munin_device):
    from munin_cli.device.base import DeviceError

    dev = open_sim_device(munin_device, "ideal")
    real_read, calls = dev.read, [0]

    def flaky_read():
        calls[0] += 1
        if calls[0] > 30:
            raise DeviceError("no state datagram for 20 ms")
        return real_read()

    dev.read = flaky_read
    ctl = ConstantCurrents([0.1, 0, 0, 0])
    w = start_run(tmp_path, "test", dev, ctl)
    res = run_session(dev, ctl, duration_s=1.0, writer=w)
    assert (res.end_reason, res.exit_code, res.n_ticks) == ("device_fault", 1, 31)
    meta, df = logs.read_run(w.run_dir)
    assert meta["end_reason"] == "device_fault" and "20 ms" in meta["end_detail"] and meta["n_samples"] == 31
    # 30 ticks with 0.1 A, then the stop row: the last measurement, zero currents, motors disabled
    assert df["i1_cmd_A"].iloc[:30].tolist() == [0.1] * 30 and df["i1_A"].iloc[29] == pytest.approx(0.1)
    last = df.iloc[-1]
    assert last["i1_cmd_A"] == 0.0 and last["i1_A"] == 0.0 and not last["enabled"]
    assert last["t_s"] == pytest.approx(df["t_s"].iloc[29] + 1e-3) and last["q1_rad"] == df["q1_rad"].iloc[29]
    assert not dev.enabled


def test_decoupled_mode(tmp_path, munin_device):
    q0 = ik(munin_device.geometry, (0.0, 0.0, 0.0))
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents([0.2, 0.0, 0.0, 0.0]), 0.1, decoupled=True, q0=q0, profile="realistic")
    assert res.end_reason == "completed", res.detail
    assert df[["p_theta_rad", "p_x_m", "p_y_m", "p_true_x_m", "w_ext_true_x_N"]].isna().all().all()
    assert df["q_true1_rad"].iloc[-1] > q0[0] + 0.01 and df["q_true2_rad"].iloc[-1] == pytest.approx(q0[1])
    assert df["counts1"].dtype == np.int64  # realistic profile quantizes
    # joint over-speed is checked in decoupled mode
    sup = Supervisor(munin_device, SafetyLimits(max_joint_speed_rad_s=2.0), decoupled=True)
    dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents([2.0, 0.0, 0.0, 0.0]), 1.0, decoupled=True, q0=q0, supervisor=sup)
    assert (res.end_reason, res.exit_code) == ("overspeed", 1) and "joint" in res.detail


def test_determinism_bit_identical(tmp_path, munin_device):
    p0 = (0.05, 0.01, -0.01)
    i = currents_for_wrench(munin_device, p0, (0.002, 0.6, -0.4))
    runs = []
    for _ in range(2):
        env = Environment(springs=[Spring(100.0, (0.0, 0.0))])
        dev, res, meta, df = _run(tmp_path, munin_device, ConstantCurrents(i), 0.4, profile="realistic", p0=p0, environment=env)
        assert res.end_reason == "completed"
        runs.append(df)
    assert runs[0]["p_true_x_m"].std() > 1e-4  # it moved
    # every column but the host's clock (docs/logs.md)
    pd.testing.assert_frame_equal(runs[0].drop(columns="host_unix_s"), runs[1].drop(columns="host_unix_s"), check_exact=True)
    assert (runs[1]["host_unix_s"].to_numpy() > runs[0]["host_unix_s"].to_numpy()[-1]).all()


def test_writer_columns_must_match(tmp_path, munin_device):
    dev = open_sim_device(munin_device, "ideal")
    w = start_run(tmp_path, "test", dev, ConstantCurrents([0, 0, 0, 0]))
    with pytest.raises(InputError, match="columns"):
        run_session(dev, Scripted([0, 0, 0, 0]), duration_s=0.1, writer=w)
    with pytest.raises(InputError, match="^duration_s: expected"):
        run_session(dev, ConstantCurrents([0, 0, 0, 0]), duration_s=-1.0, writer=w)
    assert [c for c, _ in log_columns(dev, Scripted([0, 0, 0, 0]))][-1] == "tick_count"
    assert dict(log_columns(dev, ConstantCurrents([0, 0, 0, 0])))["counts1"] == "i8"  # int64 in every profile


def test_safety_section_of_the_device_file(munin_device):
    dev2 = dataclasses.replace(munin_device, extra={"safety": {"max_speed_m_s": 0.5, "speed_window": 3}})
    lim = SafetyLimits.from_device(dev2)
    assert lim.max_speed_m_s == 0.5 and lim.speed_window == 3 and lim.max_joint_speed_rad_s == 30.0
    assert SafetyLimits.from_device(dev2, max_speed_m_s=0.2).max_speed_m_s == 0.2
    for bad in ({"max_speed": 1.0}, {"max_speed_m_s": -1.0}, {"speed_window": 0}, {"workspace_margin_m": "a"}):
        with pytest.raises(InputError, match="safety"):
            SafetyLimits.from_device(dataclasses.replace(munin_device, extra={"safety": bad}))


def test_measured_pose_equals_model_fk(munin_device):
    mp = MeasuredPose(munin_device.geometry)
    rng = np.random.default_rng(1)
    ws = munin_device.workspace
    for _ in range(200):
        p = rng.uniform(ws.lower, ws.upper)
        q = ik(munin_device.geometry, p)
        assert mp(q.tolist()) == tuple(fk(munin_device.geometry, q).tolist())


# ----------------------------------------------------------------------------- CLI
def test_cli_simulate_json_and_runs_commands(run_cli, tmp_path):
    res = run_cli("--data-dir", tmp_path, "simulate", "--profile", "realistic", "--pose", "0.1,0.01,-0.02", "--currents", "0.1,0,0,-0.1", "--duration", "0.3", "--seed", "4", "--tag", "t1", "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["end_reason"] == "completed" and out["n_samples"] == 300
    assert out["run_dir"].startswith(str(tmp_path / "runs")) and out["run_dir"].endswith("-simulate-t1")
    meta, df = logs.read_run(out["run_dir"])
    assert meta["plan"]["controller"] == {"kind": "constant", "currents_A": [0.1, 0.0, 0.0, -0.1]}
    assert meta["seed"] == 4 and meta["sim"]["profile"] == "realistic" and meta["plan"]["device"]["seed"] == 4
    assert meta["command_line"][0] == "munin"
    assert len(df) == 300 and df["counts1"].dtype == np.int64
    res = run_cli("--data-dir", tmp_path, "runs", "list")
    assert res.exit_code == 0 and out["run_id"] in res.stdout and "completed" in res.stdout and "300" in res.stdout
    res = run_cli("--data-dir", tmp_path, "runs", "show", out["run_id"])
    assert res.exit_code == 0 and "duration: 0.3000 s" in res.stdout and "saturated: 0.00 %" in res.stdout
    res = run_cli("--data-dir", tmp_path, "runs", "show", out["run_id"], "--json")
    shown = json.loads(res.stdout.strip().splitlines()[-1])
    assert shown["summary"]["n_samples"] == 300 and shown["meta"]["end_reason"] == "completed"
    res = run_cli("--data-dir", tmp_path, "runs", "show", "no-such-run")
    assert res.exit_code == 2 and "RUN" in res.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--profile", "nope"], "--profile"),
        (["--pose", "0,0"], "--pose"),
        (["--pose", "0,0.5,0"], "--pose"),
        (["--currents", "1,2,3"], "--currents"),
        (["--currents", "a,b,c,d"], "--currents"),
        (["--duration", "0"], "--duration"),
        (["--device", "udp://127.0.0.1:9000"], "--device"),
        (["--tag", "a b"], "--tag"),
    ],
)
def test_cli_simulate_bad_options_exit_2(run_cli, tmp_path, args, needle):
    base = {"--pose": "0,0,0", "--currents": "0,0,0,0", "--duration": "0.01"}
    opts = dict(base)
    extra = []
    for k, v in zip(args[::2], args[1::2]):
        if k in opts:
            opts[k] = v
        else:
            extra += [k, v]
    argv = ["--data-dir", tmp_path, "simulate"] + [x for kv in opts.items() for x in kv] + extra
    res = run_cli(*argv)
    assert res.exit_code == 2, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr


def test_cli_simulate_safety_stop_exit_1(run_cli, tmp_path):
    res = run_cli("--data-dir", tmp_path, "simulate", "--pose", "0,0.05,0", "--currents", "-2.5,-2.5,2.5,2.5", "--duration", "1", "--json")
    assert res.exit_code == 1
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["end_reason"] in ("workspace", "overspeed") and out["end_reason"] in res.stderr
    assert logs.read_meta(out["run_dir"])["end_reason"] == out["end_reason"]
