"""Fixed-rate scheduling, per-tick timing and the host's real-time set-up for the 1 kHz loops
(session, emulator), and the verdict whether a machine is fit for hardware sessions.

- :func:`realtime_setup` / :class:`RealtimeContext`: takes what the OS offers and reports what
  it got (:class:`RealtimeReport`, recorded as ``[hardware.realtime]`` in ``run.toml``), each
  attempt that fails (no permission, not Linux) is a note in :attr:`RealtimeReport.notes`
  instead of an error:

  * ``SCHED_FIFO`` at ``priority`` (``os.sched_setscheduler``; needs root, ``CAP_SYS_NICE``
    or an ``rtprio`` limit);
  * CPU affinity (``os.sched_setaffinity``): an isolated CPU (``isolcpus=``, listed in
    ``/sys/devices/system/cpu/isolated``) if there is one, else the last allowed CPU; only
    with ``SCHED_FIFO`` or an isolated CPU (pinned at normal priority, a loop could not
    escape a CPU that another process loads);
  * memory locked with ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`` (Linux, through
    ``ctypes``; see :func:`lock_memory`), so that no page the loop uses is paged out; counted
    per process, ``munlockall`` when the last context leaves;
  * garbage collection off: ``gc.freeze()`` moves every existing object out of the
    collector's reach and ``gc.disable()`` stops automatic collections; on exit the collector
    is switched back on, the frozen objects are released and one ``gc.collect()`` runs,
    between runs, never inside.

  The previous policy, affinity and gc state are restored on exit.
- :class:`Scheduler`: releases ticks at ``t0 + k * period`` with a hybrid wait: ``time.sleep``
  until ``spin_s`` before the release, then a spin on ``time.perf_counter``. A tick released
  more than one period late is skipped (counted in ``skipped``), so a stall does not cause a
  burst of catch-up ticks. With ``spin_s = 0`` it only sleeps (for loops that share the
  interpreter with another thread: a spinning thread holds the GIL).
- :class:`TickTimer`: per-tick ``period_s`` (start to start), ``compute_s`` (start to end)
  and ``late`` (the tick's work ended after its deadline ``start + period``, or the tick
  started more than half a period after the previous one was due); :meth:`TickTimer.summary`
  gives the jitter of the period (``|period_s - T|``) p50 / p99 / max, the compute time p50 /
  p99 / max and the count of missed deadlines.
- :func:`fitness_verdict` (pure): timing summary + real-time report + system facts
  (:func:`system_facts`) against :data:`FIT_THRESHOLDS` -> fit or not, which figure failed,
  what to change (``munin hold`` prints it).
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

perf = time.perf_counter


@dataclass
class RealtimeReport:
    """What :class:`RealtimeContext` achieved (``[hardware.realtime]`` of ``run.toml``)."""

    fifo: bool = False
    priority: int = 0
    cpu: int | None = None
    cpu_isolated: bool = False
    memory_locked: bool = False
    memory_lock: str = ""
    gc_frozen: bool = False
    switch_interval_s: float = math.nan
    threads_moved: int = 0
    wait: str = ""
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "sched_fifo": self.fifo,
            "priority": self.priority,
            "cpu_affinity": -1 if self.cpu is None else self.cpu,
            "cpu_isolated": self.cpu_isolated,
            "memory_locked": self.memory_locked,
            "memory_lock": self.memory_lock,
            "gc_disabled": self.gc_frozen,
            "switch_interval_s": self.switch_interval_s if self.switch_interval_s == self.switch_interval_s else sys.getswitchinterval(),
            "other_threads_on_cpu": self.threads_moved,
            "wait": self.wait,
            "notes": "; ".join(self.notes),
        }


MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4  # <sys/mman.h> on Linux
_mlock_lock = threading.Lock()
_mlock_users = 0
_mlock_flags = ""


def _libc():
    import ctypes
    import ctypes.util

    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`` for this process (counted: nested
    callers share one lock); None on success, else why not (a note, not an error).

    ``MCL_ONFAULT`` (Linux >= 4.4; without it on older kernels): every page the process has
    touched stays resident and every page it touches from now on is locked when first
    touched, but mappings reserved and never used are not filled in. (pyarrow's allocator
    reserves a 1 GB arena: filling it in took 2 to 3 s and 1.3 GB per process here.)"""
    global _mlock_users, _mlock_flags
    if not sys.platform.startswith("linux"):
        return "memory not locked (mlockall is Linux-only here)"
    import ctypes

    with _mlock_lock:
        if _mlock_users > 0:
            _mlock_users += 1
            return None
        try:
            libc = _libc()
            rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)
            flags = "MCL_CURRENT|MCL_FUTURE|MCL_ONFAULT"
            if rc != 0 and ctypes.get_errno() == 22:  # EINVAL: a kernel without MCL_ONFAULT
                rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
                flags = "MCL_CURRENT|MCL_FUTURE"
        except (OSError, AttributeError) as exc:  # pragma: no cover - no libc
            return f"memory not locked (mlockall unavailable: {exc})"
        if rc != 0:
            err = ctypes.get_errno()
            hint = " (raise the memlock limit: `ulimit -l unlimited` or memlock in /etc/security/limits.conf)" if err in (1, 11, 12) else ""
            return f"memory not locked (mlockall: {os.strerror(err)}){hint}"
        _mlock_users = 1
        _mlock_flags = flags
        return None


def memory_lock_flags() -> str:
    """The flags of the current :func:`lock_memory` ("" when not locked)."""
    return _mlock_flags if _mlock_users > 0 else ""


def unlock_memory() -> None:
    """Undo one successful :func:`lock_memory` (``munlockall`` when the last user leaves)."""
    global _mlock_users
    with _mlock_lock:
        if _mlock_users <= 0:
            return
        _mlock_users -= 1
        if _mlock_users == 0:
            try:
                _libc().munlockall()
            except (OSError, AttributeError):  # pragma: no cover
                pass


def isolated_cpus(path: str = "/sys/devices/system/cpu/isolated") -> list[int]:
    """CPUs isolated from the scheduler's load balancing (``isolcpus=``), [] if none/unknown."""
    try:
        text = open(path, encoding="ascii").read().strip()
    except OSError:
        return []
    return parse_cpu_list(text)


def parse_cpu_list(text: str) -> list[int]:
    """``"1,3-5"`` -> [1, 3, 4, 5] (the kernel's CPU list format)."""
    out: list[int] = []
    for part in text.strip().split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        try:
            out.extend(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            continue
    return out


class RealtimeContext:
    """``with RealtimeContext(...) as report:`` around a real-time loop (see the module
    docstring). ``fifo=False`` / ``cpu=None`` / ``mlock=False`` / ``gc_off=False`` skip those
    attempts; ``cpu=-1`` picks an isolated CPU or the last allowed one. ``wait`` describes how
    the loop waits for its deadline (recorded in the report). The previous scheduler policy,
    affinity, memory lock and gc state are restored on exit."""

    def __init__(
        self,
        *,
        fifo: bool = True,
        priority: int = 50,
        cpu: int | None = -1,
        gc_off: bool = True,
        mlock: bool = True,
        switch_interval_s: float | None = 2e-4,
        other_threads: bool = False,
        wait: str = "",
    ):
        self.fifo = fifo
        self.priority = priority
        self.cpu = cpu
        self.gc_off = gc_off
        self.mlock = mlock
        self.switch_interval_s = switch_interval_s
        self.other_threads = other_threads
        self._old_switch = None
        self._old_threads: list = []
        self._moved: set = set()
        self.report = RealtimeReport(wait=wait)
        self._old_policy = None
        self._old_affinity = None
        self._locked = False
        self._gc_was_enabled = gc.isenabled()

    def __enter__(self) -> RealtimeReport:
        rep = self.report
        if self.fifo:
            if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
                try:
                    self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                    prio = min(self.priority, os.sched_get_priority_max(os.SCHED_FIFO))
                    # threads the loop starts (the log writer) must not inherit SCHED_FIFO:
                    # at the same priority on the loop's CPU they would hold it off for as
                    # long as they compute; reset to normal priority they only run while the
                    # loop waits, and give the GIL back within the switch interval
                    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
                    os.sched_setscheduler(0, policy, os.sched_param(prio))
                    rep.fifo, rep.priority = True, prio
                except (PermissionError, OSError) as exc:
                    self._old_policy = None
                    rep.notes.append(
                        f"SCHED_FIFO not available ({exc.strerror or exc}); running at normal priority "
                        "(run as root, or allow it: rtprio in /etc/security/limits.conf, or setcap cap_sys_nice+ep on the interpreter)"
                    )
            else:
                rep.notes.append("SCHED_FIFO not supported on this system; running at normal priority")
        if self.cpu is not None:
            if hasattr(os, "sched_setaffinity"):
                try:
                    cpus = sorted(os.sched_getaffinity(0))
                    iso = [c for c in isolated_cpus() if c in set(cpus) | set(range(os.cpu_count() or 1))]
                    if self.cpu == -1:
                        target = iso[-1] if iso else cpus[-1]
                    else:
                        target = self.cpu
                    isolated = target in iso
                    if not (rep.fifo or isolated):
                        rep.notes.append(
                            "CPU affinity not set: without SCHED_FIFO or an isolated CPU, pinning would tie the loop to a CPU other processes may load"
                        )
                    else:
                        self._old_affinity = set(cpus)
                        os.sched_setaffinity(0, {target})
                        rep.cpu, rep.cpu_isolated = target, isolated
                except (PermissionError, OSError, ValueError) as exc:
                    self._old_affinity = None
                    rep.notes.append(f"CPU affinity not set ({exc})")
            else:
                rep.notes.append("CPU affinity not supported on this system")
        if self.other_threads and rep.fifo and rep.cpu is not None:
            self._take_other_threads(rep)
        if self.mlock:
            why = lock_memory()
            if why is None:
                self._locked = rep.memory_locked = True
                rep.memory_lock = memory_lock_flags()
            else:
                rep.notes.append(why)
        if self.switch_interval_s is not None:
            # another thread of this interpreter (the log writer) holding the GIL would keep
            # the loop waiting for the default 5 ms switch interval
            self._old_switch = set_switch_interval(self.switch_interval_s)
            rep.switch_interval_s = self.switch_interval_s
        if self.gc_off:
            gc.collect()
            gc.freeze()
            gc.disable()
            rep.gc_frozen = True
        return rep

    def _take_other_threads(self, rep: RealtimeReport) -> None:
        """The interpreter's other threads (the log writer: they can hold the GIL the loop
        needs) go to the loop's CPU at ``SCHED_FIFO`` one below the loop: there nothing but
        the loop preempts them, so a thread holding the GIL runs on and hands it over within
        the switch interval (on another CPU at normal priority it could be preempted while
        holding it and stall the loop for milliseconds)."""
        self.adopt_threads()

    def adopt_threads(self) -> int:
        """Move the interpreter's threads not moved yet (started since; the log writer starts
        its thread with the first part) as :meth:`_take_other_threads` does; returns
        ``threading.active_count()`` (call again when it changes). Nothing without
        ``other_threads`` or while the loop has no SCHED_FIFO and CPU."""
        rep = self.report
        if not (self.other_threads and rep.fifo and rep.cpu is not None):
            return threading.active_count()
        me = threading.get_native_id()
        prio = max(os.sched_get_priority_min(os.SCHED_FIFO), rep.priority - 1)
        for t in threading.enumerate():
            tid = getattr(t, "native_id", None)
            if tid is None or tid == me or tid in self._moved or not t.is_alive():
                continue
            self._moved.add(tid)
            try:
                aff = os.sched_getaffinity(tid)
                if aff == {rep.cpu} and self._old_affinity is not None:
                    aff = set(self._old_affinity)  # started by the pinned loop: give it the old CPUs back
                old = (tid, aff, os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_getparam(tid))
                os.sched_setaffinity(tid, {rep.cpu})
                os.sched_setscheduler(tid, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(prio))
                self._old_threads.append(old)
                rep.threads_moved += 1
            except (OSError, ValueError) as exc:
                rep.notes.append(f"thread {t.name} left as it was ({exc})")
        return threading.active_count()

    def _release_other_threads(self) -> None:
        for tid, aff, policy, param in self._old_threads:
            try:
                _restore_policy(tid, policy, param)
                os.sched_setaffinity(tid, aff)
            except (OSError, ValueError):  # the thread has ended
                pass
        self._old_threads = []
        self._moved = set()

    def __exit__(self, *exc) -> None:
        self._release_other_threads()
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
            self._old_switch = None
        if self.gc_off:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            gc.collect()
        if self._locked:
            self._locked = False
            unlock_memory()
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:  # pragma: no cover
                pass
        if self._old_policy is not None:
            try:
                _restore_policy(0, self._old_policy[0], self._old_policy[1])
            except OSError:  # pragma: no cover
                pass


def _restore_policy(tid: int, policy: int, param) -> None:
    """Set a thread's old policy back; without CAP_SYS_NICE the reset-on-fork flag cannot be
    cleared again, so keep it then (it only affects threads and processes started later)."""
    try:
        os.sched_setscheduler(tid, policy, param)
    except PermissionError:
        os.sched_setscheduler(tid, policy | getattr(os, "SCHED_RESET_ON_FORK", 0), param)


def realtime_setup(**kwargs) -> RealtimeContext:
    """Shorthand for :class:`RealtimeContext`."""
    return RealtimeContext(**kwargs)


class Scheduler:
    """Releases ticks at a fixed rate (see the module docstring)."""

    def __init__(self, period_s: float, *, spin_s: float = 2e-4, t0: float | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s: expected > 0 instead of {period_s}")
        self.period_s = float(period_s)
        self.spin_s = max(0.0, float(spin_s))
        self.t0 = perf() if t0 is None else t0
        self.k = 0
        self.skipped = 0

    def next_release(self) -> float:
        return self.t0 + self.k * self.period_s

    def wait(self) -> float:
        """Wait for the next release time and return it (the tick's nominal start)."""
        self.k += 1
        target = self.t0 + self.k * self.period_s
        now = perf()
        if now > target + self.period_s:
            # more than one period behind: skip the missed releases, keep the grid
            behind = int((now - target) / self.period_s)
            self.skipped += behind
            self.k += behind
            target = self.t0 + self.k * self.period_s
        dt = target - now - self.spin_s
        if dt > 0:
            time.sleep(dt)
        if self.spin_s > 0:
            while perf() < target:
                pass
        else:
            while perf() < target:
                time.sleep(0)
        return target


class TickTimer:
    """Per-tick timing of a fixed-rate loop (see the module docstring). Call
    :meth:`start` when the tick's input is available and :meth:`end` when its output left;
    both return times from ``time.perf_counter``. The arrays hold one entry per ended tick."""

    def __init__(self, period_s: float, capacity: int = 1 << 16):
        self.period_s = float(period_s)
        self._cap = max(16, int(capacity))
        self.period = np.empty(self._cap)
        self.compute = np.empty(self._cap)
        self.late = np.empty(self._cap, dtype=bool)
        self.n = 0
        self._start = math.nan
        self._prev_start = math.nan

    def _grow(self) -> None:
        self._cap *= 2
        for name in ("period", "compute", "late"):
            arr = getattr(self, name)
            new = np.empty(self._cap, dtype=arr.dtype)
            new[: self.n] = arr[: self.n]
            setattr(self, name, new)

    def start(self, now: float | None = None) -> float:
        self._prev_start = self._start
        self._start = perf() if now is None else now
        return self._start

    def end(self, now: float | None = None) -> tuple[float, float, bool]:
        """Close the tick: ``(period_s, compute_s, late)``; period is NaN for the first."""
        t = perf() if now is None else now
        T = self.period_s
        period = self._start - self._prev_start  # NaN on the first tick
        compute = t - self._start
        late = compute > T or (period == period and period > 1.5 * T)
        if self.n >= self._cap:
            self._grow()
        i = self.n
        self.period[i] = period
        self.compute[i] = compute
        self.late[i] = late
        self.n = i + 1
        return period, compute, late

    def summary(self) -> dict:
        """Jitter and compute-time percentiles [s], missed deadlines, tick count."""
        return timing_summary(self.period[: self.n], self.compute[: self.n], self.late[: self.n], self.period_s)


def timing_summary(period_s, compute_s, late, nominal_period_s: float) -> dict:
    """Summary statistics of per-tick timing arrays (NaN periods are ignored)."""
    period_s = np.asarray(period_s, dtype=float)
    compute_s = np.asarray(compute_s, dtype=float)
    late = np.asarray(late, dtype=bool)
    per = period_s[np.isfinite(period_s)]
    jit = np.abs(per - nominal_period_s)

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else math.nan

    return {
        "ticks": int(late.size),
        "period_nominal_s": float(nominal_period_s),
        "period_mean_s": float(per.mean()) if per.size else math.nan,
        "jitter_p50_s": pct(jit, 50),
        "jitter_p99_s": pct(jit, 99),
        "jitter_max_s": float(jit.max()) if jit.size else math.nan,
        "compute_p50_s": pct(compute_s, 50),
        "compute_p99_s": pct(compute_s, 99),
        "compute_max_s": float(compute_s.max()) if compute_s.size else math.nan,
        "missed_deadlines": int(late.sum()),
    }


def format_summary(s: dict) -> str:
    """One human line: jitter and compute p50/p99/max in microseconds, missed deadlines."""
    us = 1e6
    return (
        f"{s['ticks']} ticks, period jitter p50/p99/max {s['jitter_p50_s'] * us:.0f}/"
        f"{s['jitter_p99_s'] * us:.0f}/{s['jitter_max_s'] * us:.0f} us, compute p50/p99/max "
        f"{s['compute_p50_s'] * us:.0f}/{s['compute_p99_s'] * us:.0f}/{s['compute_max_s'] * us:.0f} us, "
        f"{s['missed_deadlines']} missed deadlines"
    )


def set_switch_interval(seconds: float = 1e-4) -> float:
    """Shorten the interpreter's thread switch interval (a loop sharing the interpreter with
    another 1 kHz thread must not wait the default 5 ms for the GIL); returns the old value."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    return old


class DevicePaced:
    """Session pacer for a device that paces the loop itself (the UDP device: ``read()``
    blocks until the device's next state datagram), so the session must not also wait."""

    def start(self) -> None:
        pass

    def wait(self, k: int) -> None:
        pass


class FixedRate:
    """Session pacer on the wall clock with :class:`Scheduler` (hybrid sleep and spin): tick
    ``k`` is released at ``t0 + k * period``."""

    def __init__(self, period_s: float, spin_s: float = 2e-4):
        self.period_s = float(period_s)
        self.spin_s = spin_s
        self.scheduler: Scheduler | None = None

    def start(self) -> None:
        self.scheduler = Scheduler(self.period_s, spin_s=self.spin_s)

    def wait(self, k: int) -> None:
        assert self.scheduler is not None
        self.scheduler.wait()


# ----------------------------------------------------------------------------- fitness
#: what a machine must meet to be fit for hardware sessions (the host loop's figures over a
#: ``munin hold`` session): period jitter p99 a quarter period, no period more than 2 ms off
#: (3 ms between states leaves 2 ms to the device's 5 ms watchdog and far more to the 20 ms
#: reply timeout), at most 1 % of the ticks late
FIT_THRESHOLDS = {"jitter_p99_s": 250e-6, "jitter_max_s": 2e-3, "missed_fraction": 0.01}
#: more missed deadlines than this fraction is warned about on its own
MISSED_WARN_FRACTION = 0.01


#: the failure of a session the device's watchdog stopped (:func:`fitness_verdict`)
WATCHDOG_FAILED = "the device's watchdog stopped the session (no command from this host reached it in time)"


@dataclass(frozen=True)
class Verdict:
    """:func:`fitness_verdict`'s answer."""

    fit: bool
    figures: dict  # jitter_p99_s, jitter_max_s, missed_fraction, ticks
    failed: list  # human texts of the figures above their threshold
    warnings: list
    advice: list

    def as_dict(self) -> dict:
        return {
            "fit": self.fit,
            **{k: float(v) for k, v in self.figures.items()},
            "thresholds": {k: float(v) for k, v in FIT_THRESHOLDS.items()},
            "failed": list(self.failed),
            "warnings": list(self.warnings),
            "advice": list(self.advice),
        }

    def lines(self, prefix: str = "") -> list[str]:
        """The verdict for a terminal (:func:`fitness_lines`)."""
        return fitness_lines(self.as_dict(), prefix)


def fitness_lines(v: dict, prefix: str = "") -> list[str]:
    """:meth:`Verdict.as_dict` for a terminal: one line with the figures and their thresholds,
    then the warnings and the advice."""
    th = v.get("thresholds", FIT_THRESHOLDS)
    head = (
        f"{prefix}fit for hardware sessions: {'yes' if v['fit'] else 'NO'} (jitter p99 {v['jitter_p99_s'] * 1e6:.0f} us "
        f"[limit {th['jitter_p99_s'] * 1e6:.0f}], max {v['jitter_max_s'] * 1e6:.0f} us [limit {th['jitter_max_s'] * 1e6:.0f}], "
        f"missed deadlines {v['missed_fraction'] * 100:.2f} % [limit {th['missed_fraction'] * 100:.0f} %] over {int(v['ticks'])} ticks"
        + ("; " + WATCHDOG_FAILED if WATCHDOG_FAILED in v.get("failed", ()) else "") + ")"
    )
    out = [head]
    out += [f"{prefix}warning: {w}" for w in v.get("warnings", [])]
    advice = v.get("advice", [])
    if advice:
        out.append(f"{prefix}to improve the timing:" if not v["fit"] else f"{prefix}could still be improved:")
        out += [f"{prefix}  - {a}" for a in advice]
    return out


def system_facts() -> dict:
    """What :func:`fitness_verdict` needs to know about this machine (read here, so that
    the verdict itself is a pure function): CPUs, isolated CPUs, frequency governors,
    real-time kernel, virtual machine, load average, the rtprio and memlock limits."""
    facts: dict = {"cpus": os.cpu_count() or 1, "isolated_cpus": isolated_cpus()}
    govs = set()
    base = "/sys/devices/system/cpu"
    for c in range(facts["cpus"]):
        try:
            govs.add(open(f"{base}/cpu{c}/cpufreq/scaling_governor", encoding="ascii").read().strip())
        except OSError:
            pass
    facts["governors"] = sorted(govs)
    rt = False
    try:
        rt = open("/sys/kernel/realtime", encoding="ascii").read().strip() == "1"
    except OSError:
        pass
    if not rt and hasattr(os, "uname"):
        rt = "PREEMPT_RT" in os.uname().version
    facts["rt_kernel"] = rt
    vm = False
    try:
        vm = " hypervisor" in open("/proc/cpuinfo", encoding="ascii", errors="replace").read()
    except OSError:
        pass
    facts["virtual_machine"] = vm
    try:
        facts["load_1min"] = float(os.getloadavg()[0])
    except (OSError, AttributeError):
        facts["load_1min"] = math.nan
    try:
        import resource

        facts["rtprio_limit"] = int(resource.getrlimit(resource.RLIMIT_RTPRIO)[0])
    except (ImportError, AttributeError, OSError, ValueError):
        facts["rtprio_limit"] = -1
    facts["root"] = hasattr(os, "geteuid") and os.geteuid() == 0
    return facts


def fitness_verdict(timing: dict, realtime: dict | None = None, facts: dict | None = None, *, load_excluded: float = 1.0,
                    watchdog_stop: bool = False) -> Verdict:
    """Is this machine fit for hardware sessions? ``timing``: a :func:`timing_summary` of the
    host loop (``ticks``, ``jitter_p99_s``, ``jitter_max_s``, ``missed_deadlines``);
    ``realtime``: :meth:`RealtimeReport.as_dict` of that loop; ``facts``: :func:`system_facts`.
    Pure: fit iff every figure is within :data:`FIT_THRESHOLDS`; a warning when more than
    :data:`MISSED_WARN_FRACTION` of the ticks missed their deadline; advice for what the report
    and the facts show is missing (``load_excluded``: the load the session itself adds).
    ``watchdog_stop``: the device's watchdog ended the session (no command in time): never fit,
    whatever the figures (that stall is what the verdict is there to catch)."""
    realtime = realtime or {}
    facts = facts or {}
    ticks = int(timing.get("ticks", 0) or 0)
    missed = int(timing.get("missed_deadlines", 0) or 0)
    figs = {
        "jitter_p99_s": float(timing.get("jitter_p99_s", math.nan)),
        "jitter_max_s": float(timing.get("jitter_max_s", math.nan)),
        "missed_fraction": missed / ticks if ticks else math.nan,
        "ticks": ticks,
    }
    failed = []
    names = {"jitter_p99_s": ("period jitter p99", 1e6, "us"), "jitter_max_s": ("period jitter max", 1e6, "us"), "missed_fraction": ("missed deadlines", 100.0, "%")}
    for key, lim in FIT_THRESHOLDS.items():
        v = figs[key]
        name, scale, unit = names[key]
        if not v <= lim:  # NaN (no ticks) fails too
            failed.append(f"{name} {v * scale:.{2 if unit == '%' else 0}f} {unit} > {lim * scale:.0f} {unit}")
    if watchdog_stop:
        failed.append(WATCHDOG_FAILED)
    warnings = []
    if ticks == 0:
        warnings.append("no ticks were timed (the session did not run): no verdict possible")
    elif figs["missed_fraction"] > MISSED_WARN_FRACTION:
        warnings.append(
            f"{missed} of {ticks} ticks ({figs['missed_fraction'] * 100:.1f} %) missed their deadline, more than "
            f"{MISSED_WARN_FRACTION * 100:.0f} %: control is degraded and the device watchdog may stop sessions"
        )
    advice = []
    if not realtime.get("sched_fifo", False):
        if facts.get("root"):
            advice.append("SCHED_FIFO was refused although running as root (a container without CAP_SYS_NICE?): grant CAP_SYS_NICE")
        else:
            advice.append(
                "get real-time priority (SCHED_FIFO): run as root, or set an rtprio limit for your user "
                "(`@realtime - rtprio 98` in /etc/security/limits.conf and log in again), or `setcap cap_sys_nice+ep` on the Python interpreter"
            )
    if not facts.get("isolated_cpus") and not realtime.get("cpu_isolated", False):
        advice.append("isolate a CPU for the loop: kernel parameters `isolcpus=N nohz_full=N rcu_nocbs=N` (the loop pins itself to it)")
    govs = [g for g in facts.get("governors", []) if g != "performance"]
    if govs:
        advice.append(f"set the CPU frequency governor to performance (now {', '.join(govs)}): `cpupower frequency-set -g performance`")
    if realtime and not realtime.get("memory_locked", True):
        advice.append("allow locking memory (mlockall): `ulimit -l unlimited` or a memlock line in /etc/security/limits.conf")
    if realtime and not realtime.get("gc_disabled", True):
        advice.append("run the loop with garbage collection paused (the UDP device does this itself; was real time switched off?)")
    if facts and not facts.get("rt_kernel", False):
        advice.append("use a PREEMPT_RT kernel (e.g. linux-image-rt) for bounded scheduling latency")
    if facts.get("virtual_machine"):
        advice.append("this is a virtual machine: the hypervisor can deschedule it for milliseconds; use a dedicated host for hardware sessions")
    load = facts.get("load_1min", math.nan)
    cpus = facts.get("cpus", 1) or 1
    if isinstance(load, (int, float)) and load == load and load - load_excluded > 0.5 * cpus:
        advice.append(f"close other load: load average {load:.1f} on {cpus} CPUs while the session ran")
    return Verdict(fit=not failed, figures=figs, failed=failed, warnings=warnings, advice=advice)
