"""The hardware path end to end on loopback: the emulator (in a thread of the test process)
serves the simulated Munin; hardware sessions run in a subprocess (``munin hold``), so that the
two 1 kHz loops do not share an interpreter.

These tests must pass on a shared 2-core machine, also with another process keeping one core
busy (benchmarks/rt_repeat.py runs them 20 times in a row, with and without such a hog). So:

- they assert the safety behaviour (stops, zero currents, motors disabled, what is logged)
  with margins such a machine meets; the real-time figures (jitter, missed deadlines) are
  printed (``RT-FIGURES`` lines, collected by rt_repeat), not asserted;
- the emulator's loop takes what the OS offers (``DeviceEmulator``'s default: SCHED_FIFO for
  its thread, gc paused, memory locked), as ``munin emulate-device`` does; at normal priority
  a loaded machine preempts it for tens of ms;
- the emulator waits for a host that stalled (``wait_for_host``, its default unless a link
  fault is injected): the host is then never handed a device that ran on for 100 ms with the
  last currents, and never skips a state (the encoder glitch is one state);
- watchdog and reply-timeout limits: this VM stalls a process for up to ~9 ms now and then
  (measured with SCHED_FIFO on both sides), for tens of ms when other jobs load it, and in the
  20-run repeats beside other developers' test runs now and then for 100 to 250 ms; so
  sessions that must not be stopped by the device watchdog run with a 1 s one and a 1 s reply
  timeout (the largest the device file allows); the tests of those stops use the real 5 ms /
  20 ms (or 50 ms with an injected 200 ms gap);
- injected fault times count from the first enable (the host's set-up, 0.1-0.3 s here and more
  under load, does not eat into them), and what the emulator does after the host left is
  polled for, not slept on."""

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
#: watchdog and reply timeout [s] of the tests that are not about them (module docstring)
RELAXED_S = 1.0


@pytest.fixture(scope="module")
def params():
    return load_device(DEVICE_FILE)


def _emulator(params, **kw) -> DeviceEmulator:
    kw.setdefault("seed", 11)
    kw.setdefault("watchdog_s", RELAXED_S)  # not a test of the watchdog unless given (see above)
    return DeviceEmulator(params, **kw).start()


def emulator_info(emu: DeviceEmulator) -> str:
    """The emulator's side of a failed session, for the failure message: its loop timing,
    skipped releases, watchdog trips and the longest gap between commands, holds for the host."""
    rep = emu.report()
    keys = ("ticks", "skipped_releases", "watchdog_s", "watchdog_trips", "watchdog_events", "max_command_gap_s", "wait_for_host",
            "held_ticks", "held_max_s", "hold_timeouts", "timing")
    return f"\nemulator: { {k: rep.get(k) for k in keys} }"


def print_rt_figures(source: str, timing: dict, link: dict | None = None) -> None:
    """One ``RT-FIGURES {json}`` line (benchmarks/rt_repeat.py collects them): jitter p99 / max
    and the missed-deadline fraction of a loop. Reported, not asserted."""
    ticks = int(timing.get("ticks", 0) or 0)
    fig = {
        "source": source,
        "ticks": ticks,
        "jitter_p99_s": timing.get("jitter_p99_s"),
        "jitter_max_s": timing.get("jitter_max_s"),
        "missed_fraction": timing.get("missed_deadlines", 0) / ticks if ticks else None,
    }
    if link:
        fig["stale"] = link.get("stale")
        fig["lost"] = link.get("lost")
    print("\nRT-FIGURES " + json.dumps(fig))


def wait_until(cond, timeout_s: float = 5.0) -> bool:
    """Poll ``cond()`` until it is true or ``timeout_s`` passed (what the emulator does after
    the host left: its loop may be a few ms late on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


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


def relaxed_device_file(data_dir: Path, reply_timeout_s: float = RELAXED_S) -> Path:
    """``<data_dir>/devices/munin.toml`` (the device file commands look up first): the Munin's
    file with a longer reply timeout, for tests that are not about the 20 ms stop. This shared
    VM stalls a process now and then for tens, once in a while 100-250 ms; a real-time host
    does not."""
    f = data_dir / "devices" / "munin.toml"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(DEVICE_FILE.read_text(encoding="utf-8") + f"\n[safety]\nreply_timeout_s = {reply_timeout_s}\n", encoding="utf-8")
    return f


def _hold(data_dir: Path, url: str, duration_s: float, *extra: str, reply_timeout_s: float | None = RELAXED_S) -> subprocess.Popen:
    """``munin hold`` in a subprocess; ``reply_timeout_s=None`` keeps the device file's 20 ms."""
    if reply_timeout_s is not None:
        relaxed_device_file(data_dir, reply_timeout_s)
    cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(data_dir), "hold", "--device", url, "--duration", str(duration_s), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def _hold_session(params, data_dir: Path, duration_s: float, *extra: str, timeout: float = 60, **emulator_kw):
    """An emulator (:func:`_emulator` with ``emulator_kw``), a homing record for it, one `munin
    hold` of ``duration_s`` against it (``extra``: its options) until it ends, the emulator
    stopped; returns ``(process, stdout, stderr, emulator)``."""
    emu = _emulator(params, **emulator_kw)
    try:
        _home_record(data_dir, emu)
        p = _hold(data_dir, emu.url, duration_s, *extra)
        out, err = p.communicate(timeout=timeout)
    finally:
        emu.stop()
    return p, out, err, emu


def _run_meta(data_dir: Path) -> dict:
    runs = sorted((data_dir / "runs").iterdir())
    assert len(runs) == 1
    return tomllib.loads((runs[0] / "run.toml").read_text()), runs[0]


def test_admittance_session_5s_against_the_emulator(params, tmp_path):
    p, out, err, emu = _hold_session(params, tmp_path, 5.0, "--yes", "--json", timeout=40)
    assert p.returncode == 0, err + emulator_info(emu)
    res = json.loads(out.strip().splitlines()[-1])
    assert res["end_reason"] == "completed" and res["n_samples"] == 5000
    meta, _ = _run_meta(tmp_path)
    assert meta["device"]["file"] == str(tmp_path / "devices" / "munin.toml")  # the relaxed reply timeout
    t = res["timing"]
    print(f"\nhost session timing: {t}\nlink: {res['link']}\nrealtime: {res.get('realtime')}")
    print(f"emulator timing: {emu.report()['timing']}")
    print_rt_figures("munin hold 5 s (host loop)", t, res["link"])
    print_rt_figures("emulator loop (hold 5 s)", emu.report()["timing"])
    assert t["ticks"] == 5000
    # the device paces the loop: the host never runs faster than the device's 1 ms (the upper
    # bound only catches a broken loop; how late it got is a figure, not a claim)
    assert 0.0009 < t["period_mean_s"] < 0.002
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "completed" and meta["n_samples"] == 5000
    assert meta["hardware"]["timing"]["ticks"] == 5000 and "jitter_p99_s" in meta["hardware"]["timing"]
    assert "lost" in meta["hardware"]["link"]
    # what the host loop got is recorded: priority, CPU, memory lock, gc, GIL switch interval, wait
    rt = meta["hardware"]["realtime"]
    for key in ("sched_fifo", "cpu_affinity", "memory_locked", "gc_disabled", "switch_interval_s", "wait", "notes"):
        assert key in rt, key
    assert rt["gc_disabled"] and rt["wait"].startswith("device-paced")
    assert rt["sched_fifo"] or "SCHED_FIFO not available" in rt["notes"]
    assert rt["memory_locked"] or "memory not locked" in rt["notes"]
    # the verdict: printed with its thresholds, recorded, and the pure function's on these figures
    from munin_cli.device.realtime import fitness_verdict

    v = res["fitness"]
    assert v["fit"] == fitness_verdict(t).fit and v["failed"] == fitness_verdict(t).failed
    assert meta["hardware"]["fitness"]["fit"] == v["fit"]
    assert f"hold: fit for hardware sessions: {'yes' if v['fit'] else 'NO'} (jitter p99 " in err
    assert "[limit 250]" in err and "[limit 2000]" in err and "[limit 1 %]" in err
    assert ("missed their deadline" in err) == (v["missed_fraction"] > 0.01)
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
    p, out, err, emu = _hold_session(params, tmp_path, 2.0, "--yes", "--json", timeout=30, faults=Faults(loss=0.05), seed=12)
    assert p.returncode == 0, err + emulator_info(emu)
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
    # a lost state makes a 2 ms period, a missed deadline: with 5 % of them lost, more than 1 %
    # of the ticks are late, which `munin hold` warns about and judges unfit
    assert res["fitness"]["missed_fraction"] > 0.01 and not res["fitness"]["fit"]
    assert "hold: fit for hardware sessions: NO" in err and "missed their deadline, more than 1 %" in err, err


_PRELOAD_SCRIPT = r"""
import sys, time, numpy as np
from munin_cli.model.params import load_device
from munin_cli.device.udp_client import UdpDevice
params = load_device(sys.argv[1])
# no start-up ramp: the full preload from the first tick, whenever the watchdog trips; a 1 s
# reply timeout: this is a test of the device's watchdog, not of the host's 20 ms stop
dev = UdpDevice(params, sys.argv[2], int(sys.argv[3]), offsets_rad=[float(v) for v in sys.argv[4].split(",")], ramp_s=0.0,
                timeout_s=1.0)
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
    # the real 5 ms watchdog; commands stop reaching the device for 30 ms, 0.4 s after enable
    emu = _emulator(params, profile="ideal", watchdog_s=0.005, faults=Faults(command_gap=(0.4, 0.03)))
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
            timeout=60,
            cwd=REPO,
        )
        wait_until(lambda: emu.bound is None, 2.0)  # the client's release arrived
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr + emulator_info(emu)
    assert p.stdout.startswith("watchdog"), p.stdout + emulator_info(emu)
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
    # (a stall of this machine longer than 5 ms before the injected gap trips it just the same:
    # that is the watchdog doing its job, and the invariant above is what is tested)
    t_gap = emu.t_first_enable_s + 0.4
    print(f"\nwatchdog tripped at device time {emu.trace_t[first]:.3f} s (gap injected at {t_gap:.3f} s); events {emu.watchdog_events}")


def _stopped_before(run_dir: Path, t_dev_s: float) -> bool:
    """Did the run's last logged sample come before device time ``t_dev_s``?"""
    import pandas as pd

    df = pd.read_parquet(run_dir / "samples", columns=["t_s"])
    return len(df) == 0 or float(df["t_s"].iloc[-1]) < t_dev_s - 0.002


def test_disconnect_stops_the_client_within_20ms(params, tmp_path):
    # link down 1 s into the session; a 200 ms watchdog, shorter than the 0.5 s after which an
    # unheard host is released (the emulator's wait for a stalled host is off with link
    # faults). Until the link goes down the real 20 ms reply timeout is exposed to this
    # machine's stalls: a session it stopped before then (rightly: a stall of the host longer
    # than 20 ms) did not meet the scenario, which is then run again (at most 3 times)
    for attempt in range(3):
        d = tmp_path / f"attempt{attempt}"
        emu = _emulator(params, faults=Faults(disconnect_after_s=1.0), seed=13, watchdog_s=0.2)
        try:
            _home_record(d, emu)
            p = _hold(d, emu.url, 20.0, "--yes", reply_timeout_s=None)  # the real 20 ms
            out, err = p.communicate(timeout=60)
            assert p.returncode == 1, err + emulator_info(emu)
            _, run_dir = _run_meta(d)
            if _stopped_before(run_dir, emu.t_first_enable_s + 1.0):
                print(f"\nattempt {attempt + 1}: stopped before the link went down (this machine stalled): {err.strip().splitlines()[-1]}")
                continue
            assert "no reply from udp://" in err and "for 20 ms" in err, err
            # the message says what to check, naming the device-file key
            assert "safety.reply_timeout_s" in err and "real-time setup" in err, err
            m = re.search(r"run stopped ([0-9.]+) ms after the last state", err)
            assert m, err
            silent_ms = float(m.group(1))
            print(f"\nclient stopped {silent_ms} ms after the last state")
            assert 20.0 <= silent_ms < 35.0  # 20 ms timeout plus scheduling latency on a shared VM
            # the link is down, so the device hears no disable: its watchdog zeroes the currents
            wait_until(lambda: emu.watchdog_trips > 0, 5.0)
            assert emu.link_down and emu.watchdog_trips == 1, emulator_info(emu)
            assert not emu.enabled and np.all(emu.applied_A == 0.0)
            n = emu.n_trace
            t = emu.trace_t[:n]
            down = int(np.argmax(emu.fault_time(t) >= 1.0))
            tripped = int(np.argmax(emu.trace_watchdog[:n]))
            assert tripped > down
            # currents zero no later than one watchdog time (plus a tick) after the last command
            assert t[tripped] - t[down] <= emu.watchdog_s + 0.0011
            assert np.all(emu.trace_imax[tripped:n] == 0.0)
            break
        finally:
            emu.stop()
    else:
        pytest.fail("three sessions in a row were stopped by this machine's stalls before the link went down")
    meta, run_dir = _run_meta(d)
    assert meta["end_reason"] == "device_fault" and meta["exit_code"] == 1
    assert "no reply from udp://" in meta["end_detail"]
    import pandas as pd

    assert len(pd.read_parquet(run_dir / "samples")) == meta["n_samples"] > 200


def test_estop_disables_at_once_and_ends_the_run(params, tmp_path):
    p, out, err, emu = _hold_session(params, tmp_path, 20.0, "--yes", faults=Faults(estop_at_s=1.0), seed=14)  # 1 s into the session
    assert p.returncode == 1, err + emulator_info(emu)
    n = emu.n_trace
    t, en, imax = emu.trace_t[:n], emu.trace_enabled[:n], emu.trace_imax[:n]
    pressed = emu.fault_time(t) >= 1.0  # the same test as the emulator's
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
    # a relaxed reply timeout: this test sends 40 datagrams between reads from Python, and is
    # not about the 20 ms stop
    dev = UdpDevice(params, *emu.address, require_homing=False, realtime=False, timeout_s=RELAXED_S)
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
        # the last command in flight: the emulator's next tick takes it
        wait_until(lambda: emu.counters.accepted - acc0 >= dev._cmd_seq - base_seq, 2.0)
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
        wait_until(lambda: emu.enabled and emu.ticks > 1500, 30.0)
        assert emu.enabled, "the session did not start"
        time.sleep(0.7)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
        wait_until(lambda: emu.bound is None and not emu.enabled, 2.0)  # the release reached the device
        assert p.returncode == 130, err + emulator_info(emu)
        # the client disabled the motors itself (no watchdog needed) and released the device
        assert not emu.enabled and np.all(emu.applied_A == 0.0)
        assert emu.watchdog_trips == 0 and emu.bound is None
    finally:
        emu.stop()
    meta, run_dir = _run_meta(tmp_path)
    assert meta["end_reason"] == "interrupted" and meta["exit_code"] == 130
    # the timing report, then the one interrupt line of every command (it ended on the report)
    assert err.strip().splitlines()[-1] == (f"munin: interrupted: hold stopped after {meta['n_samples']} samples, saved in {run_dir} "
                                            "(end reason interrupted); the motors are disabled"), err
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
    # the scenario needs a host that keeps its 1 kHz loop: a session that a stall of this
    # machine longer than the relaxed 1 s reply timeout stopped (two test suites at once on 2
    # cores: the client's period jitter reached 0.8 s) did not meet it, and is run again
    for attempt in range(3):
        d = tmp_path / f"attempt{attempt}"
        p, out, err, emu = _hold_session(params, d, 1.5, "--yes", "--json", faults=Faults(duplicate=0.1, delay_s=0.002), seed=17)
        if p.returncode == 1 and "no reply from udp://" in err and "for 1000 ms" in err:
            print(f"\nattempt {attempt + 1}: this machine stalled the host for over 1 s: {err.strip().splitlines()[-1][:160]}")
            continue
        break
    assert p.returncode == 0, err + emulator_info(emu)
    res = json.loads(out.strip().splitlines()[-1])
    link = res["link"]
    print(f"\nlink with 10% duplicates and 2 ms delay: {link}")
    assert res["end_reason"] == "completed" and res["n_samples"] == 1500
    # a duplicate is either dropped as old (seen after its original) or skipped as stale
    assert 0.05 < (link["duplicates"] + link["stale"]) / res["n_samples"]
    assert link["dropped_by_reason"]["old_seq"] == link["late"] >= link["duplicates"] > 0


def test_encoder_glitch_stops_the_session(params, tmp_path):
    emu = _emulator(params, faults=Faults(glitch_at_s=1.0), seed=18)  # 1 s into the session
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 20.0, "--yes")
        out, err = p.communicate(timeout=60)
        wait_until(lambda: emu.bound is None, 2.0)  # the host's disable and release arrived
        assert not emu.enabled and np.all(emu.applied_A == 0.0) and emu.watchdog_trips == 0
    finally:
        emu.stop()
    assert p.returncode == 1, err + emulator_info(emu)
    meta, _ = _run_meta(tmp_path)
    # 500 counts in one tick: a joint speed far above the limit, or angles that do not assemble
    assert meta["end_reason"] in ("overspeed", "pose_invalid"), meta["end_reason"]


def test_offsets_that_contradict_the_limit_switches_are_refused(params, tmp_path):
    from munin_cli.device.udp_client import NotHomed

    emu = _emulator(params, seed=19)
    try:
        _home_record(tmp_path, emu)
        good = UdpDevice(params, *emu.address, data_dir=tmp_path, realtime=False, timeout_s=RELAXED_S)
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
        dev = UdpDevice(params, *emu.address, data_dir=tmp_path, realtime=False, timeout_s=RELAXED_S)
        with pytest.raises(NotHomed, match="disagree"):
            dev.enable()
        dev.close()
        wait_until(lambda: not emu.enabled, 2.0)  # the good client's disable arrived
        assert not emu.enabled
    finally:
        emu.stop()


def test_confirmation_before_enabling_hardware(params):
    import io

    from munin_cli.device.factory import confirm_enable, session_extras
    from munin_cli.engine import open_device
    from munin_cli.errors import Declined
    from munin_cli.plan import ConstantPlan, DevicePlan, RunPlan, device_plan_fields

    def plan(**dev):
        return RunPlan(protocol="t", name="t", device=DevicePlan(**{**device_plan_fields(params), **dev}),
                       controller=ConstantPlan((0.0, 0.0, 0.0, 0.0)), duration_s=0.1)

    class Tty(io.StringIO):
        def isatty(self):
            return True

    class Hw:
        lockstep = False
        url = "udp://127.0.0.1:1"

    confirm_enable(Hw(), yes=True)  # --yes: no question
    with pytest.raises(InputError, match="^yes: about to"):
        confirm_enable(Hw(), yes=False, stream=io.StringIO("y\n"))  # no terminal
    with pytest.raises(Declined, match="not confirmed"):  # the operator's no: exit 130, as friction's
        confirm_enable(Hw(), yes=False, stream=Tty("n\n"))
    confirm_enable(Hw(), yes=False, stream=Tty("yes\n"))
    sim, _ = open_device(plan(profile="ideal"), params, None)
    confirm_enable(sim, yes=False)  # the simulator needs no confirmation
    assert session_extras(sim)["pacer"] is None and sim.lockstep
    emu = _emulator(params, seed=20)
    try:
        dev, _ = open_device(plan(backend="udp", address=f"{emu.address[0]}:{emu.address[1]}"), params, Path("/nonexistent"))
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
    said: list[str] = []
    emu.on_fault = said.append  # (`munin emulate-device` says it on stderr: the host reads only 'device fault latched')
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, realtime=False, timeout_s=RELAXED_S)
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
        assert said == ["simulation diverged (test)"]  # once, with its cause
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
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, timeout_s=RELAXED_S)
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
    assert hw["link"]["states_accepted"] >= 300 and "sched_fifo" in hw["realtime"] and "memory_locked" in hw["realtime"]


def test_a_hardware_run_toml_has_no_simulator_section_or_seed(params, tmp_path):
    """docs/logs.md: `seed` is the simulator's (absent on hardware) and `[sim]` is simulator
    only; the link's address and boot id are under `[hardware]`. The engine passes every plan's
    seed (0 for a udp plan) to start_run, which wrote it, and the UDP device's address, boot id
    and homed flag under `[sim]`."""
    from munin_cli.device.factory import session_extras
    from munin_cli.session import ConstantCurrents, run_session, start_run

    emu = _emulator(params, seed=23)
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, timeout_s=RELAXED_S)
    try:
        extras = session_extras(dev)
        ctl = extras["wrap"](ConstantCurrents([0.0, 0.0, 0.0, 0.0]))
        writer = start_run(tmp_path / "runs", "test", dev, ctl, seed=0)
        run_session(dev, ctl, duration_s=0.05, writer=writer, pacer=extras["pacer"])
    finally:
        dev.close()
        emu.stop()
    meta = tomllib.loads((writer.run_dir / "run.toml").read_text())
    assert meta["device"]["backend"] == "hardware"
    assert "sim" not in meta and "seed" not in meta
    assert meta["hardware"]["address"] == f"{emu.address[0]}:{emu.address[1]}" and meta["hardware"]["boot_id"] == emu.boot_id


def test_reply_timeout_comes_from_the_device_file_and_is_validated(params, tmp_path):
    from munin_cli.device.factory import reply_timeout_s

    assert reply_timeout_s(params) == 0.020  # the default: 20 ms
    assert reply_timeout_s(load_device(relaxed_device_file(tmp_path, 0.15))) == 0.15
    f = tmp_path / "bad.toml"
    f.write_text(DEVICE_FILE.read_text(encoding="utf-8") + "\n[safety]\nreply_timeout_s = 5.0\n", encoding="utf-8")
    with pytest.raises(InputError, match="safety.reply_timeout_s"):
        reply_timeout_s(load_device(f))


# ----------------------------------------------------------------------------- real time
def test_fitness_verdict_on_known_figures():
    """The verdict of `munin hold` as a pure function: fit iff jitter p99 <= 250 us, jitter max
    <= 2 ms and missed deadlines <= 1 %; a warning above 1 % missed; advice for what is missing."""
    from munin_cli.device.realtime import FIT_THRESHOLDS, fitness_lines, fitness_verdict

    assert FIT_THRESHOLDS == {"jitter_p99_s": 250e-6, "jitter_max_s": 2e-3, "missed_fraction": 0.01}
    good_rt = {"sched_fifo": True, "cpu_affinity": 1, "cpu_isolated": True, "memory_locked": True, "gc_disabled": True}
    good_sys = {"cpus": 4, "isolated_cpus": [3], "governors": ["performance"], "rt_kernel": True, "virtual_machine": False,
                "load_1min": 1.2, "root": False}
    # a real-time host: fit, nothing to say; exactly at the thresholds is still fit
    ok = fitness_verdict({"ticks": 10000, "jitter_p99_s": 40e-6, "jitter_max_s": 300e-6, "missed_deadlines": 0}, good_rt, good_sys)
    assert ok.fit and ok.failed == [] and ok.warnings == [] and ok.advice == []
    # a session the device's watchdog stopped is never fit, and the verdict line says why
    wd = fitness_verdict({"ticks": 10000, "jitter_p99_s": 40e-6, "jitter_max_s": 300e-6, "missed_deadlines": 0}, good_rt, good_sys,
                         watchdog_stop=True)
    assert not wd.fit and len(wd.failed) == 1 and "watchdog stopped the session" in wd.failed[0]
    assert "fit for hardware sessions: NO" in wd.lines()[0] and "watchdog stopped the session" in wd.lines()[0]
    edge = fitness_verdict({"ticks": 10000, "jitter_p99_s": 250e-6, "jitter_max_s": 2e-3, "missed_deadlines": 100}, good_rt, good_sys)
    assert edge.fit and edge.warnings == [] and edge.figures["missed_fraction"] == pytest.approx(0.01)
    # one more late tick than 1 %: unfit and warned
    over = fitness_verdict({"ticks": 10000, "jitter_p99_s": 100e-6, "jitter_max_s": 1e-3, "missed_deadlines": 101}, good_rt, good_sys)
    assert not over.fit and len(over.failed) == 1 and "missed deadlines 1.01 % > 1 %" in over.failed[0]
    assert len(over.warnings) == 1 and "101 of 10000 ticks (1.0 %)" in over.warnings[0] and "more than 1 %" in over.warnings[0]
    # this VM as measured (docs/hardware.md): every figure fails, and the advice names the fixes
    vm = fitness_verdict(
        {"ticks": 5000, "jitter_p99_s": 1.08e-3, "jitter_max_s": 4.4e-3, "missed_deadlines": 115},
        {"sched_fifo": False, "cpu_affinity": -1, "cpu_isolated": False, "memory_locked": False, "gc_disabled": True},
        {"cpus": 2, "isolated_cpus": [], "governors": ["powersave"], "rt_kernel": False, "virtual_machine": True, "load_1min": 3.6,
         "root": False},
    )
    assert not vm.fit
    assert vm.failed == ["period jitter p99 1080 us > 250 us", "period jitter max 4400 us > 2000 us", "missed deadlines 2.30 % > 1 %"]
    assert "115 of 5000 ticks (2.3 %)" in vm.warnings[0]
    text = " | ".join(vm.advice)
    for what in ("SCHED_FIFO", "rtprio", "isolcpus", "performance", "ulimit -l", "PREEMPT_RT", "virtual machine", "load average 3.6 on 2 CPUs"):
        assert what in text, what
    assert "as root" in text  # not root: run as root or set an rtprio limit
    as_root = fitness_verdict({"ticks": 1, "jitter_p99_s": 0.0, "jitter_max_s": 0.0, "missed_deadlines": 0}, {"sched_fifo": False}, {"root": True})
    assert "CAP_SYS_NICE" in as_root.advice[0]
    # no ticks: no verdict but unfit
    none = fitness_verdict({"ticks": 0, "jitter_p99_s": float("nan"), "jitter_max_s": float("nan"), "missed_deadlines": 0})
    assert not none.fit and "no ticks" in none.warnings[0]
    # the printed form: thresholds on the first line, then warnings and advice
    lines = fitness_lines(vm.as_dict(), "hold: ")
    assert lines[0] == (
        "hold: fit for hardware sessions: NO (jitter p99 1080 us [limit 250], max 4400 us [limit 2000], missed deadlines 2.30 % "
        "[limit 1 %] over 5000 ticks)"
    )
    assert lines[1].startswith("hold: warning: 115 of 5000") and lines[2] == "hold: to improve the timing:"
    assert all(line.startswith("hold:   - ") for line in lines[3:]) and len(lines) == 3 + len(vm.advice)
    assert fitness_lines(ok.as_dict()) == [
        "fit for hardware sessions: yes (jitter p99 40 us [limit 250], max 300 us [limit 2000], missed deadlines 0.00 % [limit 1 %] "
        "over 10000 ticks)"
    ]


def _vm_locked_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return -1


def test_realtime_context_takes_what_it_can_and_restores_everything():
    import gc
    import os
    import threading

    from munin_cli.device import realtime as rtm

    assert rtm.parse_cpu_list("1,3-5") == [1, 3, 4, 5] and rtm.parse_cpu_list("") == []
    old_si, gc_was = sys.getswitchinterval(), gc.isenabled()
    old_policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    old_aff = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    ev = threading.Event()
    helper = threading.Thread(target=ev.wait, daemon=True)  # stands in for the log writer
    helper.start()
    helper_aff = os.sched_getaffinity(helper.native_id) if old_aff is not None else None
    try:
        with rtm.RealtimeContext(other_threads=True, wait="test wait") as rep:
            d = rep.as_dict()
            print(f"\nreal-time set-up in the test process: {d}")
            assert d["wait"] == "test wait" and d["gc_disabled"] and not gc.isenabled()
            assert sys.getswitchinterval() == pytest.approx(2e-4) and d["switch_interval_s"] == pytest.approx(2e-4)
            if d["memory_locked"]:
                assert sys.platform != "linux" or _vm_locked_kb() > 0
                with rtm.RealtimeContext(fifo=False, cpu=None) as inner:  # nested: shares the lock
                    assert inner.memory_locked
                assert sys.platform != "linux" or _vm_locked_kb() > 0  # still locked for the outer one
            else:
                assert "memory not locked" in d["notes"]
            if d["sched_fifo"]:
                assert os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
                assert d["cpu_affinity"] in old_aff and os.sched_getaffinity(0) == {d["cpu_affinity"]}
                # the other thread (it could hold the GIL) went to the loop's CPU, one priority below
                assert d["other_threads_on_cpu"] >= 1 and os.sched_getaffinity(helper.native_id) == {d["cpu_affinity"]}
                assert os.sched_getparam(helper.native_id).sched_priority == d["priority"] - 1
            else:
                assert "SCHED_FIFO not available" in d["notes"] or "not supported" in d["notes"]
                assert d["cpu_affinity"] == -1  # no pinning without real-time priority (or an isolated CPU)
    finally:
        ev.set()
    assert gc.isenabled() == gc_was and sys.getswitchinterval() == old_si
    if old_policy is not None:
        assert os.sched_getscheduler(0) == old_policy and os.sched_getaffinity(0) == old_aff
    if helper_aff is not None and helper.is_alive():
        assert os.sched_getaffinity(helper.native_id) == helper_aff
    if sys.platform == "linux":
        assert _vm_locked_kb() == 0
    helper.join(1.0)


def test_watchdog_stop_of_a_session_says_what_to_check(params, tmp_path):
    # commands stop reaching the device for 200 ms, 1 s into the session, past its 50 ms watchdog
    emu = _emulator(params, watchdog_s=0.05, faults=Faults(command_gap=(1.0, 0.2)), seed=24)
    try:
        _home_record(tmp_path, emu)
        p = _hold(tmp_path, emu.url, 20.0, "--yes")
        out, err = p.communicate(timeout=60)
        wait_until(lambda: emu.bound is None, 2.0)
        assert not emu.enabled and np.all(emu.applied_A == 0.0) and emu.watchdog_trips >= 1
    finally:
        emu.stop()
    assert p.returncode == 1, err + emulator_info(emu)
    assert "hold: watchdog after" in err and "device watchdog expired" in err
    # the summary on stdout (it was on stderr), the stop on stderr; never 'fit' after a watchdog stop
    assert "fit for hardware sessions: NO" in out and "watchdog stopped the session" in out, out
    assert out.startswith("hold: ") and "fit for hardware sessions" not in err, (out, err)
    # what to check: the real-time setup, the watchdog setting and the emulator's option
    assert "real-time setup" in err and "--watchdog-ms" in err and "`munin hold`" in err, err
    meta, _ = _run_meta(tmp_path)
    assert meta["end_reason"] == "watchdog" and meta["exit_code"] == 1
    print(f"\nwatchdog events: {emu.report()['watchdog_events']}")


def test_watchdog_stop_of_run_admittance_says_what_to_check_too(params, tmp_path):
    """The advice after a watchdog stop is the session's (every hardware run), not only hold's
    and home's: run-admittance said 'device watchdog expired' and nothing else."""
    emu = _emulator(params, watchdog_s=0.05, faults=Faults(command_gap=(1.0, 0.2)), seed=25)
    try:
        _home_record(tmp_path, emu)
        relaxed_device_file(tmp_path, RELAXED_S)
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "run-admittance", "--device", emu.url, "--md",
               "6.39e-5,0.2,0.2", "--kd", "0.0023,11.3,11.3", "--kp", "0.085,640,640", "--duration", "5", "--yes", "--no-report"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    finally:
        emu.stop()
    assert p.returncode == 1, p.stderr + emulator_info(emu)
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("munin: error:") and "watchdog" in last and "real-time setup" in last and "--watchdog-ms" in last, p.stderr
    meta, _ = _run_meta(tmp_path)
    assert meta["end_reason"] == "watchdog" and "real-time setup" in meta["end_detail"]


def test_hold_stopped_by_an_estop_ends_in_the_error_format_without_a_nan_verdict(params, tmp_path):
    """hold on a device whose e-stop is pressed as the motors come on: exit 1, the last line in
    the CLI's error format, and no fitness verdict computed from too few ticks to time (it
    printed 'nan/nan/nan us' and a verdict NO with real-time advice)."""
    p, out, err, emu = _hold_session(params, tmp_path, 5.0, "--yes", faults=Faults(estop_at_s=0.0), seed=26)
    assert p.returncode == 1, err + emulator_info(emu)
    last = err.strip().splitlines()[-1]
    assert last.startswith("munin: error: hold: device_fault after 0 samples") and "e-stop pressed" in last, err
    assert "release the e-stop, then run again" in last, last  # the next step, as after a stop by the e-stop
    assert "nan" not in (out + err).lower() and "fit for hardware sessions" not in out + err and "no tick ran" in out, (out, err)
    meta, _ = _run_meta(tmp_path)
    assert meta["end_reason"] == "device_fault"


def test_a_host_stall_that_trips_the_watchdog_counts_in_the_timing(params):
    """The tick whose state shows the watchdog a host stall tripped is timed: the session stops
    on it without commanding it, and its period (the stall) was missing from the timing, so
    `munin hold` judged a machine fit after a 300 ms stall that the watchdog stopped."""
    emu = _emulator(params, seed=27, watchdog_s=0.005, wait_for_host=False)
    dev = UdpDevice(params, *emu.address, require_homing=False, realtime=False, timeout_s=1.0)
    try:
        dev.read()
        dev.command([0.0] * 4)
        dev.enable()
        for _ in range(20):
            dev.read()
            dev.command([0.0] * 4)
        time.sleep(0.1)  # the host stalls 100 ms: the 5 ms watchdog trips
        sample = dev.read()
        assert sample.status.watchdog, emulator_info(emu)
        t = dev.run_metadata()["timing"]
        assert t["ticks"] == 21 and t["jitter_max_s"] > 0.09 and t["missed_deadlines"] >= 1, t
    finally:
        dev.close()
        emu.stop()


def test_reply_timeout_message_tells_a_host_stall_from_a_silent_device(params):
    from munin_cli.device.udp_client import DeviceTimeout

    emu = _emulator(params, seed=23)
    dev = UdpDevice(params, *emu.address, require_homing=False, realtime=False, timeout_s=0.02)
    try:
        dev.read()
        dev.command([0.0] * 4)
        # the host "stalled" 100 ms while the device kept sending (white box: the clocks of the
        # last state and the last command are set back as a stall would leave them)
        assert wait_until(lambda: emu.ticks > 5 + emu.ticks // 2, 1.0)
        time.sleep(0.01)
        dev._t_state -= 0.1
        dev._t_last_send = time.perf_counter()
        with pytest.raises(DeviceTimeout, match="this host stalled, not the device") as exc:
            dev.read()
        assert "safety.reply_timeout_s" in str(exc.value) and "real-time setup" in str(exc.value)
        # a device that stopped sending: "no reply", with what to check
        emu.stop()
        dev._count_waiting()
        dev._t_state = dev._t_last_send = time.perf_counter()
        with pytest.raises(DeviceTimeout, match="no reply from udp://") as exc:
            dev.read()
        assert "check the device" in str(exc.value) and "safety.reply_timeout_s" in str(exc.value)
    finally:
        dev.close()
        emu.stop()


@pytest.mark.parametrize("wait_for_host", [True, False])
def test_emulator_waits_for_a_stalled_host_only_when_asked(params, wait_for_host):
    """``wait_for_host``: a host that stalls 40 ms finds the device where it left it (no device
    time passed) instead of one that ran on with the last currents for 40 ms (here less than
    the 250 ms watchdog, so that both end enabled: with a 50 ms watchdog a loaded machine that
    overslept the 40 ms sleep by 13 ms tripped it, 1 run in 20)."""
    emu = _emulator(params, seed=25, watchdog_s=0.25, wait_for_host=wait_for_host, profile="ideal")
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, realtime=False, timeout_s=RELAXED_S)
    try:
        assert emu.wait_for_host == wait_for_host
        dev.enable()
        for _ in range(50):
            dev.read()
            dev.command([0.0] * 4)
        t_before = dev.read().t_s
        dev.command([0.0] * 4)
        time.sleep(0.04)  # the host stalls
        s = dev.read()  # the newest state waiting
        dev.command([0.0] * 4)
        ran_on_s = s.t_s - t_before
        print(f"\nwait_for_host={wait_for_host}: device time ran on {ran_on_s * 1e3:.0f} ms during a 40 ms host stall; "
              f"held ticks {emu.held_ticks}, longest hold {emu.held_max_s * 1e3:.1f} ms")
        assert s.status.enabled and emu.watchdog_trips == 0
        if wait_for_host:
            # (how long it held is a figure: a loaded machine may stall the emulator's thread too)
            assert ran_on_s < 0.01
            assert emu.hold_timeouts == 0  # the host answered every state (also the one that said enabled)
        else:
            assert ran_on_s > 0.02 and emu.held_ticks == 0
    finally:
        dev.close()
        emu.stop()


def test_rerun_of_a_hardware_run_at_another_address(params, tmp_path, run_cli, monkeypatch):
    """`munin runs rerun RUN --device udp://HOST:PORT`: a hardware run recorded against one
    emulator reruns against another one on another port (the device got a new address; same
    seed: the same device, so its homing record still holds), and the new run's plan records
    the new address. Without --yes and a terminal it is refused like any hardware run; a
    rerun never moves a plan between the simulator and hardware (one line, exit 2)."""
    old = _emulator(params, seed=27)
    try:
        _home_record(tmp_path, old)
        p = _hold(tmp_path, old.url, 0.3, "--yes", "--json")
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err + emulator_info(old)
        new = _emulator(params, seed=27)  # started while the old one still holds its port
    finally:
        old.stop()
    try:
        assert new.address != old.address and new.boot_id == old.boot_id
        first = json.loads(out.strip().splitlines()[-1])
        run_id = first["run_id"]
        base = ("--data-dir", tmp_path, "runs", "rerun", run_id)
        import io

        monkeypatch.setattr(sys, "stdin", io.StringIO(""))
        r = run_cli(*base, "--device", new.url)  # no terminal, no --yes: refused as any hardware run
        assert r.exit_code == 2 and r.stderr.strip().splitlines()[-1].startswith("munin: error: --yes: about to rerun"), r.stderr
        for bad in ("sim", "udp://127.0.0.1", "tcp://127.0.0.1:1"):
            r = run_cli(*base, "--device", bad)
            assert r.exit_code == 2, (bad, r.stderr)
            (line,) = r.stderr.strip().splitlines()
            assert line.startswith("munin: error: --device: ") and "Traceback" not in r.stderr, (bad, r.stderr)
        assert "reruns on hardware" in run_cli(*base, "--device", "sim").stderr
        assert len(list((tmp_path / "runs").iterdir())) == 1  # nothing was run or logged
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "runs", "rerun", run_id, "--device", new.url, "--yes",
               "--json"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
        assert p.returncode == 0, p.stderr + emulator_info(new)
        assert new.counters.accepted >= 300, emulator_info(new)  # the commands went to the new address
    finally:
        new.stop()
    again = json.loads(p.stdout.strip().splitlines()[-1])
    assert again["rerun_of"] == run_id and again["end_reason"] == "completed"
    meta = tomllib.loads((Path(again["run_dir"]) / "run.toml").read_text())
    assert meta["plan"]["device"]["address"] == f"{new.address[0]}:{new.address[1]}"
    first_meta = tomllib.loads((Path(first["run_dir"]) / "run.toml").read_text())
    assert first_meta["plan"]["device"]["address"] == f"{old.address[0]}:{old.address[1]}"
    # everything but the address is the recorded plan
    strip = lambda plan: {**plan, "device": {k: v for k, v in plan["device"].items() if k != "address"}}  # noqa: E731
    assert strip(meta["plan"]) == strip(first_meta["plan"])
    # a simulator run does not rerun on hardware
    r = run_cli("--data-dir", tmp_path, "simulate", "--pose", "0,0.01,0", "--currents", "0,0,0,0", "--duration", "0.05", "--json")
    assert r.exit_code == 0, r.stderr
    sim_id = json.loads(r.stdout.strip().splitlines()[-1])["run_id"]
    r = run_cli("--data-dir", tmp_path, "runs", "rerun", sim_id, "--device", new.url)
    assert r.exit_code == 2 and r.stderr.strip().splitlines() == [r.stderr.strip()], r.stderr
    assert r.stderr.startswith(f"munin: error: --device: run {sim_id} ran on the simulator"), r.stderr


def test_a_stop_by_the_estop_says_what_to_do_next(params, tmp_path):
    """A session the e-stop stopped (end reason estop) says what the operator does next (find
    out why, check the device, release the e-stop, run again; home first after a power cycle),
    in the last line and in run.toml's end detail (it said only 'e-stop pressed')."""
    p, out, err, emu = _hold_session(params, tmp_path, 20.0, "--yes", faults=Faults(estop_at_s=0.3), seed=28)
    assert p.returncode == 1, err + emulator_info(emu)
    last = err.strip().splitlines()[-1]
    assert last.startswith("munin: error: hold: estop after ") and "e-stop pressed: " in last, last
    assert "release the e-stop, then run again" in last and "homed first (`munin home`)" in last, last
    from munin_cli.device.base import ESTOP_NEXT_STEP

    assert f"e-stop pressed: {ESTOP_NEXT_STEP}" in last
    assert "release the e-stop" in ESTOP_NEXT_STEP and "`munin home`" in ESTOP_NEXT_STEP and "--" not in ESTOP_NEXT_STEP
    meta, _ = _run_meta(tmp_path)
    assert meta["end_reason"] == "estop" and meta["end_detail"] == f"e-stop pressed: {ESTOP_NEXT_STEP}", meta["end_detail"]


def _command_until_gone(dev: UdpDevice, currents, max_s: float = 30.0) -> int:
    """Enable and command ``currents`` every state until the device stops answering; returns
    the number of commands sent."""
    from munin_cli.device.base import DeviceError

    dev.enable()
    n, t_end = 0, time.monotonic() + max_s
    try:
        while time.monotonic() < t_end:
            dev.read()
            dev.command(currents)
            n += 1
    except DeviceError:
        pass
    return n


def test_the_emulator_report_says_whether_the_motors_were_enabled_when_it_stopped(params, tmp_path):
    """The emulator's report (DeviceEmulator.report(), and what `munin emulate-device` prints
    when it stops) says whether the motors were enabled at the moment it stopped and with which
    currents: a host still commanding them, or an idle device. (The command's
    applied_A_at_stop was read after the shutdown had zeroed it: always zeros.)"""
    import threading

    idle = _emulator(params, seed=29)
    assert idle.report()["enabled_at_stop"] is None  # still running
    idle.stop()
    assert idle.report()["enabled_at_stop"] is False and idle.report()["applied_A_at_stop"] == [0.0] * 4

    emu = _emulator(params, seed=30)
    dev = UdpDevice(params, *emu.address, offsets_rad=emu.expected_offsets_rad, realtime=False, timeout_s=0.3, ramp_s=0.0)
    cur = [0.02, -0.02, 0.02, -0.02]
    t = threading.Thread(target=_command_until_gone, args=(dev, cur), daemon=True)
    try:
        t.start()
        assert wait_until(lambda: emu.enabled and emu.ticks > 200, 10.0), emulator_info(emu)
    finally:
        emu.stop()
        t.join(10.0)
        dev.close()
    rep = emu.report()
    assert rep["enabled_at_stop"] is True and rep["applied_A_at_stop"] == pytest.approx(cur), rep["applied_A_at_stop"]
    assert not emu.enabled and np.all(emu.applied_A == 0.0)  # and the stop itself disabled them

    # `munin emulate-device`: its stop line and its --json report say so
    p = subprocess.Popen([sys.executable, "-m", "munin_cli", "emulate-device", "--bind", "127.0.0.1:0", "--seed", "31", "--watchdog-ms",
                          "1000", "--duration", "1.5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        info = json.loads(p.stdout.readline())
        host, port = info["address"].rsplit(":", 1)
        dev = UdpDevice(params, host, int(port), offsets_rad=info["expected_offsets_rad"], realtime=False, timeout_s=0.3, ramp_s=0.0)
        try:
            assert _command_until_gone(dev, cur) > 100
        finally:
            dev.close()
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    line = next(ln for ln in err.splitlines() if ln.startswith("emulate-device: stopped ("))
    assert "with the motors enabled (a host was commanding them, last currents [+0.020, -0.020, +0.020, -0.020] A" in line, line
    p = subprocess.run([sys.executable, "-m", "munin_cli", "emulate-device", "--bind", "127.0.0.1:0", "--duration", "0.2", "--json"],
                       capture_output=True, text=True, timeout=30, cwd=REPO)
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout.strip().splitlines()[-1])
    assert rep["enabled_at_stop"] is False and rep["applied_A_at_stop"] == [0.0] * 4
    assert "with the motors disabled;" in p.stderr, p.stderr


def test_the_links_go_back_on_only_with_the_motors_off_and_the_encoders_count_on(params):
    """DeviceEmulator.reattach_links(p0=...): the operator's act after friction identification.
    Refused while the motors are enabled; with them off, the decoupled simulator is replaced by
    an assembled one at rest at p0 between two ticks, the encoder origin of the power cycle
    stays: the counts, read with the offsets a homing found before, give the joint angles of p0
    (the homing still holds). remove_links() is the reverse (the joints stay where they are)."""
    from munin_cli.errors import MuninError
    from munin_cli.model.kinematics import fk, ik

    p0 = (0.05, 0.01, -0.015)
    emu = _emulator(params, decoupled=True, seed=33)
    offsets, origin = emu.expected_offsets_rad.copy(), emu.encoder_offset_counts.copy()
    dev = UdpDevice(params, *emu.address, offsets_rad=offsets, realtime=False, timeout_s=RELAXED_S, ramp_s=0.0)

    def state_after(t_dev_s: float):
        s = dev.read()
        while s.t_s < t_dev_s + 0.01:  # (states that waited in the socket are older)
            s = dev.read()
        return s

    try:
        assert emu.decoupled and emu.report()["decoupled"] is True
        dev.enable()
        for _ in range(300):  # the free joints swing away from where they started
            dev.read()
            dev.command([0.1, -0.1, 0.1, -0.1])
        assert emu.enabled
        with pytest.raises(MuninError, match="while the motors are enabled"):
            emu.reattach_links(p0=p0)
        assert emu.decoupled and emu.link_changes == []
        dev.disable()
        assert wait_until(lambda: not emu.enabled), emulator_info(emu)
        before = dev.read().q_rad
        emu.reattach_links(p0=p0)
        assert not emu.decoupled and not emu.sim.decoupled and len(emu.link_changes) == 1
        t_on, what = emu.link_changes[0]
        assert what == "on"
        s = state_after(t_on)
        q_p0 = ik(params.geometry, p0)
        assert np.max(np.abs(before - q_p0)) > 0.05  # the joints were moved to where the links fit
        # the handle at rest at p0 (as a hand places it: the profile's few mm / mrad), the joints
        # where the mechanism as built holds it; the counts say so within a count, read with
        # the offsets of the homing taken before
        plant = emu.sim.plant
        assert np.allclose(plant.p_true, p0, atol=0.005) and np.all(plant.qdot_true == 0.0)
        assert np.max(np.abs(s.q_rad - plant.q_true)) <= 1.0 / emu.counts_per_rad, (s.q_rad, plant.q_true)
        assert np.max(np.abs(s.q_rad - q_p0)) < 0.01
        assert np.allclose(fk(params.geometry, s.q_rad), p0, atol=0.005)
        assert np.array_equal(emu.encoder_offset_counts, origin) and np.array_equal(emu.expected_offsets_rad, offsets)
        assert s.status.enabled is False and np.all(s.currents_A == 0.0)
        with pytest.raises(MuninError, match="already on"):
            emu.reattach_links(p0=p0)
        # and off again: the joints stay where they are
        emu.remove_links()
        assert emu.decoupled and [w for _, w in emu.link_changes] == ["on", "off"]
        q_on = plant.q_true
        s = state_after(emu.link_changes[-1][0])
        assert np.max(np.abs(emu.sim.plant.q_true - q_on)) < 1e-9
        assert np.max(np.abs(s.q_rad - q_on)) <= 1.0 / emu.counts_per_rad, (s.q_rad, q_on)
    finally:
        dev.close()
        emu.stop()
    assert emu.error is None and emu.report()["link_changes"][0]["links"] == "on"
    # not running (stopped): changed at once, nothing else touches the simulator
    emu.reattach_links()
    assert not emu.decoupled


def test_emulate_device_puts_the_links_on_and_off_at_a_signal():
    """`munin emulate-device --decoupled`: SIGUSR1 puts the second links and the handle back on
    (the operator's act between identify-friction and the validations), SIGUSR2 takes them off;
    each change is said on stderr, a change to the state it is in is refused in one line, and
    the --json report records them."""
    import signal
    import time

    if not hasattr(signal, "SIGUSR1"):
        pytest.skip("no SIGUSR1 on this platform")
    p = subprocess.Popen([sys.executable, "-m", "munin_cli", "emulate-device", "--bind", "127.0.0.1:0", "--decoupled", "--duration", "4",
                          "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        lines = []
        while True:
            ln = p.stderr.readline()
            assert ln, "".join(lines)
            lines.append(ln)
            if ln.startswith("emulate-device: serving"):
                break
        assert "second links and handle removed" in ln and "SIGUSR1 puts the links on" in ln, ln
        for sig, said in ((signal.SIGUSR1, "emulate-device: links on:"), (signal.SIGUSR1, "they are already on"),
                          (signal.SIGUSR2, "emulate-device: links off:")):
            p.send_signal(sig)
            t0 = time.monotonic()
            while True:
                ln = p.stderr.readline()
                assert ln and time.monotonic() - t0 < 10, "".join(lines)
                lines.append(ln)
                if said in ln:
                    break
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, "".join(lines) + err
    rep = json.loads(out.strip().splitlines()[-1])
    assert [c["links"] for c in rep["link_changes"]] == ["on", "off"] and rep["decoupled"] is True, rep["link_changes"]
    refused = [ln for ln in lines if "already on" in ln]
    # one line that starts as a change's (docs/hardware.md), not 'emulate-device: device emulator: cannot ...'
    assert refused == ["emulate-device: links not put back on: they are already on\n"], refused
