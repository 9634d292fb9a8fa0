"""Repeat the real-time test files N times in a row, optionally with a CPU hog on one core.

The tests that run a 1 kHz loop (the device emulator, the UDP client, the real-time scheduler)
must pass every time on a shared 2-core machine, also while another process keeps one core
busy. This script runs them ``--runs`` times (one ``pytest`` subprocess per run, the files in
one process as CI does), optionally with a hog process that busy-loops on one CPU (pinned with
``os.sched_setaffinity`` where available, at normal priority), and prints one line per run
and the pass count:

    rt_repeat: 20/20 passed (hog: on)

The real-time figures the tests print (lines starting ``RT-FIGURES `` followed by JSON: the
host loop's period jitter p99 / max and its missed-deadline fraction) are collected from
every run and summarised at the end (median and worst over the runs): they are reported, not
asserted. The output of a failed run is saved under ``--log-dir`` (default a fresh folder in
the temporary directory) and its failing tests are listed.

Run: .venv/bin/python benchmarks/rt_repeat.py [--runs 20] [--hog] [--hog-cpu N] [--log-dir D]
     [FILE_OR_NODE ...]   (default: the real-time test files, see RT_TESTS)
Exit code 0 if every run passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the tests that run a real-time loop: the emulator / UDP client / Scheduler
RT_TESTS = (
    "tests/test_udp_emulator.py",
    "tests/test_homing.py",
    "tests/test_friction_udp.py",
    "tests/test_crash_safety.py",
    "tests/test_validate_step.py::test_step_validation_on_the_hardware_path_against_the_emulator",
    "tests/test_wire.py::test_tick_timer_and_scheduler",
)

_HOG = "import os, sys\ncpu = int(sys.argv[1])\ntry:\n    os.sched_setaffinity(0, {cpu})\nexcept (AttributeError, OSError):\n    pass\nwhile True:\n    pass\n"


def start_hog(cpu: int | None) -> subprocess.Popen:
    """A process that busy-loops at normal priority, pinned to ``cpu`` (default: CPU 0, the
    one the real-time loops do not pin themselves to, where everything else runs)."""
    if cpu is None:
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
        cpu = cpus[0]
    return subprocess.Popen([sys.executable, "-c", _HOG, str(cpu)], stdin=subprocess.DEVNULL)


def failed_tests(output: str) -> list[str]:
    return sorted(set(re.findall(r"^(?:FAILED|ERROR) (\S+)", output, flags=re.M)))


def figures(output: str) -> list[dict]:
    out = []
    for m in re.finditer(r"^RT-FIGURES (\{.*\})\s*$", output, flags=re.M):
        try:
            out.append(json.loads(m.group(1)))
        except json.JSONDecodeError:
            pass
    return out


def summarise(figs: list[dict]) -> list[str]:
    """Per figure source: median and worst (max) of jitter p99, jitter max, missed fraction."""
    import statistics

    by: dict[str, list[dict]] = {}
    for f in figs:
        by.setdefault(str(f.get("source", "?")), []).append(f)
    lines = []
    for src, fs in sorted(by.items()):
        parts = [f"{src} ({len(fs)} sessions):"]
        for key, unit, scale, nd in (("jitter_p99_s", "us", 1e6, 0), ("jitter_max_s", "us", 1e6, 0), ("missed_fraction", "%", 100.0, 2)):
            vals = [float(f[key]) for f in fs if isinstance(f.get(key), (int, float)) and f[key] == f[key]]
            if vals:
                parts.append(f"{key} median {statistics.median(vals) * scale:.{nd}f} / worst {max(vals) * scale:.{nd}f} {unit}")
        lines.append(" ".join(parts[:1]) + " " + "; ".join(parts[1:]))
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run the real-time test files N times in a row (optionally with a CPU hog).")
    ap.add_argument("tests", nargs="*", help="test files or node ids (default: the real-time tests)")
    ap.add_argument("--runs", type=int, default=20, help="number of runs (default 20)")
    ap.add_argument("--hog", action="store_true", help="keep one CPU busy with a busy-looping process meanwhile")
    ap.add_argument("--hog-cpu", type=int, default=None, help="CPU the hog is pinned to (default: the first allowed CPU)")
    ap.add_argument("--log-dir", type=Path, default=None, help="where the output of failed runs goes")
    ap.add_argument("--timeout", type=float, default=900.0, help="limit per run in s (default 900)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error(f"--runs: expected an integer >= 1, got {args.runs}")
    tests = args.tests or list(RT_TESTS)
    log_dir = args.log_dir or Path(tempfile.mkdtemp(prefix="rt_repeat-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfEP", *tests]
    print(f"rt_repeat: {args.runs} runs of {' '.join(tests)} (hog: {'on' if args.hog else 'off'}); failed runs' output in {log_dir}", flush=True)
    hog = start_hog(args.hog_cpu) if args.hog else None
    passed = 0
    figs: list[dict] = []
    failures: dict[str, int] = {}
    t_all = time.perf_counter()
    try:
        for i in range(1, args.runs + 1):
            t0 = time.perf_counter()
            try:
                p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=args.timeout, stdin=subprocess.DEVNULL)
                output, rc = p.stdout + p.stderr, p.returncode
            except subprocess.TimeoutExpired as exc:
                output = f"{exc.stdout or ''}{exc.stderr or ''}\nrt_repeat: run timed out after {args.timeout:.0f} s"
                output, rc = output if isinstance(output, str) else str(output), -1
            dt = time.perf_counter() - t0
            figs.extend(figures(output))
            last = output.strip().splitlines()[-1] if output.strip() else ""
            if rc == 0:
                passed += 1
                print(f"run {i}/{args.runs}: passed in {dt:.0f} s ({last.strip('= ')})", flush=True)
            else:
                log = log_dir / f"run-{i:02d}.txt"
                log.write_text(output, encoding="utf-8")
                names = failed_tests(output) or [f"exit code {rc}"]
                for n in names:
                    failures[n] = failures.get(n, 0) + 1
                print(f"run {i}/{args.runs}: FAILED in {dt:.0f} s: {', '.join(names)} (output: {log})", flush=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    for line in summarise(figs):
        print(f"rt_repeat: real-time figures (reported, not asserted): {line}")
    for n, c in sorted(failures.items()):
        print(f"rt_repeat: {n} failed in {c} of {args.runs} runs")
    print(f"rt_repeat: {passed}/{args.runs} passed (hog: {'on' if args.hog else 'off'}) in {time.perf_counter() - t_all:.0f} s", flush=True)
    return 0 if passed == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
