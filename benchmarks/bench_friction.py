"""Benchmark: friction identification and the friction lookup.

1. The default protocol (protocols/friction.toml: 4 joints, 3 runs) on the simulator,
   realistic profile, end to end (sessions, Parquet logs, analysis, fit, table, report) in a
   temporary data folder. Goal: under 60 s on the 2-core lab machine. Prints the wall time,
   the simulated motion time and their ratio, and the largest error against the logged truth;
   then (issue 16: the same speed on every run path, the sweeps included) the compiled path
   against the plain-Python reference (``MUNIN_NO_JIT=1``), alternating, after one warm-up
   each: wall time of the whole identification and of its sessions (``engine.execute``).
2. ``FrictionTable.torque(qdot)`` for 4 joints, the per-tick cost in a 1 kHz controller:
   median and p99 over N calls (default 100,000), with and without a reused output array.

Run: python benchmarks/bench_friction.py [N]
"""

from __future__ import annotations

import gc
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def bench_identification() -> None:
    from munin_cli.commands.common import resolve_device
    from munin_cli.jobs.friction import identify_friction
    from munin_cli.context import Context

    spec = resolve_device("sim", ROOT / "data" / "devices" / "munin.toml")
    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context(data_dir=Path(tmp) / "data", reports_dir=Path(tmp) / "reports")
        t0 = time.perf_counter()
        out = identify_friction(ctx, spec, ROOT / "protocols" / "friction.toml", profile="realistic", tag="bench", progress=False)
        wall = time.perf_counter() - t0
        from munin_cli import friction_store

        rows = friction_store.load(ctx.friction_dir, out["table"]).rows
        kept = rows[rows.kept]
        err = (kept.torque_Nm - kept.true_torque_Nm).abs()
    sim = out["simulated_s"]
    print("identify-friction, default protocol (4 joints, 3 runs), simulator, realistic profile:")
    print(f"  wall time           {wall:8.2f} s   (goal < 60 s: {'met' if wall < 60 else 'NOT met'})")
    print(f"  simulated motion    {sim:8.2f} s   ({sim / wall:.1f}x real time)")
    print(f"  runs                {len(out['runs']):8d}")
    print(f"  kept points         {len(kept):8d}   max |identified - logged truth| {err.max() * 1e3:.3f} mN m")


def bench_lookup(n: int) -> None:
    from munin_cli.model.friction import FrictionTable

    rng = np.random.default_rng(0)
    v = np.array([-1.8, -1.4, -1.05, -0.8, -0.6, -0.45, -0.35, -0.28, -0.22, -0.17, -0.13, -0.1, -0.075,
                  0.075, 0.1, 0.13, 0.17, 0.22, 0.28, 0.35, 0.45, 0.6, 0.8, 1.05, 1.4, 1.8])
    t = np.sign(v) * (0.015 + 0.0075 * np.exp(-((v / 0.15) ** 2))) + 0.004 * v
    ft = FrictionTable([v] * 4, [t] * 4)
    qd = rng.uniform(-2.5, 2.5, size=(1024, 4))
    out = np.empty(4)
    for label, use_out in (("new array", False), ("reused out", True)):
        times = np.empty(n)
        gc.disable()
        try:
            for k in range(n):
                x = qd[k & 1023]
                t0 = time.perf_counter_ns()
                if use_out:
                    ft.torque(x, out=out)
                else:
                    ft.torque(x)
                times[k] = time.perf_counter_ns() - t0
        finally:
            gc.enable()
        us = times / 1000.0
        print(f"FrictionTable.torque (4 joints, 28 knots, {label:10s}): median {np.median(us):5.2f} us, "
              f"p99 {np.percentile(us, 99):5.2f} us  (over {n} calls)")


def bench_paths(rounds: int = 3) -> None:
    """The identification on both paths: median wall time of the whole job and of its
    sessions (the time inside ``engine.execute``), and the ratios."""
    import os

    import munin_cli.engine as engine
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.jobs.friction import identify_friction

    spec = resolve_device("sim", ROOT / "data" / "devices" / "munin.toml")
    in_execute = [0.0]
    execute = engine.execute

    def timed_execute(*a, **k):
        t0 = time.perf_counter()
        try:
            return execute(*a, **k)
        finally:
            in_execute[0] += time.perf_counter() - t0

    engine.execute = timed_execute  # (the job imports it from the engine when it runs)
    out = {"compiled": [], "reference": []}
    try:
        for r in range(rounds + 1):  # round 0: a warm-up run per path
            for path in ("compiled", "reference") if r % 2 == 0 else ("reference", "compiled"):
                old = os.environ.pop("MUNIN_NO_JIT", None)
                if path == "reference":
                    os.environ["MUNIN_NO_JIT"] = "1"
                try:
                    with tempfile.TemporaryDirectory() as tmp:
                        ctx = Context(data_dir=Path(tmp) / "data", reports_dir=Path(tmp) / "reports")
                        in_execute[0] = 0.0
                        t0 = time.perf_counter()
                        identify_friction(ctx, spec, ROOT / "protocols" / "friction.toml", profile="realistic", tag="bench", progress=False)
                        wall = time.perf_counter() - t0
                finally:
                    os.environ.pop("MUNIN_NO_JIT", None)
                    if old is not None:
                        os.environ["MUNIN_NO_JIT"] = old
                if r:
                    out[path].append((wall, in_execute[0]))
    finally:
        engine.execute = execute
    med = {p: (float(np.median([w for w, _ in v])), float(np.median([s for _, s in v]))) for p, v in out.items()}
    print(f"identify-friction on both paths ({rounds} runs each, medians):")
    for p, (w, s) in med.items():
        print(f"  {p:9s} whole job {w:6.2f} s, sessions {s:6.2f} s")
    print(f"  reference / compiled: whole job {med['reference'][0] / med['compiled'][0]:.2f}x, "
          f"sessions {med['reference'][1] / med['compiled'][1]:.2f}x")


def main(n: int = 100_000) -> None:
    bench_lookup(n)
    bench_identification()
    bench_paths()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 100_000)
