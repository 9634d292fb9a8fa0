"""``munin emulate-device`` (the simulated Munin behind the UDP protocol) and ``munin home``
(encoder initialisation at the limit switches)."""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated, Optional

import typer

from munin_cli.jobs.hardware import home_device, hold_session

from munin_cli.commands.common import DEFAULT_PROFILE, ProfileOption, RUN_OPTIONS, DeviceFileOption, JsonOption, ctx_obj, print_json, resolve_device, with_options
from munin_cli.errors import InputError
from munin_cli.limits import check_seed

from munin_cli.sim.profiles import check_profile  # noqa: E402


def _emulator_key(key_file, context, params) -> bytes | None:
    """The emulated device's key (wire protocol version 2): ``--key-file``, else
    ``<data-dir>/keys/<device>.key`` if it exists; None (version 1, warned) otherwise."""
    from munin_cli.device import wire

    path = key_file if key_file is not None else wire.key_path(context.data_dir, params.name)
    if key_file is None and not path.exists():
        _say(f"emulate-device: wire protocol version 1 (no key file {path}): datagrams are not authenticated")
        return None
    try:
        return wire.load_key(path)
    except InputError as exc:
        if key_file is None:
            raise
        raise InputError(f"--key-file: {exc}") from None  # (the file the user named, by its option)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _result(line: str, json_out: bool) -> None:
    """A line of a command's human summary: on stdout (results go there); with --json, where
    stdout holds the one JSON object only, on stderr beside the progress."""
    print(line, file=sys.stderr if json_out else sys.stdout, flush=True)


def emulate(
    params,
    *,
    bind: str,
    profile: str,
    faults,
    seed: int,
    duration_s: float | None,
    allow_remote: bool,
    watchdog_s: float,
    pose=(0.0, 0.0, 0.0),
    realtime: bool = True,
    decoupled: bool = False,
    wait_for_host: bool = False,
    announce: bool = True,
    key: bytes | None = None,
) -> dict:
    """Run the emulator in the foreground until SIGINT/SIGTERM or ``duration_s``; returns its
    report. The first stdout line is a JSON object with the address, boot id and the offsets
    a correct homing finds (for scripts and tests), unless ``announce`` is False (``--json``:
    then those fields are the report's ``started``, stdout has that one object only)."""
    from munin_cli.device.emulator import DeviceEmulator, parse_bind

    check_profile(params, profile, "--profile")
    check_seed(seed, "--seed")
    if duration_s is not None and not duration_s > 0:
        raise InputError(f"--duration: expected a duration > 0 in s, got {duration_s!r}")
    host, port = parse_bind(bind)
    from munin_cli.device.emulator import is_loopback

    if not allow_remote and not is_loopback(host):
        raise InputError(f"--bind: {host} is not a loopback address; the emulator binds to loopback unless --allow-remote is given")
    emu = DeviceEmulator(
        params,
        profile=profile,
        bind=(host, port),
        seed=seed,
        faults=faults,
        allow_remote=allow_remote,
        duration_s=duration_s,
        watchdog_s=watchdog_s,
        p0=pose,
        spin_s=2e-4,
        realtime=realtime,
        key=key,
        trace_ticks=16,
        decoupled=decoupled,
        wait_for_host=wait_for_host,
    )
    started = {
        "address": f"{emu.address[0]}:{emu.address[1]}",
        "url": emu.url,
        "boot_id": emu.boot_id,
        "expected_offsets_rad": [float(v) for v in emu.expected_offsets_rad],
        "profile": profile,
        "seed": seed,
    }
    if announce:
        sys.stdout.write(json.dumps(started) + "\n")
        sys.stdout.flush()

    def _term(signum, frame):
        emu._stop.set()

    # the cause of a latched simulation fault, which the host reads only as 'device fault latched'
    emu.on_fault = lambda text: _say(f"emulate-device: device fault latched: {text}; it stays latched (the simulated mechanism "
                                     "is broken): restart the emulator")
    main_thread = threading.current_thread() is threading.main_thread()
    old_term = signal.signal(signal.SIGTERM, _term) if main_thread else None
    old_usr = {}
    if main_thread and hasattr(signal, "SIGUSR1"):  # the operator's act on the links (docs/hardware.md)
        emu.on_link_change = lambda text: _say(f"emulate-device: {text}")
        old_usr = {signal.SIGUSR1: signal.signal(signal.SIGUSR1, lambda *_: emu.signal_links(True)),
                   signal.SIGUSR2: signal.signal(signal.SIGUSR2, lambda *_: emu.signal_links(False))}
    _say(f"emulate-device: serving the simulated {params.name} ({profile}{', second links and handle removed' if decoupled else ''}) "
         f"on {emu.url}; Ctrl-C to stop" + ("; SIGUSR1 puts the links on, SIGUSR2 takes them off (motors disabled)"
                                            if hasattr(signal, "SIGUSR1") else ""))
    if watchdog_s < 0.02:
        from munin_cli.device.realtime import system_facts

        if not system_facts().get("rt_kernel"):
            _say(
                f"emulate-device: watchdog {watchdog_s * 1e3:g} ms, as on the Munin; this kernel is not PREEMPT_RT, so a host or "
                "emulator stall of a few ms trips it (the run stops safely, motors off): for long runs such as `munin home` "
                "give --watchdog-ms 50 or more"
            )
    try:
        emu.run()
    except KeyboardInterrupt:
        emu.stopped_reason = "interrupted"
    finally:
        emu._shutdown()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        for sig, old in old_usr.items():
            signal.signal(sig, old)
    rep = emu.report()
    rep["stopped"] = emu.stopped_reason or "signal"
    rep["realtime"] = emu.realtime_report.as_dict() if emu.realtime_report is not None else {}
    rep["started"] = started
    return rep


def register(app: typer.Typer) -> None:
    @app.command("emulate-device")
    @with_options(
        bind="--bind", loss="--loss", duplicate="--duplicate", delay_ms="--delay-ms", watchdog_ms="--watchdog-ms",
        disconnect_after_s="--disconnect-after", glitch_at_s="--glitch-at", estop_at_s="--estop-at", seed="--seed",
    )
    def emulate_device(
        ctx: typer.Context,
        bind: Annotated[str, typer.Option("--bind", help="HOST:PORT to serve on (port 0: any free port).")] = "127.0.0.1:47000",
        profile: ProfileOption = DEFAULT_PROFILE,
        loss: Annotated[float, typer.Option("--loss", help="Probability that a datagram (either way) is lost.")] = 0.0,
        delay_ms: Annotated[float, typer.Option("--delay-ms", help="Added delay of every state datagram (ms).")] = 0.0,
        duplicate: Annotated[float, typer.Option("--duplicate", help="Probability that a state datagram is sent twice.")] = 0.0,
        disconnect_after: Annotated[Optional[float], typer.Option("--disconnect-after", help="Link goes down after S s.")] = None,
        glitch_at: Annotated[Optional[float], typer.Option("--glitch-at", help="Encoder 1 glitches at S s.")] = None,
        estop_at: Annotated[Optional[float], typer.Option("--estop-at", help="E-stop pressed at S s.")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed: encoder origin, boot id, injected faults.")] = 0,
        duration: Annotated[Optional[float], typer.Option("--duration", help="Stop after S s (default: run until Ctrl-C).")] = None,
        watchdog_ms: Annotated[float, typer.Option("--watchdog-ms", help="Command watchdog timeout (ms).")] = 5.0,
        allow_remote: Annotated[bool, typer.Option("--allow-remote", help="Allow a non-loopback --bind address.")] = False,
        decoupled: Annotated[
            bool, typer.Option("--decoupled", help="Second links and handle removed (for identify-friction); SIGUSR1 to the running emulator puts them back on (the handle at the centre), SIGUSR2 takes them off.")
        ] = False,
        wait_for_host: Annotated[
            bool,
            typer.Option(
                "--wait-for-host",
                help="While enabled, hold a tick back (up to 1 s) until the host's command arrived: for tests on a loaded machine; a real device runs on.",
            ),
        ] = False,
        device_file: DeviceFileOption = None,
        key_file: Annotated[
            Optional[Path], typer.Option("--key-file", help="The device's key file: speak wire protocol version 2 (authenticated datagrams; default <data-dir>/keys/<device>.key if it exists, else version 1).")
        ] = None,
        json_out: JsonOption = False,
    ) -> None:
        """Serve the simulated Munin behind the UDP wire protocol in real time (1 kHz), with
        fault injection. Binds to loopback unless --allow-remote. Prints one JSON line with
        the address first (with --json: the address on stderr, and one JSON object with the
        report and the address, `started`, at the end); ends on Ctrl-C, SIGTERM or --duration."""
        from munin_cli.device.emulator import Faults

        context = ctx_obj(ctx)
        params = resolve_device("sim", device_file, context).params
        faults = Faults(
            loss=loss,
            delay_s=delay_ms * 1e-3,
            duplicate=duplicate,
            disconnect_after_s=disconnect_after,
            glitch_at_s=glitch_at,
            estop_at_s=estop_at,
        )
        rep = emulate(
            params,
            bind=bind,
            profile=profile,
            faults=faults,
            seed=seed,
            duration_s=duration,
            allow_remote=allow_remote,
            watchdog_s=watchdog_ms * 1e-3,
            decoupled=decoupled,
            wait_for_host=wait_for_host,
            announce=not json_out,
            key=_emulator_key(key_file, context, params),
        )
        t = rep["timing"]
        motors = ("with the motors enabled (a host was commanding them, last currents "
                  f"[{', '.join(f'{v:+.3f}' for v in rep['applied_A_at_stop'])}] A; now disabled, zero current)"
                  if rep["enabled_at_stop"] else "with the motors disabled")
        _say(
            f"emulate-device: stopped ({rep['stopped']}) after {rep['ticks']} ticks {motors}; period jitter p50/p99/max "
            f"{t['jitter_p50_s'] * 1e6:.0f}/{t['jitter_p99_s'] * 1e6:.0f}/{t['jitter_max_s'] * 1e6:.0f} us; "
            f"{rep['counters']['dropped']} datagrams dropped, {rep['watchdog_trips']} watchdog trips "
            f"(watchdog {rep['watchdog_s'] * 1e3:g} ms; longest gap between commands {rep['max_command_gap_s'] * 1e3:.1f} ms)"
        )
        if rep["watchdog_trips"]:
            when = ", ".join(f"{e['t_s']:.3f} s" for e in rep["watchdog_events"][:5])
            _say(
                f"emulate-device: the watchdog tripped at device time {when}: no valid command for more than "
                f"{rep['watchdog_s'] * 1e3:g} ms; check the host's real-time setup (`munin hold`), or give a longer --watchdog-ms"
            )
        if json_out:
            print_json(rep)
        if rep["stopped"] == "interrupted":
            raise typer.Exit(130)  # Ctrl-C, as every command (SIGTERM and --duration end with 0)

    @app.command("hold")
    @with_options(**RUN_OPTIONS)
    def hold(
        ctx: typer.Context,
        device: Annotated[str, typer.Option("--device", help="The hardware device, udp://HOST:PORT.")] = "udp://127.0.0.1:47000",
        duration: Annotated[float, typer.Option("--duration", help="Session length (s).")] = 10.0,
        device_file: DeviceFileOption = None,
        yes: Annotated[bool, typer.Option("--yes", help="Do not ask before enabling the motors.")] = False,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Short tag at the end of the run id.")] = None,
        json_out: JsonOption = False,
    ) -> None:
        """Hold the handle where it is with a soft admittance spring for --duration s: a
        complete hardware session (homing check, confirmation, ramp, supervisor, log) that
        reports the loop timing and the link counters, and whether this machine is fit for
        hardware sessions (jitter p99 <= 250 us, max <= 2 ms, missed deadlines <= 1 %) with
        what to change. Exit 1 on a safety stop, 130 on Ctrl-C."""
        context = ctx_obj(ctx)
        spec = resolve_device(device, device_file, context)
        out = hold_session(spec, context, duration_s=duration, yes=yes, tag=tag, command_line=["munin", *sys.argv[1:]])
        lines = hold_report_lines(out)
        stopped = out["exit_code"] not in (0, 130)
        for line in lines[:-1] if stopped else lines:
            _result(line, json_out)
        if json_out:
            print_json(out)
        if stopped:  # the end of the run in the CLI's one error format
            from munin_cli.errors import SafetyStop

            raise SafetyStop(lines[-1])
        if out["exit_code"] == 130:  # Ctrl-C: the report above, then the one interrupt line
            from munin_cli.jobs.interrupts import Interrupted

            raise Interrupted(f"hold stopped after {out['n_samples']} samples, saved in {out['run_dir']} (end reason interrupted); "
                              "the motors are disabled")
        if out["exit_code"]:
            raise typer.Exit(out["exit_code"])

    @app.command("home")
    @with_options(**RUN_OPTIONS)
    def home(
        ctx: typer.Context,
        device: Annotated[str, typer.Option("--device", help="The hardware device, udp://HOST:PORT.")] = "udp://127.0.0.1:47000",
        device_file: DeviceFileOption = None,
        yes: Annotated[bool, typer.Option("--yes", help="Do not ask before enabling the motors.")] = False,
        json_out: JsonOption = False,
    ) -> None:
        """Initialise the encoders at the limit switches of the first links, one leg after
        the other, with low, capped currents (docs/hardware.md). Stores the offsets under
        <data-dir>/homing/<device>.toml; sessions on hardware refuse to enable without them."""
        context = ctx_obj(ctx)
        spec = resolve_device(device, device_file, context)
        if not spec.is_hardware:
            raise InputError(f"--device: homing needs a hardware device udp://HOST:PORT, got {device!r}")
        out = home_device(spec, context.data_dir, yes=yes, progress=_say)
        _result(
            f"home: offsets [{', '.join(f'{v:+.5f}' for v in out['offsets_rad'])}] rad, handle length residual "
            f"{out['bar_residual_m'] * 1e3:.3f} mm, {out['duration_s']:.1f} s; saved {out['path']}", json_out
        )
        if json_out:
            print_json(out)


def hold_report_lines(out: dict) -> list[str]:
    """The lines ``munin hold`` prints for :func:`hold_session`'s summary: timing and link,
    the fitness verdict with its thresholds, warnings and advice, the end of the run (with
    what to check after a watchdog or reply-timeout stop)."""
    from munin_cli.device.realtime import fitness_lines, format_summary

    lines = []
    t = out.get("timing")
    ran = bool(t) and int(t.get("ticks", 0) or 0) > 0  # (no tick ran: no timing to judge the machine by)
    if ran:
        link = out["link"]
        lines.append(f"hold: {format_summary(t)}; {link['lost']} lost, {link['late']} late, {link['stale']} stale packets")
    v = out.get("fitness")
    if v and ran:
        lines += fitness_lines(v, "hold: ")
    elif v:
        lines.append("hold: no tick ran, so there is no timing to judge this machine by (run munin hold again once the device runs)")
    detail = out.get("detail") or ""
    if out.get("end_reason") == "watchdog" and "watchdog time" not in detail:  # the device's detail may have it already
        from munin_cli.device.udp_client import watchdog_advice

        addr = out.get("address")
        detail = f"{detail}: {watchdog_advice(f'udp://{addr}' if addr else 'the device')}"
    lines.append(f"hold: {out['end_reason']} after {out['n_samples']} samples{(': ' + detail) if detail else ''}; log {out['run_dir']}")
    return lines
