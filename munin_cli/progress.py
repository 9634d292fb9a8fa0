"""Progress of long work on stderr: what is being done, how much of it, elapsed time, ETA.

One object per job (:class:`Progress`); the jobs feed it (runs done, a fraction of the work,
the phase: "running", "building the report"), and it shows nothing for work that ends within
:data:`DELAY_S` seconds. After that:

- on a terminal (stderr is a tty, not ``--quiet``): a live ``rich`` progress bar, redrawn in
  place (runs done of total, elapsed, ETA), with permanent lines above it (a campaign step
  done);
- otherwise (stderr is a file or a pipe, or ``--quiet``): plain lines, one every
  :data:`EVERY_S` seconds and one per phase change, e.g.
  ``munin: validate step: 12/36 runs (33 %), 10.2 s elapsed, ETA 20 s``.

The CLI chooses the mode once (:func:`configure`); code below the CLI never asks the terminal.
Nothing here goes to stdout (that is the commands' results, or one JSON object with --json).
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from typing import Callable, TextIO

#: nothing is shown for work that ends within this many seconds
DELAY_S = 2.0
#: plain mode: at most one line per this many seconds (plus one per phase change): often enough
#: that a log or a pipe shows the job alive and its ETA current, at most 720 lines an hour
EVERY_S = 5.0
#: no ETA until this fraction of the whole work is done in this process: before, it would
#: extrapolate from one phase's first updates (a campaign's friction runs, before its table is
#: drawn: twice the true time left)
ETA_BASIS = 0.05

_MODE = {"mode": "auto"}  # auto: rich on a terminal, plain otherwise; plain; off


def configure(*, quiet: bool = False, mode: str | None = None) -> None:
    """Choose how progress is shown: ``quiet`` gives plain lines even on a terminal; ``mode``
    one of ``auto``, ``plain``, ``off``."""
    if mode is not None:
        if mode not in ("auto", "plain", "off"):
            raise ValueError(f"progress mode: expected auto, plain or off, got {mode!r}")
        _MODE["mode"] = mode
    else:
        _MODE["mode"] = "plain" if quiet else "auto"


def mode() -> str:
    return _MODE["mode"]


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``1 run``, ``3 runs`` (``plural``: when it is not ``noun + "s"``)."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"


def fmt_duration(s: float) -> str:
    """``7.3 s``, ``2 min 05 s``, ``1 h 02 min``."""
    if not s == s or s < 0:  # nan
        return "?"
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


class Progress:
    """Progress of one job (see the module docstring). Use as a context manager, or call
    :meth:`close` (always, also on errors: it stops the live display).

    ``label``: what the job is (``validate step``); ``total``: how many ``unit`` s (runs,
    figures, s simulated) the first phase has (None: unknown). :meth:`update` sets how many
    are done and optionally the fraction of the work (when the units are unequal: a run of
    10 s and one of 1 s); :meth:`phase` starts the next phase (``building the report``).

    The ETA extrapolates the work done since this object was made: elapsed x left / done,
    shown once :data:`ETA_BASIS` of the work is done. ``done_before``: the fraction of the job
    done before (a resumed campaign's steps): counted as done, not as done at this speed.
    ``clock``: seconds, monotonic (tests give a fake one)."""

    def __init__(self, label: str, total: float | None = None, unit: str = "runs", *, phase: str = "",
                 stream: TextIO | None = None, mode_: str | None = None, delay_s: float | None = None,
                 every_s: float | None = None, done_before: float = 0.0, clock: Callable[[], float] | None = None):
        self.label = label
        self.stream = stream or sys.stderr
        m = mode_ or _MODE["mode"]
        if m == "auto":
            tty = hasattr(self.stream, "isatty") and self.stream.isatty()
            m = "rich" if tty else "plain"
        self.kind = m  # rich | plain | off
        self.delay_s = DELAY_S if delay_s is None else delay_s
        self.every_s = EVERY_S if every_s is None else every_s
        self.clock = clock or time.perf_counter
        self.t0 = self.clock()
        self.done_before = min(1.0, max(0.0, float(done_before)))
        self.phase_name = phase
        self.total = total
        self.unit = unit
        self.done = 0.0
        self.fraction: float | None = None
        self.detail = ""
        self.prefix = ""  # put before every phase name (a campaign's "[3/5] ")
        self._parts = [(0.0, 1.0)]  # (start, width) of the current part of the whole job
        self.shown = False  # anything printed yet
        self._last_line = -1e9
        self._lock = threading.RLock()
        self._closed = False
        self._rich = None
        self._task = None
        self._stop = threading.Event()
        self._thread = None
        self._paused = False  # (see paused)
        if self.kind != "off":
            self._thread = threading.Thread(target=self._tick, name="munin-progress", daemon=True)
            self._thread.start()

    # --------------------------------------------------------------------- feeding
    def update(self, done: float | None = None, *, fraction: float | None = None, detail: str | None = None) -> None:
        with self._lock:
            if done is not None:
                self.done = float(done)
            if fraction is not None:
                self.fraction = min(1.0, max(0.0, float(fraction)))
            if detail is not None:
                self.detail = detail
            self._refresh_rich()

    def phase(self, name: str, total: float | None = None, unit: str | None = None, *, fraction: float | None = None) -> None:
        """Start the next phase (its own counter when ``total`` is given; ``fraction``: how
        much of the current part is done when it starts)."""
        with self._lock:
            self.phase_name = self.prefix + name
            self.total = total
            if unit is not None:
                self.unit = unit
            self.done = 0.0
            self.fraction = fraction
            self.detail = ""
            if self.kind == "plain" and (self.shown or self.elapsed() >= self.delay_s):  # (past the delay: at once)
                self._plain_line()
            self._refresh_rich(new_phase=True)

    def part(self, start: float, width: float):
        """``with progress.part(0.2, 0.5):`` the phases inside are that share of the current
        part (the elapsed time and the ETA stay those of the whole job): a campaign gives each
        step its share, a validation gives its report its share."""
        import contextlib

        @contextlib.contextmanager
        def cm():
            a, b = self._parts[-1]
            with self._lock:
                self._parts.append((a + b * start, b * width))
            try:
                yield self
            finally:
                with self._lock:
                    self._parts.pop()

        return cm()

    @contextlib.contextmanager
    def paused(self):
        """Nothing drawn while the operator answers a question on the terminal (a live bar
        redrawn over the question and the typed answer garbles both); then on as before."""
        with self._lock:
            rich = self._rich
            if rich is not None:
                rich.stop()
            self._paused = True
        try:
            yield
        finally:
            with self._lock:
                self._paused = False
                if rich is not None and self._rich is rich and not self._closed:
                    rich.start()

    def line(self, text: str) -> None:
        """A permanent line (not redrawn), e.g. a campaign step done: printed at once."""
        with self._lock:
            if self.kind == "off":
                return
            if self._rich is not None:
                self._rich.console.print(text, highlight=False, markup=False)
            else:
                self.stream.write(text + "\n")
                self.stream.flush()

    def elapsed(self) -> float:
        return self.clock() - self.t0

    # --------------------------------------------------------------------- text
    def _inner(self) -> float | None:
        if self.fraction is not None:
            return self.fraction
        if self.total:
            return min(1.0, self.done / self.total)
        return None

    def _frac(self) -> float | None:
        """The fraction of the whole job that is done (None: unknown)."""
        f = self._inner()
        a, b = self._parts[-1]
        if (a, b) == (0.0, 1.0):
            return f
        return a + b * (f or 0.0)

    def _counts(self) -> tuple[str, list[str]]:
        """``(what, [count, elapsed, ETA])`` of the current state."""
        el = self.elapsed()
        what = self.label + (f": {self.phase_name}" if self.phase_name else "")
        f = self._frac()
        count = ""
        if self.total:
            n = f"{self.done:.0f}" if float(self.total).is_integer() else f"{self.done:.1f}"
            tot = f"{self.total:.0f}" if float(self.total).is_integer() else f"{self.total:.1f}"
            count = f"{n}/{tot} {self.unit}"
        tail = []
        whole = "" if self._parts[-1] == (0.0, 1.0) else " of the whole"
        if count:
            tail.append(count + (f" ({100 * f:.0f} %{whole})" if f is not None else ""))
        elif f is not None:
            tail.append(f"{100 * f:.0f} %{whole}")
        tail.append(f"{fmt_duration(el)} elapsed")
        eta = self.eta(f, el)
        if eta is not None:
            tail.append(f"ETA {fmt_duration(eta)}")
        return what, tail

    def eta(self, f: float | None = None, el: float | None = None) -> float | None:
        """Seconds left: the work left at the speed of the work done since the start (None
        until :data:`ETA_BASIS` of the whole is done here, and once it is all done)."""
        f = self._frac() if f is None else f
        el = self.elapsed() if el is None else el
        if f is None or f >= 1.0:
            return None
        here = f - self.done_before
        if here < ETA_BASIS:
            return None
        return el * (1.0 - f) / here

    def status(self) -> str:
        """``validate step: running: 12/36 runs (33 %), 10.2 s elapsed, ETA 20 s``"""
        what, tail = self._counts()
        text = what + ": " + ", ".join(tail)
        if self.detail:
            text += f"; {self.detail}"
        return text

    def _plain_line(self) -> None:
        self.stream.write(f"munin: {self.status()}\n")
        self.stream.flush()
        self.shown = True
        self._last_line = self.elapsed()

    # --------------------------------------------------------------------- display
    def _tick(self) -> None:
        while not self._stop.wait(0.25):
            with self._lock:
                if self._closed:
                    return
                if self._paused:
                    continue
                el = self.elapsed()
                if el < self.delay_s:
                    continue
                if self.kind == "plain":
                    if not self.shown or el - self._last_line >= self.every_s:
                        self._plain_line()
                elif self.kind == "rich":
                    if self._rich is None:
                        self._start_rich()
                    else:
                        self._refresh_rich()

    def _start_rich(self) -> None:
        try:
            from rich.console import Console
            from rich.progress import BarColumn, Progress as RichProgress, TextColumn
        except ImportError:  # pragma: no cover - rich comes with typer
            self.kind = "plain"
            return
        console = Console(file=self.stream, stderr=self.stream is sys.stderr)
        self._rich = RichProgress(
            TextColumn("[bold]{task.fields[what]}", markup=True), BarColumn(bar_width=24), TextColumn("{task.fields[stats]}", markup=False),
            TextColumn("{task.fields[detail]}", markup=False),
            console=console, transient=False, redirect_stdout=False, redirect_stderr=True,
        )
        self._rich.start()
        self._task = self._rich.add_task("", total=1.0, what="", stats="", detail="")
        self.shown = True
        self._refresh_rich()

    def _refresh_rich(self, new_phase: bool = False) -> None:
        if self._rich is None:
            return
        from rich.markup import escape

        what, tail = self._counts()
        f = self._frac()
        self._rich.update(self._task, total=1.0 if f is not None else None, completed=f or 0.0, what=escape(what),
                          stats=", ".join(tail), detail=self.detail[:70])

    def close(self, final: str | None = None) -> None:
        """Stop the display; ``final``: one last plain line (printed only if anything was
        shown, e.g. ``done in 31.2 s``)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            if self._rich is not None:
                if final is not None:
                    from rich.markup import escape

                    self._rich.update(self._task, what=escape(f"{self.label}: {final}"), stats="", detail="", total=1.0, completed=1.0)
                self._rich.stop()
                self._rich = None
            elif final is not None and self.shown and self.kind == "plain":
                self.stream.write(f"munin: {self.label}: {final}\n")
                self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(None if exc_type else f"done in {fmt_duration(self.elapsed())}")


def ticks(progress: Progress | None, durations):
    """The engine's ``progress(index, k, n, controller)`` callback for a batch of plans of
    the given durations: runs done of total, the fraction by simulated seconds. None when
    there is no progress."""
    if progress is None:
        return None
    durations = [float(d) for d in durations]
    total = sum(durations) or 1.0
    done_runs: set[int] = set()

    def tick(i, k, n, _controller):
        if k >= n:
            done_runs.add(i)
        frac = (sum(durations[j] for j in done_runs) + (0.0 if i in done_runs else durations[i] * k / max(n, 1))) / total
        progress.update(len(done_runs), fraction=frac)

    return tick
