"""The oscillation detector (munin_cli/oscillation.py) stops unstable renderings, not stable ones.

A deliberately unstable session (Md = 0.05 kg in x, below the handle's own ~0.2 kg, with
KPd = 20000 N/m and no damping: Md^-1 KPd = 4e5 1/s^2, 25 x the thesis' box; predicted to grow
2.9-3.1 x per period at 96 Hz) must be stopped within one period of its oscillation, on the
simulator and over UDP against the emulator. Onset: the first tick at which the oscillation
exceeds the half-period test's hysteresis (safety.oscillation_half_speed_m_s, 20 mm/s): on the
simulator read from the truth (the handle's true velocity), on the emulator from the host's
velocity estimate after the lead-in hands over to the unstable gains. Period: measured on the
simulator from the true velocity's zero crossings of the same session with the detector
switched off (its thresholds set out of reach in the device file's [safety])."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
UNSTABLE = dict(md=(6.39e-5, 0.05, 0.2), kd=(0.0023, 0.0, 11.3), kp=(0.085, 20000.0, 640.0))
H = 0.02  # the default safety.oscillation_half_speed_m_s
OFF = {"oscillation_half_growth": 1e5, "oscillation_growth": 1e5, "oscillation_current_step_A": 1e5, "oscillation_speed_rad_s": 1e5}


def _run(run_cli, tmp_path, md, kd, kp, *extra):
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--md", md, "--kd", kd, "--kp", kp,
                "--scenario", "push-x", "--profile", "realistic", "--duration", "1.5", "--no-report", "--json", *extra)
    out = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {}
    return r, out


def _sim(munin_device, tmp_path, safety=None, duration_s=0.3):
    from munin_cli.engine import execute
    from munin_cli.logs import read_run
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    plan = RunPlan(protocol="osc", name="unstable", device=DevicePlan(**device_plan_fields(munin_device), profile="realistic", seed=1),
                   controller=AdmittancePlan(**UNSTABLE, p_ref=(0.0, 0.0, 0.0)), duration_s=duration_s, safety=dict(safety or {}))
    res = execute(plan, tmp_path, stop_on_failure=False)
    meta, df = read_run(res.run_dir)
    return res, meta, df


@pytest.fixture(scope="module")
def free_period(munin_device, tmp_path_factory):
    """The period [s] of the unstable session's oscillation, the detector off: the mean of its
    first two periods from the true velocity's zero crossings after the onset."""
    res, meta, df = _sim(munin_device, tmp_path_factory.mktemp("free"), safety=OFF)
    t, v = df.t_s.to_numpy(), df.pdot_true_x_m_s.to_numpy()
    on = int(np.argmax(np.abs(v) > H))
    s = np.signbit(v[on:])
    z = t[on:][1:][s[1:] != s[:-1]]
    assert len(z) >= 5, "the detector-off session did not oscillate"
    return (z[4] - z[0]) / 2.0


def test_an_unstable_session_is_stopped_within_one_period_on_the_simulator(munin_device, tmp_path, free_period):
    res, meta, df = _sim(munin_device, tmp_path)
    assert res.end_reason == "oscillation" and "half-period" in meta["end_detail"], meta.get("end_detail")
    assert (df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1] == 0.0).all()  # motors off
    t, v = df.t_s.to_numpy(), df.pdot_true_x_m_s.to_numpy()
    onset = float(t[np.argmax(np.abs(v) > H)])
    t_stop = float(t[-1])
    n = (t_stop - onset) / free_period
    print(f"\nsimulator: onset {onset * 1e3:.0f} ms, stop {t_stop * 1e3:.0f} ms, period {free_period * 1e3:.1f} ms: {n:.2f} periods")
    assert n < 1.0


def test_an_unstable_session_is_stopped_within_one_period_on_the_emulator(munin_device, tmp_path, free_period):
    from test_udp_emulator import _emulator, _home_record, relaxed_device_file

    from munin_cli.logs import read_run

    relaxed_device_file(tmp_path)
    emu = _emulator(munin_device, seed=31, profile="realistic")
    script = (
        "import sys, json\n"
        "from munin_cli.engine import execute\n"
        "from munin_cli.model.params import load_device\n"
        "from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields\n"
        f"p = load_device({str(tmp_path / 'devices' / 'munin.toml')!r})\n"
        f"dev = DevicePlan(**device_plan_fields(p, backend='udp', address={f'{emu.address[0]}:{emu.address[1]}'!r}), profile='')\n"
        f"ctl = AdmittancePlan(md={UNSTABLE['md']!r}, kd={UNSTABLE['kd']!r}, kp={UNSTABLE['kp']!r}, p_ref=(), lead_in_s=0.3)\n"
        "plan = RunPlan(protocol='osc', name='unstable-hw', device=dev, controller=ctl, duration_s=1.0)\n"
        f"r = execute(plan, {str(tmp_path)!r}, stop_on_failure=False)\n"
        "print(json.dumps({'run_dir': str(r.run_dir), 'end_reason': r.end_reason}))\n"
    )
    try:
        _home_record(tmp_path, emu)
        p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=str(REPO))
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    meta, df = read_run(out["run_dir"])
    assert out["end_reason"] == "oscillation" and "half-period" in meta["end_detail"], meta.get("end_detail")
    assert (df[["i1_cmd_A", "i2_cmd_A", "i3_cmd_A", "i4_cmd_A"]].iloc[-1] == 0.0).all()
    t = df.t_s.to_numpy()
    t_switch = float(t[0]) + 0.3  # the lead-in (hold gains, position control) hands over to the unstable gains
    v = df.pdot_hat_x_m_s.to_numpy()
    after = t >= t_switch - 1e-9
    onset = float(t[after][np.argmax(np.abs(v[after]) > H)])
    t_stop = float(t[-1])
    n = (t_stop - onset) / free_period
    print(f"\nemulator: gains switched at {(t_switch - t[0]) * 1e3:.0f} ms, onset {(onset - t[0]) * 1e3:.0f} ms, stop "
          f"{(t_stop - t[0]) * 1e3:.0f} ms, period {free_period * 1e3:.1f} ms: {n:.2f} periods")
    assert onset > t_switch - 1e-9 and n < 1.0


def test_a_buzz_is_stopped(run_cli, tmp_path):
    # Md = 1 kg with KDd = 5000 N s/m (Md^-1 KDd = 5000 1/s, beyond the map's ~1900): a limit
    # cycle near the Nyquist frequency that the speed and workspace limits never see
    r, out = _run(run_cli, tmp_path, "6.39e-5,1,1", "0.0023,5000,11.3", "0.085,0,640")
    assert r.exit_code == 1, r.stderr
    assert out["end_reason"] == "oscillation", out
    last = r.stderr.strip().splitlines()[-1]  # the end reason once (it read "run stopped: oscillation: oscillation: ...")
    assert last.startswith("munin: error: run stopped: oscillation: ") and "oscillation: oscillation" not in last, r.stderr
    from munin_cli import logs

    meta, df = logs.read_run(out["run_dir"])
    assert meta["end_reason"] == "oscillation" and (df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1] == 0.0).all()
    print(f"\nbuzz stopped at {out['t_end_s'] * 1e3:.0f} ms: {out['detail']}")
    assert out["t_end_s"] < 0.1


@pytest.mark.parametrize("md,kd,kp", [("6.39e-5,0.2,0.2", "0.0023,11.3,11.3", "0.085,640,640"), ("6.39e-5,6,6", "0.0023,60,60", "0.085,300,300"),
                                      ("6.39e-5,1,1", "0.0023,500,11.3", "0.085,15000,640")])
def test_stable_renderings_complete(run_cli, tmp_path, md, kd, kp):
    r, out = _run(run_cli, tmp_path, md, kd, kp)
    assert r.exit_code == 0 and out["end_reason"] == "completed", (r.stderr, out)
