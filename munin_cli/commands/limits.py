"""``munin explore-limits``: the Z-width map (the stable range of the admittance gains)."""

from __future__ import annotations

import sys
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import DeviceFileOption, DeviceOption, JsonOption, SchedulerOption, WorkersOption, ctx_obj, parse_vector
from munin_cli.commands.common import print_json, resolve_device, with_options
from munin_cli.errors import InputError
from munin_cli.progress import count


def register(app: typer.Typer) -> None:
    @app.command("explore-limits")
    @with_options(md_kg="--md", axis="--axis", profile="--profile", rays="--rays", design="--design", device="--device",
                  workers="--workers", scheduler="--scheduler", name="--design", yes="--yes", steps="--steps", seed="--seed", seeds="--seeds",
                  current_limit_A="--current-limit")
    def explore_cmd(
        ctx: typer.Context,
        md: Annotated[str, typer.Option("--md", help="Desired masses [kg], comma-separated.")] = "0.2,1,6",
        axis: Annotated[str, typer.Option("--axis", help="x or y.")] = "x",
        design: Annotated[Optional[str], typer.Option("--design", help="Observer file name (default: the active one).")] = None,
        profile: Annotated[str, typer.Option("--profile", help="Simulator truth profile.")] = "realistic",
        rays: Annotated[int, typer.Option("--rays", help="Rays from the origin of the (KPd, KDd) plane.")] = 24,
        steps: Annotated[int, typer.Option("--steps", help="Simulated bisection steps per ray.")] = 6,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        seeds: Annotated[int, typer.Option("--seeds", help="Simulate every point with this many seeds (1..50; derived from "
                                           "--seed as repeated validations derive theirs, the first is --seed itself); a point is "
                                           "stable only if every run is. 1: one run per point.")] = 1,
        keep_runs: Annotated[bool, typer.Option("--keep-runs", help="Log every simulated run (default: summaries only).")] = False,
        no_activate: Annotated[bool, typer.Option("--no-activate", help="Write the limits file without making it the active one.")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: enable the motors without asking.")] = False,
        hold_s: Annotated[float, typer.Option("--hold-s", help="Hardware: seconds per point.")] = 3.0,
        current_limit: Annotated[float, typer.Option("--current-limit", help="Hardware: current limit while stepping [A].")] = 1.0,
        workers: WorkersOption = None,
        scheduler: SchedulerOption = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """Map the stable range of the admittance gains (the Z-width): the predicted boundary in
        the (KPd, KDd) plane per Md, bisected along rays by parallel simulation; writes a
        report and a limits file that the gain guard of run-admittance uses."""
        from munin_cli.commands.common import executor_for, warn_simulator_only
        from munin_cli.jobs.limits import check_current_limit, explore_limits

        c = ctx_obj(ctx)
        spec = resolve_device(device, device_file, c)
        mds = [float(v) for v in parse_vector(md, len(md.split(",")), "--md", names="desired masses [kg], comma-separated")]
        import math

        if not (math.isfinite(hold_s) and 0 < hold_s <= 600):
            raise InputError(f"--hold-s: expected seconds per point in (0, 600], got {hold_s!r}")
        check_current_limit(current_limit, spec.params)  # (on the simulator too: a value no stepping could use)
        given = [o for o, v, d in (("--hold-s", hold_s, 3.0), ("--current-limit", current_limit, 1.0), ("--yes", yes, False)) if v != d]
        if given and not spec.is_hardware:  # (they were ignored in silence)
            from munin_cli.errors import warn

            warn(f"{', '.join(given)}: {'go' if len(given) > 1 else 'goes'} with --device udp://HOST:PORT (stepping the map on the "
                 "hardware); ignored on the simulator")
        warn_simulator_only(ctx, spec, {"workers": "--workers", "scheduler": "--scheduler"})
        if seeds != 1 and spec.is_hardware:  # (the stepping runs each point once, on the device)
            from munin_cli.errors import warn

            warn("--seeds: goes with the simulator (every simulated point run with that many seeds); ignored when stepping the "
                 "map on the hardware")
        from munin_cli.progress import Progress

        # the project's progress (a bar on a terminal, plain lines otherwise or with --quiet);
        # on hardware plain lines, which do not fight the operator's prompts
        with Progress("explore-limits", phase="predicting the boundary", mode_="plain" if spec.is_hardware else None) as prog:
            seen = {"total": None}

            def feed(done, total):
                if seen["total"] != total:
                    seen["total"] = total
                    prog.phase("stepping the points" if spec.is_hardware else "simulating", total=total,
                               unit="points" if spec.is_hardware else "runs")
                prog.update(done, fraction=done / total if total else None)

            from munin_cli.jobs.interrupts import Interrupted

            try:
                with executor_for(spec, workers, scheduler) as ex:
                    out = explore_limits(c, spec, md_kg=mds, axis=axis, design=design, profile=profile, rays=rays, steps=steps,
                                         seed=seed, seeds=seeds, executor=ex if not spec.is_hardware else None, keep_runs=keep_runs,
                                         activate=not no_activate, progress=feed,
                                         hardware={"yes": yes, "hold_s": hold_s, "current_limit_A": current_limit,
                                                   "command_line": ["munin", *sys.argv[1:]]})
            except Interrupted:
                raise
            except KeyboardInterrupt:
                if spec.is_hardware:
                    raise
                # (the map is written at the end: its simulated points are summaries in memory until then)
                kept = f"; the runs simulated so far are kept under {c.runs_dir} (--keep-runs)" if keep_runs else ""
                raise Interrupted("explore-limits: stopped before the map was written; no report and no limits file were written "
                                  f"(the active limits are unchanged){kept}: run the command again") from None
        if json_out:
            print_json({k: v for k, v in out.items() if k not in ("points", "boundary", "box")})
            return
        if spec.is_hardware:
            skipped = out.get("not_stepped") or []
            print(f"{count(out['runs'], 'point')} stepped on {device}, {out['unstable']} did not complete"
                  + (f"; not stepped, no simulated stable radius: {', '.join(skipped)}" if skipped else "") + f"; report {out['report']}")
            return
        b = out["boundary"]
        for md_kg in mds:
            sel = b[b.md_kg == md_kg]
            print(f"Md {md_kg:g} kg: simulated stable radius (x the thesis box) per ray: "
                  + ", ".join(f"{p:.0f} deg {r:.2f}" if ok else f"{p:.0f} deg none"  # (no stable run on that ray)
                             for p, r, ok in zip(sel.phi_deg, sel.r_sim_stable, sel.stable_end_simulated)))
        print(f"{count(out['runs'], 'run')} ({count(out['n_points'], 'point')} x {count(out['seeds'], 'seed')}, "
              f"{out['runs_per_s']:.1f} runs/s); {out['disagreements']} of {out['judged']} judged points disagree "
              f"with the prediction; report {out['report']}; limits {out['limits_file']}")
