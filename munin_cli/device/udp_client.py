"""The UDP hardware client: :class:`UdpDevice` implements
:class:`munin_cli.device.base.HapticDevice` over the wire protocol (docs/wire-protocol.md).

- ``read()`` blocks for the next valid state datagram from the device's address and returns
  the newest one waiting (older ones still queued are skipped and counted ``stale``): the
  device paces the loop. No valid state for ``timeout_s`` (20 ms, the device file's
  ``safety.reply_timeout_s``) raises :class:`DeviceTimeout` (exit 1) naming the device, the
  last sequence number and what to check (:func:`reply_timeout_advice`); when states were
  waiting unread the message says that this host stalled, not the device.
- ``command(currents)`` clips to the current limit, applies the start-up ramp (for
  ``ramp_s`` after ``enable()`` the allowed magnitude grows linearly from 0 to the limit, so
  there is no step at enable) and sends one command datagram.
- ``enable()`` refuses before homing (``require_homing``; offsets from
  ``<data-dir>/homing/<device>.toml`` whose boot id matches the device's), with the e-stop
  pressed or a fault latched, then sends ENABLE with zero current until the device reports
  enabled (at most 50 ms, or the reply timeout if longer).
- ``disable()`` sends zero current with ENABLE clear (three times: a lost datagram must not
  leave the motors on; the device's watchdog is the last line); ``close()`` disables, sends
  RELEASE and closes the socket.

Counters (:meth:`link_stats`): states received / accepted, dropped by reason (size, magic,
version, CRC, value, sender), ``lost`` (gaps in the device's sequence numbers), ``late``
(states older than one already used: reordered or duplicated), ``stale`` (skipped for a newer
one), ``commands_not_applied`` (gaps in the device's last-applied command number).

Stale states: every state echoes the last command the device applied; a state that does not
reflect a command the host sent more than ``timeout_s`` ago (a link that delays the datagrams
by more than the reply timeout, although they keep coming) is a link fault too
(:class:`DeviceTimeout`, counted ``stale_echo``): the loop must not act on states that old.

Authentication (wire protocol version 2, docs/wire-protocol.md): with the device's key
(``key``, or the key file ``key_file``, or ``<data-dir>/keys/<device name>.key`` when it
exists) every datagram carries an HMAC tag; states that do not verify are dropped as
``bad_auth``, states of another session as ``replayed``. Without a key the client speaks
version 1 and warns once that the link is not authenticated.

Per-tick timing: ``read()`` returning starts a tick, ``command()`` ends it
(:class:`munin_cli.device.realtime.TickTimer`); :attr:`timing_columns` and
:meth:`timing_values` give the ``period_s``, ``compute_s`` and ``late`` log columns of the last
tick, :meth:`run_metadata` the summary for ``run.toml``.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from munin_cli.device import wire
from munin_cli.device.base import ESTOP_NEXT_STEP, CommandResult, DeviceClosed, DeviceError, DeviceFault, HapticDevice, Sample, status_of
from munin_cli.device.realtime import TickTimer, format_summary
from munin_cli.errors import InputError

perf = time.perf_counter
_ZERO4 = (0.0, 0.0, 0.0, 0.0)
#: the addresses already warned about in this process for speaking wire protocol version 1: the
#: warning is said once per address, not once per run (a validation said it before every run,
#: `munin home` twice)
_WARNED_V1: set[str] = set()
_SENT_RING = 4096  # send times kept: 4 s of commands at 1 kHz
_last_epoch = 0


def _next_epoch() -> int:
    """The epoch of a new session (wire protocol version 2): the host's UNIX time in ns, and
    strictly newer than the last one this process used."""
    global _last_epoch
    _last_epoch = max(time.time_ns(), _last_epoch + 1)
    return _last_epoch


def reply_timeout_advice(timeout_s: float, *, host_stalled: bool = False) -> str:
    """What to check after a reply-timeout stop (part of the :class:`DeviceTimeout` message)."""
    limit = f"the device file's `safety.reply_timeout_s` (now {timeout_s:g} s; at most 1 s)"
    rt = "this host's real-time setup (`munin hold` reports whether the machine is fit and what to change: SCHED_FIFO, an isolated CPU, other load)"
    if host_stalled:
        return f"check {rt}; on a machine that stalls for longer than the limit raise {limit}"
    return f"check the device (power, e-stop, fault) and the link, {rt}, and {limit}"


def watchdog_advice(url: str = "the device") -> str:
    """What to check after the device's watchdog stopped a run (homing, ``munin hold``)."""
    return (
        f"no command from this host reached {url} within its watchdog time, so it zeroed the currents: check this host's real-time "
        "setup (`munin hold` reports whether the machine is fit and what to change: SCHED_FIFO, an isolated CPU, other load); the "
        "watchdog is a device setting (5 ms on the Munin); the emulator's is `munin emulate-device --watchdog-ms` "
        "(DeviceEmulator(watchdog_s=...)): give it 50 ms or more on a machine without a real-time kernel"
    )


class DeviceTimeout(DeviceError):
    """No valid state datagram from the device within the timeout (exit 1; the session ends
    the run as ``device_fault`` with this message)."""


class NotHomed(DeviceFault):
    """Motors may not be enabled before homing (exit 1)."""


class UdpDevice(HapticDevice):
    """The Munin over UDP (see the module docstring)."""

    lockstep = False
    has_truth = False
    decoupled = False
    timing_columns: tuple[tuple[str, str], ...] = (("period_s", "f8"), ("compute_s", "f8"), ("late", "bool"))

    def __init__(
        self,
        params,
        host: str,
        port: int,
        *,
        timeout_s: float = 0.020,
        connect_timeout_s: float = 1.0,
        data_dir: str | Path | None = None,
        require_homing: bool = True,
        offsets_rad=None,
        current_limit_A: float | None = None,
        ramp_s: float = 0.2,
        session_id: int | None = None,
        realtime: bool = True,
        key: bytes | None = None,
        key_file: str | Path | None = None,
    ):
        super().__init__(params)
        if key is None and key_file is None and data_dir is not None and wire.key_path(data_dir, params.name).exists():
            key_file = wire.key_path(data_dir, params.name)
        #: where this host's key came from (for the connection's error): a path, "given", or
        #: the path looked for in vain (version 1)
        self._key_source = (str(key_file) if key_file is not None else "given" if key is not None else
                            str(wire.key_path(data_dir, params.name)) if data_dir is not None else "")
        if key is None and key_file is not None:
            key = wire.load_key(key_file)
        if key is not None and len(key) != wire.KEY_BYTES:
            raise InputError(f"key: expected {wire.KEY_BYTES} bytes, got {len(key)}", field="key")
        self.key = key
        self.wire_version = wire.VERSION if key is None else wire.VERSION_AUTH
        if key is None and f"{host}:{port}" not in _WARNED_V1:
            from munin_cli.errors import warn

            _WARNED_V1.add(f"{host}:{port}")
            where = f" (put the device's key in {wire.key_path(data_dir, params.name)})" if data_dir is not None else ""
            warn(f"udp://{host}:{port}: wire protocol version 1: the link is not authenticated, anyone who can reach the "
                 f"device can command it; use version 2 with a key file{where} (docs/wire-protocol.md)")
        self.host, self.port = host, int(port)
        self.url = f"udp://{host}:{port}"
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.data_dir = Path(data_dir) if data_dir is not None else None
        self.require_homing = bool(require_homing)
        if current_limit_A is not None:
            self._current_limit_A = min(float(current_limit_A), self._current_limit_A)
        self.ramp_s = max(0.0, float(ramp_s))
        self.session_id = int(session_id) if session_id is not None else int.from_bytes(os.urandom(4), "little") or 1
        self.epoch = _next_epoch()  # version 2: newer than every earlier session of this host
        try:
            infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise InputError(f"device: cannot resolve {host!r} ({exc.strerror})", field="device") from None
        self._peer = infos[0][4][:2]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1" if self._peer[0].startswith("127.") else "0.0.0.0", 0))
        self.counters = wire.WireCounters()
        self.seq_filter = wire.SequenceFilter()
        self.stale = 0
        self.commands_not_applied = 0
        self._last_applied_seq = 0
        self._cmd_seq = 0
        self._t_last_send = -math.inf
        self._t_sent = [-math.inf] * _SENT_RING  # send time of command seq, by seq % ring
        self.stale_echo = 0
        self._closed = False
        self._enabled = False
        self._enable_t = 0.0
        self._n_since_enable = 0
        self._state: wire.State | None = None
        self._t_state = -math.inf
        self.boot_id: int | None = None
        self.homing = None
        self.timer = TickTimer(self._sample_time_s)
        self._last_timing = (math.nan, math.nan, False)
        self.end_detail = ""
        self.realtime = bool(realtime)
        self._rt = None
        self._rt_threads = 0
        self.realtime_report = None
        self._connect()
        if offsets_rad is not None:
            self._offsets_rad = np.asarray(offsets_rad, dtype=float).copy()
            self._homed = True
        else:
            self._homed = False
            if self.data_dir is not None:
                self._load_offsets()

    # ----------------------------------------------------------------- link
    def _send(self, flags: int, currents=_ZERO4) -> None:
        self._cmd_seq += 1
        data = wire.encode_command(wire.Command(self._cmd_seq, self.session_id, flags, tuple(currents), self.epoch,
                                                self.boot_id or 0), self.key)
        self._t_last_send = t = perf()
        self._t_sent[self._cmd_seq % _SENT_RING] = t
        try:
            self._sock.sendto(data, self._peer)
        except OSError as exc:
            raise DeviceError(f"{self.url}: cannot send ({exc.strerror or exc})") from None

    def _accept(self, data: bytes, addr) -> wire.State | None:
        c = self.counters
        c.received += 1
        st, why = wire.decode_state(data, self.key)
        if st is None:
            c.drop(why)  # type: ignore[arg-type]
            return None
        if tuple(addr[:2]) != self._peer:
            c.drop("wrong_sender")
            return None
        if self.key is not None and st.session_id and (st.session_id != self.session_id or st.epoch != self.epoch):
            c.drop("replayed")  # authentic, but a state of another session (recorded and sent again)
            return None
        if self.boot_id is not None and st.boot_id != self.boot_id:
            c.drop("wrong_session")
            return None
        if not self.seq_filter.accept(st.seq):
            c.drop("old_seq")
            return None
        c.accepted += 1
        return st

    def _wait_state(self, deadline: float) -> wire.State | None:
        """The newest valid state that arrives before ``deadline`` (perf_counter), or None."""
        sock = self._sock
        got = None
        while got is None:
            left = deadline - perf()
            if left <= 0:
                return None
            sock.settimeout(left)
            try:
                data, addr = sock.recvfrom(256)
            except socket.timeout:
                return None
            except OSError as exc:
                raise DeviceError(f"{self.url}: receive failed ({exc.strerror or exc})") from None
            got = self._accept(data, addr)
        # drain: a newer state waiting means this one is already stale
        sock.setblocking(False)
        try:
            while True:
                try:
                    data, addr = sock.recvfrom(256)
                except (BlockingIOError, InterruptedError):
                    break
                newer = self._accept(data, addr)
                if newer is not None:
                    self.stale += 1
                    got = newer
        finally:
            sock.setblocking(True)
        return got

    def _answered(self, seq: int, deadline: float) -> bool:
        """Whether a state that has applied command ``seq`` (a disabled command just sent) or a
        later one arrives before ``deadline``, the disabled command repeated every 5 ms without
        one (a lost datagram is not taken for a released session); the states read are noted."""
        while perf() < deadline:
            st = self._wait_state(min(deadline, perf() + 0.005))
            if st is None:
                self._send(0)
                continue
            self._note_state(st)
            if st.last_cmd_seq >= seq:
                return True
        return False

    def _note_state(self, st: wire.State) -> None:
        self._state = st
        self._t_state = perf()
        if st.last_cmd_seq > self._last_applied_seq + 1 and self._last_applied_seq > 0:
            self.commands_not_applied += st.last_cmd_seq - self._last_applied_seq - 1
        if st.last_cmd_seq > self._last_applied_seq:
            self._last_applied_seq = st.last_cmd_seq

    def _connect(self) -> None:
        deadline = perf() + self.connect_timeout_s
        while perf() < deadline:
            self._send(0)
            st = self._wait_state(min(deadline, perf() + 0.05))
            if st is not None:
                self.boot_id = st.boot_id
                self._note_state(st)
                return
        self._sock.close()
        self._closed = True
        raise DeviceTimeout(self._no_reply_text())

    def _no_reply_text(self) -> str:
        """Why a connection may get no reply: the protocol is silent to a host the device drops
        (docs/wire-protocol.md: bound to another host, other wire version, other key), so all of
        these are named, with this host's version and key file; states that did come back but
        were dropped here are counted."""
        if self.key is None:
            mine = "wire version 1, no key" + (f" (none at {self._key_source})" if self._key_source else "")
        else:
            mine = "wire version 2, key " + ("given by the caller" if self._key_source == "given" else f"from {self._key_source}")
        c = self.counters.as_dict()
        dropped = {k: c[k] for k in wire.DROP_REASONS if c.get(k)}
        back = (f"; {c['received']} datagrams came back and were dropped here ("
                + ", ".join(f"{k} {n}" for k, n in dropped.items()) + ")") if c["received"] and dropped else ""
        return (f"{self.url}: no reply from the device within {self.connect_timeout_s:.1f} s: it is off or unreachable, or bound to "
                f"another host (one host at a time: another session may be driving it), or it speaks another wire version or "
                f"key than this host ({mine}){back}; docs/wire-protocol.md")

    # ----------------------------------------------------------------- homing
    def _load_offsets(self) -> None:
        from munin_cli.device.homing import load_homing

        rec = load_homing(self.data_dir, self.params.name)  # type: ignore[arg-type]
        if rec is None:
            self.homing_problem = f"no homing record under {self.data_dir}/homing/ (run `munin home --device {self.url}`)"
            return
        if rec.boot_id != self.boot_id:
            self.homing_problem = (
                f"the homing record of {rec.homed_utc} belongs to boot id {rec.boot_id:#010x}, the device reports "
                f"{self.boot_id:#010x} (power cycled): run `munin home --device {self.url}`"
            )
            return
        self.homing = rec
        self._offsets_rad = np.asarray(rec.offsets_rad, dtype=float)
        self._homed = True

    homing_problem = "not homed"

    def _switch_problem(self, st: wire.State) -> str | None:
        """A limit switch that contradicts the homed angles (an encoder slipped, or offsets of
        another device), or None; nothing to check without a [homing] section."""
        from munin_cli.device.homing import check_switches_agree, load_homing_config

        if "homing" not in self.params.extra:
            return None
        cfg = load_homing_config(self.params)
        q = np.array(st.counts, dtype=float) * self._rad_per_count + self._offsets_rad
        switches = [bool(st.limits >> i & 1) for i in range(4)]
        return check_switches_agree(cfg, q, switches, margin_rad=0.02)

    @property
    def homed(self) -> bool:
        return self._homed

    def set_offsets(self, offsets_rad) -> None:
        """Use these homing offsets [rad] (after :func:`munin_cli.jobs.hardware.homing_runs`)."""
        self._offsets_rad = np.asarray(offsets_rad, dtype=float).copy()
        self._homed = True

    # ----------------------------------------------------------------- interface
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def closed(self) -> bool:
        return self._closed

    def _sample(self, st: wire.State) -> Sample:
        counts = np.array(st.counts, dtype=np.int64)
        status = status_of(st.enabled, st.estop, st.fault, st.watchdog)
        switches = (bool(st.limits & 1), bool(st.limits & 2), bool(st.limits & 4), bool(st.limits & 8))
        return Sample(
            st.device_time_ns * 1e-9,
            counts,
            counts * self._rad_per_count + self._offsets_rad,
            switches,
            status,
            np.array(st.current_A),
            None,
        )

    def read(self) -> Sample:
        if self._closed:
            raise DeviceClosed("read() on a closed device")
        now = perf()
        if now - self._t_last_send > 0.01:
            # the host was idle (set-up between calls): keep the binding alive, restart the clock
            if not self._enabled:
                self._send(0)
            deadline = now + self.timeout_s
        else:
            deadline = self._t_state + self.timeout_s
        st = self._wait_state(deadline)
        if st is None:
            last = self._state.seq if self._state is not None else 0
            silent = perf() - self._t_state
            waiting = self._count_waiting()
            if waiting:
                # the device did send: this host did not run its loop in time (the stalled
                # tick counts in the timing, as the one that saw the watchdog below)
                if self._enabled:
                    self.timer.start()
                    self._last_timing = self.timer.end()
                self.end_detail = (
                    f"no state from {self.url} handled for {self.timeout_s * 1e3:.0f} ms: run stopped {silent * 1e3:.1f} ms after "
                    f"the last state (seq {last}) although {waiting} newer states were waiting: this host stalled, not the device; "
                    + reply_timeout_advice(self.timeout_s, host_stalled=True)
                )
            else:
                self.end_detail = (
                    f"no reply from {self.url} for {self.timeout_s * 1e3:.0f} ms: run stopped {silent * 1e3:.1f} ms after "
                    f"the last state (seq {last}); " + reply_timeout_advice(self.timeout_s)
                )
            self._enabled = False
            raise DeviceTimeout(self.end_detail)
        self._note_state(st)
        if self._enabled:
            self._check_echo(st)
        self.timer.start(self._t_state)
        if self._rt is not None and threading.active_count() != self._rt_threads:
            self._rt_threads = self._rt.adopt_threads()  # a new thread (the log writer's) may hold the GIL
        if self._enabled and (st.estop or st.fault or st.watchdog or not st.enabled):
            self._enabled = False  # the device disabled itself; the status says why
            if st.watchdog and not (st.estop or st.fault):
                self.end_detail = f"device watchdog expired: {watchdog_advice(self.url)}"
            # the session stops on this state without commanding it: end its tick here, so
            # that the stall before it (the watchdog's cause, as a rule) is in the timing
            self._last_timing = self.timer.end()
        return self._sample(st)

    def _check_echo(self, st: wire.State) -> None:
        """A state is as old as the first command it does not reflect yet: if the host sent a
        command more than the reply timeout ago that the device had still not applied when it
        sent this state (the state echoes an older one), the link delays the datagrams by more
        than the reply timeout: a link fault. (A state echoing the newest command sent is
        fresh, however long ago that was: then the host, not the link, was slow.)"""
        seq = st.last_cmd_seq
        lag = self._cmd_seq - seq
        if lag <= 0:
            return
        age = self._t_state - self._t_sent[(seq + 1) % _SENT_RING] if lag < _SENT_RING else math.inf
        if age > self.timeout_s:
            self.stale_echo += 1
            self._enabled = False
            self.end_detail = (
                f"state from {self.url} too old: the device had not applied command {seq + 1}, sent "
                + (f"{age * 1e3:.1f} ms" if math.isfinite(age) else "long")
                + f" ago, more than the reply timeout {self.timeout_s * 1e3:.0f} ms (the link delays the datagrams): run stopped; "
                + reply_timeout_advice(self.timeout_s)
            )
            raise DeviceTimeout(self.end_detail)

    def _count_waiting(self) -> int:
        """How many valid states are waiting unread (after a timeout: did the host stall?)."""
        n = 0
        sock = self._sock
        sock.setblocking(False)
        try:
            while True:
                try:
                    data, addr = sock.recvfrom(256)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if self._accept(data, addr) is not None:
                    n += 1
        finally:
            sock.setblocking(True)
        return n

    def command(self, currents_A) -> CommandResult:
        if self._closed:
            raise DeviceClosed("command() on a closed device")
        c = [float(v) for v in currents_A]
        if len(c) != 4:
            raise InputError(f"currents: expected 4 values, got {len(c)}")
        clipped = False
        if not all(math.isfinite(v) for v in c):
            self._enabled = False
            self._send(0)
            res = CommandResult(np.zeros(4), False, False)
        elif not self._enabled:
            lim = self._current_limit_A
            clipped = any(abs(v) > lim for v in c)
            self._send(0)
            res = CommandResult(np.zeros(4), clipped, False)
        else:
            lim = self._current_limit_A
            self._n_since_enable += 1
            if self.ramp_s > 0:
                lim = lim * min(1.0, self._n_since_enable * self._sample_time_s / self.ramp_s)
            out = []
            for v in c:
                if v > lim:
                    v, clipped = lim, True
                elif v < -lim:
                    v, clipped = -lim, True
                out.append(v)
            self._send(wire.FLAG_ENABLE, out)
            res = CommandResult(np.array(out), clipped, True)
        self._last_timing = self.timer.end()
        return res

    def enable(self) -> None:
        if self._closed:
            raise DeviceClosed("enable() on a closed device")
        if self.require_homing and not self._homed:
            raise NotHomed(f"motors not enabled: {self.url} is not homed ({self.homing_problem})")
        st = self._state
        if st is not None and st.estop:
            raise DeviceFault(f"enable() refused: e-stop pressed on {self.url}: {ESTOP_NEXT_STEP}")
        if st is not None and st.fault:
            raise DeviceFault(f"enable() refused: device fault {st.fault_code} latched on {self.url}")
        if st is not None and self.require_homing:
            problem = self._switch_problem(st)
            if problem:
                raise NotHomed(
                    f"motors not enabled: the homing offsets of {self.url} disagree with its limit switches ({problem}); "
                    f"run `munin home --device {self.url}`"
                )
        if st is not None and st.watchdog:
            self._send(0)  # acknowledge the watchdog with a disabled command first
        self._enter_realtime()  # before the motors are on: gc.collect() takes time
        self._send(0)
        # the device answers within a tick or two; allow the reply timeout if it is longer
        window_s = max(0.05, self.timeout_s)
        if self.key is not None and not self._answered(self._cmd_seq, perf() + window_s):
            # no state answers that command: an unbound device sends nothing (what waited in the
            # socket is older). It released this session, idle for its release timeout (0.5 s)
            # while this host prepared the run (on a loaded machine the imports and the log
            # writer's first Parquet write can take that long), and refuses that session's
            # epoch from now on as replayed: begin a new session (a DeviceTimeout if the device
            # is really gone)
            self.epoch = _next_epoch()
            try:
                self._connect()
            except BaseException:
                self._leave_realtime()
                raise
        deadline = perf() + window_s
        while perf() < deadline:
            self._send(wire.FLAG_ENABLE, _ZERO4)
            st2 = self._wait_state(min(deadline, perf() + 0.005))
            if st2 is None:
                continue
            self._note_state(st2)
            if st2.estop:
                self._leave_realtime()
                raise DeviceFault(f"enable() refused: e-stop pressed on {self.url}: {ESTOP_NEXT_STEP}")
            if st2.enabled:
                self._enabled = True
                self._n_since_enable = 0
                self._enable_t = perf()
                self.reset_stats()
                # answer the state that reported enabled (zero current): every state handed out
                # gets a command before the next is waited for, as a device that waits for a
                # late host (the emulator's wait_for_host) expects
                self._send(wire.FLAG_ENABLE, _ZERO4)
                return
        self._send(0)
        self._leave_realtime()
        raise DeviceFault(f"enable() refused: {self.url} did not report enabled within {window_s * 1e3:.0f} ms")

    def disable(self) -> None:
        self._enabled = False
        if not self._closed:
            for _ in range(3):
                try:
                    self._send(0)
                except DeviceError:
                    break
        self._leave_realtime()

    def _enter_realtime(self) -> None:
        """While the motors are enabled: SCHED_FIFO and one CPU where allowed, memory locked,
        no garbage collection (:class:`munin_cli.device.realtime.RealtimeContext`)."""
        if not self.realtime or self._rt is not None:
            return
        from munin_cli.device.realtime import RealtimeContext

        self._rt = RealtimeContext(
            other_threads=True,
            wait=f"device-paced: blocking receive of the next state (limit {self.timeout_s * 1e3:g} ms, safety.reply_timeout_s)"
        )
        self.realtime_report = self._rt.__enter__()
        self._rt_threads = threading.active_count()
        if self.realtime_report.notes:
            import sys

            print(f"munin: real-time: {'; '.join(self.realtime_report.notes)}", file=sys.stderr)

    def _leave_realtime(self) -> None:
        if self._rt is not None:
            rt, self._rt = self._rt, None
            rt.__exit__(None, None, None)

    def close(self) -> None:
        if self._closed:
            return
        self.disable()
        for _ in range(3):
            try:
                self._send(wire.FLAG_RELEASE)
            except DeviceError:
                break
        self._sock.close()
        self._closed = True

    # ----------------------------------------------------------------- reporting
    def reset_stats(self) -> None:
        """Start the link counters and the tick timing afresh (done at ``enable()``, so that
        the numbers describe the run, not the set-up before it)."""
        self.counters = wire.WireCounters()
        last = self.seq_filter.last
        self.seq_filter = wire.SequenceFilter(last=last)
        self.stale = 0
        self.commands_not_applied = 0
        self.timer = TickTimer(self._sample_time_s)
        self._last_timing = (math.nan, math.nan, False)

    def timing_values(self) -> tuple[float, float, bool]:
        """``(period_s, compute_s, late)`` of the last ended tick."""
        return self._last_timing

    def link_stats(self) -> dict:
        c = self.counters.as_dict()
        return {
            "states_received": c["received"],
            "states_accepted": c["accepted"],
            "states_dropped": c["dropped"],
            "dropped_by_reason": {k: c[k] for k in wire.DROP_REASONS},
            "lost": self.seq_filter.lost,
            "late": self.seq_filter.old,
            "duplicates": self.seq_filter.duplicates,
            "stale": self.stale,
            "stale_echo": self.stale_echo,
            "wire_version": self.wire_version,
            "commands_sent": self._cmd_seq,
            "commands_not_applied": self.commands_not_applied,
        }

    def run_metadata(self) -> dict:
        """Timing summary and link counters for ``run.toml`` (``[hardware]``)."""
        return {
            "address": f"{self.host}:{self.port}",
            "boot_id": int(self.boot_id or 0),
            "homed_utc": self.homing.homed_utc if self.homing is not None else "",
            "timing": self.timer.summary(),
            "link": self.link_stats(),
            "realtime": self.realtime_report.as_dict() if self.realtime_report is not None else {},
        }

    def summary_line(self) -> str:
        ls = self.link_stats()
        return f"{format_summary(self.timer.summary())}; {ls['lost']} lost, {ls['late']} late, {ls['stale']} stale packets"


class TimedController:
    """Wraps a session controller so that the UDP device's per-tick timing is logged: its
    columns are the controller's plus ``period_s``, ``compute_s``, ``late``; its log values are
    read after ``command()`` (the session logs a tick after commanding it)."""

    def __init__(self, controller, device: UdpDevice):
        self.controller = controller
        self.device = device
        self.columns = tuple(getattr(controller, "columns", ())) + tuple(c for c, _ in device.timing_columns)
        self._step = controller.step
        self._log = controller.log_values

    def step(self, sample):
        return self._step(sample)

    def log_values(self) -> tuple:
        p, c, late = self.device.timing_values()
        return (*self._log(), p, c, 1.0 if late else 0.0)

    def __getattr__(self, name):
        return getattr(self.controller, name)
