"""The Munin UDP wire protocol, versions 1 and 2 (docs/wire-protocol.md is the reference).

Version 2 authenticates every datagram: the same fields as version 1 plus the session it
belongs to (``session_id``, ``epoch``; commands also name the device's ``boot_id``), and,
instead of the CRC, a 16-byte HMAC-SHA256 tag keyed with the device's 32-byte key (a key file
per device, :func:`load_key`). A datagram whose tag does not verify is dropped as
``bad_auth``, one from an earlier session (an older epoch, another boot) as ``replayed``,
one repeated within the session as ``old_seq``. Version 1 (CRC only) stays available for
devices not yet updated; the host warns that its link is not authenticated.

Two fixed-size little-endian datagrams, each ending in a CRC-32 (``zlib.crc32``) of every
byte before it:

- ``State`` (device -> host, 68 bytes, magic ``b"MUNS"``), one per device tick (1 kHz):
  device sequence number, device time [ns], boot id, four encoder counts (int32), limit
  switch bits, status bits, fault code, the sequence number of the last command applied and
  the four motor currents the device is applying [A].
- ``Command`` (host -> device, 36 bytes, magic ``b"MUNC"``): flags (enable, release,
  clear-fault), sequence number, session id and four motor current set-points [A].

:func:`decode_state` / :func:`decode_command` never raise on bad input: they return
``(message, None)`` or ``(None, reason)`` with ``reason`` one of :data:`DROP_REASONS`, and
the receivers count every drop in a :class:`WireCounters`. Sequence checks (replayed or old
numbers) are stateful and live in :class:`SequenceFilter`.
"""

from __future__ import annotations

import hmac
import math
import struct
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

VERSION = 1
VERSION_AUTH = 2
KEY_BYTES = 32
TAG_BYTES = 16
STATE_MAGIC = b"MUNS"
COMMAND_MAGIC = b"MUNC"

# magic, version, reserved, seq, device_time_ns, boot_id, counts[4], limits, status,
# fault_code, last_cmd_seq, current_A[4] (+ crc32)
_STATE_BODY = struct.Struct("<4sHHIQI4iBBHI4f")
# magic, version, flags, seq, session_id, current_A[4] (+ crc32)
_COMMAND_BODY = struct.Struct("<4sHHII4f")
_CRC = struct.Struct("<I")
STATE_SIZE = _STATE_BODY.size + _CRC.size  # 68
COMMAND_SIZE = _COMMAND_BODY.size + _CRC.size  # 36
# version 2: the version 1 body, then the session it belongs to, then a truncated HMAC-SHA256
_STATE_AUTH = struct.Struct("<IQ")  # session_id, epoch of the bound session (0, 0: none)
_COMMAND_AUTH = struct.Struct("<QI")  # epoch of the host's session, boot_id of the device addressed
STATE_SIZE_V2 = _STATE_BODY.size + _STATE_AUTH.size + TAG_BYTES  # 92
COMMAND_SIZE_V2 = _COMMAND_BODY.size + _COMMAND_AUTH.size + TAG_BYTES  # 60

# status bits (State.status)
STATUS_ENABLED = 1 << 0  # motors enabled: the device applies the commanded currents
STATUS_ESTOP = 1 << 1  # the emergency stop is pressed (motors are disabled while it is)
STATUS_FAULT = 1 << 2  # a fault latched (code in fault_code); cleared by FLAG_CLEAR_FAULT
STATUS_WATCHDOG = 1 << 3  # no valid command for the watchdog time: currents forced to zero
STATUS_BOUND = 1 << 4  # the device is bound to a host session
STATUS_KNOWN_BITS = STATUS_ENABLED | STATUS_ESTOP | STATUS_FAULT | STATUS_WATCHDOG | STATUS_BOUND

# command flags (Command.flags)
FLAG_ENABLE = 1 << 0  # enable the motors and apply the currents
FLAG_RELEASE = 1 << 1  # end the session: disable, zero currents, unbind
FLAG_CLEAR_FAULT = 1 << 2  # clear a latched fault (only honoured with ENABLE clear)
FLAG_KNOWN_BITS = FLAG_ENABLE | FLAG_RELEASE | FLAG_CLEAR_FAULT

# fault codes (State.fault_code)
FAULT_NONE = 0
FAULT_ENCODER = 1  # an encoder jumped by more than physically possible in one tick
FAULT_OVERCURRENT = 2  # reserved for the amplifier's own protection
FAULT_SIMULATION = 3  # emulator only: the simulated mechanism left the region where it assembles

DROP_REASONS = (
    "bad_size",
    "bad_magic",
    "bad_version",
    "bad_crc",
    "bad_value",
    "wrong_sender",
    "wrong_session",
    "old_seq",
    "bad_auth",
    "replayed",
)


@dataclass(frozen=True)
class State:
    """One device -> host datagram."""

    seq: int
    device_time_ns: int
    boot_id: int
    counts: tuple[int, int, int, int]
    limits: int  # bit i = limit switch of leg i+1 closed
    status: int
    fault_code: int
    last_cmd_seq: int
    current_A: tuple[float, float, float, float]
    session_id: int = 0  # version 2: the session the device is bound to (0: none)
    epoch: int = 0  # version 2: that session's epoch

    @property
    def enabled(self) -> bool:
        return bool(self.status & STATUS_ENABLED)

    @property
    def estop(self) -> bool:
        return bool(self.status & STATUS_ESTOP)

    @property
    def fault(self) -> bool:
        return bool(self.status & STATUS_FAULT)

    @property
    def watchdog(self) -> bool:
        return bool(self.status & STATUS_WATCHDOG)

    def limit(self, leg: int) -> bool:
        """Limit switch of leg ``leg`` (0-based) closed."""
        return bool(self.limits >> leg & 1)


@dataclass(frozen=True)
class Command:
    """One host -> device datagram."""

    seq: int
    session_id: int
    flags: int
    current_A: tuple[float, float, float, float]
    epoch: int = 0  # version 2: the host session's epoch (increases from session to session)
    boot_id: int = 0  # version 2: the device boot the command is for (0 until the host knows it)

    @property
    def enable(self) -> bool:
        return bool(self.flags & FLAG_ENABLE)

    @property
    def release(self) -> bool:
        return bool(self.flags & FLAG_RELEASE)


def _u32(v: int, name: str) -> int:
    if not 0 <= v <= 0xFFFFFFFF:
        raise ValueError(f"{name}: expected 0..2**32-1 instead of {v}")
    return v


def tag(key: bytes, data: bytes) -> bytes:
    """The version 2 authentication tag of ``data``: HMAC-SHA256 with ``key``, first 16 bytes."""
    return hmac.digest(key, data, "sha256")[:TAG_BYTES]


def _u64(v: int, name: str) -> int:
    if not 0 <= v < 1 << 64:
        raise ValueError(f"{name}: expected 0..2**64-1 instead of {v}")
    return v


def encode_state(s: State, key: bytes | None = None) -> bytes:
    """Pack a :class:`State`: version 1 (CRC) without ``key``, version 2 (authenticated) with
    it (raises ValueError on values the layout cannot hold)."""
    if len(s.counts) != 4 or len(s.current_A) != 4:
        raise ValueError("counts and current_A: expected 4 values each")
    body = _STATE_BODY.pack(
        STATE_MAGIC,
        VERSION if key is None else VERSION_AUTH,
        0,
        _u32(s.seq, "seq"),
        s.device_time_ns,
        _u32(s.boot_id, "boot_id"),
        *s.counts,
        s.limits & 0x0F,
        s.status & 0xFF,
        s.fault_code,
        _u32(s.last_cmd_seq, "last_cmd_seq"),
        *s.current_A,
    )
    if key is None:
        return body + _CRC.pack(zlib.crc32(body))
    body += _STATE_AUTH.pack(_u32(s.session_id, "session_id"), _u64(s.epoch, "epoch"))
    return body + tag(key, body)


def encode_command(c: Command, key: bytes | None = None) -> bytes:
    """Pack a :class:`Command`: version 1 without ``key``, version 2 with it (raises
    ValueError on values the layout cannot hold)."""
    if len(c.current_A) != 4:
        raise ValueError("current_A: expected 4 values")
    if c.flags & ~FLAG_KNOWN_BITS:
        raise ValueError(f"flags: expected bits of {FLAG_KNOWN_BITS:#x} instead of {c.flags:#x}")
    body = _COMMAND_BODY.pack(
        COMMAND_MAGIC, VERSION if key is None else VERSION_AUTH, c.flags, _u32(c.seq, "seq"), _u32(c.session_id, "session_id"),
        *c.current_A
    )
    if key is None:
        return body + _CRC.pack(zlib.crc32(body))
    body += _COMMAND_AUTH.pack(_u64(c.epoch, "epoch"), _u32(c.boot_id, "boot_id"))
    return body + tag(key, body)


def _check_frame(data: bytes, size: int, magic: bytes, key: bytes | None = None, size_v2: int = 0) -> str | None:
    """None if ``data`` is a well-formed datagram of the version ``key`` selects (1 without,
    2 with), else the drop reason. The tag is checked in constant time."""
    want = VERSION if key is None else VERSION_AUTH
    if len(data) != (size if key is None else size_v2):
        other = size_v2 if key is None else size
        if len(data) == other and data[:4] == magic and int.from_bytes(data[4:6], "little") in (VERSION, VERSION_AUTH):
            return "bad_version"  # the other version of the protocol
        return "bad_size"
    if data[:4] != magic:
        return "bad_magic"
    if int.from_bytes(data[4:6], "little") != want:
        return "bad_version"
    if key is None:
        if zlib.crc32(data[:-4]) != _CRC.unpack_from(data, size - 4)[0]:
            return "bad_crc"
    elif not hmac.compare_digest(tag(key, data[:-TAG_BYTES]), data[-TAG_BYTES:]):
        return "bad_auth"
    return None


def decode_state(data: bytes, key: bytes | None = None) -> tuple[State | None, str | None]:
    """Unpack a device datagram: ``(State, None)`` or ``(None, reason)``; never raises.
    With ``key`` only authenticated version 2 datagrams are accepted."""
    reason = _check_frame(data, STATE_SIZE, STATE_MAGIC, key, STATE_SIZE_V2)
    if reason:
        return None, reason
    v = _STATE_BODY.unpack_from(data)
    sid, epoch = _STATE_AUTH.unpack_from(data, _STATE_BODY.size) if key is not None else (0, 0)
    reserved, limits, status = v[2], v[10], v[11]
    cur = v[14:18]
    if reserved != 0 or limits & ~0x0F or status & ~STATUS_KNOWN_BITS or not all(math.isfinite(x) for x in cur):
        return None, "bad_value"
    return (
        State(
            seq=v[3],
            device_time_ns=v[4],
            boot_id=v[5],
            counts=tuple(v[6:10]),  # type: ignore[arg-type]
            limits=limits,
            status=status,
            fault_code=v[12],
            last_cmd_seq=v[13],
            current_A=tuple(cur),  # type: ignore[arg-type]
            session_id=sid,
            epoch=epoch,
        ),
        None,
    )


def decode_command(data: bytes, current_limit_A: float = math.inf, key: bytes | None = None) -> tuple[Command | None, str | None]:
    """Unpack a host datagram: ``(Command, None)`` or ``(None, reason)``; never raises.
    With ``key`` only authenticated version 2 datagrams are accepted.

    A current that is not finite or exceeds ``current_limit_A`` in magnitude, unknown flag
    bits, or ENABLE together with RELEASE make the datagram ``bad_value``."""
    reason = _check_frame(data, COMMAND_SIZE, COMMAND_MAGIC, key, COMMAND_SIZE_V2)
    if reason:
        return None, reason
    v = _COMMAND_BODY.unpack_from(data)
    epoch, boot = _COMMAND_AUTH.unpack_from(data, _COMMAND_BODY.size) if key is not None else (0, 0)
    flags = v[2]
    cur = v[5:9]
    if flags & ~FLAG_KNOWN_BITS or (flags & FLAG_ENABLE and flags & FLAG_RELEASE):
        return None, "bad_value"
    if not all(math.isfinite(x) and abs(x) <= current_limit_A for x in cur):
        return None, "bad_value"
    return Command(seq=v[3], session_id=v[4], flags=flags, current_A=tuple(cur), epoch=epoch, boot_id=boot), None  # type: ignore[arg-type]


@dataclass
class WireCounters:
    """What a receiver did with the datagrams it got (every datagram lands in exactly one of
    ``accepted`` or a drop reason)."""

    received: int = 0
    accepted: int = 0
    bad_size: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_crc: int = 0
    bad_value: int = 0
    wrong_sender: int = 0
    wrong_session: int = 0
    old_seq: int = 0
    bad_auth: int = 0
    replayed: int = 0

    def drop(self, reason: str) -> None:
        setattr(self, reason, getattr(self, reason) + 1)

    @property
    def dropped(self) -> int:
        return sum(getattr(self, r) for r in DROP_REASONS)

    def as_dict(self) -> dict[str, int]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["dropped"] = self.dropped
        return d


@dataclass
class SequenceFilter:
    """Accepts strictly increasing sequence numbers; counts gaps as lost and anything not
    newer than the last accepted one as old (a replay, a duplicate or a late arrival).

    Sequence numbers are uint32 and do not wrap within a session (2**32 ticks at 1 kHz are
    49 days); a session starts its numbering at 1."""

    last: int | None = None
    lost: int = 0
    old: int = 0
    duplicates: int = 0

    def accept(self, seq: int) -> bool:
        if self.last is not None and seq <= self.last:
            self.old += 1
            if seq == self.last:
                self.duplicates += 1
            return False
        if self.last is not None and seq > self.last + 1:
            self.lost += seq - self.last - 1
        self.last = seq
        return True


# ----------------------------------------------------------------------------- keys
def new_key_text() -> str:
    """A fresh device key as a key file's text (64 hex digits and a newline)."""
    import secrets

    return secrets.token_hex(KEY_BYTES) + "\n"


def load_key(path: str | Path) -> bytes:
    """The 32-byte key of a key file (64 hex digits; blank lines and ``#`` comments allowed).
    A missing, unreadable or malformed file is an InputError naming it; a key file others can
    read is refused (mode must not give group or others any access)."""
    import os

    from munin_cli.errors import InputError

    path = Path(path)
    try:
        st = os.stat(path)
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: key file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: key file: cannot read ({exc.strerror or exc})") from None
    if st.st_mode & 0o077:
        raise InputError(f"{path}: key file: readable by others (mode {st.st_mode & 0o777:o}); chmod 600 it")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise InputError(f"{path}: key file: expected 64 hex digits") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if len(lines) != 1 or len(lines[0]) != 2 * KEY_BYTES:
        raise InputError(f"{path}: key file: expected one line of {2 * KEY_BYTES} hex digits")
    try:
        return bytes.fromhex(lines[0])
    except ValueError:
        raise InputError(f"{path}: key file: expected {2 * KEY_BYTES} hex digits") from None


def key_path(data_dir: str | Path, device_name: str) -> Path:
    """Where the host looks for a device's key: ``<data-dir>/keys/<device name>.key``."""
    return Path(data_dir) / "keys" / f"{device_name}.key"
