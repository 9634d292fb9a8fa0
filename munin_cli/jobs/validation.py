"""A validation protocol as a job (step, spring, mass; thesis ch 6): plan, bind to the device
and the stores, execute, and write the report.

Every validation has a state file ``<data-dir>/validations/<validation-id>.toml`` (its
settings, status ``running``, ``interrupted``, ``failed`` or ``done``, its report), so an
interrupted validation can be resumed: ``munin validate --protocol P --resume`` runs only the
runs still missing (the complete ones are kept) and writes the report from all of them.

A validation refused before its first run started (hardware not homed, the operator declined,
no terminal to ask on, a plan outside its limits) leaves no state of its own: a new one none
at all, a resumed one its state as it was. Nothing ran, so there is nothing to resume, and a
later ``--resume`` finds the validation it means instead of an empty failed one."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from munin_cli.errors import InputError
from munin_cli.limits import check_seed
from munin_cli.jobs.checks import DEFAULT_PROFILE, warn_friction_table
from munin_cli.jobs.interrupts import Interrupted, device_arg

PROTOCOL_NAMES = ("step", "spring", "mass")


def _nothing():
    import contextlib

    return contextlib.nullcontext()


def validations_dir(data_dir) -> Path:
    return Path(data_dir) / "validations"


def _write_state(data_dir, state: dict) -> Path:
    """Write the state file atomically and durably: a unique temporary file beside it (created
    exclusively, never through a link: a stale or planted ``.<id>.toml.tmp`` is neither followed
    nor in the way), fsynced, renamed over the state file, the folder fsynced
    (:func:`munin_cli.logs.write_atomic`). A folder that cannot be made or written is a
    :class:`munin_cli.errors.DiskError` (exit 1) naming it."""
    from munin_cli.errors import DiskError
    from munin_cli.logs import dumps_toml, write_atomic

    d = validations_dir(data_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DiskError("creating the validations folder", getattr(exc, "filename", None) or d, exc) from None
    path = d / f"{state['validation']}.toml"
    write_atomic(path, dumps_toml(state).encode("utf-8"), what="writing the validation state")
    return path


def _scan_states(data_dir) -> tuple[list[tuple[Path, dict]], list[tuple[Path, str]]]:
    """``([(file, state)], [(file, why)])``: the readable state files (sorted by name, oldest
    first) and the ones that cannot be read (not UTF-8, not TOML, a folder), with the reason.
    Hidden names are temporary files (being written, or left by a kill) and not looked at."""
    from munin_cli.logs import read_toml_file

    d = validations_dir(data_dir)
    good, bad = [], []
    if d.is_dir():
        for f in sorted(d.glob("*.toml")):
            if f.name.startswith("."):
                continue
            try:
                good.append((f, read_toml_file(f, "validation state file")))
            except InputError as exc:
                bad.append((f, str(exc)))
    return good, bad


def _read_states(data_dir) -> list[dict]:
    return [st for _, st in _scan_states(data_dir)[0]]


#: state keys a resume needs, with their types
_STATE_KEYS = {"validation": str, "protocol": str, "profile": str, "seed": int, "repeats": int, "protocol_file": str,
               "observer": str, "friction_table": str}


def _check_state(path: Path, st: dict) -> dict:
    for key, kind in _STATE_KEYS.items():
        v = st.get(key)
        if isinstance(v, bool) or not isinstance(v, kind):
            what = "an integer" if kind is int else "a string"
            got = "nothing" if key not in st else repr(v)[:80]
            raise InputError(f"{path}: key '{key}': expected {what}, got {got} (a damaged validation state; "
                             "start the validation again instead of resuming it)")
    return st


def find_resumable(data_dir, protocol: str, ref: str | None = None) -> dict:
    """The state of the validation to resume: ``ref`` (an id or unique prefix), else the newest
    of ``protocol`` that is not done. InputError naming what exists when there is none, and
    naming the file when the one asked for cannot be read; a state file that
    cannot be read is one warning naming it (never skipped in silence: the resume may then
    pick another validation)."""
    from munin_cli.errors import warn

    good, bad = _scan_states(data_dir)
    if ref:
        asked = [(f, why) for f, why in bad if f.stem == ref] or [(f, why) for f, why in bad if f.stem.startswith(ref)]
        hits = [(f, s) for f, s in good if s.get("protocol") == protocol and str(s.get("validation", "")).startswith(ref)]
        if asked and not [h for h in hits if h[1].get("validation") == ref]:
            raise InputError(f"{asked[0][1]}; cannot resume validation {asked[0][0].stem}")
        exact = [h for h in hits if h[1].get("validation") == ref]
        hits = exact or hits
        if len(hits) > 1:
            raise InputError(f"resume_id: {ref!r} matches {len(hits)} {protocol} validations; give more of the id")
        if not hits:
            raise InputError(f"resume_id: no {protocol} validation {ref!r} under {validations_dir(data_dir)}")
        f, st = hits[0]
        if st.get("status") == "done":
            raise InputError(f"resume_id: validation {st['validation']} is done (report {st.get('report', '?')})")
        return st
    for f, why in bad:
        warn(f"{why}: skipped (not read as a validation state)")
    open_ = [(f, s) for f, s in good if s.get("protocol") == protocol and s.get("status") != "done"]
    if not open_:
        raise InputError(f"resume: no unfinished {protocol} validation under {validations_dir(data_dir)}")
    f, st = open_[-1]
    if not isinstance(st.get("validation"), str) or f.stem != st["validation"]:
        raise InputError(f"{f}: key 'validation': expected {f.stem!r}, got {st.get('validation', 'nothing')!r} "
                         "(a damaged validation state; start the validation again instead of resuming it)")
    return st


def run_validation(
    protocol: str,
    params,
    data_dir: Path,
    reports_dir: Path,
    *,
    profile: str = DEFAULT_PROFILE,
    protocol_file: Path | None = None,
    seed: int = 0,
    backend: str = "sim",
    tag: str | None = None,
    command_line=None,
    progress=True,
    keep_figures: bool = False,
    report_info: dict | None = None,
    device_spec=None,
    yes: bool = False,
    repeats: int | None = None,
    executor=None,
    observer: str | None = None,
    friction_table: str | None = None,
    resume: bool | str = False,
    on_start=None,
    include_unfinished: bool = False,
) -> dict[str, Any]:
    """Plan, run and report one validation protocol; returns ``report`` (folder), ``runs``
    (ids), ``run_dirs``, ``results`` (rows of the main table), ``tables``, ``wall_s``.

    ``repeats``: runs per condition (default: the protocol file's ``repeats``). ``executor``:
    run the simulator plans in parallel on it (:func:`munin_cli.engine.make_executor`).
    ``observer`` / ``friction_table``: the stores by id (default: the active ones).
    ``progress``: a :class:`munin_cli.progress.Progress` to feed (a campaign's), True for
    this job's own (runs done of total, elapsed, ETA, then the report), False for none.
    ``resume``: True (the newest unfinished validation of ``protocol``) or its id: run only
    its missing runs, with its own settings (the plan options given must agree with them).
    Ctrl-C raises :class:`munin_cli.jobs.interrupts.Interrupted` saying which runs are
    complete, how many are missing and how to resume. ``on_start(validation_id)`` is called
    once the validation's state file exists (a campaign records the id to resume it).

    ``include_unfinished``: analyse runs that did not complete instead of stopping or rerunning:
    a run a safety check stopped early is kept (warned about) instead of failing the validation
    (SafetyStop, exit 1), and with ``resume`` a run an earlier session left unfinished (Ctrl-C,
    kill, safety stop) is kept instead of run again; the report lists them as unfinished
    (``unfinished``; the runs left out, by default, are in ``left_out``). Ctrl-C still stops."""
    from munin_cli import logs
    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.protocols.common import bind, default_protocol_file
    from munin_cli.report import validation as rv
    from munin_cli.sim.profiles import check_profile

    if protocol not in PROTOCOL_NAMES:
        raise InputError(f"protocol: expected one of {', '.join(PROTOCOL_NAMES)}, got {protocol!r}")
    logs.check_writable_dir(reports_dir, "reports folder")  # found before the runs, not after them
    state = None
    if resume:
        state = find_resumable(data_dir, protocol, resume if isinstance(resume, str) else None)
        _check_state(validations_dir(data_dir) / f"{state.get('validation')}.toml", state)
        given = {"profile": (profile, DEFAULT_PROFILE), "seed": (seed, 0), "repeats": (repeats, None), "tag": (tag, None),
                 "protocol_file": (None if protocol_file is None else str(Path(protocol_file).resolve()), None),
                 "friction_table": (friction_table, None)}
        for key, (val, default) in given.items():
            if val is not None and val != default and val != state.get(key):
                def shown(v, _k=key):  # (no friction table: '' in the state, typed 'none')
                    return "'none'" if _k == "friction_table" and v == "" else repr(v)

                raise InputError(f"{key}: validation {state['validation']} runs with {key} {shown(state.get(key))}, not {shown(val)} "
                                 "(a resumed validation keeps its settings)")
        profile, seed, repeats = state["profile"], int(state["seed"]), int(state["repeats"])
        tag = state.get("tag") or None
        protocol_file, observer, friction_table = Path(state["protocol_file"]), state["observer"], state["friction_table"]
    if backend == "sim":
        check_profile(params, profile)
    check_seed(seed)
    mod = rv.PROTOCOLS[protocol]
    # one spelling of the file in the state and in every plan (a relative default such as
    # protocols/step.toml in the plans against the absolute path in the state made a resume
    # find none of the complete runs, and run them all again)
    pf = (Path(protocol_file) if protocol_file is not None else default_protocol_file(protocol)).resolve()
    cfg = mod.load_config(pf)
    group = state["validation"] if state else logs.make_run_id(protocol, tag, logs.utc_now())
    if repeats is None:
        repeats = cfg.repeats
    if isinstance(repeats, bool) or not isinstance(repeats, int) or not 1 <= repeats <= 1000:
        raise InputError(f"repeats: expected an integer in 1..1000, got {repeats!r}")
    observer = active_observer(data_dir) if observer is None else observer
    friction_id = active_friction_table(data_dir) if friction_table is None else friction_table
    address = ""
    if backend != "sim":
        if device_spec is None:
            raise InputError("device: a hardware validation needs the resolved device (udp://HOST:PORT)")
        address = f"{device_spec.host}:{device_spec.port}"
    plans = bind(mod.plan(cfg), params, backend=backend, address=address, profile=profile, seed=seed, observer=observer,
                 friction_table=friction_id, safety=dict(getattr(cfg, "safety", {}) or {}), protocol_file=pf, group=group,
                 repeats=repeats)
    kept = _complete_runs(data_dir, group, plans, include_unfinished=include_unfinished) if state else {}
    if state and state.get("backend", "sim") != backend:
        def where(b, addr):
            return "the simulator" if b == "sim" else f"udp://{addr}" if addr else "hardware (udp://)"

        raise InputError(f"device: validation {group} ran on {where(state.get('backend', 'sim'), state.get('address', ''))}, not "
                         f"{where(backend, address)}")
    if plans and friction_id:
        warn_friction_table(data_dir, friction_id, plans[0].device, device_name=params.name,
                            alternatives="activate another table (munin friction activate ID), or validate without friction "
                                         "compensation (--friction-table none)")
    before = None if state is None else dict(state)  # a resumed validation's state as it was (put back if nothing runs)
    runs_before = _run_names(data_dir)
    if state is None:
        state = {"validation": group, "protocol": protocol, "status": "running", "protocol_file": str(pf.resolve()),
                 "profile": profile, "seed": seed, "repeats": repeats, "tag": tag or "", "observer": observer,
                 "friction_table": friction_id, "no_compensation_asked": friction_table == "", "backend": backend, "address": address, "device_file": str(Path(params.source).resolve()), "n_runs": len(plans),
                 "started_utc": logs.utc_text(logs.utc_now())}
    state.update(status="running", n_runs=len(plans))
    state.pop("error", None)
    _write_state(data_dir, state)
    if on_start is not None:
        on_start(group)
    total = sum(p.duration_s for p in plans)
    from munin_cli.progress import Progress, count, fmt_duration

    own = progress is True
    prog = Progress(f"validate {protocol}") if own else (progress or None)
    try:
        out = _run_and_report(protocol, mod, plans, kept, params, data_dir, reports_dir, prog, group=group, profile=profile,
                              seed=seed, repeats=repeats, pf=pf, friction_id=friction_id, observer=observer, backend=backend, tag=tag,
                              command_line=command_line, keep_figures=keep_figures, report_info=report_info, yes=yes,
                              executor=executor, total=total, include_unfinished=include_unfinished)
    except KeyboardInterrupt:
        if own:
            prog.close()
        done = _complete_runs(data_dir, group, plans)
        state.update(status="interrupted", n_complete=len(done), interrupted_utc=logs.utc_text(logs.utc_now()))
        _write_state(data_dir, state)
        missing = len(plans) - len(done)
        what = (f"{len(done)} of {len(plans)} runs complete under {Path(data_dir) / 'runs'}, {missing} missing; no report written"
                if missing else f"all {len(plans)} runs complete, the report was not finished")
        raise Interrupted(f"validate {protocol} {group}: {what}; go on with `munin validate --protocol {protocol} --resume "
                          f"--id {group}{device_arg(device_spec if backend != 'sim' else None)}` (runs only the missing runs, then "
                          "writes the report)",
                          saved=f"validation {group}: {what}") from None
    except BaseException as exc:
        if own:
            prog.close()
        if not _ran_any(data_dir, group, runs_before) and _forget_state(data_dir, group, before):
            # refused before its first run (not homed, not confirmed, no terminal to ask on, a plan
            # outside its limits): nothing ran, so there is nothing to resume or to call failed
            raise
        state.update(status="failed", error=f"{type(exc).__name__}: {exc}"[:300])
        _write_state(data_dir, state)
        raise
    state.update(status="done", report=out["report"], n_complete=len(plans), finished_utc=logs.utc_text(logs.utc_now()))
    _write_state(data_dir, state)
    out["validation"] = group
    out["no_compensation_asked"] = bool(state.get("no_compensation_asked", False))  # (a resumed one: as first asked)
    if own:
        prog.close(f"{count(len(plans) - len(kept), 'run')}{f' ({len(kept)} kept from before)' if kept else ''} and the report in "
                   f"{fmt_duration(prog.elapsed())}")
    return out


def _run_names(data_dir) -> set[str]:
    """The names under ``<data-dir>/runs`` now (to tell afterwards whether a run was started)."""
    try:
        return {d.name for d in (Path(data_dir) / "runs").iterdir()}
    except OSError:
        return set()


def _ran_any(data_dir, group: str, runs_before: set[str]) -> bool:
    """Whether a run of validation ``group`` was started since ``runs_before`` was taken: a new
    run folder that names the group, or one whose ``run.toml`` cannot be read (counted, so
    that a half-made run of this validation is never forgotten)."""
    from munin_cli.logs import read_meta

    for name in sorted(_run_names(data_dir) - runs_before):
        try:
            meta = read_meta(Path(data_dir) / "runs" / name)
        except Exception:
            return True
        if meta.get("plan", {}).get("labels", {}).get("validation") == group:
            return True
    return False


def _forget_state(data_dir, group: str, before: dict | None) -> bool:
    """Undo this call's state write after a refusal before the first run: a new validation's
    state file is removed (``--resume`` then finds the validations that did run), a resumed
    one gets its state back as it was (status, counts and error of its last session). False
    when the OS refuses the removal (the caller then marks the state ``failed``, as any)."""
    if before is not None:
        _write_state(data_dir, before)
        return True
    try:
        (validations_dir(data_dir) / f"{group}.toml").unlink(missing_ok=True)
    except OSError:
        return False
    return True


def _complete_runs(data_dir, group: str, plans, *, include_unfinished: bool = False) -> dict[int, Path]:
    """``{index: run folder}`` of the validation's runs that completed with the plan they have
    now and whose log reads whole by the cheap checks (a run of a changed plan, or a damaged
    one, does not count). ``include_unfinished``: for an index without such a run, the newest
    run that did not complete (killed, interrupted, stopped early) or is damaged."""
    from munin_cli.logs import read_meta
    from munin_cli.plan import plan_of

    out: dict[int, Path] = {}
    unfinished: dict[int, Path] = {}
    runs_dir = Path(data_dir) / "runs"
    if not runs_dir.is_dir():
        return out
    short = group.split("-", 1)[0]  # run ids start with the UTC time; the group's runs are not older than it
    for d in sorted(runs_dir.iterdir()):
        if d.name < short or not (d / "run.toml").is_file():
            continue
        try:
            meta = read_meta(d)
            if meta.get("plan", {}).get("labels", {}).get("validation") != group:
                continue
            plan = plan_of(meta)
        except Exception:  # a damaged or half-written folder is not a complete run
            continue
        i = int(plan.labels.get("validation_index", -1))
        if plan.protocol_file and not Path(plan.protocol_file).is_absolute():  # (runs recorded before the path was resolved)
            plan = plan.replace(protocol_file=str(Path(plan.protocol_file).resolve()))
        if 0 <= i < len(plans) and plan == plans[i]:
            whole = meta.get("end_reason") == "completed" and not _damaged(d, meta)
            (out if whole else unfinished)[i] = Path(d)
    if include_unfinished:
        return {**unfinished, **out}
    return out


def _damaged(run_dir: Path, meta: dict) -> bool:
    """A completed run whose log does not read whole by the cheap checks (no data read): a part
    it counts missing or not Parquet, or fewer rows in the parts' footers (and journals) than
    ``n_samples``. The report would leave it out, so a resume runs it again (it kept it, and
    the resumed validation's report lacked the run)."""
    from munin_cli.logs import _quick_problems, count_samples

    n = meta.get("n_samples")
    return bool(_quick_problems(run_dir, meta)) or (isinstance(n, int) and count_samples(run_dir) != n)


def _run_and_report(protocol, mod, plans, kept, params, data_dir, reports_dir, prog, *, group, profile, seed, repeats, pf, friction_id,
                    observer, backend, tag, command_line, keep_figures, report_info, yes, executor, total, include_unfinished=False):
    from munin_cli.engine import execute, raise_for, stopped_text
    from munin_cli.errors import warn
    from munin_cli.progress import ticks
    from munin_cli.protocols.common import including_unfinished
    from munin_cli.report import validation as rv
    from munin_cli.report.common import new_report_dir

    confirm = prompt = None
    if backend != "sim":
        from munin_cli.jobs.hardware import hardware_confirm

        prompt = lambda msg: print(f"munin: operator: {msg}", file=sys.stderr, flush=True)  # noqa: E731
        confirm = hardware_confirm(yes, what=f"run the {protocol} validation (motors enabled)")
        if prog is not None:  # the question on a terminal without the live bar redrawn over it
            asked = confirm

            def confirm(device):
                with prog.paused():
                    asked(device)

            confirm.check = asked.check
    t0 = time.perf_counter()
    todo = [p for i, p in enumerate(plans) if i not in kept]
    from munin_cli.jobs import costs

    share = costs.run_share(*costs.validation_s(len(todo), sum(p.duration_s for p in todo), hardware=backend != "sim",
                                                workers=costs.workers_of(executor), n_report=len(plans),
                                                report_sim_s=sum(p.duration_s for p in plans)))
    if prog is not None:
        prog.phase("running", total=len(todo), unit="runs" + (f" ({len(kept)} kept)" if kept else ""))
    with prog.part(0.0, share) if prog is not None else _nothing():
        results = execute(todo, data_dir, command_line=command_line, confirm=confirm, prompt=prompt,
                          progress=ticks(prog, [p.duration_s for p in todo]), executor=executor,
                          stop_on_failure=not include_unfinished) if todo else []
    for r in results:
        if include_unfinished and r.exit_code not in (0, 130):  # a safety stop: analysed as it is
            warn(f"{protocol} segment {r.plan.name}: {stopped_text(r.end_reason, r.detail, r.run_dir)}; "
                 "analysed as it is (--include-unfinished)")
            continue
        raise_for(r, f"{protocol} segment {r.plan.name}")
    by_index = dict(kept)
    by_index.update({int(r.plan.labels["validation_index"]): r.run_dir for r in results})
    run_dirs = [by_index[i] for i in range(len(plans))]
    wall_run = time.perf_counter() - t0
    rid, out = new_report_dir(reports_dir, protocol, tag, name=group)  # the validation's id
    from munin_cli.control import observer_store

    info = {"validation": group, "profile": profile, "seed": seed, "repeats": repeats, "protocol_file": str(pf), "friction_table": friction_id,
            "observer": observer or observer_store.THESIS_DEFAULT, "device": params.name}
    info.update(report_info or {})
    with prog.part(share, 1.0 - share) if prog is not None else _nothing():
        with including_unfinished(include_unfinished):
            built = rv.build(protocol, run_dirs, out, info=info, keep_figures=keep_figures, progress=prog or False, executor=executor)
    res = built["result"]
    fields = mod.JSON_FIELDS
    rows = [{k: r.get(k) for k in fields} for r in res.rows()]
    return {
        "protocol": protocol,
        "report": str(out),
        "report_id": rid,
        "runs": built["runs"],
        "run_dirs": [str(d) for d in run_dirs],
        "results": rows,
        "tables": built["tables"],
        "figures": built["figures"],
        "stability": built.get("stability", []),
        "left_out": built.get("left_out", []),
        "unfinished": built.get("unfinished", []),
        "friction_table": friction_id,
        "observer": observer,
        "repeats": repeats,
        "simulated_s": total,
        "n_kept": len(kept),  # runs a resume kept from before (not run again)
        "run_now_s": sum(p.duration_s for p in todo),  # the runs' seconds this command ran
        "wall_s": time.perf_counter() - t0,
        "wall_run_s": wall_run,
    }


