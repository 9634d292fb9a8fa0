"""Homing: the [homing] section, the switch angles against the kinematics, the sequence on the
lockstep simulator, and `munin home` against the emulator (offsets as the emulator expects;
sessions refused without a valid homing record)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

from munin_cli.device.base import counts_per_rad
import pytest

from munin_cli.device.homing import (
    bar_residual_m,
    check_switches_agree,
    load_homing,
    load_homing_config,
    switch_poses,
)
from munin_cli.device.sim_device import open_sim_device
from munin_cli.errors import InputError
from munin_cli.model.kinematics import ik
from munin_cli.model.params import load_device, parse_device

REPO = Path(__file__).resolve().parents[1]
DEVICE_FILE = REPO / "data" / "devices" / "munin.toml"


@pytest.fixture(scope="module")
def params():
    return load_device(DEVICE_FILE)


def _with_homing(params, **changes):
    data = tomllib.loads(DEVICE_FILE.read_text())
    data["homing"].update(changes)
    return parse_device(data, source="test.toml")


def test_config_is_validated(params):
    cfg = load_homing_config(params)
    assert cfg.side == (1, 1, -1, -1) and len(cfg.switch_angle_rad) == 4
    bad = [
        dict(current_limit=3.0),  # above actuation.current_limit
        dict(speed=-1.0),
        dict(slow_speed=0.5),  # faster than speed
        dict(leg1={"switch_angle": 3.0, "side": 0}),
        dict(leg2={"switch_angle": 9.0, "side": 1}),
        dict(leg3={"switch_angle": 0.1}),
        dict(nonsense=1),
    ]
    for change in bad:
        with pytest.raises(InputError, match="homing"):
            load_homing_config(_with_homing(params, **change))
    data = tomllib.loads(DEVICE_FILE.read_text())
    del data["homing"]
    with pytest.raises(InputError, match="homing"):
        load_homing_config(parse_device(data, source="test.toml"))


def test_switch_angles_lie_between_the_box_and_the_enlarged_box(params):
    """Each switch stays open over the whole workspace box and closes somewhere in the box
    enlarged by 10% (all of which assembles), so it can be reached with the mechanism
    assembled and never closes during a session."""
    cfg = load_homing_config(params)
    ws = params.workspace
    grid = [np.linspace(lo, hi, 15) for lo, hi in (ws.theta, ws.x, ws.y)]
    Q = np.array([ik(params.geometry, (a, b, c)) for a in grid[0] for b in grid[1] for c in grid[2]])
    for i in range(4):
        d = cfg.side[i] * (Q[:, i] - cfg.switch_angle_rad[i])
        assert d.max() < -0.02, f"leg {i + 1}: switch closes inside the workspace"
    for i, (p_star, _) in enumerate(switch_poses(params, cfg)):
        q = ik(params.geometry, p_star)
        assert cfg.side[i] * (q[i] - cfg.switch_angle_rad[i]) > 0.02, f"leg {i + 1}: switch out of reach"
        assert np.all(np.abs(p_star) <= 1.1 * np.array([0.8, 0.06, 0.06]) + 1e-12)


def _sim_homing(params, tmp_path, profile, p0, device_params=None):
    """The homing sequence through the engine on the lockstep simulator (its limit switches from
    the [homing] section; absolute encoders, so the true offsets are zero)."""
    from munin_cli.jobs.hardware import homing_plans_base, homing_runs
    from munin_cli.plan import DevicePlan, device_plan_fields

    cfg, fields = homing_plans_base(params)
    fields = {**fields, "speed_rad_s": 1.0, "slow_speed_rad_s": 0.1}
    dp = device_params or params
    dev = DevicePlan(**device_plan_fields(dp), profile=profile, start_pose=tuple(p0), homed=False)
    return cfg, homing_runs(dp, dev, tmp_path, fields)


@pytest.mark.parametrize("profile,p0", [("realistic", (0.0, 0.0, 0.0)), ("cable-replaced", (0.15, 0.0005, -0.0005))])
def test_homing_sequence_on_the_lockstep_simulator(params, profile, p0, tmp_path):
    from munin_cli import logs

    cfg, res = _sim_homing(params, tmp_path, profile, p0)
    # the simulator's encoders are absolute: counts = floor(q k + phase) with the run's grid
    # phase, so the true offsets are (0.5 - phase) / k (zero for rounding); the edge is found
    # to within one count (quantized encoders)
    meta = logs.read_meta(res["runs"][1].run_dir)
    phase = np.asarray(meta["sim"]["variation"]["encoder_phase_counts"])
    err_counts = np.asarray(res["offsets_rad"]) * counts_per_rad(params) - (0.5 - phase)
    assert np.all(np.abs(err_counts) <= 1.0), err_counts
    assert res["bar_residual_m"] < 2e-4 and all(res["exact"])
    # both runs are logged like every run, with their plans, and end with zero current
    r1, r2 = res["runs"]
    for r in (r1, r2):
        meta, df = logs.read_run(r.run_dir)
        assert meta["end_reason"] == "completed" and meta["plan"]["controller"]["kind"] == "homing"
        assert (df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1] == 0.0).all()
    meta, df = logs.read_run(r2.run_dir)
    q = df[[f"q_true{j}_rad" for j in range(1, 5)]].to_numpy()[-1]
    switches_open = tuple(bool(cfg.side[i] * (q[i] - cfg.switch_angle_rad[i]) >= 0.0) for i in range(4))
    assert check_switches_agree(cfg, q, switches_open) is None
    # it ends back at the parking pose
    assert np.allclose(df[["p_true_x_m", "p_true_y_m"]].to_numpy()[-1], 0.0, atol=2e-3)


# (0.27, -0.037, -0.036) and (0.35, -0.047, -0.046): where an interrupted homing left the
# handle on the emulator; the search from the parking pose alone ended in a local minimum there
@pytest.mark.parametrize("p0", [(0.3, 0.05, -0.05), (0.27, -0.037, -0.036), (0.35, -0.047, -0.046)])
def test_homing_locates_a_handle_that_was_not_parked(params, tmp_path, p0):
    _, res = _sim_homing(params, tmp_path, "realistic", p0)
    from munin_cli import logs

    phase = np.asarray(logs.read_meta(res["runs"][1].run_dir)["sim"]["variation"]["encoder_phase_counts"])
    assert np.all(np.abs(np.asarray(res["offsets_rad"]) * counts_per_rad(params) - (0.5 - phase)) <= 1.0)
    # the start pose found from the small loop's motion alone (before any switch)
    sp = np.asarray(res["start_pose"])
    assert abs(sp[0] - p0[0]) < 0.02 and np.all(np.abs(sp[1:] - p0[1:]) < 2e-3)


def test_homing_refuses_when_the_kinematics_do_not_fit_the_motion(params, tmp_path):
    """A device file whose geometry is not the mechanism's (leg 1's second link 3 mm long):
    the motion cannot be explained, homing stops. The simulated mechanism keeps the true
    geometry while the homing controllers use the wrong file, so they are driven here
    directly (a lockstep loop as the session's), the locate solve as the job does it."""
    from munin_cli.device.homing import locate_start_pose
    from munin_cli.device.homing_control import LegsController, LocateController
    from munin_cli.errors import ControllerStop, RunComplete
    from munin_cli.jobs.hardware import homing_plans_base
    from munin_cli.plan import HomingPlan

    data = tomllib.loads(DEVICE_FILE.read_text())
    data["geometry"]["leg1"]["L2"] += 0.003
    wrong = parse_device(data, source="wrong.toml")
    cfg, fields = homing_plans_base(params)
    fields = {**fields, "speed_rad_s": 1.0, "slow_speed_rad_s": 0.1}
    dev = open_sim_device(params, "realistic", limit_switch_angles_rad=cfg.switch_angle_rad, limit_switch_sides=cfg.side)
    dev.limit_current(cfg.current_limit_A)

    def drive(ctl, n):
        dev.enable()
        try:
            for _ in range(n):
                dev.command(ctl.step(dev.read()))
        except RunComplete:
            return "complete"
        except ControllerStop as exc:
            return str(exc)
        finally:
            dev.disable()
        return "timeout"

    loc = LocateController(wrong, HomingPlan(phase="locate", park_pose=(0.0, 0.0, 0.0), **fields))
    assert drive(loc, 5000) == "complete"
    p_s, rms = locate_start_pose(wrong, np.asarray(loc.result()["samples"]), np.zeros(3))
    # 3 mm on one link still fits the loop to ~40 um (below the locate limit, 200 um): the
    # legs must catch it, when the estimated angles stop describing an assembled mechanism
    assert rms < 2e-4, rms
    offsets = ik(wrong.geometry, p_s) - np.asarray(loc.result()["counts0"]) / counts_per_rad(params)
    legs = LegsController(wrong, HomingPlan(phase="legs", park_pose=tuple(p_s), offsets_rad=tuple(offsets), **fields))
    out = drive(legs, 200000)
    assert out.startswith("homing:"), out
    assert not dev.enabled and np.all(dev.read().currents_A == 0.0)


def test_bar_residual_and_switch_agreement(params):
    cfg = load_homing_config(params)
    q = ik(params.geometry, (0.1, 0.02, -0.01))
    assert bar_residual_m(params, q) < 1e-9
    assert bar_residual_m(params, q + np.array([0.0, 0.0, 0.05, 0.0])) > 1e-3
    assert check_switches_agree(cfg, q, (False,) * 4) is None
    assert "leg 2" in check_switches_agree(cfg, q, (False, True, False, False))


def _fast_device_file(tmp_path: Path) -> Path:
    text = DEVICE_FILE.read_text()
    assert "\nspeed = 0.3 " in text and "\nslow_speed = 0.05 " in text
    text = text.replace("\nspeed = 0.3 ", "\nspeed = 1.0 ").replace("\nslow_speed = 0.05 ", "\nslow_speed = 0.1 ")
    # not a test of the 20 ms reply stop (tests/test_udp_emulator.py is): this VM stalls a
    # process for tens, once in a while 100-250 ms (1 s, the largest allowed)
    text += "\n[safety]\nreply_timeout_s = 1.0\n"
    path = tmp_path / "munin-fast-homing.toml"
    path.write_text(text)
    return path


def _munin(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "munin_cli", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


def _start_emulator(device_file: Path, seed: int):
    # a 1 s watchdog: not a test of the 5 ms one (tests/test_udp_emulator.py is), and this
    # shared VM stalls a process for tens, once in a while 100-250 ms; --wait-for-host: a
    # device that runs on with the last currents while the host stalls lets the handle drift off
    # the homing path (the stop then is right, but not what this test is about); --duration
    # counts device ticks, which a loaded machine delivers slowly: it only ends an emulator a
    # failed test left
    p = subprocess.Popen(
        [sys.executable, "-m", "munin_cli", "emulate-device", "--bind", "127.0.0.1:0", "--seed", str(seed), "--watchdog-ms", "1000",
         "--wait-for-host", "--device-file", str(device_file), "--duration", "240"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    info = json.loads(p.stdout.readline())
    return p, info


def _emulator_log(emu) -> str:
    """For a failure message: stop the emulator and return what it printed (its summary line
    has the watchdog trips and the longest gap between commands)."""
    emu.terminate()
    try:
        _, err = emu.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        emu.kill()
        _, err = emu.communicate()
    return f"\nemulator: {err}"


def test_munin_home_against_the_emulator_and_sessions_refused_without_it(tmp_path):
    dfile = _fast_device_file(tmp_path)
    data = tmp_path / "data"
    emu, info = _start_emulator(dfile, seed=21)
    try:
        url = info["url"]
        # without homing: refused (exit 1, says why)
        r = _munin("--data-dir", str(data), "hold", "--device", url, "--device-file", str(dfile), "--duration", "0.5", "--yes")
        assert r.returncode == 1 and "not homed" in r.stderr, r.stderr
        # no terminal and no --yes: refused before the motors are enabled
        r = _munin("--data-dir", str(data), "home", "--device", url, "--device-file", str(dfile))
        assert r.returncode == 2 and "--yes" in r.stderr, r.stderr
        r = _munin("--data-dir", str(data), "home", "--device", url, "--device-file", str(dfile), "--yes", "--json", timeout=180)
        assert r.returncode == 0, r.stderr + _emulator_log(emu)
        out = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"\nhoming: {out['duration_s']:.1f} s, legs {out['legs_s']}, residual {out['bar_residual_m']:.2e} m")
        cpr = 500 * 4 * 5.89 / (2 * np.pi)
        err_counts = (np.array(out["offsets_rad"]) - np.array(info["expected_offsets_rad"])) * cpr
        print(f"offset errors [counts]: {err_counts}")
        assert np.all(np.abs(err_counts) <= 1.0)
        rec = load_homing(data, "munin")
        assert rec is not None and rec.boot_id == info["boot_id"] and rec.address == info["address"]
        # with the record: a session runs
        r = _munin("--data-dir", str(data), "hold", "--device", url, "--device-file", str(dfile), "--duration", "0.5", "--yes")
        assert r.returncode == 0, r.stderr + _emulator_log(emu)
    finally:
        if emu.poll() is None:
            emu.terminate()
            emu.wait(10)
    # a power cycle (another boot id, another encoder origin): the record is refused
    emu, info2 = _start_emulator(dfile, seed=22)
    try:
        assert info2["boot_id"] != info["boot_id"]
        r = _munin("--data-dir", str(data), "hold", "--device", info2["url"], "--device-file", str(dfile), "--duration", "0.5", "--yes")
        assert r.returncode == 1 and "power cycled" in r.stderr, r.stderr
    finally:
        emu.terminate()
        emu.wait(10)


def test_munin_home_interrupted_ends_in_the_interrupt_format_with_the_motors_disabled(tmp_path):
    """Ctrl-C (SIGINT) during `munin home`: exit 130 and one last line in the CLI's interrupt
    format saying what was saved and how to go on (it printed a bare `munin: interrupted`);
    the motors disabled, zero current, no homing record stored, the run logged as interrupted."""
    import signal
    import time

    from munin_cli.device.emulator import DeviceEmulator
    from test_udp_emulator import wait_until

    dfile = _fast_device_file(tmp_path)
    data = tmp_path / "data"
    # a 1 s watchdog and waiting for the host: see _start_emulator; in a thread, to see the motors
    emu = DeviceEmulator(load_device(dfile), seed=23, watchdog_s=1.0).start()
    try:
        p = subprocess.Popen([sys.executable, "-m", "munin_cli", "--data-dir", str(data), "home", "--device", emu.url, "--device-file",
                              str(dfile), "--yes"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert wait_until(lambda: emu.enabled and emu.ticks > 200, 60.0), "homing did not enable the motors"
            time.sleep(0.3)
            p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        assert wait_until(lambda: not emu.enabled and emu.bound is None, 2.0)  # the host's disable and release arrived
        assert not emu.enabled and np.all(emu.applied_A == 0.0) and emu.watchdog_trips == 0
    finally:
        emu.stop()
    assert p.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("munin: interrupted: homing (") and "(end reason interrupted)" in last, err
    assert "the motors are disabled and no homing offsets were stored" in last and "run `munin home` again" in last, last
    assert "Traceback" not in err
    assert load_homing(data, "munin") is None
    metas = [tomllib.loads(f.read_text()) for f in sorted((data / "runs").glob("*/run.toml"))]
    assert metas and metas[-1]["end_reason"] == "interrupted" and metas[-1]["exit_code"] == 130
    assert str(data / "runs") in last
