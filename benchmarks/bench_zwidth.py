"""Wall time and runs per second of a Z-width map: 3 Md x 24 rays x 6 bisection steps (432
closed-loop simulations of 1.06 s each, realistic, axis x) on N local workers and on a Dask
cluster that this script starts on loopback (a scheduler and one worker process with N
single-threaded workers); the two maps' verdicts must be identical. Also prints, per Md, the
agreement of the simulated verdicts with the predicted boundary and the thesis' box against
the simulated map (the figures of docs/zwidth.md).

    nice -n 10 .venv/bin/python benchmarks/bench_zwidth.py [--workers 2] [--rays 24] [--steps 6] [--seed 0] [--seeds 1]
        [--no-dask] [--design kalman-virtual]

``--design kalman-virtual``: the map of the kalman + virtual design (``place-observer
--estimator kalman --law virtual`` defaults, made in the temporary data dir).
``--seeds N`` (N > 1): every point simulated with N seeds (``explore-limits --seeds``); the
map with one seed (the same ``--seed``) is made too, on the same local workers, and the two
compared: agreement, the simulated stable radius per ray (N seeds over one), wall time and
runs per second.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MDS = [0.2, 1.0, 6.0]


@contextlib.contextmanager
def loopback_cluster(tmp: Path, n_workers: int):
    """A Dask scheduler and a worker (``n_workers`` processes, one thread each) on 127.0.0.1;
    yields the scheduler's address; both are stopped on exit."""
    exe = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    cmd = [exe] if exe else [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched_file = tmp / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([*cmd, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        t0 = time.monotonic()
        while not sched_file.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([*cmd, "worker", address, "--nworkers", str(n_workers), "--nthreads", "1", "--no-dashboard",
                                       "--local-directory", str(tmp / "worker")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      cwd=str(tmp), env=env))
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(n_workers, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def run_map(tmp: Path, name: str, rays: int, steps: int, workers: int | None = None, scheduler: str | None = None, seed: int = 0,
            design: str | None = None, seeds: int = 1) -> dict:
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.engine import make_executor
    from munin_cli.jobs.limits import explore_limits

    ctx = Context(tmp / name / "d", tmp / name / "r")
    spec = resolve_device("sim", None, ctx)
    if design == "kalman-virtual":
        subprocess.run([sys.executable, "-m", "munin_cli", "--data-dir", str(tmp / name / "d"), "place-observer", "--estimator", "kalman",
                        "--law", "virtual", "--name", "kv"], check=True, cwd=str(REPO), stdout=subprocess.DEVNULL)
        design = "kv"
    t0 = time.perf_counter()
    with make_executor(workers, scheduler) as ex:
        out = explore_limits(ctx, spec, md_kg=MDS, axis="x", rays=rays, steps=steps, executor=ex, seed=seed,
                             design=design, seeds=seeds)
    out["wall_s"] = time.perf_counter() - t0
    where = f"{workers} local workers" if scheduler is None else f"Dask cluster on loopback ({workers} worker processes)"
    print(f"[{where}] Z-width map x: 3 Md x {rays} rays x {steps} steps x {seeds} seed(s) = {out['runs']} runs: wall {out['wall_s']:.1f} s "
          f"(prediction {out['wall_predicted_s']:.1f} s, simulation {out['wall_simulated_s']:.1f} s), "
          f"{out['runs'] / out['wall_s']:.2f} runs/s overall, {out['runs_per_s']:.2f} runs/s simulating", flush=True)
    return out


def agreement(out: dict) -> None:
    """Per Md: judged points, disagreements (both ways), and the thesis' box against the map."""
    from munin_cli.protocols import zwidth as zw

    pts, bnd, box = out["points"], out["boundary"], out["box"]
    j = pts[pts.judged]
    print(f"total: {len(j)} of {len(pts)} points judged, {int((j.predicted_stable & ~j.stable).sum())} predicted stable but "
          f"unstable in simulation, {int((~j.predicted_stable & j.stable).sum())} predicted unstable but stable; runs not completed "
          f"{int((pts.end_reason != 'completed').sum()) if 'end_reason' in pts else -1}")
    print(f"agreement with the prediction (a point is judged when its radius is outside +-15 % of the predicted one):")
    for md in MDS:
        p = pts[pts.md_kg == md]
        j = p[p.judged]
        pred_s_grows = int(((j.predicted_stable) & (~j.stable)).sum())
        pred_u_stable = int(((~j.predicted_stable) & (j.stable)).sum())
        b = bnd[bnd.md_kg == md].sort_values("ray")
        bx = box[box.md_kg == md]
        stopped = int((p.end_reason != "completed").sum()) if "end_reason" in p else -1
        print(f"  Md {md:g} kg: {len(j)} of {len(p)} points judged, {pred_s_grows} predicted stable but unstable in simulation, "
              f"{pred_u_stable} predicted unstable but stable; runs not completed {stopped}")
        kd_pure = b.iloc[-1]
        kp_pure = b.iloc[0]
        def mark(row):  # an end of the bracket no run reached: the initial bracket's
            return ("" if row.stable_end_simulated else " (stable end not simulated)") + (
                "" if row.unstable_end_simulated else " (unstable end not simulated)")

        print(f"    damping only (90 deg): predicted Md^-1 KDd {kd_pure.r_predicted * zw.KD_REF[1]:.0f} 1/s, simulated bracket "
              f"{kd_pure.r_sim_stable * zw.KD_REF[1]:.0f}-{kd_pure.r_sim_unstable * zw.KD_REF[1]:.0f} 1/s (box 250){mark(kd_pure)}")
        print(f"    stiffness only (0 deg): predicted r {kp_pure.r_predicted:.3f}, simulated bracket r {kp_pure.r_sim_stable:.3f}-"
              f"{kp_pure.r_sim_unstable:.3f} (Md^-1 KPd {kp_pure.r_sim_stable * zw.KP_REF[1]:.0f}-"
              f"{kp_pure.r_sim_unstable * zw.KP_REF[1]:.0f} 1/s^2; box 15790){mark(kp_pure)}")
        inside = int(bx.box_within_sim.sum())
        worst = (b.r_sim_stable.where(b.stable_end_simulated, 0.0).to_numpy() * [max(math.cos(a), math.sin(a)) for a in b.phi_deg.map(math.radians)])
        print(f"    thesis box inside the simulated stable region on {inside} of {len(bx)} rays; simulated stable radius / box "
              f"radius per ray min {worst.min():.2f}, median {sorted(worst)[len(worst) // 2]:.2f}, max {worst.max():.2f}")


def compare_seeds(many: dict, one: dict) -> None:
    """The map with N seeds per point against the one with one seed: per Md the simulated
    stable radius per ray (N seeds over one; rays where both have one), the points whose runs
    disagree among themselves."""
    pts = many["points"]
    mixed = pts[(pts.n_unstable > 0) & (pts.n_unstable < pts.n_runs)]
    print(f"{many['seeds']} seeds against 1: {len(pts)} points, {int((pts.n_unstable == 0).sum())} with every run stable, "
          f"{int((pts.n_unstable == pts.n_runs).sum())} with every run unstable, {len(mixed)} mixed; unstable points' worst run "
          f"ended {pts[~pts.stable].end_reason.value_counts().to_dict()}")
    for md in MDS:
        a = many["boundary"][many["boundary"].md_kg == md].sort_values("ray")
        b = one["boundary"][one["boundary"].md_kg == md].sort_values("ray")
        ra = a.r_sim_stable.where(a.stable_end_simulated, 0.0).to_numpy()
        rb = b.r_sim_stable.where(b.stable_end_simulated, 0.0).to_numpy()
        both = (ra > 0) & (rb > 0)
        q = sorted(ra[both] / rb[both])
        print(f"  Md {md:g} kg: simulated stable radius, {many['seeds']} seeds over 1, per ray: median {statistics.median(q):.3f} "
              f"(min {q[0]:.3f}, max {q[-1]:.3f}; {len(q)} rays with a stable run in both); smaller on {int((ra < rb).sum())}, "
              f"equal on {int((ra == rb).sum())}, larger on {int((ra > rb).sum())} rays")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rays", type=int, default=24)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--design", default=None, choices=[None, "kalman-virtual"])
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        local = run_map(tmp, "local", args.rays, args.steps, workers=args.workers, seed=args.seed, design=args.design,
                        seeds=args.seeds)
        agreement(local)
        if args.seeds > 1:
            one = run_map(tmp, "one-seed", args.rays, args.steps, workers=args.workers, seed=args.seed, design=args.design)
            agreement(one)
            compare_seeds(local, one)
        if args.no_dask:
            return
        with loopback_cluster(tmp, args.workers) as address:
            remote = run_map(tmp, "dask", args.rays, args.steps, workers=args.workers, scheduler=address, seed=args.seed,
                              design=args.design, seeds=args.seeds)
        a = local["points"].drop(columns=["wall_s"], errors="ignore").reset_index(drop=True)
        b = remote["points"].drop(columns=["wall_s"], errors="ignore").reset_index(drop=True)
        same_verdicts = list(a.stable) == list(b.stable)
        same_all = a.equals(b)
        print(f"local pool vs Dask cluster: verdicts identical: {same_verdicts} ({len(a)} points); every column but the wall time "
              f"identical: {same_all}")
        if not same_verdicts:
            sys.exit(1)


if __name__ == "__main__":
    main()
