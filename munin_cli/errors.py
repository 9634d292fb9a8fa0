"""Typed errors that the CLI turns into exit codes (see docs and design conventions).

- ``InputError``: bad file, key, option or value -> exit 2, one line, no traceback.
- ``SafetyStop``: a run stopped by a safety check or a device fault -> exit 1.
- ``Declined``: the operator answered no at a confirmation -> exit 130.
"""

from __future__ import annotations

import re

_FIELD = re.compile(r"^([a-z][a-z0-9_]*): ")


class MuninError(Exception):
    """Base of every error munin reports to the user without a traceback."""

    exit_code = 1


class InputError(MuninError, ValueError):
    """A file, key, option or value is not what munin expects (exit 2).

    Below the CLI an error about a value names the value, not an option: ``field`` is its
    name (``md``, ``duration_s``, ...) and the message starts with ``"<field>: "``. The CLI
    boundary (:func:`munin_cli.commands.common.options`) turns the field into the option the
    user typed; a protocol or campaign file names its file and key instead."""

    exit_code = 2

    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message)
        if field is None:
            m = _FIELD.match(message)
            field = m.group(1) if m else None
        self.field = field


def bad_value(field: str, expected: str, got=None) -> InputError:
    """``InputError("<field>: expected <expected>, got <got>")`` with its ``field``; numpy
    scalars are shown as plain numbers."""
    tail = "" if got is None else f", got {_plain(got)!r}"
    return InputError(f"{field}: expected {expected}{tail}", field=field)


def _plain(v):
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


class SafetyStop(MuninError):
    """A run was stopped by a safety check or a device fault (exit 1)."""

    exit_code = 1


class DiskError(MuninError, OSError):
    """The operating system refused a file operation (disk full, read-only or missing folder,
    permission, file-size limit): exit 1 with one line saying what was being done, the path and
    the errno text. It is an :class:`OSError` too (``errno``, ``strerror``, ``filename``)."""

    exit_code = 1

    def __init__(self, what: str, path, exc: BaseException | None = None):
        errno_ = getattr(exc, "errno", None)
        text = getattr(exc, "strerror", None) or (str(exc) if exc is not None else "failed")
        OSError.__init__(self, errno_, text)
        self.what = what
        self.filename = str(path)

    def __str__(self) -> str:
        return f"{self.what}: {self.filename}: {self.strerror}"

    def __reduce__(self):  # picklable across process pools
        return (_disk_error, (self.what, self.filename, self.errno, self.strerror))


def _disk_error(what, path, errno_, strerror):
    return DiskError(what, path, OSError(errno_, strerror))


class Declined(MuninError):
    """The operator answered no at a confirmation: nothing was run (exit 130, as an interrupt)."""

    exit_code = 130


def warn(message: str) -> None:
    """One ``munin: warning: ...`` line on stderr (the one format of every warning)."""
    import sys

    print(f"munin: warning: {message}", file=sys.stderr)


class RunComplete(Exception):
    """Raised by a controller's ``step`` when its task is done before the run's duration (a
    homing sequence): the session ends as ``completed``."""


class ControllerStop(SafetyStop):
    """Raised by a controller's ``step`` when its own safety check fails: the session ends with
    end reason ``reason`` (exit 1), the message as the detail, motors disabled."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason
