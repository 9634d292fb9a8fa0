"""Fixed-rate scheduling and per-tick timing for the 1 kHz loops (session, emulator).

- :func:`realtime_setup` / :class:`RealtimeContext`: tries ``SCHED_FIFO`` (priority
  ``priority``) with ``os.sched_setscheduler`` and pins the process to one CPU with
  ``os.sched_setaffinity``; each attempt that fails (no permission, not Linux) is reported in
  :attr:`RealtimeReport.notes` instead of raising. Inside the context garbage collection is
  off (``gc.freeze()`` moves every existing object out of the collector's reach and
  ``gc.disable()`` stops automatic collections); on exit the collector is switched back on,
  the frozen objects are released and one ``gc.collect()`` runs, between runs, never inside.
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
"""

from __future__ import annotations

import gc
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

perf = time.perf_counter


@dataclass
class RealtimeReport:
    """What :func:`realtime_setup` achieved."""

    fifo: bool = False
    priority: int = 0
    cpu: int | None = None
    gc_frozen: bool = False
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "sched_fifo": self.fifo,
            "priority": self.priority,
            "cpu_affinity": -1 if self.cpu is None else self.cpu,
            "gc_disabled": self.gc_frozen,
            "notes": "; ".join(self.notes),
        }


class RealtimeContext:
    """``with RealtimeContext(...) as report:`` around a real-time loop (see the module
    docstring). ``fifo=False`` / ``cpu=None`` skip those attempts; the previous scheduler
    policy, affinity and gc state are restored on exit."""

    def __init__(self, *, fifo: bool = True, priority: int = 50, cpu: int | None = -1, gc_off: bool = True):
        self.fifo = fifo
        self.priority = priority
        self.cpu = cpu
        self.gc_off = gc_off
        self.report = RealtimeReport()
        self._old_policy = None
        self._old_affinity = None
        self._gc_was_enabled = gc.isenabled()

    def __enter__(self) -> RealtimeReport:
        rep = self.report
        if self.fifo:
            if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
                try:
                    self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                    prio = min(self.priority, os.sched_get_priority_max(os.SCHED_FIFO))
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                    rep.fifo, rep.priority = True, prio
                except (PermissionError, OSError) as exc:
                    self._old_policy = None
                    rep.notes.append(f"SCHED_FIFO not available ({exc.strerror or exc}); running at normal priority")
            else:
                rep.notes.append("SCHED_FIFO not supported on this system; running at normal priority")
        if self.cpu is not None:
            if hasattr(os, "sched_setaffinity"):
                try:
                    cpus = sorted(os.sched_getaffinity(0))
                    target = cpus[-1] if self.cpu == -1 else self.cpu
                    self._old_affinity = set(cpus)
                    os.sched_setaffinity(0, {target})
                    rep.cpu = target
                except (PermissionError, OSError, ValueError) as exc:
                    self._old_affinity = None
                    rep.notes.append(f"CPU affinity not set ({exc})")
            else:
                rep.notes.append("CPU affinity not supported on this system")
        if self.gc_off:
            gc.collect()
            gc.freeze()
            gc.disable()
            rep.gc_frozen = True
        return rep

    def __exit__(self, *exc) -> None:
        if self.gc_off:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            gc.collect()
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:  # pragma: no cover
                pass
        if self._old_policy is not None:
            try:
                os.sched_setscheduler(0, self._old_policy[0], self._old_policy[1])
            except OSError:  # pragma: no cover
                pass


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
