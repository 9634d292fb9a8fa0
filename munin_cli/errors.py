"""Typed errors that the CLI turns into exit codes (see docs and design conventions).

- ``InputError``: bad file, key, option or value -> exit 2, one line, no traceback.
- ``SafetyStop``: a run stopped by a safety check or a device fault -> exit 1.
- ``Declined``: the operator answered no at a confirmation -> exit 130.
"""

from __future__ import annotations


class MuninError(Exception):
    """Base of every error munin reports to the user without a traceback."""

    exit_code = 1


class InputError(MuninError, ValueError):
    """A file, key, option or value is not what munin expects (exit 2)."""

    exit_code = 2


class SafetyStop(MuninError):
    """A run was stopped by a safety check or a device fault (exit 1)."""

    exit_code = 1


class Declined(MuninError):
    """The operator answered no at a confirmation: nothing was run (exit 130, as an interrupt)."""

    exit_code = 130


def warn(message: str) -> None:
    """One ``munin: warning: ...`` line on stderr (the one format of every warning)."""
    import sys

    print(f"munin: warning: {message}", file=sys.stderr)
