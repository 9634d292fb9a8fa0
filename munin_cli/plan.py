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
    torque_per_amp: tuple[float, ...]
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


def _build(cls, data: Mapping[str, Any], where: str):
    from munin_cli.errors import InputError

    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names) - {"kind"})
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}")
    kw = {}
    for name, value in data.items():
        if name not in names:  # the controller's "kind" tag
            continue
        kw[name] = _field(cls, name, value, f"{where}.{name}")
    try:
        return cls(**kw)
    except TypeError as exc:
        raise InputError(f"{where}: {exc}") from None


_NESTED: dict[tuple[type, str], Any] = {}


def _field(cls, name: str, value: Any, where: str):
    nested = _NESTED.get((cls, name))
    if nested is None:
        if name in ("labels", "arguments", "safety"):
            return _tuples(dict(value))
        return _tuples(value)
    kind, sub = nested
    if kind == "one":
        return _build(sub, value, where)
    if kind == "many":
        return tuple(_build(sub, v, f"{where}[{i}]") for i, v in enumerate(value))
    if kind == "controller":
        from munin_cli.errors import InputError

        k = value.get("kind") if isinstance(value, Mapping) else None
        if k not in CONTROLLERS:
            raise InputError(f"{where}.kind: expected one of {', '.join(CONTROLLERS)}, got {k!r}")
        return _build(CONTROLLERS[k], value, where)
    raise AssertionError(kind)


_NESTED.update(
    {
        (RunPlan, "device"): ("one", DevicePlan),
        (RunPlan, "controller"): ("controller", None),
        (DevicePlan, "environment"): ("one", EnvironmentPlan),
        (EnvironmentPlan, "springs"): ("many", Spring),
        (EnvironmentPlan, "wrenches"): ("many", ScriptedWrench),
        (EnvironmentPlan, "hands"): ("many", Hand),
        (EnvironmentPlan, "anchor_moves"): ("many", AnchorMove),
    }
)


def from_dict(data: Mapping[str, Any], where: str = "plan") -> RunPlan:
    """The :class:`RunPlan` of :func:`to_dict` (e.g. ``run.toml``'s ``[plan]``)."""
    from munin_cli.errors import InputError

    if not isinstance(data, Mapping):
        raise InputError(f"{where}: expected a table, got {type(data).__name__}")
    version = data.get("version", PLAN_VERSION)
    if version != PLAN_VERSION:
        raise InputError(f"{where}.version: expected {PLAN_VERSION}, got {version!r}")
    body = {k: v for k, v in data.items() if k != "version"}
    return _build(RunPlan, body, where)


def plan_of(meta: Mapping[str, Any]) -> RunPlan:
    """The plan a run was made from (its ``run.toml``'s ``[plan]``)."""
    from munin_cli.errors import InputError

    if "plan" not in meta:
        raise InputError(f"run {meta.get('run_id', '?')}: run.toml has no [plan] (made before plans were recorded)")
    return from_dict(meta["plan"], f"run {meta.get('run_id', '?')}: [plan]")
