"""What a session needs around a device (devices are opened by :func:`munin_cli.engine.open_device`
from a plan).

``confirm_enable(device, yes)`` asks on the terminal before the motors of a hardware device
are enabled (``--yes`` skips it; without a terminal and without ``--yes`` it refuses with
exit 2; an answer other than yes is :class:`munin_cli.errors.Declined`, exit 130 like every
operator's no); it does nothing for the simulator.

``session_extras(device)`` gives what a session against this device should pass to
:func:`munin_cli.session.run_session` and :func:`munin_cli.session.start_run`:
``{"pacer": ..., "wrap": controller -> controller}``; the UDP device is paced by the device
and its controller is wrapped in :class:`munin_cli.device.udp_client.TimedController` so the
per-tick timing columns are logged.
"""

from __future__ import annotations

import sys

from munin_cli.errors import Declined, InputError


def reply_timeout_s(params) -> float:
    """``safety.reply_timeout_s`` of the device file (default 0.020 s): how long the UDP
    client waits for a valid state before the run stops. (The session's supervisor validates
    the whole ``[safety]`` section with the same rule.)"""
    v = params.extra.get("safety", {}).get("reply_timeout_s", 0.020)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1.0:
        raise InputError(f"{params.source}: key 'safety.reply_timeout_s': expected a time in s, 0 < t <= 1, got {v!r}")
    return float(v)


def is_hardware(device) -> bool:
    return not getattr(device, "lockstep", False)


def refuse_unconfirmable(device, yes: bool, *, what: str = "enable the motors", stream=None) -> None:
    """The refusal of :func:`confirm_enable` that needs no answer: a hardware device, no
    ``yes`` and no terminal to ask on (exit 2). For callers that announce something between
    this check and the question (the engine shows a run's instructions before asking)."""
    if yes or not is_hardware(device):
        return
    stdin = sys.stdin if stream is None else stream
    if not stdin.isatty():
        url = getattr(device, "url", "the device")
        # (the CLI puts the option's name before the message: "--yes: ...; set it to proceed")
        raise InputError(f"yes: about to {what} on {url} and there is no terminal to confirm on; set it to proceed without the question")


def confirm_enable(device, yes: bool, *, what: str = "enable the motors", stream=None) -> None:
    """Ask before enabling the motors of a hardware device (see the module docstring)."""
    if yes or not is_hardware(device):
        return
    url = getattr(device, "url", "the device")
    stdin = sys.stdin if stream is None else stream
    refuse_unconfirmable(device, yes, what=what, stream=stdin)
    sys.stderr.write(f"About to {what} on {url}. Keep clear of the handle; e-stop within reach. Proceed? [y/N] ")
    sys.stderr.flush()
    try:
        answer = stdin.readline().strip().lower()
    except KeyboardInterrupt:  # Ctrl-C at the question: the one interrupt line says what holds (it was a bare 'interrupted')
        from munin_cli.jobs.interrupts import Interrupted

        sys.stderr.write("\n")
        raise Interrupted(f"motors not enabled on {url}: interrupted at the question; nothing was run or logged") from None
    if answer not in ("y", "yes"):
        raise Declined(f"motors not enabled on {url}: not confirmed; nothing was run or logged")


def session_extras(device) -> dict:
    """``pacer`` and controller ``wrap`` for a session against ``device``."""
    if getattr(device, "lockstep", False) or not hasattr(device, "timing_values"):
        return {"pacer": None, "wrap": lambda c: c}
    from munin_cli.device.realtime import DevicePaced
    from munin_cli.device.udp_client import TimedController

    return {"pacer": DevicePaced(), "wrap": lambda c: TimedController(c, device)}
