"""``munin report RUN_OR_REPORT``: rebuild a report from its logs, without rerunning."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from munin_cli.commands.common import JsonOption, ctx_obj, options, print_json
from munin_cli.errors import InputError
from munin_cli.progress import count


def _is_file(p: Path) -> bool:
    try:
        return p.is_file()
    except (OSError, ValueError):
        return False


def _is_dir(p: Path) -> bool:
    try:
        return p.is_dir()
    except (OSError, ValueError):  # a name too long, a NUL: no folder
        return False


def _check_out(out: Path | None) -> None:
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise InputError(f"out: {out} exists and is not a folder; give a folder for the report")


def _build(rv, protocol: str, run_dirs, dest: Path, info: dict, *, created: bool) -> dict:
    """``rv.build`` with the runs that did not complete or are damaged left out (warned about,
    listed in report.toml ``left_out``) unless --include-unfinished; a failure of the analysis
    removes a report folder made for it and is one line (exit 2), never a traceback.

    A report folder that exists (``created`` False: rebuilt in place, or --out an existing
    folder) is built in a hidden folder beside it and its files moved in at the end, report.toml
    last: a Ctrl-C or a failure before leaves the old report as it was (it left new tables
    beside the old report.md, report.toml and figures, nothing saying so)."""
    import os
    import shutil

    from munin_cli.errors import MuninError
    from munin_cli.jobs.interrupts import Interrupted
    from munin_cli.report.common import REPORT_FILE, read_report_toml, write_report_toml

    work = dest if created else dest.parent / f".{dest.name}.building-{os.getpid()}"
    if not created:
        shutil.rmtree(work, ignore_errors=True)

    def drop():
        shutil.rmtree(work, ignore_errors=True)

    try:
        built = rv.build(protocol, run_dirs, work, info=info)
        kept = set(built.get("runs", []))
        left = [str(d) for d in run_dirs if Path(d).name not in kept]
        if left:
            rinfo = read_report_toml(work)
            rinfo["left_out"] = left
            write_report_toml(work, rinfo)
            built["left_out"] = left
    except MuninError:
        drop()
        raise
    except (ArithmeticError, LookupError, ValueError, TypeError) as exc:
        drop()
        raise InputError(f"RUN_OR_REPORT: the {protocol} runs cannot be analysed ({type(exc).__name__}: {exc}); "
                         "a cut-short or damaged run is the usual cause (leave out --include-unfinished)") from None
    except KeyboardInterrupt:
        drop()
        raise Interrupted(f"report: no report written (the folder {dest} was removed)" if created
                          else f"report: the report in {dest} is unchanged") from None
    if not created:
        from munin_cli.logs import fsync_dir

        dest.mkdir(parents=True, exist_ok=True)
        names = sorted(os.listdir(work), key=lambda n: n == REPORT_FILE)  # report.toml last: it says the report is whole
        for name in names:
            if (work / name).is_dir() and (dest / name).is_dir():
                shutil.rmtree(dest / name)
            os.replace(work / name, dest / name)
        fsync_dir(dest)
        drop()
    built["dir"] = dest
    return built


def regenerate(target: str, runs_dir: Path, reports_dir: Path, *, out: Path | None = None,
               include_unfinished: bool = False) -> dict[str, Any]:
    """``target``: a report folder (with report.toml; rebuilt in place unless ``out``), or a
    run folder / run id of a validation (the report of all runs of that validation goes to
    ``out`` or a new folder under ``reports_dir``). Runs that did not complete, or whose logs
    are damaged, are left out of the tables with a warning (and listed in report.toml
    ``left_out``) unless ``include_unfinished``."""
    from munin_cli.protocols.common import including_unfinished
    from munin_cli.report.common import REPORT_FILE

    _check_out(out)
    text = str(target)
    if not text or "\x00" in text or len(text) > 4096:
        raise InputError(f"RUN_OR_REPORT: expected a report folder, a run folder or a run id, got {text[:80]!r}")
    p = Path(text)
    if not _is_file(p / REPORT_FILE) and "/" not in text and _is_file(reports_dir / text / REPORT_FILE):
        p = reports_dir / text
    with including_unfinished(include_unfinished):
        return _regenerate(p, text, Path(runs_dir), Path(reports_dir), out)


def _regenerate(p: Path, target: str, runs_dir: Path, reports_dir: Path, out: Path | None) -> dict[str, Any]:
    from munin_cli.logs import _resolve_run_dir, check_writable_dir, read_meta
    from munin_cli.protocols.common import group_runs
    from munin_cli.report import validation as rv
    from munin_cli.report.common import REPORT_FILE, new_report_dir, read_report_toml

    if _is_file(p / REPORT_FILE):
        info = read_report_toml(p)
        kind = info.get("kind", "validation")
        dest = Path(out) if out is not None else p
        if kind == "campaign":
            from munin_cli.progress import Progress
            from munin_cli.report.campaign import rebuild

            # (one phase: the validations' logs read and analysed again, then the report; it
            # said nothing for the 9 s this takes after a default campaign)
            with Progress("report campaign", phase="reading and analysing the campaign's runs"):
                return rebuild(p, dest, runs_dir=runs_dir)
        runs, dirs = info.get("runs", []), info.get("run_dirs", [])
        if not isinstance(runs, list) or not isinstance(dirs, list):
            raise InputError(f"{p / REPORT_FILE}: key 'runs': expected a list of run ids")
        # ``run_dirs`` holds every run of the report, ``runs`` only those analysed (a report that
        # left runs out has fewer ids than folders): the folders are the list, each found by its
        # name (the run id) under the runs folder when it is not where it was. (Paired with the
        # ids one by one, a regeneration after a run was left out dropped the last runs, one
        # more each time, and listed the left-out run twice.)
        wanted = [(Path(str(d)).name, str(d)) for d in dirs if d] if dirs else [(str(r), "") for r in runs]
        left = info.get("left_out", [])  # left out last time: judged again
        wanted += [(Path(str(d)).name, str(d)) for d in (left if isinstance(left, list) else []) if d]
        run_dirs, seen = [], set()
        for rid, d in wanted:
            if rid in seen:
                continue
            seen.add(rid)
            if d and Path(d).is_dir():
                run_dirs.append(Path(d))
                continue
            try:
                run_dirs.append(_resolve_run_dir(rid, runs_dir))
            except InputError:
                raise InputError(f"{p / REPORT_FILE}: run {rid} of the report: no run folder at {d or rid!r} nor in {runs_dir} "
                                 "(moved or deleted; give the data folder that holds it with --data-dir)") from None
        keep = {k: v for k, v in info.items() if k not in ("kind", "protocol", "report_id", "runs", "run_dirs", "main_table", "tables", "figures", "left_out")}
        created = out is not None and not dest.exists()  # (a new --out folder: removed when the build fails)
        if out is not None:
            check_writable_dir(dest, "report folder")
        built = _build(rv, str(info.get("protocol", "")), run_dirs, dest, keep, created=created)
        return {"report": str(dest), "protocol": info["protocol"], "runs": built["runs"], "tables": list(built["tables"]),
                "left_out": built.get("left_out", [])}
    try:
        run_dir = _resolve_run_dir(target, runs_dir)
    except InputError as exc:
        if _is_dir(p):  # a report folder whose build was killed before its report.toml, or a report of another kind
            raise InputError(f"RUN_OR_REPORT: {str(p)!r} is neither a report folder that munin report rebuilds (no {REPORT_FILE}: "
                             f"a build that did not finish leaves none, build the report again from one of its runs, `munin "
                             f"report RUN_ID`; {', '.join(rv.PROTOCOLS)} validation and campaign reports are rebuilt, a "
                             f"bandwidth, admittance, friction or observer report is written again by its command) nor a run "
                             f"folder") from None
        raise InputError(f"RUN_OR_REPORT: {str(exc).removeprefix('RUN: ')}") from None
    meta = read_meta(run_dir)
    protocol = meta.get("protocol", "")
    if protocol not in rv.PROTOCOLS:
        raise InputError(f"RUN_OR_REPORT: run {meta.get('run_id')} is a run of kind {protocol!r}; reports exist for {', '.join(rv.PROTOCOLS)} runs")
    plan = meta.get("plan", {})
    labels = plan.get("labels", {}) if isinstance(plan, dict) else {}
    group = str(labels.get("validation", "")) if isinstance(labels, dict) else ""
    run_dirs = group_runs(run_dir.parent, group) if group else [run_dir]
    if run_dir.resolve() not in [d.resolve() for d in run_dirs]:
        run_dirs = [run_dir]
    if out is not None:
        dest = Path(out)
        created = not dest.exists()
        check_writable_dir(dest, "report folder")
    else:
        check_writable_dir(reports_dir, "reports folder")
        # named after the validation, as its report (<id>-2 beside a finished one; an unfinished one is built again)
        _, dest = new_report_dir(reports_dir, protocol, "regen", name=group or None)
        created = True
    built = _build(rv, protocol, run_dirs, dest, {"validation": group, "regenerated_from": str(target)}, created=created)
    return {"report": str(dest), "protocol": protocol, "runs": built["runs"], "tables": list(built["tables"]),
            "left_out": built.get("left_out", [])}


def register(app: typer.Typer) -> None:
    @app.command("report")
    def report_cmd(
        ctx: typer.Context,
        target: Annotated[str, typer.Argument(metavar="RUN_OR_REPORT", help="A report folder, or a run folder / run id of a validation.")],
        out: Annotated[Optional[Path], typer.Option("--out", help="Write the report here (default: in place for a report folder).")] = None,
        include_unfinished: Annotated[bool, typer.Option("--include-unfinished", help="Keep runs that did not complete (killed, stopped early) or whose logs are damaged in the tables (default: left out, with a warning).")] = False,
        json_out: JsonOption = False,
    ) -> None:
        """Regenerate a validation or campaign report from its run logs (no rerun). Runs that
        did not complete or are damaged are left out of the tables (with a warning, and listed
        in report.toml) unless --include-unfinished."""
        c = ctx_obj(ctx)
        with options(out="--out"):
            r = regenerate(target, c.runs_dir, c.reports_dir, out=out, include_unfinished=include_unfinished)
        if json_out:
            print_json(r)
        else:
            if r.get("protocol") == "campaign":
                print(f"campaign report: {r['report']}")
            else:
                print(f"{r['protocol']} report from {count(len(r['runs']), 'run')}: {r['report']}")
