"""Benchmark: FK + inverse Jacobian + M(p) for one pose, the model's share of a 1 kHz tick.

Goal (issue: foundation): median <= 50 us on the 2-core lab machine. Prints median and p99
over N calls (default 20,000) at poses spread over the workspace; also the cost with the
complete Coriolis term. Issue 16: every row for the compiled model core (munin_cli.fast) and
the plain-Python reference (``MUNIN_NO_JIT=1``) in one run, with their ratio; plus the measured
pose (MeasuredPose, the per-tick FK). Run: python benchmarks/bench_model.py [N]
"""

from __future__ import annotations

import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

from munin_cli.model import kinematics as kin
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.params import load_device

ROOT = Path(__file__).resolve().parents[1]


def main(n: int = 20000) -> None:
    from munin_cli import fast

    device = load_device(ROOT / "data" / "devices" / "munin.toml")
    paths = ("compiled", "reference") if fast.kernels() is not None else ("reference",)
    models, poses_fk = {}, {}
    for path in paths:
        if path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"
        models[path] = MuninModel(device)
        poses_fk[path] = kin.MeasuredPose(device.geometry)
        os.environ.pop("MUNIN_NO_JIT", None)
    geom = device.geometry
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-0.8, 0.8, 256), rng.uniform(-0.06, 0.06, 256), rng.uniform(-0.06, 0.06, 256)])
    qs = [kin.ik(geom, p) for p in poses]
    pdots = rng.normal(size=(256, 3)) * 0.1
    # the scalar core wants Python floats (numpy scalars make every operation slower)
    poses_f = poses.tolist()
    pdots_f = pdots.tolist()

    def run(fn) -> np.ndarray:
        out = np.empty(n)
        gc.disable()
        try:
            for k in range(n):
                j = k & 255
                t0 = time.perf_counter_ns()
                fn(j)
                out[k] = time.perf_counter_ns() - t0
        finally:
            gc.enable()
        return out / 1000.0

    qs_f = [q.tolist() for q in qs]
    rows = {}
    for path in paths:
        model, mp = models[path], poses_fk[path]

        def fk_jinv_m(j):
            p = kin.fk(geom, qs[j])
            return model.evaluate(p)

        def fk_jinv_m_c(j):
            p = kin.fk(geom, qs[j])
            return model.evaluate(p, pdots[j])

        def core_only(j):
            p = poses_f[j]
            return model._core(p[0], p[1], p[2], pdots_f[j])

        def tick_model(j):  # what a controller tick calls: measured pose, then the core with C
            p = mp(qs_f[j])
            return model._core(p[0], p[1], p[2], pdots_f[j])

        for name, fn in (("FK + Jinv + M (arrays out)", fk_jinv_m), ("FK + Jinv + M + complete C", fk_jinv_m_c),
                         ("scalar core (Jinv, M, C)", core_only), ("measured pose + scalar core", tick_model)):
            run(fn)  # warm-up
            t = run(fn)
            rows[(name, path)] = (float(np.median(t)), float(np.percentile(t, 99)))
            print(f"{name:30s} {path:9s} median {np.median(t):6.1f} us   p99 {np.percentile(t, 99):6.1f} us   ({n} calls)")
    if len(paths) == 2:
        for name in dict.fromkeys(k for k, _ in rows):
            (mc, pc), (mr, pr) = rows[(name, "compiled")], rows[(name, "reference")]
            print(f"{name:30s} reference / compiled: median {mr / mc:5.2f}x, p99 {pr / pc:5.2f}x")
    print("goal: FK + Jinv + M median <= 50 us (the array rows include numpy array building, the same on both paths)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20000)
