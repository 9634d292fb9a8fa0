"""``munin report RUN_OR_REPORT``: rebuild a report from its logs, without rerunning."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from munin_cli.commands.common import JsonOption, ctx_obj, print_json
from munin_cli.errors import InputError


def regenerate(target: str, runs_dir: Path, reports_dir: Path, *, out: Path | None = None) -> dict[str, Any]:
    """``target``: a report folder (with report.toml; rebuilt in place unless ``out``), or a
    run folder / run id of a validation (the report of all runs of that validation goes to
    ``out`` or a new folder under ``reports_dir``)."""
    from munin_cli.logs import _resolve_run_dir, read_meta
    from munin_cli.protocols.common import group_runs
    from munin_cli.report import validation as rv
    from munin_cli.report.common import REPORT_FILE, new_report_dir, read_report_toml

    p = Path(target)
    if not (p / REPORT_FILE).exists() and (reports_dir / target / REPORT_FILE).exists():
        p = reports_dir / target
    if (p / REPORT_FILE).exists():
        info = read_report_toml(p)
        kind = info.get("kind", "validation")
        dest = Path(out) if out is not None else p
        if kind == "campaign":
            from munin_cli.report.campaign import rebuild

            return rebuild(p, dest, runs_dir=runs_dir)
        run_dirs = []
        for rid, d in zip(info.get("runs", []), info.get("run_dirs", [None] * len(info.get("runs", [])))):
            if d and Path(d).is_dir():
                run_dirs.append(Path(d))
            else:
                run_dirs.append(_resolve_run_dir(rid, runs_dir))
        keep = {k: v for k, v in info.items() if k not in ("kind", "protocol", "report_id", "runs", "run_dirs", "main_table", "tables", "figures")}
        built = rv.build(info["protocol"], run_dirs, dest, info=keep)
        return {"report": str(dest), "protocol": info["protocol"], "runs": built["runs"], "tables": list(built["tables"])}
    run_dir = _resolve_run_dir(target, runs_dir)
    meta = read_meta(run_dir)
    protocol = meta.get("protocol", "")
    if protocol not in rv.PROTOCOLS:
        raise InputError(f"RUN_OR_REPORT: run {meta.get('run_id')} is a {protocol!r} run; reports exist for {', '.join(rv.PROTOCOLS)} runs")
    group = meta.get("plan", {}).get("labels", {}).get("validation", "")
    run_dirs = group_runs(run_dir.parent, group) if group else [run_dir]
    if run_dir.resolve() not in [d.resolve() for d in run_dirs]:
        run_dirs = [run_dir]
    if out is not None:
        dest = Path(out)
    else:
        _, dest = new_report_dir(reports_dir, protocol, "regen")
    built = rv.build(protocol, run_dirs, dest, info={"validation": group, "regenerated_from": str(target)})
    return {"report": str(dest), "protocol": protocol, "runs": built["runs"], "tables": list(built["tables"])}


def register(app: typer.Typer) -> None:
    @app.command("report")
    def report_cmd(
        ctx: typer.Context,
        target: Annotated[str, typer.Argument(metavar="RUN_OR_REPORT", help="A report folder, or a run folder / run id of a validation.")],
        out: Annotated[Optional[Path], typer.Option("--out", help="Write the report here (default: in place for a report folder).")] = None,
        json_out: JsonOption = False,
    ) -> None:
        """Regenerate a validation or campaign report from its run logs (no rerun)."""
        c = ctx_obj(ctx)
        r = regenerate(target, c.runs_dir, c.reports_dir, out=out)
        if json_out:
            print_json(r)
        else:
            if r.get("protocol") == "campaign":
                print(f"campaign report: {r['report']}")
            else:
                print(f"{r['protocol']} report from {len(r['runs'])} runs: {r['report']}")
