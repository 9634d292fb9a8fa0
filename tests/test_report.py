"""Validation reports: tables equal the analysis of the logs, figures have their panels,
``munin report`` rebuilds the same tables without rerunning, ``munin validate --json``."""

from __future__ import annotations

import math

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]


def short_files(tmp: Path) -> dict[str, Path]:
    s = (REPO / "protocols" / "step.toml").read_text()
    s = s.replace("duration_s = 1.5 ", "duration_s = 0.8 ").replace('axes = ["theta", "x", "y"]', 'axes = ["theta", "x"]')
    s = s.replace("kpd_scales = [1.0, 0.2, 0.01]", "kpd_scales = [1.0, 0.2]").replace("zetas = [1.0, 0.5, 0.2]", "zetas = [0.2]")
    sp = (REPO / "protocols" / "spring.toml").read_text()
    sp = sp.replace("anchor_offsets_m.y = [0.0, 0.03, 0.06, 0.03, 0.0, -0.03, -0.06, -0.03, 0.0]", "anchor_offsets_m.y = [0.0, 0.03, 0.0]")
    sp = sp.replace("anchor_offsets_m.x = [0.0, -0.03, 0.0, 0.03, 0.0]", "anchor_offsets_m.x = [0.0, -0.03, 0.0]")
    m = (REPO / "protocols" / "mass.toml").read_text()
    m = m.replace("md_kg = [0.2, 1.0, 6.0]", "md_kg = [0.2, 1.0]").replace("duration_s = 8.0 ", "duration_s = 3.0 ")
    out = {}
    for name, text in (("step", s), ("spring", sp), ("mass", m)):
        p = tmp / f"{name}_short.toml"
        p.write_text(text)
        out[name] = p
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory, munin_device):
    from test_validate_mass import identified_friction

    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("report")
    identified_friction(d, munin_device)
    files = short_files(d)
    out = {}
    for name, pf in files.items():
        out[name] = run_validation(name, munin_device, d, d / "reports", profile="realistic", protocol_file=pf, keep_figures=True)
    return d, out


@pytest.mark.parametrize("protocol", ["step", "spring", "mass"])
def test_every_table_csv_is_the_analysis_of_the_logs(built, protocol):
    from munin_cli.protocols.common import load_runs
    from munin_cli.report.validation import analyze

    _, out = built
    r = out[protocol]
    rep = Path(r["report"])
    res = analyze(protocol, load_runs(r["run_dirs"]))
    assert (rep / "report.md").is_file() and (rep / "report.toml").is_file()
    for name, df in res.tables.items():
        csv = pd.read_csv(rep / f"{name}.csv")
        pd.testing.assert_frame_equal(csv, df.reset_index(drop=True), check_dtype=False, rtol=1e-8, atol=1e-12)
    for name in r["tables"]:
        assert (rep / f"{name}.csv").is_file()
    # the thesis' numbers are beside ours
    md = (rep / "report.md").read_text()
    assert "thesis" in md.lower()
    for fig in r["figures"]:
        p = rep / f"{fig}.png"
        assert p.is_file() and p.stat().st_size > 10_000


def test_analysis_memo_gives_the_analysis_of_unchanged_folders_only(built):
    """A validation's analysis is kept in the process for the campaign report (which asked for
    the same folders again): the same tables as a fresh analysis of the logs, a copy per
    caller, and never for folders that changed since or under another include-unfinished
    setting."""
    import os

    from munin_cli.protocols.common import including_unfinished, load_runs
    from munin_cli.report.validation import analysis_key, analyze, recall_analysis

    _, out = built
    dirs = out["mass"]["run_dirs"]
    hit = recall_analysis(analysis_key("mass", dirs))
    assert hit is not None
    res, left_out, unfinished = hit
    assert left_out == [] and unfinished == []
    fresh = analyze("mass", load_runs(dirs))
    assert res.tables.keys() == fresh.tables.keys() and res.main == fresh.main and res.runs_table == fresh.runs_table
    for name in fresh.tables:
        pd.testing.assert_frame_equal(res.tables[name], fresh.tables[name])
    # a copy per caller: changing one does not change the next
    t = res.tables[res.main]
    t.loc[t.index[0], t.select_dtypes("float").columns[0]] = 1e9
    res.tables.clear()
    again = recall_analysis(analysis_key("mass", dirs))[0]
    pd.testing.assert_frame_equal(again.tables[again.main], fresh.tables[fresh.main])
    # another setting, other folders, a changed folder: not recalled
    with including_unfinished(True):
        assert recall_analysis(analysis_key("mass", dirs)) is None
    assert recall_analysis(analysis_key("mass", dirs[:-1])) is None
    assert recall_analysis(analysis_key("step", dirs)) is None
    toml = Path(dirs[0]) / "run.toml"
    st = toml.stat()
    os.utime(toml, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert recall_analysis(analysis_key("mass", dirs)) is None
    assert analysis_key("mass", [*dirs, Path(dirs[0]).parent / "no-such-run"]) is None


def test_figures_drawn_by_worker_processes_are_the_same_files(built, tmp_path):
    """With an executor (the batch's process pool) the workers draw all figures but the first
    and send the PNG bytes back: the report's files are byte for byte the ones drawn here."""
    from munin_cli.engine import make_executor
    from munin_cli.report.validation import build

    _, out = built
    dirs = out["step"]["run_dirs"]
    here = build("step", dirs, tmp_path / "here", progress=False)
    with make_executor(2) as ex:
        there = build("step", dirs, tmp_path / "there", progress=False, executor=ex)
    assert there["figures"] == here["figures"] and len(here["figures"]) >= 2
    for name in here["figures"]:
        a, b = (tmp_path / "here" / f"{name}.png").read_bytes(), (tmp_path / "there" / f"{name}.png").read_bytes()
        assert a == b and len(a) > 10_000, name
    assert (tmp_path / "there" / "report.md").read_text() == (tmp_path / "here" / "report.md").read_text()


def _titles(fig):
    return [ax.get_title() for ax in fig.axes]


def _has_red_saturated(ax):
    return any(l.get_gid() == "saturated" and l.get_color() == "red" for l in ax.get_lines())


def test_step_figures_have_their_panels(built):
    _, out = built
    r = out["step"]
    figs = r["figures"]
    steps = r["tables"]["steps"]
    cmp_ = figs["step_comparison"]
    # fig 6-1: per stepped coordinate position, phase and two cross-coupling panels
    assert len(cmp_.axes) == 4 * 2
    t = _titles(cmp_)
    for axis, others in (("theta", ("x", "y")), ("x", ("theta", "y"))):
        assert f"{axis} step: position" in t and f"{axis} step: phase" in t
        for o in others:
            assert f"{axis} step: cross-coupling {o}" in t
    for ax in cmp_.axes:
        assert ax.get_xlabel() and ax.get_ylabel()
        if ax.get_title().endswith("phase"):
            assert any(c.get_gid() == "desired_field" for c in ax.collections)  # the quiver
            assert any(l.get_label() == "ideal path" for l in ax.get_lines())
        if ax.get_title().endswith("position"):
            assert any(l.get_label().startswith("ideal") for l in ax.get_lines())
    # red segments exactly where the runs saturated
    for axis in ("theta", "x"):
        sat = steps[(steps.group == "comparison") & (steps.axis == axis)].saturated_pct.max() > 0
        ax = cmp_.axes[[a.get_title() for a in cmp_.axes].index(f"{axis} step: position")]
        assert _has_red_saturated(ax) == sat
    grid = figs["step_grid_k1"]
    assert len(grid.axes) == 1 * 2 * 2  # one zeta row, (time, phase) x 2 coordinates
    assert steps[(steps.group == "grid") & (steps.kpd_scale == 1.0) & (steps.axis == "x")].saturated_pct.iloc[0] > 0
    ax = grid.axes[[a.get_title() for a in grid.axes].index("x step, zeta 0.2: position")]
    assert _has_red_saturated(ax)
    assert "step_grid_k0p2" in figs


def test_mass_and_spring_figures(built):
    _, out = built
    mfig = out["mass"]["figures"]["mass_responses"]
    titles = [a.get_title() for a in mfig.axes]
    assert titles[0].startswith("p_x responses") and titles[1].startswith("p_y responses")
    spectra = [a for a in mfig.axes if "spectrum" in a.get_title()]
    assert [a.get_title()[:3] for a in spectra] == ["p_x", "p_y"]  # one spectrum per axis
    expected = out["mass"]["tables"]["desired_mass"].expected_rad_s.unique()
    for spec_ax in spectra:
        vlines = [l.get_xdata()[0] for l in spec_ax.get_lines() if len(set(np.atleast_1d(l.get_xdata()))) == 1]
        for e in expected:
            assert any(abs(v - e) < 1e-9 for v in vlines)
    sfig = out["spring"]["figures"]["spring_static_force"]
    t = _titles(sfig)
    assert "p_x: force estimate" in t and "p_y: force estimate" in t and any("error per anchor step" in x for x in t)


def _csvs(folder: Path) -> dict[str, pd.DataFrame]:
    return {p.stem: pd.read_csv(p) for p in sorted(folder.glob("*.csv"))}


@pytest.mark.parametrize("protocol", ["step", "mass"])
def test_munin_report_rebuilds_the_same_tables(built, protocol, run_cli, tmp_path):
    d, out = built
    rep = Path(out[protocol]["report"])
    before = _csvs(rep)
    n_runs = len(list((d / "runs").iterdir()))
    # from the report folder, into another folder
    r = run_cli("--data-dir", d, "--reports-dir", d / "reports", "report", rep, "--out", tmp_path / "again", "--json")
    assert r.exit_code == 0, r.stderr
    again = _csvs(tmp_path / "again")
    assert again.keys() == before.keys()
    for k in before:
        pd.testing.assert_frame_equal(again[k], before[k])
    # from one run id of the validation: all runs of that validation are found again
    run_id = out[protocol]["runs"][-1]
    r = run_cli("--data-dir", d, "--reports-dir", d / "reports", "report", run_id, "--json")
    assert r.exit_code == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert sorted(info["runs"]) == sorted(out[protocol]["runs"])
    regen = _csvs(Path(info["report"]))
    for k in before:
        pd.testing.assert_frame_equal(regen[k], before[k])
    assert len(list((d / "runs").iterdir())) == n_runs  # nothing was rerun


def test_validate_json_cli(built, run_cli):
    d, _ = built
    pf = d / "mass_short.toml"
    text = pf.read_text().replace("md_kg = [0.2, 1.0]", "md_kg = [1.0]").replace('axes = ["x", "y"]', 'axes = ["y"]')
    (d / "mass_one.toml").write_text(text)
    r = run_cli("--data-dir", d, "--reports-dir", d / "reports", "validate", "--protocol", "mass", "--protocol-file", d / "mass_one.toml", "--json")
    assert r.exit_code == 0, r.stderr
    obj = json.loads(r.stdout.strip().splitlines()[-1])
    assert {"report", "runs", "results"} <= obj.keys()
    assert len(obj["runs"]) == 1 and Path(obj["report"]).is_dir()
    (row,) = obj["results"]
    assert set(row) == {"md_kg", "axis", "expected_rad_s", "predicted_rad_s", "dominant_rad_s", "error_pct"}
    assert row["axis"] == "y" and row["md_kg"] == 1.0
    # the numbers are the analysis', not placeholders: expected sqrt(k/Md), the error against
    # it, and the measured frequency near the predicted rendered one
    assert row["expected_rad_s"] == pytest.approx(math.sqrt(118.0 / 1.0), rel=1e-3)
    assert row["error_pct"] == pytest.approx(100 * (row["dominant_rad_s"] - row["expected_rad_s"]) / row["expected_rad_s"], abs=1e-6)
    assert abs(row["dominant_rad_s"] - row["predicted_rad_s"]) / row["predicted_rad_s"] < 0.03
    assert row["predicted_rad_s"] < row["expected_rad_s"]  # the estimator's design renders it slower


def test_bad_protocol_is_exit_2(run_cli, tmp_path):
    r = run_cli("--data-dir", tmp_path, "validate", "--protocol", "bogus")
    assert r.exit_code == 2 and "--protocol" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "mass"\nmd_kg = [0.2, -1.0]\n')
    r = run_cli("--data-dir", tmp_path, "validate", "--protocol", "mass", "--protocol-file", bad)
    assert r.exit_code == 2 and "md_kg" in r.stderr and "bad.toml" in r.stderr
    r = run_cli("--data-dir", tmp_path, "report", tmp_path / "nothing-here")
    assert r.exit_code == 2
    assert r.stderr.startswith("munin: error: RUN_OR_REPORT: no run folder with a run.toml at "), r.stderr  # the argument's name
    (tmp_path / "killed-report").mkdir()  # a report folder whose build was killed: no report.toml
    r = run_cli("--data-dir", tmp_path, "report", tmp_path / "killed-report")
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("munin: error: RUN_OR_REPORT: ") and "neither a report folder that munin report rebuilds (no report.toml" in r.stderr, r.stderr
    # a finished report of a kind it does not rebuild: said so (it said only "a build that did not finish")
    assert "bandwidth, admittance, friction or observer report is written again by its command" in r.stderr, r.stderr


def test_an_interrupted_rebuild_in_place_leaves_the_report_as_it_was(built, tmp_path, monkeypatch):
    """Ctrl-C while `munin report FOLDER` rebuilt a report in place left the new tables beside
    the old report.md, report.toml and figures. Now the rebuild is made beside the folder and
    moved in at its end: interrupted after the new tables and figures are written, every file
    of the folder is as before, nothing is left beside it, and the line says so. A rebuild
    that finishes replaces the files (and leaves nothing beside the folder either)."""
    import shutil

    from munin_cli.commands.report import regenerate
    from munin_cli.jobs.interrupts import Interrupted
    from munin_cli.report import validation as rv

    d, out = built
    rep = tmp_path / "rep"
    shutil.copytree(out["spring"]["report"], rep)
    (rep / "steps_note.txt").write_text("a file of the lab's own\n")
    before = {f.name: f.read_bytes() for f in rep.iterdir()}
    real = rv.build

    def build_then_ctrl_c(protocol, run_dirs, out_dir, **kw):
        real(protocol, run_dirs, out_dir, **kw)  # every table and figure written, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(rv, "build", build_then_ctrl_c)
    with pytest.raises(Interrupted, match="is unchanged"):
        regenerate(str(rep), d / "runs", d / "reports")
    assert {f.name: f.read_bytes() for f in rep.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    monkeypatch.setattr(rv, "build", real)
    (rep / "static_force.csv").write_text("stale\n")
    regenerate(str(rep), d / "runs", d / "reports")
    assert (rep / "static_force.csv").read_bytes() == before["static_force.csv"]  # rebuilt
    assert (rep / "steps_note.txt").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_a_hardware_validation_report_names_the_device_not_a_profile_and_seed():
    """A step validation on the hardware said 'Device munin (hardware, profile hardware), seed
    None' and 'simulator seeds from the validation's seed'."""
    from types import SimpleNamespace

    from munin_cli.report.validation import _md_intro

    cfg = SimpleNamespace(source="protocols/step.toml")
    hw = {"device": {"name": "munin", "backend": "udp"}, "plan": {"device": {"backend": "udp", "address": "127.0.0.1:9", "profile": "", "seed": 0}},
          "observer_gains": {"name": "thesis-default"}, "friction_table": "t"}
    sim = {"device": {"name": "munin", "backend": "sim"}, "plan": {"device": {"backend": "sim", "profile": "realistic"}}, "seed": 3,
           "observer_gains": {"name": "thesis-default"}, "friction_table": "t"}
    assert _md_intro("step", hw, None, cfg)[0].startswith("Device `munin` (hardware, 127.0.0.1:9), observer `thesis-default`")
    assert _md_intro("step", sim, None, cfg)[0].startswith("Device `munin` (sim, profile `realistic`), seed 3, observer")
