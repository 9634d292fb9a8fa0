"""The campaign as a job: the batch a lab reruns after a change (friction, observer, step,
spring, mass) and one report compared with the baseline campaign."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

from munin_cli.errors import Declined, InputError
from munin_cli.jobs.interrupts import Interrupted


def check_steps(cfg, params, *, hardware: bool = False, workers: int = 1) -> dict[str, float]:
    """Load every step's protocol file against the device before anything is created (a
    campaign rejected for bad input leaves nothing behind); returns each step's expected wall
    seconds (:mod:`munin_cli.jobs.costs`: runs and report; the shares of the batch progress)."""
    w: dict[str, float] = {}
    for s in cfg.steps:
        pfile = s.settings.get("protocol_file")
        if pfile and not Path(pfile).exists():  # named by the campaign file's key (its other errors name the protocol file)
            raise InputError(f"{cfg.source}: key '{s.kind}.protocol_file': {pfile}: file not found")
        w[s.kind] = _step_cost(cfg, s, params, hardware=hardware, workers=workers)
    return w


def _step_cost(cfg, s, params, *, hardware: bool, workers: int) -> float:
    """One step's protocol file loaded (checked) and its expected wall seconds."""
    from munin_cli.jobs import costs
    from munin_cli.protocols import friction as pf
    from munin_cli.protocols.common import default_protocol_file
    from munin_cli.report.validation import PROTOCOLS

    if s.kind == "friction":
        proto = pf.load_protocol(s.settings.get("protocol_file") or default_protocol_file("friction"), params)
        return sum(costs.friction_s(pf.plan(proto).duration_s, hardware=hardware))
    if s.kind == "observer":
        return costs.OBSERVER_S
    mod = PROTOCOLS[s.kind]
    plans = mod.plan(mod.load_config(s.settings.get("protocol_file") or default_protocol_file(s.kind)))
    return sum(costs.validation_s(len(plans) * cfg.repeats, sum(x.duration_s for x in plans) * cfg.repeats,
                                  hardware=hardware, workers=workers))


def report_cost(baseline) -> float:
    """The campaign report's expected wall seconds: its own analyses are kept from its steps,
    the baseline campaign's (if any) are made again from its logs."""
    from munin_cli.jobs import costs

    if not baseline:
        return costs.CAMPAIGN_REPORT_S
    again = 0.0
    for rec in baseline.get("steps", {}).values():
        o = rec.get("outputs", {}) if isinstance(rec, dict) else {}
        if o.get("report_id"):  # a validation step
            try:
                again += costs.analysis_s(len(o.get("runs", [])), float(o.get("simulated_s", 0.0)))
            except (TypeError, ValueError):
                continue
    return costs.CAMPAIGN_REPORT_S + costs.BASELINE_S + again


def store_ids(state) -> dict[str, str]:
    """The observer and friction table a campaign's validations use: the ones its own earlier
    steps produced, else the ones that were active when it started (pinned in state.toml)."""
    pinned = dict(state.get("stores", {}))
    steps = state.get("steps", {})
    fr = steps.get("friction", {})
    if fr.get("status") == "done":
        pinned["friction_table"] = fr.get("outputs", {}).get("table_id", "")
    ob = steps.get("observer", {})
    if ob.get("status") == "done":
        pinned["observer"] = ob.get("outputs", {}).get("observer", "")
    return {"observer": str(pinned.get("observer", "")), "friction_table": str(pinned.get("friction_table", ""))}


def _resumable_validation(context, kind: str, group: str) -> str | bool:
    """The id of the step's validation when an interrupted campaign left it unfinished (its
    complete runs are kept), else False (a new validation)."""
    from munin_cli.jobs.validation import validations_dir

    if not group:
        return False
    import tomllib

    f = validations_dir(context.data_dir) / f"{group}.toml"
    try:
        st = tomllib.loads(f.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return False
    return group if st.get("status") != "done" and st.get("protocol") == kind else False


def step_functions(context, spec, cfg, *, progress=None, command_line=None, executor=None, yes: bool = False,
                   confirm: Callable[[str], bool] | None = None) -> dict[str, Callable]:
    """The campaign's step functions ``(step, state) -> outputs`` (on hardware: ``confirm``
    asks the friction step's question, ``yes`` skips the validations' motor-enable one)."""
    from munin_cli.jobs.validation import run_validation

    params = spec.params

    def friction(step, state):
        from munin_cli.jobs.friction import identify_friction

        pfile = Path(step.settings.get("protocol_file") or "protocols/friction.toml")
        r = identify_friction(context, spec, pfile, profile=cfg.profile, tag=state["campaign_id"].split("-", 2)[-1] + "-fr",
                              activate=True, seed=cfg.seed, progress=progress or False, command_line=command_line, write_report=True,
                              confirm=confirm)
        out = {"table_id": r["table_id"], "table": r["table"], "report": r["report"], "runs": [Path(d).name for d in r["runs"]],
               "run_dirs": list(r["runs"]), "simulated_s": r.get("simulated_s", 0.0)}
        if "active_before" in r:  # what `campaign discard` makes active again
            out["active_before"] = r["active_before"]
        return out

    def observer(step, state):
        from munin_cli.jobs.observer import place_observer

        s = step.settings
        from munin_cli.control import observer_store

        # the campaign's own name: never another's. A file of that name is this step's own,
        # written by an earlier session killed before it recorded the step done (no later
        # step used it): placed again with the same settings (it refused, and the campaign
        # could not be resumed)
        name = "obs-" + state["campaign_id"]
        try:
            before = observer_store.active_name(context.observers_dir) or ""
        except InputError:
            before = None  # an unreadable marker: not known
        if before == name:  # the killed session had made its own active: what was before is not known
            before = None
        r = place_observer(params, context.observers_dir, context.reports_dir, theta_hz=float(s.get("theta_hz", 10.0)),
                           xy_hz=float(s.get("xy_hz", 20.0)), zeta=float(s.get("zeta", 0.5)), filter_hz=float(s.get("filter_hz", 10.0)),
                           filter_zeta=float(s.get("filter_zeta", 0.8)), filter_mode=str(s.get("filter_mode", "derivative")),
                           name=name, activate=True, plot=False, estimator=s.get("estimator"), law=s.get("law"), replace=True)
        out = {"observer": r["name"], "file": r["file"], "estimator": r["estimator"], "law": r["law"]}
        if before is not None:  # what `campaign discard` makes active again
            out["active_before"] = before
        return out

    def validation(kind):
        def fn(step, state):
            pfile = step.settings.get("protocol_file")
            ids = store_ids(state)
            rec = state["steps"].setdefault(kind, {})
            resume = _resumable_validation(context, kind, rec.get("validation", ""))

            def started(group):  # recorded now, so that a resumed campaign resumes this validation
                from munin_cli.protocols import campaign as pc

                rec["validation"] = group
                pc.write_state(pc.campaigns_dir(context.data_dir) / state["campaign_id"], state)

            r = run_validation(kind, params, context.data_dir, context.reports_dir, profile=cfg.profile,
                               protocol_file=Path(pfile) if pfile else None, seed=cfg.seed, backend=spec.backend,
                               tag=state["campaign_id"].split("-", 2)[-1], command_line=command_line,
                               progress=progress or False,
                               report_info={"campaign": state["campaign_id"]}, device_spec=spec, repeats=cfg.repeats, yes=yes,
                               executor=executor if not spec.is_hardware else None, observer=ids["observer"],
                               friction_table=ids["friction_table"], resume=resume, on_start=started)
            return {"report": r["report"], "report_id": r["report_id"], "runs": r["runs"], "run_dirs": r["run_dirs"],
                    "friction_table": r["friction_table"], "observer": r["observer"], "repeats": r["repeats"],
                    "simulated_s": r["simulated_s"]}

        return fn

    return {"friction": friction, "observer": observer, "step": validation("step"), "spring": validation("spring"),
            "mass": validation("mass")}


def backend_text(backend: str) -> str:
    """Where a campaign ran, in words (its state's ``backend``)."""
    return {"udp": "hardware (udp://)", "sim": "the simulator"}.get(backend, backend)

#: asked before the first validation step after the friction step (links off) of a hardware campaign
REATTACH_PROMPT = ("The validations need the closed chain: put the second link of every leg and the end effector back on, "
                   "as before the friction identification. Done?")


def run_campaign(
    context,
    spec,
    campaign_file: Path | None = None,
    *,
    resume: bool | str = False,
    profile: str | None = None,
    repeats: int | None = None,
    max_steps: int | None = None,
    show_progress: bool = True,
    command_line=None,
    functions: dict[str, Callable] | None = None,
    executor=None,
    yes: bool = False,
    confirm: Callable[[str], bool] | None = None,
    links_answered: bool = False,
) -> dict[str, Any]:
    """Run (or resume) a campaign and write its report; returns the campaign id, its folder,
    the report, per-step wall times and the changes against the baseline.

    ``resume``: True for the newest unfinished campaign (of ``campaign_file`` if given), or a
    campaign id (prefix). ``repeats``: runs per validation condition (default: the file's,
    5). Every input is checked before a campaign folder is created.

    On hardware ``confirm(question) -> bool`` asks the operator (``yes``: the motor-enable
    questions of the validations are not asked): the friction step asks that the second links
    are off, and the first validation step after it asks that they are back on
    (:data:`REATTACH_PROMPT`; a resumed campaign whose friction step is done asks before its
    first validation that runs). A new campaign refused at its first
    question leaves no campaign behind (nothing ran). ``links_answered``: ``confirm`` answers
    the links questions without an operator (the CLI's ``--yes``); refused, before anything, for
    a hardware campaign that will identify friction (links off) and then validate (links back
    on): no answer given in advance puts the links back on."""
    from dataclasses import replace

    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.protocols import campaign as pc
    from munin_cli.protocols.common import default_protocol_file

    if max_steps is not None and max_steps < 0:
        raise InputError(f"max_steps: expected an integer >= 0, got {max_steps}")
    found = None
    if resume:
        found = pc.find_campaign(context.data_dir, resume) if isinstance(resume, str) else pc.find_resumable(
            context.data_dir, str(campaign_file) if campaign_file is not None else None)
        if found is None and isinstance(resume, str):
            raise InputError(f"resume_id: no campaign {resume!r} under {pc.campaigns_dir(context.data_dir)}")
        if found is None:
            raise InputError(f"resume: no unfinished campaign{' from ' + str(campaign_file) if campaign_file else ''} under "
                             f"{pc.campaigns_dir(context.data_dir)}")
        cdir, state = found
        for key, kind in (("file", str), ("file_contents", str), ("order", list), ("steps", dict)):
            if not isinstance(state.get(key), kind):
                raise InputError(f"{cdir / pc.STATE_FILE}: key '{key}': expected {'a string' if kind is str else 'a ' + kind.__name__}, "
                                 f"got {repr(state[key])[:80] if key in state else 'nothing'} (a damaged campaign state; start a new campaign "
                                 "instead of resuming this one)")
        if pc.is_complete(state):
            raise InputError(f"resume: campaign {state['campaign_id']} is complete (report {state['report']})")
        cfg = pc.parse_text(state["file_contents"], state["file"])
        cfg = replace(cfg, profile=state.get("profile", cfg.profile), seed=int(state.get("seed", cfg.seed)),
                      repeats=int(state.get("repeats", cfg.repeats)))
        if profile is not None and profile != cfg.profile:
            raise InputError(f"profile: campaign {state['campaign_id']} ran with profile {cfg.profile!r}, not {profile!r}")
        if repeats is not None and repeats != cfg.repeats:
            raise InputError(f"repeats: campaign {state['campaign_id']} runs {cfg.repeats} repeats, not {repeats}")
        ran_on = state.get("backend", "sim")
        if ran_on != spec.backend:  # its remaining steps would run on the other one, the campaign still saying where it began
            raise InputError(f"device: campaign {state['campaign_id']} ran on {backend_text(ran_on)}, not "
                             f"{backend_text(spec.backend)}; resume it with "
                             f"{'--device udp://HOST:PORT' if ran_on == 'udp' else '--device sim (or a device file PATH)'}")
    else:
        cfg = pc.load_config(campaign_file if campaign_file is not None else default_protocol_file("campaign"))
        if profile is not None:
            cfg = replace(cfg, profile=profile)
        if repeats is not None:
            if isinstance(repeats, bool) or not isinstance(repeats, int) or not 1 <= repeats <= 1000:
                raise InputError(f"repeats: expected an integer in 1..1000, got {repeats!r}")
            cfg = replace(cfg, repeats=repeats)
    from munin_cli.sim.profiles import check_profile

    if not spec.is_hardware:  # the option's value, else the file's (a resumed campaign's: its own, checked against the option)
        check_profile(spec.params, cfg.profile, "profile" if profile is not None else f"{cfg.source}: key 'profile'")
    from munin_cli.jobs.costs import workers_of

    weights = check_steps(cfg, spec.params, hardware=spec.is_hardware, workers=workers_of(executor))
    pc.check_baseline(context.data_dir, cfg, state["campaign_id"] if found is not None else "")
    if spec.is_hardware and links_answered:
        done_ = {k for k, v in (state.get("steps", {}) if found is not None else {}).items() if v.get("status") == "done"}
        kinds = [s.kind for s in cfg.steps if s.kind not in done_]  # the steps this command runs (``max_steps`` of them)
        kinds = kinds[:max_steps] if max_steps is not None else kinds
        if "friction" in kinds and any(k in ("step", "spring", "mass") for k in kinds[kinds.index("friction") + 1:]):
            raise InputError("yes: this hardware campaign identifies friction with the second links off and then validates with "
                             "them back on: the operator has to put them on in between, which no answer given in advance does; "
                             "run it on a terminal to be asked, or as two campaigns (the friction step, then the others)")
    if found is None:
        stores = {"observer": active_observer(context.data_dir), "friction_table": active_friction_table(context.data_dir)}
        cdir, state = pc.new_campaign(context.data_dir, cfg, stores=stores, backend=spec.backend)
    from munin_cli.progress import Progress, count, fmt_duration

    report_w = report_cost(pc.find_baseline(context.data_dir, cfg.baseline, state))  # (found: checked above)
    total_w = (sum(weights.values()) + report_w) or 1.0
    n = len(cfg.steps)
    done_before = sum(weights.get(k, 0.0) for k in state.get("order", [])
                      if state.get("steps", {}).get(k, {}).get("status") == "done") / total_w  # a resumed campaign's
    prog = Progress(f"campaign {state['campaign_id']}", total=n, unit="steps", done_before=done_before) if show_progress else None
    if spec.is_hardware and confirm is None:
        raise InputError("confirm: a campaign on hardware asks the operator at its steps (links off, links on); give it a way to ask")
    if confirm is not None and prog is not None:  # the questions on a terminal without the live bar redrawn over them
        ask_plain = confirm

        def confirm(text: str) -> bool:
            with prog.paused():
                return ask_plain(text)
    fns = functions or step_functions(context, spec, cfg, progress=prog, command_line=command_line, executor=executor, yes=yes,
                                      confirm=confirm)
    # on hardware the friction step has the second links off: the first validation after it asks
    # that they are back on. A resumed campaign whose friction step is done does not know where
    # the links are: asked before its first validation that runs
    links = {"off": spec.is_hardware and state.get("steps", {}).get("friction", {}).get("status") == "done"}
    starts, acc = {}, 0.0
    for st_ in cfg.steps:
        starts[st_.kind] = acc / total_w
        acc += weights.get(st_.kind, 0.0)
    n_done = [0]

    def in_part(kind, fn):
        def run_step(step, state_):
            if kind in ("step", "spring", "mass") and links["off"]:  # the friction step had the links off
                if not confirm(REATTACH_PROMPT):
                    raise Declined("campaign on hardware: not confirmed that the second links are back on; the validations "
                                   "need the closed chain")
                links["off"] = False
            elif kind == "friction" and spec.is_hardware:
                links["off"] = True  # (its own question: that they are off)
            if prog is None:
                return fn(step, state_)
            prog.prefix = f"[{step.index + 1}/{n}] {kind}: "
            with prog.part(starts[kind], weights.get(kind, 0.0) / total_w):
                prog.phase("starting", fraction=0.0)
                try:
                    return fn(step, state_)
                finally:
                    prog.prefix = ""

        return run_step

    fns = {k: in_part(k, f) for k, f in fns.items()}

    def on_step(step, event, rec):
        if prog is None:
            if event in ("skip", "done"):
                print(_step_line(step, n, event, rec), file=sys.stderr, flush=True)
            return
        if event in ("skip", "done"):
            n_done[0] += 1
            prog.line(_step_line(step, n, event, rec))

    t0 = time.perf_counter()
    stopped = ""
    from munin_cli.jobs.interrupts import device_arg as _device_arg

    device_arg = _device_arg(spec)  # in the command to go on with
    go_on = _go_on_command(state, device_arg)
    import copy

    from munin_cli.jobs.validation import _run_names

    before, runs_before = copy.deepcopy(state), _run_names(context.data_dir)  # (to tell a refusal before anything ran)
    try:
        state = pc.run(cdir, state, cfg.steps, fns, max_steps=max_steps, on_step=on_step)
    except pc.StopCampaign as exc:
        stopped = f"{exc}; go on with `{go_on}`"
    except KeyboardInterrupt as exc:
        if prog is not None:
            prog.close()
        raise Interrupted(_interrupted_text(cdir, state, exc, go_on)) from None
    except BaseException as exc:
        if prog is not None:
            prog.close()
        # refused before anything ran (not homed, the operator said no at the first question, ...): no step
        # done now and no run folder made (by anyone: one made meanwhile keeps the campaign, to be safe)
        if _done_steps(state) == _done_steps(before) and not (_run_names(context.data_dir) - runs_before):
            if found is None:
                import shutil

                shutil.rmtree(cdir, ignore_errors=True)  # a new campaign: none to resume or discard, as validate leaves none
                raise
            pc.write_state(cdir, before)  # a resumed one: its state as it was, not the refused step 'failed'
        if not isinstance(exc, Declined):
            raise
        raise Declined(f"{exc}; campaign {state['campaign_id']} is kept (steps done: {', '.join(_done_steps(state)) or 'none'}): go on with "
                       f"`{go_on}`") from None
    out: dict[str, Any] = {
        "campaign_id": state["campaign_id"],
        "campaign_dir": str(cdir),
        "state": str(cdir / pc.STATE_FILE),
        "repeats": cfg.repeats,
        "stores": store_ids(state),
        "steps": {k: {"status": v.get("status"), "wall_s": v.get("wall_s")} for k, v in state["steps"].items()},
        "wall_s": time.perf_counter() - t0,
        "complete": pc.is_complete(state),
    }
    if stopped:
        if prog is not None:  # (the line saying so is the command's result, on stdout: not said twice)
            prog.close()
        out["stopped"] = stopped
        return out
    try:
        if prog is not None:
            prog.prefix = ""
            prog.phase("building the campaign report", fraction=(total_w - report_w) / total_w)
            prog.update(fraction=(total_w - report_w) / total_w)
        out.update(_report(context, cfg, state, cdir))
        out["complete"] = pc.is_complete(state)
    except KeyboardInterrupt:
        if prog is not None:
            prog.close()
        raise Interrupted(f"campaign {state['campaign_id']}: every step is done (state {cdir / pc.STATE_FILE}), the report was "
                          f"not finished: rebuild it with `{go_on}`") from None
    except BaseException as exc:
        if prog is not None:
            prog.close()
        if isinstance(exc, InputError):  # the campaign stays unfinished (not complete without its report): resumable
            raise InputError(f"{exc}; campaign {state['campaign_id']}: every step is done, the report was not written: build it "
                             f"with `{go_on}`") from None
        raise
    out["wall_s"] = time.perf_counter() - t0
    if prog is not None:
        prog.close(f"{count(n, 'step')} and the report in {fmt_duration(prog.elapsed())}")
    return out


def _done_steps(state) -> list[str]:
    return [k for k in state.get("order", []) if state.get("steps", {}).get(k, {}).get("status") == "done"]


def _step_line(step, n: int, event: str, rec) -> str:
    from munin_cli.progress import fmt_duration

    if event == "skip":
        return f"munin: campaign [{step.index + 1}/{n}] {step.kind}: already done ({fmt_duration(rec.get('wall_s', 0.0))}), skipped"
    return f"munin: campaign [{step.index + 1}/{n}] {step.kind}: done in {fmt_duration(rec['wall_s'])}"


def _go_on_command(state, device_arg: str = "") -> str:
    """The command that goes on with a campaign (``device_arg``: the ``--device`` a hardware
    campaign is resumed with)."""
    return f"munin campaign --resume --id {state['campaign_id']}{device_arg}"


def _interrupted_text(cdir, state, exc, go_on: str) -> str:
    """Which steps a campaign finished, which one was interrupted (with what it saved), how to go
    on (``go_on``: :func:`_go_on_command`)."""
    from munin_cli.protocols import campaign as pc

    steps = state.get("steps", {})
    done = [k for k in state.get("order", []) if steps.get(k, {}).get("status") == "done"]
    cut = [k for k in state.get("order", []) if steps.get(k, {}).get("status") == "interrupted"]
    inner = str(getattr(exc, "saved", "") or exc).strip()
    what = f"step {cut[0]!r} was interrupted" if cut else "interrupted between steps"
    if inner:
        what += f" ({inner})"
    return (f"campaign {state['campaign_id']}: steps done: {', '.join(done) or 'none'}; {what}; state in {cdir / pc.STATE_FILE}; "
            f"go on with `{go_on}` (the done steps are skipped)")


def _report(context, cfg, state, cdir) -> dict:
    from munin_cli.protocols import campaign as pc
    from munin_cli.report.campaign import build
    from munin_cli.report.common import new_report_dir

    baseline = pc.find_baseline(context.data_dir, cfg.baseline, state)
    _, rdir = new_report_dir(context.reports_dir, "campaign", name=state["campaign_id"])  # the campaign's id
    b = build(state, baseline, rdir, data_dir=context.data_dir)
    state["report"] = str(rdir)
    pc.write_state(cdir, state)
    return {"report": str(rdir), "baseline": b["baseline"], "changed": b["changed"], "compared": b.get("compared", {}),
            "untested": b.get("untested", {})}


# ----------------------------------------------------------------------------- discard
#: the stores a campaign makes active: (key in ``stores``, step, output naming what it made, words)
_STORES = (("friction_table", "friction", "table_id", "friction table"), ("observer", "observer", "observer", "observer"))


def discard_campaign(context, ref: str) -> dict[str, Any]:
    """Delete a campaign's state folder (:func:`munin_cli.protocols.campaign.discard`) and
    give up the friction table and observer it made active: where one of them is still the
    active one, the one that was active before the campaign made its own active is made active
    again (none if there was none, or if that one is gone since). The tables, observer files,
    runs and reports stay. Returns the campaign id and, per store, what is active now and a
    line saying so."""
    from munin_cli.protocols import campaign as pc

    try:
        found = pc.find_campaign(context.data_dir, ref)
    except InputError as exc:
        named = pc.campaigns_dir(context.data_dir) / ref
        if ref in ("", ".", "..") or "/" in ref or not (named / pc.STATE_FILE).exists():
            raise
        # its state cannot be read (damaged): removed by its id, and what it made active is not known
        pc.discard(context.data_dir, ref)
        line = (f"{{}}: not checked: the campaign's state could not be read ({exc}), so what it made active is not known; "
                "see `munin friction list` and <data-dir>/observers/ACTIVE")
        return {"campaign_id": ref, "stores": {key: {"made": None, "active": None, "changed": False, "line": line.format(words)}
                                               for key, _, _, words in _STORES}}
    if found is None:
        raise InputError(f"ID: no campaign {ref!r} under {pc.campaigns_dir(context.data_dir)}")
    _, st = found
    cid = str(st.get("campaign_id", ""))
    stores = {key: _give_up_store(context, st, key, step, output, words) for key, step, output, words in _STORES}
    _splice_out(context, st)
    pc.discard(context.data_dir, cid)  # after the stores: a failure above leaves the state that says what to restore
    return {"campaign_id": cid, "stores": stores}


def _recorded_before(st, key: str, step: str) -> tuple[str, str | None]:
    """What a campaign made active in ``step`` ("" none) and what it recorded as active before
    (None: not recorded), as :func:`_give_up_store` reads them."""
    rec = st.get("steps", {}).get(step, {})
    outputs = rec.get("outputs", {}) if rec.get("status") == "done" else {}
    made = str(outputs.get(dict((k, o) for k, _, o, _ in _STORES)[key], "") or "")
    if "active_before" in outputs:
        return made, str(outputs["active_before"])
    if key in st.get("stores", {}):
        return made, str(st["stores"][key])
    return made, None


def _splice_out(context, st) -> None:
    """Take a discarded campaign out of the chain of "active before" records: a later campaign
    that made its own store active while this one's was active recorded this one's as the one
    to restore; it now records what this one had replaced, so that discarding it does not make
    a discarded campaign's table or observer active again (the later campaign's step record
    gets ``active_before``; its pinned ``stores`` are what its steps use and stay). Left as it
    is where this campaign's own "before" is not known."""
    from munin_cli.protocols import campaign as pc

    cid = str(st.get("campaign_id", ""))
    swaps = {}
    for key, step, _, _ in _STORES:
        made, before = _recorded_before(st, key, step)
        if made and before is not None and before != made:
            swaps[key] = (step, made, before)
    if not swaps:
        return
    for other in pc.list_campaigns(context.data_dir):
        oid = str(other.get("campaign_id", ""))
        if oid == cid:
            continue
        changed = False
        for key, (step, made, before) in swaps.items():
            o_made, o_before = _recorded_before(other, key, step)
            if o_made and o_made != made and o_before == made:
                other["steps"][step].setdefault("outputs", {})["active_before"] = before
                changed = True
        if changed:
            pc.write_state(pc.campaigns_dir(context.data_dir) / oid, other)


def _give_up_store(context, st, key: str, step: str, output: str, words: str) -> dict[str, Any]:
    """One store of a discarded campaign: ``made`` (what the campaign made active, "" none),
    ``active`` (the id active now, "" none, None unreadable), ``changed``, ``line``."""
    from munin_cli import friction_store
    from munin_cli.control import observer_store

    if key == "friction_table":
        folder = context.friction_dir
        read, clear = friction_store.active_id, lambda: friction_store.deactivate(folder)
        exists = lambda i: (folder / i / friction_store.TABLE_FILE).is_file()  # noqa: E731
        put = lambda i: friction_store.activate(folder, folder / i)  # noqa: E731
        none, how = "no friction table is active now", "make one active with `munin friction activate ID`"
    else:
        folder = context.observers_dir
        read, clear = observer_store.active_name, lambda: observer_store.clear_active(folder)
        exists = lambda i: (folder / f"{i}.toml").is_file()  # noqa: E731
        put = lambda i: observer_store.set_active(folder, i)  # noqa: E731
        none, how = "no observer is active now (controllers use the thesis defaults)", "place one with `munin place-observer`"
    rec = st.get("steps", {}).get(step, {})
    outputs = rec.get("outputs", {}) if rec.get("status") == "done" else {}
    made = str(outputs.get(output, "") or "")
    try:
        now = read(folder) or ""
    except InputError as exc:
        return {"made": made, "active": None, "changed": False, "line": f"{words}: {exc}; left as it is"}
    if not made or now != made:
        why = ("the campaign made none active" if not made else f"not the campaign's {made}" if now
               else f"the campaign's {made} is not active")
        line = f"{words}: {now} stays active ({why})" if now else f"{words}: none active, left so ({why})"
        return {"made": made, "active": now, "changed": False, "line": line}
    if "active_before" in outputs:  # recorded when the campaign made its own active
        before = str(outputs["active_before"])
    elif key in st.get("stores", {}):  # recorded when the campaign started
        before = str(st["stores"][key])
    else:
        before = None
    if before:
        if exists(before):
            try:
                put(before)
                return {"made": made, "active": before, "changed": True,
                        "line": f"{words}: {before} is active again, as before the campaign (its {made} was active)"}
            except InputError as exc:
                gone = f"{before}, active before the campaign, cannot be made active again ({exc})"
        else:
            gone = f"{before}, active before the campaign, is gone from {folder}"
    clear()
    if before is None:
        line = f"{words}: {none}: the campaign's state does not say which was active before its {made}; {how}"
    elif not before:
        line = f"{words}: {none}, as before the campaign (its {made} was active)"
    else:
        line = f"{words}: {none}: {gone}; {how}"
    return {"made": made, "active": "", "changed": True, "line": line}
