"""Cost of one SimulatedMunin.step() (one 1 ms control period) in microseconds.

Prints median and p99 per scenario, the physics substep, and the real-time factor of the
physics alone (control period / median step time). Issue 16: each scenario on the compiled
plant (munin_cli.fast) and on the plain-Python reference (``MUNIN_NO_JIT=1``) in one run, with
their ratio ("hand + spring" drives a hand on Python path functions: the reference on both
sides, by design). Run: python benchmarks/bench_sim_step.py
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from munin_cli.model.params import load_device  # noqa: E402
from munin_cli.sim.environment import Environment, HandImpedance, Spring  # noqa: E402
from munin_cli.sim.plant import SimulatedMunin  # noqa: E402
from munin_cli.sim.profiles import load_profile  # noqa: E402


def _springs():
    return Environment([Spring(59.0, (-0.01, 0.0)), Spring(59.0, (0.01, 0.0)), Spring(59.0, (0.0, 0.005))])


def _hand():
    return Environment(
        [Spring(59.0, (0.0, 0.0))],
        hands=[
            HandImpedance(
                (1e-3, 200.0, 200.0),
                (1e-5, 2.0, 2.0),
                lambda t: (0.0, 0.03 * math.sin(2.0 * t), 0.02 * math.cos(1.5 * t)),
                lambda t: (0.0, 0.06 * math.cos(2.0 * t), -0.03 * math.sin(1.5 * t)),
            )
        ],
    )


def scenarios(device):
    ideal, real = load_profile(device, "ideal"), load_profile(device, "realistic")
    torque = lambda k: (0.002 * math.sin(k * 3e-3), -0.002, 0.001 * math.cos(k * 2e-3), 0.0)  # noqa: E731
    yield "ideal, springs, moving", SimulatedMunin(device, ideal, environment=_springs(), p0=(0.1, 0.03, -0.02)), torque
    yield "realistic, at rest (stuck)", SimulatedMunin(device, real, p0=(0.1, 0.02, -0.01)), lambda k: (0.0, 0.0, 0.0, 0.0)
    yield "realistic, springs, moving", SimulatedMunin(device, real, environment=_springs(), p0=(0.1, 0.03, -0.02)), torque
    shake = lambda k: (0.03 * math.sin(k * 6e-3), -0.03 * math.sin(k * 5e-3), 0.03 * math.cos(k * 7e-3), 0.02 * math.sin(k * 4e-3))  # noqa: E731
    yield "realistic, driven (moving)", SimulatedMunin(device, real, environment=_springs(), p0=(0.0, 0.0, 0.0)), shake
    yield "realistic, hand + spring", SimulatedMunin(device, real, environment=_hand(), p0=(0.0, 0.0, 0.0)), torque
    yield "realistic, substep 0.5 ms", SimulatedMunin(device, real, environment=_springs(), p0=(0.1, 0.03, -0.02), substep_s=5e-4), torque
    yield "realistic, decoupled", SimulatedMunin(device, real, decoupled=True), lambda k: (0.02 * math.sin(k * 1e-2),) * 4


def main(n: int = 5000) -> None:
    from munin_cli import fast

    device = load_device(Path(__file__).resolve().parents[1] / "data/devices/munin.toml")
    paths = ("compiled", "reference") if fast.kernels() is not None else ("reference",)
    print(f"SimulatedMunin.step(): {n} control periods of {device.sample_time * 1e3:g} ms per scenario")
    print(f"{'scenario':32s} {'path':9s} {'substep':>9s} {'median us':>10s} {'p99 us':>8s} {'RT factor':>10s} {'moving':>9s} {'ratio':>7s}")
    plants = {}
    for path in paths:
        if path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"
        plants[path] = list(scenarios(device))
        os.environ.pop("MUNIN_NO_JIT", None)
    for i in range(len(plants[paths[0]])):
        meds = {}
        for path in paths:
            name, plant, torque = plants[path][i]
            taus = [tuple(torque(k)) for k in range(n)]
            times = []
            moving = 0
            clock = time.perf_counter
            for k in range(n):
                t0 = clock()
                plant.step(taus[k])
                plant.encoder_counts_list()
                times.append(clock() - t0)
                moving += any(v != 0.0 for v in plant.qdot_true)
            med = meds[path] = statistics.median(times) * 1e6
            p99 = float(np.percentile(times, 99)) * 1e6
            ratio = f"{meds['reference'] / meds['compiled']:6.1f}x" if path == "reference" and len(paths) == 2 else ""
            kind = path if getattr(plant, "_kp", None) is not None or path == "reference" else "reference*"
            print(f"{name:32s} {kind:9s} {plant.substep_s * 1e3:7.3g}ms {med:10.1f} {p99:8.1f} {device.sample_time * 1e6 / med:9.1f}x {moving / n:9.0%} {ratio:>7s}")


if __name__ == "__main__":
    main()
