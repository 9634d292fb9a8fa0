"""Wall time and runs per second of a Z-width map: 3 Md x 24 rays x 6 bisection steps (432
closed-loop simulations of 1.06 s each) on N local workers, and the prediction's time.

    .venv/bin/python benchmarks/bench_zwidth.py [--workers 2] [--rays 24] [--steps 6]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rays", type=int, default=24)
    ap.add_argument("--steps", type=int, default=6)
    args = ap.parse_args()
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.engine import make_executor
    from munin_cli.jobs.limits import explore_limits

    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context(Path(tmp) / "d", Path(tmp) / "r")
        spec = resolve_device("sim", None, ctx)
        t0 = time.perf_counter()
        with make_executor(args.workers) as ex:
            out = explore_limits(ctx, spec, md_kg=[0.2, 1.0, 6.0], axis="x", rays=args.rays, steps=args.steps, executor=ex)
        wall = time.perf_counter() - t0
    print(f"Z-width map x: 3 Md x {args.rays} rays x {args.steps} steps = {out['runs']} runs on {args.workers} worker(s): "
          f"{wall:.1f} s total, prediction {out['wall_predicted_s']:.1f} s, simulation {out['wall_simulated_s']:.1f} s "
          f"({out['runs_per_s']:.1f} runs/s); {out['disagreements']} of {out['judged']} judged points disagree with the prediction")


if __name__ == "__main__":
    main()
