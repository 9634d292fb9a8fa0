"""``munin campaign``: the batch, its state file, --resume after an interruption, the report
against the baseline campaign."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]


def short_campaign(tmp: Path) -> Path:
    from test_report import short_files

    files = short_files(tmp)
    fr = (REPO / "protocols" / "friction.toml").read_text()
    # 2 runs of 8 of the protocol's speeds (the substitution of a literal list had stopped
    # matching the protocol file, so the "short" campaign ran all of them): checked to apply
    fr, n = re.subn(r"^runs = 3 ", "runs = 2 ", fr, flags=re.M)
    fr, m = re.subn(r"^speeds_rad_s = \[[^\]]*\]", "speeds_rad_s = [0.03, 0.075, 0.13, 0.22, 0.35, 0.6, 1.05, 1.8]", fr, flags=re.M)
    assert n == 1 and m == 1, "protocols/friction.toml: no 'runs = 3' or 'speeds_rad_s = [...]' line to shorten"
    (tmp / "friction_short.toml").write_text(fr)
    text = (REPO / "protocols" / "campaign.toml").read_text()
    text = text.replace('"protocols/friction.toml"', json.dumps(str(tmp / "friction_short.toml")))
    for name, p in files.items():
        text = text.replace(f'"protocols/{name}.toml"', json.dumps(str(p)))
    text = text.replace("seed = 0\n", "seed = 0\nrepeats = 2\n", 1)  # 2 repeats: the statistics work, CI stays short
    c = tmp / "campaign_short.toml"
    c.write_text(text)
    return c


def _runs_by_protocol(data: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in (data / "runs").iterdir():
        proto = tomllib.loads((d / "run.toml").read_text())["protocol"]
        out[proto] = out.get(proto, 0) + 1
    return out


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    """First campaign interrupted after two steps and resumed; a second one after a cable
    replacement (profile cable-replaced) compared with the first."""
    from munin_cli.cli import main

    d = tmp_path_factory.mktemp("campaign")
    cfile = short_campaign(d)
    data, reports = d / "data", d / "reports"
    log: dict = {"data": data, "reports": reports, "file": cfile}

    def cli(*args):
        import contextlib
        import io

        buf, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
            with pytest.raises(SystemExit) as e:
                main([str(a) for a in ("--data-dir", data, "--reports-dir", reports, *args)])
        return int(e.value.code or 0), buf.getvalue(), err.getvalue()

    code, out, err = cli("campaign", cfile, "--max-steps", "2", "--json")
    assert code == 0, err
    log["first_stop"] = json.loads(out.strip().splitlines()[-1])
    log["runs_after_stop"] = _runs_by_protocol(data)
    log["state_after_stop"] = tomllib.loads(Path(log["first_stop"]["state"]).read_text())
    code, out, err = cli("campaign", cfile, "--resume", "--json")
    assert code == 0, err
    log["first"] = json.loads(out.strip().splitlines()[-1])
    log["resume_stderr"] = err
    log["runs_after_first"] = _runs_by_protocol(data)
    log["state_first"] = tomllib.loads(Path(log["first"]["state"]).read_text())
    code, out, err = cli("campaign", cfile, "--profile", "cable-replaced", "--json")
    assert code == 0, err
    log["second"] = json.loads(out.strip().splitlines()[-1])
    log["cli"] = cli
    return log


def test_interrupted_after_two_steps_then_resume_runs_only_the_rest(campaigns):
    stop = campaigns["first_stop"]
    assert "stopped" in stop and not stop["complete"]
    st = campaigns["state_after_stop"]["steps"]
    assert st["friction"]["status"] == "done" and st["observer"]["status"] == "done"
    assert all(st[k]["status"] == "pending" for k in ("step", "spring", "mass"))
    after = campaigns["runs_after_stop"]
    assert set(after) == {"friction"}
    first = campaigns["first"]
    assert first["complete"] and first["campaign_id"] == stop["campaign_id"]
    # the resumed campaign did not redo friction or the observer
    assert campaigns["runs_after_first"]["friction"] == after["friction"]
    s1 = campaigns["state_first"]["steps"]
    for k in ("friction", "observer"):
        assert s1[k]["finished_utc"] == st[k]["finished_utc"]
    assert {"step", "spring", "mass"} <= set(campaigns["runs_after_first"])
    assert "friction: already done" in campaigns["resume_stderr"] and "observer: already done" in campaigns["resume_stderr"]
    for k in ("step", "spring", "mass"):
        assert s1[k]["status"] == "done" and s1[k]["wall_s"] > 0
        assert Path(s1[k]["outputs"]["report"]).is_dir()
    assert first["baseline"] == ""


def test_resume_with_nothing_to_resume_is_exit_2(campaigns):
    code, out, err = campaigns["cli"]("campaign", campaigns["file"], "--resume")
    assert code == 2 and "--resume" in err


def test_second_campaign_compares_with_the_first(campaigns):
    second, first = campaigns["second"], campaigns["first"]
    assert second["baseline"] == first["campaign_id"]
    rep = Path(second["report"])
    fr = pd.read_csv(rep / "friction_compare.csv")
    print()
    print(fr.to_string())
    # cable replaced on joint 2 (Coulomb +50 %, viscous +30 %): only joint 2 changed
    changed = dict(zip(fr.joint, fr.changed))
    assert changed == {1: False, 2: True, 3: False, 4: False}
    side = pd.read_csv(rep / "friction_tables.csv")
    assert {"torque_Nm", "baseline_torque_Nm", "difference_Nm"} <= set(side.columns)
    assert (side[side.joint == 2].difference_Nm.abs().max() > 0.005) and (side[side.joint == 1].difference_Nm.abs().max() < 0.002)
    assert (rep / "friction_tables.png").stat().st_size > 10_000
    timing = pd.read_csv(rep / "steps_timing.csv")
    assert list(timing.step) == ["friction", "observer", "step", "spring", "mass"]
    assert (timing.status == "done").all() and (timing.wall_s > 0).all()
    mass = pd.read_csv(rep / "mass_compare.csv")
    assert mass.baseline_dominant_rad_s.notna().all()
    md = (rep / "report.md").read_text()
    assert first["campaign_id"] in md
    # the summary counts the rows not tested (2 repeats on each side: every row is tested)
    assert {"step_compare", "spring_compare", "mass_compare"} <= set(second["untested"]) <= set(second["changed"])
    assert not any(second["untested"].values())


def test_munin_report_rebuilds_the_campaign_report(campaigns, tmp_path):
    from munin_cli.report import validation as rv

    rep = Path(campaigns["second"]["report"])
    rv._MEMO.clear()  # recomputed from the logs, not from the analyses kept in this process
    code, out, err = campaigns["cli"]("report", rep, "--out", tmp_path / "again")
    assert code == 0, err
    for p in sorted(rep.glob("*.csv")):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "again" / p.name), pd.read_csv(p))


def test_campaign_list_show_discard_and_resume_by_id(campaigns):
    cli = campaigns["cli"]
    code, out, err = cli("campaign", "list", "--json")
    assert code == 0, err
    ids = [c["campaign_id"] for c in json.loads(out.strip().splitlines()[-1])["campaigns"]]
    assert ids == [campaigns["first"]["campaign_id"], campaigns["second"]["campaign_id"]]
    code, out, err = cli("campaign", "show", ids[0][:-1], "--json")  # a unique prefix
    assert code == 0, err
    shown = json.loads(out.strip().splitlines()[-1])
    assert shown["campaign_id"] == ids[0] and shown["repeats"] == 2
    # the campaign's validations used its own friction table and observer (pinned ids)
    st = shown["steps"]
    assert shown["stores"] == {"observer": st["observer"]["outputs"]["observer"], "friction_table": st["friction"]["outputs"]["table_id"]}
    for k in ("step", "spring", "mass"):
        assert st[k]["outputs"]["friction_table"] == shown["stores"]["friction_table"]
        assert st[k]["outputs"]["observer"] == shown["stores"]["observer"]
    code, out, err = cli("campaign", "show", "nope")
    assert code == 2 and "no campaign 'nope'" in err
    code, out, err = cli("campaign", "--resume", "--id", ids[0])
    assert code == 2 and "is complete" in err


def test_a_rejected_campaign_creates_nothing(tmp_path, run_cli):
    bad = tmp_path / "bad.toml"
    text = (REPO / "protocols" / "campaign.toml").read_text().replace('"protocols/mass.toml"', '"protocols/nope.toml"')
    bad.write_text(text)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign", bad)
    assert r.exit_code == 2 and "nope.toml" in r.stderr
    assert not (tmp_path / "d" / "campaigns").exists() and not (tmp_path / "d" / "runs").exists()


def test_two_campaigns_at_the_same_time_use_only_their_own_stores(tmp_path):
    """Two campaign processes started together on one data dir: every run of each uses the
    friction table and observer its own campaign produced (the ids in every run.toml)."""
    import subprocess
    import sys

    cfile = short_campaign(tmp_path)
    text = cfile.read_text().replace('steps = ["friction", "observer", "step", "spring", "mass"]', 'steps = ["friction", "observer", "mass"]')
    text = text.replace("\n[step]\n", "\n[unused_step]\n").replace("\n[spring]\n", "\n[unused_spring]\n")
    import re

    text = re.sub(r"\n\[unused_(step|spring)\]\nprotocol_file = [^\n]*\n", "\n", text)
    cfile.write_text(text)
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(data), "--reports-dir", str(tmp_path / "reports"), "campaign", str(cfile),
           "--workers", "1", "--json"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO) for _ in range(2)]
    outs = []
    for p in procs:
        o, e = p.communicate(timeout=600)
        assert p.returncode == 0, e
        outs.append(json.loads(o.strip().splitlines()[-1]))
    assert outs[0]["campaign_id"] != outs[1]["campaign_id"]
    assert outs[0]["stores"]["friction_table"] != outs[1]["stores"]["friction_table"]
    assert outs[0]["stores"]["observer"] != outs[1]["stores"]["observer"]
    from munin_cli import logs
    from munin_cli.protocols import campaign as pc

    for out in outs:
        _, st = pc.find_campaign(data, out["campaign_id"])
        for d in st["steps"]["mass"]["outputs"]["run_dirs"]:
            meta = logs.read_meta(d)
            assert meta["friction_table"] == out["stores"]["friction_table"]
            assert meta["plan"]["observer"] == out["stores"]["observer"]


@pytest.mark.parametrize("args, expected", [
    # --id without --resume ran a whole new campaign and ignored the id
    (("--id", "nope"), "munin: error: --id: goes with --resume (the campaign to continue)"),
    # an id that names no campaign was 'no unfinished campaign', as if there were nothing to resume
    (("--resume", "--id", "nope"), "munin: error: --id: no campaign 'nope' under "),
    # dask's ValueError for an address it cannot parse was a traceback (exit 1)
    (("--scheduler", "foo"), "munin: error: --scheduler: expected an address tcp://HOST:PORT, got 'foo'"),
    (("--scheduler", "tcp://127.0.0.1:x"), "munin: error: --scheduler: expected an address tcp://HOST:PORT, got 'tcp://127.0.0.1:x'"),
])
def test_campaign_option_errors_are_one_line_and_run_nothing(tmp_path, run_cli, args, expected):
    pytest.importorskip("dask.distributed") if "--scheduler" in args else None
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign", *args)
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(expected), r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "d" / "runs").exists()


def _step_compare_rows() -> pd.DataFrame:
    # 4 grid rows (one changed) and 2 comparison rows (one changed), as report.campaign builds them
    return pd.DataFrame({"axis": ["x"] * 6, "group": ["grid"] * 4 + ["comparison"] * 2, "zeta": [1.0, 0.5, 0.2, 0.2, 0.5, 0.5],
                         "changed": [False, True, False, False, False, True], "tested": [True] * 6})


def test_the_step_table_of_the_report_shows_every_changed_row():
    # the summary counted the grid's changed rows ("8 of 36 rows changed") but the markdown
    # table showed only the comparison group, so 6 of the 8 were on no page of report.md
    from munin_cli.report.campaign import shown_rows

    df = _step_compare_rows()
    shown = shown_rows("step_compare", df)
    assert int(shown.changed.sum()) == int(df.changed.sum()) == 2
    assert (shown.group == "comparison").sum() == 2 and len(shown) == 3
    assert len(shown_rows("mass_compare", df)) == len(df)


def _state(cid: str, seed: int, **kw) -> dict:
    return {"campaign_id": cid, "file": "c.toml", "profile": "realistic", "seed": seed, "baseline": "previous",
            "order": ["observer"], "steps": {"observer": {"status": "done", "wall_s": 0.1, "outputs": {"observer": "o"}}}, **kw}


def test_the_report_says_when_the_baseline_drew_the_same_noise(tmp_path):
    # two simulator campaigns with the same seed draw the same noise in every repeat: on
    # identical conditions every difference is exactly 0 and p = 1, which the report
    # presented as a test result with nothing to say that the samples were one and the same
    from munin_cli.report.campaign import build, shared_seed_note

    base = _state("20260101T000000Z-campaign-a", 0)
    assert "same seed (0)" in shared_seed_note(_state("20260102T000000Z-campaign-b", 0), base)
    assert shared_seed_note(_state("20260102T000000Z-campaign-b", 1), base) == ""
    assert shared_seed_note(_state("20260102T000000Z-campaign-b", 0, backend="udp"), base) == ""  # the seed drives no noise on hardware
    assert shared_seed_note(_state("20260102T000000Z-campaign-b", 0), None) == ""
    build(_state("20260102T000000Z-campaign-b", 0), base, tmp_path / "same", data_dir=tmp_path / "d")
    assert "same seed (0)" in (tmp_path / "same" / "report.md").read_text()
    build(_state("20260102T000000Z-campaign-b", 1), base, tmp_path / "other", data_dir=tmp_path / "d")
    assert "same seed" not in (tmp_path / "other" / "report.md").read_text()


def test_the_friction_comparison_states_its_own_family():
    # it said "Holm-corrected over the rows and quantities of the comparison" (the validations'
    # words); the family is every compared velocity of every joint
    import numpy as np

    from munin_cli.protocols import friction as pf

    v = [0.1, 0.5]
    rows = pd.DataFrame({"joint": [1, 1, 2, 2], "velocity_rad_s": v * 2, "torque_Nm": [0.01] * 4, "kept": [True] * 4})
    pts = pd.DataFrame({"joint": np.repeat([1, 1, 2, 2], 3), "velocity_rad_s": np.repeat(v * 2, 3),
                        "torque_Nm": 0.01 + 1e-4 * np.tile([0.0, 1.0, 2.0], 4)})
    test = pf.compare(rows, pts, rows, pts)["test"]
    assert "every compared velocity of every joint (4)" in test and "rows and quantities" not in test


def test_the_campaign_docs_name_every_option_and_no_single_run_claim(run_cli):
    # docs/validation.md's campaign section said the validations had one run per condition with
    # a floor standing in for the spread (they run 5 repeats, Welch + Holm) and left out
    # --repeats, --workers, --scheduler and --id
    text = (REPO / "docs" / "validation.md").read_text(encoding="utf-8")
    section = text[text.index("## Campaign"):]
    r = run_cli("campaign", "run", "--help")
    opts = set(re.findall(r"(--[a-z][a-z-]+)", r.stdout)) - {"--help", "--device", "--device-file", "--json"}
    assert {"--repeats", "--workers", "--scheduler", "--id", "--resume"} <= opts
    assert [o for o in sorted(opts) if o not in section] == []
    assert "one run per condition" not in section and "3 x the combined" not in section


def test_the_summary_of_a_campaign_without_baseline_gives_no_verdict(tmp_path, run_cli, monkeypatch):
    # it printed "mass_compare: 0 of 6 rows changed (6 not tested)": a count of changes when
    # nothing was compared
    from munin_cli.commands import campaign as cmd

    out = {"campaign_id": "c", "steps": {"mass": {"status": "done", "wall_s": 1.0}}, "wall_s": 1.0, "repeats": 5, "baseline": "",
           "changed": {"mass_compare": 0}, "compared": {"mass_compare": 6}, "untested": {"mass_compare": 6}, "report": "r"}
    monkeypatch.setattr(cmd, "run_campaign", lambda *a, **k: out)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign", "--workers", "1")
    assert r.exit_code == 0, r.stderr
    assert "nothing compared (no baseline campaign)" in r.stdout and "rows changed" not in r.stdout
    out.update(baseline="b", untested={"mass_compare": 0})
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign", "--workers", "1")
    assert "baseline b; mass_compare: 0 of 6 rows changed;" in r.stdout


@pytest.mark.parametrize("text, expected", [
    # it was "--profile: expected ..." (no --profile given; the file and key not named)
    ('profile = "bogus"\nsteps = ["observer"]\n', "{f}: key 'profile': expected one of ideal, realistic, cable-replaced, got 'bogus'"),
    # it was "FILE: protocols/nosuch.toml: file not found" (neither the campaign file nor its key)
    ('steps = ["step"]\n[step]\nprotocol_file = "protocols/nosuch.toml"\n',
     "{f}: key 'step.protocol_file': protocols/nosuch.toml: file not found"),
    ('steps = ["friction"]\n[friction]\nprotocol_file = "protocols/nosuch.toml"\n',
     "{f}: key 'friction.protocol_file': protocols/nosuch.toml: file not found"),
    # an unknown baseline id: every step ran, then the report failed and the campaign was marked complete
    ('baseline = "nosuch"\nsteps = ["observer"]\n', "{f}: key 'baseline': expected 'previous', 'none' or the id of a campaign under "),
])
def test_campaign_file_errors_name_the_file_and_key_before_the_first_step(tmp_path, run_cli, text, expected):
    f = tmp_path / "c.toml"
    f.write_text(text)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign", f, "--repeats", "1", "--max-steps", "1")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("munin: error: " + expected.format(f=f)), r.stderr
    assert "campaign [1/1]" not in r.stderr  # no step ran
    assert not (tmp_path / "d" / "campaigns").exists() and not (tmp_path / "d" / "observers").exists()


def test_a_campaign_whose_report_fails_is_not_complete_and_resume_builds_it(tmp_path, monkeypatch):
    """The report failed after every step: the campaign was listed 'complete' and `--resume`
    found nothing to resume (the steps' results never reached a report)."""
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.errors import InputError
    from munin_cli.jobs import campaign as jc
    from munin_cli.protocols import campaign as pc
    from munin_cli.report import campaign as rc

    f = tmp_path / "c.toml"
    f.write_text('steps = ["observer", "mass"]\nbaseline = "none"\nrepeats = 1\n')
    context = Context(data_dir=tmp_path / "d", reports_dir=tmp_path / "r")
    spec = resolve_device("sim", None, context)
    ran = []
    fns = {k: (lambda k: lambda _s, _st: ran.append(k) or {})(k) for k in pc.STEP_KINDS}

    def broken(*_a, **_k):
        raise InputError("report: cannot be built")

    monkeypatch.setattr(rc, "build", broken)
    with pytest.raises(InputError) as e:
        jc.run_campaign(context, spec, f, show_progress=False, functions=fns)
    assert ran == ["observer", "mass"]
    (state,) = pc.list_campaigns(context.data_dir)
    cid = state["campaign_id"]
    assert f"`munin campaign --resume --id {cid}`" in str(e.value)
    assert pc.steps_done(state) and not pc.is_complete(state)
    assert pc.find_resumable(context.data_dir)[1]["campaign_id"] == cid
    finished = state["finished_utc"]
    monkeypatch.setattr(rc, "build", lambda *_a, **_k: {"baseline": "", "changed": {}})
    out = jc.run_campaign(context, spec, None, resume=True, show_progress=False, functions=fns)
    assert ran == ["observer", "mass"] and out["campaign_id"] == cid and out["complete"]
    (state,) = pc.list_campaigns(context.data_dir)
    assert pc.is_complete(state) and state["finished_utc"] == finished  # when its steps finished, not when the report was built


def test_a_stopped_campaign_says_so_once_with_the_command_to_go_on_and_show_has_no_nan(tmp_path, run_cli):
    # the stop line was on stdout and again on stderr, saying only 'rerun with --resume';
    # `campaign show` gave a step not run 'nan s'
    f = tmp_path / "c.toml"
    f.write_text('steps = ["observer", "mass"]\nbaseline = "none"\n')
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "campaign")
    r = run_cli(*base, f, "--repeats", "1", "--max-steps", "1")
    assert r.exit_code == 0, r.stderr
    line = r.stdout.strip().splitlines()[-1]
    cid = line.split()[1].rstrip(":")
    assert line == f"campaign {cid}: stopped after 1 step (--max-steps); go on with `munin campaign --resume --id {cid}`", r.stdout
    assert "stopped after" not in r.stderr, r.stderr
    r = run_cli(*base, "show", cid)
    assert r.exit_code == 0, r.stderr
    (mass,) = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("mass ")]
    assert "nan" not in r.stdout and mass.split() == ["mass", "pending", "-"], r.stdout


def test_campaign_list_of_a_hardware_campaign_names_no_profile_or_seed():
    """A campaign on the hardware was listed with 'profile realistic' and shown with 'seed 0'
    (the file's simulator settings, which nothing on the device uses)."""
    from munin_cli.commands.campaign import _fmt_state

    hw = {"campaign_id": "c1", "backend": "udp", "profile": "realistic", "seed": 0, "repeats": 1, "steps": {}}
    sim = {**hw, "campaign_id": "c2", "backend": "sim"}
    assert "  hardware  " in _fmt_state(hw) and "profile" not in _fmt_state(hw)
    assert "  profile realistic  " in _fmt_state(sim)
