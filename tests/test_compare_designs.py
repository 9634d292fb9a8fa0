"""``munin compare-designs`` (issue 14): the mass, bandwidth, step and spring protocols with each
design, one table and one figure. Short protocol files on ``ideal`` (the linear loop's
assumptions) so the thesis design's known rendering error and the virtual law's accuracy can
be checked in the table."""

from __future__ import annotations

import json
from pathlib import Path


from munin_cli.control import observer_store
from munin_cli.control.designs import make_design

REPO = Path(__file__).resolve().parents[1]


def _short(tmp: Path) -> dict:
    src = REPO / "protocols"
    files = {
        "mass": (src / "mass.toml").read_text().replace('axes = ["x", "y"]', 'axes = ["x"]').replace("md_kg = [0.2, 1.0, 6.0]", "md_kg = [1.0]")
        .replace("duration_s = 8.0", "duration_s = 6.0"),
        "bandwidth": (src / "bandwidth.toml").read_text().replace('axes = ["x", "y"]', 'axes = ["x"]').replace("period_s = 10.0", "period_s = 4.0")
        .replace("periods = 3", "periods = 2").replace("rest_s = 3.0", "rest_s = 1.0").replace("f0_Hz = 0.2", "f0_Hz = 0.5"),
        "step": (src / "step.toml").read_text().replace('axes = ["theta", "x", "y"]', 'axes = ["x"]').replace("kpd_scales = [1.0, 0.2, 0.01]", "kpd_scales = [0.2]")
        .replace("zetas = [1.0, 0.5, 0.2]", "zetas = [0.5]").replace('variants = ["full", "no_mass", "no_mass_no_friction"]', 'variants = ["full"]'),
        "spring": (src / "spring.toml").read_text().replace('axes = ["x", "y"]', 'axes = ["x"]'),
    }
    out = {}
    for k, text in files.items():
        p = tmp / f"{k}.toml"
        p.write_text(text)
        out[k] = p
    return out


def test_compare_designs_from_the_command_line(run_cli, tmp_path, munin_device, monkeypatch):
    from munin_cli import progress

    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # every phase a line (a real comparison takes over the 2 s)
    d = tmp_path / "d"
    observer_store.save(d / "observers", make_design(munin_device, estimator="kalman", law="virtual", name="kv"), activate=False)
    f = _short(tmp_path)
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "compare-designs", "thesis-default", "kv", "--profile", "ideal",
                "--workers", "1", "--mass-file", f["mass"], "--bandwidth-file", f["bandwidth"], "--step-file", f["step"],
                "--spring-file", f["spring"], "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    rows = {row["design"]: row for row in out["designs"]}
    assert set(rows) == {"thesis-default", "kv"}
    assert (rows["thesis-default"]["estimator"], rows["thesis-default"]["law"]) == ("thesis", "thesis")
    assert (rows["kv"]["estimator"], rows["kv"]["law"]) == ("kalman", "virtual")
    mass = {(m["design"], m["axis"], m["md_kg"]): m for m in out["mass"]}
    th, kv = mass[("thesis-default", "x", 1.0)], mass[("kv", "x", 1.0)]
    # the thesis design renders 1 kg about 6 % low (docs/control.md: -5.9 % predicted), the
    # virtual law within 1 %; each measured within 1 % of its own prediction on ideal
    assert -7.0 < th["error_pct"] < -4.5 and abs(kv["error_pct"]) < 1.0, (th, kv)
    assert abs(th["vs_predicted_pct"]) < 1.0 and abs(kv["vs_predicted_pct"]) < 1.0, (th, kv)
    for row in rows.values():
        assert row["bw_max_gain_err_db"] < 1.0 and row["bw_max_phase_err_deg"] < 5.0, row
        assert row["tick_median_us"] > 0
    rep = Path(out["report"])
    assert (rep / "designs.csv").is_file() and (rep / "designs.png").is_file() and "kv" in (rep / "report.md").read_text()
    for i, name in enumerate(("thesis-default", "kv")):  # progress: 2 designs x 4 protocols, as munin: lines
        for protocol in ("mass", "bandwidth", "step", "spring"):
            assert f"munin: compare-designs: design {i + 1}/2 {name}: {protocol}" in r.stderr, r.stderr
    assert "munin: compare-designs: done in" in r.stderr


def test_compare_designs_names_a_missing_observer(run_cli, tmp_path):
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "compare-designs", "nope")
    assert r.exit_code == 2 and r.stderr.startswith("munin: error:") and "nope" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_printed_table_says_none_for_no_bandwidth_point():
    """A design whose estimate stays above -3 dB over the whole band printed 'inf' Hz."""
    import pandas as pd

    from munin_cli.commands.designs import table_text

    t = pd.DataFrame([{"design": "a", "bandwidth_x_hz": 26.1, "tick_median_us": 2.8},
                      {"design": "b", "bandwidth_x_hz": float("inf"), "tick_median_us": 10.9}])
    text = table_text(t)
    assert "inf" not in text and "none" in text.splitlines()[2] and "26.1" in text, text
    assert text.splitlines()[-1].startswith("bandwidth_x_hz none: "), text


def test_every_protocol_file_and_design_is_checked_before_the_first_run(run_cli, tmp_path):
    """A step file of another protocol was found after the mass and bandwidth runs of the first
    design (7 s in), and a missing second design after the first design's four protocols."""
    d = tmp_path / "d"
    base = ("--data-dir", d, "--reports-dir", tmp_path / "r", "compare-designs")
    r = run_cli(*base, "thesis-default", "--step-file", REPO / "protocols" / "mass.toml")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1] == (f"munin: error: {REPO / 'protocols' / 'mass.toml'}: key 'name': expected 'step' "
                                                 "for this protocol, got 'mass'"), r.stderr
    assert not (d / "runs").exists()
    r = run_cli(*base, "thesis-default", "nope")
    assert r.exit_code == 2 and "nope" in r.stderr, r.stderr
    assert not (d / "runs").exists()


def test_thesis_default_is_always_the_thesis_design(run_cli, tmp_path, munin_device):
    """place-observer --name thesis-default wrote a file that then replaced 'the thesis' design'
    in compare-designs and explore-limits without a word. The name is refused; a file of that
    name made before is not used for it, with a warning."""
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "place-observer", "--no-activate", "--name", "thesis-default")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip() == ("munin: error: --name: expected another name than 'thesis-default', reserved for the thesis' "
                                "design (no observer file)"), r.stderr
    assert not (d / "observers" / "thesis-default.toml").exists()
    observer_store.save(d / "observers", make_design(munin_device, estimator="kalman", law="virtual", name="kv"), activate=False)
    (d / "observers" / "kv.toml").rename(d / "observers" / "thesis-default.toml")  # a file of that name, made before
    assert observer_store.store_name(d / "observers", "kv") == "kv"
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert observer_store.store_name(d / "observers", "thesis-default") == ""
    assert err.getvalue().startswith(f"munin: warning: {d / 'observers' / 'thesis-default.toml'}: not used: thesis-default is the "
                                     "thesis' design"), err.getvalue()
