"""``munin run-admittance``: an admittance session (eq 5-4 with the observer of ch 5-1).

Simulator scenarios (start pose, default gains, environment) are read by
:mod:`munin_cli.protocols.scenario`; the run is a :class:`munin_cli.plan.RunPlan` executed by
:func:`munin_cli.engine.execute`.
"""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import check_tag, DEFAULT_PROFILE, ProfileOption, DeviceFileOption, DeviceOption, JsonOption, ctx_obj, parse_vector, print_json, resolve_device, with_options, RUN_OPTIONS
from munin_cli.errors import SafetyStop
from munin_cli.jobs.interrupts import Interrupted
from munin_cli.jobs.admittance import run_admittance


def register(app: typer.Typer) -> None:
    @app.command("run-admittance")
    @with_options(**RUN_OPTIONS, md="--md", kd="--kd", kp="--kp", p_ref="--ref", scenario="--scenario", coriolis="--coriolis", force="--force")
    def run_admittance_cmd(
        ctx: typer.Context,
        md: Annotated[Optional[str], typer.Option("--md", help="Desired mass T,X,Y (kg m^2, kg, kg).")] = None,
        kd: Annotated[Optional[str], typer.Option("--kd", help="Desired damping T,X,Y (N m s/rad, N s/m, N s/m).")] = None,
        kp: Annotated[Optional[str], typer.Option("--kp", help="Desired stiffness T,X,Y (N m/rad, N/m, N/m).")] = None,
        ref: Annotated[Optional[str], typer.Option("--ref", help="Reference pose T,X,Y (rad, m, m); default 0,0,0.")] = None,
        duration: Annotated[Optional[float], typer.Option("--duration", help="Run length (s); default: the scenario's.")] = None,
        scenario: Annotated[Optional[str], typer.Option("--scenario", help="Simulator scenario (protocols/scenarios/NAME.toml) or file.")] = None,
        profile: ProfileOption = DEFAULT_PROFILE,
        force: Annotated[bool, typer.Option("--force", help="Run on hardware even with gains outside the stable range.")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: enable the motors without asking.")] = False,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        no_force_estimate: Annotated[bool, typer.Option("--no-force-estimate", help="Force estimate off (computed-torque position control, ch 6-1).")] = False,
        no_mass_compensation: Annotated[bool, typer.Option("--no-mass-compensation", help="Bypass M(p) Md^-1 (fig 6-1 ablation).")] = False,
        no_friction_compensation: Annotated[bool, typer.Option("--no-friction-compensation", help="No friction compensation.")] = False,
        coriolis: Annotated[str, typer.Option("--coriolis", help="Coriolis term: complete, thesis (discrete dM/dt pdot), none.")] = "complete",
        observer: Annotated[Optional[str], typer.Option("--observer", help="Observer file name (default: the active one).")] = None,
        friction_table: Annotated[Optional[str], typer.Option("--friction-table", help="Friction table id (default: the active one).")] = None,
        no_report: Annotated[bool, typer.Option("--no-report", help="Do not write the report.")] = False,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Short tag at the end of the run id.")] = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """Render a desired mass, damping and stiffness at the handle (eq 5-4), with the
        external wrench estimated by the observer; log the run and write a short report."""
        c = ctx_obj(ctx)
        spec = resolve_device(device, device_file, c)
        check_tag(tag)
        out = run_admittance(
            spec,
            c,
            md=None if md is None else tuple(parse_vector(md, 3, "--md", names="T,X,Y (kg m^2, kg, kg)")),
            kd=None if kd is None else tuple(parse_vector(kd, 3, "--kd", names="T,X,Y")),
            kp=None if kp is None else tuple(parse_vector(kp, 3, "--kp", names="T,X,Y")),
            p_ref=None if ref is None else tuple(parse_vector(ref, 3, "--ref", names="T,X,Y (rad, m, m)")),
            duration_s=duration,
            scenario=scenario,
            profile=profile,
            force=force,
            yes=yes,
            seed=seed,
            force_estimate=not no_force_estimate,
            mass_compensation=not no_mass_compensation,
            friction_compensation=not no_friction_compensation,
            coriolis=coriolis,
            observer_name=observer,
            friction_ref=friction_table,
            report=not no_report,
            tag=tag,
            command_line=["munin", *sys.argv[1:]],
            progress=True,
        )
        if not json_out:
            s = out["summary"]
            # the run's length from its samples: on hardware t_end_s is the device's clock since power-on
            run_s = out["n_samples"] * float(spec.params.sample_time)
            typer.echo(
                f"run {out['run_id']}: {out['end_reason']}, {out['n_samples']} samples "
                f"({run_s:.3f} s {'on the device' if spec.is_hardware else 'simulated'} in {out['wall_s']:.2f} s), "
                f"saturated {100 * out['saturated_fraction']:.1f} % of ticks"
            )
            for line in s.get("lines", []):
                typer.echo("  " + line)
            typer.echo(f"log: {out['run_dir']}")
            if "report" in out:
                typer.echo(f"report: {out['report']}")
        else:
            print_json(out)
        if out["exit_code"] == 130:
            raise Interrupted(f"run-admittance: stopped after {out['n_samples'] * float(spec.params.sample_time):.3f} s; the "
                              f"{out['n_samples']} samples so far are saved in "
                              f"{out['run_dir']} (end reason interrupted){'; report ' + out['report'] if 'report' in out else ''}")
        if out["exit_code"] != 0:
            from munin_cli.engine import stopped_text

            raise SafetyStop(stopped_text(out["end_reason"], out["detail"], out["run_dir"]))
