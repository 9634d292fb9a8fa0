"""The session loop: runs a per-tick controller against a device, supervises safety, logs.

This is the only module that knows about time. One tick, at device time ``t``:

1. timed actions whose ``t_s <= t`` run (``fn(device)``: move a spring anchor, start a
   scripted force, press the simulated e-stop; simulator only), ``t = t0 + k Ts``;
2. ``sample = device.read()`` (the state at ``t``, after the actions; the lockstep simulator
   does not advance);
3. the measured pose ``p = fk(q)`` of the measured angles (NaN in decoupled mode);
4. the supervisor checks the device status, the measured angles and pose (finite, inside the
   workspace plus margin, speed); a failed check ends the run;
5. ``i_cmd = controller.step(sample)``; non-finite currents end the run;
6. ``device.command(i_cmd)`` (the lockstep simulator advances one control period);
7. one log row: the sample at ``t``, the commanded and applied currents, the ground truth at
   ``t`` (simulator), the controller's own columns;
8. the pacer waits for the next tick (lockstep: no wait; real time: sleeps to ``t0 + k Ts``).

End reasons and exit codes: ``completed`` 0; ``interrupted`` (Ctrl-C / SIGINT) 130; safety
stops exit 1: ``nan``, ``workspace``, ``overspeed``, ``pose_invalid``, ``simulation_diverged``,
``estop``, ``device_fault`` (also a :class:`munin_cli.device.base.DeviceError` from ``read`` or
``command``), ``watchdog``, ``device_disabled``, and a controller's own stop
(:class:`munin_cli.errors.ControllerStop`, e.g. ``homing``); a controller whose task is done
early raises :class:`munin_cli.errors.RunComplete` (``completed``); an unexpected exception is
recorded as ``error`` and re-raised. Shutdown always runs (``finally``): the device is
disabled (zero current) and the log is closed with the end reason; the device itself is left
open for the caller to inspect and close.

Supervisor defaults (override with the device file's ``[safety]`` section, keys below):
``workspace_margin_m = 0`` and ``workspace_margin_rad = 0`` (added to the workspace box),
``max_speed_m_s = 1.0`` (handle translation), ``max_angular_speed_rad_s = 30.0`` (handle
rotation), ``max_joint_speed_rad_s = 30.0`` (actuated joints, checked in every mode),
``speed_window = 5`` (ticks over which the speeds are finite-differenced, so that one encoder
count does not look like a fast motion).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from munin_cli.device.base import ESTOP_NEXT_STEP, DeviceError, status_of
from munin_cli.errors import ControllerStop, DiskError, InputError, MuninError, RunComplete
from munin_cli.model.kinematics import AssemblyError, MeasuredPose

# ----------------------------------------------------------------------------- columns
BASE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", "f8"),
    ("host_unix_s", "f8"),
    ("counts1", "i8"),
    ("counts2", "i8"),
    ("counts3", "i8"),
    ("counts4", "i8"),
    ("q1_rad", "f8"),
    ("q2_rad", "f8"),
    ("q3_rad", "f8"),
    ("q4_rad", "f8"),
    ("i1_cmd_A", "f8"),
    ("i2_cmd_A", "f8"),
    ("i3_cmd_A", "f8"),
    ("i4_cmd_A", "f8"),
    ("i1_A", "f8"),
    ("i2_A", "f8"),
    ("i3_A", "f8"),
    ("i4_A", "f8"),
    ("saturated", "bool"),
    ("enabled", "bool"),
    ("p_theta_rad", "f8"),
    ("p_x_m", "f8"),
    ("p_y_m", "f8"),
)

EXIT_OK, EXIT_SAFETY, EXIT_INTERRUPTED = 0, 1, 130
SAFETY_REASONS = (
    "nan",
    "workspace",
    "overspeed",
    "pose_invalid",
    "simulation_diverged",
    "estop",
    "device_fault",
    "watchdog",
    "device_disabled",
)
_NAN3 = (math.nan, math.nan, math.nan)
_ESTOP_DETAIL = f"e-stop pressed: {ESTOP_NEXT_STEP}"
_RUNNING = status_of(True, False, False, False)
_IDLE = status_of(False, False, False, False)


def truth_columns(device) -> tuple[str, ...]:
    if not getattr(device, "has_truth", False):
        return ()
    from munin_cli.device.sim_device import TRUTH_COLUMNS

    return TRUTH_COLUMNS


def log_columns(device, controller) -> list[tuple[str, str]]:
    """The ``(name, kind)`` columns a session with this device and controller logs."""
    cols = list(BASE_COLUMNS)
    cols += [(c, "f8") for c in truth_columns(device)]
    cols += [(c, "f8") for c in getattr(controller, "columns", ())]
    return cols


# ----------------------------------------------------------------------------- controller
@runtime_checkable
class Controller(Protocol):
    """A per-tick controller.

    - ``columns``: names (with units) of its own log columns, fixed for the run;
    - ``step(sample) -> currents`` (4,) [A] for this tick (it may read ``sample.t_s``,
      ``counts``, ``q_rad``, ``limit_switches``, ``status``, never ``sample.truth``);
    - ``log_values() -> tuple`` of floats in ``columns`` order, describing the last step
      (called once per tick right after ``step``; return a prebuilt tuple, cheap).
    """

    columns: tuple[str, ...]

    def step(self, sample) -> Any: ...

    def log_values(self) -> tuple: ...


class ConstantCurrents:
    """Open loop: the same four currents [A] every tick (``munin simulate``)."""

    columns: tuple[str, ...] = ()

    def __init__(self, currents_A):
        c = np.asarray(currents_A, dtype=float)
        if c.shape != (4,):
            raise InputError(f"currents: expected 4 values, got {c.shape}")
        self.currents_A = c

    def step(self, sample):
        return self.currents_A

    def log_values(self) -> tuple:
        return ()


@dataclass(frozen=True)
class Action:
    """A timed callback: ``fn(device)`` runs once at the first tick with ``t >= t_s``."""

    t_s: float
    fn: Callable[[Any], None]
    name: str = ""


# ----------------------------------------------------------------------------- supervisor
_SAFETY_KEYS = {
    "workspace_margin_m": (0.0, "a length >= 0 in m"),
    "workspace_margin_rad": (0.0, "an angle >= 0 in rad"),
    "max_speed_m_s": (1.0, "a speed > 0 in m/s"),
    "max_angular_speed_rad_s": (30.0, "a rate > 0 in rad/s"),
    "max_joint_speed_rad_s": (30.0, "a rate > 0 in rad/s"),
    "speed_window": (5, "an integer number of ticks >= 1"),
    "reply_timeout_s": (0.020, "a time in s, 0 < t <= 1 (hardware: no valid state for this long stops the run)"),
    "oscillation_window_s": (0.05, "a time > 0 in s (the oscillation detector's window, munin_cli/oscillation.py)"),
    "oscillation_current_step_A": (0.2, "a current > 0 in A (a tick-to-tick change of a commanded current that alternates: a buzz)"),
    "oscillation_growth": (1.5, "a factor > 0 (window-to-window growth of the joint speed rms)"),
    "oscillation_speed_rad_s": (0.05, "a rate > 0 in rad/s (below it no growth counts)"),
    "oscillation_half_growth": (1.2, "a factor > 0 (a half-period's peak of the velocity estimate over the one before)"),
    "oscillation_half_speed_m_s": (0.02, "a speed > 0 in m/s (x, y: the half-period test's hysteresis)"),
    "oscillation_half_speed_rad_s": (1.0, "a rate > 0 in rad/s (theta: the half-period test's hysteresis)"),
    "oscillation_min_hz": (40.0, "a frequency > 0 in Hz (slower half-periods are the operator's own motion)"),
    "oscillation_step_quiet_s": (0.5, "a time > 0 in s (after a reference step the half-period test waits this long: the step's own transients)"),
}


@dataclass(frozen=True)
class SafetyLimits:
    """Supervisor limits (defaults in the module docstring)."""

    workspace_margin_m: float = 0.0
    workspace_margin_rad: float = 0.0
    max_speed_m_s: float = 1.0
    max_angular_speed_rad_s: float = 30.0
    max_joint_speed_rad_s: float = 30.0
    speed_window: int = 5
    reply_timeout_s: float = 0.020  # hardware only: the UDP client's limit without a valid state
    oscillation_window_s: float = 0.05
    oscillation_current_step_A: float = 0.2
    oscillation_growth: float = 1.5
    oscillation_speed_rad_s: float = 0.05
    oscillation_half_growth: float = 1.2
    oscillation_half_speed_m_s: float = 0.02
    oscillation_half_speed_rad_s: float = 1.0
    oscillation_min_hz: float = 40.0
    oscillation_step_quiet_s: float = 0.5

    @classmethod
    def from_device(cls, params, **overrides) -> "SafetyLimits":
        """Defaults, then the device file's ``[safety]`` section, then ``overrides``."""
        tbl: Mapping = params.extra.get("safety", {}) if params is not None else {}
        src = getattr(params, "source", "<device>")
        fail = lambda k, e, g: InputError(f"{src}: key 'safety.{k}': expected {e}, got {g!r}")  # noqa: E731
        values: dict[str, Any] = {}
        for k, v in tbl.items():
            if k not in _SAFETY_KEYS:
                raise InputError(f"{src}: key 'safety.{k}': expected one of {', '.join(sorted(_SAFETY_KEYS))} (unknown key)")
            values[k] = v
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**{k: safety_value(k, v, fail) for k, v in values.items()})


def safety_value(key: str, v: Any, fail) -> Any:
    """A ``[safety]`` value (``key`` one of :data:`_SAFETY_KEYS`: the device file's section, a
    plan's overrides) of its type and within its range, as stored (a float, or the integer
    ``speed_window``); else ``fail(key, expected, got)``, the caller's InputError naming its
    file and key."""
    from munin_cli.limits import SAFETY  # the physical ranges (docs/limits.md)

    _, what = _SAFETY_KEYS[key]
    given = v
    if key == "speed_window":
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise fail(key, what, v)
    else:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise fail(key, what, v)
        if (
            (key.startswith("workspace") and v < 0)
            or (key.startswith("max") and v <= 0)
            or (key == "reply_timeout_s" and not 0 < v <= 1.0)
            or (key.startswith("oscillation") and not 0 < v < 1e6)
        ):
            raise fail(key, what, v)
        v = float(v)
    rng = SAFETY.get(key)
    if rng is not None and not rng.ok(float(v)):
        raise fail(key, f"{rng.text()} (physical range, docs/limits.md)", given)
    return v


class Supervisor:
    """Checks each tick's measurement; ``check`` returns None or ``(reason, detail)``."""

    def __init__(self, params, limits: SafetyLimits | None = None, *, decoupled: bool = False, sample_time_s: float | None = None):
        self.limits = limits if limits is not None else SafetyLimits.from_device(params)
        self.decoupled = bool(decoupled)
        ws = params.workspace
        mr, mm = self.limits.workspace_margin_rad, self.limits.workspace_margin_m
        self._lo = (ws.theta[0] - mr, ws.x[0] - mm, ws.y[0] - mm)
        self._hi = (ws.theta[1] + mr, ws.x[1] + mm, ws.y[1] + mm)
        ts = float(sample_time_s if sample_time_s is not None else params.sample_time)
        w = int(self.limits.speed_window)
        self._w = w
        self._span_s = w * ts
        self._vmax = self.limits.max_speed_m_s
        self._wmax = self.limits.max_angular_speed_rad_s
        self._qdmax = self.limits.max_joint_speed_rad_s
        self._ck = None
        self.reset()
        self._attach_compiled()

    def _attach_compiled(self) -> None:
        """Bind ``check`` to the compiled check (:mod:`munin_cli.fast`, ``Supervise``) when it
        is available and not switched off: the usual tick (running status, plain finite floats,
        no limit crossed) in C with the same comparisons; every other tick goes to the method
        below with the same history, which gives the reason and the message."""
        import weakref

        from munin_cli import fast

        self.__dict__.pop("check", None)
        self._ck = None
        k = fast.kernels()
        if k is None or self._w > 64:
            return
        ck = k.Supervise(_RUNNING, _IDLE, self._lo, self._hi, self._w, self._span_s, self._vmax, self._wmax, self._qdmax,
                         Supervisor.check, weakref.ref(self))
        ck.import_()
        self._ck = ck
        self.check = ck.check

    def __getstate__(self):  # (pickle, copy: the compiled check is rebuilt with the same history)
        if self._ck is not None:
            self._ck.export()
        d = dict(self.__dict__)
        d.pop("check", None)
        d.pop("_ck", None)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._attach_compiled()

    def reset(self) -> None:
        w = self._w
        self._hist_p: list = [None] * w
        self._hist_q: list = [None] * w
        self._k = 0
        if self._ck is not None:
            self._ck.reset()

    def check(self, status, q: Sequence[float], p: Sequence[float] | None, enabled_expected: bool = True):
        """``q`` the 4 measured angles, ``p`` the measured pose (None in decoupled mode)."""
        if status is _RUNNING if enabled_expected else status is _IDLE:
            pass  # the usual case: one identity test instead of five flag tests
        elif status.estop:
            return "estop", _ESTOP_DETAIL
        elif status.fault:
            return "device_fault", "device fault latched"
        elif status.watchdog:
            return "watchdog", "device watchdog expired"
        elif enabled_expected and not status.enabled:
            return "device_disabled", "motors disabled by the device"
        q0, q1, q2, q3 = q
        if not (math.isfinite(q0) and math.isfinite(q1) and math.isfinite(q2) and math.isfinite(q3)):
            return "nan", f"non-finite measured angles {list(q)}"
        i = self._k % self._w
        old_q = self._hist_q[i]
        self._hist_q[i] = (q0, q1, q2, q3)
        if old_q is not None:
            dmax = max(abs(q0 - old_q[0]), abs(q1 - old_q[1]), abs(q2 - old_q[2]), abs(q3 - old_q[3]))
            if dmax > self._qdmax * self._span_s:
                self._k += 1
                return "overspeed", f"actuated joint speed {dmax / self._span_s:.3f} rad/s above {self._qdmax} rad/s"
        if p is not None:
            th, x, y = p
            if not (math.isfinite(th) and math.isfinite(x) and math.isfinite(y)):
                self._k += 1
                return "nan", f"non-finite measured pose {list(p)}"
            lo, hi = self._lo, self._hi
            if not (lo[0] <= th <= hi[0] and lo[1] <= x <= hi[1] and lo[2] <= y <= hi[2]):
                self._k += 1
                return "workspace", (
                    f"measured pose ({th:.4f} rad, {x:.4f} m, {y:.4f} m) outside the workspace "
                    f"theta [{lo[0]:.4f}, {hi[0]:.4f}] rad, x [{lo[1]:.4f}, {hi[1]:.4f}] m, y [{lo[2]:.4f}, {hi[2]:.4f}] m"
                )
            old_p = self._hist_p[i]
            self._hist_p[i] = (th, x, y)
            if old_p is not None:
                dx, dy = x - old_p[1], y - old_p[2]
                v = math.sqrt(dx * dx + dy * dy) / self._span_s
                if v > self._vmax:
                    self._k += 1
                    return "overspeed", f"handle speed {v:.3f} m/s above {self._vmax} m/s"
                wv = abs(th - old_p[0]) / self._span_s
                if wv > self._wmax:
                    self._k += 1
                    return "overspeed", f"handle rotation {wv:.3f} rad/s above {self._wmax} rad/s"
        self._k += 1
        return None


# ----------------------------------------------------------------------------- timing
class Lockstep:
    """No waiting: the lockstep simulator runs as fast as it can."""

    def start(self) -> None:
        pass

    def wait(self, k: int) -> None:
        pass


# ----------------------------------------------------------------------------- session
@dataclass
class SessionResult:
    end_reason: str
    exit_code: int
    n_ticks: int
    detail: str = ""
    t_end_s: float = math.nan
    wall_s: float = math.nan
    run_dir: Any = None
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.exit_code == 0


#: the signals a session turns into an orderly stop: Ctrl-C, ``kill`` (SIGTERM) and a closed
#: terminal or dropped SSH session (SIGHUP); with their default action a SIGTERM or SIGHUP
#: ended the process with the motors on (until the device's watchdog) and the log open
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)


class _SigintFlag:
    """Turns the first stop signal (:data:`STOP_SIGNALS`) into a flag the loop checks each tick
    (so no part is cut in half; the run ends ``interrupted``, motors disabled, log closed); a
    second one raises KeyboardInterrupt (the same orderly shutdown, at once). ``name``: the
    signal that came (``SIGINT``, ``SIGTERM``, ``SIGHUP``)."""

    def __init__(self):
        self.hit = False
        self.name = "SIGINT"
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                try:
                    self._old[s] = signal.signal(s, self._handler)
                except (ValueError, OSError):  # pragma: no cover
                    pass
        return self

    def _handler(self, signum, frame):
        if self.hit:
            raise KeyboardInterrupt
        self.hit = True
        try:
            self.name = signal.Signals(signum).name
        except ValueError:  # pragma: no cover
            self.name = f"signal {signum}"

    def __exit__(self, *exc):
        for s, old in self._old.items():
            default = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
            signal.signal(s, old if old is not None else default)
        self._old = {}
        return False


def run_session(
    device,
    controller,
    *,
    duration_s: float,
    writer,
    supervisor: Supervisor | None = None,
    actions: Sequence[Action] = (),
    progress: Callable[[int, int], None] | None = None,
    progress_every: int = 1000,
    pacer=None,
    enable: bool = True,
    close_writer: bool = True,
) -> SessionResult:
    """Run ``controller`` against ``device`` for ``duration_s`` (``round(duration_s / Ts)``
    ticks), logging every tick to ``writer`` (a :class:`munin_cli.logs.RunWriter` whose
    columns are :func:`log_columns`). See the module docstring for the tick, the end reasons
    and the shutdown. ``supervisor`` defaults to the device file's limits; ``pacer`` to
    :class:`Lockstep` for a lockstep device and :class:`munin_cli.device.realtime.FixedRate`
    (sleep, then spin to each deadline) otherwise."""
    ts = float(device.sample_time_s)
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s: expected a duration > 0 in s, got {duration_s!r}")
    n_total = int(round(duration_s / ts))
    if n_total < 1:
        raise InputError(f"duration_s: expected at least one sample time ({ts} s), got {duration_s!r}")
    expected = [c for c, _ in log_columns(device, controller)]
    if list(writer.columns) != expected:
        raise InputError("log columns of the writer do not match the device and controller (use session.log_columns)")
    params = device.params
    decoupled = bool(getattr(device, "decoupled", False))
    if supervisor is None:
        supervisor = Supervisor(params, decoupled=decoupled, sample_time_s=ts)
    decoupled = decoupled or supervisor.decoupled  # no pose: the joints only (or before homing)
    if pacer is None:
        if getattr(device, "lockstep", False):
            pacer = Lockstep()
        else:
            from munin_cli.device.realtime import FixedRate

            pacer = FixedRate(ts)
    geom = params.geometry
    acts = sorted(actions, key=lambda a: a.t_s)
    n_act = len(acts)
    has_truth = bool(getattr(device, "has_truth", False))
    ctl_step = controller.step
    ctl_log = controller.log_values
    append = writer.append
    read = device.read
    host_clock = time.time
    command = device.command
    check = supervisor.check
    fk = MeasuredPose(geom)
    q_fk = p_fk = None  # the last angles given to fk and their pose
    isfinite = math.isfinite
    ndarray = np.ndarray
    from munin_cli import fast

    _k = fast.kernels()
    row = None if _k is None else _k.row  # the compiled path's row builder (munin_cli.fast)
    fill = None if _k is None else getattr(writer, "append_parts", None)  # ... or packer into the writer's buffer

    end_reason, detail, exit_code = "completed", "", EXIT_OK
    k = 0
    ai = 0
    t_s = math.nan
    wall0 = time.perf_counter()
    pending_exc: BaseException | None = None
    flag = _SigintFlag()
    flag.__enter__()  # SIGINT -> flag from here until the shutdown is done
    try:
        if enable:
            try:
                device.enable()
            except MuninError as exc:
                end_reason, detail, exit_code = "device_fault", str(exc), EXIT_SAFETY
                return SessionResult(end_reason, exit_code, 0, detail, t_s, time.perf_counter() - wall0, getattr(writer, "run_dir", None))
        t_start = read().t_s if n_act else 0.0
        pacer.start()
        wait = None if type(pacer) is Lockstep else pacer.wait  # the lockstep simulator does not wait
        while k < n_total:
            if flag.hit:
                end_reason, detail, exit_code = "interrupted", flag.name, EXIT_INTERRUPTED
                if k:  # the last row: the currents commanded from here on (zero: the shutdown disables)
                    t_s += ts
                    append((t_s, host_clock(), *counts, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *_nan_tuple(controller)))
                    k += 1
                break
            if ai < n_act:
                t_tick = t_start + k * ts + 1e-9
                while ai < n_act and acts[ai].t_s <= t_tick:
                    acts[ai].fn(device)
                    ai += 1
            try:
                sample = read()
            except DeviceError as exc:  # hardware: lost link, bad datagram, ...
                end_reason, detail, exit_code = "device_fault", str(exc), EXIT_SAFETY
                if k:  # the last row (the last measurement): zero commanded and applied, motors disabled
                    t_s += ts
                    append((t_s, host_clock(), *counts, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *_nan_tuple(controller)))
                    k += 1
                break
            t_host = host_clock()  # the host's UNIX time at the tick's read
            t_s = sample.t_s
            counts = sample.counts.tolist()
            q = sample.q_rad.tolist()
            if decoupled:
                p = _NAN3
                stop = check(sample.status, q, None, enable)
            else:
                try:
                    if q != q_fk:  # the pose changes only when a count does
                        p_fk = fk(q)
                        q_fk = q
                    p = p_fk
                    sample.pose, sample.pose_geometry = p, geom  # (the controller's own FK of these angles gives the same)
                    stop = check(sample.status, q, p, enable)
                except AssemblyError as exc:
                    p = _NAN3
                    stop = check(sample.status, q, None, enable) or ("pose_invalid", f"measured angles do not assemble: {exc}")
            truth = sample.truth.values if has_truth else ()
            if stop is not None:
                end_reason, detail = stop
                if end_reason == "watchdog" and getattr(device, "end_detail", ""):  # the hardware client's: what to check
                    detail = device.end_detail
                exit_code = EXIT_SAFETY
                append((t_s, t_host, *counts, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *_nan_tuple(controller)))
                k += 1
                break
            try:
                cmd = ctl_step(sample)
            except RunComplete:  # the controller's task is done (homing): a zero-current last row
                append((t_s, t_host, *counts, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *ctl_log()))
                k += 1
                break
            except ControllerStop as exc:  # the controller's own safety check
                end_reason, detail, exit_code = exc.reason, str(exc), EXIT_SAFETY
                append((t_s, t_host, *counts, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *ctl_log()))
                k += 1
                break
            # plain floats from here on (unpacking an ndarray gives slow numpy scalars)
            cmd = cmd.tolist() if type(cmd) is ndarray else [float(v) for v in cmd]
            c0, c1, c2, c3 = cmd
            if not (isfinite(c0) and isfinite(c1) and isfinite(c2) and isfinite(c3)):
                end_reason, exit_code = "nan", EXIT_SAFETY
                detail = f"non-finite commanded currents [{c0}, {c1}, {c2}, {c3}]"
                append((t_s, t_host, *counts, *q, c0, c1, c2, c3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *ctl_log()))
                k += 1
                break
            try:
                res = command(cmd)
            except MuninError as exc:
                end_reason, detail, exit_code = "simulation_diverged", str(exc), EXIT_SAFETY
                if type(exc).__name__ != "SimulationDiverged":
                    end_reason = "device_fault"
                append((t_s, t_host, *counts, *q, c0, c1, c2, c3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *p, *truth, *ctl_log()))
                k += 1
                break
            if row is None:
                append((t_s, t_host, *counts, *q, c0, c1, c2, c3, *res.applied_A.tolist(), res.clipped, res.enabled, *p, *truth, *ctl_log()))
            elif fill is not None:  # the same row, packed into the writer's buffer in one call
                fill((t_s, t_host), counts, q, cmd, res.applied_A, (res.clipped, res.enabled), p, truth, ctl_log())
            else:  # the same row, built in one call
                append(row((t_s, t_host), counts, q, cmd, res.applied_A, (res.clipped, res.enabled), p, truth, ctl_log()))
            k += 1
            if progress is not None and k % progress_every == 0:
                progress(k, n_total)
            if wait is not None:
                wait(k)
    except KeyboardInterrupt:
        end_reason, detail, exit_code = "interrupted", "KeyboardInterrupt", EXIT_INTERRUPTED
    except DiskError as exc:  # the log cannot be written (disk full, file-size limit, folder gone)
        end_reason, detail, exit_code = "disk_error", str(exc), EXIT_SAFETY
        pending_exc = exc
    except BaseException as exc:
        end_reason, detail, exit_code = "error", f"{type(exc).__name__}: {exc}", EXIT_SAFETY
        pending_exc = exc
    finally:
        wall = time.perf_counter() - wall0
        try:
            device.disable()
        except Exception as exc:  # pragma: no cover - disable must not hide the end reason
            detail = f"{detail}; disable() failed: {exc}"
        try:
            if close_writer:
                end_fields = {}
                hw_meta = getattr(device, "run_metadata", None)  # hardware: timing and link counters
                if callable(hw_meta):
                    try:
                        end_fields["hardware"] = hw_meta()
                        _warn_missed_deadlines(end_fields["hardware"], getattr(device, "url", "the device"))
                    except Exception:  # pragma: no cover - metadata must not hide the end reason
                        pass
                try:
                    writer.close(end_reason, end_detail=detail, exit_code=exit_code, n_ticks=k, t_end_s=t_s + ts if k else 0.0,
                                 wall_s=wall, **end_fields)
                except DiskError as exc:
                    if not isinstance(pending_exc, DiskError):
                        raise
                    # the disk that refused the samples refuses run.toml too (a full disk): the
                    # first error is what to say, with what it left (it said only run.toml)
                    pending_exc = DiskError(pending_exc.what, pending_exc.filename, OSError(
                        pending_exc.errno, f"{pending_exc.strerror}; {exc.what} {exc.filename} failed too ({exc.strerror}): "
                                           "run.toml still says running, `munin runs list` shows the run as unfinished"))
        finally:
            flag.__exit__(None, None, None)
    if progress is not None:
        progress(k, n_total)
    if pending_exc is not None:
        raise pending_exc
    return SessionResult(end_reason, exit_code, k, detail, t_s + ts if k else 0.0, wall, getattr(writer, "run_dir", None))


MISSED_DEADLINES_WARN = 0.01  # more than 1 % of the ticks late: a warning, and run.toml says so


def _warn_missed_deadlines(hw: dict, url: str) -> None:
    """Record the missed-deadline share in ``[hardware.timing]`` and warn above 1 %."""
    timing = hw.get("timing") if isinstance(hw, dict) else None
    if not isinstance(timing, dict):
        return
    ticks, missed = int(timing.get("ticks", 0) or 0), int(timing.get("missed_deadlines", 0) or 0)
    share = missed / ticks if ticks else 0.0
    timing["missed_fraction"] = share
    timing["missed_warning"] = share > MISSED_DEADLINES_WARN
    if share > MISSED_DEADLINES_WARN:
        from munin_cli.errors import warn

        warn(f"{url}: {missed} of {ticks} ticks ({100 * share:.1f} %) were late, more than {100 * MISSED_DEADLINES_WARN:.0f} %: "
             "the control was degraded (run.toml [hardware.timing]; munin hold judges the machine)")


def _nan_tuple(controller) -> tuple:
    return (math.nan,) * len(getattr(controller, "columns", ()))


# ----------------------------------------------------------------------------- run setup
def start_run(
    runs_dir,
    protocol: str,
    device,
    controller,
    *,
    tag: str | None = None,
    command_line: Sequence[str] | None = None,
    protocol_file=None,
    friction_table: str | None = None,
    observer_gains: Mapping | None = None,
    seed: int | None = None,
    plan: Mapping | None = None,
    part_rows: int | None = None,
    part_wall_s: float | None = None,
    background: bool | None = None,
):
    """Create the run folder and its :class:`munin_cli.logs.RunWriter` with the provenance of
    ``run.toml`` (see docs/logs.md). ``background`` (parts written on a worker thread)
    defaults to True for a real-time device and False for the lockstep simulator."""

    from munin_cli import logs

    when = logs.utc_now()
    if runs_dir is not None:
        run_id, run_dir = logs.new_run_dir(runs_dir, protocol, tag, when)
    else:  # memory: the caller stores the run later (logs.write_run_folder)
        run_id, run_dir = "", None
    params = device.params
    simulated = bool(getattr(device, "lockstep", False))
    meta: dict[str, Any] = {
        "run_id": run_id,
        "protocol": protocol,
        "tag": run_id.split("-", 2)[2] if run_id.count("-") >= 2 else "",
        "start_utc": logs.utc_text(when),
        "end_reason": logs.RUNNING,
        "command_line": list(command_line) if command_line is not None else list(sys.argv),
        "package_version": logs.package_version(),
        "git_revision": logs.git_revision(),
        "seed": seed if simulated else None,  # the simulator's: absent on hardware
        "sample_time_s": float(device.sample_time_s),
        "device": {
            "name": params.name,
            "file": str(params.source),
            "sha256": params.sha256,
            "backend": "sim" if simulated else "hardware",
        },
        "friction_table": friction_table or "",
    }
    if protocol_file is not None and run_dir is not None:
        meta["protocol_file"] = logs.protocol_file_meta(protocol_file)
    if observer_gains:
        meta["observer_gains"] = dict(observer_gains)
    desc = getattr(device, "description", None)
    if desc and simulated:  # [sim]: the simulator's profile, seed, start; hardware writes [hardware] at the end
        meta["sim"] = dict(desc)
    if plan:
        meta["plan"] = dict(plan)
    kw = {}
    if part_rows is not None:
        kw["part_rows"] = part_rows
    if part_wall_s is not None:
        kw["part_wall_s"] = part_wall_s
    # the journal bounds what a kill loses: rows of at most JOURNAL_DEVICE_S of device time
    kw["journal_rows"] = max(1, int(logs.JOURNAL_DEVICE_S / float(device.sample_time_s) + 1e-9))
    if background is None:
        background = not getattr(device, "lockstep", False)
    return logs.RunWriter(run_dir, log_columns(device, controller), meta, background=background, **kw)
