"""``munin campaign discard ID`` gives up the friction table and observer the campaign made
active: the ones active before it are active again (none when there were none, or when they
are gone since), one line per store says so, and the tables and observer files stay."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def tiny_friction(tmp: Path) -> Path:
    """The friction protocol with 2 runs and 3 speeds (about a second on the simulator)."""
    import re

    text = (REPO / "protocols" / "friction.toml").read_text()
    text = text.replace("runs = 3 ", "runs = 2 ")
    text, n = re.subn(r"(?m)^speeds_rad_s = \[[^\]]*\]", "speeds_rad_s = [0.1, 0.45, 1.4]", text)
    assert n == 1
    p = tmp / "friction_tiny.toml"
    p.write_text(text)
    return p


def campaign_file(tmp: Path, steps: list[str], name: str) -> Path:
    text = (f"steps = {json.dumps(steps)}\nbaseline = \"none\"\nrepeats = 1\n"
            + (f"[friction]\nprotocol_file = {json.dumps(str(tiny_friction(tmp)))}\n" if "friction" in steps else ""))
    p = tmp / f"{name}.toml"
    p.write_text(text)
    return p


@pytest.fixture
def lab(tmp_path):
    data, reports = tmp_path / "data", tmp_path / "reports"

    def cli(*args):
        from munin_cli.cli import main

        buf, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
            with pytest.raises(SystemExit) as e:
                main([str(a) for a in ("--data-dir", data, "--reports-dir", reports, *args)])
        return int(e.value.code or 0), buf.getvalue(), err.getvalue()

    def campaign(steps, name):
        code, out, err = cli("campaign", campaign_file(tmp_path, steps, name), "--workers", "1", "--json")
        assert code == 0, err
        return json.loads(out.strip().splitlines()[-1])

    def active():
        from munin_cli import friction_store
        from munin_cli.control import observer_store

        return friction_store.active_id(data / "friction"), observer_store.active_name(data / "observers")

    return {"cli": cli, "campaign": campaign, "active": active, "data": data, "tmp": tmp_path}


def _before(lab) -> tuple[str, str]:
    """A friction table and an observer made active by hand, before any campaign."""
    cli = lab["cli"]
    code, out, err = cli("identify-friction", "--protocol", tiny_friction(lab["tmp"]), "--tag", "before", "--json")
    assert code == 0, err
    table = json.loads(out.strip().splitlines()[-1])["table_id"]
    code, out, err = cli("place-observer", "--name", "obs-before", "--json")
    assert code == 0, err
    assert lab["active"]() == (table, "obs-before")
    return table, "obs-before"


def test_discard_makes_the_stores_active_before_the_campaign_active_again(lab):
    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.protocols import campaign as pc

    table0, obs0 = _before(lab)
    out = lab["campaign"](["friction", "observer"], "fo")
    mine = out["stores"]
    assert lab["active"]() == (mine["friction_table"], mine["observer"]) != (table0, obs0)
    # the campaign recorded, when it made its own active, which ones were before
    _, st = pc.find_campaign(lab["data"], out["campaign_id"])
    assert st["steps"]["friction"]["outputs"]["active_before"] == table0
    assert st["steps"]["observer"]["outputs"]["active_before"] == obs0

    code, text, err = lab["cli"]("campaign", "discard", out["campaign_id"])
    assert code == 0, err
    lines = text.strip().splitlines()
    assert lines[0] == f"campaign {out['campaign_id']} discarded"
    assert lines[1] == f"friction table: {table0} is active again, as before the campaign (its {mine['friction_table']} was active)"
    assert lines[2] == f"observer: {obs0} is active again, as before the campaign (its {mine['observer']} was active)"
    assert len(lines) == 3
    assert lab["active"]() == (table0, obs0)
    # what the next run-admittance / validate uses
    assert active_friction_table(lab["data"]) == table0 and active_observer(lab["data"]) == obs0
    # the campaign's state is gone, its table and observer file stay
    assert not (pc.campaigns_dir(lab["data"]) / out["campaign_id"]).exists()
    assert (lab["data"] / "friction" / mine["friction_table"] / "table.parquet").is_file()
    assert (lab["data"] / "observers" / f"{mine['observer']}.toml").is_file()


def test_discard_when_the_stores_before_are_gone_leaves_none_active(lab):
    import shutil

    table0, obs0 = _before(lab)
    out = lab["campaign"](["friction", "observer"], "fo")
    shutil.rmtree(lab["data"] / "friction" / table0)  # removed by hand meanwhile
    (lab["data"] / "observers" / f"{obs0}.toml").unlink()
    code, text, err = lab["cli"]("campaign", "discard", out["campaign_id"], "--json")
    assert code == 0, err
    res = json.loads(text.strip().splitlines()[-1])
    assert res["campaign_id"] == out["campaign_id"]
    fr, ob = res["stores"]["friction_table"], res["stores"]["observer"]
    assert fr["active"] == "" and fr["changed"] and f"{table0}, active before the campaign, is gone" in fr["line"]
    assert "munin friction activate ID" in fr["line"]
    assert ob["active"] == "" and f"{obs0}, active before the campaign, is gone" in ob["line"] and "thesis defaults" in ob["line"]
    assert lab["active"]() == (None, None)


def test_discarding_an_earlier_campaign_first_does_not_bring_its_stores_back(lab):
    """Campaign A replaced the stores active before it, campaign B replaced A's. Discarding A
    (B's stay active), then B, makes the stores from before A active again, not A's: B's
    record of what to restore is moved past the discarded A."""
    from munin_cli.protocols import campaign as pc

    table0, obs0 = _before(lab)
    a = lab["campaign"](["friction", "observer"], "a")
    b = lab["campaign"](["friction", "observer"], "b")
    _, st_b = pc.find_campaign(lab["data"], b["campaign_id"])
    assert st_b["steps"]["friction"]["outputs"]["active_before"] == a["stores"]["friction_table"]
    assert st_b["steps"]["observer"]["outputs"]["active_before"] == a["stores"]["observer"]
    pinned = dict(st_b.get("stores", {}))
    code, text, err = lab["cli"]("campaign", "discard", a["campaign_id"])
    assert code == 0, err
    assert lab["active"]() == (b["stores"]["friction_table"], b["stores"]["observer"])
    _, st_b = pc.find_campaign(lab["data"], b["campaign_id"])
    assert st_b["steps"]["friction"]["outputs"]["active_before"] == table0
    assert st_b["steps"]["observer"]["outputs"]["active_before"] == obs0
    assert dict(st_b.get("stores", {})) == pinned  # the stores its steps use are untouched
    code, text, err = lab["cli"]("campaign", "discard", b["campaign_id"])
    assert code == 0, err
    lines = text.strip().splitlines()
    assert lines[1] == f"friction table: {table0} is active again, as before the campaign (its {b['stores']['friction_table']} was active)"
    assert lines[2] == f"observer: {obs0} is active again, as before the campaign (its {b['stores']['observer']} was active)"
    assert lab["active"]() == (table0, obs0)


def test_report_of_a_discarded_campaign_says_it_cannot_be_rebuilt(lab):
    out = lab["campaign"](["observer"], "o")
    report = Path(out["report"])
    assert (report / "report.md").is_file() and report.name == out["campaign_id"]  # one id for the campaign and its report
    code, text, err = lab["cli"]("campaign", "discard", out["campaign_id"])
    assert code == 0, err
    code, text, err = lab["cli"]("report", report)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("munin: error: ")
    assert f"campaign {out['campaign_id']}'s state is not in" in lines[0] and "munin campaign discard" in lines[0]
    assert "cannot be rebuilt" in lines[0]
    assert (report / "report.md").is_file()  # left as it is


def test_discard_keeps_a_store_made_active_after_the_campaign(lab):
    table0, obs0 = _before(lab)
    out = lab["campaign"](["observer"], "o")
    code, text, err = lab["cli"]("place-observer", "--name", "obs-later")  # the user moved on
    assert code == 0, err
    code, text, err = lab["cli"]("campaign", "discard", out["campaign_id"])
    assert code == 0, err
    lines = text.strip().splitlines()
    assert lines[1] == f"friction table: {table0} stays active (the campaign made none active)"
    assert lines[2] == f"observer: obs-later stays active (not the campaign's {out['stores']['observer']})"
    assert lab["active"]() == (table0, "obs-later")


def test_discard_of_a_campaign_whose_state_does_not_record_what_was_active(lab):
    """A state without ``active_before`` falls back on the stores pinned when the campaign
    started; one with neither makes none active and says why."""
    from munin_cli.protocols import campaign as pc

    _, obs0 = _before(lab)
    for strip_stores, expect in ((False, obs0), (True, None)):
        out = lab["campaign"](["observer"], "o")
        cdir, st = pc.find_campaign(lab["data"], out["campaign_id"])
        del st["steps"]["observer"]["outputs"]["active_before"]
        if strip_stores:
            del st["stores"]
        pc.write_state(cdir, st)
        code, text, err = lab["cli"]("campaign", "discard", out["campaign_id"])
        assert code == 0, err
        line = text.strip().splitlines()[2]
        assert lab["active"]()[1] == expect
        if expect:
            assert line.startswith(f"observer: {obs0} is active again")
        else:
            assert "no observer is active now" in line and "does not say which was active before" in line


def test_discard_of_no_such_campaign_is_exit_2(lab):
    code, out, err = lab["cli"]("campaign", "discard", "nope")
    assert code == 2 and err.strip().splitlines() == [f"munin: error: ID: no campaign 'nope' under {lab['data'] / 'campaigns'}"]
