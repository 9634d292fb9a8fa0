"""A campaign on hardware asks the operator at its steps (links off for friction, back on
before the validations, motors on) and leaves nothing behind when refused before anything ran.
It could not run at all: the friction step was given no way to ask, so every hardware campaign
ended at once in 'not confirmed that the second links are removed' and left a failed campaign.
The last test runs a whole campaign against the device emulator, which the operator's answer
to the links-on question turns from decoupled into assembled (DeviceEmulator.reattach_links)."""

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
    import re
    import tomllib

    from munin_cli.errors import Declined
    from munin_cli.jobs.campaign import REATTACH_PROMPT

    with pytest.raises(Declined, match="back on") as refused:
        hw_campaign({REATTACH_PROMPT: False})
    # the line says the campaign is kept and how to go on (it said only why it stopped)
    assert re.search(r"; campaign \S+ is kept \(steps done: friction, observer\): go on with `munin campaign --resume --id \S+ "
                     r"--device udp://127\.0\.0\.1:9`$", str(refused.value)), str(refused.value)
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


def _short_hardware_campaign(tmp: Path) -> Path:
    """A campaign file of every step with short protocol files (the emulator runs in real time):
    friction 2 runs of 2 speeds, a step in x (one variant, 0.6 s), a spring in x (one offset),
    masses of 1 kg (2 s); one repeat, no baseline. Each substitution is checked to apply."""
    import json
    import re

    from conftest import short_mass_protocol

    def sub(text: str, pattern: str, repl: str, what: str) -> str:
        text, n = re.subn(pattern, repl, text, count=1, flags=re.M)
        assert n == 1, f"{what}: no line matching {pattern!r} to shorten"
        return text

    fr = (REPO / "protocols" / "friction.toml").read_text()
    fr = sub(fr, r"^runs = 3 ", "runs = 2 ", "friction.toml")
    fr = sub(fr, r"^speeds_rad_s = \[[^\]]*\]", "speeds_rad_s = [0.13, 1.0]", "friction.toml")
    st = (REPO / "protocols" / "step.toml").read_text()
    st = sub(st, r"^axes = \[[^\]]*\]", 'axes = ["x"]', "step.toml")
    st = sub(st, r"^duration_s = [0-9.]+ ", "duration_s = 0.6 ", "step.toml")
    st = sub(st, r"^kpd_scales = \[[^\]]*\]", "kpd_scales = []", "step.toml")
    st = sub(st, r"^variants = \[[^\]]*\]", 'variants = ["full"]', "step.toml")
    sp = (REPO / "protocols" / "spring.toml").read_text()
    sp = sub(sp, r"^axes = \[[^\]]*\]", 'axes = ["x"]', "spring.toml")
    sp = sub(sp, r"^anchor_offsets_m\.x = \[[^\]]*\]", "anchor_offsets_m.x = [0.0, -0.03, 0.0]", "spring.toml")
    files = {"friction": tmp / "friction_hw.toml", "step": tmp / "step_hw.toml", "spring": tmp / "spring_hw.toml"}
    for (name, path), text in zip(files.items(), (fr, st, sp)):
        path.write_text(text, encoding="utf-8")
    files["mass"] = short_mass_protocol(tmp, md_kg=(1.0,), duration_s=2.0, name="mass_hw.toml")
    text = (REPO / "protocols" / "campaign.toml").read_text()
    text = sub(text, r"^baseline = .*$", 'baseline = "none"\nrepeats = 1', "campaign.toml")
    for name, path in files.items():
        assert f'"protocols/{name}.toml"' in text, name
        text = text.replace(f'"protocols/{name}.toml"', json.dumps(str(path)))
    c = tmp / "campaign_hw.toml"
    c.write_text(text, encoding="utf-8")
    return c


def test_a_hardware_campaign_end_to_end_against_the_emulator(tmp_path):
    """The whole campaign on the hardware path: an emulator started with the second links and
    handle removed, homed as a lab homes (before taking the links off, same power cycle: the
    record of the emulator's offsets, as in tests/test_udp_emulator.py); friction identified
    on it, the observer placed; at the links-on question the operator puts them back on
    (DeviceEmulator.reattach_links, the handle at the centre) and the step, spring and mass
    validations run on the assembled device with the same homing. Every step is done, the
    friction table comes from the decoupled runs, the validation runs are udp runs of the
    assembled mechanism after the links went on, the motors are off at the end."""
    import time
    import tomllib

    from test_udp_emulator import RELAXED_S, _home_record, emulator_info, relaxed_device_file

    from munin_cli import friction_store
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.device.emulator import DeviceEmulator
    from munin_cli.jobs.campaign import REATTACH_PROMPT, run_campaign
    from munin_cli.jobs.friction import HARDWARE_PROMPT
    from munin_cli.logs import read_meta

    cfile = _short_hardware_campaign(tmp_path)
    context = Context(data_dir=tmp_path / "data", reports_dir=tmp_path / "reports")
    relaxed_device_file(context.data_dir)  # not a test of the 20 ms reply timeout (see there)
    # not a test of the watchdog either; the emulator waits for a stalled host (its default): the
    # campaign's host loop shares this interpreter with the emulator's thread (the confirm
    # callback reaches the emulator), and its reports and fits stall it now and then (measured
    # here: 35-39 s wall, 54-58 s with another process keeping one of the 2 cores busy)
    emu = DeviceEmulator(resolve_device("sim", None, context).params, seed=41, watchdog_s=RELAXED_S, decoupled=True).start()
    asked: list[tuple[str, int, bool]] = []  # (question, runs so far, links off at that moment)

    def runs_so_far() -> int:
        return len(list(context.runs_dir.iterdir())) if context.runs_dir.exists() else 0

    def confirm(text: str) -> bool:
        asked.append((text, runs_so_far(), emu.decoupled))
        if text == REATTACH_PROMPT:
            emu.reattach_links(p0=(0.0, 0.0, 0.0))
        return True

    t0 = time.perf_counter()
    try:
        _home_record(context.data_dir, emu)
        spec = resolve_device(emu.url, None, context)
        out = run_campaign(context, spec, cfile, show_progress=False, confirm=confirm, yes=True)
    finally:
        emu.stop()
    wall = time.perf_counter() - t0
    info = emulator_info(emu)
    print(f"\nhardware campaign against the emulator: {wall:.1f} s wall; steps "
          f"{ {k: round(v['wall_s'] or 0.0, 1) for k, v in out['steps'].items()} }{info}")
    assert emu.error is None, info
    # the operator was asked twice: links off before the first friction run, on before the first validation run
    n_friction = 2
    assert [(q, n) for q, n, _ in asked] == [(HARDWARE_PROMPT, 0), (REATTACH_PROMPT, n_friction)], asked
    assert [off for _, _, off in asked] == [True, True] and not emu.decoupled
    (t_on, what), = emu.link_changes
    assert what == "on"
    # every step done, the campaign complete with its report
    assert out["complete"] and list(out["steps"]) == list(ORDER), out["steps"]
    assert all(v["status"] == "done" for v in out["steps"].values()), out["steps"]
    state = tomllib.loads(Path(out["state"]).read_text())
    assert state["backend"] == "udp" and all(state["steps"][k]["status"] == "done" for k in ORDER)
    assert state.get("report") and Path(state["report"]).is_dir()
    # the friction table: identified from the decoupled runs before the links went on
    steps = state["steps"]
    table_id = steps["friction"]["outputs"]["table_id"]
    assert friction_store.active_id(context.friction_dir) == table_id
    fr_runs = steps["friction"]["outputs"]["run_dirs"]
    assert len(fr_runs) == n_friction
    for d in fr_runs:
        meta = read_meta(d)
        assert meta["plan"]["device"]["backend"] == "udp" and meta["plan"]["device"]["decoupled"] is True, meta["plan"]["device"]
        assert meta["end_reason"] == "completed" and meta["hardware"]["timing"]["ticks"] > 0
        assert meta["t_end_s"] <= t_on + 1e-9  # (device time: the emulator's clock)
    # the validations: udp runs of the assembled mechanism, after the links went on, with the
    # campaign's own friction table and observer, and the homing taken before (no new homing)
    for kind in ("step", "spring", "mass"):
        o = steps[kind]["outputs"]
        assert o["friction_table"] == table_id and o["observer"] == steps["observer"]["outputs"]["observer"], (kind, o)
        assert o["run_dirs"], kind
        for d in o["run_dirs"]:
            meta = read_meta(d)
            dev = meta["plan"]["device"]
            assert dev["backend"] == "udp" and not dev.get("decoupled", False), (kind, dev)
            assert meta["end_reason"] == "completed", (kind, meta["end_reason"], meta.get("end_detail"))
            assert meta["hardware"]["boot_id"] == emu.boot_id and meta["hardware"]["homed_utc"] == "2026-01-01T00:00:00Z"
            assert meta["t_end_s"] - meta["n_ticks"] * meta["sample_time_s"] >= t_on - 1e-9, (kind, meta["t_end_s"], t_on)
    # the step happened on the closed chain: from -2.5 cm to about +2.5 cm without running away
    import pandas as pd

    st = pd.read_csv(Path(steps["step"]["outputs"]["report"]) / "steps.csv")
    assert 0 < st.overshoot_pct.iloc[0] < 60 and abs(st.steady_error.iloc[0]) < 0.005, st.iloc[0].to_dict()
    # the motors were left off: the last tick before the emulator stopped had them disabled
    rep = emu.report()
    assert rep["enabled_at_stop"] is False and rep["applied_A_at_stop"] == [0.0] * 4, info


def test_yes_is_refused_for_a_hardware_campaign_that_needs_the_links_put_back_on(run_cli, tmp_path):
    """--yes answers every question in advance; the links going back on between friction and
    the validations is the operator's act, which no answer given in advance does: refused in
    one line before anything (no campaign folder, no run). A campaign without a friction step,
    or with validations only before it, is not refused for that reason."""
    data = tmp_path / "data"
    code = run_cli("--data-dir", data, "--reports-dir", tmp_path / "r", "campaign", "--device", "udp://127.0.0.1:9", "--yes")
    assert code.exit_code == 2, code.stderr
    lines = code.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("munin: error: --yes: this hardware campaign identifies friction"), lines
    assert "two campaigns" in lines[0]
    assert not (data / "campaigns").exists() or not any((data / "campaigns").iterdir())
    assert not (data / "runs").exists() or not any((data / "runs").iterdir())
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.jobs.campaign import run_campaign

    context = Context(data_dir=data, reports_dir=tmp_path / "r")
    spec = resolve_device("udp://127.0.0.1:9", None, context)
    for steps in (["observer", "step"], ["step", "friction"]):
        f = tmp_path / f"c_{'_'.join(steps)}.toml"
        f.write_text(f'steps = {steps!r}\nbaseline = "none"\n'.replace("'", '"'))
        ran = []
        fns = {k: (lambda k: lambda _s, _st: ran.append(k) or {})(k) for k in ("friction", "observer", "step", "spring", "mass")}
        run_campaign(context, spec, f, show_progress=False, functions=fns, yes=True, confirm=lambda _t: True, links_answered=True)
        assert ran == steps
    # --max-steps 1 on the default campaign runs the friction step only: no links to put back on now
    ran = []
    fns = {k: (lambda k: lambda _s, _st: ran.append(k) or {})(k) for k in ("friction", "observer", "step", "spring", "mass")}
    out = run_campaign(context, spec, None, show_progress=False, functions=fns, yes=True, confirm=lambda _t: True,
                       links_answered=True, max_steps=1)
    assert ran == ["friction"] and not out["complete"]
    # ... and its resume, past the friction step, is not refused for it either (the links were put on in between)
    run_campaign(context, spec, None, resume=out["campaign_id"], show_progress=False, functions=fns, yes=True,
                 confirm=lambda _t: True, links_answered=True)
    assert ran == ["friction", "observer", "step", "spring", "mass"]


def test_a_hardware_campaign_is_resumed_on_hardware_only(hw_campaign, tmp_path, run_cli):
    """A campaign that began on hardware, resumed without --device: refused (exit 2) before a
    step runs. Its remaining steps ran on the simulator, the campaign still recorded as udp (a
    step validation of simulated runs in a hardware campaign, said nowhere); and the other way."""
    import tomllib

    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.errors import InputError
    from munin_cli.jobs import campaign as jc

    cfile = tmp_path / "obs_step.toml"
    cfile.write_text('steps = ["observer", "step"]\nbaseline = "none"\n')
    events, context = hw_campaign({}, campaign_file=cfile, max_steps=1)
    assert events == [("run", "observer")]
    (state,) = (tmp_path / "data" / "campaigns").glob("*/state.toml")
    assert tomllib.loads(state.read_text())["backend"] == "udp"
    shown = run_cli("--data-dir", tmp_path / "data", "campaign", "show", state.parent.name)
    assert shown.exit_code == 0 and "; ran on hardware (udp://); " in shown.stdout, shown.stdout  # which --device to resume with
    ran: list = []
    sim = resolve_device("sim", None, context)
    with pytest.raises(InputError, match=r"^device: campaign \S+ ran on hardware \(udp://\), not the simulator; resume it with "
                                         r"--device udp://HOST:PORT$"):
        jc.run_campaign(context, sim, resume=True, show_progress=False,
                        functions={k: (lambda *_a, k=k: ran.append(k) or {}) for k in ORDER})
    assert ran == []
    # resumed on hardware: goes on
    events, _ = hw_campaign({}, campaign_file=cfile, resume=True)
    assert events == [("run", "step")]
    # a simulator campaign is not resumed on hardware either
    sim_ctx = Context(data_dir=tmp_path / "simdata", reports_dir=tmp_path / "simreports")
    jc.run_campaign(sim_ctx, sim, cfile, max_steps=1, show_progress=False, functions={k: (lambda *_a: {}) for k in ORDER})
    with pytest.raises(InputError, match=r"ran on the simulator, not hardware \(udp://\)"):
        jc.run_campaign(sim_ctx, resolve_device("udp://127.0.0.1:9", None, sim_ctx), resume=True, show_progress=False,
                        confirm=lambda _t: True, functions={k: (lambda *_a: {}) for k in ORDER})


def test_an_interrupted_hardware_campaign_says_to_resume_it_with_its_device(tmp_path):
    """Ctrl-C in a hardware campaign: the command it gives to go on names the device (without
    it the resume is refused, see above)."""
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.jobs.interrupts import Interrupted
    from munin_cli.jobs import campaign as jc

    def interrupted(*_a):
        raise KeyboardInterrupt

    cfile = tmp_path / "obs_step.toml"
    cfile.write_text('steps = ["observer", "step"]\nbaseline = "none"\n')
    context = Context(data_dir=tmp_path / "data", reports_dir=tmp_path / "reports")
    with pytest.raises(Interrupted, match=r"go on with `munin campaign --resume --id \S+ --device udp://127\.0\.0\.1:9` "):
        jc.run_campaign(context, resolve_device("udp://127.0.0.1:9", None, context), cfile, show_progress=False,
                        confirm=lambda _t: True, functions={k: interrupted for k in ORDER})
