"""``munin identify-friction``, ``munin friction list|compare|activate``.

Identification (thesis ch 4-2-2): with the second links and the end effector removed, a PD
controller per joint tracks constant-velocity segments (fig 4-2); the mean control torque
over each segment (after the first ``discard_s``) is the friction at that velocity. Every
session is logged as a run (``<data-dir>/runs/<run-id>/``); the analysis gives a table under
``<data-dir>/friction/<table-id>/`` and a report under ``<reports-dir>/friction/<table-id>/``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.progress import count
from munin_cli.commands.common import existing_file, DEFAULT_PROFILE, ProfileOption, DeviceFileOption, DeviceOption, JsonOption, ctx_obj, print_json, resolve_device, with_options, RUN_OPTIONS


def _warn_partial(table_id: str, joints, how: str) -> None:
    """A warning when the active table leaves joints without compensation (a table of a subset
    of the joints gives the others zero friction)."""
    missing = [j for j in range(1, 5) if j not in set(int(x) for x in joints)]
    if missing:
        from munin_cli.errors import warn

        warn(f"friction table {table_id} has joint{'s' if len(joints) > 1 else ''} {', '.join(map(str, joints))} only: as the active "
             f"table it gives joint{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} no friction compensation "
             f"(zero friction); {how}")


def register(app: typer.Typer) -> None:
    @app.command("identify-friction")
    @with_options(**RUN_OPTIONS, protocol_file="--protocol")
    def identify_friction_cmd(
        ctx: typer.Context,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        profile: ProfileOption = DEFAULT_PROFILE,
        protocol: Annotated[
            Optional[Path], typer.Option("--protocol", help="Protocol file (default protocols/friction.toml).")
        ] = None,
        tag: Annotated[str, typer.Option("--tag", help="Short tag for the table id and run ids.")] = "",
        no_activate: Annotated[bool, typer.Option("--no-activate", help="Store the table without making it the active one.")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: skip the confirmation that the second links are removed.")] = False,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the runs' start shifts (and of the simulator, plus the session index).")] = 0,
        json_out: JsonOption = False,
    ) -> None:
        """Identify the actuated joints' friction (thesis ch 4-2-2) and store a friction table.

        On the simulator the joints are simulated decoupled (second links removed); on
        hardware (--device udp://HOST:PORT) the operator is asked to remove them first."""
        context = ctx_obj(ctx)
        spec = resolve_device(device, device_file, context)
        from munin_cli.jobs.friction import default_protocol_path, identify_friction  # here: pandas only when a command runs

        path = existing_file(protocol, "--protocol", "friction protocol file (TOML)") or default_protocol_path()

        def ask(text: str) -> bool:
            if yes:
                return True
            if not sys.stdin.isatty():  # as every hardware confirmation: exit 2, not a prompt that reads an empty stdin
                from munin_cli.errors import InputError

                raise InputError("yes: friction identification on hardware asks the operator to confirm that the second links "
                                 "are removed, and there is no terminal to confirm on; give --yes to proceed without the question")
            return typer.confirm(text, default=False, err=True)

        out = identify_friction(
            context,
            spec,
            path,
            profile=profile,
            tag=tag,
            activate=not no_activate,
            seed=seed,
            confirm=ask,
            progress=True,
            command_line=["munin", *sys.argv[1:]],
        )
        if out["active"]:
            _warn_partial(out["table_id"], out["joints"], "identify all four joints for a table to use, or store a "
                          "subset with --no-activate")
        if json_out:
            print_json(out)
            return
        typer.echo(f"friction table {out['table_id']}{' (active)' if out['active'] else ''}: {out['table']}")
        for j, v in out["dropped_rad_s"].items():
            spread = out["max_spread_Nm"].get(f"joint{j}", math.nan)
            typer.echo(
                f"  joint {j}: dropped {', '.join(f'{x:+g}' for x in v) or 'none'} rad/s; "
                f"max spread {spread * 1e3:.3f} mN m"
            )
        typer.echo(f"report: {out['report']}")
        typer.echo(f"{count(len(out['runs']), 'run')}, {out['simulated_s']:.1f} s of motion in {out['wall_s']:.1f} s")

    fr = typer.Typer(help="Friction tables: list, compare, report, activate.", no_args_is_help=True)
    app.add_typer(fr, name="friction")

    @fr.command("list")
    def list_cmd(ctx: typer.Context, json_out: JsonOption = False) -> None:
        """List the friction tables under <data-dir>/friction (* = active)."""
        from munin_cli import friction_store

        context = ctx_obj(ctx)
        rows = friction_store.list_tables(context.friction_dir)
        if json_out:
            print_json({"tables": rows})
            return
        if not rows:
            typer.echo(f"no friction tables in {context.friction_dir}")
            return
        cells = [(f"{'*' if r['active'] else ' '} {r['id']}", str(r["created_utc"]), f"device {r['device']}",
                  f"profile {r['profile']}" if r["profile"] else "", f"joints {','.join(map(str, r['joints']))}", f"runs {r['n_runs']}")
                 for r in rows]
        widths = [max(len(c[i]) for c in cells) for i in range(len(cells[0]))]  # aligned columns
        for c in cells:
            typer.echo("  ".join(v.ljust(w) for v, w in zip(c, widths)).rstrip())

    @fr.command("compare")
    @with_options(floor_Nm="--floor")
    def compare_cmd(
        ctx: typer.Context,
        a: Annotated[str, typer.Argument(help="Table A (id, unique id prefix or folder).")],
        b: Annotated[str, typer.Argument(help="Table B (id, unique id prefix or folder).")],
        floor: Annotated[float, typer.Option("--floor", help="Practically relevant difference [N m]: a change must be larger.")] = 0.002,
        json_out: JsonOption = False,
    ) -> None:
        """Per joint: did the friction change from A to B? Per velocity, Welch's t-test on the runs'
        window means, Holm-corrected over all compared velocities, and a difference above --floor."""
        context = ctx_obj(ctx)
        from munin_cli.jobs.friction import compare_tables
        from munin_cli.progress import Progress

        with Progress("friction compare", phase="comparing the tables and writing the report"):
            out = compare_tables(context, a, b, floor_Nm=floor)
        if json_out:
            slim = dict(out)
            slim["joints"] = [
                {kk: c[kk] for kk in ("joint", "compared", "changed", "max_difference_Nm", "max_difference_at_rad_s",
                                      "magnitude_change_at_max_Nm", "ci95_at_max_Nm", "p_holm_at_max", "min_p_holm", "n_flagged",
                                      "n_velocities", "n_tested")}
                for c in out["joints"]
            ]
            print_json(slim)
            return
        typer.echo(f"A {out['a']}  vs  B {out['b']}")
        typer.echo(f"test: {out['test']}")
        typer.echo("(B - A of the signed torques: at a negative velocity B - A < 0 means more friction in B)")
        for c in out["joints"]:
            if not c["compared"]:
                typer.echo(f"  joint {c['joint']}: not compared (no velocity kept in both tables)")
                continue
            lo, hi = c["ci95_at_max_Nm"]
            mag = c["magnitude_change_at_max_Nm"]
            typer.echo(
                f"  joint {c['joint']}: {'CHANGED' if c['changed'] else 'unchanged'}  largest B-A "
                f"{c['max_difference_Nm'] * 1e3:+.3f} mN m at {c['max_difference_at_rad_s']:+g} rad/s"
                + (f", friction {abs(mag) * 1e3:.3f} mN m {'higher' if mag > 0 else 'lower'} in B" if c["changed"] and mag != 0 else "")
                + f" (95 % CI [{lo * 1e3:+.3f}, {hi * 1e3:+.3f}] mN m, Holm p {c['p_holm_at_max']:.2g}); "
                f"{c['n_flagged']}/{c['n_velocities']} velocities flagged"
            )
        typer.echo(f"report: {out['report']}")

    @fr.command("report")
    def report_cmd(
        ctx: typer.Context,
        table: Annotated[str, typer.Argument(help="Table id, unique id prefix or folder.")],
    ) -> None:
        """Write the report of a stored friction table again (figures per joint, table.csv,
        friction.md under <reports-dir>/friction/<table-id>/), e.g. after identify-friction
        was interrupted while writing it."""
        from munin_cli import friction_store
        from munin_cli.report.friction import write_table_report

        context = ctx_obj(ctx)
        st = friction_store.load(context.friction_dir, table)
        rep = write_table_report(st, context.reports_dir)
        typer.echo(f"friction table {st.id}: report {rep['markdown']}")

    @fr.command("activate")
    def activate_cmd(
        ctx: typer.Context,
        table: Annotated[str, typer.Argument(help="Table id, unique id prefix or folder.")],
    ) -> None:
        """Make a friction table the active one (the one controllers use by default)."""
        from munin_cli import friction_store

        context = ctx_obj(ctx)
        st = friction_store.activate(context.friction_dir, table)
        _warn_partial(st.id, st.joints, "activate a table of all four joints for full compensation")
        typer.echo(f"active friction table: {st.id}")
