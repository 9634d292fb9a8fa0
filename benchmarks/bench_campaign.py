"""Time of the default campaign on the simulator (protocols/campaign.toml): per step and total,
with 1 repeat and with 5 repeats per validation condition on a process pool, in one run.

    .venv/bin/python benchmarks/bench_campaign.py [--profile realistic] [--workers 2] [--repeats 1,5]

Runs in temporary data dirs (nothing is written into the checkout). Goals: the whole default
campaign in under 5 minutes on a 2-core machine; the 5-repeat campaign on 2 workers at most 3x
the 1-repeat one (issue: repeated runs must not make a campaign 5x slower).
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", default="1,5", help="comma-separated repeats per condition to time")
    args = ap.parse_args()
    reps = [int(x) for x in args.repeats.split(",")]
    totals = {}
    for r in reps:
        total, steps = one(args.profile, r, args.workers)
        totals[r] = total
        print(f"default campaign, profile {args.profile}, {r} repeat(s), {args.workers} worker(s): total {total:7.2f} s "
              f"(goal < 300 s: {'met' if total < 300 else 'NOT met'})")
        for k, v in steps.items():
            print(f"  {k:10s} {v:7.2f} s")
    if len(reps) >= 2:
        lo, hi = min(reps), max(reps)
        ratio = totals[hi] / totals[lo]
        print(f"{hi} repeats / {lo} repeat: {ratio:.2f}x (goal <= 3x: {'met' if ratio <= 3 else 'NOT met'})")


if __name__ == "__main__":
    main()
