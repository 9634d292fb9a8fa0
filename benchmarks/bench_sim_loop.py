"""Closed-loop simulated session: speed and memory.

A 30 s run at the device file's control period (1 kHz) of the simulated Munin (``realistic``
profile: friction, encoder quantization, body mismatch) with a cheap joint-space PD, logged to
a temporary run folder like every run. ``--motion circle`` (default): the PD tracks joint
angles precomputed (by IK, before the run) for a 1 cm circle of the handle at 0.5 Hz, so the
joints keep sliding through friction; ``--motion hold``: the PD holds the start pose (every
joint soon sticks, which is the simulator's cheapest case). Prints the wall time, the
real-time factor (goal >= 20x), the physics substep, the per-tick cost (median / p99), the
simulator's own step cost (median / p99) and what is left for the adapter + loop + log, and
the peak memory (``ru_maxrss``; goal < 300 MB).

Both paths in one run (issue 16): every round runs the compiled path (munin_cli.fast) and the
plain-Python reference (``MUNIN_NO_JIT=1``) on the same plan, alternating which goes first;
it prints each path's real-time factor (wall and CPU), their ratio (goal >= 5x), and MuJoCo
stepping the same plant (the referee's model, RK4 at 0.1 ms, the accuracy the MuJoCo tests
match) without controller or log, as a yardstick for the physics alone.

The joint PD above is this benchmark's own stand-in (plain float arithmetic, the same Python
on both paths), kept so the figures stay comparable with earlier runs. ``--loop admittance``
(also part of the default ``--loop both``) times the closed loop the lab runs by the thousand
(validations, Z-width maps, campaigns): ``munin run-admittance --scenario push-x`` as a plan
through the engine (``engine.execute``: device, thesis-design admittance controller with the
friction lookup of a stored table, oscillation detector, supervisor, Parquet log, run.toml),
timed around ``execute`` (so opening the device, building the controller and closing the log
count), the two paths alternating after one warm-up run each.

    python benchmarks/bench_sim_loop.py [--duration 30] [--profile realistic] [--motion circle|hold]
                                        [--substep S] [--runs N] [--path both|compiled|reference]
                                        [--loop both|pd|admittance] [--no-mujoco] [--cprofile]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from munin_cli.device.sim_device import open_sim_device  # noqa: E402
from munin_cli.model.params import load_device  # noqa: E402
from munin_cli.session import run_session, start_run  # noqa: E402


class JointHoldPD:
    """Joint-space PD to reference angles: i = (Kp (q_ref - q) - Kd qdot_fd) / (k_t G), with
    qdot by finite difference of the measured angles; ``q_ref`` fixed (4,) or one row per tick
    (n, 4). Records the wall time of every tick."""

    columns = ("qdot_fd1_rad_s", "qdot_fd2_rad_s", "qdot_fd3_rad_s", "qdot_fd4_rad_s")

    def __init__(self, q_ref, sample_time_s, torque_per_amp, n_ticks, kp=3.0, kd=0.03):
        q_ref = np.asarray(q_ref, dtype=float)
        self.q_path = q_ref.tolist() if q_ref.ndim == 2 else None
        self.q_ref = q_ref.tolist() if q_ref.ndim == 1 else self.q_path[0]
        self.inv_ts = 1.0 / sample_time_s
        self.inv_k = 1.0 / torque_per_amp
        self.kp, self.kd = kp, kd
        self.prev = None
        self._log = (0.0, 0.0, 0.0, 0.0)
        self.t_tick = np.zeros(n_ticks + 2)
        self.n = 0
        self._out = np.zeros(4)

    def step(self, sample):
        self.t_tick[self.n] = time.perf_counter()
        if self.q_path is not None:
            self.q_ref = self.q_path[min(self.n, len(self.q_path) - 1)]
        self.n += 1
        q = sample.q_rad.tolist()
        prev = self.prev if self.prev is not None else q
        r, kp, kd, w, ik = self.q_ref, self.kp, self.kd, self.inv_ts, self.inv_k
        d0, d1, d2, d3 = (q[0] - prev[0]) * w, (q[1] - prev[1]) * w, (q[2] - prev[2]) * w, (q[3] - prev[3]) * w
        self.prev = q
        self._log = (d0, d1, d2, d3)
        out = self._out = np.array(
            [
                (kp * (r[0] - q[0]) - kd * d0) * ik,
                (kp * (r[1] - q[1]) - kd * d1) * ik,
                (kp * (r[2] - q[2]) - kd * d2) * ik,
                (kp * (r[3] - q[3]) - kd * d3) * ik,
            ]
        )
        return out

    def log_values(self):
        return self._log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--motion", choices=("circle", "hold"), default="circle")
    ap.add_argument("--kp", type=float, default=3.0, help="joint stiffness [N m/rad]")
    ap.add_argument("--substep", type=float, default=None, help="physics substep [s] (default: the simulator's)")
    ap.add_argument("--background", action="store_true", help="write the Parquet parts on a worker thread")
    ap.add_argument("--cprofile", action="store_true", help="print the 25 most expensive functions")
    ap.add_argument("--runs", type=int, default=3, help="uninstrumented runs per path for the real-time factor (median)")
    ap.add_argument("--path", choices=("both", "compiled", "reference"), default="both", help="which implementation(s) to run")
    ap.add_argument("--no-mujoco", action="store_true", help="skip MuJoCo stepping the same plant")
    ap.add_argument("--loop", choices=("both", "pd", "admittance"), default="both",
                    help="the benchmark's joint PD, the admittance session through the engine, or both")
    args = ap.parse_args()

    from munin_cli import fast

    params = load_device(REPO / "data" / "devices" / "munin.toml")
    paths = ("compiled", "reference") if args.path == "both" else (args.path,)
    if "compiled" in paths and fast.kernels() is None:
        print(f"compiled path not available: {fast.status()}")
        paths = tuple(p for p in paths if p != "compiled") or ("reference",)
    # the real-time factor from plain runs (no timing wrapper around the simulator's step),
    # the paths alternating (which goes first changes every round: the shared machine's load
    # drifts)
    if args.loop in ("both", "admittance"):
        admittance_loop(args, paths)
    if args.loop == "admittance":
        return
    rtfs = {p: [] for p in paths}
    cpus = {p: [] for p in paths}
    for k in range(max(1, args.runs)):
        for path in paths if k % 2 == 0 else paths[::-1]:
            with use_path(path):
                rtf, cpu_rtf = run(args, params, instrument=False)
            rtfs[path].append(rtf)
            cpus[path].append(cpu_rtf)
    print(f"closed loop: {args.profile} profile, motion {args.motion}, {args.duration:.0f} s per run, {len(rtfs[paths[0]])} plain runs per path")
    for path in paths:
        med = float(np.median(rtfs[path]))
        print(
            f"  {path:9s} real-time factor median {med:6.1f}x (runs {', '.join(f'{r:.1f}' for r in rtfs[path])}); "
            f"CPU median {np.median(cpus[path]):6.1f}x (goal >= 20x: {'met' if med >= 20 else 'MISSED'})"
        )
    if len(paths) == 2:
        wall = np.median(rtfs["compiled"]) / np.median(rtfs["reference"])
        cpu = np.median(cpus["compiled"]) / np.median(cpus["reference"])
        print(f"  compiled / reference: {wall:.2f}x wall, {cpu:.2f}x CPU (goal >= 5x: {'met' if min(wall, cpu) >= 5 else 'MISSED'})")
    if not args.no_mujoco:
        mj = mujoco_rtf(params, args)
        if mj is not None:
            print(f"MuJoCo stepping the same plant (RK4, 0.1 ms, physics only, no controller, no log): real-time factor {mj:.1f}x")
            for path in paths:
                print(f"  {path} closed loop / MuJoCo physics alone: {np.median(rtfs[path]) / mj:.2f}x")
    # then one instrumented run per path for the cost breakdown
    for path in paths:
        print(f"[{path}]", end=" ")
        with use_path(path):
            run(args, params, instrument=True)


class use_path:
    """``with use_path("reference"):`` builds everything inside on the plain-Python reference
    (``MUNIN_NO_JIT=1``), ``"compiled"`` on the compiled path."""

    def __init__(self, path: str):
        self.path = path

    def __enter__(self):
        self.old = os.environ.get("MUNIN_NO_JIT")
        if self.path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"
        else:
            os.environ.pop("MUNIN_NO_JIT", None)

    def __exit__(self, *exc):
        if self.old is None:
            os.environ.pop("MUNIN_NO_JIT", None)
        else:
            os.environ["MUNIN_NO_JIT"] = self.old
        return False


def admittance_loop(args, paths) -> None:
    """The admittance closed loop through the engine on both paths (see the module docstring):
    real-time factor (wall and CPU) of ``engine.execute`` per path, median of ``--runs``."""
    import pandas as pd

    from munin_cli import friction_store
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.engine import execute
    from munin_cli.jobs.admittance import admittance_plan

    with tempfile.TemporaryDirectory() as td:
        ctx = Context(data_dir=Path(td) / "data", reports_dir=Path(td) / "reports")
        spec = resolve_device("sim", None, ctx)
        # a stored table, so the friction lookup runs every tick as in a lab's session (the
        # shape of the realistic profile's friction; its values do not change the cost)
        v = np.array([-1.8, -1.05, -0.6, -0.35, -0.22, -0.13, -0.075, 0.075, 0.13, 0.22, 0.35, 0.6, 1.05, 1.8])
        t = np.sign(v) * (0.015 + 0.0075 * np.exp(-((v / 0.15) ** 2))) + 0.004 * v
        rows = pd.DataFrame([{"joint": j, "velocity_rad_s": a, "torque_Nm": b, "spread_Nm": 1e-4, "kept": True}
                             for j in (1, 2, 3, 4) for a, b in zip(v, t)])
        st = friction_store.save_table(ctx.friction_dir, rows, {"device": {"name": spec.params.name}}, tag="bench")
        friction_store.activate(ctx.friction_dir, st.id)
        plan = admittance_plan(spec, ctx, scenario="push-x", duration_s=args.duration, profile=args.profile, seed=1)
        rtfs = {p: [] for p in paths}
        cpus = {p: [] for p in paths}
        ends = set()
        for k in range(max(1, args.runs) + 1):  # round 0: one warm-up run per path (imports, first design)
            for path in paths if k % 2 == 0 else paths[::-1]:
                with use_path(path):
                    wall0, cpu0 = time.perf_counter(), time.process_time()
                    res = execute(plan if k else plan.replace(duration_s=1.0), ctx.data_dir)
                    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
                ends.add(res.end_reason)
                if k:
                    rtfs[path].append(res.t_end_s / wall)
                    cpus[path].append(res.t_end_s / cpu)
    print(f"admittance closed loop through the engine: push-x scenario, {args.profile} profile, thesis design, friction table, "
          f"{args.duration:.0f} s per run, {len(rtfs[paths[0]])} runs per path (end reasons: {', '.join(sorted(ends))})")
    for path in paths:
        print(f"  {path:9s} real-time factor median {np.median(rtfs[path]):6.1f}x (runs {', '.join(f'{r:.1f}' for r in rtfs[path])}); "
              f"CPU median {np.median(cpus[path]):6.1f}x")
    if len(paths) == 2:
        wall = np.median(rtfs["compiled"]) / np.median(rtfs["reference"])
        cpu = np.median(cpus["compiled"]) / np.median(cpus["reference"])
        print(f"  compiled / reference: {wall:.2f}x wall, {cpu:.2f}x CPU (goal >= 5x: {'met' if min(wall, cpu) >= 5 else 'MISSED'})")


def mujoco_rtf(params, args, sim_s: float = 3.0):
    """Real-time factor of MuJoCo (:class:`munin_cli.sim.referee.MujocoReferee`: the same
    device file, RK4 at 0.1 ms) stepping the plant in control periods of the device's sample
    time under slowly varying joint torques, best of 3 (physics alone)."""
    try:
        from munin_cli.sim.referee import MujocoReferee
    except ImportError:
        return None
    ts = params.sample_time
    n = int(round(sim_s / ts))
    best = math.inf
    for _ in range(3):
        try:
            ref = MujocoReferee(params, (0.05, 0.01, -0.01))
        except ImportError:
            return None
        t0 = time.perf_counter()
        for k in range(n):
            ref.step((0.002 * math.sin(k * 3e-3), -0.002, 0.001 * math.cos(k * 2e-3), 0.0), ts)
        best = min(best, time.perf_counter() - t0)
    return n * ts / best


def run(args, params, *, instrument: bool):
    p0 = (0.05, 0.01, -0.01)
    dev = open_sim_device(params, args.profile, p0=p0, substep_s=args.substep, seed=1)
    q_start = dev.read().q_rad
    n_ticks = int(round(args.duration / dev.sample_time_s))
    if args.motion == "hold":
        q_ref = q_start
    else:
        from munin_cli.model.kinematics import ik

        t = np.arange(n_ticks + 1) * dev.sample_time_s
        r, f = 0.01, 0.5
        path = np.stack([np.full_like(t, p0[0]), p0[1] + r * np.sin(2 * np.pi * f * t), p0[2] + r * (1 - np.cos(2 * np.pi * f * t))], axis=1)
        q_ref = np.array([ik(params.geometry, p) for p in path])
    ctl = JointHoldPD(q_ref, dev.sample_time_s, dev.torque_per_amp, n_ticks, kp=args.kp)

    # time the device's command by wrapping it (adds two perf_counter calls per tick)
    # (the device's command: clipping + the simulator's step; on the compiled path one C call)
    plant = dev.plant
    raw_step = dev.command
    t_step = np.zeros(n_ticks + 2)
    cnt = [0]
    perf = time.perf_counter

    def timed_step(currents):
        t0 = perf()
        res = raw_step(currents)
        t_step[cnt[0]] = perf() - t0
        cnt[0] += 1
        return res

    if instrument:
        dev.command = timed_step

    with tempfile.TemporaryDirectory() as td:
        writer = start_run(td, "bench", dev, ctl, seed=1, command_line=sys.argv, background=args.background)
        prof = None
        if args.cprofile:
            import cProfile

            prof = cProfile.Profile()
            prof.enable()
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        res = run_session(dev, ctl, duration_s=args.duration, writer=writer)
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        if prof is not None:
            prof.disable()
        from munin_cli.logs import read_run

        meta, df = read_run(writer.run_dir)
        disk = sum(f.stat().st_size for f in (writer.run_dir / "samples").iterdir())
    dev.close()

    n = res.n_ticks
    sim_s = n * dev.sample_time_s
    if not instrument:
        return sim_s / wall, sim_s / cpu
    print("instrumented run (the device's command timed; adds two clock reads per tick):")
    tick = np.diff(ctl.t_tick[: ctl.n])  # start-to-start wall time of each tick
    step = t_step[: cnt[0]]
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    rtf = sim_s / wall
    q_log = df[[f"q{i}_rad" for i in range(1, 5)]].to_numpy()
    q_err = np.max(np.abs(q_log - (np.asarray(q_ref) if np.ndim(q_ref) == 1 else np.asarray(q_ref)[: len(q_log)])))
    travel = float(np.sum(np.hypot(np.diff(df["p_true_x_m"]), np.diff(df["p_true_y_m"]))))
    print(f"run: {args.profile} profile, motion {args.motion}, parts written {'on a worker thread' if args.background else 'inline'}, {n} ticks ({sim_s:.1f} s simulated), end reason {res.end_reason}, {len(df)} rows logged ({disk / 1e6:.1f} MB)")
    print(f"control period: {dev.sample_time_s * 1e3:.3f} ms; physics substep: {plant.substep_s * 1e3:.4f} ms ({plant.n_substeps} per period)")
    print(f"wall time: {wall:.2f} s; real-time factor of this instrumented run: {rtf:.1f}x")
    print(f"CPU time: {cpu:.2f} s; CPU real-time factor {sim_s / cpu:.1f}x (what an unloaded core would give; the machine is shared)")
    print(f"per tick (start to start): median {np.median(tick) * 1e6:.1f} us, p99 {np.percentile(tick, 99) * 1e6:.1f} us, max {tick.max() * 1e3:.2f} ms")
    print(f"device command (clip + simulator step): median {np.median(step) * 1e6:.1f} us, p99 {np.percentile(step, 99) * 1e6:.1f} us ({step.sum() / wall * 100:.0f} % of the wall time)")
    print(f"read + supervisor + controller + log: median {(np.median(tick) - np.median(step)) * 1e6:.1f} us per tick")
    print(f"peak memory (ru_maxrss): {rss_mb:.0f} MB (goal < 300 MB) -> {'met' if rss_mb < 300 else 'MISSED'}")
    print(f"tracking: max |q - q_ref| = {q_err * 1e3:.3f} mrad; handle travel {travel:.3f} m; saturated {100 * df['saturated'].mean():.1f} % of ticks")
    if prof is not None:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
