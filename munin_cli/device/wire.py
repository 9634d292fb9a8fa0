"""The Munin UDP wire protocol, version 1 (docs/wire-protocol.md is the reference).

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

import math
import struct
import zlib
from dataclasses import dataclass, fields

VERSION = 1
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


def encode_state(s: State) -> bytes:
    """Pack a :class:`State` (raises ValueError on values the layout cannot hold)."""
    if len(s.counts) != 4 or len(s.current_A) != 4:
        raise ValueError("counts and current_A: expected 4 values each")
    body = _STATE_BODY.pack(
        STATE_MAGIC,
        VERSION,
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
    return body + _CRC.pack(zlib.crc32(body))


def encode_command(c: Command) -> bytes:
    """Pack a :class:`Command` (raises ValueError on values the layout cannot hold)."""
    if len(c.current_A) != 4:
        raise ValueError("current_A: expected 4 values")
    if c.flags & ~FLAG_KNOWN_BITS:
        raise ValueError(f"flags: expected bits of {FLAG_KNOWN_BITS:#x} instead of {c.flags:#x}")
    body = _COMMAND_BODY.pack(
        COMMAND_MAGIC, VERSION, c.flags, _u32(c.seq, "seq"), _u32(c.session_id, "session_id"), *c.current_A
    )
    return body + _CRC.pack(zlib.crc32(body))


def _check_frame(data: bytes, size: int, magic: bytes) -> str | None:
    if len(data) != size:
        return "bad_size"
    if data[:4] != magic:
        return "bad_magic"
    if int.from_bytes(data[4:6], "little") != VERSION:
        return "bad_version"
    if zlib.crc32(data[:-4]) != _CRC.unpack_from(data, size - 4)[0]:
        return "bad_crc"
    return None


def decode_state(data: bytes) -> tuple[State | None, str | None]:
    """Unpack a device datagram: ``(State, None)`` or ``(None, reason)``; never raises."""
    reason = _check_frame(data, STATE_SIZE, STATE_MAGIC)
    if reason:
        return None, reason
    v = _STATE_BODY.unpack_from(data)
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
        ),
        None,
    )


def decode_command(data: bytes, current_limit_A: float = math.inf) -> tuple[Command | None, str | None]:
    """Unpack a host datagram: ``(Command, None)`` or ``(None, reason)``; never raises.

    A current that is not finite or exceeds ``current_limit_A`` in magnitude, unknown flag
    bits, or ENABLE together with RELEASE make the datagram ``bad_value``."""
    reason = _check_frame(data, COMMAND_SIZE, COMMAND_MAGIC)
    if reason:
        return None, reason
    v = _COMMAND_BODY.unpack_from(data)
    flags = v[2]
    cur = v[5:9]
    if flags & ~FLAG_KNOWN_BITS or (flags & FLAG_ENABLE and flags & FLAG_RELEASE):
        return None, "bad_value"
    if not all(math.isfinite(x) and abs(x) <= current_limit_A for x in cur):
        return None, "bad_value"
    return Command(seq=v[3], session_id=v[4], flags=flags, current_A=tuple(cur)), None  # type: ignore[arg-type]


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
