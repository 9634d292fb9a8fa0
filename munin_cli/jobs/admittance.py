"""An admittance session as a job (eq 5-4 with the observer of ch 5-1): plan (scenario and
options), check the gains, execute, report."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from munin_cli.errors import InputError
from munin_cli.jobs.checks import DEFAULT_PROFILE, warn_friction_table
from munin_cli.limits import check_in_workspace, check_seed
from munin_cli.sim.profiles import check_profile


# ----------------------------------------------------------------------------- the run
def _status(adapter) -> str:
    """What the handle feels now: the force estimate and the share of saturated ticks."""
    ctl = adapter.controller
    w = ctl.observer.state.w_ext_hat
    sat = adapter.n_saturated / max(1, adapter.n_ticks)
    return f"W_ext_hat ({w[0]:+.4f} N m, {w[1]:+.2f} N, {w[2]:+.2f} N), saturated {100 * sat:.1f} %"


def admittance_plan(
    spec,
    context,
    *,
    md=None,
    kd=None,
    kp=None,
    p_ref=None,
    duration_s: float | None = None,
    scenario: str | None = None,
    profile: str = DEFAULT_PROFILE,
    seed: int = 0,
    force_estimate: bool = True,
    mass_compensation: bool = True,
    friction_compensation: bool = True,
    coriolis: str = "complete",
    observer_name: str | None = None,
    friction_ref: str | None = None,
    tag: str | None = None,
):
    """The plan of one admittance session: the scenario's (if any) with the options on top,
    the stores chosen now (the named or active observer and friction table)."""
    from munin_cli import friction_store
    from munin_cli.control import observer_store
    from munin_cli.control.admittance import CORIOLIS_MODES
    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields
    from munin_cli.protocols.scenario import load_scenario

    params = spec.params
    if scenario and spec.is_hardware:
        raise InputError("scenario: scenarios drive the simulator's environment; not available with a udp:// device")
    base = load_scenario(scenario) if scenario else None
    if base is None:
        base = RunPlan(protocol="admittance", name="", device=DevicePlan(), controller=AdmittancePlan(), duration_s=0.0)
    c0 = base.controller
    md = tuple(md) if md is not None else c0.md
    if not md:
        raise InputError("md: expected the desired mass T,X,Y (kg m^2, kg, kg) (or a scenario with [gains])")
    duration_s = duration_s if duration_s is not None else (base.duration_s or None)
    if duration_s is None:
        raise InputError("duration_s: expected a duration in s (or a scenario with duration_s)")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s: expected a duration > 0 s, got {duration_s!r}")
    if coriolis not in CORIOLIS_MODES:
        raise InputError(f"coriolis: expected one of {', '.join(CORIOLIS_MODES)}, got {coriolis!r}")
    if any(not (math.isfinite(m) and m > 0) for m in md):
        raise InputError(f"md: expected desired masses > 0, got {[float(m) for m in md]}")
    if not spec.is_hardware:
        check_profile(params, profile)
        check_in_workspace(params, base.device.start_pose, f"{scenario}: key 'start_pose'" if scenario else "start_pose",
                           "a start pose")
    check_seed(seed)
    if observer_name:
        observer_store.load_named(context.observers_dir, observer_name)  # refuse a bad name now
        obs = observer_name
    else:
        obs = active_observer(context.data_dir)
    fric = ""
    if friction_compensation:
        fric = friction_store.load(context.friction_dir, friction_ref).id if friction_ref else active_friction_table(context.data_dir)
    dev = DevicePlan(
        **device_plan_fields(params, backend=spec.backend, address=f"{spec.host}:{spec.port}" if spec.is_hardware else ""),
        profile=profile if not spec.is_hardware else "", seed=int(seed), start_pose=base.device.start_pose,
        environment=base.device.environment,
    )
    ctl = AdmittancePlan(
        md=md, kd=tuple(kd) if kd is not None else c0.kd, kp=tuple(kp) if kp is not None else c0.kp,
        force_estimate=force_estimate, mass_compensation=mass_compensation, friction_compensation=friction_compensation,
        coriolis=coriolis, p_ref=tuple(p_ref) if p_ref is not None else (0.0, 0.0, 0.0), references=c0.references,
    )
    return base.replace(device=dev, controller=ctl, duration_s=float(duration_s), tag=tag or base.name, observer=obs,
                        friction_table=fric)


def guard_gains(plan, params, data_dir, *, force: bool, warn_stream=None):
    """The gain guard of an admittance plan (``run-admittance``, ``runs rerun``): its gains
    against the stable range, the active Z-width map (``<data-dir>/limits``) on its axis when
    the map was made with the plan's observer design, the box of the device file
    (``[control_limits]``) otherwise; refused on hardware unless ``force`` (InputError of field
    ``force``), a warning on the simulator or when forced. Returns ``(plan, map_notes,
    warnings)``: the plan labelled with its ``gain_warnings`` (when there are any or it had the
    label) and ``forced``, the note that the map was not used, the warnings (each also printed
    as one ``munin: warning:`` line)."""
    from munin_cli import limits_store
    from munin_cli.control.limits import enforce, limits_of_device
    from munin_cli.jobs.limits import map_design_mismatch

    c = plan.controller
    zmap = limits_store.load_active(Path(data_dir) / "limits")
    map_notes = []
    if zmap is not None:  # a map holds for the design it was made with: another design's gains go by the box
        mismatch = map_design_mismatch(zmap, plan.observer, data_dir, float(params.sample_time))
        if mismatch:
            zmap = None
            map_notes = [f"{mismatch}: the map is not used, the gains are checked against the box of {params.source} "
                         "([control_limits]); a map of this design: munin explore-limits with this observer"]
            print(f"munin: warning: {map_notes[0]}", file=warn_stream or sys.stderr)
    warnings = enforce(limits_of_device(params), c.md, c.kd, c.kp, hardware=plan.device.is_hardware, force=force, zmap=zmap)
    for w in warnings:
        print(f"munin: warning: gains outside the stable range: {w}", file=warn_stream or sys.stderr)
    labels = {k: v for k, v in plan.labels.items() if k not in ("gain_warnings", "forced")}
    if warnings or "gain_warnings" in plan.labels:  # (a rerun of a plan the guard has nothing to say about: the plan as recorded)
        labels["gain_warnings"] = tuple(warnings)
    if force and warnings:
        labels["forced"] = True
    return plan.replace(labels=labels), map_notes, warnings


def run_admittance(spec, context, *, force: bool = False, yes: bool = False, report: bool = True, command_line=None,
                   progress=False, warn_stream=None, **plan_options) -> dict[str, Any]:
    """Plan, check the gains against the device's stable ranges (refused on hardware unless
    ``force``, a warning on the simulator), execute, and (optionally) write the report.
    ``progress``: True for progress on stderr (s simulated of total, the force estimate)."""
    from munin_cli.engine import execute
    from munin_cli.jobs.hardware import hardware_confirm

    from munin_cli.limits import check_plan

    plan = admittance_plan(spec, context, **plan_options)
    c = plan.controller
    check_plan(plan, spec.params)  # a value out of its physical range first: one error, not a stable-range warning before it
    plan, map_notes, warnings = guard_gains(plan, spec.params, context.data_dir, force=force, warn_stream=warn_stream)
    friction_warnings = []
    no_table = None
    if c.friction_compensation and not plan.friction_table:  # as validate says it, after the run: nothing to compensate with
        no_table = "no active friction table: the run has no friction compensation (munin identify-friction makes one)"
        friction_warnings = [no_table]
    elif c.friction_compensation:
        friction_warnings = warn_friction_table(
            context.data_dir, plan.friction_table, plan.device, device_name=spec.params.name, stream=warn_stream,
            alternatives="pick another table (--friction-table ID), or run without it (--no-friction-compensation)")
    if report:  # an unwritable reports folder is found before the session, not after it
        from munin_cli.logs import check_writable_dir

        check_writable_dir(context.reports_dir, "reports folder")
    from munin_cli.progress import Progress

    prog = Progress("run-admittance", total=plan.duration_s, unit="s", phase="running") if progress else None

    def tick(_i, k, n, adapter):
        if prog is not None:
            prog.update(plan.duration_s * k / max(n, 1), detail=_status(adapter) if adapter is not None else None)

    try:
        res = execute(plan, context.data_dir, command_line=command_line, progress=tick if prog is not None else None, progress_every=250,
                      confirm=hardware_confirm(yes, what="run an admittance session (motors enabled)"))
        if no_table is not None:  # (after the run: a refused command says only why)
            print(f"munin: warning: {no_table}", file=warn_stream or sys.stderr)
        out = _summary(res, plan, c, map_notes + warnings + friction_warnings, context, report, prog)
    finally:
        if prog is not None:
            prog.close()
    return out


def _summary(res, plan, c, warnings, context, report, prog) -> dict[str, Any]:
    out: dict[str, Any] = {
        **res.summary(),
        "warnings": list(warnings),
        "friction_table": plan.friction_table if c.friction_compensation else "",
        "observer": plan.observer or "thesis defaults",
    }
    out.setdefault("saturated_fraction", 0.0)
    from munin_cli.report.admittance import summarize, write_report

    out["summary"] = summarize(res.run_dir)
    if report:
        if prog is not None:
            prog.phase("writing the report")
        out["report"] = str(write_report(res.run_dir, context.reports_dir))
    return out


