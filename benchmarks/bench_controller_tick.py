"""One admittance-controller tick, sample in, currents out: forward kinematics of the four
measured angles, model (M, inverse Jacobian, complete Coriolis), observer, force estimate,
control law (eq 5-4), friction compensation lookup, common saturation gain.

Targets (issue): median <= 100 us, p99 <= 250 us. Issue 16: both paths in one run, the compiled
path (munin_cli.fast: FK of the measured angles, then for the thesis design the whole
controller tick in one C call, ``Tick``: observer, model core, Coriolis, law, minimum-norm
torques, friction lookup, saturation, observer update; and log_values from the same objects)
and the plain-Python reference (``MUNIN_NO_JIT=1``), the same ticks alternating in blocks,
with their ratio (goals: median 3x cheaper, p99 2x); the session adapter's reference schedule
(AdmittanceSession.step) is Python on both paths. The two paths' currents, control wrench and
logged values must be identical (checked at the end).

Second section: the oscillation detector's own per-tick work (``OscillationWatch.step`` less
the controller it wraps: munin_cli/oscillation.py; compiled: ``Watch`` in munin_cli.fast),
both paths in the same run on the same recorded streams (currents, measured angles, velocity
estimate of the first section's moving-handle session, replayed by a stub controller whose
own cost is measured alone and subtracted); the two paths' detector states must be identical
at the end. Run:
    .venv/bin/python benchmarks/bench_controller_tick.py [--ticks 20000] [--path both|compiled|reference]
        [--section all|tick|watch]
"""

from __future__ import annotations

import argparse
import gc
import math
import os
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
    ap.add_argument("--path", choices=("both", "compiled", "reference"), default="both")
    ap.add_argument("--section", choices=("all", "tick", "watch"), default="all")
    args = ap.parse_args()
    from munin_cli import fast

    paths = ("compiled", "reference") if args.path == "both" else (args.path,)
    if "compiled" in paths and fast.kernels() is None:
        print(f"compiled path not available: {fast.status()}")
        paths = tuple(p for p in paths if p != "compiled") or ("reference",)
    dev = load_device(ROOT / "data" / "devices" / "munin.toml")
    v = np.array([-8, -4, -2, -1, -0.5, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.5, 1, 2, 4, 8], dtype=float)
    table = FrictionTable([v] * 4, [np.sign(v) * (0.015 + 0.004 * np.abs(v))] * 4)
    # a moving handle (circle of 2 cm at 1 Hz, theta swinging), angles precomputed
    n = args.ticks
    t = np.arange(n) * dev.sample_time
    poses = np.column_stack([0.3 * np.sin(2 * math.pi * 0.7 * t), 0.02 * np.cos(2 * math.pi * t), 0.02 * np.sin(2 * math.pi * t)])
    qs = [ik(dev.geometry, p) for p in poses]
    samples = [SimpleNamespace(t_s=float(tt), q_rad=q) for tt, q in zip(t, qs)]
    if args.section in ("all", "tick"):
        tick_section(args, paths, dev, table, samples)
    if args.section in ("all", "watch"):
        watch_section(paths, dev, samples)


def tick_section(args, paths, dev, table, samples) -> None:
    n = len(samples)
    results = {}
    for label, opts, fric in (
        ("complete Coriolis, friction table", ControllerOptions(), table),
        ("thesis Coriolis, friction table", ControllerOptions(coriolis="thesis"), table),
        ("complete Coriolis, no friction", ControllerOptions(friction_compensation=False), None),
    ):
        sessions, times = {}, {}
        for path in paths:
            old = os.environ.pop("MUNIN_NO_JIT", None)
            if path == "reference":
                os.environ["MUNIN_NO_JIT"] = "1"
            try:  # the model and the measured pose are built on this path
                ctl = AdmittanceController(MuninModel(dev), design_observer(dev.sample_time),
                                           AdmittanceGains((6.39e-5, 0.2, 0.2), (0.0023, 11.3, 11.3), (0.085, 640, 640)), opts, friction=fric)
                sessions[path] = AdmittanceSession(ctl, p_ref=(0.0, 0.0, 0.0))
            finally:
                os.environ.pop("MUNIN_NO_JIT", None)
                if old is not None:
                    os.environ["MUNIN_NO_JIT"] = old
            for s in samples[:500]:  # warm-up
                sessions[path].step(s)
            times[path] = np.empty(n)
        # the same ticks on both paths, alternating in blocks of 1000 (the machine is shared)
        clock = time.perf_counter_ns
        gc.disable()
        for b0 in range(0, n, 1000):
            for path in paths:
                sa, dt = sessions[path], times[path]
                for k in range(b0, min(n, b0 + 1000)):
                    s = samples[k]
                    t0 = clock()
                    sa.step(s)
                    sa.log_values()
                    dt[k] = clock() - t0
        gc.enable()
        for path in paths:
            us = times[path] / 1e3
            results[(label, path)] = (float(np.median(us)), float(np.percentile(us, 99)), float(np.max(us)))
        if len(paths) == 2:
            a = sessions["compiled"].controller.out
            b = sessions["reference"].controller.out
            assert a.currents == b.currents and a.w_c == b.w_c, "compiled and reference ticks differ"
            assert sessions["compiled"].log_values() == sessions["reference"].log_values(), "compiled and reference logs differ"
            assert sessions["compiled"].controller._tick is not None, "the compiled tick was not used"
    print(f"controller tick (AdmittanceSession.step + log_values), {n} ticks each, paths: {', '.join(paths)}")
    for (label, path), (med, p99, mx) in results.items():
        ok = "ok" if med <= 100 and p99 <= 250 else "ABOVE TARGET"
        print(f"  {label:34s} {path:9s} median {med:6.1f} us   p99 {p99:6.1f} us   max {mx:8.1f} us   (targets 100 / 250 us: {ok})")
    if len(paths) == 2:
        for label in dict.fromkeys(lbl for lbl, _ in results):
            (mc, pc, _), (mr, pr, _) = results[(label, "compiled")], results[(label, "reference")]
            print(f"  {label:34s} reference / compiled: median {mr / mc:.2f}x (goal 3x: {'met' if mr / mc >= 3 else 'MISSED'}), "
                  f"p99 {pr / pc:.2f}x (goal 2x: {'met' if pr / pc >= 2 else 'MISSED'})")


class _Replay:
    """The controller the detector wraps in the watch section: per tick it puts the recorded
    velocity estimate into its observer state (in place, as the observer does) and returns the
    recorded currents; ``controller.observer.state.pdot_hat`` and ``controller.p_ref`` are where
    OscillationWatch looks for them."""

    columns = ()

    def __init__(self, pdh, cmds):
        self._v = [0.0, 0.0, 0.0]
        self.controller = SimpleNamespace(observer=SimpleNamespace(state=SimpleNamespace(pdot_hat=self._v)), p_ref=[0.0, 0.0, 0.0])
        self._pdh, self._cmds = pdh, cmds

    def step(self, sample):
        k = sample.k
        v, p = self._v, self._pdh[k]
        v[0], v[1], v[2] = p[0], p[1], p[2]
        return self._cmds[k]

    def log_values(self) -> tuple:
        return ()


def _watch_state(w) -> dict:
    st = getattr(type(w), "state_snapshot", None)
    if st is not None:
        return st(w)
    return {k: (list(v) if isinstance(v, list) else v) for k, v in vars(w).items() if k.startswith("_") and k not in ("_step", "_obs", "_ref", "_kw")}


def watch_section(paths, dev, samples) -> None:
    from munin_cli.errors import ControllerStop
    from munin_cli.oscillation import OscillationWatch
    from munin_cli.session import SafetyLimits

    n = len(samples)
    # the streams: the first section's session (thesis design, compiled controller when there)
    ctl = AdmittanceController(MuninModel(dev), design_observer(dev.sample_time),
                               AdmittanceGains((6.39e-5, 0.2, 0.2), (0.0023, 11.3, 11.3), (0.085, 640, 640)), ControllerOptions())
    sess = AdmittanceSession(ctl, p_ref=(0.0, 0.0, 0.0))
    cmds, pdh = [], []
    for s in samples:
        cmds.append(list(sess.step(s)))
        pdh.append(list(ctl.observer.state.pdot_hat))
    replay = [SimpleNamespace(t_s=s.t_s, q_rad=s.q_rad, k=k) for k, s in enumerate(samples)]
    limits = SafetyLimits()
    watches, times, base = {}, {}, {}
    for path in paths:
        old = os.environ.pop("MUNIN_NO_JIT", None)
        if path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"
        try:
            watches[path] = OscillationWatch(_Replay(pdh, cmds), limits, dev.sample_time, float(dev.actuation.current_limit))
        finally:
            os.environ.pop("MUNIN_NO_JIT", None)
            if old is not None:
                os.environ["MUNIN_NO_JIT"] = old
        times[path] = np.empty(n)
        base[path] = np.empty(n)
    compiled_watch = "compiled" in watches and watches["compiled"].__dict__.get("_kw") is not None
    stub = _Replay(pdh, cmds)
    clock = time.perf_counter_ns
    stops = {p: None for p in paths}
    gc.disable()
    for b0 in range(0, n, 1000):
        for path in paths:
            w, dt, db = watches[path], times[path], base[path]
            step = w.step
            for k in range(b0, min(n, b0 + 1000)):
                s = replay[k]
                t0 = clock()
                stub.step(s)
                t1 = clock()
                try:
                    step(s)
                except ControllerStop as exc:
                    stops[path] = stops[path] or (k, str(exc))
                t2 = clock()
                db[k] = t1 - t0
                dt[k] = t2 - t1
    gc.enable()
    print(f"oscillation detector (OscillationWatch.step on a replayed session, {n} ticks each, paths: {', '.join(paths)}; "
          f"compiled detector {'in use' if compiled_watch else 'NOT in use (extension without Watch)'})")
    meds = {}
    for path in paths:
        us, ub = times[path] / 1e3, base[path] / 1e3
        med = float(np.median(us))
        own = med - float(np.median(ub))
        meds[path] = own
        print(f"  {path:9s} step median {med:6.2f} us   p99 {float(np.percentile(us, 99)):6.2f} us   the wrapped stub alone "
              f"{float(np.median(ub)):5.2f} us   the detector's own {own:6.2f} us per tick")
    if len(paths) == 2:
        print(f"  reference / compiled (the detector's own, medians): {meds['reference'] / max(meds['compiled'], 1e-3):.1f}x")
        assert stops["compiled"] == stops["reference"], stops
        assert _watch_state(watches["compiled"]) == _watch_state(watches["reference"]), "compiled and reference detectors differ"


if __name__ == "__main__":
    main()
