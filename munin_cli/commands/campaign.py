"""``munin campaign [FILE]``: identify friction, place the observer, validate step, spring and
mass, and write one campaign report compared with the baseline campaign; ``munin campaign
list|show ID|discard ID``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperGroup

from munin_cli.commands.common import (
    DeviceFileOption,
    DeviceOption,
    JsonOption,
    SchedulerOption,
    WorkersOption,
    ctx_obj,
    print_json,
    resolve_device,
    warn_simulator_only,
    with_options,
)
from munin_cli.jobs.campaign import run_campaign

SUBCOMMANDS = ("list", "show", "discard")


class _CampaignGroup(TyperGroup):
    """``munin campaign [FILE] [options]`` runs a campaign; ``list``, ``show``, ``discard`` are
    subcommands. Anything that is not a subcommand goes to the hidden ``run`` command."""

    def parse_args(self, ctx, args):
        if not args or args[0] not in self.commands or args[0] == "run":
            if not (args and args[0] in ("--help", "-h")):
                args = ["run", *[a for a in args if a != "run" or args.index(a) != 0]]
        return super().parse_args(ctx, args)


def _fmt_state(st: dict) -> str:
    from munin_cli.protocols import campaign as pc

    steps = " ".join(f"{k}:{v.get('status', '?')}" for k, v in st.get("steps", {}).items())
    where = "hardware" if st.get("backend", "sim") != "sim" else f"profile {st.get('profile', '?')}"  # (no profile on the device)
    return (f"{st.get('campaign_id', '?')}  {'complete' if pc.is_complete(st) else 'unfinished'}  {where}  "
            f"repeats {st.get('repeats', 1)}  started {st.get('started_utc', '')}  {steps}")


def register(app: typer.Typer) -> None:
    camp = typer.Typer(cls=_CampaignGroup, help=(
        "The batch a lab reruns after a change (friction, observer, step, spring, mass) and one report compared with the "
        "previous campaign: `munin campaign [FILE] [OPTIONS]` runs one (options: `munin campaign run --help`); "
        "`munin campaign list|show ID|discard ID`."), no_args_is_help=False)
    app.add_typer(camp, name="campaign")

    @camp.command("run")
    @with_options(profile="--profile", device="--device", max_steps="--max-steps", resume="--resume", repeats="--repeats",
                  workers="--workers", scheduler="--scheduler", protocol_file="FILE", resume_id="--id", yes="--yes")
    def campaign_cmd(
        ctx: typer.Context,
        campaign_file: Annotated[Optional[Path], typer.Argument(metavar="FILE", help="Campaign file (default protocols/campaign.toml).")] = None,
        resume: Annotated[bool, typer.Option("--resume", help="Continue the newest unfinished campaign (of FILE if given), skipping done steps.")] = False,
        resume_id: Annotated[Optional[str], typer.Option("--id", help="With --resume: the campaign to continue (id or unique prefix).")] = None,
        profile: Annotated[Optional[str], typer.Option("--profile", help="Override the file's simulator truth profile.")] = None,
        repeats: Annotated[Optional[int], typer.Option("--repeats", help="Runs per validation condition (default: the file's, 5).")] = None,
        max_steps: Annotated[Optional[int], typer.Option("--max-steps", help="Stop after this many steps (resume later with --resume).")] = None,
        workers: WorkersOption = None,
        scheduler: SchedulerOption = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: do not ask (links off for friction, on for the validations, motors on); refused for a campaign that identifies friction and then validates (the links must go back on in between).")] = False,
        json_out: JsonOption = False,
    ) -> None:
        """Run (or --resume) a campaign and write its report against the baseline campaign (the default:
        `munin campaign [FILE]` is `munin campaign run [FILE]`). On hardware the operator is asked
        to take the second links off for the friction step and to put them back on before the
        validations, and before the motors are enabled (--yes: no questions; refused for a campaign
        whose friction step is followed by a validation)."""
        from munin_cli.commands.common import executor_for
        from munin_cli.errors import InputError

        if resume_id is not None and not resume:  # else a whole new campaign ran, the id unused
            raise InputError("--id: goes with --resume (the campaign to continue)")
        c = ctx_obj(ctx)
        spec = resolve_device(device, device_file, c)
        warn_simulator_only(ctx, spec, {"profile": "--profile", "workers": "--workers", "scheduler": "--scheduler"})

        def ask(text: str) -> bool:  # the operator's questions of a hardware campaign
            if yes:
                return True
            return typer.confirm(text, default=False, err=True)

        if spec.is_hardware and not yes and not sys.stdin.isatty():  # before anything: a campaign of questions, none to ask
            raise InputError("--yes: a campaign on hardware asks the operator (links off, links on, motors on) and there is no "
                             "terminal to ask on; set it to proceed without the questions")
        with executor_for(spec, workers, scheduler) as ex:  # (a local pool leaves Ctrl-C to this process: engine.make_executor)
            out = run_campaign(c, spec, campaign_file, resume=(resume_id or True) if resume else False, profile=profile, repeats=repeats,
                               max_steps=max_steps, show_progress=True, command_line=["munin", *sys.argv[1:]],
                               executor=ex if not spec.is_hardware else None, yes=yes, confirm=ask,
                               links_answered=yes)
        if json_out:
            print_json(out)
            return
        for k, v in out["steps"].items():
            w = v.get("wall_s")
            print(f"{k:10s} {v.get('status'):8s} {'' if w is None else f'{w:7.1f} s'}")
        if out.get("stopped"):
            print(f"campaign {out['campaign_id']}: {out['stopped']}")
            return
        def said(k, n):
            untested = out.get("untested", {}).get(k, 0)
            return f"{k}: {n} of {out.get('compared', {}).get(k, '?')} rows changed" + (f" ({untested} not tested)" if untested else "")

        if out.get("baseline"):
            changed = ", ".join(said(k, n) for k, n in out["changed"].items()) or "nothing compared"
        else:  # no baseline: no row was compared ("0 of 6 rows changed (6 not tested)" read as a verdict)
            changed = "nothing compared (no baseline campaign)"
        reps = out["repeats"]
        print(f"campaign {out['campaign_id']} in {out['wall_s']:.1f} s ({reps} repeat{'' if reps == 1 else 's'}); baseline {out['baseline'] or 'none'}; "
              f"{changed}; report {out['report']}")

    @camp.command("list")
    def list_cmd(ctx: typer.Context, json_out: JsonOption = False) -> None:
        """The campaigns under <data-dir>/campaigns, oldest first."""
        from munin_cli.protocols import campaign as pc

        rows = pc.list_campaigns(ctx_obj(ctx).data_dir, warn_unreadable=True)
        if json_out:
            print_json({"campaigns": [{"campaign_id": r.get("campaign_id"), "complete": pc.is_complete(r), "profile": r.get("profile"),
                                       "repeats": r.get("repeats", 1), "started_utc": r.get("started_utc", ""),
                                       "finished_utc": r.get("finished_utc", ""), "report": r.get("report", "")} for r in rows]})
            return
        if not rows:
            print(f"no campaigns in {pc.campaigns_dir(ctx_obj(ctx).data_dir)}")
        for r in rows:
            print(_fmt_state(r))

    @camp.command("show")
    def show_cmd(ctx: typer.Context, campaign: Annotated[str, typer.Argument(metavar="ID", help="Campaign id or unique prefix.")],
                 json_out: JsonOption = False) -> None:
        """One campaign's state: steps, their outputs (tables, observers, reports), the pinned stores."""
        from munin_cli.errors import InputError
        from munin_cli.jobs.campaign import store_ids
        from munin_cli.protocols import campaign as pc

        found = pc.find_campaign(ctx_obj(ctx).data_dir, campaign)
        if found is None:
            raise InputError(f"ID: no campaign {campaign!r} under {pc.campaigns_dir(ctx_obj(ctx).data_dir)}")
        cdir, st = found
        if json_out:
            print_json({"campaign_dir": str(cdir), **{k: v for k, v in st.items() if k != "file_contents"}, "stores": store_ids(st)})
            return
        print(_fmt_state(st))
        from munin_cli.jobs.campaign import backend_text

        # where it ran: a resume is refused on the other device
        seed = f"; seed {st.get('seed')}" if st.get("backend", "sim") == "sim" else ""  # (no seed on the device)
        print(f"  folder {cdir}; file {st.get('file')}; ran on {backend_text(st.get('backend', 'sim'))}{seed}; "
              f"baseline setting {st.get('baseline')}")
        ids = store_ids(st)
        print(f"  stores: observer {ids['observer'] or 'thesis defaults'}, friction table {ids['friction_table'] or 'none'}")
        for k, v in st.get("steps", {}).items():
            o = v.get("outputs", {})
            what = o.get("report") or o.get("table_id") or o.get("observer") or v.get("error", "")
            w = v.get("wall_s")
            took = f"{w:7.1f} s" if isinstance(w, (int, float)) else f"{'-':>7s}  "  # (a step not run: no time)
            print(f"  {k:10s} {v.get('status', '?'):11s} {took}  {what}")
        if st.get("report"):
            print(f"  report {st['report']}")

    @camp.command("discard")
    def discard_cmd(ctx: typer.Context, campaign: Annotated[str, typer.Argument(metavar="ID", help="Campaign id or unique prefix.")],
                    json_out: JsonOption = False) -> None:
        """Delete a campaign's state folder (its runs, friction table, observer and reports stay). Where the
        friction table or observer it made active is still the active one, the one active before it is made
        active again (none if there was none or it is gone); one line per store says what is active now."""
        from munin_cli.jobs.campaign import discard_campaign

        out = discard_campaign(ctx_obj(ctx), campaign)
        if json_out:
            print_json(out)
            return
        print(f"campaign {out['campaign_id']} discarded")
        for v in out["stores"].values():
            print(v["line"])
