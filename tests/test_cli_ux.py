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
def _short_mass_protocol(tmp_path, duration_s: float = 2.0) -> Path:
    """4 runs (2 masses x 2 axes) of ``duration_s``; the Ctrl-C tests use longer runs, so that
    the runs left after the first are not over before the interrupt lands when this test
    process is starved on a loaded machine (a CI run beside real-time tests: once all four
    completed and the validation ended 0)."""
    from conftest import short_mass_protocol

    return short_mass_protocol(tmp_path, md_kg=(0.2, 1.0), duration_s=duration_s)


def test_a_non_terminal_validate_shows_progress_lines(run_cli, tmp_path, monkeypatch):
    from munin_cli import progress

    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # the test's validation is shorter than the 2 s of a real one
    monkeypatch.setattr(progress, "EVERY_S", 0.1)
    proto = _short_mass_protocol(tmp_path, duration_s=8.0)  # 2 s runs: with the compiled tick all 4 were over before a line was due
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


# ----------------------------------------------------------------------------- Ctrl-C
#: the Ctrl-C tests' run length [s of device time]: the interrupt must land while the runs
#: after the first still go. With 8 s runs (0.15-0.3 s of wall time each, compiled) the three
#: left were over within about a second, and a test process starved that long on a loaded
#: machine sent its Ctrl-C into the report (the campaign test failed once so); see also
#: :func:`_interrupt_mid_runs`
CTRL_C_RUN_S = 30.0


def _interrupt_after_runs(cmd, runs_dir: Path, n_complete: int, timeout_s: float = 240.0):
    """Start ``cmd`` in its own process group, send SIGINT to the group (as a terminal's
    Ctrl-C does, workers included) once ``n_complete`` runs completed; return (rc, stderr)."""
    import os
    import signal
    import subprocess
    import sys
    import time
    import tomllib

    # SIGINT as at a terminal: a test run started in the background by a non-interactive shell
    # has it ignored, and a child inherits that (Python then installs no KeyboardInterrupt)
    p = subprocess.Popen([sys.executable, "-m", "munin_cli", *map(str, cmd)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True, cwd=REPO_ROOT,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    try:
        while time.time() - t0 < timeout_s and p.poll() is None:
            done = 0
            for f in runs_dir.glob("*/run.toml") if runs_dir.is_dir() else []:
                try:
                    done += tomllib.loads(f.read_text()).get("end_reason") == "completed"
                except (OSError, tomllib.TOMLDecodeError):
                    pass
            if done >= n_complete:
                break
            time.sleep(0.05)
        assert p.poll() is None, "finished before it could be interrupted"
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return p.returncode, err


def _interrupt_mid_runs(make_cmd, base: Path, n_runs: int, attempts: int = 3):
    """:func:`_interrupt_after_runs` after the first of ``n_runs`` runs, in fresh data and
    reports folders ``make_cmd(d, r)``, until the Ctrl-C lands with runs still to go (a test
    process starved on a loaded machine may send it only after the last run, into the report:
    not the scenario; at most ``attempts`` times). Returns ``(rc, stderr, d, r)``."""
    import tomllib

    for attempt in range(attempts):
        d, r = base / f"try{attempt}" / "d", base / f"try{attempt}" / "r"
        try:
            rc, err = _interrupt_after_runs(make_cmd(d, r), d / "runs", 1)
        except AssertionError as exc:  # it finished before the Ctrl-C was sent: starved too
            if "finished before it could be interrupted" not in str(exc):
                raise
            rc, err = None, ""
        done = sum(tomllib.loads(f.read_text()).get("end_reason") == "completed" for f in (d / "runs").glob("*/run.toml"))
        if rc is not None and done < n_runs:
            return rc, err, d, r
        print(f"\nattempt {attempt + 1}: the Ctrl-C came after all {n_runs} runs (this machine starved the test): again")
    pytest.fail(f"the Ctrl-C came after all {n_runs} runs in {attempts} attempts")


def test_ctrl_c_in_validate_says_what_is_saved_and_resume_runs_only_the_rest(run_cli, tmp_path):
    import tomllib

    proto = _short_mass_protocol(tmp_path, duration_s=CTRL_C_RUN_S)
    rc, err, d, r = _interrupt_mid_runs(lambda d, r: ["--data-dir", d, "--reports-dir", r, "validate", "--protocol", "mass",
                                                      "--protocol-file", proto, "--workers", "1"], tmp_path, 4)
    assert rc == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("munin: interrupted: validate mass "), err
    assert " of 4 runs complete under " in last and "missing; no report written" in last and "--resume --id " in last, last
    assert "Traceback" not in err
    vid = last.split("--resume --id ")[1].split("`")[0]
    state = tomllib.loads((d / "validations" / f"{vid}.toml").read_text())
    assert state["status"] == "interrupted" and state["n_runs"] == 4
    kept = state["n_complete"]
    assert 1 <= kept < 4
    before = {p.name for p in (d / "runs").iterdir()}
    res = run_cli("--data-dir", d, "--reports-dir", r, "validate", "--protocol", "mass", "--resume", "--id", vid, "--workers", "1", "--json")
    assert res.exit_code == 0, res.stderr
    out = _json(res)
    assert out["validation"] == vid and len(out["runs"]) == 4
    assert Path(out["report"]).name == out["report_id"] == vid  # one id: the report folder is named after the validation
    new = {p.name for p in (d / "runs").iterdir()} - before
    assert len(new) == 4 - kept  # only the missing runs ran
    assert len(set(out["runs"]) & before) == kept
    assert tomllib.loads((d / "validations" / f"{vid}.toml").read_text())["status"] == "done"
    again = run_cli("--data-dir", d, "--reports-dir", r, "validate", "--protocol", "mass", "--resume", "--id", vid)
    assert again.exit_code == 2 and "is done" in again.stderr


def test_ctrl_c_in_identify_friction_counts_true_samples(tmp_path):
    import tomllib

    rc, err, d, _ = _interrupt_mid_runs(lambda d, r: ["--data-dir", d, "--reports-dir", r, "identify-friction"], tmp_path, 3)
    assert rc == 130, err
    last = err.strip().splitlines()[-1]
    done = sum(tomllib.loads(f.read_text())["end_reason"] == "completed" for f in (d / "runs").glob("*/run.toml"))
    assert done in (1, 2) and last.startswith(f"munin: interrupted: identify-friction: {done} of 3 runs complete"), err
    assert "no friction table was stored" in last and "done (" not in err
    if " samples (log " in last:  # the second run was cut in its loop (not between two runs): its true count
        cut = [p for p in (d / "runs").iterdir() if tomllib.loads((p / "run.toml").read_text())["end_reason"] == "interrupted"]
        meta = tomllib.loads((cut[0] / "run.toml").read_text())
        assert f"after {meta['n_samples']} of " in last and str(cut[0]) in last, (last, meta["n_samples"])
        assert meta["n_samples"] < 60000
    assert not (d / "friction").exists() or not any((d / "friction").iterdir())


def test_ctrl_c_in_a_campaign_marks_the_step_interrupted_and_resume_keeps_its_runs(run_cli, tmp_path):
    import json as _j
    import tomllib

    proto = _short_mass_protocol(tmp_path, duration_s=CTRL_C_RUN_S)
    text = (REPO_ROOT / "protocols" / "campaign.toml").read_text()
    text = text.replace('steps = ["friction", "observer", "step", "spring", "mass"]', 'steps = ["observer", "mass"]')
    for sec in ("friction", "step", "spring"):  # no settings for steps that do not run
        text = text.replace(f'[{sec}]\nprotocol_file = "protocols/{sec}.toml"\n', "")
    text = text.replace('"protocols/mass.toml"', _j.dumps(str(proto))).replace("seed = 0\n", "seed = 0\nrepeats = 1\n", 1)
    cfile = tmp_path / "campaign.toml"
    cfile.write_text(text)
    rc, err, d, r = _interrupt_mid_runs(lambda d, r: ["--data-dir", d, "--reports-dir", r, "campaign", cfile, "--workers", "1"],
                                        tmp_path, 4)
    assert rc == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("munin: interrupted: campaign ") and "steps done: observer" in last and "step 'mass' was interrupted" in last
    cid = last.split("--resume --id ")[1].split("`")[0]
    state = tomllib.loads((d / "campaigns" / cid / "state.toml").read_text())
    assert state["steps"]["observer"]["status"] == "done"
    assert state["steps"]["mass"]["status"] == "interrupted" and state["steps"]["mass"]["error"] == ""
    res = run_cli("--data-dir", d, "--reports-dir", r, "campaign", "--resume", "--id", cid, "--workers", "1", "--json")
    assert res.exit_code == 0, res.stderr
    assert _json(res)["complete"] is True
    metas = [tomllib.loads(p.read_text()) for p in (d / "runs").glob("*/run.toml")]
    assert sum(m["end_reason"] == "completed" for m in metas) == 4  # the runs done before Ctrl-C were kept


# ----------------------------------------------------------------------------- conventions
@pytest.mark.parametrize(
    "args, expected",
    [
        (("simulate", "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "x"),
         "munin: error: --duration: expected a number, got 'x' (see `munin simulate --help`)"),
        (("model", "show", "--pose", "0,0,0", "--no-such-option"), "munin: error: munin model show: No such option: --no-such-option"),
        (("model", "show"), "munin: error: munin model show: --pose: required, not given"),
        (("model", "show", "--pose"), "munin: error: --pose: expected a value after it"),
        (("nosuch",), "munin: error: no such command 'nosuch' (commands: "),
        (("validate", "--protocol", "mass", "--workers", "two"), "munin: error: --workers: expected an integer, got 'two'"),
        (("validate", "--protocol", "mass", "--device", "tcp://127.0.0.1:1"),
         "munin: error: --device: expected sim, a device file PATH or udp://HOST:PORT, got 'tcp://127.0.0.1:1'"),
        (("validate", "--protocol", "mass", "--protocol-file", "nope.toml"), "munin: error: --protocol-file: 'nope.toml': no such file"),
        (("identify-friction", "--protocol", "nope.toml"), "munin: error: --protocol: 'nope.toml': no such file"),
        (("place-observer", "--xy-hz", "900"), "munin: error: --xy-hz: expected a frequency between 0.01 Hz and the Nyquist frequency 500 Hz"),
        (("place-observer", "--filter-zeta", "0"), "munin: error: --filter-zeta: expected a damping ratio in (0, 10], got 0"),
        (("friction", "compare", "a", "b", "--floor", "-1"), "munin: error: --floor: expected a torque >= 0 in N m, got -1.0"),
        (("simulate", "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.01", "--tag", "a b"),
         "munin: error: --tag: expected letters, digits, '-' or '_', got 'a b'"),
        (("campaign", "nope.toml"), "munin: error: FILE: nope.toml: file not found"),
    ],
)
def test_every_error_is_one_line_naming_what_was_typed(run_cli, tmp_path, args, expected):
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", *args)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(expected), lines[0]
    assert "Usage:" not in r.stderr and "Traceback" not in r.stderr and "np.float" not in r.stderr


def test_version(run_cli):
    from munin_cli import __version__

    r = run_cli("--version")
    assert r.exit_code == 0 and r.stdout.strip() == f"munin {__version__}"


def test_completion_is_installable(run_cli):
    r = run_cli("--help")
    assert "--install-completion" in r.stdout and "--show-completion" in r.stdout


def test_global_options_before_or_after_the_command_and_from_the_environment(run_cli, tmp_path, monkeypatch):
    for where in ("before", "after", "env"):
        d = tmp_path / where
        if where == "before":
            r = run_cli("--data-dir", d / "d", "--reports-dir", d / "r", "model", "plot", "--points", "2", "--json")
        elif where == "after":
            r = run_cli("model", "plot", "--points", "2", "--reports-dir", d / "r", "--json", "--data-dir", d / "d")
        else:
            monkeypatch.setenv("MUNIN_DATA_DIR", str(d / "d"))
            monkeypatch.setenv("MUNIN_REPORTS_DIR", str(d / "r"))
            r = run_cli("model", "plot", "--points", "2", "--json")
        assert r.exit_code == 0, (where, r.stderr)
        assert all(Path(f).parent == d / "r" / "model" for f in _json(r)["figures"]), where
        r = run_cli("friction", "list", "--data-dir", d / "d") if where != "env" else run_cli("friction", "list")
        assert r.stdout.strip() == f"no friction tables in {d / 'd' / 'friction'}", (where, r.stdout)


def test_flags_show_no_value_in_help(run_cli):
    import typer

    from munin_cli.cli import app

    def walk(cmd, path=()):
        yield path, cmd
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            yield from walk(sub, path + (name,))

    for path, cmd in walk(typer.main.get_command(app)):
        r = run_cli(*path, "--help")
        assert r.exit_code == 0, path
        assert "<bool>" not in r.stdout, (path, r.stdout)


def test_simulate_help_does_not_offer_the_hardware(run_cli):
    # simulate refuses udp:// (exit 2), but its --help offered 'udp://HOST:PORT (hardware; device
    # file from --device-file)' and '--device-file: Device file to use with a udp:// device'
    r = run_cli("simulate", "--help")
    assert r.exit_code == 0
    text = " ".join(r.stdout.replace("│", " ").split())
    assert "hardware; device file from --device-file" not in text and "to use with a udp:// device" not in text
    assert "udp:// address is refused" in text
    r = run_cli("simulate", "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.01", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2 and "--device: simulate runs the simulator only" in r.stderr


def test_json_prints_exactly_one_object_on_stdout(run_cli, fresh_lab, tmp_path):
    d, base = fresh_lab
    table = _json(run_cli(*base, "friction", "list", "--json"))["tables"][0]["id"]
    cmds = [
        ("model", "show", "--pose", "0,0.01,0", "--pdot", "0,0.1,0", "--json"),
        ("model", "plot", "--points", "2", "--json"),
        ("simulate", "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.05", "--json"),
        ("run-admittance", "--scenario", "push-x", "--duration", "0.1", "--json"),
        ("place-observer", "--name", "json-check", "--no-activate", "--json"),
        ("friction", "list", "--json"),
        ("friction", "compare", table, table, "--json"),
        ("validate", "--protocol", "mass", "--protocol-file", _short_mass_protocol(tmp_path), "--workers", "1", "--json"),
        ("campaign", "list", "--json"),
        ("runs", "list", "--json"),
        ("emulate-device", "--bind", "127.0.0.1:0", "--duration", "0.2", "--json"),
    ]
    for args in cmds:
        r = run_cli(*base, *args)
        assert r.exit_code == 0, (args, r.stderr)
        out = _json(r)
        assert isinstance(out, dict) and out, args


# ----------------------------------------------------------------------------- hardware
@pytest.fixture
def emulator():
    from munin_cli.device.emulator import DeviceEmulator
    from munin_cli.model.params import load_device

    emu = DeviceEmulator(load_device(REPO_ROOT / "data" / "devices" / "munin.toml"), seed=3, watchdog_s=0.2).start()
    try:
        yield emu
    finally:
        emu.stop()


@pytest.mark.parametrize("cmd", [("hold", "--duration", "0.5", "--yes"),
                                 ("run-admittance", "--md", "6.39e-5,0.2,0.2", "--kd", "0.0023,11.3,11.3", "--kp", "0.085,640,640",
                                  "--duration", "0.5", "--yes", "--no-report")])
def test_a_session_that_needs_homing_refuses_before_logging_anything(run_cli, tmp_path, emulator, cmd):
    url = emulator.url
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", *cmd, "--device", url)
    assert r.exit_code == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith(f"munin: error: {url} is not homed: no homing record"), r.stderr
    assert f"`munin home --device {url}`" in lines[-1] and "nothing was run or logged" in lines[-1]
    runs = tmp_path / "d" / "runs"
    assert not runs.exists() or not any(runs.iterdir())  # no empty run with jitter nan/nan/nan


def _short_step_protocol(tmp_path) -> Path:
    """The step protocol cut to the x axis' grid of full-controller runs (a few short runs)."""
    text = (REPO_ROOT / "protocols" / "step.toml").read_text(encoding="utf-8")
    text = text.replace('axes = ["theta", "x", "y"]', 'axes = ["x"]').replace("duration_s = 1.5 ", "duration_s = 0.6 ")
    text = text.replace("kpd_scales = [1.0, 0.2, 0.01]", "kpd_scales = []").replace(
        'variants = ["full", "no_mass", "no_mass_no_friction"]', 'variants = ["full"]')
    p = tmp_path / "step_hw.toml"
    p.write_text(text, encoding="utf-8")
    return p


class _Stdin:
    """A stdin with an answer typed at a terminal (``tty``) or piped in."""

    def __init__(self, text: str, tty: bool):
        import io

        self._io, self._tty = io.StringIO(text), tty

    def isatty(self) -> bool:
        return self._tty

    def readline(self) -> str:
        return self._io.readline()


def test_a_hardware_validation_refused_before_its_first_run_leaves_no_state(run_cli, tmp_path, emulator, monkeypatch):
    """A validation that is refused before any motion (not homed; no terminal to ask on and no
    --yes; the operator answers no) ends with its one refusal line, shows no operator
    instruction for a run that never happens (a question is asked after the first run's
    instruction: what to set up is what the answer rests on), and leaves no validation state behind: it used
    to leave one marked failed, which a later --resume picked up as the newest unfinished
    validation. A resumed validation refused so keeps its state as it was."""
    import sys
    import tomllib

    from test_udp_emulator import _home_record

    d, url = tmp_path / "d", emulator.url
    base = ("--data-dir", d, "--reports-dir", tmp_path / "r", "validate", "--protocol", "step", "--protocol-file",
            _short_step_protocol(tmp_path), "--device", url)

    def last_line(res):  # (at a terminal the typed answer ends the question's line)
        return res.stderr.split("[y/N] ")[-1].strip().splitlines()[-1]

    def nothing_left(res, asked: bool = False):
        states = sorted((d / "validations").glob("*.toml")) if (d / "validations").exists() else []
        assert states == [], [s.read_text() for s in states]
        assert not (d / "runs").exists() or not any((d / "runs").iterdir())
        if asked:  # the first run's instruction (what to set up) comes before the question it is the basis of
            assert 0 <= res.stderr.find("munin: operator: segment ") < res.stderr.find("Proceed? [y/N]"), res.stderr
            assert res.stderr.count("munin: operator:") == 1, res.stderr
        else:  # a refusal that needs no answer: no instruction for a run that does not happen
            assert "operator:" not in res.stderr, res.stderr
        assert last_line(res).startswith("munin: error: "), res.stderr

    r = run_cli(*base, "--yes")  # not homed
    assert r.exit_code == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"munin: error: {url} is not homed: no homing record"), r.stderr
    nothing_left(r)

    _home_record(d, emulator)
    monkeypatch.setattr(sys, "stdin", _Stdin("", tty=False))  # no terminal, no --yes: a usage refusal
    r = run_cli(*base)
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("munin: error: --yes: about to run the step validation"), r.stderr
    nothing_left(r)

    monkeypatch.setattr(sys, "stdin", _Stdin("n\n", tty=True))  # the operator declines
    r = run_cli(*base)
    assert r.exit_code == 130, r.stderr  # the operator's no, as every decline (errors.Declined)
    assert "Proceed? [y/N]" in r.stderr
    assert last_line(r) == f"munin: error: motors not enabled on {url}: not confirmed; nothing was run or logged", r.stderr
    nothing_left(r, asked=True)

    r = run_cli(*base, "--resume")  # nothing for --resume to trip over
    assert r.exit_code == 2 and "no unfinished step validation" in r.stderr, r.stderr

    # a resumed validation refused before its first run: its state as it was, not 'failed'
    from munin_cli.jobs.validation import _write_state

    old = {"validation": "20260101T000000Z-step-ab12", "protocol": "step", "status": "interrupted",
           "protocol_file": str((tmp_path / "step_hw.toml").resolve()), "profile": "realistic", "seed": 0, "repeats": 1, "tag": "",
           "observer": "", "friction_table": "", "backend": "udp", "device_file": "munin.toml", "n_runs": 3, "n_complete": 0,
           "started_utc": "2026-01-01T00:00:00Z", "interrupted_utc": "2026-01-01T00:01:00Z"}
    path = _write_state(d, old)
    text = path.read_text()
    monkeypatch.setattr(sys, "stdin", _Stdin("n\n", tty=True))
    r = run_cli(*base[:-4], "--device", url, "--resume")
    assert r.exit_code == 130 and "not confirmed" in r.stderr, r.stderr
    assert path.read_text() == text and tomllib.loads(text)["status"] == "interrupted"


def test_a_reply_timeout_stop_says_what_to_check(run_cli, tmp_path):
    from test_udp_emulator import _home_record, relaxed_device_file

    from munin_cli.device.emulator import DeviceEmulator, Faults
    from munin_cli.model.params import load_device

    d = tmp_path / "d"
    relaxed_device_file(d, 0.2)
    emu = DeviceEmulator(load_device(REPO_ROOT / "data" / "devices" / "munin.toml"), seed=3, watchdog_s=0.2,
                         faults=Faults(disconnect_after_s=1.0)).start()
    try:
        _home_record(d, emu)
        r = run_cli("--data-dir", d, "hold", "--device", emu.url, "--duration", "5", "--yes")
    finally:
        emu.stop()
    assert r.exit_code == 1, r.stderr
    text = r.stderr
    assert "device_fault" in text and "safety.reply_timeout_s" in text and "munin hold" in text, text


def test_bracketed_words_in_help_are_shown(run_cli):
    """Help texts are plain text: a lowercase bracketed word (``[kg]``, ``[plan]``,
    ``'.[cluster]'``) was read as rich markup and vanished from --help; and a command's first
    paragraph shows as one line in its group's list (not broken where the docstring wraps)."""
    import re

    import typer

    from munin_cli.cli import app

    def walk(cmd, path=()):
        yield path, cmd
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            yield from walk(sub, path + (name,))

    seen = 0
    for path, cmd in walk(typer.main.get_command(app)):
        texts = [p.help for p in cmd.params if isinstance(getattr(p, "help", None), str)] + [cmd.help or ""]
        words = {w for t in texts for w in re.findall(r"\[[a-z#/@][^\[\]\s]*\]", t)}
        if not words:
            continue
        out = " ".join(run_cli(*path, "--help").stdout.split())
        for w in words:
            seen += 1
            assert w in out, (path, w)
    assert seen >= 4  # [kg], [s], [plan], [cluster], ...
    top = " ".join(run_cli("--help").stdout.replace("│", " ").split())
    assert "store them as the active observer, and print" in top


def test_validate_friction_table_none_runs_without_compensation(run_cli, tmp_path):
    """`validate --friction-table none` (e.g. on the ideal profile, which has no friction):
    the runs' plans name no table and no warning says one is missing; an unknown id is exit 2;
    without the option the active table compensates."""
    import tomllib

    import numpy as np
    import pandas as pd

    from munin_cli import friction_store

    d, r = tmp_path / "d", tmp_path / "r"
    v = np.array([-1.0, -0.5, -0.1, 0.1, 0.5, 1.0])
    rows = pd.DataFrame([{"joint": j, "velocity_rad_s": a, "torque_Nm": 0.015 * np.sign(a), "spread_Nm": 1e-4, "kept": True}
                         for j in (1, 2, 3, 4) for a in v])
    st = friction_store.save_table(d / "friction", rows, {"device": {"name": "Munin"}}, tag="t")
    friction_store.activate(d / "friction", st.id)
    proto = _short_mass_protocol(tmp_path, duration_s=1.0)

    def plans_tables(res):
        return {tomllib.loads((d / "runs" / rid / "run.toml").read_text())["plan"].get("friction_table", "") for rid in res["runs"]}

    base = ("--data-dir", d, "--reports-dir", r, "validate", "--protocol", "mass", "--protocol-file", proto, "--workers", "1")
    res = run_cli(*base, "--friction-table", "none", "--json")
    assert res.exit_code == 0, res.stderr
    out = _json(res)
    assert out["friction_table"] in ("", None) and plans_tables(out) == {""}
    human = run_cli(*base, "--friction-table", "none")
    assert human.exit_code == 0 and "no active friction table" not in human.stderr + human.stdout, human.stderr
    res = run_cli(*base, "--json")
    assert res.exit_code == 0, res.stderr
    assert plans_tables(_json(res)) == {st.id}
    bad = run_cli(*base, "--friction-table", "nosuch")
    assert bad.exit_code == 2 and "nosuch" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def test_friction_list_columns_line_up(run_cli, tmp_path):
    import numpy as np
    import pandas as pd

    from munin_cli import friction_store

    v = np.array([-1.0, -0.5, -0.1, 0.1, 0.5, 1.0])
    rows = pd.DataFrame([{"joint": j, "velocity_rad_s": a, "torque_Nm": 0.015 * np.sign(a), "spread_Nm": 1e-4, "kept": True}
                         for j in (1, 2, 3, 4) for a in v])
    fdir = tmp_path / "d" / "friction"
    friction_store.save_table(fdir, rows, {"device": {"name": "Munin"}, "profile": "cable-replaced"}, tag="long-tag")
    friction_store.save_table(fdir, rows[rows.joint <= 2], {"device": {"name": "Munin"}}, tag="t")
    r = run_cli("--data-dir", tmp_path / "d", "friction", "list")
    assert r.exit_code == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 2
    assert len({ln.index("joints") for ln in lines}) == 1 and len({ln.index("device ") for ln in lines}) == 1, lines


def test_hardware_friction_without_a_terminal_or_yes_is_exit_2(run_cli, tmp_path):
    """identify-friction on hardware with no terminal to confirm on and no --yes: exit 2 and one
    line saying to give --yes, as every other hardware confirmation (it read an empty stdin as
    an interruption: exit 130)."""
    r = run_cli("--data-dir", tmp_path / "d", "identify-friction", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2, (r.exit_code, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("munin: error: --yes:") and "give --yes" in line and "second links" in line, r.stderr


def test_run_admittance_says_when_compensation_has_no_table(run_cli, tmp_path):
    """Friction compensation on (the default) with no active table: run-admittance warns, as
    validate does (its report said 'friction compensation True ... friction table: (none)')."""
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "0.2", "--no-report")
    assert r.exit_code == 0, r.stderr
    assert "munin: warning: no active friction table: the run has no friction compensation" in r.stderr, r.stderr
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "0.2", "--no-report", "--no-friction-compensation")
    assert r.exit_code == 0 and "no active friction table" not in r.stderr, r.stderr
    # and its report says what ran: no compensation, though it was asked for
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "0.2", "--json")
    assert r.exit_code == 0, r.stderr
    import json

    md = (Path(json.loads(r.stdout.strip().splitlines()[-1])["report"]) / "report.md").read_text()
    assert "friction compensation False (asked for, but no friction table was active)" in md, md


def test_a_hardware_validation_summary_counts_device_time_not_simulated_time(capsys):
    """On a udp:// device the last line said '9.8 s simulated in 16.1 s' (run-admittance says
    'on the device')."""
    import pandas as pd

    from munin_cli.commands.validate import _print_human

    cols = ["axis", "group", "kpd", "zeta", "variant", "overshoot_pct", "settling_s", "steady_error", "cross_coupling_peak",
            "saturated_pct", "rms_from_ideal"]
    out = {"protocol": "step", "tables": {"steps": pd.DataFrame(columns=cols)}, "runs": ["a", "b"], "simulated_s": 9.8,
           "wall_s": 16.1, "report": "R", "friction_table": "t"}
    for hardware, words in ((True, "9.8 s on the device in 16.1 s"), (False, "9.8 s simulated in 16.1 s")):
        _print_human(out, hardware=hardware)
        assert capsys.readouterr().out.splitlines()[-1] == f"2 runs, {words}; report in R"


def test_a_pose_outside_the_workspace_is_one_message_whoever_gives_it(run_cli, tmp_path):
    """--pose (simulate), --ref (run-admittance) and a scenario's start_pose: one form,
    naming what was given, the device file, the workspace and the value (it was three)."""
    sc = tmp_path / "far.toml"
    sc.write_text("duration_s = 0.1\nstart_pose = [0.0, 0.5, 0.0]\n[gains]\nmd = [1, 1, 1]\n")
    cases = [
        (("simulate", "--pose", "0,0.5,0", "--currents", "0,0,0,0", "--duration", "0.01"), "--pose: expected a pose"),
        (("run-admittance", "--md", "1,1,1", "--ref", "0,0.5,0", "--duration", "0.1"), "--ref: expected a reference pose"),
        (("run-admittance", "--scenario", str(sc)), f"{sc}: key 'start_pose': expected a start pose"),
    ]
    for args, head in cases:
        r = run_cli(*args)
        assert r.exit_code == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"munin: error: {head} inside the workspace of "), lines
        assert lines[0].endswith("(theta [-0.8, 0.8] rad, x [-0.06, 0.06] m, y [-0.06, 0.06] m), got [0.0, 0.5, 0.0]"), lines[0]


def test_munin_home_without_a_terminal_and_without_yes_is_one_line_before_anything(run_cli, tmp_path):
    """It said 'locating the handle', connected (the wire version warning), and only then
    refused: three lines for a refusal that needs no device, which identify-friction and a
    hardware campaign give first and alone."""
    r = run_cli("--data-dir", tmp_path / "d", "home", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(
        "munin: error: --yes: about to home (motors on, at most 0.35 A per motor) on udp://127.0.0.1:9 and there is no terminal"), r.stderr
    assert r.stdout == "" and not (tmp_path / "d" / "runs").exists()


def test_hold_and_home_print_their_summary_on_stdout(run_cli, tmp_path, monkeypatch):
    """`munin hold` and `munin home` printed their human summary on stderr, stdout empty
    (results go to stdout, README "CLI conventions"); with --json stdout is the one object and
    the summary stays on stderr. (The jobs are stand-ins: no device here.)"""
    from munin_cli.commands import hardware as ch

    hold_out = {"exit_code": 0, "end_reason": "completed", "n_samples": 1000, "detail": "", "run_dir": "RUN", "address": "h:1",
                "timing": {"ticks": 1000, "jitter_p50_s": 1e-6, "jitter_p99_s": 2e-6, "jitter_max_s": 3e-6, "compute_p50_s": 1e-5,
                           "compute_p99_s": 2e-5, "compute_max_s": 3e-5, "missed_deadlines": 0},
                "link": {"lost": 0, "late": 0, "stale": 0},
                "fitness": {"fit": True, "jitter_p99_s": 2e-6, "jitter_max_s": 3e-6, "missed_fraction": 0.0, "ticks": 1000}}
    home_out = {"offsets_rad": [0.1, 0.2, 0.3, 0.4], "bar_residual_m": 1e-6, "duration_s": 30.0, "path": "HOMING"}
    monkeypatch.setattr(ch, "hold_session", lambda *a, **k: dict(hold_out))
    monkeypatch.setattr(ch, "home_device", lambda *a, **k: dict(home_out))
    base = ("--data-dir", tmp_path / "d")
    r = run_cli(*base, "hold", "--device", "udp://127.0.0.1:9", "--yes")
    assert r.exit_code == 0 and r.stderr == "", r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("hold: 1000 ticks") and lines[1].startswith("hold: fit for hardware sessions: yes"), r.stdout
    assert lines[-1] == "hold: completed after 1000 samples; log RUN", r.stdout
    r = run_cli(*base, "home", "--device", "udp://127.0.0.1:9", "--yes")
    assert r.exit_code == 0 and r.stderr == "", r.stderr
    assert r.stdout.startswith("home: offsets [+0.10000, +0.20000, +0.30000, +0.40000] rad") and r.stdout.count("\n") == 1, r.stdout
    for cmd in ("hold", "home"):
        r = run_cli(*base, cmd, "--device", "udp://127.0.0.1:9", "--yes", "--json")
        assert r.exit_code == 0 and isinstance(json.loads(r.stdout), dict) and f"{cmd}: " in r.stderr, (r.stdout, r.stderr)


def test_hold_home_and_emulate_device_small_messages(run_cli, tmp_path):
    """hold --help offered 'or sim' (refused); hold --duration 1e9 said 'expected a duration > 0'
    (its own check, below the engine's (0, 86400] one); Ctrl-C at the motors question was a bare
    'munin: interrupted'; home said 'locating the handle' before the question (and before a
    connection that failed); emulate-device --key-file with a missing file did not name the option."""
    import io
    from types import SimpleNamespace

    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.device.factory import confirm_enable
    from munin_cli.device.udp_client import DeviceTimeout
    from munin_cli.jobs.hardware import home_device
    from munin_cli.jobs.interrupts import Interrupted

    r = run_cli("hold", "--help")
    assert r.exit_code == 0 and "udp://HOST:PORT" in r.stdout and "or sim" not in r.stdout, r.stdout
    for d in ("1e9", "500000", "86401"):
        r = run_cli("--data-dir", tmp_path / "d", "hold", "--device", "udp://127.0.0.1:9", "--duration", d, "--yes")
        assert r.exit_code == 2 and r.stderr.startswith("munin: error: --duration: expected a duration in (0, 86400] s"), r.stderr

    class CtrlC(io.StringIO):
        def isatty(self):
            return True

        def readline(self, *a):
            raise KeyboardInterrupt

    with pytest.raises(Interrupted, match=r"^motors not enabled on udp://h:1: interrupted at the question; nothing was run or logged$"):
        confirm_enable(SimpleNamespace(url="udp://h:1", lockstep=False), False, stream=CtrlC())
    said = []
    c = Context(data_dir=tmp_path / "d", reports_dir=tmp_path / "r")
    with pytest.raises(DeviceTimeout):
        home_device(resolve_device("udp://127.0.0.1:9", None, c), c.data_dir, yes=True, progress=said.append)
    assert said == [], said
    r = run_cli("--data-dir", tmp_path / "d", "emulate-device", "--key-file", tmp_path / "none.key")
    assert r.exit_code == 2 and r.stderr == f"munin: error: --key-file: {tmp_path / 'none.key'}: key file not found\n", r.stderr


def test_munin_report_from_a_run_names_the_report_after_its_validation(run_cli, tmp_path):
    """`munin report RUN` wrote <UTC>-<protocol>-regen, a third id beside the validation's and
    its report's (one id since the report folder is named after the validation), and left the
    unfinished <validation id> folder that its error message sends the user here to rebuild."""
    import shutil

    from conftest import short_mass_protocol

    pf = short_mass_protocol(tmp_path, md_kg=(1.0,), duration_s=1.0)
    d, r = tmp_path / "d", tmp_path / "r"
    res = run_cli("--data-dir", d, "--reports-dir", r, "validate", "--protocol", "mass", "--protocol-file", pf, "--workers", "1", "--json")
    assert res.exit_code == 0, res.stderr
    out = _json(res)
    vid = out["validation"]
    res = run_cli("--data-dir", d, "--reports-dir", r, "report", out["runs"][0], "--json")
    assert res.exit_code == 0, res.stderr
    assert Path(_json(res)["report"]) == r / f"{vid}-2"  # beside the finished report, never over it
    # a report whose build was cut (no report.toml): rebuilt in the validation's folder
    shutil.rmtree(r / f"{vid}-2")
    (r / vid / "report.toml").unlink()
    res = run_cli("--data-dir", d, "--reports-dir", r, "report", out["runs"][0], "--json")
    assert res.exit_code == 0, res.stderr
    assert Path(_json(res)["report"]) == r / vid and (r / vid / "report.toml").is_file()
    assert sorted(p.name for p in r.iterdir()) == [vid]


def test_simulator_only_options_given_with_a_hardware_device_are_named_in_a_warning(run_cli, tmp_path):
    """validate and campaign on a udp:// device: --profile, --seed, --workers, --scheduler
    drive the simulator only; given, they are named in one warning (they were accepted and
    ignored in silence); left at their defaults, nothing is said. (No device answers at the
    address: the command then stops on the link, after the warning.)"""
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r")
    r = run_cli(*base, "validate", "--protocol", "spring", "--device", "udp://127.0.0.1:9", "--yes", "--profile", "ideal",
                "--workers", "2", "--seed", "3")
    warns = [ln for ln in r.stderr.splitlines() if ln.startswith("munin: warning: --")]
    assert warns == ["munin: warning: --profile, --seed, --workers: go with the simulator; ignored on udp://127.0.0.1:9 "
                     "(hardware runs are made here, one at a time, on the device itself)"], r.stderr
    r = run_cli(*base, "validate", "--protocol", "spring", "--device", "udp://127.0.0.1:9", "--yes")
    assert not [ln for ln in r.stderr.splitlines() if "go with the simulator" in ln or "goes with the simulator" in ln], r.stderr
    r = run_cli(*base, "campaign", "--device", "udp://127.0.0.1:9", "--yes", "--workers", "2")
    assert "munin: warning: --workers: goes with the simulator; ignored on udp://127.0.0.1:9" in r.stderr, r.stderr


def test_scheduler_given_with_a_hardware_device_is_ignored_as_its_warning_says(run_cli, tmp_path):
    """--scheduler on a hardware validation, campaign or explore-limits: warned "ignored", then
    the command connected to the Dask scheduler anyway and failed on it after 10 s (exit 2).
    Now no executor is made on hardware: the command goes on to the device (none answers at
    the address here: it stops on the link, exit 1)."""
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r")
    sched = ("--scheduler", "tcp://127.0.0.1:9")
    for args in (("validate", "--protocol", "step", "--device", "udp://127.0.0.1:9", "--yes", *sched),
                 ("campaign", "--device", "udp://127.0.0.1:9", "--yes", "--max-steps", "1", *sched),
                 ("explore-limits", "--device", "udp://127.0.0.1:9", "--yes", *sched)):
        r = run_cli(*base, *args)
        assert "munin: warning: --scheduler: goes with the simulator; ignored on udp://127.0.0.1:9" in r.stderr, (args, r.stderr)
        assert "Dask" not in r.stderr and "error: --scheduler" not in r.stderr, (args, r.stderr)
        assert r.exit_code != 0 and r.stderr.strip().splitlines()[-1].startswith("munin: error:"), (args, r.stderr)


def test_the_way_to_go_on_after_an_interrupted_hardware_job_names_the_device(tmp_path, monkeypatch):
    """Ctrl-C in a hardware validation or friction identification: the command to go on with
    lacked --device udp://HOST:PORT (the validation's resume was then refused, the friction
    command would have identified the simulator's friction); the resume refusal said 'ran on
    udp, not sim' without the address. A resume given --friction-table none said "not ''"."""
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.jobs import friction as jf
    from munin_cli.jobs import validation as jv
    from munin_cli.errors import InputError
    from munin_cli.jobs.interrupts import Interrupted

    c = Context(data_dir=tmp_path / "d", reports_dir=tmp_path / "r")
    spec = resolve_device("udp://127.0.0.1:9", None, c)

    def cut(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(jv, "_run_and_report", cut)
    with pytest.raises(Interrupted) as exc:
        jv.run_validation("step", spec.params, c.data_dir, c.reports_dir, backend="udp", device_spec=spec, yes=True, progress=False)
    vid = jv.find_resumable(c.data_dir, "step")["validation"]
    assert f"go on with `munin validate --protocol step --resume --id {vid} --device udp://127.0.0.1:9`" in str(exc.value)
    with pytest.raises(InputError, match=f"^device: validation {vid} ran on udp://127.0.0.1:9, not the simulator$"):
        jv.run_validation("step", spec.params, c.data_dir, c.reports_dir, resume=vid, progress=False)
    jv._write_state(c.data_dir, {**jv.find_resumable(c.data_dir, "step"), "friction_table": "20261224T000000Z-fr"})
    with pytest.raises(InputError, match="runs with friction_table '20261224T000000Z-fr', not 'none' "):
        jv.run_validation("step", spec.params, c.data_dir, c.reports_dir, resume=vid, friction_table="", backend="udp",
                          device_spec=spec, progress=False)
    import munin_cli.engine

    monkeypatch.setattr(munin_cli.engine, "execute", cut)
    with pytest.raises(Interrupted) as exc:
        jf.identify_friction(c, spec, REPO_ROOT / "protocols" / "friction.toml", confirm=lambda _q: True, progress=False)
    assert "run `munin identify-friction --device udp://127.0.0.1:9` again for a table" in str(exc.value), str(exc.value)


def test_counts_in_summary_lines_agree_with_their_number(capsys):
    """'1 runs' and '1 steps' were printed when a validation had one run or a campaign ran
    one step; the summary lines count through progress.count."""
    import pandas as pd

    from munin_cli.commands.validate import _print_human
    from munin_cli.progress import count

    assert (count(1, "run"), count(0, "run"), count(2, "step"), count(1, "seed")) == ("1 run", "0 runs", "2 steps", "1 seed")
    cols = ["axis", "group", "kpd", "zeta", "variant", "overshoot_pct", "settling_s", "steady_error", "cross_coupling_peak",
            "saturated_pct", "rms_from_ideal"]
    out = {"protocol": "step", "tables": {"steps": pd.DataFrame(columns=cols)}, "runs": ["a"], "simulated_s": 1.5,
           "wall_s": 2.0, "report": "R", "friction_table": "t"}
    _print_human(out, hardware=False)
    assert capsys.readouterr().out.splitlines()[-1] == "1 run, 1.5 s simulated in 2.0 s; report in R"


def test_a_hardware_campaign_refused_before_its_first_run_leaves_no_state(run_cli, tmp_path, emulator):
    """A campaign on a device that is not homed was refused ('nothing was run or logged') and
    left an unfinished campaign (its step 'failed', NotHomed) for `campaign list` and
    `--resume`; as a validation refused so, it leaves none. A resumed one keeps its state as it was."""
    import tomllib

    d, url = tmp_path / "d", emulator.url
    cfile = tmp_path / "c.toml"
    cfile.write_text(f'steps = ["step"]\nbaseline = "none"\nrepeats = 1\n[step]\nprotocol_file = "{_short_step_protocol(tmp_path)}"\n')
    base = ("--data-dir", d, "--reports-dir", tmp_path / "r", "campaign")
    r = run_cli(*base, cfile, "--device", url, "--yes", "--max-steps", "1")
    assert r.exit_code == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"munin: error: {url} is not homed: "), r.stderr
    assert not (d / "campaigns").exists() or not any((d / "campaigns").iterdir())
    r = run_cli(*base, "--resume", "--device", url, "--yes")
    assert r.exit_code == 2 and "no unfinished campaign" in r.stderr, r.stderr

    from munin_cli.protocols import campaign as pc

    cdir, state = pc.new_campaign(d, pc.load_config(cfile), backend="udp")
    state["steps"]["step"] = {"status": "interrupted", "error": "", "wall_s": 1.0}
    pc.write_state(cdir, state)
    text = (cdir / pc.STATE_FILE).read_text()
    r = run_cli(*base, "--resume", "--id", state["campaign_id"], "--device", url, "--yes")
    assert r.exit_code == 1 and "is not homed" in r.stderr, r.stderr
    assert (cdir / pc.STATE_FILE).read_text() == text and tomllib.loads(text)["steps"]["step"]["status"] == "interrupted"


def test_a_resumed_validation_says_how_many_runs_it_ran_and_kept(capsys):
    """After `validate --resume` ran 7 of 36 runs, stdout said '36 runs, 54.0 s simulated in
    6.1 s' (all the validation's runs and seconds, in the time of 7) while the progress said
    '7 runs (29 kept from before)'."""
    import pandas as pd

    from munin_cli.commands.validate import _print_human

    cols = ["axis", "group", "kpd", "zeta", "variant", "overshoot_pct", "settling_s", "steady_error", "cross_coupling_peak",
            "saturated_pct", "rms_from_ideal"]
    out = {"protocol": "step", "tables": {"steps": pd.DataFrame(columns=cols)}, "runs": [f"r{k}" for k in range(36)],
           "simulated_s": 54.0, "n_kept": 29, "run_now_s": 10.5, "wall_s": 6.1, "report": "R", "friction_table": "t"}
    _print_human(out, hardware=False)
    assert capsys.readouterr().out.splitlines()[-1] == "36 runs (7 run now, 29 kept from before), 10.5 s simulated in 6.1 s; report in R"


def test_a_gain_out_of_its_physical_range_is_one_error_without_a_stable_range_warning(run_cli, tmp_path):
    """KPd = 1e7 N/m in x: a 'gains outside the stable range' warning came first, then the
    error refusing the value; the range check now comes before the stable-range guard."""
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "0.5", "--no-report", "--md", "6e-5,0.2,0.2", "--kd", "0.002,11,11", "--kp", "0.08,1e7,640")
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("munin:")]
    assert len(lines) == 1 and lines[0].startswith("munin: error: --kp: expected a desired stiffness"), r.stderr
