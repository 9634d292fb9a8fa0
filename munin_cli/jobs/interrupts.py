"""Ctrl-C in a job: one line saying what was saved and how to go on.

A job that is interrupted raises :class:`Interrupted` (a :class:`KeyboardInterrupt`, so every
``except KeyboardInterrupt`` still sees it: the campaign marks its step ``interrupted``) with
that line; the CLI prints ``munin: interrupted: <line>`` and exits 130."""

from __future__ import annotations


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what was saved and how to go on (``str(exc)``); ``saved`` alone is what
    was saved (a campaign quotes it with its own way to go on)."""

    def __init__(self, message: str = "", *, saved: str = ""):
        super().__init__(message)
        self.message = message
        self.saved = saved or message

    def __str__(self) -> str:
        return self.message


def device_arg(spec) -> str:
    """`` --device udp://HOST:PORT`` for the command an interrupted hardware job tells the user
    to go on with ("" on the simulator, the commands' default device): without it the command
    runs on the simulator, or is refused."""
    if spec is None or not getattr(spec, "is_hardware", False):
        return ""
    return f" --device udp://{spec.host}:{spec.port}"
