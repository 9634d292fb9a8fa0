"""Wire protocol version 2 and the hardware link's age check (issue 12; docs/wire-protocol.md):
every datagram authenticated with the device's key (HMAC-SHA256, a key file per device, the
emulator too); forged datagrams dropped as ``bad_auth``, replayed ones as ``replayed`` or
``old_seq``; version 1 still available with a warning; a state older than the reply timeout
(measured from the command it echoes) is a link fault."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from munin_cli.device import wire
from munin_cli.device.emulator import DeviceEmulator, Faults
from munin_cli.device.udp_client import DeviceTimeout, UdpDevice
from munin_cli.errors import InputError
from munin_cli.model.params import load_device

REPO = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


@pytest.fixture(scope="module")
def params():
    return load_device(REPO / "data" / "devices" / "munin.toml")


def _state(**kw):
    d = dict(seq=5, device_time_ns=123, boot_id=77, counts=(1, -2, 3, -4), limits=1, status=wire.STATUS_ENABLED, fault_code=0,
             last_cmd_seq=4, current_A=(0.5, -0.5, 0.25, 0.0), session_id=9, epoch=1234)
    d.update(kw)
    return wire.State(**d)


def test_v2_round_trip_and_forgeries():
    s = _state()
    data = wire.encode_state(s, KEY)
    assert len(data) == wire.STATE_SIZE_V2 == 92
    assert wire.decode_state(data, KEY) == (s, None)
    assert wire.decode_state(data, OTHER) == (None, "bad_auth")  # another device's key
    for i in (0 + 8, 20, 60, len(data) - 1):  # any flipped bit
        forged = bytearray(data)
        forged[i] ^= 0x01
        assert wire.decode_state(bytes(forged), KEY)[1] in ("bad_auth", "bad_version", "bad_magic")
    assert wire.decode_state(data)[1] == "bad_version"  # a v1 receiver
    assert wire.decode_state(wire.encode_state(s), KEY)[1] == "bad_version"  # v1 datagram to a v2 receiver
    c = wire.Command(seq=3, session_id=9, flags=wire.FLAG_ENABLE, current_A=(0.5, 0.0, 0.0, -0.5), epoch=1234, boot_id=77)
    dc = wire.encode_command(c, KEY)
    assert len(dc) == wire.COMMAND_SIZE_V2 == 60
    assert wire.decode_command(dc, key=KEY) == (c, None)
    assert wire.decode_command(dc, key=OTHER)[1] == "bad_auth"
    assert wire.decode_command(dc[:-1] + bytes([dc[-1] ^ 0x80]), key=KEY)[1] == "bad_auth"


def test_key_files(tmp_path):
    p = tmp_path / "munin.key"
    p.write_text(wire.new_key_text())
    os.chmod(p, 0o600)
    assert len(wire.load_key(p)) == 32
    os.chmod(p, 0o644)
    with pytest.raises(InputError, match="readable by others"):
        wire.load_key(p)
    os.chmod(p, 0o600)
    p.write_text("abc\n")
    with pytest.raises(InputError, match="64 hex digits"):
        wire.load_key(p)
    with pytest.raises(InputError, match="key file not found"):
        wire.load_key(tmp_path / "none.key")
    assert wire.key_path(tmp_path, "munin") == tmp_path / "keys" / "munin.key"


def _session(dev: UdpDevice, ticks: int = 50) -> None:
    dev.enable()
    for _ in range(ticks):
        dev.read()
        dev.command([0.0, 0.0, 0.0, 0.0])
    dev.disable()


def test_an_authenticated_session_with_the_emulator(params, tmp_path):
    keyfile = wire.key_path(tmp_path, params.name)
    keyfile.parent.mkdir()
    keyfile.write_text(KEY.hex() + "\n")
    os.chmod(keyfile, 0o600)
    emu = DeviceEmulator(params, seed=3, watchdog_s=0.2, key=KEY).start()
    try:
        dev = UdpDevice(params, *emu.address, timeout_s=0.2, data_dir=tmp_path, require_homing=False, realtime=False)
        assert dev.wire_version == 2  # the key found at <data-dir>/keys/munin.key
        _session(dev)
        link = dev.link_stats()
        dev.close()
        assert link["wire_version"] == 2 and link["states_dropped"] == 0 and link["states_accepted"] >= 50
        rep = emu.report()
        assert rep["wire_version"] == 2 and rep["counters"]["dropped"] == 0
        # forged: a command with another key; a v1 command; a replayed command of the ended session
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        good = wire.Command(seq=dev._cmd_seq + 1, session_id=dev.session_id, flags=wire.FLAG_ENABLE, current_A=(2.0, 2.0, 2.0, 2.0),
                            epoch=dev.epoch, boot_id=emu.boot_id)
        sock.sendto(wire.encode_command(good, OTHER), emu.address)
        sock.sendto(wire.encode_command(good), emu.address)
        idle = wire.Command(seq=1, session_id=dev.session_id, flags=0, current_A=(0.0,) * 4, epoch=dev.epoch, boot_id=emu.boot_id)
        sock.sendto(wire.encode_command(idle, KEY), emu.address)  # the old session's first command, again
        old_boot = wire.Command(seq=1, session_id=5, flags=0, current_A=(0.0,) * 4, epoch=dev.epoch + 10, boot_id=emu.boot_id ^ 1)
        sock.sendto(wire.encode_command(old_boot, KEY), emu.address)  # a datagram of another boot
        t0 = time.monotonic()
        while emu.report()["counters"]["dropped"] < 4 and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        c = emu.report()["counters"]
        sock.close()
        assert (c["bad_auth"], c["bad_version"], c["replayed"]) == (1, 1, 2), c
        assert not emu.enabled and emu.bound is None  # nothing of it was acted on
    finally:
        emu.stop()


@pytest.mark.parametrize("key", [KEY, None], ids=["v2", "v1"])
def test_enable_after_the_device_released_the_idle_session(params, tmp_path, key):
    """A device releases a session that sends no command for ``release_timeout_s`` (the
    emulator: 0.5 s; here 50 ms). A host that connected and then prepared its run for longer
    (imports, the log writer's first Parquet write: on a loaded machine over 0.5 s) used to
    send its enable commands in the released session, whose epoch the device then refused as
    replayed: ``munin hold`` failed with "did not report enabled" about one run in ten (CI).
    The host now starts a new session (a new epoch) when the device reports none bound."""
    emu = DeviceEmulator(params, seed=12, watchdog_s=0.2, key=key, release_timeout_s=0.05).start()
    try:
        if key is not None:
            keyfile = wire.key_path(tmp_path, params.name)
            keyfile.parent.mkdir()
            keyfile.write_text(key.hex() + "\n")
            os.chmod(keyfile, 0o600)
        dev = UdpDevice(params, *emu.address, timeout_s=0.2, data_dir=tmp_path, require_homing=False, realtime=False)
        epoch0 = dev.epoch
        t0 = time.monotonic()
        while emu.report()["releases"] < 1 and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert emu.report()["releases"] == 1 and emu.bound is None  # the idle session was released
        _session(dev)
        dev.close()
        rep = emu.report()
        assert rep["counters"]["accepted"] >= 50 and emu.t_first_enable_s < float("inf")
        if key is not None:
            assert dev.epoch > epoch0  # a new session, newer than the released one
    finally:
        emu.stop()


def test_the_host_drops_forged_and_replayed_states(params):
    emu = DeviceEmulator(params, seed=4, watchdog_s=0.2, key=KEY).start()
    try:
        dev = UdpDevice(params, *emu.address, timeout_s=0.2, key=KEY, require_homing=False, realtime=False)
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.bind(("127.0.0.1", 0))
        me = dev._sock.getsockname()
        # from the device's own address only the device can send; spoofing needs raw sockets, so
        # check the receiver's rules directly on datagrams as they would arrive from the device
        fresh = _state(seq=10**6, boot_id=emu.boot_id, session_id=dev.session_id, epoch=dev.epoch, status=0)
        other = _state(seq=10**6 + 1, boot_id=emu.boot_id, session_id=dev.session_id ^ 1, epoch=dev.epoch - 1, status=0)
        assert dev._accept(wire.encode_state(fresh, OTHER), emu.address) is None  # forged
        assert dev._accept(wire.encode_state(other, KEY), emu.address) is None  # another session's state
        assert dev._accept(wire.encode_state(fresh, KEY), ("127.0.0.1", 1)) is None  # not from the device
        c = dev.counters
        assert (c.bad_auth, c.replayed, c.wrong_sender) == (1, 1, 1)
        sender.sendto(wire.encode_state(fresh, OTHER), me)  # a datagram from elsewhere on the wire: dropped, counted
        t0 = time.monotonic()
        while dev.counters.bad_auth < 2 and time.monotonic() - t0 < 2:
            dev._wait_state(time.perf_counter() + 0.01)
        assert dev.counters.bad_auth == 2  # its tag does not verify (checked before the sender)
        dev.close()
        sender.close()
    finally:
        emu.stop()


def test_version_1_still_works_with_a_warning_once_per_address(params, capsys, monkeypatch):
    """Said once per address and process: a validation said it before every run, `munin home`
    twice."""
    from munin_cli.device import udp_client

    monkeypatch.setattr(udp_client, "_WARNED_V1", set())  # (an earlier test's emulator may have had this port)
    emu = DeviceEmulator(params, seed=5, watchdog_s=0.2).start()
    try:
        for _ in range(2):  # two runs on the same device
            dev = UdpDevice(params, *emu.address, timeout_s=0.2, require_homing=False, realtime=False)
            assert dev.wire_version == 1
            _session(dev, 20)
            dev.close()
        c = emu.report()["counters"]
        assert emu.report()["wire_version"] == 1 and c["dropped"] == c["wrong_session"]  # only the repeated releases
    finally:
        emu.stop()
    err = capsys.readouterr().err
    assert "munin: warning: " in err and err.count("wire protocol version 1: the link is not authenticated") == 1, err


def test_a_version_mismatch_is_no_link(params, tmp_path):
    """The device drops in silence what it cannot take (another wire version or key, a second
    host while one is bound): the host's "no reply (is it on and reachable?)" named none of
    these; it names them all now, with this host's version and where its key file is looked for."""
    emu = DeviceEmulator(params, seed=6, watchdog_s=0.2, key=KEY).start()
    try:
        with pytest.raises(DeviceTimeout, match="no reply") as exc:
            UdpDevice(params, *emu.address, timeout_s=0.2, connect_timeout_s=0.3, require_homing=False, realtime=False,
                      data_dir=tmp_path)
        assert emu.report()["counters"]["bad_version"] > 0
        text = str(exc.value)
        assert "bound to another host" in text and "another wire version or key" in text, text
        assert f"(wire version 1, no key (none at {tmp_path / 'keys' / 'munin.key'}))" in text, text
        # another key: the device drops the commands as bad_auth, as silent
        (tmp_path / "other.key").write_text(OTHER.hex() + "\n")
        (tmp_path / "other.key").chmod(0o600)
        with pytest.raises(DeviceTimeout, match="no reply") as exc:
            UdpDevice(params, *emu.address, timeout_s=0.2, connect_timeout_s=0.3, require_homing=False, realtime=False,
                      key_file=tmp_path / "other.key")
        assert f"(wire version 2, key from {tmp_path / 'other.key'})" in str(exc.value), str(exc.value)
        # a second host while a session is bound: silent too
        first = UdpDevice(params, *emu.address, key=KEY, timeout_s=0.2, connect_timeout_s=1.0, require_homing=False, realtime=False)
        try:
            with pytest.raises(DeviceTimeout, match="bound to another host"):
                UdpDevice(params, *emu.address, key=KEY, timeout_s=0.2, connect_timeout_s=0.3, require_homing=False, realtime=False)
        finally:
            first.close()
    finally:
        emu.stop()


def test_a_state_older_than_the_reply_timeout_is_a_link_fault(params):
    """30 ms of delay on every state, reply timeout 20 ms: the states keep coming (no silence
    of 20 ms), but each echoes a command sent 30 ms before: the client stops."""
    emu = DeviceEmulator(params, seed=7, watchdog_s=0.5, faults=Faults(delay_s=0.030)).start()
    try:
        dev = UdpDevice(params, *emu.address, timeout_s=0.020, connect_timeout_s=2.0, require_homing=False, realtime=False)
        dev.timeout_s = 0.2  # enable within the delay: the test is about the running loop
        dev.enable()
        dev.timeout_s = 0.020
        with pytest.raises(DeviceTimeout, match=r"too old: the device had not applied command \d+, sent [0-9.]+ ms ago, more than the reply timeout 20 ms"):
            for _ in range(500):
                dev.read()
                dev.command([0.0, 0.0, 0.0, 0.0])
        assert dev.link_stats()["stale_echo"] == 1 and not dev.enabled
        dev.close()
    finally:
        emu.stop()


def test_hold_with_a_30ms_delay_stops_with_exit_1(params, tmp_path):
    """The issue's case end to end: ``munin hold`` with the device file's 20 ms reply timeout
    against a link that delays states by 30 ms exits 1, its log ending with zero currents."""
    from munin_cli import logs
    from test_udp_emulator import _home_record

    emu = DeviceEmulator(params, seed=8, watchdog_s=0.5, faults=Faults(delay_s=0.030)).start()
    try:
        _home_record(tmp_path, emu)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        p = subprocess.run([sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "hold", "--device", emu.url,
                            "--duration", "3", "--yes"], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    finally:
        emu.stop()
    assert p.returncode == 1, p.stderr
    assert "too old" in p.stderr or "no reply" in p.stderr, p.stderr
    [run_dir] = list((tmp_path / "runs").iterdir())
    r = logs.load_run(run_dir, warn_problems=False)
    assert r.meta["end_reason"] == "device_fault" and "too old" in r.meta["end_detail"]
    if len(r.samples):  # the first state after enabling is already too old: usually no row at all
        last = r.samples.iloc[-1]
        assert [last[f"i{j}_cmd_A"] for j in range(1, 5)] == [0.0] * 4 and [last[f"i{j}_A"] for j in range(1, 5)] == [0.0] * 4
        assert not last["enabled"]


def test_missed_deadlines_above_1_percent_are_warned_and_recorded(capsys):
    from munin_cli.session import _warn_missed_deadlines

    hw = {"timing": {"ticks": 1000, "missed_deadlines": 150}}
    _warn_missed_deadlines(hw, "udp://127.0.0.1:47000")
    assert hw["timing"]["missed_fraction"] == 0.15 and hw["timing"]["missed_warning"] is True
    err = capsys.readouterr().err
    assert err.startswith("munin: warning: udp://127.0.0.1:47000: 150 of 1000 ticks (15.0 %) were late, more than 1 %")
    hw = {"timing": {"ticks": 1000, "missed_deadlines": 10}}
    _warn_missed_deadlines(hw, "udp://x")
    assert hw["timing"]["missed_warning"] is False and capsys.readouterr().err == ""


def test_munin_hold_speaks_version_2_with_the_data_dirs_key(params, tmp_path):
    """The key file at <data-dir>/keys/munin.key is all it takes: ``munin hold`` (through the
    engine) authenticates every datagram, without the version 1 warning; run.toml records it."""
    from munin_cli import logs
    from test_udp_emulator import _home_record, relaxed_device_file

    keyfile = wire.key_path(tmp_path, params.name)
    keyfile.parent.mkdir(parents=True)
    keyfile.write_text(wire.new_key_text())
    os.chmod(keyfile, 0o600)
    emu = DeviceEmulator(params, seed=9, watchdog_s=0.2, key=wire.load_key(keyfile)).start()
    try:
        _home_record(tmp_path, emu)
        relaxed_device_file(tmp_path, 0.2)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        p = subprocess.run([sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "hold", "--device", emu.url,
                            "--duration", "1", "--yes"], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
        rep = emu.report()
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr
    assert "not authenticated" not in p.stderr
    [run_dir] = list((tmp_path / "runs").iterdir())
    link = logs.read_meta(run_dir)["hardware"]["link"]
    assert link["wire_version"] == 2 and link["dropped_by_reason"]["bad_auth"] == 0
    assert rep["wire_version"] == 2 and rep["counters"]["bad_auth"] == 0 and rep["counters"]["accepted"] > 900
