"""Memory of a long admittance session, reported: peak resident memory of ``munin
run-admittance`` (simulator, realistic profile) for a session of ``--duration`` s (600 by
default), while the session runs and in total (run, summary and report), sampled from
/proc every 50 ms, and the kernel's high-water mark (``ru_maxrss`` of the child). Goal: the
total peak under 400 MB.

    python benchmarks/bench_memory.py [--duration 600] [--scenario push-x]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOAL_MB = 400.0


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--scenario", default="push-x")
    args = ap.parse_args()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as td:
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", f"{td}/data", "--reports-dir", f"{td}/reports", "--quiet",
               "run-admittance", "--scenario", args.scenario, "--md", "0.0001,0.5,0.5", "--kd", "0.002,5,5",
               "--duration", str(args.duration), "--profile", "realistic", "--json"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
        samples = []  # (t, rss_mb, phase)
        runs = Path(td) / "data" / "runs"
        while proc.poll() is None:
            done = any((d / "run.toml").exists() and "end_reason = \"running\"" not in (d / "run.toml").read_text()
                       for d in runs.iterdir()) if runs.is_dir() else False
            samples.append((time.monotonic() - t0, _rss_mb(proc.pid), "report" if done else "run"))
            time.sleep(0.05)
        out, err = proc.communicate()
        wall = time.monotonic() - t0
        maxrss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        disk = sum(f.stat().st_size for f in runs.rglob("*") if f.is_file()) / 1e6 if runs.is_dir() else 0.0
    if proc.returncode != 0:
        print(f"run-admittance failed ({proc.returncode}): {err.strip()[-2000:]}")
        sys.exit(1)
    run_peak = max((m for _, m, ph in samples if ph == "run"), default=0.0)
    rep_peak = max((m for _, m, ph in samples if ph == "report"), default=0.0)
    t_run = max((t for t, _, ph in samples if ph == "run"), default=0.0)
    print(f"{args.duration:.0f} s admittance session ({args.scenario}, realistic) reported in {wall:.1f} s wall "
          f"(session {t_run:.1f} s, summary and report {wall - t_run:.1f} s); log {disk:.0f} MB on disk")
    print(f"peak resident memory: while running {run_peak:.0f} MB, while summarising and reporting {rep_peak:.0f} MB; "
          f"high-water mark (ru_maxrss) {maxrss:.0f} MB (goal < {GOAL_MB:.0f} MB) -> {'met' if maxrss < GOAL_MB else 'MISSED'}")


if __name__ == "__main__":
    main()
