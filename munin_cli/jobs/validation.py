"""A validation protocol as a job (step, spring, mass; thesis ch 6): plan, bind to the device
and the stores, execute, and write the report."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from munin_cli.errors import InputError
from munin_cli.jobs.checks import DEFAULT_PROFILE, warn_friction_table

PROTOCOL_NAMES = ("step", "spring", "mass")
#: the share of a validation's wall time its runs take (the rest: the report), for the ETA
RUN_SHARE = 0.55


def _nothing():
    import contextlib

    return contextlib.nullcontext()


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
) -> dict[str, Any]:
    """Plan, run and report one validation protocol; returns ``report`` (folder), ``runs``
    (ids), ``run_dirs``, ``results`` (rows of the main table), ``tables``, ``wall_s``.

    ``repeats``: runs per condition (default: the protocol file's ``repeats``). ``executor``:
    run the simulator plans in parallel on it (:func:`munin_cli.engine.make_executor`).
    ``observer`` / ``friction_table``: the stores by id (default: the active ones).
    ``progress``: a :class:`munin_cli.progress.Progress` to feed (a campaign's), True for
    this job's own (runs done of total, elapsed, ETA, then the report), False for none."""
    from munin_cli import logs
    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.protocols.common import bind, default_protocol_file
    from munin_cli.report import validation as rv
    from munin_cli.sim.profiles import PROFILE_NAMES

    if protocol not in PROTOCOL_NAMES:
        raise InputError(f"protocol: expected one of {', '.join(PROTOCOL_NAMES)}, got {protocol!r}")
    if backend == "sim" and profile not in PROFILE_NAMES:
        raise InputError(f"profile: expected one of {', '.join(PROFILE_NAMES)}, got {profile!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed: expected an integer >= 0, got {seed!r}")
    mod = rv.PROTOCOLS[protocol]
    pf = Path(protocol_file) if protocol_file is not None else default_protocol_file(protocol)
    cfg = mod.load_config(pf)
    group = logs.make_run_id(protocol, tag, logs.utc_now())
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
    if plans and friction_id:
        warn_friction_table(data_dir, friction_id, plans[0].device, device_name=params.name)
    total = sum(p.duration_s for p in plans)
    from munin_cli.progress import Progress, fmt_duration

    own = progress is True
    prog = Progress(f"validate {protocol}") if own else (progress or None)
    try:
        out = _run_and_report(protocol, mod, plans, params, data_dir, reports_dir, prog, group=group, profile=profile, seed=seed,
                              repeats=repeats, pf=pf, friction_id=friction_id, observer=observer, backend=backend, tag=tag,
                              command_line=command_line, keep_figures=keep_figures, report_info=report_info, yes=yes,
                              executor=executor, total=total)
    except BaseException:
        if own:
            prog.close()
        raise
    if own:
        prog.close(f"{len(plans)} runs and the report in {fmt_duration(prog.elapsed())}")
    return out


def _run_and_report(protocol, mod, plans, params, data_dir, reports_dir, prog, *, group, profile, seed, repeats, pf, friction_id,
                    observer, backend, tag, command_line, keep_figures, report_info, yes, executor, total):
    from munin_cli.engine import execute, raise_for
    from munin_cli.progress import ticks
    from munin_cli.report import validation as rv
    from munin_cli.report.common import new_report_dir

    confirm = prompt = None
    if backend != "sim":
        from munin_cli.device.factory import confirm_enable

        prompt = lambda msg: print(f"munin: operator: {msg}", file=sys.stderr, flush=True)  # noqa: E731
        confirm = lambda dev: confirm_enable(dev, yes, what=f"run the {protocol} validation (motors enabled)")  # noqa: E731
    t0 = time.perf_counter()
    if prog is not None:
        prog.phase("running", total=len(plans), unit="runs")
    with prog.part(0.0, RUN_SHARE) if prog is not None else _nothing():
        results = execute(plans, data_dir, command_line=command_line, confirm=confirm, prompt=prompt,
                          progress=ticks(prog, [p.duration_s for p in plans]), executor=executor)
    for r in results:
        raise_for(r, f"{protocol} segment {r.plan.name}")
    run_dirs = [r.run_dir for r in results]
    wall_run = time.perf_counter() - t0
    rid, out = new_report_dir(reports_dir, protocol, tag)
    info = {"validation": group, "profile": profile, "seed": seed, "repeats": repeats, "protocol_file": str(pf), "friction_table": friction_id,
            "observer": observer or "thesis-default", "device": params.name}
    info.update(report_info or {})
    with prog.part(RUN_SHARE, 1.0 - RUN_SHARE) if prog is not None else _nothing():
        built = rv.build(protocol, run_dirs, out, info=info, keep_figures=keep_figures, progress=prog or False)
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
        "friction_table": friction_id,
        "observer": observer,
        "repeats": repeats,
        "simulated_s": total,
        "wall_s": time.perf_counter() - t0,
        "wall_run_s": wall_run,
    }


