"""Wire protocol: layouts, round trips, and that every malformed datagram is refused with the
right reason (fuzzed), never raised on."""

from __future__ import annotations

import math
import struct
import time
import zlib

import numpy as np
import pytest

from munin_cli.device import wire
from munin_cli.device.realtime import Scheduler, TickTimer, timing_summary


def _state(**kw):
    base = dict(
        seq=7,
        device_time_ns=123_456_789_000,
        boot_id=0xDEADBEEF,
        counts=(1, -2, 2_000_000_000, -2_000_000_000),
        limits=0b0101,
        status=wire.STATUS_ENABLED | wire.STATUS_BOUND,
        fault_code=0,
        last_cmd_seq=6,
        current_A=(0.5, -0.25, 2.5, -2.5),
    )
    base.update(kw)
    return wire.State(**base)


def _command(**kw):
    base = dict(seq=42, session_id=99, flags=wire.FLAG_ENABLE, current_A=(0.125, -1.0, 0.0, 2.0))
    base.update(kw)
    return wire.Command(**base)


def test_sizes_and_layout_are_fixed_little_endian():
    assert wire.STATE_SIZE == 68
    assert wire.COMMAND_SIZE == 36
    b = wire.encode_state(_state())
    assert len(b) == 68 and b[:4] == b"MUNS"
    # field offsets documented in docs/wire-protocol.md
    assert struct.unpack_from("<H", b, 4)[0] == 1
    assert struct.unpack_from("<I", b, 8)[0] == 7
    assert struct.unpack_from("<Q", b, 12)[0] == 123_456_789_000
    assert struct.unpack_from("<I", b, 20)[0] == 0xDEADBEEF
    assert struct.unpack_from("<4i", b, 24) == (1, -2, 2_000_000_000, -2_000_000_000)
    assert b[40] == 0b0101 and b[41] == wire.STATUS_ENABLED | wire.STATUS_BOUND
    assert struct.unpack_from("<I", b, 44)[0] == 6
    assert struct.unpack_from("<4f", b, 48) == (0.5, -0.25, 2.5, -2.5)
    assert struct.unpack_from("<I", b, 64)[0] == zlib.crc32(b[:64])
    c = wire.encode_command(_command())
    assert c[:4] == b"MUNC" and struct.unpack_from("<HHII4f", c, 4) == (1, 1, 42, 99, 0.125, -1.0, 0.0, 2.0)
    assert struct.unpack_from("<I", c, 32)[0] == zlib.crc32(c[:32])


def test_round_trip():
    s = _state()
    got, why = wire.decode_state(wire.encode_state(s))
    assert why is None and got == s
    assert got.enabled and not got.estop and got.limit(0) and not got.limit(1) and got.limit(2)
    c = _command()
    gc_, why = wire.decode_command(wire.encode_command(c), current_limit_A=2.5)
    assert why is None and gc_ == c and gc_.enable and not gc_.release


def _recrc(body: bytes) -> bytes:
    return body[:-4] + struct.pack("<I", zlib.crc32(body[:-4]))


@pytest.mark.parametrize(
    "mutate,reason",
    [
        (lambda b: b[:-1], "bad_size"),
        (lambda b: b + b"\0", "bad_size"),
        (lambda b: b"", "bad_size"),
        (lambda b: _recrc(b"MUNX" + b[4:]), "bad_magic"),
        (lambda b: _recrc(b[:4] + struct.pack("<H", 2) + b[6:]), "bad_version"),
        (lambda b: b[:10] + bytes([b[10] ^ 1]) + b[11:], "bad_crc"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 0x80]), "bad_crc"),
        (lambda b: _recrc(b[:6] + struct.pack("<H", 8) + b[8:]), "bad_value"),  # unknown flag
        (lambda b: _recrc(b[:6] + struct.pack("<H", 3) + b[8:]), "bad_value"),  # enable+release
        (lambda b: _recrc(b[:16] + struct.pack("<f", 2.6) + b[20:]), "bad_value"),  # > limit
        (lambda b: _recrc(b[:16] + struct.pack("<f", math.nan) + b[20:]), "bad_value"),
        (lambda b: _recrc(b[:20] + struct.pack("<f", -math.inf) + b[24:]), "bad_value"),
    ],
)
def test_malformed_commands_are_refused_with_their_reason(mutate, reason):
    good = wire.encode_command(_command())
    msg, why = wire.decode_command(mutate(good), current_limit_A=2.5)
    assert msg is None and why == reason


def test_malformed_states_are_refused():
    good = wire.encode_state(_state())
    assert wire.decode_state(good[:-2])[1] == "bad_size"
    assert wire.decode_state(_recrc(b"MUNC" + good[4:]))[1] == "bad_magic"
    assert wire.decode_state(_recrc(good[:4] + b"\x00\x00" + good[6:]))[1] == "bad_version"
    assert wire.decode_state(good[:30] + bytes([good[30] ^ 4]) + good[31:])[1] == "bad_crc"
    assert wire.decode_state(_recrc(good[:41] + bytes([0x80]) + good[42:]))[1] == "bad_value"  # status bit
    assert wire.decode_state(_recrc(good[:40] + bytes([0x10]) + good[41:]))[1] == "bad_value"  # limit bit
    assert wire.decode_state(_recrc(good[:48] + struct.pack("<f", math.nan) + good[52:]))[1] == "bad_value"
    # a command is not a state and vice versa
    assert wire.decode_state(wire.encode_command(_command()))[1] == "bad_size"
    assert wire.decode_command(good)[1] == "bad_size"


def test_encoders_refuse_values_the_layout_cannot_hold():
    with pytest.raises(ValueError):
        wire.encode_command(_command(seq=-1))
    with pytest.raises(ValueError):
        wire.encode_command(_command(flags=0x40))
    with pytest.raises((ValueError, struct.error)):
        wire.encode_state(_state(counts=(2**31, 0, 0, 0)))


def test_fuzz_random_bytes_never_raise_and_are_never_accepted():
    rng = np.random.default_rng(1)
    good_c = wire.encode_command(_command())
    good_s = wire.encode_state(_state())
    counters = wire.WireCounters()
    for k in range(20000):
        kind = k % 4
        if kind == 0:  # random bytes of random length, sometimes the right length
            n = int(rng.choice([36, 68, int(rng.integers(0, 200))]))
            data = rng.bytes(n)
        elif kind == 1:  # truncated or extended good datagram
            base = good_c if k % 8 == 1 else good_s
            n = int(rng.integers(0, len(base) * 2))
            data = (base * 2)[:n] if n != len(base) else base[:-1]
        elif kind == 2:  # a good datagram with 1..4 random bit flips
            base = bytearray(good_c if k % 8 == 2 else good_s)
            for _ in range(int(rng.integers(1, 5))):
                i = int(rng.integers(0, len(base)))
                base[i] ^= 1 << int(rng.integers(0, 8))
            data = bytes(base)
            if data in (good_c, good_s):  # the same bit flipped twice
                continue
        else:  # right frame, random payload, valid CRC (only value checks can refuse it)
            base = good_c if k % 8 == 3 else good_s
            body = base[:8] + rng.bytes(len(base) - 12)
            data = body + struct.pack("<I", zlib.crc32(body))
        for decode in (wire.decode_state, lambda d: wire.decode_command(d, 2.5)):
            msg, why = decode(data)
            counters.received += 1
            if msg is None:
                assert why in wire.DROP_REASONS
                counters.drop(why)
            else:
                counters.accepted += 1
                if isinstance(msg, wire.Command):
                    # only frames with a recomputed CRC can pass, and then only with sane values
                    assert kind == 3 and all(abs(x) <= 2.5 for x in msg.current_A)
                    assert not (msg.enable and msg.release)
                else:
                    assert kind == 3 and all(math.isfinite(x) for x in msg.current_A)
    assert counters.received == counters.accepted + counters.dropped
    assert counters.bad_crc > 3000 and counters.bad_size > 5000 and counters.bad_value > 3000
    # random bytes, truncated frames and bit flips on a CRC-protected frame never pass (the
    # loop asserts every accepted frame is of kind 3); some kind-3 frames do pass the CRC and
    # the value checks, so acceptance is really exercised
    assert 0 < counters.accepted < 10000


def test_sequence_filter_counts_gaps_replays_and_duplicates():
    f = wire.SequenceFilter()
    got = [f.accept(s) for s in (1, 2, 3, 3, 2, 6, 7, 5, 100)]
    assert got == [True, True, True, False, False, True, True, False, True]
    assert f.lost == 2 + 92 and f.old == 3 and f.duplicates == 1 and f.last == 100


def test_tick_timer_and_scheduler():
    T = 0.001
    tt = TickTimer(T, capacity=16)
    t = 0.0
    for k in range(40):  # grows past its capacity
        tt.start(t)
        tt.end(t + (0.0015 if k == 10 else 0.0002))
        t += 0.0025 if k == 20 else T
    s = tt.summary()
    assert s["ticks"] == 40
    assert s["missed_deadlines"] == 2  # compute > T at tick 10, period 2.5 T before tick 21
    assert abs(s["jitter_max_s"] - 0.0015) < 1e-12 and s["jitter_p50_s"] < 1e-12
    sched = Scheduler(0.002, spin_s=0.0)
    t0 = time.perf_counter()
    r = [sched.wait() for _ in range(5)]
    elapsed = time.perf_counter() - t0
    # releases on the 2 ms grid, one period apart unless a stall of the machine (more than a
    # period late) skipped some, which the scheduler counts
    d = np.diff(r) / 0.002
    assert np.allclose(d, np.round(d)) and np.all(np.round(d) >= 1)
    assert np.allclose(d, 1.0) or sched.skipped == int(np.round(d).sum()) - len(d)
    # it really waited for the releases (>= 4 periods after the first), unless it fell behind
    assert elapsed >= 4 * 0.002 - 1e-4 or sched.skipped > 0
    assert timing_summary([], [], [], T)["ticks"] == 0
