"""Crash safety of run logs: a run killed with SIGKILL leaves readable complete parts; a run
stopped by SIGINT records its end reason and every sample."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

from munin_cli import logs

REPO_ROOT = Path(__file__).resolve().parents[1]

# A long closed-chain session (10 min simulated) that keeps moving: the ideal profile, no
# motor current, and a lightly damped hand impedance that makes the handle oscillate about
# the workspace centre (x, y and theta stay well inside the workspace).
LONG_SESSION = r"""
import sys
from munin_cli.device.sim_device import open_sim_device
from munin_cli.model.params import load_device
from munin_cli.session import ConstantCurrents, run_session, start_run
from munin_cli.sim.environment import Environment, HandImpedance

params = load_device(sys.argv[2])
env = Environment(hands=[HandImpedance((0.5, 100.0, 100.0), (1e-4, 0.05, 0.05), lambda t: (0.0, 0.0, 0.0))])
dev = open_sim_device(params, "ideal", p0=(0.0, 0.02, -0.01), environment=env)
ctl = ConstantCurrents([0.0, 0.0, 0.0, 0.0])
writer = start_run(sys.argv[1], "crashtest", dev, ctl, seed=0)
run_session(dev, ctl, duration_s=600.0, writer=writer)
"""


def _wait_for_run(runs_dir: Path, proc, timeout_s: float = 60.0) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        found = [d for d in runs_dir.glob("*") if (d / "run.toml").exists()] if runs_dir.exists() else []
        if found:
            return found[0]
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.returncode} {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError("no run folder appeared")


def _wait_for_rows(run_dir: Path, proc, rows: int, timeout_s: float = 60.0) -> int:
    """Wait until the run's complete parts hold at least ``rows`` samples (how fast the
    simulator runs depends on the machine's load; this test is about what a kill leaves)."""
    import pyarrow.parquet as pq

    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < timeout_s:
        try:
            n = sum(pq.read_metadata(f).num_rows for f in logs.part_files(run_dir))
        except (OSError, ValueError):  # a part renamed into place just now: read again
            n = 0
        if n >= rows:
            return n
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.returncode} {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"only {n} samples written after {timeout_s:.0f} s")


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_sigkill_leaves_readable_parts(tmp_path, device_file):
    proc = subprocess.Popen(
        [sys.executable, "-c", LONG_SESSION, str(tmp_path), str(device_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        run_dir = _wait_for_run(tmp_path, proc)
        _wait_for_rows(run_dir, proc, 1100)  # more than one part of 1000
        time.sleep(0.3)  # and a part being written, likely
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    df = pd.read_parquet(run_dir / "samples")
    t = df["t_s"].to_numpy()
    assert t[-1] - t[0] >= 1.0, f"only {t[-1] - t[0]:.3f} s of samples"
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=0, atol=1e-9)  # monotonic, no gap, no repeat
    assert t[0] == 0.0
    assert np.isfinite(df.drop(columns=["saturated", "enabled"]).to_numpy(dtype=float)).all()
    assert (df["p_true_x_m"].max() - df["p_true_x_m"].min()) > 0.01  # the handle was moving
    import pyarrow.parquet as pq

    sizes = [pq.read_metadata(f).num_rows for f in logs.part_files(run_dir)]
    assert sum(sizes) == len(df) and all(n == 1000 or n % 64 == 0 for n in sizes), sizes  # whole parts only
    meta = tomllib.loads((run_dir / "run.toml").read_text())
    assert meta["end_reason"] == "running"
    [entry] = logs.list_runs(tmp_path)
    # munin's readers add the journal of the part that was being filled: pandas' rows, then more
    m, df2 = logs.read_run(run_dir)
    assert entry["end_reason"] == "unfinished" and entry["n_samples"] == len(df2) >= len(df)
    pd.testing.assert_frame_equal(df, df2.iloc[: len(df)])
    np.testing.assert_allclose(np.diff(df2["t_s"].to_numpy()), 1e-3, rtol=0, atol=1e-9)


def test_sigint_records_end_reason_and_all_samples(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "simulate", "--profile", "ideal",
         "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "600", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        cwd=str(REPO_ROOT),
    )
    try:
        run_dir = _wait_for_run(tmp_path / "runs", proc)
        _wait_for_rows(run_dir, proc, 600)
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    last = json.loads(out.strip().splitlines()[-1])
    assert last["end_reason"] == "interrupted" and last["run_dir"] == str(run_dir)
    meta, df = logs.read_run(run_dir)
    assert meta["end_reason"] == "interrupted" and meta["exit_code"] == 130
    assert meta["n_samples"] == len(df) == last["n_samples"] > 500
    np.testing.assert_allclose(np.diff(df["t_s"].to_numpy()), 1e-3, rtol=0, atol=1e-9)
    assert not [f for f in (run_dir / "samples").iterdir() if f.name.startswith(".")]
