"""Run folders (munin_cli/logs.py): run.toml provenance, Parquet parts, readers."""

from __future__ import annotations

import math
import os
import tomllib

import numpy as np
import pandas as pd
import pytest

from munin_cli import logs
from munin_cli.errors import InputError

COLS = [("t_s", "f8"), ("counts1", "i8"), ("saturated", "bool"), ("x_m", "f8")]


def test_toml_roundtrip():
    data = {
        "run_id": "20261214T021500Z-simulate-ab12",
        "seed": 7,
        "ratio": 1e-05,
        "big": 1e20,
        "neg": -0.5,
        "flag": True,
        "nan": math.nan,
        "inf": -math.inf,
        "text": 'line 1\nline "2"\t\\ \x01 \x7f é',
        "command_line": ["munin", "simulate", "--pose", "0,0.01,-0.02"],
        "matrix": [[1.0, 2.0], [3.0, 4.0]],
        "skipped": None,
        "device": {"name": "munin", "sha256": "ab" * 32, "sub table": {"k": 1}},
        "observer_gains": {"L": [1.5, 2.5]},
    }
    back = tomllib.loads(logs.dumps_toml(data))
    assert math.isnan(back.pop("nan"))
    expected = {k: v for k, v in data.items() if k not in ("nan", "skipped")}
    assert back == expected


def test_run_id_and_folder(tmp_path):
    run_id, run_dir = logs.new_run_dir(tmp_path, "simulate", "ab12")
    assert run_dir == tmp_path / run_id and (run_dir / "samples").is_dir()
    stamp, proto, tag = run_id.split("-")
    assert len(stamp) == 16 and stamp.endswith("Z") and stamp[8] == "T"
    assert (proto, tag) == ("simulate", "ab12")
    when = logs.utc_now()
    a = logs.new_run_dir(tmp_path, "step", "x", when)[0]
    b = logs.new_run_dir(tmp_path, "step", "x", when)[0]
    assert b == a + "-2"
    assert len(logs.make_run_id("simulate", None, when).split("-")[2]) == 4
    with pytest.raises(InputError, match="^tag: "):
        logs.make_run_id("simulate", "a/b", when)


def _writer(tmp_path, **kw):
    _, run_dir = logs.new_run_dir(tmp_path, "test", "t")
    return logs.RunWriter(run_dir, COLS, {"protocol": "test", "seed": 1}, **kw)


def test_parts_are_written_while_running_and_read_back(tmp_path):
    w = _writer(tmp_path, part_rows=100, part_wall_s=1e9)
    meta = logs.read_meta(w.run_dir)
    assert meta["end_reason"] == "running" and meta["columns"] == [c for c, _ in COLS]
    for k in range(250):
        w.append((k * 1e-3, k - 100, k % 3 == 0, math.sin(k)))
    w.wait_written()  # the parts are written on the writer's thread
    # two full parts on disk, 50 rows buffered and journaled (journal_rows 50)
    assert [f.name for f in logs.part_files(w.run_dir)] == ["part-000000.parquet", "part-000001.parquet"]
    assert [f.name for f in logs.journal_files(w.run_dir)] == ["_journal-000002.rows"]
    assert len(pd.read_parquet(w.run_dir / "samples")) == 200  # pyarrow ignores the journal
    assert logs.count_samples(w.run_dir) == 250
    assert logs.read_run(w.run_dir)[1]["counts1"].tolist() == list(range(-100, 150))
    w.close("completed", exit_code=0)
    w.close("again")  # second close does nothing
    meta, df = logs.read_run(w.run_dir)
    assert meta["end_reason"] == "completed" and meta["n_samples"] == 250 and meta["n_parts"] == 3
    assert meta["exit_code"] == 0 and "end_utc" in meta
    assert list(df.columns) == [c for c, _ in COLS]
    assert df["counts1"].dtype == np.int64 and df["saturated"].dtype == bool and df["t_s"].dtype == np.float64
    np.testing.assert_array_equal(df["counts1"].to_numpy(), np.arange(250) - 100)
    np.testing.assert_array_equal(df["saturated"].to_numpy(), np.arange(250) % 3 == 0)
    np.testing.assert_array_equal(df["x_m"].to_numpy(), np.sin(np.arange(250)))
    pd.testing.assert_frame_equal(pd.read_parquet(w.run_dir / "samples"), df)
    # no hidden temporary file left behind
    assert not [f for f in (w.run_dir / "samples").iterdir() if f.name.startswith(".")]
    assert not [f for f in w.run_dir.iterdir() if f.name.startswith(".")]


def test_background_writer_gives_the_same_parts(tmp_path):
    rng = np.random.default_rng(2)
    rows = [(k * 1e-3, int(rng.integers(-1000, 1000)), bool(rng.integers(2)), float(rng.normal())) for k in range(2345)]
    out = []
    for background in (False, True):
        _, run_dir = logs.new_run_dir(tmp_path, "test", f"bg{int(background)}")
        w = logs.RunWriter(run_dir, COLS, {}, part_rows=100, part_wall_s=1e9, background=background)
        for r in rows:
            w.append(r)
        w.close("completed")
        meta, df = logs.read_run(run_dir)
        assert meta["n_samples"] == 2345 and meta["n_parts"] == 24
        assert [f.name for f in logs.part_files(run_dir)] == [f"part-{i:06d}.parquet" for i in range(24)]
        out.append(df)
    pd.testing.assert_frame_equal(out[0], out[1], check_exact=True)
    assert out[1]["counts1"].tolist() == [r[1] for r in rows]


def test_background_write_error_is_raised(tmp_path):
    """A failed background write is raised exactly once, by whichever comes first after it
    failed: the append that hands over the next part (here the 10th, which hands over this
    very part and checks the worker right after) or close (which waits for every write).
    Either is right, depending on how fast the worker fails; run.toml is still rewritten."""
    import shutil

    _, run_dir = logs.new_run_dir(tmp_path, "test", "err")
    w = logs.RunWriter(run_dir, COLS, {}, part_rows=10, background=True)
    shutil.rmtree(run_dir / "samples")
    raised = []
    try:
        for k in range(10):
            w.append((k * 1e-3, k, False, 0.0))
    except OSError as exc:
        raised.append(("append", k, exc))
    try:
        w.close("completed")
    except OSError as exc:
        raised.append(("close", None, exc))
    assert len(raised) == 1, raised
    assert raised[0][0] == "close" or raised[0][1] == 9
    assert logs.read_meta(run_dir)["end_reason"] == "completed"  # run.toml is still rewritten


def _gated_writer(tmp_path, tag):
    """A background writer of 10-row parts whose FIRST part write waits for ``gate`` and then
    fails; later parts are written normally."""
    import threading

    _, run_dir = logs.new_run_dir(tmp_path, "test", tag)
    w = logs.RunWriter(run_dir, COLS, {}, part_rows=10, part_wall_s=1e9, background=True)
    gate = threading.Event()
    real = w._write_part
    calls = []

    def first_fails(buf, k, index, *rest):
        calls.append(index)
        if index == 0:
            assert gate.wait(30.0)
            raise OSError(28, "No space left on device")
        return real(buf, k, index, *rest)

    w._write_part = first_fails  # what flush hands to the worker
    return w, gate, calls


def test_background_write_error_comes_from_close_while_the_write_runs(tmp_path):
    """The write is still running when the loop stops: the appends do not raise (they never
    wait for the worker), close waits for it and raises."""
    w, gate, _ = _gated_writer(tmp_path, "errclose")
    for k in range(15):
        w.append((k * 1e-3, k, False, 0.0))  # the 10th hands part 0 over; its write is held
    gate.set()
    with pytest.raises(OSError, match="No space left"):
        w.close("completed")
    meta = logs.read_meta(w.run_dir)
    assert meta["end_reason"] == "completed" and meta["n_parts"] == 2
    # part 0's rows stay in its journal, read in its place; n_samples counts them
    assert [f.name for f in logs.journal_files(w.run_dir)] == ["_journal-000000.rows"]
    assert logs.read_run(w.run_dir)[1]["counts1"].tolist() == list(range(15))
    assert meta["n_samples"] == 15


def test_background_write_error_comes_from_the_next_check_after_it_failed(tmp_path):
    """Once the write has failed, the next call that checks the worker raises it: the append
    that hands over the next part (appends in between only buffer), once; close then does
    not raise it again."""
    from concurrent.futures import wait

    w, gate, calls = _gated_writer(tmp_path, "errappend")
    for k in range(10):
        w.append((k * 1e-3, k, False, 0.0))
    gate.set()
    wait([f for f, _, _ in w._pending])  # part 0's write has failed
    for k in range(10, 19):
        w.append((k * 1e-3, k, False, 0.0))  # buffering only: no check
    with pytest.raises(OSError, match="No space left"):
        w.append((19e-3, 19, False, 0.0))  # hands part 1 over, then checks
    w.close("error")  # raised once: not again
    assert calls == [0, 1]
    assert logs.read_meta(w.run_dir)["end_reason"] == "error"
    assert logs.read_run(w.run_dir)[1]["counts1"].tolist() == list(range(20))  # part 0 from its journal


def test_background_write_error_comes_from_flush(tmp_path):
    """flush checks the worker too, even with nothing buffered."""
    from concurrent.futures import wait

    w, gate, _ = _gated_writer(tmp_path, "errflush")
    for k in range(10):
        w.append((k * 1e-3, k, False, 0.0))
    gate.set()
    wait([f for f, _, _ in w._pending])
    with pytest.raises(OSError, match="No space left"):
        w.flush()
    w.close("error")


def test_rows_appended_after_a_write_error_land_in_their_own_part(tmp_path):
    """A caller may go on logging after a write error (a transient disk-full): the rows
    appended after it must go to the next part and must not overwrite a part still queued
    for the worker. Part 0's write fails (raised by the 10th or the 20th append, whichever
    checks the worker first after the failure); part 1's write is held until rows 20-29 are
    buffered."""
    import threading
    from concurrent.futures import wait

    _, run_dir = logs.new_run_dir(tmp_path, "test", "afterr")
    w = logs.RunWriter(run_dir, COLS, {}, part_rows=10, part_wall_s=1e9, background=True)
    hold = threading.Event()
    real = w._write_part

    def write(buf, k, index, *rest):
        if index == 0:
            raise OSError(28, "No space left on device")
        if index == 1:
            assert hold.wait(30.0)
        return real(buf, k, index, *rest)

    w._write_part = write
    raised = 0
    for k in range(30):
        try:
            w.append((k * 1e-3, k, False, 0.0))
        except OSError:
            raised += 1
        if k == 9:
            wait([f for f, _, _ in w._pending])  # part 0 has failed before the next check
    hold.set()
    w.close("completed")
    assert raised == 1
    import pyarrow.parquet as pq

    parts = {f.name: pq.read_table(f).column("counts1").to_pylist() for f in logs.part_files(run_dir)}
    assert parts == {"part-000001.parquet": list(range(10, 20)), "part-000002.parquet": list(range(20, 30))}


def test_wall_time_flush(tmp_path):
    w = _writer(tmp_path, part_rows=10_000, part_wall_s=0.0, journal_rows=64)
    for k in range(130):
        w.append((k * 1e-3, k, False, 0.0))
    # the wall-time check runs at the journal writes, every 64 rows here: parts of 64 rows
    assert logs.count_samples(w.run_dir) == 128
    w.close("completed")
    assert logs.read_run(w.run_dir)[0]["n_samples"] == 130


def test_hidden_temp_parts_are_ignored(tmp_path):
    w = _writer(tmp_path, part_rows=10)
    for k in range(10):
        w.append((k * 1e-3, k, False, 0.0))
    w.wait_written()
    (w.run_dir / "samples" / ".part-000001.parquet.tmp").write_bytes(b"half a parquet file")
    df = pd.read_parquet(w.run_dir / "samples")
    assert len(df) == 10
    assert len(logs.read_run(w.run_dir)[1]) == 10


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _plant_temp(run_dir, name: str, pid: int):
    f = run_dir / "samples" / f".{name}.{pid}-0badc0de.tmp"
    f.write_bytes(b"PAR1 half a part, cut short by SIGKILL")
    return f


def test_a_temporary_part_left_by_a_killed_writer_is_ignored_and_removed(tmp_path, capsys):
    """A kill in the middle of a part's write leaves its hidden temporary file: the next reader
    ignores it (its rows are in the journal), removes it because its writer is gone, and says
    so naming it; the run is unfinished, not damaged."""
    w = _writer(tmp_path, part_rows=10, journal_rows=5)
    for k in range(15):
        w.append((k * 1e-3, k, False, 0.0))
    w.wait_written()  # not closed: like a kill. Part 0 on disk, rows 10..14 journaled
    f = _plant_temp(w.run_dir, "part-000001.parquet", _dead_pid())
    r = logs.load_run(w.run_dir)
    assert r.samples["counts1"].tolist() == list(range(15))
    assert r.state == "unfinished" and not r.problems
    assert not f.exists()
    assert len(r.leftovers) == 1 and str(f) in r.leftovers[0] and "removed" in r.leftovers[0]
    err = capsys.readouterr().err
    assert err.count("munin: warning:") == 1 and str(f) in err
    # list_runs cleans too (a second planted file), and reports nothing left
    g = _plant_temp(w.run_dir, "part-000001.parquet", _dead_pid())
    [entry] = logs.list_runs(tmp_path)
    assert not g.exists() and entry["temp_files"] == [] and entry["state"] == "unfinished"
    w.close("completed")


def test_the_removal_says_the_samples_are_in_the_journal_only_when_one_is_there(tmp_path, capsys):
    """A killed run whose part write was cut short: its rows are in the journal, and the
    message says so. A finished run (every part on disk, no journal) with a stray temporary
    file of its run.toml: removed, and no claim about a journal that is not there."""
    w = _writer(tmp_path, part_rows=10, journal_rows=5)
    for k in range(15):
        w.append((k * 1e-3, k, False, 0.0))
    w.wait_written()
    f = _plant_temp(w.run_dir, "part-000001.parquet", _dead_pid())
    r = logs.load_run(w.run_dir, warn_problems=False)
    assert not f.exists() and len(r.leftovers) == 1 and "the samples it held are in the run's journal" in r.leftovers[0]
    w.close("completed")
    assert not list((w.run_dir / logs.SAMPLES_DIR).glob(f"{logs.JOURNAL_PREFIX}*"))
    g = w.run_dir / f".run.toml.{os.getpid()}-0123abcd.tmp"
    g.write_bytes(b"cut short")
    r = logs.load_run(w.run_dir, warn_problems=False)
    assert not g.exists() and len(r.leftovers) == 1 and str(g) in r.leftovers[0] and "the run has ended" in r.leftovers[0]
    assert "journal" not in r.leftovers[0]
    assert r.samples["counts1"].tolist() == list(range(15))


def test_a_temporary_file_of_a_live_writer_is_kept(tmp_path):
    """A temporary file whose writer process is alive (it may be writing it now), or one
    written on another host, is ignored by the readers but never removed."""
    w = _writer(tmp_path, part_rows=10, journal_rows=2)
    for k in range(12):
        w.append((k * 1e-3, k, False, 0.0))
    w.wait_written()
    live = _plant_temp(w.run_dir, "part-000001.parquet", os.getpid())
    r = logs.load_run(w.run_dir, warn_problems=False)
    assert live.exists() and r.leftovers == [] and len(r.samples) == 12
    [entry] = logs.list_runs(tmp_path)
    assert entry["temp_files"] == [str(live)]
    live.unlink()
    # a writer on another host: its pid says nothing here
    meta = logs.read_meta(w.run_dir)
    meta["writer"] = {"host": "another-" + meta["writer"]["host"], "pid": 1}
    logs.write_run_toml(w.run_dir, meta)
    foreign = _plant_temp(w.run_dir, "part-000001.parquet", _dead_pid())
    logs.load_run(w.run_dir, warn_problems=False)
    assert foreign.exists()
    foreign.unlink()
    w.close("completed")


def test_temporary_files_of_an_ended_run_are_removed(tmp_path):
    """Once run.toml says the run ended, no writer will finish any temporary file in its folder
    (close waited for every write): each is removed, a foreign name without a pid too."""
    w = _writer(tmp_path, part_rows=10)
    for k in range(12):
        w.append((k * 1e-3, k, False, 0.0))
    w.close("completed")
    planted = [_plant_temp(w.run_dir, "part-000001.parquet", os.getpid()), w.run_dir / ".run.toml.tmp"]
    planted[1].write_bytes(b"end_reason = ")
    r = logs.load_run(w.run_dir, warn_problems=False)
    assert r.state == "complete" and len(r.samples) == 12
    assert not any(f.exists() for f in planted) and len(r.leftovers) == 2


def test_row_of_the_wrong_length_is_refused(tmp_path):
    w = _writer(tmp_path)
    with pytest.raises(ValueError, match="expected 4 numbers"):
        w.append((0.0, 1, True))
    with pytest.raises(ValueError, match="expected 4 numbers"):
        w.append((0.0, 1, True, 2.0, 3.0))
    w.append((0.0, np.int64(3), np.True_, np.float64(2.5)))
    w.close("completed")
    df = logs.read_run(w.run_dir)[1]
    assert df.iloc[0].tolist() == [0.0, 3, True, 2.5]


def test_writer_refuses_bad_columns(tmp_path):
    _, run_dir = logs.new_run_dir(tmp_path, "test", "t")
    with pytest.raises(InputError, match="duplicate"):
        logs.RunWriter(run_dir, [("a", "f8"), ("a", "f8")], {})
    with pytest.raises(InputError, match="kind"):
        logs.RunWriter(run_dir, [("a", "f4")], {})


def test_list_runs_and_resolve(tmp_path):
    w1 = _writer(tmp_path, part_rows=10)
    for k in range(25):
        w1.append((k * 1e-3, k, False, 0.0))
    w1.close("completed")
    _, d2 = logs.new_run_dir(tmp_path, "spring", "zz")
    w2 = logs.RunWriter(d2, COLS, {"protocol": "spring", "run_id": d2.name, "start_utc": "x"}, part_rows=10)
    for k in range(15):
        w2.append((k * 1e-3, k, False, 0.0))  # not closed: like a killed run
    (tmp_path / "not-a-run").mkdir()
    runs = logs.list_runs(tmp_path)
    assert sorted(r["protocol"] for r in runs) == ["spring", "test"]
    assert [r["id"] for r in runs] == sorted(r["id"] for r in runs)
    by = {r["protocol"]: r for r in runs}
    assert by["test"]["n_samples"] == 25 and by["test"]["end_reason"] == "completed"
    assert by["spring"]["n_samples"] == 10 and by["spring"]["end_reason"] == "unfinished"
    assert logs.list_runs(tmp_path / "missing") == []
    meta, df = logs.read_run(d2.name, runs_dir=tmp_path)
    assert len(df) == 10
    meta, df = logs.read_run(d2.name.rsplit("-", 1)[0], runs_dir=tmp_path)  # unique prefix
    assert meta["protocol"] == "spring"
    with pytest.raises(InputError, match="RUN"):
        logs.read_run("nope", runs_dir=tmp_path)


def test_summarize_samples():
    df = pd.DataFrame(
        {
            "t_s": np.arange(10) * 1e-3,
            "p_x_m": np.linspace(-0.01, 0.02, 10),
            "p_theta_rad": np.r_[np.nan, np.zeros(9)],
            "saturated": np.arange(10) < 3,
            "i1_A": np.linspace(-2.0, 1.0, 10),
        }
    )
    s = logs.summarize_samples(df, 1e-3)
    assert s["n_samples"] == 10 and s["duration_s"] == pytest.approx(0.01)
    assert s["ranges"]["p_x_m"] == pytest.approx([-0.01, 0.02]) and s["ranges"]["p_theta_rad"] == [0.0, 0.0]
    assert s["saturated_share"] == pytest.approx(0.3)
    assert s["max_abs_current_A"] == [2.0]
