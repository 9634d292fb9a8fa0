"""``munin validate --include-unfinished`` and the runs a report leaves out (issue 12): by
default a validation analyses only runs that completed and read whole, and its report.md lists
every run it left out with the reason; with --include-unfinished a run an earlier session left
unfinished (killed) is analysed as it is on --resume (not run again), and a run a safety check
stops early does not stop the validation; the report names each such run as unfinished."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import pytest
from conftest import REPO_ROOT as REPO, short_mass_protocol

from munin_cli import logs



@pytest.fixture(scope="module")
def validation(tmp_path_factory, munin_device):
    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("val")
    pf = short_mass_protocol(d)
    out = run_validation("mass", munin_device, d, d / "reports", profile="ideal", protocol_file=pf)
    return d, out


def _kill_one(data: Path, vid: str) -> Path:
    """Make the last run of the copied validation look killed after its first part (run.toml
    says running, the later parts gone: its rows are those of part 0) and the validation
    interrupted."""
    runs = sorted((data / "runs").iterdir())
    killed = runs[-1]
    meta = logs.read_meta(killed)
    meta["end_reason"] = "running"
    for k in ("n_samples", "n_parts", "end_utc", "exit_code"):
        meta.pop(k, None)
    logs.write_run_toml(killed, meta)
    for f in logs.part_files(killed)[1:]:
        f.unlink()
    state_file = data / "validations" / f"{vid}.toml"
    st = tomllib.loads(state_file.read_text())
    st["status"] = "interrupted"
    logs.write_atomic(state_file, logs.dumps_toml(st).encode())
    return killed


def _copy(validation, tmp_path) -> tuple[Path, str, Path]:
    src, out = validation
    data = tmp_path / "data"
    shutil.copytree(src / "runs", data / "runs")
    shutil.copytree(src / "validations", data / "validations")
    return data, out["validation"], _kill_one(data, out["validation"])


def test_resume_with_include_unfinished_analyses_the_killed_run_and_names_it(validation, run_cli, tmp_path):
    data, vid, killed = _copy(validation, tmp_path)
    n_before = len(list((data / "runs").iterdir()))
    res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "reports", "validate", "--protocol", "mass", "--resume", "--id", vid,
                  "--include-unfinished", "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    assert len(list((data / "runs").iterdir())) == n_before  # nothing run again
    assert killed.name in out["runs"] and out["left_out"] == []
    assert [e["run_id"] for e in out["unfinished"]] == [killed.name] and out["unfinished"][0]["state"] == "unfinished"
    assert f"run {killed.name}: unfinished" in res.stderr and "included as asked" in res.stderr
    md = (Path(out["report"]) / "report.md").read_text()
    runs_sec = md.split("## Runs\n", 1)[1]
    assert f"`{killed.name}`" in runs_sec.split("## Runs left out")[0] and "**unfinished**" in runs_sec
    assert f"Run {killed.name}" in md.split("## Instability and saturation")[1].split("##")[0]  # said at the top too
    info = tomllib.loads((Path(out["report"]) / "report.toml").read_text())
    assert [e["run_id"] for e in info["unfinished_runs"]] == [killed.name] and info["left_out"] == []


def test_resume_without_the_flag_runs_the_killed_run_again(validation, run_cli, tmp_path):
    data, vid, killed = _copy(validation, tmp_path)
    n_before = len(list((data / "runs").iterdir()))
    res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "reports", "validate", "--protocol", "mass", "--resume", "--id", vid,
                  "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    assert len(list((data / "runs").iterdir())) == n_before + 1 and killed.name not in out["runs"]
    assert out["unfinished"] == []


def test_the_validation_report_lists_the_runs_left_out_with_the_reason(validation, tmp_path):
    """A report built from a validation whose runs include a killed one and one with a damaged
    part lists both under *Runs left out*, each with its state and reason, and in report.toml."""
    from munin_cli.report import validation as rv

    data, vid, killed = _copy(validation, tmp_path)
    runs = sorted((data / "runs").iterdir())
    damaged = runs[0]
    logs.part_files(damaged)[0].write_bytes(b"")  # a zero-length part
    built = rv.build("mass", runs, tmp_path / "rep", progress=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    left = md.split("## Runs left out\n", 1)[1]
    assert f"`{killed.name}` (unfinished): unfinished (killed, or still running)" in left
    assert f"`{damaged.name}` (damaged): damaged (" in left and ("empty sample part" in left or "unreadable sample part" in left)
    assert "2 runs left out of the results" in md.split("## Instability and saturation")[1].split("##")[0]
    assert {e["run_id"] for e in built["left_out"]} == {killed.name, damaged.name}
    info = tomllib.loads((tmp_path / "rep" / "report.toml").read_text())
    assert {e["run_id"]: e["state"] for e in info["left_out_runs"]} == {killed.name: "unfinished", damaged.name: "damaged"}
    assert sorted(info["left_out"]) == sorted(str(d) for d in (killed, damaged))
    assert killed.name not in info["runs"] and damaged.name not in info["runs"]


def test_a_complete_validation_says_no_run_was_left_out(validation):
    _, out = validation
    md = (Path(out["report"]) / "report.md").read_text()
    assert "## Runs left out\n\nNone: every run of this validation completed" in md
    assert out["left_out"] == [] and out["unfinished"] == []


def test_a_run_stopped_early_stops_the_validation_unless_include_unfinished(run_cli, tmp_path, device_text):
    """The device file's [safety] speed limit (0.26 m/s) stops the 0.5 kg runs (0.02 m release at
    15.4 rad/s: 0.31 m/s peak) early and not the 1 kg runs (0.22 m/s): by default the validation
    stops there (exit 1, one line); with --include-unfinished every run is made, the report is
    written and names both stopped runs as unfinished."""
    dev = tmp_path / "dev.toml"
    dev.write_text(device_text + "\n[safety]\nmax_speed_m_s = 0.26\n")
    pf = short_mass_protocol(tmp_path)
    args = ["--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "mass", "--protocol-file", pf,
            "--device-file", dev, "--profile", "ideal"]
    res = run_cli(*args)
    assert res.exit_code == 1 and "run stopped: overspeed" in res.stderr, res.stderr
    assert not list((tmp_path / "r").glob("*/report.md"))
    res = run_cli(*args, "--include-unfinished", "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    assert len(out["runs"]) == 4
    stopped = sorted(e["run_id"] for e in out["unfinished"])
    assert len(stopped) == 2 and all("md0p5" in r for r in stopped)
    assert all(e["why"] == "ended early (overspeed)" and e["state"] == "unfinished" for e in out["unfinished"])
    md = (Path(out["report"]) / "report.md").read_text()
    for rid in stopped:
        assert f"Run {rid}" in md.split("## Instability and saturation")[1].split("##")[0]
        assert f"- `{rid}` (unfinished): ended early (overspeed)" in md.split("## Runs left out")[1]


def test_help_explains_the_flag(run_cli):
    res = run_cli("validate", "--help")
    text = " ".join(res.stdout.split())
    assert "--include-unfinished" in text and "stopped early" in text and "unfinished" in text
    res = run_cli("validate", "--protocol", "bandwidth", "--include-unfinished")
    assert res.exit_code == 2 and res.stderr.startswith("munin: error: --include-unfinished")


def test_the_campaign_report_lists_the_runs_left_out(validation, tmp_path):
    """A campaign report over a mass step whose runs include a killed one and one whose folder
    is gone (deleted, or discarded) analyses the rest and lists both under *Runs left out*."""
    from munin_cli.report import campaign as rc

    data, vid, killed = _copy(validation, tmp_path)
    runs = sorted((data / "runs").iterdir())
    gone = runs[0]
    shutil.rmtree(gone)
    _, out = validation
    state = {"campaign_id": "20261215T030000Z-campaign-t", "file": "x.toml", "profile": "ideal", "seed": 0, "baseline": "none",
             "order": ["mass"], "steps": {"mass": {"status": "done", "outputs": {
                 "runs": [d.name for d in runs], "run_dirs": [str(d) for d in runs], "report": out["report"]}}}}
    built = rc.build(state, None, tmp_path / "rep", data_dir=data)
    md = (tmp_path / "rep" / "report.md").read_text()
    left = md.split("## Runs left out\n", 1)[1]
    assert f"- this campaign, mass: `{killed.name}` (unfinished): unfinished (killed, or still running)" in left
    assert f"- this campaign, mass: `{gone.name}` (missing): run folder gone (discarded or deleted)" in left
    assert {e["run_id"] for e in built["left_out"]} == {killed.name, gone.name}
    info = tomllib.loads((tmp_path / "rep" / "report.toml").read_text())
    assert {e["run_id"]: e["state"] for e in info["left_out_runs"]} == {killed.name: "unfinished", gone.name: "missing"}
    assert "mass_compare" in built["tables"] and len(built["tables"]["mass_compare"])  # the other runs are compared


@pytest.mark.parametrize("protocol", ["step", "spring", "mass"])
def test_a_report_whose_every_run_is_too_short_is_one_line_and_leaves_no_folder(protocol, run_cli, tmp_path, munin_device):
    """With --include-unfinished a run that ended early (a device fault after 16 samples) is
    read, then left out of the protocol's table as too short; when that was every run, the
    analysis selected columns of an empty table: a traceback (AttributeError, exit 1) and an
    empty report folder. Now one line naming the protocol, exit 2, no folder."""
    import re

    import pyarrow.parquet as pq

    from munin_cli.jobs.validation import run_validation

    text = (REPO / "protocols" / f"{protocol}.toml").read_text()
    subs = {"step": [(r"^axes = \[[^\]]*\]", 'axes = ["x"]'), (r"^kpd_scales = \[[^\]]*\]", "kpd_scales = []"),
                     (r"^variants = \[[^\]]*\]", 'variants = ["full"]')],
            "spring": [(r"^axes = \[[^\]]*\]", 'axes = ["x"]')],
            "mass": [(r"^md_kg = \[[^\]]*\]", "md_kg = [1.0]"), (r"^duration_s = [0-9.]+ ", "duration_s = 2 ")]}[protocol]
    for pat, rep in subs:
        text, n = re.subn(pat, rep, text, count=1, flags=re.M)
        assert n == 1, pat
    pf = tmp_path / f"{protocol}.toml"
    pf.write_text(text)
    d = tmp_path / "d"
    run_validation(protocol, munin_device, d, tmp_path / "r", profile="ideal", protocol_file=pf, progress=False)
    runs = sorted((d / "runs").iterdir())
    for r in runs:  # each run cut after 16 samples by a device fault
        parts = logs.part_files(r)
        table = pq.read_table(parts[0]).slice(0, 16)
        for f in parts:
            f.unlink()
        pq.write_table(table, parts[0])
        meta = logs.read_meta(r)
        meta.update(end_reason="device_fault", n_samples=16, n_parts=1, exit_code=1)
        logs.write_run_toml(r, meta)
    before = sorted((tmp_path / "r").iterdir())
    res = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "report", runs[0].name, "--include-unfinished")
    assert res.exit_code == 2, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("munin: error:")]
    assert len(errors) == 1 and f"{protocol}: no run left to analyse" in errors[0] and "Traceback" not in res.stderr, res.stderr
    assert sorted((tmp_path / "r").iterdir()) == before
    # from the validation's report folder into a new --out folder: the same line, and no empty folder left
    res = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "report", before[0], "--out", tmp_path / "new",
                  "--include-unfinished")
    assert res.exit_code == 2 and f"{protocol}: no run left to analyse" in res.stderr, res.stderr
    assert not (tmp_path / "new").exists() and sorted((tmp_path / "r").iterdir()) == before
