"""Bandwidth protocol (issue 14): the measured response of every design's force estimate to the
simulator's true wrench (H1 over whole multisine periods) agrees with the predicted G(jw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from munin_cli.control import observer_store
from munin_cli.control.designs import make_design
from munin_cli.protocols import bandwidth as bw
from munin_cli.protocols.common import load_runs
from munin_cli.sim.environment import MultisineWrench, multisine_lines

REPO = Path(__file__).resolve().parents[1]
DESIGNS = {
    "thesis": {},
    "momentum-virtual": {"estimator": "momentum", "law": "virtual", "xy_hz": 40.0, "zeta": 0.7},
    "kalman": {"estimator": "kalman"},
    "kalman-virtual": {"estimator": "kalman", "law": "virtual"},
}


def test_multisine_lines_and_rms():
    f, ph = multisine_lines(0.2, 50.0, 10.0, 40)
    assert min(f) >= 0.2 - 1e-12 and max(f) <= 50.0 + 1e-12
    assert all(abs(v * 10.0 - round(v * 10.0)) < 1e-9 for v in f)  # on the period's grid
    assert {1.0, 5.0, 10.0} <= set(f) and len(set(f)) == len(f)
    w = MultisineWrench((0.0, 1.5, 0.0), 0.2, 50.0, 10.0, 40)
    t = np.arange(0, 10.0, 1e-3)
    x = np.array([w.wrench(v)[1] for v in t])
    assert abs(np.sqrt(np.mean(x**2)) - 1.5) < 1e-6
    X = np.fft.rfft(x)
    k = np.rint(np.array(f) * 10.0).astype(int)
    assert np.sum(np.abs(X[k]) ** 2) / np.sum(np.abs(X) ** 2) > 1 - 1e-9  # energy only on the lines


def test_hardware_refuses_with_one_line(munin_device, tmp_path):
    from munin_cli.errors import InputError
    from munin_cli.jobs.bandwidth import run_bandwidth

    with pytest.raises(InputError) as e:
        run_bandwidth(munin_device, tmp_path, tmp_path, backend="udp")
    assert "\n" not in str(e.value) and "simulator" in str(e.value)


@pytest.fixture(scope="module")
def short_file(tmp_path_factory):
    """Other values than the default protocol file: x only, 2 periods of 8 s, another admittance."""
    p = tmp_path_factory.mktemp("bw") / "bandwidth_short.toml"
    p.write_text((REPO / "protocols" / "bandwidth.toml").read_text().replace('axes = ["x", "y"]', 'axes = ["x"]')
                 .replace("period_s = 10.0", "period_s = 8.0").replace("periods = 3", "periods = 2")
                 .replace("md = [6.389e-5, 0.5, 0.5]", "md = [6.389e-5, 0.8, 0.8]").replace("kp = [0.085, 100.0, 100.0]", "kp = [0.085, 150.0, 150.0]"))
    return p


@pytest.mark.parametrize("key", list(DESIGNS))
def test_measured_response_agrees_with_the_prediction_up_to_10_hz(munin_device, tmp_path, short_file, key, capsys):
    """Ideal profile (the linear loop's assumptions: no friction, no quantization, exact model):
    within 1 dB and 5 degrees up to 10 Hz (in fact within hundredths). On ``realistic`` see
    docs/control.md and test_the_documented_agreement_on_realistic_is_what_the_protocol_measures."""
    from conftest import run_protocol_plans

    d = make_design(munin_device, name=key, **DESIGNS[key])
    observer_store.save(tmp_path / "observers", d)
    cfg = bw.load_config(short_file)
    runs = run_protocol_plans(bw.plan(cfg), munin_device, tmp_path, profile="ideal", protocol_file=short_file)
    res = bw.analyze(load_runs(runs), cfg, params=munin_device)
    t = res.tables["bandwidth"]
    with capsys.disabled():
        print(f"\n{key}: " + t[["axis", "bandwidth_hz", "predicted_bandwidth_hz", "gain_err_1hz_db", "phase_err_1hz_deg", "gain_err_10hz_db",
                                "phase_err_10hz_deg", "max_gain_err_db", "max_phase_err_deg"]].round(4).to_string())
    assert (t.lines_checked > 10).all()
    assert (t.max_gain_err_db < 1.0).all() and (t.max_phase_err_deg < 5.0).all()
    assert (t.max_gain_err_db < 0.05).all() and (t.max_phase_err_deg < 0.5).all()
    r = res.tables["response"]
    assert np.isfinite(r.gain_db).all()


def test_validate_bandwidth_from_the_command_line(run_cli, tmp_path):
    import json

    r = run_cli("--data-dir", tmp_path, "validate", "--protocol", "bandwidth", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1 and "only the simulator" in r.stderr
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "bandwidth", "--profile", "ideal",
                "--workers", "1", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert {row["axis"] for row in out["results"]} >= {"x", "y"}
    for row in out["results"]:  # ideal profile: the measured response is the predicted one
        assert abs(row["bandwidth_hz"] - row["predicted_bandwidth_hz"]) < 0.05 * row["predicted_bandwidth_hz"], row
    assert "munin: warning: no active friction table" in r.stderr, r.stderr  # said before the runs, as it may stop them


def test_validate_bandwidth_takes_the_friction_table_option(run_cli, tmp_path, short_file):
    """--friction-table goes to the bandwidth runs too: it was silently ignored (the runs took
    the active table, or none) and the no-table warning never came."""
    import json

    from conftest import stored_friction_table

    d = tmp_path / "d"
    tid = stored_friction_table(d / "friction", "bw")  # stored, not active
    base = ("--data-dir", d, "--reports-dir", tmp_path / "r", "validate", "--protocol", "bandwidth", "--profile", "ideal",
            "--protocol-file", short_file, "--workers", "1", "--json")
    r = run_cli(*base, "--friction-table", tid)
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["friction_table"] == tid and "no active friction table" not in r.stderr
    r = run_cli(*base, "--friction-table", "none")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["friction_table"] == "" and "no active friction table" not in r.stderr


def test_validate_bandwidth_shows_progress(run_cli, tmp_path, short_file, monkeypatch):
    """Its runs take about 10 s with the default file, and it said nothing on stderr meanwhile
    (every command that takes more than about 2 s reports, README)."""
    from munin_cli import progress

    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # the short file's run is over sooner than the 2 s of the default one
    monkeypatch.setattr(progress, "EVERY_S", 0.1)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "bandwidth", "--profile", "ideal",
                "--protocol-file", short_file, "--friction-table", "none", "--workers", "1", "--json")
    assert r.exit_code == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("munin: validate bandwidth:")]
    assert any("running:" in ln and "/1 runs" in ln and "elapsed" in ln for ln in lines), r.stderr
    assert any("building the report" in ln for ln in lines), r.stderr
    assert lines[-1].startswith("munin: validate bandwidth: done in"), r.stderr


@pytest.mark.parametrize("args", [("--repeats", "3"), ("--resume",), ("--resume", "--id", "x"), ("--include-unfinished",)])
def test_validate_bandwidth_refuses_the_options_it_has_no_use_for(run_cli, tmp_path, args):
    """--repeats, --resume and --id were accepted and ignored: the protocol ran once per axis,
    and --resume started a new validation."""
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "bandwidth", *args)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"munin: error: {args[0]}: goes with --protocol step, spring or mass"), r.stderr
    assert not (tmp_path / "d" / "runs").exists()


@pytest.mark.parametrize("args, said", [(("--seed", "-1"), "--seed: expected an integer >= 0, got -1"),
                                        (("--profile", "bogus"), "--profile: expected one of "),
                                        (("--protocol-file", str(REPO / "protocols" / "step.toml")), "key 'name': expected 'bandwidth'")])
def test_a_bad_bandwidth_input_is_one_line_without_the_friction_table_warning(run_cli, tmp_path, args, said):
    """Without an active friction table, a bad --seed, --profile or protocol file came after a
    `munin: warning: no active friction table` line (warned before the inputs were checked),
    and --seed had another message than the other validations' (`[0, 2**63 - 1]`)."""
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "validate", "--protocol", "bandwidth", *args)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("munin: error: ") and said in lines[0], r.stderr
    assert not (tmp_path / "d" / "runs").exists()


@pytest.mark.parametrize("line", ["repeats = 3", "[compare]\nbandwidth_hz = 1.0"])
def test_a_bandwidth_file_refuses_keys_it_would_ignore(tmp_path, line):
    """The file's ``repeats`` and ``[compare]`` were read and never used."""
    from munin_cli.errors import InputError

    p = tmp_path / "bw.toml"
    p.write_text((REPO / "protocols" / "bandwidth.toml").read_text() + "\n" + line + "\n")
    with pytest.raises(InputError, match=f"{p}: key '{line.split()[0].strip('[]')}': expected one of .*unknown key"):
        bw.load_config(p)


def test_the_documented_agreement_on_realistic_is_what_the_protocol_measures(run_cli, tmp_path):
    """docs/control.md's numbers for the thesis design on ``realistic`` are today's: they said
    4.7 deg where the default protocol measured 4.86 deg."""
    import json
    import re

    text = " ".join((REPO / "docs" / "control.md").read_text(encoding="utf-8").split())
    m = re.search(r"on `realistic` the thesis design is within ([0-9.]+) dB and ([0-9.]+) deg \(bandwidth ([0-9.]+)-([0-9.]+) Hz "
                  r"measured vs ([0-9.]+) Hz predicted", text)
    assert m, "docs/control.md: the bandwidth agreement on realistic is not where this test reads it"
    db, deg, bw_lo, bw_hi, bw_pred = map(float, m.groups())
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r")
    assert run_cli(*base, "identify-friction", "--json").exit_code == 0
    r = run_cli(*base, "validate", "--protocol", "bandwidth", "--json")
    assert r.exit_code == 0, r.stderr
    rows = json.loads(r.stdout.strip().splitlines()[-1])["results"]
    assert round(max(x["max_gain_err_db"] for x in rows), 2) == db, rows
    assert round(max(x["max_phase_err_deg"] for x in rows), 1) == deg, rows
    assert sorted(round(x["bandwidth_hz"], 1) for x in rows) == [bw_lo, bw_hi], rows
    assert {round(x["predicted_bandwidth_hz"], 1) for x in rows} == {bw_pred}, rows
