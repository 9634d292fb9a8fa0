"""Friction identification over the hardware path: `munin identify-friction --device udp://...`
against the device emulator in decoupled mode (second links and handle removed), on loopback.

The emulator's encoders start at an unknown origin; the homing record that a lab would take
with the mechanism assembled (before removing the links, same power cycle) is written from
the emulator's own offsets, as in tests/test_udp_emulator.py.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from munin_cli import friction_store
from munin_cli.device.emulator import DeviceEmulator
from munin_cli.sim.profiles import load_profile
from test_friction_protocol import SHORT
from test_udp_emulator import RELAXED_S, _home_record, print_rt_figures, relaxed_device_file

# the shortened protocol of the friction tests, fewer speeds and runs (real time on loopback)
assert "runs = 3" in SHORT and "speeds_rad_s = [0.015, 0.03, 0.075, 0.13, 0.22, 0.35, 0.6, 1.0, 1.6]" in SHORT
PROTOCOL = SHORT.replace("runs = 3", "runs = 2").replace(
    "speeds_rad_s = [0.015, 0.03, 0.075, 0.13, 0.22, 0.35, 0.6, 1.0, 1.6]", "speeds_rad_s = [0.03, 0.13, 0.35, 1.0]"
)


def test_identify_friction_over_udp_matches_the_emulated_truth(munin_device, tmp_path):
    proto = tmp_path / "friction-udp.toml"
    proto.write_text(PROTOCOL, encoding="utf-8")
    data = tmp_path / "data"
    relaxed_device_file(data)  # not a test of the 20 ms stop (see there)
    # not a test of the watchdog either (1 s); the emulator's loop runs at SCHED_FIFO where
    # allowed (DeviceEmulator's default): at normal priority a loaded machine preempts it for
    # tens of ms, and the host then skips the states that piled up (missing log samples); and it
    # waits for a host that stalled (also the default): a decoupled joint driven on with the last
    # current for 100 ms overspeeds, which stops the run (rightly, but that is not this test)
    emu = DeviceEmulator(munin_device, profile="realistic", seed=11, watchdog_s=RELAXED_S, decoupled=True).start()
    try:
        _home_record(data, emu)
        url = f"udp://{emu.address[0]}:{emu.address[1]}"
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(data), "--reports-dir", str(tmp_path / "reports"),
               "identify-friction", "--device", url, "--yes", "--protocol", str(proto), "--json"]
        # the runs take about 40 s of device time; the limit only catches a hang
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    finally:
        emu.stop()
    rep = emu.report()
    emu_info = {k: rep[k] for k in ("ticks", "skipped_releases", "watchdog_trips", "watchdog_events", "max_command_gap_s", "held_ticks",
                                    "held_max_s", "hold_timeouts", "timing")}
    print(f"\nemulator: {emu_info}; real-time set-up {emu.realtime_report.as_dict() if emu.realtime_report else {}}")
    assert p.returncode == 0, f"{p.stderr}\nemulator: {emu_info}"
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(res["runs"]) == 2
    rows = friction_store.load(data / "friction", res["table"]).rows
    kept = rows[rows.kept]
    assert set(kept.joint) == {1, 2, 3, 4}
    # the same tolerance as on the simulator: 5 % or 2 mN m against the emulated device's
    # friction law at the commanded velocity (hardware logs carry no truth column)
    prof = load_profile(munin_device, "realistic")
    law = np.array([-prof.friction_torque(int(j) - 1, float(v)) for j, v in zip(kept.joint, kept.velocity_rad_s)])
    err = np.abs(kept.torque_Nm.to_numpy() - law)
    print(f"\nidentify-friction over udp: {len(kept)} kept points, max |table - truth| = {err.max() * 1e3:.3f} mN m")
    assert np.all(err <= np.maximum(0.05 * np.abs(law), 0.002))
    # the hardware runs record their link and timing statistics
    from munin_cli.logs import read_meta

    for run in res["runs"]:
        meta = read_meta(run)
        assert "hardware" in meta and meta["hardware"]["timing"]["ticks"] > 0
        print_rt_figures("identify-friction runs (host loop)", meta["hardware"]["timing"], meta["hardware"]["link"])
    print_rt_figures("emulator loop (identify-friction)", rep["timing"])


def test_a_sweep_of_the_assembled_mechanism_stops_on_the_tracking_check(munin_device, tmp_path):
    """identify-friction on a device whose second links are still on (the emulator assembled,
    not --decoupled): only the operator's confirmation said they were removed, and the
    supervisor of a decoupled run checks no pose. The joints cannot follow their references;
    the tracking check stops the first run (end reason tracking, exit 1, one line saying what
    to check, motors off) instead of driving the closed chain at full current out of the
    workspace until the protocol's end."""
    import tomllib

    proto = tmp_path / "friction-udp.toml"
    proto.write_text(PROTOCOL, encoding="utf-8")
    data = tmp_path / "data"
    relaxed_device_file(data)
    emu = DeviceEmulator(munin_device, profile="realistic", seed=12, watchdog_s=RELAXED_S, decoupled=False).start()
    try:
        _home_record(data, emu)
        url = f"udp://{emu.address[0]}:{emu.address[1]}"
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(data), "--reports-dir", str(tmp_path / "reports"),
               "identify-friction", "--device", url, "--yes", "--protocol", str(proto)]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    finally:
        emu.stop()
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("munin: error:") and "lagged its reference by more than 0.1 rad" in last and "second links" in last, p.stderr
    runs = sorted((data / "runs").iterdir())
    assert len(runs) == 1  # the first run stopped; no second one started
    meta = tomllib.loads((runs[0] / "run.toml").read_text())
    assert meta["end_reason"] == "tracking" and meta["n_samples"] < 3000, (meta["end_reason"], meta["n_samples"])
    assert not list((data / "friction").glob("*/table.parquet"))  # no table stored
