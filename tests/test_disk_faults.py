"""Disk faults (issue 12): a full disk or a file-size limit mid-run, an output folder that is a
file or lies under one, symbolic links at temporary names: exit 1 with one line (what, which
path, the errno text), nothing half-written under a final name, no stray temporary file or run
folder without run.toml, and temporary files created exclusively, never through a link."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from munin_cli import friction_store, logs
from munin_cli.errors import DiskError

REPO = Path(__file__).resolve().parents[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _limit_file_size(nbytes: int):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return pre


def _assert_consistent_run(run_dir: Path) -> dict:
    """Every file under a final name is complete; run.toml's n_samples is what can be read; no
    temporary file is left."""
    for f in logs.part_files(run_dir):
        pq.read_table(f)  # raises on a torn part
    meta = logs.read_meta(run_dir)
    r = logs.load_run(run_dir, warn_problems=False)
    assert meta["n_samples"] == len(r.samples), (meta["n_samples"], len(r.samples), r.problems)
    assert not [f for f in run_dir.rglob(".*")], list(run_dir.rglob(".*"))
    return meta


@pytest.mark.parametrize("limit", [60_000, 150_000])
def test_file_size_limit_mid_run_is_exit_1_with_one_line(tmp_path, limit):
    """RLIMIT_FSIZE: the journal (60 kB: after about 250 samples; 150 kB: after about 600) cannot be
    written: ENOSPC's twin EFBIG, raised by the OS in the middle of the run."""
    p = subprocess.run(
        [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "simulate", "--profile", "ideal", "--pose", "0,0,0",
         "--currents", "0,0,0,0", "--duration", "5"],
        capture_output=True, text=True, env=_env(), cwd=REPO, preexec_fn=_limit_file_size(limit), timeout=300,
    )
    assert p.returncode == 1, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith("munin: error: writing the run log") and "File too large" in lines[0], lines[0]
    [run_dir] = list((tmp_path / "runs").iterdir())
    assert str(run_dir) in lines[0]
    meta = _assert_consistent_run(run_dir)
    assert meta["end_reason"] == "disk_error" and meta["exit_code"] == 1
    assert 0 < meta["n_samples"] < 5000


def test_full_disk_on_a_small_tmpfs(tmp_path):
    """ENOSPC for real, on a 512 kB tmpfs (skipped where mounting is not allowed)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        p = subprocess.run(
            [sys.executable, "-m", "munin_cli", "--data-dir", str(mnt), "simulate", "--profile", "ideal", "--pose", "0,0,0",
             "--currents", "0,0,0,0", "--duration", "120"],
            capture_output=True, text=True, env=_env(), cwd=REPO, timeout=300,
        )
        assert p.returncode == 1, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in p.stderr, p.stderr
        [run_dir] = list((mnt / "runs").iterdir())
        # run.toml could still be rewritten (it is small) or not: either way what is there is whole
        for f in logs.part_files(run_dir):
            pq.read_table(f)
        assert not [f for f in run_dir.rglob(".*")]
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_output_folders_that_are_files_are_one_line_before_any_run(tmp_path, run_cli):
    f = tmp_path / "afile"
    f.write_text("x")
    res = run_cli("--data-dir", str(f / "sub"), "simulate", "--profile", "ideal", "--pose", "0,0,0", "--currents", "0,0,0,0",
                  "--duration", "0.01")
    assert res.exit_code == 1 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert str(f) in res.stderr and "Not a directory" in res.stderr
    res = run_cli("--data-dir", str(f), "simulate", "--profile", "ideal", "--pose", "0,0,0", "--currents", "0,0,0,0",
                  "--duration", "0.01")
    assert res.exit_code == 1 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr


def test_check_writable_dir(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(DiskError, match="Not a directory"):
        logs.check_writable_dir(f)
    with pytest.raises(DiskError, match="Not a directory"):
        logs.check_writable_dir(f / "below")
    assert logs.check_writable_dir(tmp_path / "new" / "deep").is_dir()
    assert not list((tmp_path / "new" / "deep").iterdir())  # the probe is gone


def _table_rows():
    rows = []
    for j in (1, 2, 3, 4):
        for v, t in ((-1.0, -0.02), (-0.1, -0.015), (0.1, 0.015), (1.0, 0.02)):
            rows.append({"joint": j, "velocity_rad_s": v, "torque_Nm": t, "spread_Nm": 0.001, "kept": True})
    return pd.DataFrame(rows)


def test_a_symlink_at_a_temporary_name_is_never_followed(tmp_path):
    """The attack of the issue: ``ln -s victim D/friction/.active.tmp`` then ``friction
    activate`` overwrote the victim. Temporary names are now unique and created exclusively."""
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    fdir = tmp_path / "friction"
    st = friction_store.save_table(fdir, _table_rows(), {"device": {"name": "munin"}}, tag="t")
    for name in (".active.tmp", ".active.tmp.tmp", ".active"):
        (fdir / name).symlink_to(victim)
    friction_store.activate(fdir, st.id)
    assert victim.read_text() == "precious\n"
    assert friction_store.active_id(fdir) == st.id
    # and the exclusive open itself: a link (or any file) at the temporary name is refused
    link = tmp_path / "link"
    link.symlink_to(victim)
    with pytest.raises(FileExistsError):
        logs.open_exclusive(link)
    # a link at the final name is replaced, not written through
    final = tmp_path / "final.toml"
    final.symlink_to(victim)
    logs.write_atomic(final, b"new\n")
    assert victim.read_text() == "precious\n" and not final.is_symlink() and final.read_text() == "new\n"


def test_write_atomic_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "x.toml"
    target.write_text("old\n")

    def fails(fh):
        fh.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(DiskError, match=r"writing: .*x.toml.*: No space left on device"):
        logs.write_file_atomic(target, fails)
    assert target.read_text() == "old\n"
    assert [f.name for f in tmp_path.iterdir()] == ["x.toml"]


def test_a_run_folder_is_not_left_without_run_toml(tmp_path):
    _, run_dir = logs.new_run_dir(tmp_path, "test", "norun")
    with pytest.raises(TypeError):
        logs.RunWriter(run_dir, [("t_s", "f8")], {"bad": object()})  # run.toml cannot be written
    assert not run_dir.exists()


def test_an_unwritable_reports_folder_is_found_before_the_session(tmp_path, run_cli):
    f = tmp_path / "afile"
    f.write_text("x")
    res = run_cli("--data-dir", str(tmp_path / "d"), "--reports-dir", str(f), "run-admittance", "--profile", "ideal",
                  "--md", "0.0001,0.5,0.5", "--duration", "0.05")
    assert res.exit_code == 1 and str(f) in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert not (tmp_path / "d" / "runs").exists() or not list((tmp_path / "d" / "runs").iterdir())  # nothing ran
    res = run_cli("--data-dir", str(tmp_path / "d"), "--reports-dir", str(f / "sub"), "validate", "--protocol", "mass",
                  "--profile", "ideal")
    assert res.exit_code == 1 and str(f) in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "d" / "runs").exists() or not list((tmp_path / "d" / "runs").iterdir())
