"""``munin simulate``: an open-loop run of the simulated Munin (constant currents)."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import check_tag, DEFAULT_PROFILE, ProfileOption, JsonOption, ctx_obj, parse_vector, print_json, resolve_device, with_options, RUN_OPTIONS
from munin_cli.engine import execute
from munin_cli.errors import InputError, SafetyStop
from munin_cli.jobs.interrupts import Interrupted
from munin_cli.limits import check_in_workspace, check_seed
from munin_cli.plan import ConstantPlan, DevicePlan, RunPlan, device_plan_fields
from munin_cli.sim.profiles import check_profile


def simulate_plan(params, *, profile: str, pose, pdot, currents, duration_s: float, seed: int = 0, tag: str | None = None) -> RunPlan:
    """The plan of an open-loop run with constant currents (checked against the device)."""
    check_profile(params, profile, "--profile")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"--duration: expected a duration > 0 in s, got {duration_s!r}")
    if duration_s < params.sample_time:
        raise InputError(f"--duration: expected at least one sample time ({params.sample_time} s), got {duration_s!r}")
    check_in_workspace(params, pose, "--pose")
    check_seed(seed, "--seed")
    return RunPlan(
        protocol="simulate",
        name="simulate",
        tag=tag or "",
        device=DevicePlan(**device_plan_fields(params), profile=profile, seed=int(seed), start_pose=_vec(pose), start_pdot=_vec(pdot)),
        controller=ConstantPlan(currents_A=_vec(currents)),
        duration_s=float(duration_s),
    )


def _vec(v) -> tuple:
    return tuple(float(x) for x in v)


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    @with_options(**RUN_OPTIONS, pose="--pose", currents="--currents")
    def simulate(
        ctx: typer.Context,
        pose: Annotated[str, typer.Option("--pose", help="Start pose T,X,Y (rad, m, m).")],
        currents: Annotated[str, typer.Option("--currents", help="Constant motor currents I1,I2,I3,I4 (A).")],
        duration: Annotated[float, typer.Option("--duration", help="Run length (s).")],
        profile: ProfileOption = DEFAULT_PROFILE,
        pdot: Annotated[str, typer.Option("--pdot", help="Start velocity A,B,C (rad/s, m/s, m/s).")] = "0,0,0",
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        device: Annotated[str, typer.Option("--device", help=(
            "Which simulated device: 'sim' (the Munin of the default device file) or a device file PATH; "
            "simulate never runs the hardware (a udp:// address is refused)."))] = "sim",
        device_file: Annotated[Optional[Path], typer.Option("--device-file", help=(
            "Device file of the simulated device (the same as --device PATH).") )] = None,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Short tag at the end of the run id.")] = None,
        json_out: JsonOption = False,
    ) -> None:
        """Open-loop run of the simulated Munin with constant currents, logged like every run
        (data/runs/<run-id>/). Exit 1 if the safety supervisor stops it."""
        context = ctx_obj(ctx)
        spec = resolve_device(device, device_file, context)
        check_tag(tag)
        if spec.is_hardware:
            raise InputError(f"--device: simulate runs the simulator only ('sim' or a device file), got {device!r}")
        p = parse_vector(pose, 3, "--pose", names="T,X,Y (rad, m, m)")
        pd_ = parse_vector(pdot, 3, "--pdot", names="A,B,C (rad/s, m/s, m/s)")
        i = parse_vector(currents, 4, "--currents", names="I1,I2,I3,I4 (A)")
        plan = simulate_plan(spec.params, profile=profile, pose=p, pdot=pd_, currents=i, duration_s=duration, seed=seed, tag=tag)
        from munin_cli.progress import Progress

        prog = Progress("simulate", total=duration, unit="s simulated", phase="running")
        try:
            res = execute(plan, context.data_dir, command_line=["munin", *sys.argv[1:]],
                          progress=lambda _i, k, n, _c: prog.update(duration * k / max(n, 1)))
        finally:
            prog.close()
        out = {**res.summary(), "profile": profile}
        if json_out:
            print_json(out)
        else:
            typer.echo(
                f"run {out['run_id']}: {out['end_reason']}, {out['n_samples']} samples "
                f"({out['t_end_s']:.3f} s simulated in {out['wall_s']:.2f} s), log in {out['run_dir']}"
            )
        if out["exit_code"] == 130:
            raise Interrupted(f"simulate: stopped at {out['t_end_s']:.3f} of {duration:g} s; the {out['n_samples']} samples so far are "
                              f"saved in {out['run_dir']} (end reason interrupted)")
        if out["exit_code"] != 0:
            from munin_cli.engine import stopped_text

            raise SafetyStop(stopped_text(out["end_reason"], out["detail"], out["run_dir"]))
