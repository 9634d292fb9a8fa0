"""Time of the validation reports (step, mass, spring) and of the campaign report, this
checkout's munin_cli/report against another revision's, in one session.

    .venv/bin/python benchmarks/bench_report.py [--against HEAD] [--protocols step,mass,spring]
                                                [--repeats 3] [--end-to-end] [--campaign DATA_DIR]
                                                [--figures DIR]

The runs are made once (``run_validation`` on the simulator, realistic profile, in a temporary
data dir); then the report is built from them (``munin_cli.report.validation.build``, what
``munin report`` does) by two trees of the report package, alternating (the shared machine's
load drifts), each build in a fresh process:

- ``current``: this checkout's munin_cli/report (work tree);
- ``REF`` (``--against``, default HEAD): munin_cli/report as committed at REF (``git show``),
  put in place of the package; everything else (protocols, analysis, logs) is this checkout's,
  so only the report code differs.

Per protocol: the median and minimum of the build's wall time, and its phases (reading the
runs, analysing, drawing the figures, writing the figures as PNG), from the progress phases
the build reports. ``--end-to-end`` also times ``run_validation`` (plan, runs, analysis,
report) in each tree, unprofiled. ``--campaign DATA_DIR``: the campaign report
(``munin_cli.report.campaign.build``) of the newest complete campaign in DATA_DIR, against
its baseline. ``--figures DIR``: the PNGs of each tree's last build under DIR/<tree>/ (to look
at them side by side).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROTOCOLS = ("step", "mass", "spring")


def git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout


def report_tree(ref: str, dest: Path) -> Path:
    """munin_cli/report as committed at ``ref``, written to ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in git("ls-tree", "--name-only", f"{ref}:munin_cli/report").split():
        if name.endswith(".py"):
            (dest / name).write_text(git("show", f"{ref}:munin_cli/report/{name}"), encoding="utf-8")
    return dest


# ----------------------------------------------------------------------------- worker (one tree, one process)
class _Phases:
    """Stands in for munin_cli.progress.Progress: the times of the build's phases."""

    def __init__(self):
        self.marks: list[tuple[str, float]] = []

    def phase(self, name, **_kw):
        self.marks.append((name, time.perf_counter()))

    def durations(self, end: float) -> dict[str, float]:
        out: dict[str, float] = {}
        for (name, t0), (_, t1) in zip(self.marks, self.marks[1:] + [("", end)]):
            key = ("writing figures" if "writing figure" in name else name.replace("building the report: ", "").split(" ")[0])
            out[key] = out.get(key, 0.0) + (t1 - t0)
        return out


def worker(args) -> None:
    if args.report_src:  # this tree's report package in place of the checkout's
        import munin_cli.report

        munin_cli.report.__path__[:] = [args.report_src]
    from munin_cli.report import validation as rv

    job = json.loads(Path(args.job).read_text())
    out: dict = {"report_file": rv.__file__}
    if job["kind"] == "build":
        ph = _Phases()
        t0 = time.perf_counter()
        rv.build(job["protocol"], job["run_dirs"], job["out"], progress=ph)
        t1 = time.perf_counter()
        out.update(wall_s=t1 - t0, phases=ph.durations(t1))
    elif job["kind"] == "end_to_end":
        from munin_cli.jobs.validation import run_validation
        from munin_cli.model.params import load_device

        params = load_device(REPO / "data" / "devices" / "munin.toml")
        t0 = time.perf_counter()
        r = run_validation(job["protocol"], params, Path(job["out"]) / "data", Path(job["out"]) / "reports", profile="realistic",
                           progress=False)
        out.update(wall_s=time.perf_counter() - t0, report=str(r["report"]))
    elif job["kind"] == "campaign":
        from munin_cli.protocols import campaign as pc
        from munin_cli.report.campaign import build

        data = Path(job["data_dir"])
        found = sorted((d for d in pc.campaigns_dir(data).iterdir() if (d / pc.STATE_FILE).is_file()), key=lambda d: d.name)
        states = [pc.read_state(d) for d in found]
        state = [s for s in states if pc.is_complete(s)][-1]
        baseline = pc.find_baseline(data, "previous", state)
        t0 = time.perf_counter()
        b = build(state, baseline, Path(job["out"]), data_dir=data)
        out.update(wall_s=time.perf_counter() - t0, baseline=b.get("baseline"))
    print("RESULT " + json.dumps(out))


def run_job(tree: str | None, job: dict, tmp: Path) -> dict:
    jf = Path(tempfile.mkstemp(dir=tmp, suffix=".json")[1])
    jf.write_text(json.dumps(job))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--job", str(jf)] + (["--report-src", tree] if tree else [])
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO), env={**os.environ, "PYTHONPATH": str(REPO)})
    if p.returncode:
        sys.exit(f"worker failed ({' '.join(cmd)}):\n{p.stdout}\n{p.stderr}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


# ----------------------------------------------------------------------------- driver
def make_runs(protocols, tmp: Path) -> dict[str, list[str]]:
    from munin_cli.jobs.validation import run_validation
    from munin_cli.model.params import load_device

    params = load_device(REPO / "data" / "devices" / "munin.toml")
    dirs = {}
    for p in protocols:
        r = run_validation(p, params, tmp / p / "data", tmp / p / "reports", profile="realistic", progress=False)
        dirs[p] = [str(d) for d in r["run_dirs"]]
        print(f"  {p}: {len(dirs[p])} runs", flush=True)
    return dirs


def fmt_phases(ph_list: list[dict]) -> str:
    keys = list(ph_list[0])
    return ", ".join(f"{k} {statistics.median(p.get(k, 0.0) for p in ph_list):.2f}" for k in keys)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", default="HEAD", help="revision whose munin_cli/report is compared (default HEAD)")
    ap.add_argument("--protocols", default=",".join(PROTOCOLS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--end-to-end", action="store_true", help="also time run_validation per protocol in each tree")
    ap.add_argument("--campaign", metavar="DATA_DIR", help="also time the campaign report of the newest complete campaign there")
    ap.add_argument("--figures", metavar="DIR", help="copy each tree's PNGs to DIR/<tree>/")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--job", help=argparse.SUPPRESS)
    ap.add_argument("--report-src", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        sys.path.insert(0, str(REPO))
        return worker(args)
    sys.path.insert(0, str(REPO))
    protocols = [p for p in args.protocols.split(",") if p]
    with tempfile.TemporaryDirectory(prefix="bench-report-") as td:
        tmp = Path(td)
        ref_src = str(report_tree(args.against, tmp / "ref_report"))
        trees = {"current": None, args.against: ref_src}
        print(f"report package: current = {REPO / 'munin_cli' / 'report'} (work tree), {args.against} = git show {args.against}")
        print("making the runs (simulator, realistic profile) ...", flush=True)
        dirs = make_runs(protocols, tmp / "runs")
        res: dict = {t: {p: [] for p in protocols} for t in trees}
        e2e: dict = {t: {p: [] for p in protocols} for t in trees}
        camp: dict = {t: [] for t in trees}
        for k in range(args.repeats):
            for name, src in (list(trees.items()) if k % 2 == 0 else list(trees.items())[::-1]):
                for p in protocols:
                    out = tmp / "out" / name / f"{p}-{k}"
                    res[name][p].append(run_job(src, {"kind": "build", "protocol": p, "run_dirs": dirs[p], "out": str(out)}, tmp))
                    if args.figures and k == args.repeats - 1:
                        dest = Path(args.figures) / name.replace("/", "_")
                        dest.mkdir(parents=True, exist_ok=True)
                        for png in out.glob("*.png"):
                            shutil.copy(png, dest / png.name)
                    if args.end_to_end:
                        e2e[name][p].append(run_job(src, {"kind": "end_to_end", "protocol": p, "out": str(tmp / "e2e" / name / f"{p}-{k}")}, tmp))
                if args.campaign:
                    camp[name].append(run_job(src, {"kind": "campaign", "data_dir": args.campaign, "out": str(tmp / "camp" / name / str(k))},
                                              tmp))
        print(f"\nreport build (munin_cli.report.validation.build), {args.repeats} builds per tree, fresh process each; seconds")
        for p in protocols:
            for name in trees:
                w = [r["wall_s"] for r in res[name][p]]
                print(f"  {p:7s} {name:8s} median {statistics.median(w):6.2f}  min {min(w):6.2f}   ({fmt_phases([r['phases'] for r in res[name][p]])})")
            cur, ref = (statistics.median(r["wall_s"] for r in res[t][p]) for t in trees)
            print(f"  {p:7s} ratio {args.against}/current {ref / cur:.2f}x")
        if args.end_to_end:
            print("\nrun_validation end to end (plan, runs, analysis, report), unprofiled; seconds")
            for p in protocols:
                for name in trees:
                    w = [r["wall_s"] for r in e2e[name][p]]
                    print(f"  {p:7s} {name:8s} median {statistics.median(w):6.2f}  min {min(w):6.2f}")
        if args.campaign:
            print("\ncampaign report (munin_cli.report.campaign.build); seconds")
            for name in trees:
                w = [r["wall_s"] for r in camp[name]]
                print(f"  {name:8s} median {statistics.median(w):6.2f}  min {min(w):6.2f}  (baseline {camp[name][0].get('baseline')})")


if __name__ == "__main__":
    main()
