"""``munin compare-designs``: force estimators and admittance laws side by side (issue 14)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import JsonOption, SchedulerOption, WorkersOption, ctx_obj, existing_file, print_json, resolve_device
from munin_cli.commands.common import with_options


def table_text(t) -> str:
    """The comparison table as the command prints it: a bandwidth of ``inf`` (no -3 dB point
    in the protocol's band) is ``none``, with a line saying so."""
    import math

    cols = [k for k in ("design", "estimator", "law", "max_abs_freq_err_pct", "max_abs_vs_predicted_pct", "min_decay_1_s",
                        "bandwidth_x_hz", "rest_noise_x_N", "step_max_rms_from_ideal", "spring_max_abs_error_pct",
                        "tick_median_us") if k in t]
    text = t[cols].to_string(index=False, float_format=lambda v: "none" if v == math.inf else f"{v:.4g}")
    if "bandwidth_x_hz" in t and (t["bandwidth_x_hz"] == math.inf).any():
        text += "\nbandwidth_x_hz none: the estimate stays above -3 dB over the whole band of the bandwidth protocol"
    return text


def register(app: typer.Typer) -> None:
    @app.command("compare-designs")
    @with_options(profile="--profile", seed="--seed", workers="--workers", scheduler="--scheduler", tag="--tag",
                  friction_table="--friction-table")
    def compare_designs_cmd(
        ctx: typer.Context,
        designs: Annotated[list[str], typer.Argument(help="Observer file names (place-observer --name); thesis-default: the thesis' design.")],
        profile: Annotated[str, typer.Option("--profile", help="Simulator truth profile.")] = "realistic",
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        friction_table: Annotated[Optional[str], typer.Option("--friction-table", help="Friction table id (default: the active one).")] = None,
        mass_file: Annotated[Optional[Path], typer.Option("--mass-file", help="Mass protocol file (default: protocols/mass.toml).")] = None,
        bandwidth_file: Annotated[Optional[Path], typer.Option("--bandwidth-file", help="Bandwidth protocol file.")] = None,
        step_file: Annotated[Optional[Path], typer.Option("--step-file", help="Step protocol file.")] = None,
        spring_file: Annotated[Optional[Path], typer.Option("--spring-file", help="Spring protocol file.")] = None,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Label in the report id.")] = None,
        workers: WorkersOption = None,
        scheduler: SchedulerOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """Run the mass, bandwidth, step and spring protocols on the simulator with each design
        and write one table and one figure (docs/control.md, "Designs beyond the thesis"):
        rendered frequency error per Md, added damping, force-estimate bandwidth, rest noise,
        step cross-coupling and overshoot, spring static error, controller tick cost."""
        from munin_cli.engine import make_executor
        from munin_cli.jobs.bandwidth import compare_designs

        c = ctx_obj(ctx)
        spec = resolve_device("sim", None, c)
        for opt, f in (("--mass-file", mass_file), ("--bandwidth-file", bandwidth_file), ("--step-file", step_file),
                       ("--spring-file", spring_file)):
            existing_file(f, opt, "protocol file (TOML)")

        from munin_cli.progress import Progress

        protocols = ("mass", "bandwidth", "step", "spring")  # the order compare_designs runs them in
        with Progress("compare-designs", phase="starting") as prog:  # (elapsed, ETA; a bar on a terminal)
            def show(i, n, name, protocol):
                j = protocols.index(protocol) if protocol in protocols else 0
                prog.phase(f"design {i + 1}/{n} {name}: {protocol}", fraction=(i * len(protocols) + j) / (n * len(protocols)))

            with make_executor(workers, scheduler) as ex:
                out = compare_designs(spec.params, c.data_dir, c.reports_dir, designs, profile=profile, seed=seed, mass_file=mass_file,
                                      bandwidth_file=bandwidth_file, step_file=step_file, spring_file=spring_file,
                                      friction_table=friction_table, tag=tag, executor=ex, progress=show)
        t = out["table"]
        if json_out:
            print_json({"report": out["report"], "report_id": out["report_id"], "designs": t.to_dict(orient="records"),
                        "mass": out["mass"].to_dict(orient="records")})
            return
        print(table_text(t))
        print(f"report {out['report']}")
