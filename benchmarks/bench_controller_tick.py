"""One admittance-controller tick, sample in, currents out: forward kinematics of the four
measured angles, model (M, inverse Jacobian, complete Coriolis), observer, force estimate,
control law (eq 5-4), friction compensation lookup, common saturation gain.

Targets (issue): median <= 100 us, p99 <= 250 us. Run:
    .venv/bin/python benchmarks/bench_controller_tick.py [--ticks 20000]
"""

from __future__ import annotations

import argparse
import gc
import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions, AdmittanceSession
from munin_cli.control.observer import design_observer
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.friction import FrictionTable
from munin_cli.model.kinematics import ik
from munin_cli.model.params import load_device

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20000)
    args = ap.parse_args()
    dev = load_device(ROOT / "data" / "devices" / "munin.toml")
    model = MuninModel(dev)
    v = np.array([-8, -4, -2, -1, -0.5, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.5, 1, 2, 4, 8], dtype=float)
    table = FrictionTable([v] * 4, [np.sign(v) * (0.015 + 0.004 * np.abs(v))] * 4)
    # a moving handle (circle of 2 cm at 1 Hz, theta swinging), angles precomputed
    n = args.ticks
    t = np.arange(n) * dev.sample_time
    poses = np.column_stack([0.3 * np.sin(2 * math.pi * 0.7 * t), 0.02 * np.cos(2 * math.pi * t), 0.02 * np.sin(2 * math.pi * t)])
    qs = [ik(dev.geometry, p) for p in poses]
    results = {}
    for label, opts, fric in (
        ("complete Coriolis, friction table", ControllerOptions(), table),
        ("thesis Coriolis, friction table", ControllerOptions(coriolis="thesis"), table),
        ("complete Coriolis, no friction", ControllerOptions(friction_compensation=False), None),
    ):
        ctl = AdmittanceController(model, design_observer(dev.sample_time), AdmittanceGains((6.39e-5, 0.2, 0.2), (0.0023, 11.3, 11.3), (0.085, 640, 640)), opts, friction=fric)
        sa = AdmittanceSession(ctl, p_ref=(0.0, 0.0, 0.0))
        samples = [SimpleNamespace(t_s=float(tt), q_rad=q) for tt, q in zip(t, qs)]
        for s in samples[:500]:  # warm-up
            sa.step(s)
        dt = np.empty(n)
        gc.disable()
        clock = time.perf_counter_ns
        for k, s in enumerate(samples):
            t0 = clock()
            sa.step(s)
            sa.log_values()
            dt[k] = clock() - t0
        gc.enable()
        us = dt / 1e3
        results[label] = (float(np.median(us)), float(np.percentile(us, 99)), float(np.max(us)))
    print(f"controller tick (AdmittanceSession.step + log_values), {n} ticks each")
    for label, (med, p99, mx) in results.items():
        ok = "ok" if med <= 100 and p99 <= 250 else "ABOVE TARGET"
        print(f"  {label:36s} median {med:7.1f} us   p99 {p99:7.1f} us   max {mx:8.1f} us   (targets 100 / 250 us: {ok})")


if __name__ == "__main__":
    main()
