"""A campaign on a real Dask cluster (a scheduler and a worker started as separate processes on
loopback) gives the same numbers as the local process pool."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

pytest.importorskip("distributed", reason="the cluster extra (pip install -e '.[cluster]') is part of the test install")

REPO = Path(__file__).resolve().parents[1]


def _dask_exe() -> list[str]:
    exe = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    return [exe] if exe else [sys.executable, "-m", "distributed.cli.dask_scheduler"]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    sched = subprocess.Popen([*_dask_exe(), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                              "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    worker = None
    try:
        t0 = time.monotonic()
        while not sched_file.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        assert sched_file.exists(), "the Dask scheduler did not start"
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen([*_dask_exe(), "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                   "--local-directory", str(d / "worker")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  cwd=str(d), env=env)
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


def _campaign_file(tmp: Path) -> Path:
    from test_campaign import short_campaign

    c = short_campaign(tmp)
    text = c.read_text()
    text = text.replace('seed = 0\n', 'seed = 3\n', 1)  # short_campaign runs 2 repeats
    c.write_text(text)
    return c


def _run(run_cli, data: Path, cfile: Path, *executor):
    r = run_cli("--data-dir", data, "--reports-dir", data / "reports", "campaign", cfile, *executor, "--json")
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_campaign_on_a_dask_cluster_equals_the_local_pool(cluster, run_cli, tmp_path):
    cfile = _campaign_file(tmp_path)
    local = _run(run_cli, tmp_path / "local", cfile, "--workers", "2")
    remote = _run(run_cli, tmp_path / "dask", cfile, "--scheduler", cluster)
    assert local["complete"] and remote["complete"] and local["repeats"] == remote["repeats"] == 2
    for kind, name in (("step", "steps_runs"), ("spring", "static_force"), ("spring", "static_force_runs"), ("mass", "desired_mass"),
                       ("mass", "desired_mass_runs")):
        (a,) = (tmp_path / "local" / "reports").glob(f"*-{kind}-*/{name}.csv")
        (b,) = (tmp_path / "dask" / "reports").glob(f"*-{kind}-*/{name}.csv")
        ta, tb = pd.read_csv(a), pd.read_csv(b)
        cols = [c for c in ta.columns if c != "run_id"]
        assert len(ta) > 0
        pd.testing.assert_frame_equal(ta[cols], tb[cols], check_exact=True)
    # the runs went to the cluster: the scheduler saw the engine's worker function
    from distributed import Client

    with Client(cluster, timeout=30) as c:
        prefixes = c.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert "run_in_memory" in prefixes, prefixes


def test_a_zwidth_map_on_the_cluster_equals_the_local_pool(cluster, run_cli, tmp_path):
    """With two seeds per point (both runs of a point in the step's one batch): the same runs,
    verdicts and bisection on the cluster as on the local pool."""
    outs = []
    for d, ex in (("local", ("--workers", "2")), ("dask", ("--scheduler", cluster))):
        r = run_cli("--data-dir", tmp_path / d, "--reports-dir", tmp_path / d / "reports", "explore-limits", "--md", "0.2,6",
                    "--rays", "5", "--steps", "3", "--seeds", "2", *ex, "--json")
        assert r.exit_code == 0, r.stderr
        outs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    a, b = (pd.read_csv(Path(o["report"]) / "points.csv").drop(columns=["wall_s"]) for o in outs)  # wall time differs
    assert len(a) == 2 * 5 * 3 and (a.n_runs == 2).all() and outs[0]["runs"] == outs[1]["runs"] == 2 * 5 * 3 * 2
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    for name in ("boundary.csv", "thesis_box.csv"):
        pd.testing.assert_frame_equal(*(pd.read_csv(Path(o["report"]) / name) for o in outs), check_exact=True)
