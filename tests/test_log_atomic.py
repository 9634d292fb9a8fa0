"""Log parts are written atomically (munin_cli/logs.py, docs/logs.md "Crash safety"): a part
appears under its final name ``part-NNNNNN.parquet`` only complete. Checked while a part is
being written, after a write that fails half-way, and after a real SIGKILL in the middle of a
part's write."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from munin_cli import logs

REPO_ROOT = Path(__file__).resolve().parents[1]
COLS = [("t_s", "f8"), ("counts1", "i8"), ("saturated", "bool"), ("x_m", "f8")]


def _row(k: int) -> tuple:
    return (k * 1e-3, k, k % 2 == 0, 0.5 * k)


def _assert_every_part_complete(run_dir: Path) -> int:
    """Every ``part-*.parquet`` reads in full (footer and data); returns the rows."""
    n = 0
    for f in sorted((run_dir / "samples").glob("part-*.parquet")):
        n += pq.read_table(f).num_rows  # raises on a torn file
    assert len(pd.read_parquet(run_dir / "samples")) == n
    return n


def _is_part_tmp(path) -> bool:
    """A part's temporary file: the writer encodes a part in memory, then writes its bytes into
    a file it opened itself (``logs.open_exclusive``: created exclusively, never through a
    link) under a hidden name, and renames it."""
    return Path(path).name.startswith(".part-")


def test_no_final_name_exists_while_a_part_is_written(tmp_path, monkeypatch):
    """While part i is written, no ``part-<i>.parquet`` exists yet and the file being written
    is not one the readers pick up (``part-*.parquet``); right after, it is there and complete."""
    _, run_dir = logs.new_run_dir(tmp_path, "test", "atomic")
    w = logs.RunWriter(run_dir, COLS, {}, part_rows=10, part_wall_s=1e9)
    real = logs.open_exclusive
    seen = []

    def observing(path):
        if _is_part_tmp(path):
            seen.append((Path(path).name, sorted(f.name for f in (run_dir / "samples").glob("part-*.parquet"))))
        return real(path)

    monkeypatch.setattr(logs, "open_exclusive", observing)
    for k in range(30):
        w.append(_row(k))
    w.close("completed")
    assert len(seen) == 3
    for i, (sink, finals) in enumerate(seen):
        assert not Path(sink).match("part-*.parquet"), sink  # readers never see the file being written
        assert f"part-{i:06d}.parquet" not in finals  # nothing under the final name yet
        assert finals == [f"part-{j:06d}.parquet" for j in range(i)]  # the earlier parts, complete
    assert _assert_every_part_complete(run_dir) == 30


class _HalfThenFail:
    """A file that takes half of what it is given, then fails like a full disk."""

    def __init__(self, fh):
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()
        return False

    def write(self, data):
        data = bytes(data)
        self.fh.write(data[: len(data) // 2])
        self.fh.flush()
        raise OSError(28, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.fh, name)


@pytest.mark.parametrize("background", [False, True])
def test_a_write_that_fails_half_way_leaves_no_torn_part(tmp_path, monkeypatch, background):
    """The second part's write puts half of its bytes in the file and then fails (disk full):
    the error reaches the caller, and every ``part-*.parquet`` is still complete: the first
    part's 10 rows, nothing of the second."""
    _, run_dir = logs.new_run_dir(tmp_path, "test", "torn")
    w = logs.RunWriter(run_dir, COLS, {}, part_rows=10, part_wall_s=1e9, background=background)
    real = logs.open_exclusive
    calls = []

    def half_then_fail(path):
        if not _is_part_tmp(path):
            return real(path)
        calls.append(Path(path).name)
        return real(path) if len(calls) == 1 else _HalfThenFail(real(path))

    monkeypatch.setattr(logs, "open_exclusive", half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        for k in range(20):
            w.append(_row(k))
        w.close("completed")
    w.close("error")
    assert len(calls) == 2
    assert _assert_every_part_complete(run_dir) == 10
    assert [f.name for f in logs.part_files(run_dir)] == ["part-000000.parquet"]
    # the failed part's rows stay in its journal, which the readers read in its place
    assert [f.name for f in logs.journal_files(run_dir)] == ["_journal-000001.rows"]
    meta, df = logs.read_run(run_dir)
    assert df["counts1"].tolist() == list(range(20))
    assert meta["n_samples"] == 20


# The child writes parts of 100 rows; the third part's write stops half-way (half of the real
# Parquet bytes in the file, flushed to the OS) and tells the parent, which SIGKILLs it there.
_CHILD = r"""
import os, sys, time
import pyarrow as pa, pyarrow.parquet as pq
from munin_cli import logs

run_dir = sys.argv[1]
w = logs.RunWriter(run_dir, [("t_s", "f8"), ("counts1", "i8"), ("saturated", "bool"), ("x_m", "f8")], {}, part_rows=100, part_wall_s=1e9)
real = logs.open_exclusive
n = [0]


class Stalls:
    def __init__(self, fh):
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def write(self, data):
        data = bytes(data)
        self.fh.write(data[: len(data) // 2])
        self.fh.flush()
        os.fsync(self.fh.fileno())
        print("half-written", os.path.basename(self.fh.name), flush=True)
        time.sleep(60)


def stalls_in_the_third(path):
    if not os.path.basename(str(path)).startswith(".part-"):
        return real(path)
    n[0] += 1
    return real(path) if n[0] < 3 else Stalls(real(path))


logs.open_exclusive = stalls_in_the_third
for k in range(300):  # part 2 (rows 200..299) is handed over at the 300th row, and stalls
    w.append((k * 1e-3, k, k % 2 == 0, 0.5 * k))
time.sleep(60)
"""


def test_sigkill_in_the_middle_of_a_part_write_leaves_only_complete_parts(tmp_path):
    _, run_dir = logs.new_run_dir(tmp_path, "test", "kill")
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(run_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()  # blocks until the third write is half done
        assert line.startswith("half-written"), (line, proc.stderr.read() if proc.poll() is not None else "")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    written = line.split()[1]
    assert (run_dir / "samples" / written).stat().st_size > 0  # the kill landed in the write
    assert _assert_every_part_complete(run_dir) == 200
    assert [f.name for f in logs.part_files(run_dir)] == ["part-000000.parquet", "part-000001.parquet"]
    # the third part's rows were all journaled (journal_rows 50, and the last 50 at the
    # hand-over) before its write began
    assert [f.name for f in logs.journal_files(run_dir)] == ["_journal-000002.rows"]
    meta, df = logs.read_run(run_dir)
    assert meta["end_reason"] == "running"
    assert df["counts1"].tolist() == list(range(300))
    # the kill left the third part's temporary file: the reader above ignored it and, its
    # writer being gone, removed it
    assert not (run_dir / "samples" / written).exists()
    assert logs.temp_files(run_dir) == []
