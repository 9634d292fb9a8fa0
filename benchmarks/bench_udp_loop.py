"""Benchmark: the hardware loop on loopback, host and emulator in separate processes.

Starts ``munin emulate-device`` on an ephemeral port (in a subprocess), connects a
:class:`munin_cli.device.udp_client.UdpDevice` with the emulator's offsets and runs the
``munin hold`` admittance controller for S seconds (default 10), device-paced. Prints the
host's per-tick period jitter (|period - 1 ms|) and compute time (median, p99, max), the
missed deadlines, the link counters, the emulator's own loop jitter and what real-time
setup was possible. Also the cost of encode/decode of one datagram pair.

Goal: jitter p99 well under the 5 ms device watchdog; compute p99 under 0.5 ms.
Issue 16: the loop once on the compiled path (munin_cli.fast: the host's model core and
measured pose, the emulator's simulator) and once on the plain-Python reference
(``MUNIN_NO_JIT=1``, host and emulator), one after the other.
Run: python benchmarks/bench_udp_loop.py [S] [both|compiled|reference]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, AdmittanceSession
from munin_cli.control.observer import design_observer
from munin_cli.device import wire
from munin_cli.device.realtime import format_summary
from munin_cli.device.udp_client import UdpDevice
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.params import load_device

ROOT = Path(__file__).resolve().parents[1]


def codec(n: int = 20000) -> None:
    st = wire.State(1, 2, 3, (1, 2, 3, 4), 0, 1, 0, 5, (0.1, 0.2, 0.3, 0.4))
    cm = wire.Command(1, 2, wire.FLAG_ENABLE, (0.1, 0.2, 0.3, 0.4))
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        wire.decode_state(wire.encode_state(st))
        wire.decode_command(wire.encode_command(cm), 2.5)
        t.append(time.perf_counter() - t0)
    t = np.array(t) * 1e6
    print(f"encode+decode state and command: median {np.median(t):.1f} us, p99 {np.percentile(t, 99):.1f} us")


def main(duration_s: float = 10.0, which: str = "both") -> None:
    for path in (("compiled", "reference") if which == "both" else (which,)):
        old = os.environ.pop("MUNIN_NO_JIT", None)
        if path == "reference":
            os.environ["MUNIN_NO_JIT"] = "1"
        try:
            print(f"--- {path} path (host and emulator)")
            loop(duration_s)
        finally:
            os.environ.pop("MUNIN_NO_JIT", None)
            if old is not None:
                os.environ["MUNIN_NO_JIT"] = old
    codec()


def loop(duration_s: float) -> None:
    from munin_cli.jobs.hardware import HOLD_GAINS

    params = load_device(ROOT / "data" / "devices" / "munin.toml")
    emu = subprocess.Popen(
        # (without --json the first stdout line is the address object; the loop's timing is
        # in its closing line on stderr)
        [sys.executable, "-m", "munin_cli", "emulate-device", "--bind", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    info = json.loads(emu.stdout.readline())
    host, port = info["address"].split(":")
    dev = UdpDevice(params, host, int(port), offsets_rad=info["expected_offsets_rad"])
    ctl = AdmittanceSession(
        AdmittanceController(MuninModel(params), design_observer(params.sample_time), AdmittanceGains(**HOLD_GAINS))
    )
    n = int(round(duration_s / params.sample_time))
    try:
        dev.enable()
        for _ in range(n):
            s = dev.read()
            dev.command(ctl.step(s))
            ctl.log_values()
    finally:
        dev.close()
        emu.terminate()
        out, err = emu.communicate(timeout=10)
    summary = dev.timer.summary()
    print(f"host ({duration_s:g} s): {format_summary(summary)}")
    print(f"host link: {dev.link_stats()}")
    print(f"host real-time: {dev.realtime_report.as_dict() if dev.realtime_report else {}}")
    jsons = [line for line in (out or "").strip().splitlines() if line.startswith("{")]
    rep = json.loads(jsons[-1]) if len(jsons) > 1 else {}
    t = rep.get("timing")
    if t:
        print(
            f"emulator loop: jitter p50/p99/max {t['jitter_p50_s'] * 1e6:.0f}/{t['jitter_p99_s'] * 1e6:.0f}/"
            f"{t['jitter_max_s'] * 1e6:.0f} us, compute p50/p99 {t['compute_p50_s'] * 1e6:.0f}/{t['compute_p99_s'] * 1e6:.0f} us, "
            f"real-time {rep.get('realtime')}"
        )
    else:
        closing = [line for line in (err or "").splitlines() if "jitter" in line or "stopped" in line]
        print(f"emulator loop: {closing[-1] if closing else (err or '').strip().splitlines()[-1:]}")


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 10.0, sys.argv[2] if len(sys.argv) > 2 else "both")
