"""Tolerant reading (issue 12): a damaged run never breaks ``runs list``, ``runs show`` or
``report``: unreadable parts are skipped with one warning naming the file, what can be read is
read, the run is marked ``damaged``; unfinished or damaged runs are left out of results tables
with a warning unless ``--include-unfinished``; non-UTF-8 input files are exit 2 naming the
file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import short_mass_protocol

from munin_cli import friction_store, logs
from munin_cli.control import observer_store
from munin_cli.errors import InputError
from munin_cli.protocols import campaign

REPO = Path(__file__).resolve().parents[1]
COLS = [("t_s", "f8"), ("counts1", "i8"), ("saturated", "bool")]


def _run(runs_dir: Path, tag: str, n: int = 250, close: bool = True) -> Path:
    _, d = logs.new_run_dir(runs_dir, "test", tag)
    w = logs.RunWriter(d, COLS, {"protocol": "test", "run_id": d.name}, part_rows=100)
    for k in range(n):
        w.append((k * 1e-3, k, False))
    if close:
        w.close("completed", exit_code=0)
    return d


@pytest.mark.parametrize("damage", ["zero-length", "garbage"])
def test_a_damaged_part_is_skipped_with_one_warning_naming_it(tmp_path, run_cli, damage):
    runs = tmp_path / "runs"
    good = _run(runs, "good")
    bad = _run(runs, "bad")
    part = bad / "samples" / "part-000001.parquet"
    part.write_bytes(b"" if damage == "zero-length" else b"PAR1 this is not parquet at all")
    r = logs.load_run(bad, warn_problems=False)
    assert r.damaged and r.state == "damaged" and str(part) in r.problems[0]
    assert r.samples["counts1"].tolist() == list(range(100)) + list(range(200, 250))  # the rest is read
    assert logs.load_run(good, warn_problems=False).state == "complete"
    res = run_cli("--data-dir", str(tmp_path), "runs", "list")
    assert res.exit_code == 0 and "Traceback" not in res.stderr
    line = [ln for ln in res.stdout.splitlines() if bad.name in ln][0]
    assert "damaged" in line
    if damage == "zero-length":  # runs list's cheap check sees an empty part; garbage needs reading
        assert res.stderr.count(str(part)) == 1
    res = run_cli("--data-dir", str(tmp_path), "runs", "show", bad.name)
    assert res.exit_code == 0, res.stderr
    assert res.stderr.count(f"munin: warning: {part}: unreadable sample part skipped") == 1
    assert "state: damaged" in res.stdout and "rows: 150" in res.stdout


def test_a_deleted_samples_folder_is_damage_not_zero_rows(tmp_path, run_cli):
    d = _run(tmp_path / "runs", "gone")
    shutil.rmtree(d / "samples")
    res = run_cli("--data-dir", str(tmp_path), "runs", "show", d.name, "--json")
    assert res.exit_code == 0
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["state"] == "damaged" and "samples folder missing" in out["problems"][0] and "250" in out["problems"][0]
    assert "samples folder missing" in res.stderr
    [entry] = logs.list_runs(tmp_path / "runs")
    assert entry["state"] == "damaged"


def test_n_samples_beyond_what_is_readable_is_damage(tmp_path):
    d = _run(tmp_path / "runs", "short")
    (d / "samples" / "part-000002.parquet").unlink()
    r = logs.load_run(d, warn_problems=False)
    assert r.damaged and any("part-000002.parquet: sample part missing" in p for p in r.problems)
    assert len(r.samples) == 200


@pytest.mark.parametrize("content", [b"\xff\xfe run_id = 'x'\n", b"\x00\x01\x02binary"])
def test_a_non_utf8_run_toml(tmp_path, run_cli, content):
    d = _run(tmp_path / "runs", "enc")
    (d / "run.toml").write_bytes(content)
    res = run_cli("--data-dir", str(tmp_path), "runs", "list")
    assert res.exit_code == 0 and "unreadable run.toml" in res.stdout and str(d / "run.toml") in res.stderr
    res = run_cli("--data-dir", str(tmp_path), "runs", "show", str(d))
    assert res.exit_code == 2 and str(d / "run.toml") in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(InputError, match="run.toml: run file: (not UTF-8|expected UTF-8 text)"):
        logs.read_meta(d)


def test_non_utf8_store_files_are_exit_2_naming_the_file(tmp_path, run_cli):
    fdir = tmp_path / "friction"
    fdir.mkdir()
    (fdir / "active").write_bytes(b"\xff\xfe\xfd")
    with pytest.raises(InputError, match=r"friction/active: active friction table marker: not UTF-8"):
        friction_store.active_id(fdir)
    odir = tmp_path / "observers"
    odir.mkdir()
    (odir / "ACTIVE").write_bytes(b"\xc3\x28")
    with pytest.raises(InputError, match=r"observers/ACTIVE: active observer marker: not UTF-8"):
        observer_store.active_name(odir)
    (odir / "x.toml").write_bytes(b"name = '\xe9'\n")
    with pytest.raises(InputError, match=r"x.toml: observer file: not UTF-8"):
        observer_store.load(odir / "x.toml")
    cdir = tmp_path / "campaigns" / "c1"
    cdir.mkdir(parents=True)
    (cdir / "state.toml").write_bytes(b"id = '\xff'\n")
    with pytest.raises(InputError, match=r"state.toml: campaign state file: not UTF-8"):
        campaign.read_state(cdir)
    assert campaign.list_campaigns(tmp_path) == []
    # a command that needs the active friction table: exit 2, one line naming the file
    res = run_cli("--data-dir", str(tmp_path), "run-admittance", "--md", "1,1,1", "--duration", "0.01")
    assert res.exit_code == 2 and ("friction/active" in res.stderr or "observers/ACTIVE" in res.stderr), res.stderr
    assert "Traceback" not in res.stderr and res.stderr.count("\n") == 1
    res = run_cli("--data-dir", str(tmp_path), "friction", "list")
    assert "Traceback" not in res.stderr and res.exit_code in (0, 2)


def test_non_utf8_device_and_protocol_files_are_exit_2(tmp_path, run_cli):
    dev = tmp_path / "dev.toml"
    dev.write_bytes((REPO / "data" / "devices" / "munin.toml").read_bytes() + b"\n# \xff\xfe\n")
    res = run_cli("--data-dir", str(tmp_path), "simulate", "--device", str(dev), "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.01")
    assert res.exit_code == 2 and str(dev) in res.stderr and "UTF-8" in res.stderr
    pf = tmp_path / "mass.toml"
    pf.write_bytes(b"\x00\x00\x00\x01binary")
    res = run_cli("--data-dir", str(tmp_path), "validate", "--protocol", "mass", "--protocol-file", str(pf))
    assert res.exit_code == 2 and str(pf) in res.stderr and "Traceback" not in res.stderr
    res = run_cli("--data-dir", str(tmp_path), "validate", "--protocol", "mass", "--protocol-file", str(tmp_path))
    assert res.exit_code == 2 and "Traceback" not in res.stderr


@pytest.mark.parametrize("target", ["/x", "**", "/etc", "a" * 300, "..", ""])
def test_odd_run_arguments_are_exit_2(tmp_path, run_cli, target):
    _run(tmp_path / "runs", "one")
    for args in (("runs", "show", target), ("report", target)):
        res = run_cli("--data-dir", str(tmp_path), "--reports-dir", str(tmp_path / "rep"), *args)
        assert res.exit_code == 2, (args, res.stderr)
        assert "Traceback" not in res.stderr and res.stderr.startswith("munin: error: ")


@pytest.fixture(scope="module")
def validation(tmp_path_factory, munin_device):
    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("val")
    pf = short_mass_protocol(d)
    out = run_validation("mass", munin_device, d, d / "reports", profile="ideal", protocol_file=pf)
    return d, out


def test_report_leaves_out_a_cut_short_run_with_a_warning(validation, run_cli, tmp_path):
    src, out = validation
    data = tmp_path / "data"
    shutil.copytree(src / "runs", data / "runs")
    runs = sorted((data / "runs").iterdir())
    assert len(runs) >= 2
    killed = runs[-1]
    # a kill after 1 s: run.toml says running, only the first part and a journal remain
    meta = logs.read_meta(killed)
    meta["end_reason"] = "running"
    for k in ("n_samples", "n_parts", "end_utc", "exit_code"):
        meta.pop(k, None)
    logs.write_run_toml(killed, meta)
    for f in logs.part_files(killed)[1:]:
        f.unlink()
    reports = tmp_path / "reports"
    res = run_cli("--data-dir", str(data), "--reports-dir", str(reports), "report", runs[0].name, "--json")
    assert res.exit_code == 0, res.stderr
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert killed.name not in r["runs"] and r["left_out"] == [str(killed)]
    assert f"run {killed.name}: unfinished" in res.stderr and "left out" in res.stderr
    info = (Path(r["report"]) / "report.toml").read_text()
    assert killed.name in info and "left_out" in info
    # asked for: included (with a warning), or refused in one line; never a traceback
    res = run_cli("--data-dir", str(data), "--reports-dir", str(reports), "report", runs[0].name, "--include-unfinished", "--json")
    assert "Traceback" not in res.stderr and res.exit_code in (0, 2), res.stderr
    assert "included as asked" in res.stderr
    if res.exit_code == 0:
        assert killed.name in json.loads(res.stdout.strip().splitlines()[-1])["runs"]


def test_report_out_an_existing_file_and_reports_dir_a_file(validation, run_cli, tmp_path):
    src, out = validation
    run = sorted((src / "runs").iterdir())[0].name
    f = tmp_path / "afile"
    f.write_text("x")
    res = run_cli("--data-dir", str(src), "report", run, "--out", str(f))
    assert res.exit_code == 2 and "--out" in res.stderr and "Traceback" not in res.stderr
    res = run_cli("--data-dir", str(src), "--reports-dir", str(f), "report", run)
    assert res.exit_code == 1 and str(f) in res.stderr and "Traceback" not in res.stderr
    assert res.stderr.count("\n") == 1
