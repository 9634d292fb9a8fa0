"""Log durability (issue 12; docs/logs.md "Crash safety"): a run killed with SIGKILL at a random
moment loses at most 100 ms of device time, on the lockstep simulator (parts inline), with the
writer's background threads and the loop paced in real time (as on hardware), and on the UDP hardware path (the emulator on
loopback); every sample carries the host's clock ``host_unix_s``; parts and run.toml are
fsynced at close; ``n_samples`` counts what is on disk.

How the lost device time is measured: on the simulator the child's controller writes the
device time of every tick it reaches into a shared memory-mapped file (it survives the kill);
lost = that time minus the last logged ``t_s``. On the hardware path the host loop runs in real
time, so lost = the wall time of the kill minus the last logged ``host_unix_s``."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from munin_cli import logs

REPO = Path(__file__).resolve().parents[1]
LIMIT_S = 0.100
# a power cut loses the rows not in a part: the part being filled and at most the writer's
# three buffers in flight (docs/logs.md): 4 parts of 1000 rows at 1 kHz
POWER_CUT_LIMIT_S = (logs.RunWriter._MAX_BUFFERS + 1) * logs.PART_ROWS * 1e-3

_SIM_CHILD = r"""
import sys
import numpy as np
from munin_cli.device.sim_device import open_sim_device
from munin_cli.model.params import load_device
from munin_cli.session import ConstantCurrents, run_session, start_run
from munin_cli.sim.environment import Environment, HandImpedance

runs, device_file, reached_file, background = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "1"
reached = np.memmap(reached_file, dtype=np.float64, mode="r+", shape=(1,))


class Tracking(ConstantCurrents):
    def step(self, sample):
        reached[0] = sample.t_s  # the device time this process has reached (survives SIGKILL)
        return self.currents_A


params = load_device(device_file)
env = Environment(hands=[HandImpedance((0.5, 100.0, 100.0), (1e-4, 0.05, 0.05), lambda t: (0.0, 0.0, 0.0))])
dev = open_sim_device(params, "ideal", p0=(0.0, 0.02, -0.01), environment=env)
ctl = Tracking([0.0, 0.0, 0.0, 0.0])
writer = start_run(runs, "killtest", dev, ctl, seed=0, background=background)
print("started", writer.run_dir, flush=True)
pacer = None
if background:  # the hardware's writer threads, with the loop paced in real time as on hardware
    from munin_cli.device.realtime import FixedRate

    pacer = FixedRate(dev.sample_time_s)
run_session(dev, ctl, duration_s=600.0, writer=writer, pacer=pacer)
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _kill_sim_run(tmp_path: Path, device_file: Path, background: bool, delay_s: float, i: int) -> dict:
    runs = tmp_path / f"runs{i}"
    reached_file = tmp_path / f"reached{i}.f8"
    np.zeros(1).tofile(reached_file)
    proc = subprocess.Popen([sys.executable, "-c", _SIM_CHILD, str(runs), str(device_file), str(reached_file), "1" if background else "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        line = proc.stdout.readline()
        assert line.startswith("started"), proc.stderr.read() if proc.poll() is not None else line
        run_dir = Path(line.split(maxsplit=1)[1].strip())
        reached = np.memmap(reached_file, dtype=np.float64, mode="r", shape=(1,))
        t0 = time.monotonic()
        while reached[0] < 0.3 and time.monotonic() - t0 < 60:  # the loop is running
            time.sleep(0.01)
        time.sleep(delay_s)
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    t_reached = float(np.fromfile(reached_file, dtype=np.float64)[0])
    # what a power cut at that moment would have lost: the rows not yet in a part (a part is
    # renamed into place only after its fsync; the journal is not fsynced)
    in_parts = sum(pq.read_metadata(f).num_rows for f in logs.part_files(run_dir))
    left = logs.temp_files(run_dir)  # a part's write the kill cut short, if it landed in one
    r = logs.load_run(run_dir, warn_problems=False)
    assert logs.temp_files(run_dir) == [] and len(r.leftovers) == len(left)  # the writer is gone: removed
    t = r.samples["t_s"].to_numpy()
    assert not r.damaged, r.problems
    assert r.meta["end_reason"] == "running" and r.state == "unfinished"
    assert t[0] == 0.0
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=0, atol=1e-9)  # no gap, no repeat, in order
    h = r.samples["host_unix_s"].to_numpy()
    assert (np.diff(h) >= 0).all() and abs(h[-1] - time.time()) < 120  # the host clock, monotonic here
    [entry] = logs.list_runs(runs)
    assert entry["end_reason"] == "unfinished" and entry["n_samples"] == len(t)
    return {"lost_s": t_reached - t[-1], "reached_s": t_reached, "rows": len(t), "journal_rows": r.journal_rows,
            "power_cut_s": t_reached - (in_parts - 1) * 1e-3, "temp_files": len(left)}


@pytest.mark.parametrize("background", [False, True], ids=["inline", "background"])
def test_sigkill_at_random_points_loses_at_most_100ms_of_device_time(tmp_path, device_file, background):
    rng = random.Random(12 + background)
    figures = []
    for i in range(4 if not background else 3):
        figures.append(_kill_sim_run(tmp_path, device_file, background, rng.uniform(0.0, 0.6), i))
    lost = [f["lost_s"] for f in figures]
    print("\nDURABILITY " + json.dumps({"backend": f"sim ({'background' if background else 'inline'} writer)", "lost_device_s": lost,
                                        "reached_s": [f["reached_s"] for f in figures], "journal_rows": [f["journal_rows"] for f in figures],
                                        "power_cut_s": [f["power_cut_s"] for f in figures], "temp_files": [f["temp_files"] for f in figures]}))
    assert max(lost) <= LIMIT_S, figures
    assert min(lost) >= 0.0
    # parts are fsynced as they are written: behind by the part being filled and those in flight
    assert max(f["power_cut_s"] for f in figures) <= POWER_CUT_LIMIT_S, figures


def test_udp_hardware_run_killed_loses_at_most_100ms(tmp_path):
    """``munin hold`` against the emulator, SIGKILLed at a random moment: the host's clock of
    the last logged sample is at most 100 ms before the kill."""
    from munin_cli.device.emulator import DeviceEmulator
    from munin_cli.model.params import load_device
    from test_udp_emulator import DEVICE_FILE, _home_record, relaxed_device_file

    params = load_device(DEVICE_FILE)
    rng = random.Random(5)
    lost = []
    for i in range(2):
        data = tmp_path / f"d{i}"
        emu = DeviceEmulator(params, seed=11, watchdog_s=0.2).start()
        try:
            _home_record(data, emu)
            relaxed_device_file(data, 0.2)
            proc = subprocess.Popen([sys.executable, "-m", "munin_cli", "--data-dir", str(data), "hold", "--device", emu.url,
                                     "--duration", "60", "--yes"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                    env=_env())
            try:
                t0 = time.monotonic()
                run_dir = None
                while time.monotonic() - t0 < 60:
                    found = list((data / "runs").glob("*/run.toml")) if (data / "runs").exists() else []
                    if found and logs.count_samples(found[0].parent) > 500:
                        run_dir = found[0].parent
                        break
                    assert proc.poll() is None, proc.stderr.read()
                    time.sleep(0.02)
                assert run_dir is not None
                time.sleep(rng.uniform(0.0, 1.0))
                assert proc.poll() is None, proc.stderr.read()
                t_kill = time.time()
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=30)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        finally:
            emu.stop()
        r = logs.load_run(run_dir, warn_problems=False)
        assert not r.damaged, r.problems
        h = r.samples["host_unix_s"].to_numpy()
        lost.append(t_kill - h[-1])
    print("\nDURABILITY " + json.dumps({"backend": "udp (munin hold against the emulator)", "lost_wall_s": lost}))
    assert max(lost) <= LIMIT_S, lost


def test_each_part_is_fsynced_before_its_rename_and_run_toml_at_close(tmp_path, monkeypatch):
    """Every part is fsynced under its temporary name before it is renamed to its final name
    (on the writer's thread, as it is written: a power cut during the run leaves each part
    complete or absent, never torn), the folders of the renames are fsynced, run.toml at close;
    n_samples is what the parts hold; no journal or temporary file is left."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def spy_fsync(fd):
        events.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}")).name))
        return real_fsync(fd)

    def spy_replace(a, b):
        events.append(("replace", Path(a).name, Path(b).name))
        return real_replace(a, b)

    monkeypatch.setattr(os, "fsync", spy_fsync)
    monkeypatch.setattr(os, "replace", spy_replace)
    _, run_dir = logs.new_run_dir(tmp_path, "test", "sync")
    cols = [("t_s", "f8"), ("counts1", "i8")]
    w = logs.RunWriter(run_dir, cols, {}, part_rows=100, journal_rows=10)
    for k in range(250):
        w.append((k * 1e-3, k))
    w.wait_written()
    # parts 0 and 1 are durable while the run goes, not only at close
    assert [e[2] for e in events if e[0] == "replace" and e[2].startswith("part-")] == ["part-000000.parquet", "part-000001.parquet"]
    w.close("completed")
    for i in range(3):
        [rep] = [j for j, e in enumerate(events) if e[0] == "replace" and e[2] == f"part-{i:06d}.parquet"]
        tmp = events[rep][1]
        assert tmp.startswith(f".part-{i:06d}.parquet.") and tmp.endswith(".tmp")
        assert ("fsync", tmp) in events[:rep], events  # the data is on disk before the name is
        assert ("fsync", "samples") in events[rep:], events  # and the rename after it
    rep = max(j for j, e in enumerate(events) if e[0] == "replace" and e[2] == "run.toml")  # the one at close
    assert ("fsync", events[rep][1]) in events[:rep] and ("fsync", run_dir.name) in events[rep:]
    meta = logs.read_meta(run_dir)
    assert meta["n_samples"] == 250 == logs.count_samples(run_dir)
    assert not logs.journal_files(run_dir)
    assert not [f for f in run_dir.rglob(".*")]


def test_host_clock_column_is_documented_and_first_after_t_s():
    from munin_cli.session import BASE_COLUMNS

    assert BASE_COLUMNS[:2] == (("t_s", "f8"), ("host_unix_s", "f8"))
    doc = (REPO / "docs" / "logs.md").read_text(encoding="utf-8")
    assert "`host_unix_s`" in doc


def test_journal_of_a_killed_part_is_read_and_a_torn_row_dropped(tmp_path):
    _, run_dir = logs.new_run_dir(tmp_path, "test", "torn")
    cols = [("t_s", "f8"), ("counts1", "i8"), ("saturated", "bool")]
    w = logs.RunWriter(run_dir, cols, {}, part_rows=100, journal_rows=7)
    for k in range(130):
        w.append((k * 1e-3, k - 5, k % 2 == 0))
    w.wait_written()
    # not closed: like a kill. Part 0 on disk, rows 100..127 journaled (every 7 rows)
    j = logs.journal_files(run_dir)
    assert [f.name for f in j] == ["_journal-000001.rows"]
    with open(j[0], "ab") as fh:
        fh.write(b"\x01\x02\x03")  # a row cut short by the kill
    meta, df = logs.read_run(run_dir)
    assert df["counts1"].tolist() == [k - 5 for k in range(128)]
    assert df["saturated"].dtype == bool and df["counts1"].dtype == np.int64
    assert logs.count_samples(run_dir) == 128


@pytest.mark.parametrize("stub", [b"", b"MUNIN", b"MUNINJL1\x40\x00\x00\x00{\"col"])
def test_a_journal_killed_before_its_header_is_not_damage(tmp_path, stub):
    """A SIGKILL between creating a part's journal and writing its header (seen once in the
    random-kill test on a loaded machine) leaves an empty or cut-short header: no rows were in
    it, so the run reads as the rows before it and is not ``damaged``; a foreign file at a
    journal's name still is."""
    _, run_dir = logs.new_run_dir(tmp_path, "test", "stub")
    cols = [("t_s", "f8"), ("counts1", "i8")]
    w = logs.RunWriter(run_dir, cols, {}, part_rows=100, journal_rows=7)
    for k in range(100):
        w.append((k * 1e-3, k))
    w.wait_written()  # part 0 on disk; not closed (a kill)
    (run_dir / "samples" / logs.journal_name(1)).write_bytes(stub)
    r = logs.load_run(run_dir)
    assert r.samples["counts1"].tolist() == list(range(100)) and not r.damaged and not r.problems, r.problems
    assert any(logs.journal_name(1) in line for line in r.leftovers)
    (run_dir / "samples" / logs.journal_name(1)).write_bytes(b"NOTAJOURNAL-" + bytes(40))
    r = logs.load_run(run_dir)
    assert r.damaged and any("bad magic" in p for p in r.problems)


def test_a_journal_has_its_header_before_it_has_its_name(tmp_path, monkeypatch):
    """A journal is begun under a temporary name and renamed once its header is in: a kill at
    any moment leaves either a temporary file (ignored, removed once the writer is gone) or a
    journal with its header, never an empty journal under the journal's name (a random SIGKILL
    landed between the two once and left one)."""
    renames = []
    real_rename = os.rename

    def spy(a, b):
        if Path(b).name.startswith("_journal-"):
            renames.append((Path(a).name, Path(b).name, Path(a).read_bytes()))
        return real_rename(a, b)

    monkeypatch.setattr(os, "rename", spy)
    _, run_dir = logs.new_run_dir(tmp_path, "test", "jhead")
    cols = [("t_s", "f8"), ("x", "f8")]
    w = logs.RunWriter(run_dir, cols, {"protocol": "test"}, part_rows=100, journal_rows=10, background=False)
    for k in range(35):
        w.append((k * 1e-3, float(k)))
    assert renames, "no journal was begun"
    for tmp, final, data in renames:
        assert tmp.startswith(".") and tmp.endswith(".tmp") and final == logs.journal_name(0)
        assert data == logs.journal_header([c for c, _ in cols], [k for _, k in cols], 0)
    assert logs.temp_files(run_dir) == []
    w.close("completed")
