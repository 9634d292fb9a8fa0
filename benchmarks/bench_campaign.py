"""Time of the default campaign on the simulator (protocols/campaign.toml): per step and total,
with 1 repeat and with 5 repeats per validation condition on a process pool, in one run.

    .venv/bin/python benchmarks/bench_campaign.py [--profile realistic] [--workers 2] [--repeats 1,5]
                                                  [--path both|compiled|reference] [--no-step]

Issue 16: each configuration on the compiled path and on the plain-Python reference
(``MUNIN_NO_JIT=1``, inherited by the pool's workers) in one run, and ``validate --protocol
step`` end to end (plan, runs, analysis, report), with the ratios (goal >= 2x).

Runs in temporary data dirs (nothing is written into the checkout). Goals: the whole default
campaign in under 5 minutes on a 2-core machine; the 5-repeat campaign on 2 workers at most 3x
the 1-repeat one (issue: repeated runs must not make a campaign 5x slower).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def one(profile: str, repeats: int, workers: int) -> tuple[float, dict[str, float]]:
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.engine import make_executor
    from munin_cli.jobs.campaign import run_campaign

    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context(data_dir=Path(tmp) / "data", reports_dir=Path(tmp) / "reports")
        spec = resolve_device("sim", None, ctx)
        t0 = time.perf_counter()
        with make_executor(workers) as ex:
            out = run_campaign(ctx, spec, REPO / "protocols" / "campaign.toml", profile=profile, repeats=repeats,
                               show_progress=False, executor=ex)
        total = time.perf_counter() - t0
    steps = {k: float(v["wall_s"]) for k, v in out["steps"].items()}
    steps["report"] = total - sum(steps.values())
    return total, steps


def step_validation(profile: str) -> float:
    """Wall time of ``munin validate --protocol step`` (the protocol file's repeats, inline)."""
    from munin_cli.jobs.validation import run_validation
    from munin_cli.model.params import load_device

    params = load_device(REPO / "data" / "devices" / "munin.toml")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_validation("step", params, Path(tmp) / "data", Path(tmp) / "reports", profile=profile, progress=False)
        return time.perf_counter() - t0


class use_path:
    def __init__(self, path: str):
        self.path = path

    def __enter__(self):
        self.old = os.environ.pop("MUNIN_NO_JIT", None)
        if self.path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"

    def __exit__(self, *exc):
        os.environ.pop("MUNIN_NO_JIT", None)
        if self.old is not None:
            os.environ["MUNIN_NO_JIT"] = self.old
        return False


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", default="1,5", help="comma-separated repeats per condition to time")
    ap.add_argument("--path", choices=("both", "compiled", "reference"), default="both")
    ap.add_argument("--no-step", action="store_true", help="skip validate --protocol step")
    args = ap.parse_args()
    from munin_cli import fast

    paths = ("compiled", "reference") if args.path == "both" else (args.path,)
    if "compiled" in paths and fast.kernels() is None:
        print(f"compiled path not available: {fast.status()}")
        paths = tuple(p for p in paths if p != "compiled") or ("reference",)
    reps = [int(x) for x in args.repeats.split(",")]
    totals = {}
    for r in reps:
        for path in paths:
            with use_path(path):
                total, steps = one(args.profile, r, args.workers)
            totals[(r, path)] = total
            print(f"default campaign, profile {args.profile}, {r} repeat(s), {args.workers} worker(s), {path}: total {total:7.2f} s "
                  f"(goal < 300 s: {'met' if total < 300 else 'NOT met'})")
            for k, v in steps.items():
                print(f"  {k:10s} {v:7.2f} s")
    for path in paths:
        if len(reps) >= 2:
            lo, hi = min(reps), max(reps)
            ratio = totals[(hi, path)] / totals[(lo, path)]
            print(f"{path}: {hi} repeats / {lo} repeat: {ratio:.2f}x (goal <= 3x: {'met' if ratio <= 3 else 'NOT met'})")
    if len(paths) == 2:
        for r in reps:
            ratio = totals[(r, "reference")] / totals[(r, "compiled")]
            print(f"campaign, {r} repeat(s): reference / compiled {ratio:.2f}x (goal >= 2x: {'met' if ratio >= 2 else 'NOT met'})")
    if not args.no_step:
        st = {}
        for path in paths:
            with use_path(path):
                st[path] = step_validation(args.profile)
            print(f"validate --protocol step, {path}: {st[path]:.2f} s")
        if len(paths) == 2:
            ratio = st["reference"] / st["compiled"]
            print(f"validate --protocol step: reference / compiled {ratio:.2f}x (goal >= 2x: {'met' if ratio >= 2 else 'NOT met'})")


if __name__ == "__main__":
    main()
