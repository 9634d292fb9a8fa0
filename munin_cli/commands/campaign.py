"""``munin campaign [FILE]``: identify friction, place the observer, validate step, spring and
mass, and write one campaign report compared with the baseline campaign."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.commands.common import DeviceFileOption, DeviceOption, JsonOption, ctx_obj, print_json, resolve_device, with_options
from munin_cli.jobs.campaign import run_campaign


def register(app: typer.Typer) -> None:
    @app.command("campaign")
    @with_options(profile="--profile", device="--device", max_steps="--max-steps", resume="--resume")
    def campaign_cmd(
        ctx: typer.Context,
        campaign_file: Annotated[Optional[Path], typer.Argument(metavar="FILE", help="Campaign file (default protocols/campaign.toml).")] = None,
        resume: Annotated[bool, typer.Option("--resume", help="Continue the newest unfinished campaign of this file, skipping done steps.")] = False,
        profile: Annotated[Optional[str], typer.Option("--profile", help="Override the file's simulator truth profile.")] = None,
        max_steps: Annotated[Optional[int], typer.Option("--max-steps", help="Stop after this many steps (resume later with --resume).")] = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """The batch a lab reruns after a change: friction, observer, step, spring, mass, and one
        report compared with the previous campaign. On the simulator by default."""
        from munin_cli.protocols.common import default_protocol_file

        c = ctx_obj(ctx)
        spec = resolve_device(device, device_file, c)
        f = campaign_file if campaign_file is not None else default_protocol_file("campaign")
        out = run_campaign(c, spec, f, resume=resume, profile=profile, max_steps=max_steps, show_progress=not json_out,
                           command_line=["munin", *sys.argv[1:]])
        if json_out:
            print_json(out)
            return
        for k, v in out["steps"].items():
            w = v.get("wall_s")
            print(f"{k:10s} {v.get('status'):8s} {'' if w is None else f'{w:7.1f} s'}")
        if out.get("stopped"):
            print(f"campaign {out['campaign_id']}: {out['stopped']}")
            return
        print(f"campaign {out['campaign_id']} in {out['wall_s']:.1f} s; baseline {out['baseline'] or 'none'}; "
              f"changed rows: {out['changed']}; report {out['report']}")
