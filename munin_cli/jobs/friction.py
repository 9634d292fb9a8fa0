"""Friction identification as a job (thesis ch 4-2-2): plan, execute, analyse, store, report.

With the second links and the end effector removed, a PD controller per joint tracks
constant-velocity segments (fig 4-2); the mean control torque over each segment (after the
first ``discard_s``) is the friction at that velocity. Every session is a run plan executed
by the engine and logged (``<data-dir>/runs/<run-id>/``); the analysis gives a table under
``<data-dir>/friction/<table-id>/`` and a report under ``<reports-dir>/friction/<table-id>/``.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import Any, Callable

from munin_cli.context import Context
from munin_cli.errors import Declined, InputError
from munin_cli.limits import check_seed
from munin_cli.jobs.checks import DEFAULT_PROFILE
from munin_cli.jobs.interrupts import Interrupted, device_arg
from munin_cli.protocols.common import default_protocol_file
from munin_cli.sim.profiles import check_profile

_LOG_COLUMNS = ("t_s",) + tuple(
    f"{c}{j}{u}" for j in range(1, 5) for c, u in (("q", "_rad"), ("i", "_A"), ("tau_fric_true", "_Nm"))
)
HARDWARE_PROMPT = (
    "Friction identification needs the mechanism opened up: remove the second link of every "
    "leg and the end effector, so that each first link turns freely over its range. Done?"
)


def default_protocol_path() -> Path:
    return default_protocol_file("friction")


class _FrictionProgress:
    """Feeds a :class:`munin_cli.progress.Progress` with the friction runs: runs done of
    total, the fraction by samples, the joint and velocity being identified."""

    def __init__(self, plan, prog):
        self.plan = plan
        self.prog = prog
        self.total = sum(s.n_samples for s in plan.sessions)
        self.done_before = 0
        self.n_done = 0
        self.session = None

    def start(self, session) -> None:
        self.session = session

    def _label(self, k: int) -> str:
        s = self.session
        v = None
        for seg in s.segments:
            if seg.k_start <= k < seg.k_end:
                v = seg.velocity_rad_s
                break
        joints = ",".join(str(j) for j in s.joints)
        vtxt = f"v {v:+.3f} rad/s" if v is not None else "hold"
        return f"run {s.run}/{self.plan.protocol.runs} joint{'s' if len(s.joints) > 1 else ''} {joints} {vtxt}"

    def update(self, k: int, n: int) -> None:
        if self.prog is not None:
            self.prog.update(self.n_done, fraction=(self.done_before + k) / max(1, self.total), detail=self._label(k))

    def finish_session(self, n_samples: int) -> None:
        self.done_before += self.session.n_samples
        self.n_done += 1
        if self.prog is not None:
            self.prog.update(self.n_done, fraction=self.done_before / max(1, self.total), detail="")


def identify_friction(
    context: Context,
    spec,
    protocol_path: Path,
    *,
    profile: str = DEFAULT_PROFILE,
    tag: str = "",
    activate: bool = True,
    seed: int = 0,
    confirm: Callable[[str], bool] | None = None,
    progress=True,
    command_line: list[str] | None = None,
    write_report: bool = True,
) -> dict[str, Any]:
    """Run the friction protocol, analyse it, store (and activate) the table, write the
    report. Returns ``table`` (its folder), ``table_id``, ``runs`` (run folders), ``report``,
    ``active``, ``dropped`` (per joint), ``max_spread_Nm`` (per joint), ``wall_s``.
    ``progress``: True for this job's own progress on stderr, False for none, or a
    :class:`munin_cli.progress.Progress` to feed (a campaign's)."""
    from munin_cli import friction_store, logs
    from munin_cli.engine import Stores, execute, raise_for
    from munin_cli.jobs.hardware import require_homed
    from munin_cli.plan import device_plan_fields
    from munin_cli.protocols import friction as pf

    if not spec.is_hardware:
        check_profile(spec.params, profile)
    check_seed(seed)
    friction_store._check_tag(tag)
    protocol = pf.load_protocol(protocol_path, spec.params)
    fplan = pf.plan(protocol, seed=seed)
    address = f"{spec.host}:{spec.port}" if spec.is_hardware else ""
    plans = pf.run_plans(fplan, device_plan_fields(spec.params, backend=spec.backend, address=address), profile=profile, tag=tag)
    if spec.is_hardware:
        if confirm is None or not confirm(HARDWARE_PROMPT):
            raise Declined("friction identification on hardware: not confirmed that the second links are removed; nothing was run")
    wall0 = time.perf_counter()
    from munin_cli.progress import Progress, fmt_duration

    own = progress is True
    prog = Progress("identify-friction", total=len(plans), unit="runs", phase="running") if own else (progress or None)
    if prog is not None and not own:
        prog.phase("running", total=len(plans), unit="runs")
    fprog = _FrictionProgress(fplan, prog)
    from munin_cli.jobs import costs

    run_share = costs.run_share(*costs.friction_s(fplan.duration_s, hardware=spec.is_hardware))  # (the rest: table, fit, report)
    logs_in: list = []
    run_dirs: list[str] = []
    run_ids: list[str] = []
    stores = Stores(context.data_dir)
    try:
        session, completed = None, 0
        try:
            with prog.part(0.0, run_share) if prog is not None else contextlib.nullcontext():
                for session, plan in zip(fplan.sessions, plans):
                    fprog.start(session)
                    res = None
                    res = execute(plan, context.data_dir, command_line=command_line, stores=stores,
                                  progress=lambda _i, k, n, _c: fprog.update(k, n), progress_every=200,
                                  confirm=require_homed if spec.is_hardware else None)
                    run_dirs.append(str(res.run_dir))
                    run_ids.append(res.run_id)
                    if res.exit_code == 130:
                        raise Interrupted(_interrupted_text(len(run_dirs) - 1, len(plans), session, res, context, spec))
                    raise_for(res, f"friction run {session.tag}")
                    completed += 1
                    fprog.finish_session(res.n_samples)
                    logged = set(logs.read_meta(res.run_dir)["columns"])  # (once: run.toml holds the plan's knots)
                    _, df = logs.read_run(res.run_dir, columns=[c for c in _LOG_COLUMNS if c in logged])
                    logs_in.append((session, df))
        except Interrupted:
            raise
        except KeyboardInterrupt:  # between two runs, or while a finished one was read
            cur = None if session is None or completed >= session.run else session
            raise Interrupted(_interrupted_text(completed, len(plans), cur, None, context, spec)) from None
        if prog is not None:
            prog.phase("table and report", fraction=run_share)  # (not 0: the runs' share is done)
        try:
            out = _store_and_report(context, spec, protocol, protocol_path, fplan, logs_in, run_dirs, run_ids, profile=profile, seed=seed,
                                    tag=tag, activate=activate, write_report=write_report, wall0=wall0)
        except Interrupted:
            raise
        except KeyboardInterrupt:
            raise Interrupted(f"identify-friction: all {len(plans)} runs complete under {context.runs_dir}, interrupted while the "
                              "table or its report was written; run `munin friction list` to see whether the table was stored, "
                              f"else `munin identify-friction{device_arg(spec)}` again") from None
    except BaseException:
        if own:
            prog.close()
        raise
    if own:
        prog.close(f"{len(plans)} runs, table and report in {fmt_duration(prog.elapsed())}")
    return out


def _interrupted_text(n_done: int, n_total: int, session, res, context, spec=None) -> str:
    """What an interrupted identification saved and how to go on."""
    if res is not None:
        cut = f"run {session.run} interrupted after {res.n_samples} of {session.n_samples} samples (log {res.run_dir})"
    elif session is not None:
        cut = f"interrupted at the start of run {session.run}"
    else:
        cut = f"interrupted after run {n_done}" if n_done else "interrupted before the first run"
    return (f"identify-friction: {n_done} of {n_total} runs complete under {context.runs_dir}, {cut}; no friction table "
            f"was stored (the active one is unchanged); run `munin identify-friction{device_arg(spec)}` again for a table")


def _store_and_report(context, spec, protocol, protocol_path, fplan, logs_in, run_dirs, run_ids, *, profile, seed, tag, activate,
                      write_report, wall0):
    from munin_cli import friction_store
    from munin_cli.protocols import friction as pf

    result = pf.analyze(logs_in, protocol)
    params = spec.params
    meta = {
        "device": {"name": params.name, "file": str(params.source), "sha256": params.sha256},
        "backend": "hardware" if spec.is_hardware else "sim",
        "profile": "" if spec.is_hardware else profile,
        "seed": seed,
        "protocol": {
            **protocol.to_dict(),
            "source": str(protocol_path),
        },
        "source_runs": run_ids,
        "source_run_dirs": run_dirs,
        **result.meta(),
    }
    stored = friction_store.save_table(context.friction_dir, result.table, meta, points=result.points, tag=tag)
    report = None
    if write_report:  # before the table is made active: a Ctrl-C here leaves the active table as it was
        from munin_cli.report.friction import table_report_dir, write_table_report

        try:
            import dataclasses

            # (written before the activation below: it says what this identification makes the table)
            report = write_table_report(dataclasses.replace(stored, active=bool(activate)), context.reports_dir)
        except KeyboardInterrupt:
            import shutil

            shutil.rmtree(table_report_dir(stored, context.reports_dir), ignore_errors=True)
            raise Interrupted(f"identify-friction: all {len(run_dirs)} runs complete under {context.runs_dir} and the table "
                              f"{stored.id} stored{', not made active' if activate else ''}; interrupted while its report was "
                              f"written (none kept): `munin friction report {stored.id}` writes it"
                              + (f", `munin friction activate {stored.id}` makes the table active" if activate else "")) from None
    before = None  # the table this one replaces as the active one ("" none; None not known: an unreadable marker)
    if activate:
        try:
            before = friction_store.active_id(context.friction_dir) or ""
        except InputError:
            before = None
        stored = friction_store.activate(context.friction_dir, stored.path)
    return {
        "table": str(stored.path),
        "table_id": stored.id,
        "joints": list(result.joints),
        "active": bool(activate),
        **({"active_before": before} if before is not None else {}),
        "runs": run_dirs,
        "report": str(report["markdown"]) if report else "",
        "dropped_rad_s": {str(j): v for j, v in result.dropped().items()},
        "max_spread_Nm": result.meta()["max_spread_Nm"],
        "wall_s": time.perf_counter() - wall0,
        "simulated_s": fplan.duration_s,
    }


def compare_tables(context: Context, ref_a: str, ref_b: str, *, floor_Nm: float, write_report: bool = True) -> dict[str, Any]:
    """Compare two stored tables (:func:`munin_cli.protocols.friction.compare`) and write the
    comparison report."""
    from munin_cli import friction_store
    from munin_cli.protocols import friction as pf

    if not (math.isfinite(floor_Nm) and floor_Nm >= 0):
        raise InputError(f"floor_Nm: expected a torque >= 0 in N m, got {floor_Nm}")
    a = friction_store.load(context.friction_dir, ref_a)
    b = friction_store.load(context.friction_dir, ref_b)
    for st in (a, b):
        if st.points is None:
            raise InputError(f"friction table {st.id}: no per-run points ({st.path / friction_store.POINTS_FILE}); cannot compare runs")
    cmp = pf.compare(a.rows, a.points, b.rows, b.points, floor_Nm=floor_Nm)
    if not cmp["joints"]:
        raise InputError(f"friction compare: tables {a.id} and {b.id} have no joint in common")
    if not any(c["compared"] for c in cmp["joints"]):  # (each joint would read 'unchanged', with nan everywhere)
        def kept(st):
            return ", ".join(f"{v:g}" for v in sorted({abs(float(x)) for x in st.rows.velocity_rad_s[st.rows.kept.astype(bool)]}))

        raise InputError(f"friction compare: tables {a.id} and {b.id} have no velocity that both kept (speeds [rad/s] of "
                         f"{a.id}: {kept(a)}; of {b.id}: {kept(b)}), so nothing can be compared; identify both with the same "
                         "protocol speeds (speeds_rad_s)")
    out = {"a": a.id, "b": b.id, "test": cmp["test"], "floor_Nm": floor_Nm, "joints": cmp["joints"]}
    if write_report:
        from munin_cli.report.friction import write_compare_report

        rep = write_compare_report(a, b, cmp, context.reports_dir)
        out["report"] = str(rep["markdown"])
    return out
