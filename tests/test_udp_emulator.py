"""The hardware path end to end on loopback: the emulator (in a thread of the test process)
serves the simulated Munin; hardware sessions run in a subprocess (``munin hold``), so that the
two 1 kHz loops do not share an interpreter.

Watchdog times: this machine is a shared 2-core VM whose processes stall for up to ~9 ms now
and then (measured with SCHED_FIFO on both sides), and for tens of ms when other jobs load it,
so sessions that must not be stopped by the device watchdog run with a 200 ms one; the
watchdog test itself uses the 5 ms default."""

from __future__ import annotations

import json
import re
import signal
import socket
import struct
import subprocess
import sys
import time
import tomllib
import zlib
from pathlib import Path

import numpy as np
import pytest

from munin_cli.device import wire
from munin_cli.device.emulator import DeviceEmulator, Faults
from munin_cli.device.homing import HomingRecord, save_homing
from munin_cli.device.udp_client import UdpDevice
from munin_cli.errors import InputError
from munin_cli.model.kinematics import inverse_jacobian
from munin_cli.model.params import load_device

REPO = Path(__file__).resolve().parents[1]
DEVICE_FILE = REPO / "data" / "devices" / "munin.toml"


@pytest.fixture(scope="module")
def params():
    return load_device(DEVICE_FILE)


def _emulator(params, **kw) -> DeviceEmulator:
    kw.setdefault("seed", 11)
    kw.setdefault("watchdog_s", 0.2)
    return DeviceEmulator(params, **kw).start()


def _home_record(data_dir: Path, emu: DeviceEmulator) -> None:
    save_homing(
        data_dir,
        HomingRecord(
            device=emu.params.name,
            address=f"{emu.address[0]}:{emu.address[1]}",
            boot_id=emu.boot_id,
            offsets_rad=tuple(float(v) for v in emu.expected_offsets_rad),
            counts_at_switch=(0, 0, 0, 0),
            switch_angle_rad=(0.0, 0.0, 0.0, 0.0),
            homed_utc="2026-01-01T00:00:00Z",
        ),
    )


def relaxed_device_file(data_dir: Path, reply_timeout_s: float = 0.2) -> Path:
    """``<data_dir>/devices/munin.toml`` (the device file commands look up first): the Munin's
    file with a longer reply timeout, for tests that are not about the 20 ms stop. This shared
    VM stalls a process now and then for tens of ms; a real-time host does not."""
    f = data_dir / "devices" / "munin.toml"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(DEVICE_FILE.read_text(encoding="utf-8") + f"\n[safety]\nreply_timeout_s = {reply_timeout_s}\n", encoding="utf-8")
    return f


def _hold(data_dir: Path, url: str, duration_s: float, *extra: str, reply_timeout_s: float | None = 0.2) -> subprocess.Popen:
    """``munin hold`` in a subprocess; ``reply_timeout_s=None`` keeps the device file's 20 ms."""
    if reply_timeout_s is not None:
        relaxed_device_file(data_dir, reply_timeout_s)
    cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(data_dir), "hold", "--device", url, "--duration", str(duration_s), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def _run_meta(data_dir: Path) -> dict:
    runs = sorted((data_dir / "runs").iterdir())
    assert len(runs) == 1
    return tomllib.loads((runs[0] / "run.toml").read_text()), runs[0]


def test_admittance_session_5s_against_the_emulator(params, tmp_path):
    emu = _emulator(params)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 5.0, "--yes", "--json")
        out, err = p.communicate(timeout=40)
    finally:
        emu.stop()
    assert p.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert res["end_reason"] == "completed" and res["n_samples"] == 5000
    meta, _ = _run_meta(tmp_path)
    assert meta["device"]["file"] == str(tmp_path / "devices" / "munin.toml")  # the relaxed reply timeout
    t = res["timing"]
    print(f"\nhost session timing: {t}\nlink: {res['link']}\nrealtime: {res.get('realtime')}")
    print(f"emulator timing: {emu.report()['timing']}")
    assert t["ticks"] == 5000
    # the device paces the loop: the mean period is the device's 1 ms (loose; no jitter claim)
    assert 0.0009 < t["period_mean_s"] < 0.0013
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "completed" and meta["n_samples"] == 5000
    assert meta["hardware"]["timing"]["ticks"] == 5000 and "jitter_p99_s" in meta["hardware"]["timing"]
    assert "lost" in meta["hardware"]["link"]
    import pandas as pd

    df = pd.read_parquet(run_dir / "samples")
    assert len(df) == 5000
    for col in ("period_s", "compute_s", "late", "p_hat_x_m", "w_ext_hat_x_N"):
        assert col in df.columns
    assert np.nanmedian(df["period_s"]) == pytest.approx(0.001, abs=3e-4)
    assert int(df["late"].sum()) == t["missed_deadlines"]
    # the handle was held: it stayed near where it started
    assert df["p_x_m"].abs().max() < 0.01 and df["p_y_m"].abs().max() < 0.01


def test_packet_loss_is_survived_and_counted(params, tmp_path):
    emu = _emulator(params, faults=Faults(loss=0.05), seed=12)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 2.0, "--yes", "--json")
        out, err = p.communicate(timeout=30)
    finally:
        emu.stop()
    assert p.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    link = res["link"]
    print(f"\nlink with 5% loss: {link}; emulator {emu.report()}")
    assert res["end_reason"] == "completed" and res["n_samples"] == 2000
    received = link["states_accepted"] + link["lost"]
    assert 0.025 < link["lost"] / received < 0.08
    assert link["commands_not_applied"] > 0.02 * link["commands_sent"]
    missing = emu.report()["commands_missing_seq"]
    assert 0.025 < missing / emu.counters.accepted < 0.08
    assert emu.watchdog_trips == 0


_PRELOAD_SCRIPT = r"""
import sys, time, numpy as np
from munin_cli.model.params import load_device
from munin_cli.device.udp_client import UdpDevice
params = load_device(sys.argv[1])
dev = UdpDevice(params, sys.argv[2], int(sys.argv[3]), offsets_rad=[float(v) for v in sys.argv[4].split(",")])
preload = np.array([float(v) for v in sys.argv[5].split(",")])
dev.enable()
n = 0
try:
    while n < 3000:
        s = dev.read()
        if s.status.watchdog or not s.status.enabled:
            print("watchdog" if s.status.watchdog else "disabled", s.t_s, flush=True)
            break
        dev.command(preload)
        n += 1
finally:
    dev.close()
"""


def test_watchdog_zeroes_the_currents_during_a_command_gap(params, tmp_path):
    # an internal preload (currents in the null space of J^T: no net wrench on the handle),
    # so the currents are clearly non-zero until the watchdog trips
    Jinv = inverse_jacobian(params.geometry, (0.0, 0.0, 0.0))
    _, _, vt = np.linalg.svd(Jinv.T)
    null = vt[-1] / np.max(np.abs(vt[-1]))
    assert np.allclose(Jinv.T @ null, 0.0, atol=1e-9)
    preload = 0.3 * null
    emu = _emulator(params, profile="ideal", watchdog_s=0.005, faults=Faults(command_gap=(0.8, 0.03)))
    try:
        p = subprocess.run(
            [
                sys.executable,
                "-c",
                _PRELOAD_SCRIPT,
                str(DEVICE_FILE),
                emu.address[0],
                str(emu.address[1]),
                ",".join(repr(float(v)) for v in emu.expected_offsets_rad),
                ",".join(repr(float(v)) for v in preload),
            ],
            capture_output=True,
            text=True,
            timeout=30,
            cwd=REPO,
        )
        time.sleep(0.05)
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("watchdog"), p.stdout
    n = emu.n_trace
    since, imax, enabled = emu.trace_since_cmd[:n], emu.trace_imax[:n], emu.trace_enabled[:n]
    starved = since > emu.watchdog_s
    assert emu.watchdog_trips >= 1 and starved.any()
    # the invariant: whenever no valid command came for longer than the watchdog time, the
    # applied currents are zero and the motors disabled
    assert np.all(imax[starved] == 0.0) and not enabled[starved].any()
    # and before the trip the preload was really applied
    first = int(np.argmax(emu.trace_watchdog[:n]))
    assert first > 0 and starved[first] and not starved[first - 1]
    assert imax[first - 1] == pytest.approx(0.3, rel=1e-6) and imax[first] == 0.0
    print(f"\nwatchdog tripped at device time {emu.trace_t[first]:.3f} s (gap injected at 0.800 s)")


def test_disconnect_stops_the_client_within_20ms(params, tmp_path):
    emu = _emulator(params, faults=Faults(disconnect_after_s=1.5), seed=13)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 20.0, "--yes", reply_timeout_s=None)  # the real 20 ms
        out, err = p.communicate(timeout=30)
        time.sleep(0.06)
        assert p.returncode == 1, err
        assert "no reply from udp://" in err and "for 20 ms" in err
        m = re.search(r"run stopped ([0-9.]+) ms after the last state", err)
        assert m, err
        silent_ms = float(m.group(1))
        print(f"\nclient stopped {silent_ms} ms after the last state")
        assert 20.0 <= silent_ms < 35.0  # 20 ms timeout plus scheduling latency on a shared VM
        # the link is down, so the device hears no disable: its watchdog zeroes the currents
        deadline = time.monotonic() + 2.0
        while emu.watchdog_trips == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert emu.link_down and emu.watchdog_trips == 1
        assert not emu.enabled and np.all(emu.applied_A == 0.0)
        n = emu.n_trace
        t = emu.trace_t[:n]
        down = int(np.argmax(emu.fault_time(t) >= 1.5))
        tripped = int(np.argmax(emu.trace_watchdog[:n]))
        assert tripped > down
        # currents zero no later than one watchdog time (plus a tick) after the last command
        assert t[tripped] - t[down] <= emu.watchdog_s + 0.0011
        assert np.all(emu.trace_imax[tripped:n] == 0.0)
    finally:
        emu.stop()
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "device_fault" and meta["exit_code"] == 1
    assert "no reply from udp://" in meta["end_detail"]
    import pandas as pd

    assert len(pd.read_parquet(run_dir / "samples")) == meta["n_samples"] > 200


def test_estop_disables_at_once_and_ends_the_run(params, tmp_path):
    emu = _emulator(params, faults=Faults(estop_at_s=1.2), seed=14)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 20.0, "--yes")
        out, err = p.communicate(timeout=30)
    finally:
        emu.stop()
    assert p.returncode == 1, err
    n = emu.n_trace
    t, en, imax = emu.trace_t[:n], emu.trace_enabled[:n], emu.trace_imax[:n]
    pressed = emu.fault_time(t) >= 1.2  # the same test as the emulator's
    # the device disables in the very tick the e-stop is pressed
    assert en[~pressed].any() and not en[pressed].any() and np.all(imax[pressed] == 0.0)
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "estop"
    import pandas as pd

    df = pd.read_parquet(run_dir / "samples")
    # the session stopped on the first state it received that showed the e-stop: exactly one
    # logged sample lies after the press (device time of a state is the end of the tick it
    # reports; after a stall the client takes the newest waiting state, so which tick that is
    # depends on scheduling, not on the session)
    t_press = emu.trace_t[np.argmax(pressed)]
    assert int(np.count_nonzero(df["t_s"].to_numpy() > t_press + 0.0005)) == 1, df["t_s"].iloc[-3:].tolist()
    assert not df["enabled"].iloc[-1] and df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1].abs().max() == 0.0


def _fuzz_datagrams(rng, good: bytes, n: int, replays: list[bytes]) -> list[tuple[str, bytes]]:
    out = []
    for k in range(n):
        kind = k % 6
        if kind == 0:
            out.append(("random", rng.bytes(int(rng.integers(0, 120)))))
        elif kind == 1:
            out.append(("truncated", good[: int(rng.integers(0, len(good)))]))
        elif kind == 2:
            body = b"XXXX" + good[4:-4]
            out.append(("magic", body + struct.pack("<I", zlib.crc32(body))))
        elif kind == 3:
            body = good[:4] + struct.pack("<H", int(rng.integers(2, 65535))) + good[6:-4]
            out.append(("version", body + struct.pack("<I", zlib.crc32(body))))
        elif kind == 4:
            b = bytearray(good)
            b[int(rng.integers(8, len(b) - 4))] ^= 1 << int(rng.integers(0, 8))
            out.append(("crc", bytes(b)))
        else:
            out.append(("replay", replays[int(rng.integers(0, len(replays)))]))
    return out


def test_fuzzed_datagrams_are_never_acted_on(params):
    rng = np.random.default_rng(5)
    emu = _emulator(params, seed=15)
    dev = UdpDevice(params, *emu.address, require_homing=False, realtime=False)
    foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign.bind(("127.0.0.1", 0))
    try:
        for _ in range(50):
            dev.read()
        # --- to the emulator: commands that would enable 2 A if they were acted on
        base_seq = dev._cmd_seq
        danger = [
            wire.encode_command(wire.Command(s, dev.session_id, wire.FLAG_ENABLE, (2.0, -2.0, 2.0, -2.0)))
            for s in range(1, base_seq + 1)
        ]
        good_cmd = danger[-1]
        fz = _fuzz_datagrams(rng, good_cmd, 10_000, danger)
        acc0 = emu.counters.accepted
        drop0 = emu.counters.dropped
        for i in range(0, len(fz), 40):
            for kind, data in fz[i : i + 40]:
                # replays come from the bound host's own socket (same sender, same session,
                # old sequence number); the rest from a foreign socket
                (dev._sock if kind == "replay" else foreign).sendto(data, emu.address)
            dev.read()
            dev.command([0.0] * 4)  # keeps the binding; motors stay disabled
        for _ in range(30):
            dev.read()
            dev.command([0.0] * 4)
        time.sleep(0.01)  # the last command in flight
        c = emu.counters
        print(f"\nemulator counters after fuzz: {c.as_dict()}")
        assert c.dropped - drop0 == 10_000
        assert c.accepted - acc0 == dev._cmd_seq - base_seq  # only the real client's commands
        assert c.old_seq >= 10_000 // 6 and c.bad_crc >= 10_000 // 6 and c.bad_version >= 10_000 // 6
        n = emu.n_trace
        assert not emu.trace_enabled[:n].any() and np.all(emu.trace_imax[:n] == 0.0)
        assert emu.error is None and emu._thread.is_alive()

        # --- to the client: states claiming an e-stop and absurd counts
        last = dev.seq_filter.last
        lies = [
            wire.encode_state(
                wire.State(
                    seq=max(1, last - int(k)),
                    device_time_ns=1,
                    boot_id=emu.boot_id,
                    counts=(10**9, -(10**9), 10**9, -(10**9)),
                    limits=0xF,
                    status=wire.STATUS_ESTOP | wire.STATUS_FAULT,
                    fault_code=1,
                    last_cmd_seq=0,
                    current_A=(2.5, 2.5, 2.5, 2.5),
                )
            )
            for k in range(0, 200)
        ]
        fz2 = _fuzz_datagrams(rng, lies[0], 10_000, lies)
        cc0 = dev.counters.as_dict()
        samples = []
        client_addr = dev._sock.getsockname()
        for i in range(0, len(fz2), 40):
            for kind, data in fz2[i : i + 40]:
                # replays are sent from the emulator's own socket (the right sender)
                (emu._sock if kind == "replay" else foreign).sendto(data, client_addr)
            samples.append(dev.read())
            dev.command([0.0] * 4)
        for _ in range(20):
            samples.append(dev.read())
            dev.command([0.0] * 4)
        cc = dev.counters.as_dict()
        print(f"client counters after fuzz: {cc}")
        assert cc["dropped"] - cc0["dropped"] == 10_000
        assert cc["old_seq"] - cc0["old_seq"] >= 10_000 // 6
        assert all(not s.status.estop and not s.status.fault for s in samples)
        assert all(np.all(np.abs(s.counts) < 20_000) for s in samples)
        assert emu.error is None and emu._thread.is_alive()
    finally:
        foreign.close()
        dev.close()
        emu.stop()


def test_sigint_during_a_hardware_session(params, tmp_path):
    emu = _emulator(params, seed=16)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 30.0, "--yes")
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not (emu.enabled and emu.ticks > 1500):
            time.sleep(0.05)
        assert emu.enabled, "the session did not start"
        time.sleep(0.7)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
        time.sleep(0.05)
        assert p.returncode == 130, err
        # the client disabled the motors itself (no watchdog needed) and released the device
        assert not emu.enabled and np.all(emu.applied_A == 0.0)
        assert emu.watchdog_trips == 0 and emu.bound is None
    finally:
        emu.stop()
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "interrupted" and meta["exit_code"] == 130
    import pandas as pd

    df = pd.read_parquet(run_dir / "samples")
    assert len(df) == meta["n_samples"] > 500
    assert df[["i1_A", "i2_A", "i3_A", "i4_A"]].iloc[-1].abs().max() < 2.5


def test_emulator_refuses_non_loopback_bind(params):
    with pytest.raises(InputError, match="loopback"):
        DeviceEmulator(params, bind=("0.0.0.0", 0))
    from munin_cli.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["emulate-device", "--bind", "0.0.0.0:0", "--duration", "0.1"])
    assert exc.value.code == 2


def test_duplicates_and_delay_are_counted_and_survived(params, tmp_path):
    emu = _emulator(params, faults=Faults(duplicate=0.1, delay_s=0.002), seed=17)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 1.5, "--yes", "--json")
        out, err = p.communicate(timeout=30)
    finally:
        emu.stop()
    assert p.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    link = res["link"]
    print(f"\nlink with 10% duplicates and 2 ms delay: {link}")
    assert res["end_reason"] == "completed" and res["n_samples"] == 1500
    # a duplicate is either dropped as old (seen after its original) or skipped as stale
    assert 0.05 < (link["duplicates"] + link["stale"]) / res["n_samples"]
    assert link["dropped_by_reason"]["old_seq"] == link["late"] >= link["duplicates"] > 0


def test_encoder_glitch_stops_the_session(params, tmp_path):
    emu = _emulator(params, faults=Faults(glitch_at_s=1.0), seed=18)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 20.0, "--yes")
        out, err = p.communicate(timeout=30)
        time.sleep(0.05)
        assert not emu.enabled and np.all(emu.applied_A == 0.0) and emu.watchdog_trips == 0
    finally:
        emu.stop()
    assert p.returncode == 1, err
    meta, _ = _run_meta(tmp_path)
    # 500 counts in one tick: a joint speed far above the limit, or angles that do not assemble
    assert meta["end_reason"] in ("overspeed", "pose_invalid"), meta["end_reason"]


def test_offsets_that_contradict_the_limit_switches_are_refused(params, tmp_path):
    from munin_cli.device.udp_client import NotHomed

    emu = _emulator(params, seed=19)
    try:
        _home_record(tmp_path, emu)
        good = UdpDevice(params, *emu.address, data_dir=tmp_path, realtime=False)
        assert good.homed
        good.enable()  # the switches agree with the true offsets
        good.close()
        # offsets 0.9 rad off on leg 1: its homed angle lies past its switch, which is open
        bad = list(emu.expected_offsets_rad)
        bad[0] += 0.9
        save_homing(
            tmp_path,
            HomingRecord("munin", f"{emu.address[0]}:{emu.address[1]}", emu.boot_id, tuple(bad), (0, 0, 0, 0), (0.0,) * 4, "2026-01-01T00:00:00Z"),
        )
        dev = UdpDevice(params, *emu.address, data_dir=tmp_path, realtime=False)
        with pytest.raises(NotHomed, match="disagree"):
            dev.enable()
        dev.close()
        time.sleep(0.01)
        assert not emu.enabled
    finally:
        emu.stop()


def test_confirmation_before_enabling_hardware(params):
    import io

    from munin_cli.commands.common import DeviceSpec
    from munin_cli.device.factory import confirm_enable, open_device, session_extras
    from munin_cli.errors import SafetyStop

    class Tty(io.StringIO):
        def isatty(self):
            return True

    class Hw:
        lockstep = False
        url = "udp://127.0.0.1:1"

    confirm_enable(Hw(), yes=True)  # --yes: no question
    with pytest.raises(InputError, match="--yes"):
        confirm_enable(Hw(), yes=False, stream=io.StringIO("y\n"))  # no terminal
    with pytest.raises(SafetyStop, match="not confirmed"):
        confirm_enable(Hw(), yes=False, stream=Tty("n\n"))
    confirm_enable(Hw(), yes=False, stream=Tty("yes\n"))
    sim = open_device(DeviceSpec(backend="sim", params=params), profile="ideal")
    confirm_enable(sim, yes=False)  # the simulator needs no confirmation
    assert session_extras(sim)["pacer"] is None and sim.lockstep
    emu = _emulator(params, seed=20)
    try:
        dev = open_device(DeviceSpec(backend="udp", params=params, host=emu.address[0], port=emu.address[1]), data_dir=Path("/nonexistent"))
        ex = session_extras(dev)
        assert type(ex["pacer"]).__name__ == "DevicePaced"
        wrapped = ex["wrap"](sim_controller := type("C", (), {"columns": ("a",), "step": lambda s, x: None, "log_values": lambda s: (1.0,)})())
        assert wrapped.columns == ("a", "period_s", "compute_s", "late") and sim_controller is wrapped.controller
        dev.close()
    finally:
        emu.stop()


def test_a_diverged_simulation_becomes_a_latched_device_fault(params):
    from munin_cli.errors import MuninError

    emu = _emulator(params, seed=21)
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, realtime=False)
    try:
        dev.enable()
        orig = emu.sim.command

        def breaking(currents):
            raise MuninError("simulation diverged (test)")

        emu.sim.command = breaking
        for _ in range(200):
            s = dev.read()
            if s.status.fault:
                break
            dev.command([0.0] * 4)
        assert s.status.fault and not s.status.enabled and np.all(s.currents_A == 0.0)
        assert emu.error is None and emu._thread.is_alive() and emu.fault_code == wire.FAULT_SIMULATION
        emu.sim.command = orig
        with pytest.raises(Exception, match="fault"):
            dev.enable()
    finally:
        dev.close()
        emu.stop()


def test_any_session_on_the_udp_device_records_its_timing_in_run_toml(params, tmp_path):
    from munin_cli.device.factory import session_extras
    from munin_cli.session import ConstantCurrents, run_session, start_run

    emu = _emulator(params, seed=22)
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad)
    try:
        extras = session_extras(dev)
        ctl = extras["wrap"](ConstantCurrents([0.0, 0.0, 0.0, 0.0]))
        writer = start_run(tmp_path / "runs", "test", dev, ctl)
        res = run_session(dev, ctl, duration_s=0.3, writer=writer, pacer=extras["pacer"])
    finally:
        dev.close()
        emu.stop()
    assert res.end_reason == "completed" and res.n_ticks == 300
    meta = tomllib.loads((writer.run_dir / "run.toml").read_text())
    hw = meta["hardware"]
    assert hw["timing"]["ticks"] == 300 and hw["boot_id"] == emu.boot_id
    assert hw["link"]["states_accepted"] >= 300 and "sched_fifo" in hw["realtime"]


def test_reply_timeout_comes_from_the_device_file_and_is_validated(params, tmp_path):
    from munin_cli.device.factory import reply_timeout_s

    assert reply_timeout_s(params) == 0.020  # the default: 20 ms
    assert reply_timeout_s(load_device(relaxed_device_file(tmp_path, 0.15))) == 0.15
    f = tmp_path / "bad.toml"
    f.write_text(DEVICE_FILE.read_text(encoding="utf-8") + "\n[safety]\nreply_timeout_s = 5.0\n", encoding="utf-8")
    with pytest.raises(InputError, match="safety.reply_timeout_s"):
        reply_timeout_s(load_device(f))
