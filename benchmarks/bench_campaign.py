"""Time of the default campaign on the simulator (protocols/campaign.toml): per step and total.

    .venv/bin/python benchmarks/bench_campaign.py [--profile realistic] [--repeat 1]

Runs in a temporary data dir (nothing is written into the checkout). The goal: the whole
default campaign in under 5 minutes on a 2-core machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()

    from munin_cli.jobs.campaign import run_campaign
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context

    per_step: dict[str, list[float]] = {}
    totals = []
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            ctx = Context(data_dir=Path(tmp) / "data", reports_dir=Path(tmp) / "reports")
            spec = resolve_device("sim", None, ctx)
            t0 = time.perf_counter()
            out = run_campaign(ctx, spec, REPO / "protocols" / "campaign.toml", profile=args.profile, show_progress=False)
            totals.append(time.perf_counter() - t0)
            for k, v in out["steps"].items():
                per_step.setdefault(k, []).append(float(v["wall_s"]))
    print(f"default campaign, profile {args.profile}, {args.repeat} repeat(s)")
    for k, v in per_step.items():
        print(f"  {k:10s} median {statistics.median(v):7.2f} s   max {max(v):7.2f} s")
    report = statistics.median(totals) - sum(statistics.median(v) for v in per_step.values())
    print(f"  {'report':10s} median {report:7.2f} s   (campaign report and comparison)")
    print(f"  {'total':10s} median {statistics.median(totals):7.2f} s   max {max(totals):7.2f} s   goal < 300 s: "
          f"{'met' if max(totals) < 300 else 'NOT met'} ({max(totals) / 300:.2f} of the budget)")


if __name__ == "__main__":
    main()
