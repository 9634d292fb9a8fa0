"""The validation state file (munin_cli/jobs/validation.py, ``<data-dir>/validations/<id>.toml``)
is written through a unique temporary file beside it (created exclusively, never through a
link), fsynced, and renamed over it: a stale or planted file at the old predictable name
``.<id>.toml.tmp`` (a symbolic link to a victim, a folder) is neither followed nor in the way,
and foreign files in the folder do not break ``--resume``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from munin_cli.jobs import validation as jv

STATE = {"validation": "20261215T030000Z-mass-ab12", "protocol": "mass", "status": "running", "n_runs": 4}


def test_a_link_at_the_old_temporary_name_is_not_followed(tmp_path):
    d = jv.validations_dir(tmp_path)
    d.mkdir(parents=True)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (d / f".{STATE['validation']}.toml.tmp").symlink_to(victim)
    path = jv._write_state(tmp_path, STATE)
    assert victim.read_text() == "precious\n"
    assert path == d / f"{STATE['validation']}.toml" and not path.is_symlink()
    assert jv.find_resumable(tmp_path, "mass")["status"] == "running"


def test_a_folder_at_the_old_temporary_name_is_not_in_the_way(tmp_path):
    d = jv.validations_dir(tmp_path)
    (d / f".{STATE['validation']}.toml.tmp").mkdir(parents=True)
    jv._write_state(tmp_path, STATE)
    jv._write_state(tmp_path, {**STATE, "status": "interrupted"})
    assert jv.find_resumable(tmp_path, "mass")["status"] == "interrupted"


def test_foreign_and_stale_files_do_not_break_resume(tmp_path):
    d = jv.validations_dir(tmp_path)
    d.mkdir(parents=True)
    # a temporary file a kill left half-written, a hidden file with a .toml name, a state that
    # is not UTF-8, a folder with a .toml name
    (d / f".{STATE['validation']}.toml.4242-0badc0de.tmp").write_text('validation = "x"\nprotocol = "mass"\nstatus = "run')
    (d / ".zzz.toml").write_text('validation = "hidden"\nprotocol = "mass"\nstatus = "running"\n')
    (d / "bad.toml").write_bytes(b"\xff\xfe validation = 1")
    (d / "dir.toml").mkdir()
    jv._write_state(tmp_path, STATE)
    st = jv.find_resumable(tmp_path, "mass")
    assert st["validation"] == STATE["validation"]
    assert [s["validation"] for s in jv._read_states(tmp_path)] == [STATE["validation"]]


def test_each_write_uses_a_unique_temporary_name_fsynced_before_the_rename(tmp_path, monkeypatch):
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
    jv._write_state(tmp_path, STATE)
    jv._write_state(tmp_path, {**STATE, "status": "done"})
    reps = [(j, e) for j, e in enumerate(events) if e[0] == "replace"]
    assert len(reps) == 2 and reps[0][1][1] != reps[1][1][1]  # not a predictable name
    for j, (_, tmp, final) in reps:
        assert final == f"{STATE['validation']}.toml" and tmp.startswith(f".{final}.") and tmp != f".{final}.tmp"
        assert ("fsync", tmp) in events[:j]  # the data is on disk before the name points at it
        assert ("fsync", "validations") in events[j:]
    assert not [f for f in jv.validations_dir(tmp_path).iterdir() if f.name.startswith(".")]
    assert jv._read_states(tmp_path)[0]["status"] == "done"


def _resume_after_losing_one_run(tmp_path, monkeypatch, relative_plans: bool):
    """A complete 4-run mass validation from a relative protocol file path, its state set back
    to interrupted and one run folder removed: the resume runs that one run only."""
    import shutil
    import tomllib

    from conftest import REPO_ROOT
    from munin_cli.model.params import load_device

    from conftest import short_mass_protocol

    short_mass_protocol(tmp_path, md_kg=(0.2, 1.0), duration_s=1.0)
    monkeypatch.chdir(tmp_path)
    shutil.copy(REPO_ROOT / "data" / "devices" / "munin.toml", tmp_path / "munin.toml")
    params = load_device(Path("munin.toml"))  # a relative device file: the state records where it is
    d, r = tmp_path / "d", tmp_path / "r"
    first = jv.run_validation("mass", params, d, r, protocol_file=Path("mass_short.toml"), progress=False)
    assert len(first["runs"]) == 4
    vid = first["validation"]
    assert tomllib.loads((jv.validations_dir(d) / f"{vid}.toml").read_text())["device_file"] == str(tmp_path / "munin.toml")
    if relative_plans:  # as recorded before the path was resolved: the plans say mass_short.toml
        for rd in first["run_dirs"]:
            f = Path(rd) / "run.toml"
            f.write_text(f.read_text().replace(str(tmp_path / "mass_short.toml"), "mass_short.toml"))
        assert 'protocol_file = "mass_short.toml"' in (Path(first["run_dirs"][0]) / "run.toml").read_text()
    state_file = jv.validations_dir(d) / f"{vid}.toml"
    state = tomllib.loads(state_file.read_text())
    jv._write_state(d, {**state, "status": "interrupted"})
    shutil.rmtree(first["run_dirs"][2])
    # the kept runs by their run.toml's inode and mtime (a rerun in the same second gets the
    # removed run's id again)
    stamp = lambda: {(f.stat().st_ino, f.stat().st_mtime_ns) for f in (d / "runs").glob("*/run.toml")}  # noqa: E731
    before = stamp()
    again = jv.run_validation("mass", params, d, r, resume=vid, progress=False)
    after = stamp()
    assert len(again["runs"]) == 4 and len(before) == 3 and len(after) == 4
    assert before <= after, "a complete run was run again"
    return again


def test_resume_from_a_relative_protocol_file_keeps_the_complete_runs(tmp_path, monkeypatch):
    _resume_after_losing_one_run(tmp_path, monkeypatch, relative_plans=False)


def test_resume_keeps_runs_whose_plans_recorded_a_relative_path(tmp_path, monkeypatch):
    _resume_after_losing_one_run(tmp_path, monkeypatch, relative_plans=True)


def test_a_resume_takes_the_friction_table_it_started_with_and_refuses_another(tmp_path, run_cli):
    """`validate --resume --friction-table none` of a validation started without compensation is
    accepted (it was refused whatever the value), a table other than the one it started with is
    refused naming the option, and the resumed one, asked for none at its start, warns of no
    missing table."""
    import tomllib

    from conftest import short_mass_protocol

    pf = short_mass_protocol(tmp_path, md_kg=(0.2,), duration_s=1.0)
    d = tmp_path / "d"
    base = ("--data-dir", d, "--reports-dir", tmp_path / "r", "validate", "--protocol", "mass", "--protocol-file", pf)
    r = run_cli(*base, "--friction-table", "none", "--workers", "1", "--json")
    assert r.exit_code == 0, r.stderr
    vid = json.loads(r.stdout.strip().splitlines()[-1])["validation"]
    state_file = jv.validations_dir(d) / f"{vid}.toml"
    state = tomllib.loads(state_file.read_text())
    assert state["friction_table"] == "" and state["no_compensation_asked"] is True
    jv._write_state(d, {**state, "status": "interrupted"})
    from conftest import stored_friction_table

    other = stored_friction_table(d / "friction", "other")
    r = run_cli(*base, "--resume", "--id", vid, "--friction-table", other)
    assert r.exit_code == 2 and r.stderr.startswith(f"munin: error: --friction-table: validation {vid} runs with friction_table 'none'"), r.stderr
    for extra in (("--friction-table", "none"), ()):  # the same value, or none given
        jv._write_state(d, {**state, "status": "interrupted"})
        r = run_cli(*base, "--resume", "--id", vid, *extra, "--workers", "1")
        assert r.exit_code == 0, r.stderr
        assert "no active friction table" not in r.stderr, r.stderr  # none was asked for at the start


def test_a_resume_after_an_interrupted_report_build_writes_the_report_in_the_validations_folder(tmp_path, monkeypatch):
    """Ctrl-C while the report was built (all runs complete) leaves <reports>/<validation id>/
    with some tables and no report.toml; the resumed validation builds its report there. It
    wrote <id>-2 and left the unfinished folder of the validation's own name beside it, which
    `munin report` then refused as no report."""
    import tomllib

    from conftest import short_mass_protocol
    from munin_cli.jobs.interrupts import Interrupted
    from munin_cli.model.params import load_device
    from munin_cli.report import validation as rv

    pf = short_mass_protocol(tmp_path, md_kg=(1.0,), duration_s=1.0)
    params = load_device(Path(__file__).resolve().parents[1] / "data" / "devices" / "munin.toml")
    d, r = tmp_path / "d", tmp_path / "r"
    real_build = rv.build

    def cut_build(protocol, run_dirs, out_dir, **kw):
        (Path(out_dir) / "masses.csv").write_text("half a report\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(rv, "build", cut_build)
    with pytest.raises(Interrupted, match="the report was not finished"):
        jv.run_validation("mass", params, d, r, protocol_file=pf, progress=False)
    (vid,) = [p.stem for p in jv.validations_dir(d).glob("*.toml")]
    assert [p.name for p in r.iterdir()] == [vid] and not (r / vid / "report.toml").exists()
    monkeypatch.setattr(rv, "build", real_build)
    out = jv.run_validation("mass", params, d, r, resume=vid, progress=False)
    assert out["report"] == str(r / vid) and out["report_id"] == vid
    assert [p.name for p in r.iterdir()] == [vid]
    assert tomllib.loads((r / vid / "report.toml").read_text())["validation"] == vid
    # a complete report of that name is never written over: another build goes to <id>-2
    from munin_cli.report.common import new_report_dir

    assert new_report_dir(r, "mass", name=vid) == (f"{vid}-2", r / f"{vid}-2")
