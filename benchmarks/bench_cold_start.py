"""Cold start of a command before and after the compiled path (issue 16: at most +0.3 s).

Measures, in one session, the wall time of fresh processes running ``munin --help`` and a 1 s
``munin simulate`` (realistic profile, logged like every run) on three trees:

- ``before``: HEAD without the compiled path: ``git archive HEAD``, then every file that the
  compiled path's commits (those touching munin_cli/fast/_kernels.c) changed put back as it
  was before the first of them (added files removed), so only the compiled path differs
  (``--before REV`` instead: a plain snapshot of REV);
- ``after``: this checkout's HEAD (``git archive``), its extension built in place;
- ``after, MUNIN_NO_JIT=1``: the same tree on the plain-Python reference.

The runs alternate between the trees (the shared machine's load drifts) and the medians are
printed with the differences to ``before``. It also checks that ``munin --help`` loads no
compiled code. Run: python benchmarks/bench_cold_start.py [--repeats 7] [--before REV]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

HELP = "import sys; sys.argv = ['munin', '--help']\ntry:\n    from munin_cli.cli import main; main()\nexcept SystemExit: pass\n"
SIM = ("import sys; sys.argv = ['munin', '--data-dir', sys.argv[1], 'simulate', '--pose', '0,0.01,0', '--currents', "
       "'0.05,-0.05,0.05,-0.05', '--duration', '1']\ntry:\n    from munin_cli.cli import main; main()\nexcept SystemExit as e:\n"
       "    assert not e.code, e.code\n")
WHICH = ("import sys, munin_cli; print(munin_cli.__file__)\nsys.argv = ['munin', '--help']\ntry:\n    from munin_cli.cli import main; main()\n"
         "except SystemExit: pass\nprint('LOADED' if 'munin_cli.fast._kernels' in sys.modules or 'numba' in sys.modules else 'CLEAN')")


def git(*args) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()


def without_compiled_path(dest: Path) -> str:
    """HEAD with the compiled path's files as they were before it (see the module docstring)."""
    commits = git("log", "--format=%H", "--", "munin_cli/fast/_kernels.c").splitlines()
    first = commits[-1]
    files = set()
    for c in commits:
        files.update(f for f in git("show", "--name-only", "--format=", c).splitlines()
                     if f.startswith("munin_cli/") or f == "setup.py")
    snapshot("HEAD", dest, build=False)
    for f in sorted(files):
        old = subprocess.run(["git", "show", f"{first}^:{f}"], cwd=REPO, capture_output=True)
        if old.returncode == 0:
            (dest / f).write_bytes(old.stdout)
        elif (dest / f).exists():
            (dest / f).unlink()
    return f"HEAD less {len(files)} files of {len(commits)} commits"


def snapshot(rev: str, dest: Path, build: bool) -> None:
    dest.mkdir(parents=True)
    data = subprocess.run(["git", "archive", rev], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=data, check=True)
    if build and (dest / "setup.py").exists():
        subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=dest, capture_output=True, check=True)


def timed(tree: Path, code: str, env_extra: dict, *args) -> tuple[float, float]:
    """(wall, CPU = user + system) seconds of one fresh process."""
    env = {**os.environ, "PYTHONPATH": str(tree), **env_extra}
    if "MUNIN_NO_JIT" not in env_extra:
        env.pop("MUNIN_NO_JIT", None)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *args], cwd=tree, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--before", default="", help="a revision to compare with instead of HEAD without the compiled path")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        if args.before:
            snapshot(args.before, td / "before", build=False)
            before_name = git("rev-parse", "--short", args.before)
        else:
            before_name = without_compiled_path(td / "before")
        snapshot("HEAD", td / "after", build=True)
        trees = {"before": (td / "before", {}), "after": (td / "after", {}), "after, MUNIN_NO_JIT=1": (td / "after", {"MUNIN_NO_JIT": "1"})}
        for label, (tree, extra) in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree), **extra}
            out = subprocess.run([sys.executable, "-c", WHICH], cwd=tree, env=env, capture_output=True, text=True, check=True).stdout.split()
            assert out[0].startswith(str(tree)), f"{label}: imported {out[0]}, not the snapshot"
            print(f"{label:24s} {before_name if label == 'before' else git('rev-parse', '--short', 'HEAD')}: munin --help loads compiled code: "
                  f"{'yes' if out[-1] == 'LOADED' else 'no'}")
        for tree, extra in trees.values():  # warm the file cache and the .pyc files
            timed(tree, HELP, extra)
            timed(tree, SIM, extra, str(td / "runs-warm"))
        res = {(label, what): [] for label in trees for what in ("help", "simulate")}
        for k in range(args.repeats):
            for label, (tree, extra) in trees.items():
                res[(label, "help")].append(timed(tree, HELP, extra))
                res[(label, "simulate")].append(timed(tree, SIM, extra, str(td / f"runs-{k}")))
    print(f"cold start of a fresh process, median of {args.repeats} (alternating trees); wall time and CPU time (user + system:"
          " what the process itself costs, less sensitive to the shared machine's load):")
    growth = []
    for what, name in (("help", "munin --help"), ("simulate", "munin simulate --duration 1")):
        bw = statistics.median(v[0] for v in res[("before", what)])
        bc = statistics.median(v[1] for v in res[("before", what)])
        for label in trees:
            mw = statistics.median(v[0] for v in res[(label, what)])
            mc = statistics.median(v[1] for v in res[(label, what)])
            lw = min(v[0] for v in res[(label, what)])
            blw = min(v[0] for v in res[("before", what)])
            if label == "after":
                growth += [lw - blw, mc - bc]
            print(f"  {name:28s} {label:22s} wall median {mw:6.3f} s ({mw - bw:+.3f}), best {lw:6.3f} s ({lw - blw:+.3f})   "
                  f"CPU median {mc:6.3f} s ({mc - bc:+.3f} s vs before)")
    print(f"largest growth after vs before (best wall, median CPU): {max(growth):+.3f} s "
          f"(goal <= +0.3 s: {'met' if max(growth) <= 0.3 else 'MISSED'}; wall medians move by +-0.3 s with the shared machine's load)")


if __name__ == "__main__":
    main()
