"""``munin runs list``, ``munin runs show RUN`` and ``munin runs rerun RUN``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from munin_cli.progress import count
from munin_cli.commands.common import JsonOption, ctx_obj, parse_udp_url, print_json, with_options
from munin_cli.errors import InputError


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def show_run(run: str, runs_dir) -> dict:
    """Provenance (run.toml without its column list), a summary of the samples, and the run's
    state (``complete``, ``unfinished``, ``damaged``) with the problems found (each unreadable
    or missing file is also one warning)."""
    from munin_cli import logs

    r = logs.load_run(run, runs_dir=runs_dir)
    meta = dict(r.meta)
    columns = meta.pop("columns", list(r.samples.columns))
    st = meta.get("sample_time_s")
    summary = logs.summarize_samples(r.samples, st if isinstance(st, (int, float)) and not isinstance(st, bool) and st > 0 else None)
    return {"run_dir": str(r.run_dir), "meta": meta, "columns": columns, "summary": summary, "state": r.state,
            "problems": list(r.problems), "journal_rows": r.journal_rows}


def at_device(plan, device: str | None, run_id: str):
    """The plan a rerun executes: the recorded one, or a hardware plan with the device address
    of ``device`` (``udp://HOST:PORT``: the device got another address, the emulator serves
    on another port). A rerun never moves a plan between the simulator and hardware."""
    if device is None:
        return plan
    if not plan.device.is_hardware:
        raise InputError(f"--device: run {run_id} ran on the simulator and reruns there as recorded; --device gives a "
                         f"hardware run another address (to run it on hardware, run the command that made it with --device {device})")
    if not device.startswith("udp://"):
        raise InputError(f"--device: run {run_id} ran on hardware (udp://{plan.device.address}) and reruns on hardware: "
                         f"expected udp://HOST:PORT, got {device!r}")
    host, port = parse_udp_url(device)
    return plan.with_device(address=f"{host}:{port}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def register(app: typer.Typer) -> None:
    runs_app = typer.Typer(help="List and inspect logged runs (data/runs/<run-id>/).", no_args_is_help=True)
    app.add_typer(runs_app, name="runs")

    @runs_app.command("list")
    def list_cmd(ctx: typer.Context, json_out: JsonOption = False) -> None:
        """Table of the runs: id, protocol, start time, samples, end reason, state (complete,
        unfinished: killed or still running, damaged: a file is missing or unreadable, warned
        about)."""
        from munin_cli import logs

        runs_dir = ctx_obj(ctx).runs_dir
        runs = logs.list_runs(runs_dir, warn_problems=True)
        if json_out:
            print_json({"runs_dir": str(runs_dir), "runs": [{**r, "path": str(r["path"])} for r in runs]})
            return
        if not runs:
            typer.echo(f"no runs in {runs_dir}")
            return
        rows = [[r["id"], r["protocol"], r["start_utc"], str(r["n_samples"]), r["end_reason"], r["state"]] for r in runs]
        typer.echo(_table(rows, ["id", "protocol", "start (UTC)", "samples", "end reason", "state"]))

    @runs_app.command("show")
    def show_cmd(
        ctx: typer.Context,
        run: Annotated[str, typer.Argument(help="Run id (or a unique prefix of it) or run folder.")],
        json_out: JsonOption = False,
    ) -> None:
        """Provenance of a run (run.toml) and a summary of its samples (duration, pose
        ranges, saturation share)."""
        out = show_run(run, ctx_obj(ctx).runs_dir)
        if json_out:
            print_json(out)
            return
        meta, s = out["meta"], out["summary"]
        typer.echo(f"run {meta.get('run_id', '?')}  ({out['run_dir']})")
        typer.echo(f"  state: {out['state']}" + (f" ({count(len(out['problems']), 'problem')}, warned above)" if out["problems"] else "")
                   + (f"; {out['journal_rows']} samples read from the journal of a killed run" if out["journal_rows"] else ""))
        for key in ("protocol", "start_utc", "end_utc", "end_reason", "end_detail", "exit_code", "n_samples", "seed", "sample_time_s", "package_version", "git_revision", "friction_table"):
            if key in meta and meta[key] != "":
                typer.echo(f"  {key}: {_fmt(meta[key])}")
        if isinstance(meta.get("command_line"), list):
            typer.echo(f"  command_line: {' '.join(str(w) for w in meta['command_line'])}")
        for sect in ("device", "sim", "settings", "observer_gains"):
            if isinstance(meta.get(sect), dict):
                typer.echo(f"  [{sect}] " + ", ".join(f"{k}={_fmt(v)}" for k, v in meta[sect].items()))
        if isinstance(meta.get("plan"), dict):
            pl = meta["plan"]
            d, c = (pl.get(k) if isinstance(pl.get(k), dict) else {} for k in ("device", "controller"))
            typer.echo(
                f"  [plan] {pl.get('protocol')}/{pl.get('name')}: {c.get('kind')} controller on {d.get('backend')}"
                + (f" (profile {d.get('profile')}, seed {d.get('seed')})" if d.get("backend") == "sim" else f" ({d.get('address')})")
                + f", {_fmt(pl.get('duration_s'))} s; rerun with `munin runs rerun {meta.get('run_id', '?')}`"
            )
        if isinstance(meta.get("protocol_file"), dict):
            typer.echo(f"  protocol_file: {meta['protocol_file'].get('path')} (sha256 {meta['protocol_file'].get('sha256', '')[:12]})")
        typer.echo("samples:")
        typer.echo(f"  rows: {s['n_samples']}")
        if "duration_s" in s:
            typer.echo(f"  duration: {s['duration_s']:.4f} s (t {s['t_start_s']:.4f} .. {s['t_end_s']:.4f} s)")
        for col, rng in s.get("ranges", {}).items():
            typer.echo(f"  {col}: " + ("no finite values" if rng is None else f"{rng[0]:.6g} .. {rng[1]:.6g}"))
        if "saturated_share" in s:
            typer.echo(f"  saturated: {100.0 * s['saturated_share']:.2f} % of samples")
        if "max_abs_current_A" in s:
            typer.echo(f"  max |i| [A]: {_fmt(s['max_abs_current_A'])}")

    @runs_app.command("rerun")
    @with_options(yes="--yes", force="--force")
    def rerun_cmd(
        ctx: typer.Context,
        run: Annotated[str, typer.Argument(help="Run id (or a unique prefix of it) or run folder.")],
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: enable the motors without asking.")] = False,
        device: Annotated[Optional[str], typer.Option("--device", help=(
            "Hardware runs: the device's address now, udp://HOST:PORT (default: the address the run recorded). A simulator "
            "run reruns on the simulator; a hardware run on hardware."))] = None,
        force: Annotated[bool, typer.Option("--force", help=(
            "Hardware: rerun even with admittance gains outside the stable range (the active Z-width map, or the device "
            "file's [control_limits] box), as run-admittance --force; without it such a plan is refused (exit 2). On the "
            "simulator such gains are a warning."))] = False,
        json_out: JsonOption = False,
    ) -> None:
        """Execute the plan a run recorded (run.toml [plan]) again, as a new run. The plan is
        checked as one made from the command line (a wrong value in run.toml is one line
        naming the file and key, exit 2) and its admittance gains go through the gain guard
        of run-admittance (refused on hardware outside the stable range unless --force). The
        new run is not a member of the validation the old one belonged to. On the simulator
        with the same seed the new samples are bit-identical to the old ones; a hardware plan
        (at its recorded address, or at --device udp://HOST:PORT) checks the homing and asks
        for confirmation like any hardware run."""
        import sys

        from munin_cli import logs
        from munin_cli.engine import Stores, execute, raise_for, rerun_plan
        from munin_cli.jobs.admittance import guard_gains
        from munin_cli.jobs.hardware import hardware_confirm

        context = ctx_obj(ctx)
        run_dir = logs._resolve_run_dir(run, context.runs_dir)
        run_id = run_dir.resolve().name
        stores = Stores(context.data_dir)
        plan = at_device(rerun_plan(run_dir, stores), device, run_id)
        if getattr(plan.controller, "kind", "") == "admittance" and plan.controller.md:
            plan, _, _ = guard_gains(plan, stores.device(plan), context.data_dir, force=force)
        # hardware: the homing check (none for a homing run's own plan), then the question
        res = execute(plan, context.data_dir, command_line=["munin", *sys.argv[1:]], stores=stores,
                      confirm=hardware_confirm(yes, what=f"rerun {run_id} (motors enabled)"),
                      prompt=lambda text: print(f"munin: operator: {text}", file=sys.stderr, flush=True))
        out = {**res.summary(), "rerun_of": run_id}
        if json_out:
            print_json(out)
        else:
            typer.echo(f"run {out['run_id']} (rerun of {out['rerun_of']}): {out['end_reason']}, {out['n_samples']} samples, log in {out['run_dir']}")
        raise_for(res, f"rerun of {run_id}")
