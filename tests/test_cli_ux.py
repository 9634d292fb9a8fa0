"""What a lab meets on the command line (issue 13): one default simulator profile with a
warning when the friction table does not match the run, progress on stderr, Ctrl-C, one error
format, the global options and --json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from munin_cli.jobs.checks import DEFAULT_PROFILE, friction_table_mismatches
from munin_cli.plan import DevicePlan

REPO_ROOT = Path(__file__).resolve().parents[1]


def _json(res):
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1, res.stdout
    return json.loads(lines[0])


# ----------------------------------------------------------------------------- default profile
@pytest.fixture(scope="module")
def fresh_lab(tmp_path_factory):
    """A fresh data dir after the two commands a new user runs first, all defaults."""
    from munin_cli.cli import main

    d = tmp_path_factory.mktemp("lab")
    base = ["--data-dir", str(d / "d"), "--reports-dir", str(d / "r")]
    for args in (["identify-friction", "--json"], ["place-observer", "--json"]):
        with pytest.raises(SystemExit) as e:
            main(base + args)
        assert e.value.code in (0, None)
    return d, base


def test_every_command_defaults_to_the_realistic_profile():
    import typer

    from munin_cli.cli import app

    assert DEFAULT_PROFILE == "realistic"
    root = typer.main.get_command(app)
    seen = []
    for path in (("simulate",), ("run-admittance",), ("identify-friction",), ("validate",), ("emulate-device",)):
        cmd = root
        for p in path:
            cmd = cmd.commands[p]
        opt = next(o for o in cmd.params if o.name == "profile")
        seen.append(opt.default)
    assert seen == ["realistic"] * 5


def test_default_push_x_from_a_fresh_data_dir_estimates_the_force(run_cli, fresh_lab):
    d, base = fresh_lab
    r = run_cli(*base, "run-admittance", "--scenario", "push-x", "--no-report", "--json")
    assert r.exit_code == 0, r.stderr
    assert "warning" not in r.stderr  # the table was identified on the profile that runs
    out = _json(r)
    s = out["summary"]
    # the push axis: a 3 N step on and off; the estimate lags the steps by the filter's
    # settling time, so x is judged once settled, y (no push) over the whole run
    assert s["rms_w_ext_error"][2] < 0.1, s
    assert max(s["rms_w_ext_error_settled"][1:]) < 0.1, s
    assert s["rms_w_ext_error"][1] < 0.3, s


def test_a_friction_table_of_another_profile_warns(run_cli, fresh_lab):
    d, base = fresh_lab
    r = run_cli(*base, "run-admittance", "--scenario", "push-x", "--profile", "ideal", "--duration", "0.2", "--no-report", "--json")
    assert r.exit_code == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("munin: warning: friction table")]
    assert len(warn) == 1, r.stderr
    assert "profile 'realistic'" in warn[0] and "profile 'ideal'" in warn[0] and "identify-friction --profile ideal" in warn[0]
    assert _json(r)["warnings"] == [warn[0][len("munin: warning: "):]]


def test_friction_table_mismatches_name_profile_device_file_and_device():
    meta = {"backend": "sim", "profile": "realistic", "device": {"name": "munin", "file": "/a/munin.toml", "sha256": "a" * 64}}
    same = DevicePlan(backend="sim", device_file="/a/munin.toml", device_sha256="a" * 64, profile="realistic")
    assert friction_table_mismatches(meta, same, device_name="munin") == []
    assert "profile 'ideal'" in friction_table_mismatches(meta, same.__class__(**{**same.__dict__, "profile": "ideal"}), device_name="munin")[0]
    changed = DevicePlan(backend="sim", device_file="/a/munin.toml", device_sha256="b" * 64, profile="realistic")
    assert "has changed since" in friction_table_mismatches(meta, changed, device_name="munin")[0]
    other = DevicePlan(backend="sim", device_file="/b/other.toml", device_sha256="b" * 64, profile="realistic")
    assert "identified with device file /a/munin.toml" in friction_table_mismatches(meta, other, device_name="munin")[0]
    assert "device 'munin'" in friction_table_mismatches(meta, other, device_name="munin2")[0]
    hw = DevicePlan(backend="udp", address="127.0.0.1:9", device_file="/a/munin.toml", device_sha256="a" * 64, profile="")
    assert "identified on the simulator, this run is on the hardware" in friction_table_mismatches(meta, hw, device_name="munin")[0]


# ----------------------------------------------------------------------------- progress
def _short_mass_protocol(tmp_path) -> Path:
    text = (REPO_ROOT / "protocols" / "mass.toml").read_text(encoding="utf-8")
    text = text.replace("md_kg = [0.2, 1.0, 6.0]", "md_kg = [0.2, 1.0]").replace("duration_s = 8.0 ", "duration_s = 2.0 ")
    p = tmp_path / "mass_short.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_a_non_terminal_validate_shows_progress_lines(run_cli, tmp_path, monkeypatch):
    from munin_cli import progress

    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # the test's validation is shorter than the 2 s of a real one
    monkeypatch.setattr(progress, "EVERY_S", 0.3)
    proto = _short_mass_protocol(tmp_path)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "mass", "--protocol-file", proto,
                "--workers", "1", "--json")
    assert r.exit_code == 0, r.stderr
    _json(r)  # stdout: one JSON object, progress on stderr only
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("munin: validate mass:")]
    assert any("running:" in ln and "/4 runs" in ln and "elapsed" in ln for ln in lines), r.stderr
    assert any("building the report" in ln for ln in lines), r.stderr
    assert lines[-1].startswith("munin: validate mass: 4 runs and the report in"), r.stderr
    assert "\r" not in r.stderr and "\x1b[" not in r.stderr  # plain lines, no redrawing


def test_progress_lines_say_done_of_total_elapsed_and_eta():
    import io
    import time

    from munin_cli.progress import Progress

    buf = io.StringIO()
    p = Progress("validate step", total=36, unit="runs", phase="running", stream=buf, mode_="plain", delay_s=0.0, every_s=0.2)
    p.update(12, fraction=1 / 3)
    time.sleep(0.6)
    p.phase("building the report")
    p.close("36 runs and the report in 1.0 s")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("munin: validate step: running: 12/36 runs (33 %), ") and " elapsed, ETA " in lines[0], lines
    assert any(ln.startswith("munin: validate step: building the report: ") for ln in lines), lines
    assert lines[-1] == "munin: validate step: 36 runs and the report in 1.0 s"


def test_short_work_shows_no_progress():
    import io

    from munin_cli.progress import Progress

    buf = io.StringIO()
    with Progress("simulate", total=1.0, unit="s", stream=buf, mode_="plain") as p:
        p.update(1.0)
    assert buf.getvalue() == ""
