"""Friction identification on the simulator (decoupled joints), end to end.

One shortened protocol (9 speeds, 0.5 s segments, 3 runs), identified three times: realistic
(seed 0), realistic again (seed 1, other run start shifts) and cable-replaced (seed 2).
"""

from __future__ import annotations

import io
import json
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from munin_cli import friction_store
from munin_cli.commands.common import resolve_device
from munin_cli.jobs.friction import identify_friction
from munin_cli.context import Context
from munin_cli.protocols import friction as pf
from munin_cli.sim.profiles import load_profile

from test_friction_protocol import SHORT

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ident(tmp_path_factory):
    root = tmp_path_factory.mktemp("friction")
    proto_path = root / "friction-short.toml"
    proto_path.write_text(SHORT, encoding="utf-8")
    ctx = Context(data_dir=root / "data", reports_dir=root / "reports")
    spec = resolve_device("sim")
    out = {}
    for name, profile, seed in (("real", "realistic", 0), ("real2", "realistic", 1), ("cable", "cable-replaced", 2)):
        out[name] = identify_friction(ctx, spec, proto_path, profile=profile, tag=name, seed=seed, progress=False)
    out["ctx"] = ctx
    out["proto_path"] = proto_path
    out["protocol"] = pf.load_protocol(proto_path, spec.params)
    out["params"] = spec.params
    return out


def _rows(ident, name):
    return friction_store.load(ident["ctx"].friction_dir, ident[name]["table"]).rows


def test_realistic_table_matches_the_logged_truth(ident):
    rows = _rows(ident, "real")
    kept = rows[rows.kept]
    assert set(kept.joint) == {1, 2, 3, 4}
    tol = np.maximum(0.05 * kept.true_torque_Nm.abs(), 0.002)
    err = (kept.torque_Nm - kept.true_torque_Nm).abs()
    bad = kept[err > tol]
    assert bad.empty, bad[["joint", "velocity_rad_s", "torque_Nm", "true_torque_Nm"]]
    # the same tolerance against the profile's friction law at the commanded velocity (the
    # truth at v, not only the truth the joint happened to see)
    prof = load_profile(ident["params"], "realistic")
    law = np.array([-prof.friction_torque(int(j) - 1, float(v)) for j, v in zip(kept.joint, kept.velocity_rad_s)])
    assert np.all(np.abs(kept.torque_Nm.to_numpy() - law) <= np.maximum(0.05 * np.abs(law), 0.002))
    # in fact far inside it: the largest error is a small fraction of a milli-newton-metre
    assert float(err.max()) < 0.5e-3


def test_dropped_velocities_are_the_ones_the_criterion_names(ident):
    """Independent evaluation of |v| < tau_level Ts / J with the profile's friction law and
    the device file's decoupled inertia."""
    proto = ident["protocol"]
    params = ident["params"]
    J = (
        params.actuation.joint_inertia
        + np.array([b.Izz + b.mass * b.com**2 for b in params.inertia.link1])
        + params.inertia.joint2_mass * np.array([leg.L1 for leg in params.geometry.legs]) ** 2
    )
    for name, profile in (("real", "realistic"), ("cable", "cable-replaced")):
        prof = load_profile(params, profile)
        rows = _rows(ident, name)
        for j in range(1, 5):
            for sign in (1.0, -1.0):
                level = max(abs(prof.friction_torque(j - 1, sign * v)) for v in proto.speeds_rad_s)
                thr = level * params.sample_time / J[j - 1]
                expect = sorted(sign * v for v in proto.speeds_rad_s if v < thr)
                r = rows[(rows.joint == j) & (np.sign(rows.velocity_rad_s) == sign)]
                got = sorted(r.velocity_rad_s[~r.kept].tolist())
                assert got == expect, (name, j, sign, thr)
    # with this protocol the criterion drops exactly +-0.015 and +-0.03 rad/s on every joint
    rows = _rows(ident, "real")
    assert sorted(set(rows.velocity_rad_s[~rows.kept].abs())) == [0.015, 0.03]


def test_cable_replaced_flags_exactly_joint_2(ident, run_cli):
    ctx = ident["ctx"]
    res = run_cli(
        "--data-dir", ctx.data_dir, "--reports-dir", ctx.reports_dir,
        "friction", "compare", ident["real"]["table_id"], ident["cable"]["table_id"], "--json",
    )
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    verdict = {c["joint"]: c["changed"] for c in out["joints"]}
    assert verdict == {1: False, 2: True, 3: False, 4: False}
    for c in out["joints"]:
        assert set(c) >= {"joint", "changed", "max_difference_Nm", "ci95_at_max_Nm", "p_holm_at_max"}
    j2 = out["joints"][1]
    # Coulomb +50% on 12.5-13.2 mN m: several mN m, its whole 95 % CI far above the 2 mN m
    # floor, and significant after the Holm correction
    assert abs(j2["max_difference_Nm"]) > 0.005
    lo, hi = j2["ci95_at_max_Nm"]
    assert min(abs(lo), abs(hi)) > 0.002 and (lo > 0) == (hi > 0)
    assert lo <= j2["max_difference_Nm"] <= hi  # the difference and its CI have the same sign (it was reported as |B - A|)
    assert j2["p_holm_at_max"] < 1e-3
    for c in out["joints"]:
        if c["joint"] != 2:
            assert abs(c["max_difference_Nm"]) < 0.5e-3


def test_repeat_identifications_agree_within_the_spread(ident, run_cli):
    a, b = _rows(ident, "real"), _rows(ident, "real2")
    m = a.merge(b, on=["joint", "velocity_rad_s"], suffixes=("_a", "_b"))
    m = m[m.kept_a & m.kept_b]
    d = (m.torque_Nm_a - m.torque_Nm_b).abs()
    s = np.sqrt(m.spread_Nm_a**2 + m.spread_Nm_b**2)
    assert (s > 0).all()  # the seeded start shifts give the runs a real spread
    # the difference of two 3-run means has std ~ s / sqrt(3): most points lie well inside s
    assert float(np.median(d / s)) < 1.0
    assert float((d <= 3 * s).mean()) >= 0.9
    assert float(d.max()) < 0.002
    ctx = ident["ctx"]
    res = run_cli(
        "--data-dir", ctx.data_dir, "--reports-dir", ctx.reports_dir,
        "friction", "compare", ident["real"]["table_id"], ident["real2"]["table_id"], "--json",
    )
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert not any(c["changed"] for c in out["joints"])
    # and within one identification, every run's mean lies within its table's max-min range
    pts = friction_store.load(ctx.friction_dir, ident["real"]["table"]).points
    g = pts.groupby(["joint", "velocity_rad_s"]).torque_Nm
    assert np.allclose((g.max() - g.min()).to_numpy(), a.set_index(["joint", "velocity_rad_s"]).range_Nm.loc[g.max().index].to_numpy())


def test_runs_tables_active_marker_and_reports(ident, run_cli):
    ctx = ident["ctx"]
    for name in ("real", "real2", "cable"):
        o = ident[name]
        assert len(o["runs"]) == 3
        for rd in o["runs"]:
            meta = tomllib.loads((Path(rd) / "run.toml").read_text())
            assert meta["protocol"] == "friction" and meta["end_reason"] == "completed"
            assert meta["sim"]["decoupled"] is True
            df = pd.read_parquet(Path(rd) / "samples")
            assert {"t_s", "q1_rad", "i1_A", "tau_fric_true1_Nm", "q_ref1_rad", "qdot_hat4_rad_s"} <= set(df.columns)
        tdir = Path(o["table"])
        assert (tdir / "table.parquet").is_file() and (tdir / "meta.toml").is_file()
        meta = tomllib.loads((tdir / "meta.toml").read_text())
        assert meta["source_runs"] == [Path(r).name for r in o["runs"]]
        assert meta["device"]["name"] == "munin" and meta["profile"] in ("realistic", "cable-replaced")
        assert "ci95" in json.dumps(meta["fit"]) and meta["criterion"]["rule"].startswith("drop")
        rep = Path(o["report"])
        assert rep.is_file()
        assert all((rep.parent / f"joint{j}.png").stat().st_size > 10_000 for j in range(1, 5))
        assert (rep.parent / "table.csv").is_file()
    # the last identification is the active one; activate switches back
    assert friction_store.active_id(ctx.friction_dir) == ident["cable"]["table_id"]
    st = friction_store.activate(ctx.friction_dir, ident["real"]["table_id"])
    assert friction_store.load_active(ctx.friction_dir).id == st.id == ident["real"]["table_id"]
    res = run_cli("--data-dir", ctx.data_dir, "friction", "list", "--json")
    tables = json.loads(res.stdout.strip().splitlines()[-1])["tables"]
    assert [t["active"] for t in tables] == [t["id"] == ident["real"]["table_id"] for t in tables]
    assert len(tables) == 3
    # the active lookup is what a controller gets
    lut = friction_store.load_active(ctx.friction_dir).table
    tau = lut.torque(np.array([0.6, -0.6, 0.6, -0.6]))
    prof = load_profile(ident["params"], "realistic")
    for j, v in enumerate((0.6, -0.6, 0.6, -0.6)):
        assert tau[j] == pytest.approx(-prof.friction_torque(j, v), abs=2e-4)


def test_cli_identify_json_and_no_activate(ident, run_cli, tmp_path):
    res = run_cli(
        "--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r",
        "identify-friction", "--protocol", ident["proto_path"], "--profile", "ideal",
        "--tag", "ideal", "--no-activate", "--json",
    )
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert Path(out["table"]).is_dir() and len(out["runs"]) == 3
    assert all(Path(r, "run.toml").is_file() for r in out["runs"])
    assert friction_store.active_id(tmp_path / "d" / "friction") is None
    # no friction in the ideal profile: the identified torques are (nearly) zero
    rows = friction_store.load(tmp_path / "d" / "friction", out["table"]).rows
    assert float(rows.torque_Nm.abs().max()) < 2e-4


def test_hardware_asks_before_moving(tmp_path, run_cli, monkeypatch):
    class Terminal(io.StringIO):  # an operator at a terminal answering no
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stdin", Terminal("n\n"))
    res = run_cli("--data-dir", tmp_path, "identify-friction", "--device", "udp://127.0.0.1:9")
    assert res.exit_code == 130
    assert "remove the second link" in res.stderr
    assert not (tmp_path / "runs").exists()


def test_friction_cli_errors_and_activate(ident, run_cli):
    ctx = ident["ctx"]
    base = ("--data-dir", ctx.data_dir, "--reports-dir", ctx.reports_dir)
    res = run_cli(*base, "friction", "compare", "nosuchtable", ident["real"]["table_id"])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1 and "nosuchtable" in res.stderr
    # an ambiguous prefix is refused, naming how many tables match
    res = run_cli(*base, "friction", "activate", ident["real"]["table_id"][:4])
    assert res.exit_code == 2 and "matches 3 tables" in res.stderr
    res = run_cli(*base, "friction", "activate", ident["real2"]["table_id"])
    assert res.exit_code == 0 and ident["real2"]["table_id"] in res.stdout
    assert friction_store.active_id(ctx.friction_dir) == ident["real2"]["table_id"]
    res = run_cli(*base, "friction", "compare", ident["real"]["table_id"], ident["cable"]["table_id"], "--k", "0")
    assert res.exit_code == 2 and "--k" in res.stderr
    res = run_cli(*base, "identify-friction", "--protocol", ident["proto_path"], "--profile", "worn")
    assert res.exit_code == 2 and "--profile" in res.stderr
    friction_store.activate(ctx.friction_dir, ident["cable"]["table_id"])  # leave the fixture's state as it was


def test_a_subset_of_joints_is_identified_and_the_rest_get_zero_friction(tmp_path, run_cli, munin_device):
    # joints = [1, 2]: the table covers those two; compensation uses zero friction for 3 and 4
    proto = tmp_path / "f12.toml"
    proto.write_text(SHORT.replace("joints = [1, 2, 3, 4]", "joints = [1, 2]"), encoding="utf-8")
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "identify-friction", "--protocol", proto, "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    st = friction_store.load(tmp_path / "d" / "friction", out["table_id"])
    assert st.joints == (1, 2) and st.table.joints == (1, 2)
    assert sorted(st.rows.joint.unique()) == [1, 2]
    tau = st.table.torque(np.array([0.5, -0.5, 0.5, -0.5]))
    assert tau[0] > 0 and tau[1] < 0 and tau[2] == 0.0 and tau[3] == 0.0
    assert "joints without a table: 3, 4" in Path(out["report"]).read_text(encoding="utf-8")
    # activated (the default): said on stderr too, not only in the report
    assert "munin: warning: friction table" in r.stderr and "gives joints 3, 4 no friction compensation" in r.stderr, r.stderr
    # an admittance run with that table active runs and records it
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--profile", "realistic", "--duration", "0.3", "--no-report", "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["friction_table"] == out["table_id"]


def test_ctrl_c_while_the_report_is_written_keeps_the_active_table_and_says_how_to_finish(tmp_path, monkeypatch, run_cli):
    """identify-friction stored the table, made it active and then wrote its report: a Ctrl-C
    in the report left an active table with an empty report folder, and the line told the
    operator to look at `friction list` (where the table looked like any other). Now the
    report is written before the table is made active: interrupted there, the active table is
    unchanged, no half report is left, the line names the stored table and `munin friction
    report ID` writes its report."""
    from munin_cli import friction_store
    from munin_cli.commands.common import DeviceSpec
    from munin_cli.context import Context
    from munin_cli.jobs.friction import identify_friction
    from munin_cli.jobs.interrupts import Interrupted
    from munin_cli.model.params import load_device
    from munin_cli.report import friction as rf

    from conftest import short_friction_protocol

    pf = short_friction_protocol(tmp_path, speeds_rad_s=(0.09, 0.27, 0.8, 1.4))
    ctx = Context(data_dir=tmp_path / "d", reports_dir=tmp_path / "r")
    real = rf.write_table_report

    def ctrl_c_in_the_report(st, reports_dir):
        out = rf.table_report_dir(st, reports_dir)
        out.mkdir(parents=True)
        (out / "table.csv").write_text("half\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(rf, "write_table_report", ctrl_c_in_the_report)
    params = load_device(REPO / "data" / "devices" / "munin.toml")
    with pytest.raises(Interrupted) as exc:
        identify_friction(ctx, DeviceSpec(backend="sim", params=params), pf, profile="realistic", progress=False)
    tables = [p.name for p in ctx.friction_dir.iterdir() if p.is_dir()]
    assert len(tables) == 1 and f"table {tables[0]} stored, not made active" in str(exc.value)
    assert f"`munin friction report {tables[0]}`" in str(exc.value)
    assert friction_store.active_id(ctx.friction_dir) in (None, "")  # as before the identification
    assert not (tmp_path / "r" / "friction" / tables[0]).exists()
    monkeypatch.setattr(rf, "write_table_report", real)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "friction", "report", tables[0])
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "r" / "friction" / tables[0] / "friction.md").is_file() and "report" in r.stdout


def test_the_report_of_a_table_made_active_says_so(tmp_path):
    """The report is written before the table is made active (so that a Ctrl-C in it leaves
    the active table as it was); it still says what the identification made the table."""
    from conftest import short_friction_protocol

    from munin_cli.commands.common import DeviceSpec
    from munin_cli.model.params import load_device

    pf = short_friction_protocol(tmp_path, speeds_rad_s=(0.09, 0.27, 0.8, 1.4))
    ctx = Context(data_dir=tmp_path / "d", reports_dir=tmp_path / "r")
    params = load_device(REPO / "data" / "devices" / "munin.toml")
    for activate, word in ((True, "yes"), (False, "no")):
        out = identify_friction(ctx, DeviceSpec(backend="sim", params=params), pf, profile="realistic", progress=False,
                                activate=activate, tag=f"a{int(activate)}")
        assert f"active: {word}" in Path(out["report"]).read_text()
        assert (friction_store.active_id(ctx.friction_dir) == out["table_id"]) is activate  # (the first stays active)
