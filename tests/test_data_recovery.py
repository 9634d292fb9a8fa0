"""Recovery after kills and damaged files, as a lab user meets them: a report regenerated from a
validation that left a run out keeps every other run; ``validate --resume`` runs a damaged run
again; state files that cannot be read are named, never skipped in silence or a traceback."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import pytest
from conftest import short_mass_protocol

from munin_cli import logs



@pytest.fixture(scope="module")
def validation(tmp_path_factory, munin_device):
    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("val")
    pf = short_mass_protocol(d)
    out = run_validation("mass", munin_device, d, d / "reports", profile="ideal", protocol_file=pf, friction_table="")
    return d, out


def _copy(validation, tmp_path) -> tuple[Path, str, list[Path]]:
    src, out = validation
    data = tmp_path / "data"
    shutil.copytree(src / "runs", data / "runs")
    shutil.copytree(src / "validations", data / "validations")
    return data, out["validation"], sorted((data / "runs").iterdir())


def test_a_regenerated_report_keeps_every_run_after_one_was_left_out(validation, run_cli, tmp_path):
    """report.toml lists the analysed ids (``runs``) and every run's folder (``run_dirs``);
    pairing them one by one made each regeneration after a left-out run drop the last run of
    the validation and list the left-out one twice."""
    from munin_cli.report import validation as rv

    data, _, runs = _copy(validation, tmp_path)
    assert len(runs) >= 3
    logs.part_files(runs[0])[0].write_bytes(b"not parquet")
    rep = tmp_path / "rep"
    built = rv.build("mass", runs, rep, progress=False)
    assert built["runs"] == [d.name for d in runs[1:]]
    for _ in range(2):  # each regeneration judges the same runs again
        res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "reports", "report", rep, "--json")
        assert res.exit_code == 0, res.stderr
        out = json.loads(res.stdout.strip().splitlines()[-1])
        assert out["runs"] == [d.name for d in runs[1:]]
        info = tomllib.loads((rep / "report.toml").read_text())
        assert info["left_out"] == [str(runs[0])] and [e["run_id"] for e in info["left_out_runs"]] == [runs[0].name]


def test_a_regenerated_report_whose_run_is_gone_names_the_report_and_the_run(validation, run_cli, tmp_path):
    from munin_cli.report import validation as rv

    data, _, runs = _copy(validation, tmp_path)
    rep = tmp_path / "rep"
    rv.build("mass", runs, rep, progress=False)
    shutil.rmtree(runs[1])
    res = run_cli("--data-dir", data, "report", rep)
    assert res.exit_code == 2 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith(f"munin: error: {rep / 'report.toml'}: run {runs[1].name} of the report: no run folder")


def _interrupt(data: Path, vid: str) -> None:
    state_file = data / "validations" / f"{vid}.toml"
    st = tomllib.loads(state_file.read_text())
    st["status"] = "interrupted"
    logs.write_atomic(state_file, logs.dumps_toml(st).encode())


@pytest.mark.parametrize("damage", ["truncated part", "deleted part"])
def test_resume_runs_a_completed_but_damaged_run_again(validation, run_cli, tmp_path, damage):
    """A run that completed but whose log was damaged since (a part cut short, a part deleted)
    is not one of the complete runs a resume keeps: it is run again, and the report has every
    condition (it was kept, then left out of the resumed validation's report)."""
    data, vid, runs = _copy(validation, tmp_path)
    part = logs.part_files(runs[0])[0]
    if damage == "truncated part":
        part.write_bytes(part.read_bytes()[:2000])
    else:
        part.unlink()
    _interrupt(data, vid)
    res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "reports", "validate", "--protocol", "mass", "--resume",
                  "--id", vid, "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert len(out["runs"]) == len(runs) and runs[0].name not in out["runs"] and out["left_out"] == []
    assert len(list((data / "runs").iterdir())) == len(runs) + 1
    assert all(r in out["runs"] for r in (d.name for d in runs[1:]))  # the whole runs are kept


@pytest.mark.parametrize("garbage", [b"garbage = = =\n", b"\xff\xfe\x00\x01"])
def test_an_unreadable_validation_state_is_named_not_skipped_in_silence(validation, run_cli, tmp_path, garbage):
    """A validation's state file damaged after a kill: --resume warns naming it (it said only
    'no unfinished validation'), --resume --id ID is one line naming the file (it said there
    was no such validation)."""
    data, vid, _ = _copy(validation, tmp_path)
    f = data / "validations" / f"{vid}.toml"
    f.write_bytes(f.read_bytes() + garbage)
    base = ["--data-dir", data, "--reports-dir", tmp_path / "reports", "validate", "--protocol", "mass", "--resume"]
    res = run_cli(*base)
    assert res.exit_code == 2 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith(f"munin: warning: {f}: ") and "skipped" in res.stderr
    res = run_cli(*base, "--id", vid)
    assert res.exit_code == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith(f"munin: error: {f}: "), res.stderr
    assert f"cannot resume validation {vid}" in res.stderr


def test_a_validation_state_without_its_settings_is_one_line_naming_the_key(validation, run_cli, tmp_path):
    data, vid, _ = _copy(validation, tmp_path)
    f = data / "validations" / f"{vid}.toml"
    f.write_text(f'validation = "{vid}"\nprotocol = "mass"\nstatus = "running"\n')  # it raised KeyError: 'profile'
    res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "reports", "validate", "--protocol", "mass", "--resume")
    assert res.exit_code == 2 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith(f"munin: error: {f}: key 'profile': expected a string, got nothing")


def _campaign(data: Path, cid: str = "20261215T030000Z-campaign-t", **extra) -> Path:
    from munin_cli.protocols import campaign as pc

    cdir = pc.campaigns_dir(data) / cid
    cdir.mkdir(parents=True)
    state = {"campaign_id": cid, "file": "c.toml", "file_contents": "", "profile": "ideal", "seed": 0, "baseline": "none",
             "order": ["observer"], "steps": {"observer": {"status": "running"}}, **extra}
    pc.write_state(cdir, state)
    return cdir


def test_an_unreadable_campaign_state_is_named_and_can_be_discarded(run_cli, tmp_path):
    """A campaign whose state.toml is damaged: list and --resume warn naming it (they said
    'no campaigns' / 'no unfinished campaign'), --resume --id and show are one line naming the
    file (they said there was no such campaign), discard by its id removes it."""
    cdir = _campaign(tmp_path)
    f = cdir / "state.toml"
    f.write_bytes(b"x = = \n")
    base = ("--data-dir", tmp_path, "campaign")
    res = run_cli(*base, "list")
    assert res.exit_code == 0 and res.stderr.startswith(f"munin: warning: {f}: not valid TOML") and "skipped" in res.stderr
    res = run_cli(*base, "--resume")
    assert res.exit_code == 2 and f"munin: warning: {f}: not valid TOML" in res.stderr, res.stderr
    for args in (("--resume", "--id", cdir.name), ("show", cdir.name)):
        res = run_cli(*base, *args)
        assert res.exit_code == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith(f"munin: error: {f}: not valid TOML")
    res = run_cli(*base, "discard", cdir.name)
    assert res.exit_code == 0 and not cdir.exists(), res.stderr
    # what it made active cannot be known from a damaged state: said, per store
    assert res.stdout.count("not checked: the campaign's state could not be read") == 2, res.stdout


def test_a_campaign_state_without_its_file_is_one_line_naming_the_key(run_cli, tmp_path):
    cdir = _campaign(tmp_path)
    (cdir / "state.toml").write_text(f'campaign_id = "{cdir.name}"\norder = ["observer"]\n')  # it raised KeyError
    res = run_cli("--data-dir", tmp_path, "campaign", "--resume")
    assert res.exit_code == 2 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith(f"munin: error: {cdir / 'state.toml'}: key 'file': expected a string, got nothing")


def test_a_campaign_killed_after_placing_its_observer_resumes(run_cli, tmp_path):
    """A kill after the observer step wrote obs-<campaign> but before state.toml said the step
    was done: the resume places it again (it refused, 'an observer ... exists already', and
    the campaign could never be resumed)."""
    from munin_cli.protocols import campaign as pc

    camp = tmp_path / "c.toml"
    camp.write_text('name = "campaign"\nprofile = "ideal"\nseed = 0\nbaseline = "none"\nsteps = ["observer"]\n\n[observer]\n'
                    'theta_hz = 10.0\nxy_hz = 20.0\nzeta = 0.5\n')
    base = ("--data-dir", tmp_path / "data", "--reports-dir", tmp_path / "reports", "campaign")
    res = run_cli(*base, camp, "--json")
    assert res.exit_code == 0, res.stderr
    (cdir,) = pc.campaigns_dir(tmp_path / "data").iterdir()
    state = pc.read_state(cdir)
    obs = Path(state["steps"]["observer"]["outputs"]["file"])
    assert obs.is_file()
    state["steps"]["observer"] = {"status": "running", "started_utc": state["steps"]["observer"]["started_utc"]}
    state.pop("finished_utc", None)
    state.pop("report", None)
    pc.write_state(cdir, state)
    res = run_cli(*base, "--resume", "--id", cdir.name, "--json")
    assert res.exit_code == 0, res.stderr
    assert pc.read_state(cdir)["steps"]["observer"]["status"] == "done" and obs.is_file()


def test_a_full_disk_that_refuses_run_toml_too_names_the_first_failure(run_cli, tmp_path, monkeypatch):
    """A disk that fills up during a run refuses the journal, then the rewrite of run.toml at
    close: the one line names the journal write that failed first and says run.toml still says
    running (it named only run.toml, as if that were the problem), exit 1."""
    import errno

    real = logs._write_all
    calls = {"n": 0}

    def filling(fd, data):
        calls["n"] += 1
        if calls["n"] > 6:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    real_toml = logs.write_run_toml

    def full_at_close(run_dir, meta):
        if meta.get("end_reason") != logs.RUNNING:
            raise logs.DiskError("writing the run file", Path(run_dir) / "run.toml", OSError(errno.ENOSPC, "No space left on device"))
        return real_toml(run_dir, meta)

    monkeypatch.setattr(logs, "_write_all", filling)
    monkeypatch.setattr(logs, "write_run_toml", full_at_close)
    res = run_cli("--data-dir", tmp_path, "simulate", "--profile", "ideal", "--pose", "0,0,0", "--currents", "0,0,0,0",
                  "--duration", "3")
    assert res.exit_code == 1 and "Traceback" not in res.stderr and res.stderr.count("\n") == 1, res.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert res.stderr.startswith(f"munin: error: writing the run log journal: {run_dir / 'samples'}/_journal-"), res.stderr
    assert f"writing the run file {run_dir / 'run.toml'} failed too (No space left on device)" in res.stderr
    assert "still says running" in res.stderr
