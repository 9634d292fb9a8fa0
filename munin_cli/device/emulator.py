"""The device emulator: the simulated Munin served behind the wire protocol in real time.

:class:`DeviceEmulator` runs a 1 kHz device loop (in a thread: ``start()`` / ``stop()``, or in
the foreground: ``run()``). Each tick ``k`` (device-paced, docs/wire-protocol.md):

1. every datagram waiting on the socket is validated (size, magic, version, CRC, values,
   sender, session, sequence number); anything malformed is dropped and counted in
   :attr:`counters`, never acted on. The newest valid command is kept;
2. the state machine runs: e-stop (latched), watchdog (no valid command for ``watchdog_s``
   while enabled: currents zero, motors disabled, ``watchdog`` status until the host sends a
   command with ENABLE clear), release (RELEASE flag or ``release_timeout_s`` without a valid
   command: unbound);
3. the applied currents (the command's when enabled, else zero) drive the simulator for one
   control period (:class:`munin_cli.device.sim_device.SimDevice`, lockstep); with
   ``wait_for_host`` a tick whose host has not answered yet waits for it (class docstring);
4. the new state is sent to the bound host: encoder counts with the encoder origin of this
   "power cycle" (a random offset per seed, so homing is needed), the limit switches of the
   device file's ``[homing]`` section, status bits, the last command applied and the applied
   currents.

Fault injection (:class:`Faults`): ``loss`` (each datagram in either direction is lost with
this probability), ``delay_s`` (outgoing states are held this long before sending),
``duplicate`` (each state is sent twice with this probability), ``disconnect_after_s`` (the
link goes down: nothing is sent or received from then on), ``glitch_at_s`` (one state
carries encoder 1 off by ``glitch_counts``), ``estop_at_s`` (the e-stop is pressed),
``command_gap`` (``(t_s, duration_s)``: host commands are lost for that window). With
``decoupled=True`` the simulator has its second links and handle removed (four independent
joints, as for friction identification), starting at the joint angles of ``p0``;
:meth:`DeviceEmulator.reattach_links` is the operator putting them back on afterwards (the
handle at rest at a given pose; motors disabled only; the encoders count on with the same
origin, so a homing taken before still holds), :meth:`DeviceEmulator.remove_links` the reverse. Fault
times count from the moment the motors were first enabled (so a client that starts late, or
takes a while to set up, still meets them during its session). All random draws come from
one ``numpy`` generator seeded by ``seed``.

:attr:`trace` records per tick (up to ``trace_ticks``): device time, time since the last
valid command, enabled, watchdog, the largest applied current magnitude: tests use it to
prove that the watchdog zeroed the currents.
"""

from __future__ import annotations

import collections
import ipaddress
import math
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from munin_cli.device import wire
from munin_cli.device.realtime import RealtimeContext, Scheduler, TickTimer
from munin_cli.errors import InputError, MuninError
from munin_cli.model.params import Device as DeviceParams

DEFAULT_PORT = 47000


@dataclass(frozen=True)
class Faults:
    """Injected faults (see the module docstring); all off by default."""

    loss: float = 0.0
    delay_s: float = 0.0
    duplicate: float = 0.0
    disconnect_after_s: float | None = None
    glitch_at_s: float | None = None
    glitch_counts: int = 500
    estop_at_s: float | None = None
    command_gap: tuple[float, float] | None = None

    def validate(self) -> None:
        for name in ("loss", "duplicate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v < 1.0):
                raise InputError(f"{name}: expected a probability in [0, 1), got {v!r}", field=name)
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 1.0):
            raise InputError(f"delay_ms: expected 0..1000 ms, got {self.delay_s * 1e3!r}", field="delay_ms")
        for name in ("disconnect_after_s", "glitch_at_s", "estop_at_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0.0):
                raise InputError(f"{name}: expected a time >= 0 in s, got {v!r}", field=name)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); InputError naming the field ``bind`` otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise InputError(f"bind: expected HOST:PORT with a port 0..65535, got {text!r}", field="bind")
    return host, int(port)


class DeviceEmulator:
    """The simulated Munin behind the UDP protocol (see the module docstring).

    ``sim``: a lockstep :class:`munin_cli.device.base.HapticDevice` with limit switches to
    serve (default: :func:`munin_cli.device.sim_device.open_sim_device` with ``profile``,
    ``p0``, ``seed`` and the device file's switches). ``bind``: (host, port), port 0 for an
    ephemeral port; a non-loopback host needs ``allow_remote=True``. ``watchdog_s``: the
    command watchdog, 5 ms as on the Munin (on a machine without a real-time kernel, runs that
    must not be stopped by a stall of a few ms need more, e.g. 0.05 to 0.2 s). ``realtime``
    (default): the loop takes what the OS offers (:class:`munin_cli.device.realtime.RealtimeContext`:
    ``SCHED_FIFO`` for the loop's thread, memory locked and garbage collection paused for the
    process, all restored when it stops); ``realtime=False``: a plain thread.

    ``wait_for_host`` (default; ``munin emulate-device --wait-for-host``): while the motors are
    enabled, a tick whose release finds no datagram from the host waiting is held back (no
    physics, no device time) until one arrives, for at most ``host_wait_max_s`` (1 s). A host
    that stalled (a loaded or virtual machine deschedules it for tens, now and then a hundred
    and more ms) then finds the device where it left it instead of one that ran on for that
    long with the last currents, and it does not skip states; a host silent for longer still
    trips the watchdog, ``watchdog_s`` of device time later. For tests whose subject is not the
    timing; a real device runs on regardless (``wait_for_host=False``, the command's default).
    Off whenever a fault of the link is injected (loss, delay, command gap, disconnect). The
    host must answer every state it is given (:class:`munin_cli.device.udp_client.UdpDevice`
    does, also the one that reports the motors enabled)."""

    def __init__(
        self,
        params: DeviceParams,
        *,
        profile: str = "realistic",
        bind: tuple[str, int] = ("127.0.0.1", 0),
        seed: int = 0,
        faults: Faults | None = None,
        watchdog_s: float = 0.005,
        release_timeout_s: float = 0.5,
        p0=(0.0, 0.0, 0.0),
        sim: Any = None,
        encoder_offset_counts=None,
        allow_remote: bool = False,
        duration_s: float | None = None,
        trace_ticks: int = 120_000,
        spin_s: float = 0.0,
        realtime: bool = True,
        decoupled: bool = False,
        wait_for_host: bool = True,
        host_wait_max_s: float = 1.0,
        key: bytes | None = None,
    ):
        host, port = bind
        if key is not None and len(key) != wire.KEY_BYTES:
            raise InputError(f"key: expected {wire.KEY_BYTES} bytes, got {len(key)}", field="key")
        #: wire protocol version 2 (authenticated) with the device's key, version 1 without
        self.key = key
        self.max_epoch = 0  # version 2: the newest session epoch bound since boot
        self._last_session_id = None
        if not allow_remote and not is_loopback(host):
            raise InputError(
                f"bind: expected a loopback address unless remote access is allowed, got {host!r}", field="bind"
            )
        if not (math.isfinite(watchdog_s) and 0.001 <= watchdog_s <= 1.0):
            raise InputError(f"watchdog_ms: expected 1..1000 ms, got {watchdog_s * 1e3!r}", field="watchdog_ms")
        self.params = params
        self.faults = faults or Faults()
        self.faults.validate()
        self.seed = int(seed)
        self.watchdog_s = float(watchdog_s)
        self.release_timeout_s = float(release_timeout_s)
        self.duration_s = duration_s
        self.spin_s = spin_s
        self.realtime = realtime
        f = self.faults
        #: hold a tick back for a host that has not answered yet (see the class docstring);
        #: off with faults of the link, whose tests need the device to run on regardless
        self.wait_for_host = bool(wait_for_host) and not (
            f.loss > 0 or f.delay_s > 0 or f.command_gap is not None or f.disconnect_after_s is not None
        )
        self.host_wait_max_s = max(float(host_wait_max_s), self.watchdog_s)
        self._host_gone = False
        self.held_ticks = 0
        self.held_max_s = 0.0
        self.hold_timeouts = 0
        self.profile = profile
        self._rng = np.random.default_rng(self.seed)
        cpr = params.sensing.counts_per_joint_rev(params.actuation.gear_ratio)
        self.counts_per_rad = cpr / (2.0 * math.pi)
        if encoder_offset_counts is None:
            encoder_offset_counts = self._rng.integers(-int(cpr // 4), int(cpr // 4), size=4)
        self.encoder_offset_counts = np.asarray(encoder_offset_counts, dtype=np.int64)
        #: offsets a correct homing finds: q = counts / counts_per_rad + offset
        self.expected_offsets_rad = -self.encoder_offset_counts / self.counts_per_rad
        self.boot_id = int(self._rng.integers(1, 2**32 - 1))
        self._own_sim = sim is None  # built here: the links can be put on and taken off
        if sim is None:
            sim = self._new_sim(bool(decoupled), p0=p0)
        self.sim = sim
        self.expected_offsets_rad = self.expected_offsets_rad + self._phase_offsets_rad(sim)
        self.counters = wire.WireCounters()
        self.cmd_seq = wire.SequenceFilter()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"bind: cannot bind {host}:{port} ({exc.strerror or exc})", field="bind") from None
        self._sock.setblocking(False)
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        # state machine
        self.bound: tuple[str, int] | None = None
        self.session_id: int | None = None
        self.session_epoch = 0
        self.enabled = False
        self.estop = False
        self.fault_code = wire.FAULT_NONE
        self.fault_detail = ""
        self.watchdog = False
        self.watchdog_trips = 0
        #: every watchdog trip: (device time, device time since the last valid command, wall
        #: time since it [s], datagrams received so far)
        self.watchdog_events: list[tuple[float, float, float, int]] = []
        #: the longest time between two valid commands while enabled (or until the watchdog
        #: was acknowledged) [s, device time]
        self.max_command_gap_s = 0.0
        self.last_cmd_seq = 0
        self._cmd = np.zeros(4)
        self.applied_A = np.zeros(4)
        self._t_last_valid = -math.inf
        self._t_last_valid_wall = -math.inf
        self.seq = 0
        self.ticks = 0
        self.sent = 0
        self.lost_out = 0
        self.lost_in = 0
        self.link_down = False
        self.releases = 0
        self.commands_missing_total = 0
        self.t_first_bind_s = math.inf
        self.t_first_enable_s = math.inf
        self._outq: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._serving = threading.Event()
        self._sched: Scheduler | None = None
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.timer = TickTimer(float(params.sample_time))
        self.realtime_report = None
        n = int(trace_ticks)
        self.trace_t = np.zeros(n)
        self.trace_since_cmd = np.zeros(n)
        self.trace_enabled = np.zeros(n, dtype=bool)
        self.trace_watchdog = np.zeros(n, dtype=bool)
        self.trace_imax = np.zeros(n)
        self.n_trace = 0
        self.stopped_reason = ""
        #: whether the motors were enabled, and the currents applied, in the last tick before the
        #: loop stopped (None / () while it runs; the stop itself disables them, zero current)
        self.enabled_at_stop: bool | None = None
        self.applied_A_at_stop: tuple[float, ...] = ()
        #: a change of the simulator asked for by reattach_links / remove_links, made by the loop
        self._swap_lock = threading.Lock()
        self._swap_request: tuple | None = None
        #: a change asked for by signal_links (applied by the loop), and who is told of it
        self._link_signal: tuple | None = None
        self.on_link_change: Any = None
        #: told (in the loop's thread, once) why the simulation became a latched device fault
        self.on_fault: Any = None
        #: every change of the links: (device time [s], "on" or "off")
        self.link_changes: list[tuple[float, str]] = []

    @property
    def decoupled(self) -> bool:
        """Whether the served mechanism has its second links and handle removed (the
        simulator's own flag: ``decoupled=True``, changed by :meth:`reattach_links` /
        :meth:`remove_links`)."""
        return bool(getattr(self.sim, "decoupled", False))

    # ----------------------------------------------------------------- control
    def start(self, timeout_s: float = 30.0) -> "DeviceEmulator":
        """Run the device loop in a daemon thread; returns once the loop serves (its real-time
        set-up, a garbage collection and the memory lock, can take a moment in a big process)."""
        self._thread = threading.Thread(target=self._run_guarded, name="munin-emulator", daemon=True)
        self._thread.start()
        if not self._serving.wait(timeout_s) and self.error is None:
            raise MuninError(f"device emulator: the loop did not start within {timeout_s:g} s")
        if self.error is not None:
            raise self.error
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop (currents zero, motors disabled) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def url(self) -> str:
        return f"udp://{self.address[0]}:{self.address[1]}"

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # pragma: no cover - reported through .error
            self.error = exc
            self._serving.set()

    def _note_stop(self) -> None:
        """Keep the motors' state of the moment the loop stops (once), before it disables them."""
        if self.enabled_at_stop is None:
            self.enabled_at_stop = bool(self.enabled)
            self.applied_A_at_stop = tuple(float(v) for v in self.applied_A)

    def _shutdown(self) -> None:
        self._note_stop()
        self.enabled = False
        self.applied_A = np.zeros(4)
        try:
            self.sim.disable()
        except Exception:  # pragma: no cover
            pass
        try:
            self._sock.close()
        except OSError:  # pragma: no cover
            pass

    def press_estop(self) -> None:
        """Press the e-stop now (latched until the emulator stops)."""
        self.estop = True

    # ----------------------------------------------------------------- links
    def _new_sim(self, decoupled: bool, *, p0=(0.0, 0.0, 0.0), q0=None):
        """The simulator this emulator serves: the profile, seed (the same run variation: the
        same friction, the same encoder grid) and limit switches of the device file; with
        ``decoupled`` the second links and handle removed, the joints at ``q0`` (default: where
        the assembled mechanism holds them at ``p0``), else assembled at rest at ``p0``."""
        from munin_cli.device.homing import load_homing_config
        from munin_cli.device.sim_device import open_sim_device

        cfg = load_homing_config(self.params)
        extra: dict[str, Any] = {}
        if decoupled:
            from munin_cli.model.kinematics import ik

            extra = {"decoupled": True, "q0": ik(self.params.geometry, p0) if q0 is None else np.asarray(q0, dtype=float)}
        return open_sim_device(self.params, self.profile, p0=p0, seed=self.seed, limit_switch_angles_rad=cfg.switch_angle_rad,
                               limit_switch_sides=cfg.side, **extra)

    def _phase_offsets_rad(self, sim) -> np.ndarray:
        """The simulator's encoder grid phase (a run's variation; 0.5 = rounding) moves the
        count edges by (phase - 0.5) counts: a correct homing finds that too [rad]."""
        var = getattr(getattr(sim, "plant", None), "variation", None)
        phase = getattr(var, "encoder_phase_counts", None)
        if phase is not None and getattr(getattr(sim.plant, "profile", None), "encoder_quantization", False):
            return (0.5 - np.asarray(phase, dtype=float)) / self.counts_per_rad
        return np.zeros(4)

    def reattach_links(self, p0=(0.0, 0.0, 0.0), timeout_s: float = 5.0) -> None:
        """The operator's act after friction identification: the second links and the handle
        go back on, the handle at rest at ``p0`` (theta, x, y). Only with the motors disabled
        (:class:`munin_cli.errors.MuninError` otherwise, also when the host enabled them before
        the loop made the change). The decoupled simulator is replaced by an assembled one
        between two ticks, in the loop's thread; the encoder origin of this power cycle stays
        (as on a device that stayed on), so the counts follow the joints to ``ik(p0)`` and a
        homing taken before still holds."""
        self._replace_sim(False, p0=p0, timeout_s=timeout_s)

    def remove_links(self, timeout_s: float = 5.0) -> None:
        """The reverse of :meth:`reattach_links`: the second links and handle come off, the
        joints stay where they are (motors disabled only, the same encoder origin)."""
        self._replace_sim(True, timeout_s=timeout_s)

    def _replace_sim(self, decoupled: bool, *, p0=(0.0, 0.0, 0.0), timeout_s: float = 5.0) -> None:
        what = "take the links off" if decoupled else "put the links back on"
        if not self._own_sim:
            raise MuninError(f"device emulator: cannot {what}: it serves a simulator it was given (sim=...), not its own")
        if decoupled == self.decoupled:
            raise MuninError(f"device emulator: cannot {what}: they are already {'off' if decoupled else 'on'}")
        new = self._prepare_sim(decoupled, p0=p0, what=what)
        thread = self._thread
        if thread is None or not thread.is_alive() or not self._serving.is_set():
            self._swap_sim(new)  # no loop running: nothing else touches the simulator
        else:
            done = threading.Event()
            box: dict[str, Any] = {}
            with self._swap_lock:
                self._swap_request = (new, done, box)
            if not done.wait(timeout_s):
                with self._swap_lock:  # (the loop makes a change holding the lock: done, or still asked for)
                    if not done.is_set():
                        self._swap_request = None
                        raise MuninError(f"device emulator: cannot {what}: its loop did not take the change within {timeout_s:g} s")
            if box.get("error"):
                raise MuninError(f"device emulator: cannot {what}: {box['error']}")
        if self.error is not None:  # pragma: no cover
            raise self.error

    def _prepare_sim(self, decoupled: bool, *, p0, what: str):
        """The simulator that replaces this one (checks the motors are disabled)."""
        if self.enabled:
            raise MuninError(f"device emulator: cannot {what} while the motors are enabled (disable them first)")
        q0 = None
        if decoupled:  # the joints stay where they are: the new plant adds its run's start offset to q0
            plant = self.sim.plant
            q0 = np.array(plant.q_true, dtype=float)
            q0 -= np.asarray(getattr(getattr(plant, "variation", None), "start_joint_offset_rad", (0.0,) * 4), dtype=float)
        new = self._new_sim(decoupled, p0=p0, q0=q0)
        if not np.allclose(self._phase_offsets_rad(new), self._phase_offsets_rad(self.sim)):  # pragma: no cover
            raise MuninError("device emulator: the new simulator's encoder grid differs (not the same seed)")
        return new

    def signal_links(self, on: bool, p0=(0.0, 0.0, 0.0)) -> None:
        """Ask for the links on (:meth:`reattach_links`) or off (:meth:`remove_links`) without
        waiting: safe in a signal handler (one assignment); the loop makes the change between
        two ticks and says what it did through :attr:`on_link_change` (``munin emulate-device``:
        SIGUSR1 and SIGUSR2)."""
        self._link_signal = (bool(on), tuple(float(v) for v in p0))

    def _take_link_signal(self) -> None:
        """In the loop's thread, between two ticks: the change :meth:`signal_links` asked for."""
        req, self._link_signal = self._link_signal, None
        if req is None:
            return
        on, p0 = req
        what = "put the links back on" if on else "take the links off"
        refused = f"links not {'put back on' if on else 'taken off'}: "  # (the line starts `emulate-device: links`, as a change's)
        try:
            if not self._own_sim:
                raise MuninError(refused + "it serves a simulator it was given (sim=...), not its own")
            if self.decoupled != on:
                raise MuninError(refused + f"they are already {'on' if on else 'off'}")
            if self.enabled:
                raise MuninError(refused + "the motors are enabled (disable them first)")
            self._swap_sim(self._prepare_sim(not on, p0=p0, what=what))
            text = ("links on: the second links and the handle are back, the handle at rest at "
                    f"({', '.join(f'{v:g}' for v in p0)}); the encoders count on (a homing taken before holds)" if on else
                    "links off: the second links and the handle are removed, the joints where they were")
        except MuninError as exc:
            text = str(exc)
        if self.on_link_change is not None:
            self.on_link_change(text)

    def _take_swap(self) -> None:
        """In the loop's thread, between two ticks: make a requested change of the simulator
        (refused if the host enabled the motors since it was asked for)."""
        with self._swap_lock:
            req, self._swap_request = self._swap_request, None
            if req is None:
                return
            new, done, box = req
            if self.enabled:
                box["error"] = "the motors were enabled meanwhile (disable them first)"
            else:
                self._swap_sim(new)
            done.set()

    def _swap_sim(self, new) -> None:
        old = self.sim
        try:
            old.disable()
        except Exception:  # pragma: no cover
            pass
        self.sim = new
        self.link_changes.append((self.ticks * float(self.params.sample_time), "off" if self.decoupled else "on"))

    # ----------------------------------------------------------------- loop
    def run(self) -> None:
        """The device loop in the calling thread, until :meth:`stop` or ``duration_s``."""
        ts = float(self.params.sample_time)
        n_end = None if self.duration_s is None else int(round(self.duration_s / ts))
        wait = (
            f"Scheduler: sleep until {self.spin_s * 1e3:g} ms before each release, then spin"
            if self.spin_s > 0
            else "Scheduler: sleep to each release (no spin: the loop shares its interpreter)"
        )
        # unpinned: the host loop pins itself to the last CPU. SCHED_FIFO applies to this
        # thread; memory lock and gc pause to the process (a collection triggered by any
        # thread would stop the loop for tens of ms in a large process)
        ctx = RealtimeContext(fifo=self.realtime, cpu=None, gc_off=self.realtime, mlock=self.realtime, wait=wait)
        with ctx as rep:
            self.realtime_report = rep
            sched = self._sched = Scheduler(ts, spin_s=self.spin_s)
            self._serving.set()
            try:
                while not self._stop.is_set():
                    if n_end is not None and self.ticks >= n_end:
                        self.stopped_reason = "duration"
                        break
                    sched.wait()
                    if self._swap_request is not None:
                        self._take_swap()
                    if self._link_signal is not None:
                        self._take_link_signal()
                    if self.wait_for_host and self.enabled and not self._host_gone:
                        self._hold_for_host()
                    self.timer.start()
                    self._tick(ts)
                    self.timer.end()
            finally:
                self._note_stop()
                self.enabled = False
                self.applied_A = np.zeros(4)
                self.sim.disable()
        self.skipped_ticks = sched.skipped

    def _hold_for_host(self) -> None:
        """Hold this tick back until a datagram from the host is waiting, for at most
        ``host_wait_max_s`` (then the host counts as gone: ticks run on, the watchdog trips in
        ``watchdog_s`` of device time, until a valid command comes again)."""
        sock = self._sock
        try:
            if select.select([sock], [], [], 0)[0]:
                return
        except (OSError, ValueError):
            return
        t0 = time.perf_counter()
        while not self._stop.is_set():
            left = self.host_wait_max_s - (time.perf_counter() - t0)
            if left <= 0:
                self._host_gone = True
                self.hold_timeouts += 1
                break
            try:
                if select.select([sock], [], [], min(left, 0.002))[0]:
                    break
            except (OSError, ValueError):
                break
        held = time.perf_counter() - t0
        self.held_ticks += 1
        if held > self.held_max_s:
            self.held_max_s = held

    def _tick(self, ts: float) -> None:
        now_dev = self.ticks * ts  # device time at the start of this tick
        f = self.faults
        tf = self.fault_time(now_dev)
        if f.disconnect_after_s is not None and tf >= f.disconnect_after_s and not self.link_down:
            self.link_down = True
        self._receive(now_dev)
        if f.estop_at_s is not None and self.fault_time(now_dev) >= f.estop_at_s:
            self.estop = True
        since = now_dev - self._t_last_valid
        if self.enabled and since > self.watchdog_s:
            self.enabled = False
            self.watchdog = True
            self.watchdog_trips += 1
            self.watchdog_events.append((now_dev, since, time.perf_counter() - self._t_last_valid_wall, self.counters.received))
        if self.bound is not None and since > self.release_timeout_s:
            self._unbind()
        if self.estop:
            self.enabled = False
        if self.enabled:
            self.applied_A = self._cmd.copy()
            if not self.sim.enabled:
                self.sim.enable()
        else:
            self.applied_A = np.zeros(4)
            if self.sim.enabled:
                self.sim.disable()
        try:
            self.sim.command(self.applied_A)
        except MuninError as exc:  # the simulated mechanism broke (singular pose): a device fault
            first = self.fault_code != wire.FAULT_SIMULATION
            self.fault_code = wire.FAULT_SIMULATION
            self.fault_detail = str(exc)
            self.enabled = False
            self.applied_A = np.zeros(4)
            if first and self.on_fault is not None:  # (the host sees only 'device fault latched')
                self.on_fault(self.fault_detail)
        self.ticks += 1
        i = self.n_trace
        if i < self.trace_t.size:
            self.trace_t[i] = now_dev
            self.trace_since_cmd[i] = since
            self.trace_enabled[i] = self.enabled
            self.trace_watchdog[i] = self.watchdog
            self.trace_imax[i] = float(np.max(np.abs(self.applied_A)))
            self.n_trace = i + 1
        self._send_state(now_dev + ts)

    def fault_time(self, t_dev: float) -> float:
        """Time on the fault-injection clock: device time since the motors were first enabled
        (-inf before), so that a client that starts late still meets the injected faults."""
        return t_dev - self.t_first_enable_s

    def _unbind(self) -> None:
        self._last_session_id = self.session_id
        self.commands_missing_total += self.cmd_seq.lost
        self.bound = None
        self.session_id = None
        self.session_epoch = 0
        self.enabled = False
        self.watchdog = False
        self._cmd = np.zeros(4)
        self.cmd_seq = wire.SequenceFilter()
        self.releases += 1

    def _receive(self, now_dev: float) -> None:
        f = self.faults
        sock = self._sock
        lim = float(self.params.actuation.current_limit)
        while True:
            try:
                data, addr = sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self.link_down:
                self.lost_in += 1
                continue
            if f.loss > 0.0 and self._rng.random() < f.loss:
                self.lost_in += 1
                continue
            tf = self.fault_time(now_dev)
            if f.command_gap is not None and f.command_gap[0] <= tf < f.command_gap[0] + f.command_gap[1]:
                self.lost_in += 1
                continue
            c = self.counters
            c.received += 1
            cmd, why = wire.decode_command(data, lim, self.key)
            if cmd is None:
                c.drop(why)  # type: ignore[arg-type]
                continue
            addr = addr[:2]
            if self.key is not None:
                # version 2: a command names this boot (0 only while the host does not know it
                # yet, and then it may not enable) and a session epoch: a new session must be
                # newer than every earlier one, a bound session keeps its own
                if cmd.boot_id != self.boot_id and not (cmd.boot_id == 0 and cmd.flags == 0):
                    c.drop("replayed")
                    continue
                if self.bound is None and cmd.epoch <= self.max_epoch:
                    if cmd.release and cmd.epoch == self.max_epoch and cmd.session_id == self._last_session_id:
                        c.accepted += 1  # the ended session's release, repeated (the host sends it more than once)
                        continue
                    c.drop("replayed")
                    continue
                if self.bound is not None and cmd.session_id == self.session_id and cmd.epoch != self.session_epoch:
                    c.drop("replayed")
                    continue
            if self.bound is None:
                # a session must begin with the motors disabled
                if cmd.enable or cmd.release:
                    c.drop("wrong_session")
                    continue
                self.bound = addr
                self.session_id = cmd.session_id
                self.session_epoch = cmd.epoch
                self.max_epoch = max(self.max_epoch, cmd.epoch)
                if self.t_first_bind_s == math.inf:
                    self.t_first_bind_s = now_dev
                self.cmd_seq = wire.SequenceFilter()
            elif addr != self.bound:
                c.drop("wrong_sender")
                continue
            elif cmd.session_id != self.session_id:
                c.drop("wrong_session")
                continue
            if not self.cmd_seq.accept(cmd.seq):
                c.drop("old_seq")
                continue
            c.accepted += 1
            self._host_gone = False
            if self.enabled or self.watchdog:
                gap = now_dev - self._t_last_valid
                if gap > self.max_command_gap_s:
                    self.max_command_gap_s = gap
            self._t_last_valid = now_dev
            self._t_last_valid_wall = time.perf_counter()
            self.last_cmd_seq = cmd.seq
            if cmd.release:
                self._unbind()
                continue
            if cmd.flags & wire.FLAG_CLEAR_FAULT and not cmd.enable and self.fault_code != wire.FAULT_SIMULATION:
                self.fault_code = wire.FAULT_NONE
            if cmd.enable:
                if self.estop or self.fault_code != wire.FAULT_NONE or self.watchdog:
                    self.enabled = False  # refused: the status tells the host why
                    self._cmd = np.zeros(4)
                else:
                    self.enabled = True
                    if self.t_first_enable_s == math.inf:
                        self.t_first_enable_s = now_dev
                    self._cmd = np.array(cmd.current_A, dtype=float)
            else:
                self.enabled = False
                self.watchdog = False  # acknowledged by a disabled command
                self._cmd = np.zeros(4)

    def _send_state(self, t_dev: float) -> None:
        f = self.faults
        s = self.sim.read()
        counts = np.asarray(s.counts)
        counts = np.rint(counts).astype(np.int64) + self.encoder_offset_counts
        if f.glitch_at_s is not None and abs(self.fault_time(t_dev) - f.glitch_at_s) < 0.5 * self.params.sample_time:
            counts = counts.copy()
            counts[0] += f.glitch_counts
        limits = 0
        for i, pressed in enumerate(s.limit_switches):
            if pressed:
                limits |= 1 << i
        status = (
            (wire.STATUS_ENABLED if self.enabled else 0)
            | (wire.STATUS_ESTOP if self.estop else 0)
            | (wire.STATUS_FAULT if self.fault_code != wire.FAULT_NONE else 0)
            | (wire.STATUS_WATCHDOG if self.watchdog else 0)
            | (wire.STATUS_BOUND if self.bound is not None else 0)
        )
        self.seq += 1
        data = wire.encode_state(
            wire.State(
                seq=self.seq,
                device_time_ns=int(round(t_dev * 1e9)),
                boot_id=self.boot_id,
                counts=tuple(int(v) for v in counts),  # type: ignore[arg-type]
                limits=limits,
                status=status,
                fault_code=self.fault_code,
                last_cmd_seq=self.last_cmd_seq,
                current_A=tuple(float(v) for v in self.applied_A),  # type: ignore[arg-type]
                session_id=int(self.session_id or 0) if self.key is not None else 0,
                epoch=int(self.session_epoch) if self.key is not None else 0,
            ),
            self.key,
        )
        if self.bound is None or self.link_down:
            self._outq.clear()
            return
        now = time.perf_counter()
        copies = 2 if (f.duplicate > 0.0 and self._rng.random() < f.duplicate) else 1
        for _ in range(copies):
            if f.loss > 0.0 and self._rng.random() < f.loss:
                self.lost_out += 1
                continue
            self._outq.append((now + f.delay_s, data, self.bound))
        while self._outq and self._outq[0][0] <= now + 1e-6:
            _, d, addr = self._outq.popleft()
            try:
                self._sock.sendto(d, addr)
                self.sent += 1
            except OSError:
                pass

    # ----------------------------------------------------------------- report
    def report(self) -> dict:
        """Counters and timing of the device loop so far; once it stopped, ``enabled_at_stop``
        (were the motors on in its last tick: a host was commanding them) and
        ``applied_A_at_stop`` (the currents of that tick); ``None`` / ``[]`` while it runs."""
        return {
            "address": f"{self.address[0]}:{self.address[1]}",
            "boot_id": self.boot_id,
            "ticks": self.ticks,
            "states_sent": self.sent,
            "states_lost_injected": self.lost_out,
            "commands_lost_injected": self.lost_in,
            "commands_missing_seq": self.commands_missing_total + self.cmd_seq.lost,
            "skipped_releases": self._sched.skipped if self._sched is not None else 0,
            "wait_for_host": self.wait_for_host,
            "held_ticks": self.held_ticks,
            "held_max_s": self.held_max_s,
            "hold_timeouts": self.hold_timeouts,
            "watchdog_trips": self.watchdog_trips,
            "watchdog_s": self.watchdog_s,
            "max_command_gap_s": self.max_command_gap_s,
            "watchdog_events": [
                {"t_s": float(t), "since_command_s": float(g), "since_command_wall_s": float(w), "received": int(n)}
                for t, g, w, n in self.watchdog_events[:100]
            ],
            "releases": self.releases,
            "decoupled": self.decoupled,
            "link_changes": [{"t_s": float(t), "links": w} for t, w in self.link_changes],
            "enabled_at_stop": self.enabled_at_stop,
            "applied_A_at_stop": list(self.applied_A_at_stop),
            "wire_version": wire.VERSION if self.key is None else wire.VERSION_AUTH,
            "counters": self.counters.as_dict(),
            "timing": self.timer.summary(),
        }
