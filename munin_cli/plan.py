"""Run plans: everything one run needs, as data (frozen, picklable, no closures or handles).

A :class:`RunPlan` says which device (backend, device file and its sha256, truth profile,
seed, start pose or joint angles, decoupled mode, the environment as data), which controller
(admittance gains and options, joint PD references, constant currents) with which stores
(observer name, friction table id), which reference and action schedule, how long, and where
it came from (protocol, protocol file, arguments). Protocols and the scenario loader produce
plans; :func:`munin_cli.engine.execute` is the only code that runs them; every run writes its
plan into ``run.toml`` (``[plan]``), and :func:`from_dict` reads it back, so
``munin runs rerun`` can execute it again (bit-identical samples on the simulator).

Conventions: SI units, workspace vectors in thesis order (theta, x, y), 1-based joints, times
relative to the run's first tick. Tuples everywhere (so plans compare equal after a round trip
through TOML).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Union

PLAN_VERSION = 1
BACKENDS = ("sim", "udp")
CORIOLIS_MODES = ("complete", "thesis", "none")

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- environment
@dataclass(frozen=True)
class Spring:
    """A linear spring from the handle's centre to ``anchor_m`` (x, y)."""

    stiffness_N_m: float
    anchor_m: tuple[float, float]
    rest_length_m: float = 0.0


@dataclass(frozen=True)
class AnchorMove:
    """At ``t_s`` spring ``spring`` (0-based) is re-anchored at ``anchor_m``: on the simulator
    the environment moves it, on hardware the operator is told to."""

    t_s: float
    spring: int
    anchor_m: tuple[float, float]


@dataclass(frozen=True)
class ScriptedWrench:
    """A scripted external wrench (theta, x, y) on the simulated handle: ``step`` (``wrench``
    from ``t_start_s`` to ``t_end_s``), ``ramp`` (0 at ``t_start_s`` to ``wrench`` at
    ``t_end_s``, held), ``chirp`` (amplitude ``wrench``, ``f0_Hz`` to ``f1_Hz`` from
    ``t_start_s`` to ``t_end_s``), ``multisine`` (``wrench`` the rms per axis, ``n_lines``
    lines from ``f0_Hz`` to ``f1_Hz`` on the grid of ``period_s``, from ``t_start_s`` to
    ``t_end_s``; issue 14's bandwidth protocol)."""

    kind: str
    wrench: Vec3
    t_start_s: float = 0.0
    t_end_s: float = math.inf
    f0_Hz: float = 0.0
    f1_Hz: float = 0.0
    period_s: float = 0.0  # multisine: the period [s] (lines on its grid)
    n_lines: int = 0  # multisine: number of log-spaced lines from f0_Hz to f1_Hz
    ramp_s: float = 0.0  # multisine: amplitude faded in over this time


@dataclass(frozen=True)
class Hand:
    """A simulated operator's hand: an impedance (stiffness, damping per axis) pulling the
    handle along ``path`` = waypoints ``(t_s, theta, x, y)`` (linear in between)."""

    stiffness: Vec3
    damping: Vec3
    path: tuple[tuple[float, float, float, float], ...]


@dataclass(frozen=True)
class EnvironmentPlan:
    springs: tuple[Spring, ...] = ()
    wrenches: tuple[ScriptedWrench, ...] = ()
    hands: tuple[Hand, ...] = ()
    anchor_moves: tuple[AnchorMove, ...] = ()

    @property
    def empty(self) -> bool:
        return not (self.springs or self.wrenches or self.hands or self.anchor_moves)


# ----------------------------------------------------------------------------- device
@dataclass(frozen=True)
class DevicePlan:
    """Which device and how it starts. ``backend`` ``sim`` (the simulator with truth
    ``profile`` and ``seed``) or ``udp`` (hardware at ``address`` HOST:PORT). ``start_pose``
    (theta, x, y) at rest, or in ``decoupled`` mode (second links removed) the joint angles
    ``q0_rad``. ``device_file`` and ``device_sha256``: the device file the plan was made for
    (a rerun warns when it changed)."""

    backend: str = "sim"
    device_file: str = ""
    device_sha256: str = ""
    address: str = ""
    profile: str = "realistic"
    seed: int = 0
    start_pose: Vec3 = ZERO3
    start_pdot: Vec3 = ZERO3
    decoupled: bool = False
    q0_rad: tuple[float, ...] = ()
    environment: EnvironmentPlan = field(default_factory=EnvironmentPlan)
    homed: bool = True  # False: hardware before homing (encoder offsets unknown: no pose, the homing current limit)

    @property
    def is_hardware(self) -> bool:
        return self.backend == "udp"


def device_plan_fields(params, *, backend: str = "sim", address: str = "") -> dict[str, Any]:
    """The device-file fields of a :class:`DevicePlan` for loaded device parameters: the
    backend, the file (absolute, so a rerun from elsewhere finds it) and its sha256."""
    from pathlib import Path

    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    return {"backend": backend, "device_file": str(Path(params.source).resolve()) if params.source else "",
            "device_sha256": params.sha256, "address": address}


# ----------------------------------------------------------------------------- controllers
@dataclass(frozen=True)
class AdmittancePlan:
    """Eq 5-4 with the observer. ``references``: ``(t_s, p_ref, pdot_ref)`` changes (the first
    may be at 0); before the first, ``p_ref`` (``()``: hold the first measured pose). ``dither``:
    amplitude per coordinate of a sine of ``dither_hz`` added to the reference. ``lead_in_s``
    (hardware): move from wherever the handle is to ``start_pose`` with the hold gains first;
    the schedule starts after it. ``md`` ``()`` means not given (a scenario without gains)."""

    kind = "admittance"
    md: tuple[float, ...] = ()
    kd: Vec3 = ZERO3
    kp: Vec3 = ZERO3
    force_estimate: bool = True
    mass_compensation: bool = True
    friction_compensation: bool = True
    coriolis: str = "complete"
    p_ref: tuple[float, ...] = ZERO3
    references: tuple[tuple[float, Vec3, Vec3], ...] = ()
    dither: Vec3 = ZERO3
    dither_hz: float = 0.0
    lead_in_s: float = 0.0
    hold_kp: Vec3 = (0.085, 640.0, 640.0)  # hardware lead-in gains (the fig 6-1 gains, eqs 6-5..6-7)
    hold_kd: Vec3 = (0.0023, 11.3, 11.3)
    current_limit_A: float = 0.0  # > 0: a lower current limit for this run (stepping the stable range on hardware)


@dataclass(frozen=True)
class JointPDPlan:
    """Joint PD tracking piecewise-linear references (friction identification, ch 4-2-2):
    knots ``times_s[j]``, ``positions_rad[j]`` per joint; gains and limits of the protocol.
    ``max_lag_rad``, ``max_lag_s``: a joint lagging its reference by more than that for that
    long stops the run (end reason ``tracking``): the sweeps normally lag under 0.01 rad, a
    joint that cannot follow (the second links still on, a blocked joint) by tenths."""

    kind = "joint_pd"
    times_s: tuple[tuple[float, ...], ...]
    positions_rad: tuple[tuple[float, ...], ...]
    kp: tuple[float, ...]
    kd: tuple[float, ...]
    torque_per_amp: float
    current_limit_A: float
    velocity_filter_hz: float
    lead_in_s: float = 0.0
    max_lag_rad: float = 0.1
    max_lag_s: float = 0.2


@dataclass(frozen=True)
class ConstantPlan:
    """Open loop: the same four currents [A] every tick (``munin simulate``)."""

    kind = "constant"
    currents_A: tuple[float, float, float, float]


@dataclass(frozen=True)
class HomingPlan:
    """Homing at the limit switches (hardware, ``munin home``; docs/hardware.md), in two runs:
    ``phase`` ``locate`` (a small loop around ``park_pose`` to find where the handle rests) and
    ``legs`` (each leg to its switch, with the located ``offsets_rad``, paths from
    ``park_pose``). The device file's ``[homing]`` values are copied in (``switch_angle_rad``,
    ``side``, ``current_limit_A``, speeds, ``backoff_rad``, ``leg_timeout_s``)."""

    kind = "homing"
    phase: str
    park_pose: Vec3
    switch_angle_rad: tuple[float, ...]
    side: tuple[int, ...]
    current_limit_A: float
    speed_rad_s: float
    slow_speed_rad_s: float
    backoff_rad: float
    leg_timeout_s: float
    offsets_rad: tuple[float, ...] = ()
    kp_A_per_rad: float = 10.0
    kd_A_per_rad_s: float = 0.3
    max_tracking_error_rad: float = 0.15
    max_bar_residual_m: float = 0.003
    explore_s: float = 2.0
    explore_amplitude: Vec3 = (0.15, 0.006, 0.006)


ControllerPlan = Union[AdmittancePlan, JointPDPlan, ConstantPlan, HomingPlan]
CONTROLLERS: dict[str, type] = {c.kind: c for c in (AdmittancePlan, JointPDPlan, ConstantPlan, HomingPlan)}


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class RunPlan:
    """One run. ``protocol`` is the run kind (``simulate``, ``admittance``, ``hold``,
    ``friction``, ``step``, ``spring``, ``mass``), ``name`` the plan's name within its protocol
    (the run id's tag unless ``tag``), ``observer`` an observer name under ``<data>/observers``
    (``""``: the thesis' default design), ``friction_table`` a table id (``""``: none),
    ``safety`` overrides of the device file's ``[safety]`` limits, ``labels`` what the analysis
    groups by, ``instructions`` what the operator sets up before a hardware run, ``arguments``
    and ``protocol_file`` the provenance."""

    protocol: str
    name: str
    device: DevicePlan
    controller: ControllerPlan
    duration_s: float
    tag: str = ""
    observer: str = ""
    friction_table: str = ""
    safety: Mapping[str, float] = field(default_factory=dict)
    labels: Mapping[str, Any] = field(default_factory=dict)
    instructions: str = ""
    protocol_file: str = ""
    arguments: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        # mappings hold tuples, not lists, so that a plan equals itself read back from TOML
        for name in ("safety", "labels", "arguments"):
            object.__setattr__(self, name, _tuples(dict(getattr(self, name))))

    def replace(self, **changes) -> "RunPlan":
        return dataclasses.replace(self, **changes)

    def with_device(self, **changes) -> "RunPlan":
        return dataclasses.replace(self, device=dataclasses.replace(self.device, **changes))

    def with_controller(self, **changes) -> "RunPlan":
        return dataclasses.replace(self, controller=dataclasses.replace(self.controller, **changes))

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


# ----------------------------------------------------------------------------- (de)serialising
def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        out = {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        kind = getattr(type(v), "kind", None)
        if kind is not None:
            out = {"kind": kind, **out}
        return out
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, bool) or isinstance(v, (int, str)):
        return v
    if isinstance(v, float):
        return float(v)
    if hasattr(v, "item"):  # numpy scalar
        return v.item()
    raise TypeError(f"plan: cannot store a {type(v).__name__}")


def to_dict(plan: RunPlan) -> dict[str, Any]:
    """Plain dicts, lists and scalars (TOML-writable; no None), with ``version``."""
    return {"version": PLAN_VERSION, **_plain(plan)}


def _tuples(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v


# Reading a plan back (``run.toml``'s ``[plan]``) is reading a file a person may have edited or
# a disk may have damaged: every key is checked as a protocol file's are, against the type of
# its dataclass field, its choices and its physical range (munin_cli/limits.py, docs/limits.md),
# and a wrong one is one InputError naming the file, the table and the key.
WRENCH_KINDS = ("step", "ramp", "chirp", "multisine")
HOMING_PHASES = ("locate", "legs")

#: fields with a fixed set of values
_CHOICES: dict[tuple[type, str], tuple[str, ...]] = {
    (DevicePlan, "backend"): BACKENDS,
    (AdmittancePlan, "coriolis"): CORIOLIS_MODES,
    (ScriptedWrench, "kind"): WRENCH_KINDS,
    (HomingPlan, "phase"): HOMING_PHASES,
}
#: variable-length fields whose length is one of these (``()``: not given)
_LENGTHS: dict[tuple[type, str], tuple[int, ...]] = {
    (AdmittancePlan, "md"): (0, 3),
    (AdmittancePlan, "p_ref"): (0, 3),
    (DevicePlan, "q0_rad"): (0, 4),
}
#: protocol keys (munin_cli/limits.PROTOCOL) whose range a plan field of the same name does not
#: take as it is: a plan's duration has its own (limits.check_plan), a wrench's number of lines is
#: 0 unless it is a multisine (:func:`_check_together`)
_NOT_PROTOCOL_KEYS = {"duration_s", "n_lines"}


class _Mismatch(Exception):
    """A value that is not of its field's type."""


def _conform(hint, v: Any, allow_inf: bool = False) -> Any:
    """``v`` as a value of the type ``hint`` (tuples for lists; ints of a float field as
    floats), else :class:`_Mismatch`. Numbers are finite (``allow_inf``: +inf too, a field
    whose default is inf)."""
    import collections.abc
    from typing import get_args, get_origin

    if hint is Any:
        return _tuples(v)
    if hint is bool:
        if isinstance(v, bool):
            return v
        raise _Mismatch
    if hint is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        raise _Mismatch
    if hint is float:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            f = float(v)
            if math.isfinite(f) or (allow_inf and f == math.inf):
                return f
        raise _Mismatch
    if hint is str:
        if isinstance(v, str):
            return v
        raise _Mismatch
    origin, args = get_origin(hint), get_args(hint)
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise _Mismatch
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_conform(args[0], e) for e in v)
        if len(v) != len(args):
            raise _Mismatch
        return tuple(_conform(a, e) for a, e in zip(args, v))
    if origin in (collections.abc.Mapping, dict):
        if not isinstance(v, Mapping):
            raise _Mismatch
        return {str(k): _conform(args[1], x) for k, x in v.items()}
    raise AssertionError(f"plan field type {hint!r}")


def _describe(hint, plural: bool = False) -> str:
    """What a value of type ``hint`` is, in words (``a list of 3 finite numbers``)."""
    from typing import get_args, get_origin

    words = {bool: ("true or false", "true or false"), int: ("an integer", "integers"), float: ("a finite number", "finite numbers"),
             str: ("a string", "strings"), Any: ("a value", "values")}
    if hint in words:
        return words[hint][plural]
    origin, args = get_origin(hint), get_args(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            inner = _describe(args[0], True)
        elif len(set(args)) == 1:
            inner = f"{len(args)} {_describe(args[0], True)}"
        else:
            inner = "[" + ", ".join(_describe(a) for a in args) + "]"
        return f"{'lists' if plural else 'a list'} of {inner}"
    if origin is not None:  # a mapping
        return f"{'tables' if plural else 'a table'} of {_describe(args[1], True)}"
    return "values" if plural else "a value"


def _got(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


class _Where:
    """Where a value was read: the file (``source``) and the TOML table (``[plan.device]``, or
    ``[[plan.device.environment.springs]] #1`` for an element of an array of tables)."""

    def __init__(self, source: str, path: str, header: str | None = None):
        self.source, self.path = source, path
        self.header = header or f"[{path}]"

    def fail(self, key: str, expected: str, got: Any = dataclasses.MISSING):
        from munin_cli.errors import InputError

        head = f"{self.source}: " if self.source else ""
        tail = "" if got is dataclasses.MISSING else f", got {_got(got)}"
        return InputError(f"{head}{self.header} key '{key}': expected {expected}{tail}")

    def table(self, key: str) -> "_Where":
        return _Where(self.source, f"{self.path}.{key}")

    def element(self, key: str, index: int) -> "_Where":
        return _Where(self.source, f"{self.path}.{key}", f"[[{self.path}.{key}]] #{index + 1}")


def _ranges(where: _Where, key: str, value: Any) -> None:
    """The physical range of a protocol key of the same name (munin_cli/limits.py), for a
    number or each element of a vector (theta, x, y for three)."""
    from munin_cli.limits import check_protocol_value

    if isinstance(value, float) and value == math.inf:  # (an open end: t_end_s)
        return
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        check_protocol_value(where.fail, key, value)
    elif isinstance(value, tuple) and all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in value):
        for i, e in enumerate(value):
            check_protocol_value(where.fail, key, e, i, len(value))


def _hints(cls) -> dict[str, Any]:
    import typing

    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


_HINTS: dict[type, dict[str, Any]] = {}


def _build(cls, data: Any, where: _Where):
    names = {f.name: f for f in dataclasses.fields(cls)}
    if not isinstance(data, Mapping):
        raise _not_table(where, data)
    unknown = sorted(set(data) - set(names) - ({"kind"} if cls in CONTROLLERS.values() else set()))  # (a controller's tag)
    if unknown:
        raise where.fail(unknown[0], f"one of {', '.join(names)} (unknown key)")
    for name, f in names.items():
        if name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise where.fail(name, f"{_describe(_hints(cls)[name])} (missing)")
    kw = {name: _field(cls, name, value, where, names[name]) for name, value in data.items() if name in names}
    for name, f in names.items():  # (the defaults too: the checks of _check_together see every field)
        if name not in kw:
            kw[name] = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    _check_together(cls, kw, where)
    return cls(**kw)


def _not_table(where: _Where, data: Any):
    from munin_cli.errors import InputError

    head = f"{where.source}: " if where.source else ""
    return InputError(f"{head}{where.header}: expected a table, got {_got(data)}")


def _field(cls, name: str, value: Any, where: _Where, f: dataclasses.Field):
    nested = _NESTED.get((cls, name))
    if nested is not None:
        kind, sub = nested
        if kind == "one":
            return _build(sub, value, where.table(name))
        if kind == "many":
            if not isinstance(value, list) or any(not isinstance(v, Mapping) for v in value):
                raise where.fail(name, f"an array of tables [[{where.path}.{name}]]", value)
            return tuple(_build(sub, v, where.element(name, i)) for i, v in enumerate(value))
        if kind == "controller":
            sub_where = where.table(name)
            if not isinstance(value, Mapping):
                raise _not_table(sub_where, value)
            k = value.get("kind")
            if k not in CONTROLLERS:
                raise sub_where.fail("kind", f"one of {', '.join(CONTROLLERS)}", k)
            return _build(CONTROLLERS[k], value, sub_where)
        raise AssertionError(kind)
    hint = _hints(cls)[name]
    if cls is RunPlan and name == "safety":  # (each value by its own rule: _check_together)
        hint = Mapping[str, Any]
    try:
        v = _conform(hint, value, allow_inf=f.default == math.inf)
    except _Mismatch:
        raise where.fail(name, _describe(hint) + (" (or inf)" if f.default == math.inf else ""), value) from None
    choices = _CHOICES.get((cls, name))
    if choices is not None and v not in choices:
        raise where.fail(name, f"one of {', '.join(choices)}", v)
    lengths = _LENGTHS.get((cls, name))
    if lengths is not None and len(v) not in lengths:
        raise where.fail(name, " or ".join(f"{n} numbers" if n else "an empty list" for n in lengths), value)
    if name not in _NOT_PROTOCOL_KEYS:
        _ranges(where, name, v)
    return v


def _check_together(cls, kw: dict[str, Any], where: _Where) -> None:
    """What one field alone does not say: the elements of the nested lists (the reference
    schedule, a hand's path) in their ranges, a spring-anchor move naming a spring there is,
    a multisine's number of lines, the safety overrides."""
    if cls is RunPlan:
        from munin_cli.session import _SAFETY_KEYS, safety_value

        sw = where.table("safety")
        for k in kw["safety"]:
            if k not in _SAFETY_KEYS:
                raise sw.fail(k, f"one of {', '.join(sorted(_SAFETY_KEYS))} (unknown key)")
        kw["safety"] = {k: safety_value(k, v, sw.fail) for k, v in kw["safety"].items()}
    if cls is AdmittancePlan:
        for t, p, pdot in kw["references"]:
            _ranges(where, "t_s", t)
            _ranges(where, "p_ref", p)
            _ranges(where, "pdot_ref", pdot)
        for k in ("current_limit_A", "lead_in_s"):
            if kw[k] < 0:
                raise where.fail(k, "a number >= 0", kw[k])
    elif cls is Hand:
        for row in kw["path"]:
            _ranges(where, "t_s", row[0])
            _ranges(where, "pose", tuple(row[1:]))
    elif cls is ScriptedWrench and kw["kind"] == "multisine":
        _ranges(where, "n_lines", kw["n_lines"])
    elif cls is EnvironmentPlan:
        n = len(kw["springs"])
        for i, m in enumerate(kw["anchor_moves"]):
            if not 0 <= m.spring < n:
                raise where.element("anchor_moves", i).fail("spring", f"the index of one of the {n} springs (0..{n - 1})" if n else
                                                            "the index of a spring (there are none)", m.spring)
    elif cls is JointPDPlan:
        from munin_cli.control.joint_pd import N_JOINTS, JointReference

        try:
            JointReference(kw["times_s"], kw["positions_rad"])
        except ValueError as exc:
            raise where.fail("times_s", f"the knots of a reference per joint, with positions_rad ({exc})") from None
        for k in ("kp", "kd"):
            if len(kw[k]) != N_JOINTS:
                raise where.fail(k, f"{N_JOINTS} gains, one per actuated joint", list(kw[k]))
        for k, positive in (("kp", True), ("kd", False)):
            if any(v <= 0 if positive else v < 0 for v in kw[k]):
                raise where.fail(k, "gains > 0" if positive else "gains >= 0", list(kw[k]))
        for k in ("torque_per_amp", "current_limit_A", "velocity_filter_hz", "max_lag_rad", "max_lag_s"):
            if not kw[k] > 0:
                raise where.fail(k, "a number > 0", kw[k])


#: the fields that are tables (``one``), arrays of tables (``many``) or the controller
_NESTED: dict[tuple[type, str], Any] = {
    (RunPlan, "device"): ("one", DevicePlan),
    (RunPlan, "controller"): ("controller", None),
    (DevicePlan, "environment"): ("one", EnvironmentPlan),
    (EnvironmentPlan, "springs"): ("many", Spring),
    (EnvironmentPlan, "wrenches"): ("many", ScriptedWrench),
    (EnvironmentPlan, "hands"): ("many", Hand),
    (EnvironmentPlan, "anchor_moves"): ("many", AnchorMove),
}


def from_dict(data: Any, source: str = "") -> RunPlan:
    """The :class:`RunPlan` of :func:`to_dict` (e.g. ``run.toml``'s ``[plan]``), every key
    checked: a wrong, missing or unknown one is one :class:`munin_cli.errors.InputError`
    naming ``source`` (the file), the table and the key, e.g. ``<run>/run.toml: [plan.device]
    key 'backend': expected one of sim, udp, got 'xyz'``. (What needs the device file, the
    workspace and the profiles, is checked by :func:`munin_cli.limits.check_plan` and the
    simulator.)"""
    where = _Where(source, "plan")
    if not isinstance(data, Mapping):
        raise _not_table(where, data)
    version = data.get("version", PLAN_VERSION)
    if version != PLAN_VERSION or isinstance(version, bool):
        raise where.fail("version", str(PLAN_VERSION), version)
    body = {k: v for k, v in data.items() if k != "version"}
    return _build(RunPlan, body, where)


def plan_of(meta: Mapping[str, Any], source: str = "") -> RunPlan:
    """The plan a run was made from (its ``run.toml``'s ``[plan]``, read by :func:`from_dict`;
    ``source``: the run.toml's path, named by the errors)."""
    from munin_cli.errors import InputError

    source = source or f"run {meta.get('run_id', '?')}: run.toml"
    if "plan" not in meta:
        raise InputError(f"{source}: no [plan] table (a run made before plans were recorded)")
    return from_dict(meta["plan"], source)
