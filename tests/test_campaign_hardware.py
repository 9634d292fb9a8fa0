"""A campaign on hardware asks the operator at its steps (links off for friction, back on
before the validations, motors on) and leaves nothing behind when refused before anything ran.
It could not run at all: the friction step was given no way to ask, so every hardware campaign
ended at once in 'not confirmed that the second links are removed' and left a failed campaign."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ORDER = ("friction", "observer", "step", "spring", "mass")


@pytest.fixture
def hw_campaign(tmp_path, monkeypatch):
    """``run(answers)``: run_campaign of the default campaign file on a udp:// device with fake
    steps (the friction one asks its question through ``confirm`` as identify-friction does);
    returns (events, context): the questions asked and the steps run, in order."""
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.errors import Declined
    from munin_cli.jobs import campaign as jc
    from munin_cli.jobs.friction import HARDWARE_PROMPT

    monkeypatch.setattr(jc, "_report", lambda *_a: {"report": "", "baseline": "", "changed": {}, "compared": {}, "untested": {}})
    context = Context(data_dir=tmp_path / "data", reports_dir=tmp_path / "reports")
    spec = resolve_device("udp://127.0.0.1:9", None, context)
    events: list = []

    def run(answers: dict, campaign_file: Path = REPO / "protocols" / "campaign.toml", **kw):
        def confirm(text):
            events.append(("ask", text))
            return answers.get(text, True)

        def step(kind):
            def fn(_step, _state):
                if kind == "friction" and not confirm(HARDWARE_PROMPT):
                    raise Declined("not confirmed that the second links are removed")
                events.append(("run", kind))
                return {}

            return fn

        events.clear()
        jc.run_campaign(context, spec, campaign_file, functions={k: step(k) for k in ORDER},
                        show_progress=False, confirm=confirm, **kw)
        return list(events), context

    return run


def test_the_links_go_back_on_before_the_first_validation(hw_campaign):
    from munin_cli.jobs.campaign import REATTACH_PROMPT
    from munin_cli.jobs.friction import HARDWARE_PROMPT

    events, _ = hw_campaign({})
    assert events == [("ask", HARDWARE_PROMPT), ("run", "friction"), ("run", "observer"), ("ask", REATTACH_PROMPT),
                      ("run", "step"), ("run", "spring"), ("run", "mass")]


def test_the_links_on_question_follows_the_friction_step_wherever_it_is(hw_campaign, tmp_path):
    """A campaign whose steps put a validation before the friction step: that one runs on the
    assembled device as it is (no links-on question: they were never off), and the validation
    after the friction step is asked for first. (The question was asked once, before the first
    validation whatever the order: the wrong question before the step validation, none before
    the mass validation, which then ran with the links off.)"""
    from munin_cli.jobs.campaign import REATTACH_PROMPT
    from munin_cli.jobs.friction import HARDWARE_PROMPT

    cfile = tmp_path / "order.toml"
    cfile.write_text('steps = ["step", "friction", "observer", "mass", "spring"]\nbaseline = "none"\n')
    events, _ = hw_campaign({}, campaign_file=cfile)
    assert events == [("run", "step"), ("ask", HARDWARE_PROMPT), ("run", "friction"), ("run", "observer"), ("ask", REATTACH_PROMPT),
                      ("run", "mass"), ("run", "spring")]


def test_a_campaign_refused_at_its_first_question_leaves_nothing(hw_campaign, tmp_path):
    from munin_cli.errors import Declined
    from munin_cli.jobs.friction import HARDWARE_PROMPT

    with pytest.raises(Declined):
        hw_campaign({HARDWARE_PROMPT: False})
    assert not list((tmp_path / "data" / "campaigns").glob("*/state.toml")), "a campaign that never ran was left behind"


def test_refused_at_the_links_on_question_the_campaign_stays_resumable(hw_campaign, tmp_path):
    import tomllib

    from munin_cli.errors import Declined
    from munin_cli.jobs.campaign import REATTACH_PROMPT

    with pytest.raises(Declined, match="back on"):
        hw_campaign({REATTACH_PROMPT: False})
    states = list((tmp_path / "data" / "campaigns").glob("*/state.toml"))
    assert len(states) == 1  # friction and observer done: kept, to resume
    st = tomllib.loads(states[0].read_text())
    assert st["steps"]["friction"]["status"] == "done" and st["steps"]["observer"]["status"] == "done"
    # resumed (the friction step done: where the links are is not known): asked again first
    events, _ = hw_campaign({}, resume=True)
    assert events == [("ask", REATTACH_PROMPT), ("run", "step"), ("run", "spring"), ("run", "mass")]


def test_without_a_terminal_and_without_yes_a_hardware_campaign_is_refused_first(run_cli, tmp_path):
    r = run_cli("--data-dir", tmp_path / "d", "campaign", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("munin: error: --yes: a campaign on hardware asks the operator"), r.stderr
    assert not (tmp_path / "d" / "campaigns").exists()


def test_a_question_pauses_the_live_progress_bar():
    """An operator's question on a terminal: the live bar is stopped while it waits (its
    redraw went over the question and the typed answer), nothing is drawn, then it goes on."""
    import io
    import time

    from munin_cli.progress import Progress

    stream = io.StringIO()
    p = Progress("campaign", total=2, stream=stream, mode_="rich", delay_s=0.0)
    try:
        for _ in range(100):  # its ticker starts the live display
            if p._rich is not None:
                break
            time.sleep(0.02)
        assert p._rich is not None and p._rich.live.is_started
        with p.paused():
            assert not p._rich.live.is_started
            n = len(stream.getvalue())
            time.sleep(0.6)  # two ticks of the ticker
            assert len(stream.getvalue()) == n  # nothing drawn over the question
        assert p._rich.live.is_started
    finally:
        p.close()
