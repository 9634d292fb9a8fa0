"""``munin validate --protocol step|spring|mass``: the thesis' validation experiments (ch 6)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import executor_for, warn_simulator_only, check_tag, existing_file, DEFAULT_PROFILE, ProfileOption, DeviceFileOption, DeviceOption, JsonOption, SchedulerOption, WorkersOption, ctx_obj, print_json, resolve_device, with_options, RUN_OPTIONS
from munin_cli.errors import InputError
from munin_cli.progress import count
from munin_cli.jobs.validation import PROTOCOL_NAMES, run_validation

def _print_human(out: dict, *, no_compensation_asked: bool = False, hardware: bool = False) -> None:
    from munin_cli.report.common import markdown_table
    from munin_cli.report.validation import TABLE_6_1_CONVENTION, TABLE_6_2_CONVENTION

    if out["protocol"] == "spring":  # beside the thesis' table 6-1, in its convention
        print(f"table 6-1 beside the thesis ({TABLE_6_1_CONVENTION}):")
        print(markdown_table(out["tables"]["table_6_1_vs_thesis"], ["axis", "row", "ours_real_force_mag_N", "ours_estimate_mag_N",
                                                                   "ours_error_thesis_N", "ours_error_thesis_pct", "thesis_error_pct"]))
    elif out["protocol"] == "mass":  # beside the thesis' table 6-2, in its convention
        print(f"table 6-2 beside the thesis ({TABLE_6_2_CONVENTION}), rad/s:")
        print(markdown_table(out["tables"]["table_6_2_vs_thesis"], ["md_kg", "expected_rad_s", "ours_dominant_x_rad_s",
                                                                   "ours_error_x_pct_thesis_def", "thesis_error_x_pct",
                                                                   "ours_dominant_y_rad_s", "ours_error_y_pct_thesis_def",
                                                                   "thesis_error_y_pct"]))
    else:
        cols = ["axis", "group", "kpd", "zeta", "variant", "overshoot_pct", "settling_s", "steady_error", "cross_coupling_peak",
                "saturated_pct", "rms_from_ideal"]
        print(markdown_table(out["tables"]["steps"], cols))
    for line in out.get("stability", []):
        print(line.replace("**", ""))
    for e in out.get("left_out", []):
        print(f"left out: run {e['run_id']} ({e['state']}): {e['why']}")
    for e in out.get("unfinished", []):
        print(f"unfinished, analysed as asked: run {e['run_id']} ({e['state']}): {e['why']}")
    if not out["friction_table"] and not no_compensation_asked:
        from munin_cli.errors import warn

        warn("no active friction table: the runs had no friction compensation (munin identify-friction makes one)")
    n, kept = len(out["runs"]), int(out.get("n_kept", 0))
    runs = f"{count(n, 'run')} ({n - kept} run now, {kept} kept from before)" if kept else count(n, "run")
    secs = out.get("run_now_s", out["simulated_s"]) if kept else out["simulated_s"]
    print(f"{runs}, {secs:.1f} s {'on the device' if hardware else 'simulated'} in {out['wall_s']:.1f} s; report in {out['report']}")


def register(app: typer.Typer) -> None:
    @app.command("validate")
    @with_options(**RUN_OPTIONS, protocol="--protocol", protocol_file="--protocol-file", resume="--resume", resume_id="--id",
                  include_unfinished="--include-unfinished", friction_table="--friction-table")
    def validate_cmd(
        ctx: typer.Context,
        protocol: Annotated[str, typer.Option("--protocol", help="step (ch 6-1, app. B), spring (ch 6-2), mass (ch 6-3) or bandwidth (the force estimate against the simulator's truth).")],
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        profile: ProfileOption = DEFAULT_PROFILE,
        protocol_file: Annotated[Optional[Path], typer.Option("--protocol-file", help="Protocol file (default protocols/<protocol>.toml).")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Short tag at the end of the report id.")] = None,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: skip the confirmation before the motors are enabled.")] = False,
        repeats: Annotated[Optional[int], typer.Option("--repeats", help="Runs per condition (default: the protocol file's repeats).")] = None,
        workers: WorkersOption = None,
        scheduler: SchedulerOption = None,
        resume: Annotated[bool, typer.Option("--resume", help="Continue the newest unfinished validation of --protocol (or --id): run only its missing runs, then write the report.")] = False,
        resume_id: Annotated[Optional[str], typer.Option("--id", help="With --resume: the validation to continue (id or unique prefix, from the interrupt message).")] = None,
        include_unfinished: Annotated[bool, typer.Option("--include-unfinished", help=(
            "Analyse runs that did not complete, as far as they were logged: a run a safety check stopped early is kept "
            "instead of stopping the validation (exit 1), and with --resume a run an earlier session left unfinished "
            "(Ctrl-C, killed, stopped) is kept instead of run again. The report names every such run as unfinished. "
            "Default: they are not analysed (runs with damaged logs are left out and listed in the report)."))] = False,
        friction_table: Annotated[Optional[str], typer.Option("--friction-table", help=(
            "Friction table id (or unique prefix) to compensate with, or 'none' for no friction compensation "
            "(e.g. on the ideal profile, which has no friction). Default: the active table."))] = None,
        json_out: JsonOption = False,
    ) -> None:
        """Run a validation protocol of the thesis and write its report (report.md, CSV tables,
        PNG figures) under the reports dir; the runs are logged under the data dir."""
        c = ctx_obj(ctx)
        check_tag(tag)
        if protocol not in PROTOCOL_NAMES + ("bandwidth",):
            raise InputError(f"--protocol: expected one of {', '.join(PROTOCOL_NAMES + ('bandwidth',))}, got {protocol!r}")
        existing_file(protocol_file, "--protocol-file", f"{protocol} protocol file (TOML)")
        spec = resolve_device(device, device_file, c)
        warn_simulator_only(ctx, spec, {"profile": "--profile", "seed": "--seed", "workers": "--workers", "scheduler": "--scheduler"})
        if protocol == "bandwidth":  # options the bandwidth protocol has no use for: refused, not ignored
            why = {"--include-unfinished": "bandwidth runs are not kept unfinished",
                   "--repeats": "the bandwidth protocol runs once per axis of its file's `axes`",
                   "--resume": "a bandwidth validation keeps no state to resume: run it again",
                   "--id": "a bandwidth validation keeps no state to resume: run it again"}
            for opt, given in (("--include-unfinished", include_unfinished), ("--repeats", repeats is not None),
                               ("--resume", resume), ("--id", resume_id is not None)):
                if given:
                    raise InputError(f"{opt}: goes with --protocol step, spring or mass ({why[opt]})")
        fric = None
        if friction_table is not None:
            from munin_cli import friction_store

            fric = "" if friction_table.strip().lower() == "none" else friction_store.load(c.friction_dir, friction_table).id
        if protocol == "bandwidth":  # the force estimate's frequency response against the simulator's truth (issue 14)
            from munin_cli.jobs.bandwidth import run_bandwidth

            with executor_for(spec, workers, scheduler) as ex:
                out = run_bandwidth(spec.params, c.data_dir, c.reports_dir, profile=profile, protocol_file=protocol_file, seed=seed,
                                    backend=spec.backend, tag=tag, friction_table=fric, executor=ex if not spec.is_hardware else None)
            if json_out:
                print_json({k: out[k] for k in ("protocol", "report", "report_id", "runs", "results", "friction_table", "wall_s")})
            else:
                for r in out["results"]:
                    print("  " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()))
                print(f"{count(len(out['runs']), 'run')} in {out['wall_s']:.1f} s; report in {out['report']}")
            return

        if resume_id and not resume:
            raise InputError("--id: goes with --resume (the validation to continue)")
        with executor_for(spec, workers, scheduler) as ex:  # (a local pool leaves Ctrl-C to this process: engine.make_executor)
            out = run_validation(
                protocol, spec.params, c.data_dir, c.reports_dir, profile=profile, protocol_file=protocol_file, seed=seed,
                backend=spec.backend, tag=tag, command_line=["munin", *sys.argv[1:]],
                device_spec=spec, yes=yes, repeats=repeats, executor=ex if not spec.is_hardware else None,
                resume=(resume_id or True) if resume else False, include_unfinished=include_unfinished, friction_table=fric,
            )
        if json_out:
            print_json({k: out[k] for k in ("protocol", "validation", "report", "report_id", "runs", "results", "friction_table", "repeats",
                                            "simulated_s", "wall_s", "left_out", "unfinished")})
        else:
            _print_human(out, no_compensation_asked=fric == "" or out.get("no_compensation_asked", False), hardware=spec.is_hardware)
