"""``munin runs rerun`` and the readers of a run's plan (QA walkthrough SIM-1, SIM-2/9/10,
SIM-5, HW-1): a plan read back from run.toml is checked as one made from the command line or a
protocol file (one line naming the file and key, exit 2, nothing run); a rerun is not a member
of the validation it came from; a report leaves out a run whose run.toml cannot be analysed;
a rerun on hardware goes through run-admittance's gain guard."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from conftest import REPO_ROOT, short_mass_protocol

from munin_cli import logs
from munin_cli.errors import InputError
from munin_cli.plan import from_dict, plan_of


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def _edit_plan(run_dir: Path, edit) -> None:
    """Rewrite ``run_dir``'s run.toml with ``edit(plan_table)`` applied to its ``[plan]``."""
    meta = logs.read_meta(run_dir)
    edit(meta["plan"])
    logs.write_run_toml(run_dir, meta)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """A short simulator admittance run (scenario push-x: a scripted wrench) to rerun."""
    from munin_cli.cli import main

    d = tmp_path_factory.mktemp("rerun") / "d"
    with pytest.raises(SystemExit) as exc:
        main(["--data-dir", str(d), "--reports-dir", str(d.parent / "r"), "run-admittance", "--scenario", "push-x",
              "--duration", "0.2", "--no-report", "--json"])
    assert exc.value.code in (0, None)
    (run,) = (d / "runs").iterdir()
    return d, run


def _copy(sim_run, tmp_path) -> tuple[Path, Path]:
    d, run = sim_run
    data = tmp_path / "d"
    shutil.copytree(d, data)
    return data, data / "runs" / run.name


def _set(path: str, value):
    def edit(plan):
        *tables, key = path.split(".")
        t = plan
        for k in tables:
            t = t[k]
        t[key] = value

    return edit


@pytest.mark.parametrize("path, value, expected", [
    ("device.backend", "xyz", "[plan.device] key 'backend': expected one of sim, udp, got 'xyz'"),
    ("device.backend", 3, "[plan.device] key 'backend': expected a string, got 3"),
    ("device.seed", "a", "[plan.device] key 'seed': expected an integer, got 'a'"),
    ("device.seed", -1, "[plan.device] key 'seed': expected an integer in [0, 2**63 - 1], got -1"),
    ("device.profile", "nope", "[plan.device] key 'profile': expected one of ideal, realistic, cable-replaced, got 'nope'"),
    ("device.decoupled", "yes", "[plan.device] key 'decoupled': expected true or false, got 'yes'"),
    ("device.start_pose", [0.0, 0.1, 0.0], "[plan.device] key 'start_pose': expected a start pose inside the workspace of "),
    ("device.start_pose", [0.0, 0.0], "[plan.device] key 'start_pose': expected a list of 3 finite numbers, got [0.0, 0.0]"),
    ("device.device_file", "/nonexistent/munin.toml", "[plan.device] key 'device_file': expected a device file, got "),
    ("duration_s", "x", "[plan] key 'duration_s': expected a finite number, got 'x'"),
    ("duration_s", 1e9, "[plan] key 'duration_s': expected a duration in (0, 86400] s"),
    ("protocol", 5, "[plan] key 'protocol': expected a string, got 5"),
    ("controller.kind", "magic", "[plan.controller] key 'kind': expected one of admittance, joint_pd, constant, homing, got 'magic'"),
    ("controller.kd", [0.0, 1e9, 0.0], "[plan.controller] key 'kd': expected a value in [0, 10000] N s/m for x (docs/limits.md), got 1000000000.0"),
    ("controller.coriolis", "most", "[plan.controller] key 'coriolis': expected one of complete, thesis, none, got 'most'"),
    ("safety", {"max_speed": 1.0}, "[plan.safety] key 'max_speed': expected one of "),
    ("safety", {"max_speed_m_s": "fast"}, "[plan.safety] key 'max_speed_m_s': expected a speed > 0 in m/s, got 'fast'"),
    ("device.colour", "red", "[plan.device] key 'colour': expected one of backend, "),
    ("version", 2, "[plan] key 'version': expected 1, got 2"),
])
def test_a_damaged_plan_is_one_line_naming_the_file_and_key(sim_run, tmp_path, run_cli, path, value, expected):
    data, run = _copy(sim_run, tmp_path)
    _edit_plan(run, _set(path, value))
    r = run_cli("--data-dir", data, "runs", "rerun", run.name)
    assert r.exit_code == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"munin: error: {run / 'run.toml'}: {expected}"), line
    assert len(list((data / "runs").iterdir())) == 1  # nothing was run


def test_every_key_of_a_plan_with_a_wrong_type_is_an_input_error_naming_it(sim_run):
    """Each key of a recorded plan (an admittance run with a scripted wrench) given a value of
    another type: one InputError naming the table and the key, never another exception."""
    _, run = sim_run
    plan = logs.read_meta(run)["plan"]
    assert plan_of({"plan": plan}) is not None

    def tables(t, path):
        for k, v in t.items():
            if isinstance(v, dict):
                yield from tables(v, f"{path}.{k}")
            elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
                for e in v:
                    yield from tables(e, f"{path}.{k}")
            else:
                yield t, path, k, v

    n = 0
    for table, path, key, value in list(tables(plan, "plan")):
        if path in ("plan.labels", "plan.arguments") or key == "version":
            continue
        wrong = "text" if not isinstance(value, str) else 1.5
        old = table[key]
        table[key] = wrong
        try:
            with pytest.raises(InputError) as exc:
                from_dict(plan, "run.toml")
            assert f"key '{key}'" in str(exc.value) and str(exc.value).startswith("run.toml: ["), str(exc.value)
            n += 1
        finally:
            table[key] = old
    assert n > 40 and from_dict(plan) is not None


def test_every_plan_the_package_makes_reads_back(munin_device):
    """The strict reader accepts every kind of plan munin writes (the protocols' and the
    scenarios' in test_engine; here the friction sessions, the bandwidth runs, a Z-width
    point and the hold)."""
    from types import SimpleNamespace

    from munin_cli.jobs.hardware import hold_plan
    from munin_cli.plan import device_plan_fields
    from munin_cli.protocols import bandwidth, friction, zwidth
    from munin_cli.protocols.common import bind

    fields = device_plan_fields(munin_device)
    plans = friction.run_plans(friction.plan(friction.load_protocol(REPO_ROOT / "protocols" / "friction.toml", munin_device)), fields)
    plans += bind(bandwidth.plan(bandwidth.load_config(REPO_ROOT / "protocols" / "bandwidth.toml")), munin_device)
    base = plans[-1]
    plans.append(zwidth.point_plan(base, 1, 6.0, 9e5, 9e3, ray=0, step=0, r=1.0, phi_rad=0.5, push=5.0))
    spec = SimpleNamespace(params=munin_device, host="127.0.0.1", port=9)
    plans.append(hold_plan(spec, SimpleNamespace(data_dir=Path("/nonexistent")), duration_s=1.0))
    for p in plans:
        text = logs.dumps_toml({"plan": p.to_dict()})
        assert from_dict(tomllib.loads(text)["plan"]) == p, p.name


@pytest.fixture(scope="module")
def validation(tmp_path_factory, munin_device):
    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("val")
    out = run_validation("mass", munin_device, d, d / "reports", profile="ideal",
                         protocol_file=short_mass_protocol(d, md_kg=(0.5,), duration_s=1.0))
    return d, out


def test_a_rerun_is_not_a_member_of_its_validation(validation, tmp_path, run_cli):
    src, out = validation
    data = tmp_path / "d"
    shutil.copytree(src / "runs", data / "runs")
    runs = sorted((data / "runs").iterdir())
    assert len(runs) >= 2
    r = run_cli("--data-dir", data, "runs", "rerun", runs[0].name, "--json")
    assert r.exit_code == 0, r.stderr
    new = Path(_last_json(r.stdout)["run_dir"])
    labels = logs.read_meta(new)["plan"]["labels"]
    assert "validation" not in labels and "validation_index" not in labels
    assert logs.read_meta(runs[0])["plan"]["labels"]["validation"] == out["validation"]
    # the validation's report holds its own runs, and says nothing is missing
    r = run_cli("--data-dir", data, "--reports-dir", tmp_path / "r", "report", runs[1].name, "--json")
    assert r.exit_code == 0, r.stderr
    assert _last_json(r.stdout)["runs"] == out["runs"] and new.name not in r.stdout
    assert "missing" not in r.stderr and "duplicate" not in r.stderr
    # the rerun's own report: that run alone
    r = run_cli("--data-dir", data, "--reports-dir", tmp_path / "r", "report", new.name, "--json")
    assert r.exit_code == 0, r.stderr
    assert _last_json(r.stdout)["runs"] == [new.name]


def test_a_duplicate_index_is_called_a_duplicate_and_read_once(validation, tmp_path, run_cli):
    src, out = validation
    data = tmp_path / "d"
    shutil.copytree(src / "runs", data / "runs")
    runs = sorted((data / "runs").iterdir())
    copy = data / "runs" / (runs[-1].name[:-1] + "z")  # (sorts after the original: made later)
    shutil.copytree(runs[0], copy)
    r = run_cli("--data-dir", data, "--reports-dir", tmp_path / "r", "report", runs[0].name, "--json")
    assert r.exit_code == 0, r.stderr
    assert _last_json(r.stdout)["runs"] == out["runs"]
    (line,) = [ln for ln in r.stderr.splitlines() if "duplicate" in ln]
    assert f"duplicate index 0: 2 runs ({runs[0].name}, {copy.name}); the first that completed, {runs[0].name}, is read" in line
    assert "missing" not in r.stderr
    # a gap is called missing
    shutil.rmtree(copy)
    shutil.rmtree(runs[0])
    r = run_cli("--data-dir", data, "--reports-dir", tmp_path / "r", "report", runs[1].name, "--json")
    assert r.exit_code == 0, r.stderr
    assert "1 run missing from the sequence (indices [0])" in r.stderr and "duplicate" not in r.stderr


def _binary(run):
    (run / "run.toml").write_bytes(b"\x00\x01binary")


def _not_toml(run):
    (run / "run.toml").write_text("plan = [\n", encoding="utf-8")


def _other_protocol(run):
    meta = logs.read_meta(run)
    meta["protocol"] = "spring"
    logs.write_run_toml(run, meta)


def _no_plan(run):
    meta = logs.read_meta(run)
    del meta["plan"]
    logs.write_run_toml(run, meta)


def _bad_plan(run):
    _edit_plan(run, _set("device.backend", 7))


def _missing(run):
    (run / "run.toml").unlink()


@pytest.mark.parametrize("damage, why", [
    (_binary, "run.toml: run file: expected UTF-8 text"),
    (_not_toml, "run.toml: not valid TOML"),
    (_other_protocol, "a run of protocol 'spring', not 'mass'"),
    (_no_plan, "run.toml: no [plan] table"),
    (_bad_plan, "run.toml: [plan.device] key 'backend': expected a string, got 7"),
    (_missing, "run.toml: missing"),
])
def test_a_report_leaves_out_a_run_whose_run_toml_cannot_be_analysed(validation, tmp_path, run_cli, damage, why):
    """README "What a run's log guarantees": a damaged run breaks nothing; it is left out of
    the results with one warning and listed in report.toml (the report folder rebuilt here)."""
    src, out = validation
    data = tmp_path / "d"
    shutil.copytree(src / "runs", data / "runs")
    report = tmp_path / "report"
    shutil.copytree(out["report"], report)
    runs = sorted((data / "runs").iterdir())
    toml = (report / "report.toml").read_text(encoding="utf-8").replace(str((src / "runs").resolve()), str((data / "runs").resolve()))
    (report / "report.toml").write_text(toml, encoding="utf-8")
    damage(runs[0])
    r = run_cli("--data-dir", data, "report", report, "--json")
    assert r.exit_code == 0, r.stderr
    assert _last_json(r.stdout)["runs"] == [p.name for p in runs[1:]]
    (line,) = [ln for ln in r.stderr.splitlines() if runs[0].name in ln]
    assert line.startswith(f"munin: warning: run {runs[0].name}: ") and why in line and line.endswith("left out of the results")
    info = tomllib.loads((report / "report.toml").read_text(encoding="utf-8"))
    assert info["left_out"] == [str(runs[0].resolve())] and info["left_out_runs"][0]["run_id"] == runs[0].name
    assert why in info["left_out_runs"][0]["why"]
    # every run left out: one line, exit 2
    for run in runs[1:]:
        damage(run)
    r = run_cli("--data-dir", data, "report", report, "--out", tmp_path / "none")
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == f"munin: error: mass: no run left to analyse: all {len(runs)} were left out (warned above)"


def test_a_simulator_rerun_outside_the_stable_range_warns_and_runs(tmp_path, run_cli):
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "run-admittance", "--scenario", "push-x", "--duration", "0.2", "--kd", "0.01,100,20", "--no-report",
                "--json")
    assert r.exit_code == 0, r.stderr
    first = _last_json(r.stdout)["run_dir"]
    r = run_cli("--data-dir", d, "runs", "rerun", Path(first).name, "--json")
    assert r.exit_code == 0, r.stderr
    assert "munin: warning: gains outside the stable range: x: Md^-1 KDd = 500 above the maximum 250" in r.stderr
    again = _last_json(r.stdout)["run_dir"]
    assert logs.read_meta(again)["plan"]["labels"]["gain_warnings"] == ["x: Md^-1 KDd = 500 above the maximum 250"]


def test_a_hardware_rerun_goes_through_the_gain_guard(tmp_path, run_cli):
    """HW-1: a hardware plan whose gains are outside the stable range (here the device file's
    box; an active Z-width map the same way, as for run-admittance) is refused unless --force,
    before anything connects or is logged; forced, it runs (on the emulator), labelled forced."""
    from test_udp_emulator import _emulator, _hold, _home_record, emulator_info

    from munin_cli.model.params import load_device

    emu = _emulator(load_device(REPO_ROOT / "data" / "devices" / "munin.toml"), seed=31)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 0.3, "--yes", "--json")
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err + emulator_info(emu)
        run = Path(_last_json(out)["run_dir"])
        _edit_plan(run, _set("controller.kd", [0.005, 100.0, 20.0]))  # x: Md^-1 KDd = 333 > 250
        before = emu.counters.accepted
        r = run_cli("--data-dir", tmp_path, "runs", "rerun", run.name, "--yes")
        assert r.exit_code == 2, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert re.match(r"munin: error: --force: gains outside the stable range of .*munin\.toml \(\[control_limits\]\): "
                        r"x: Md\^-1 KDd = 333\.333 above the maximum 250 \(refused on hardware unless forced\)$", last), last
        assert len(list((tmp_path / "runs").iterdir())) == 1 and emu.counters.accepted == before  # nothing ran
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "runs", "rerun", run.name, "--force", "--yes", "--json"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
        assert p.returncode == 0, p.stderr + emulator_info(emu)
        assert "munin: warning: gains outside the stable range: x: Md^-1 KDd = 333.333 above the maximum 250" in p.stderr
    finally:
        emu.stop()
    labels = logs.read_meta(_last_json(p.stdout)["run_dir"])["plan"]["labels"]
    assert labels["forced"] is True and labels["gain_warnings"] == ["x: Md^-1 KDd = 333.333 above the maximum 250"]
