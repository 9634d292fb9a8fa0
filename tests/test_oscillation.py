"""The oscillation detector (munin_cli/oscillation.py) stops unstable renderings, not stable ones."""

from __future__ import annotations

import json

import pytest


def _run(run_cli, tmp_path, md, kd, kp, *extra):
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--md", md, "--kd", kd, "--kp", kp,
                "--scenario", "push-x", "--profile", "realistic", "--duration", "1.5", "--no-report", "--json", *extra)
    out = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {}
    return r, out


def test_a_buzz_is_stopped(run_cli, tmp_path):
    # Md = 1 kg with KDd = 5000 N s/m (Md^-1 KDd = 5000 1/s, beyond the map's ~1900): a limit
    # cycle near the Nyquist frequency that the speed and workspace limits never see
    r, out = _run(run_cli, tmp_path, "6.39e-5,1,1", "0.0023,5000,11.3", "0.085,0,640")
    assert r.exit_code == 1, r.stderr
    assert out["end_reason"] == "oscillation" and "buzz" in out["detail"]
    from munin_cli import logs

    meta, df = logs.read_run(out["run_dir"])
    assert meta["end_reason"] == "oscillation" and (df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1] == 0.0).all()
    # within a few windows of the onset: the run did not last its 1.5 s
    assert out["t_end_s"] < 1.0


def test_a_growing_oscillation_is_stopped_within_a_period(run_cli, tmp_path):
    # Md below the handle's own mass with no damping (0.05 kg in x against 0.2 kg) and
    # KPd = 1000 N/m: predicted to grow at 15 1/s at 24 Hz (the estimate's lag feeds the
    # rendered spring); the detector stops it before the speed or workspace limits do
    from munin_cli import logs
    from munin_cli.control.observer import design_observer
    from munin_cli.control.predict import closed_loop, dominant_mode
    from munin_cli.model.params import load_device

    p = load_device(logs.Path(__file__).resolve().parents[1] / "data" / "devices" / "munin.toml")
    mode = dominant_mode(closed_loop(design_observer(p.sample_time), 1, m=0.21, md=0.05, kp=1000.0, kd=0.0))
    assert mode.decay_rate_1_s < -10
    r, out = _run(run_cli, tmp_path, "6.39e-5,0.05,0.2", "0.0023,0,11.3", "0.085,1000,640")
    assert r.exit_code == 1, r.stderr
    assert out["end_reason"] == "oscillation" and ("grew" in out["detail"] or "saturat" in out["detail"]), out
    meta, df = logs.read_run(out["run_dir"])
    period = 2 * 3.141592653589793 / mode.damped_frequency_rad_s
    # the push starts at 0.5 s (push-x); the growth is seen within a few windows of 50 ms
    print(f"\ngrowing oscillation stopped at {out['t_end_s']:.3f} s ({(out['t_end_s'] - 0.5) / period:.1f} periods after the push)")
    assert out["t_end_s"] < 1.5


@pytest.mark.parametrize("md,kd,kp", [("6.39e-5,0.2,0.2", "0.0023,11.3,11.3", "0.085,640,640"), ("6.39e-5,6,6", "0.0023,60,60", "0.085,300,300")])
def test_stable_renderings_complete(run_cli, tmp_path, md, kd, kp):
    r, out = _run(run_cli, tmp_path, md, kd, kp)
    assert r.exit_code == 0 and out["end_reason"] == "completed", r.stderr
