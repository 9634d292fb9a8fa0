"""Typed, frozen, validated device parameters loaded from a device TOML file.

Every value of ``data/devices/munin.toml`` ends up in one of the frozen dataclasses below.
The loader checks every key: a missing key, an unknown key, a wrong type, a non-positive
length or mass, a sign that is not +-1, or a layout that cannot assemble over its workspace
raises :class:`munin_cli.errors.InputError` with one line naming the file, the key and what
was expected.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from munin_cli.errors import InputError

DEFAULT_DEVICE_PATH = Path("data/devices/munin.toml")


@dataclass(frozen=True)
class Leg:
    """One leg: base joint position [m], link lengths [m], elbow branch (+1 or -1)."""

    base: tuple[float, float]
    L1: float
    L2: float
    elbow_sign: int


@dataclass(frozen=True)
class Body:
    """A rigid body: mass [kg], centre of mass offset along the link from its proximal
    joint [m], moment of inertia about the centre of mass [kg m^2]."""

    mass: float
    com: float
    Izz: float


@dataclass(frozen=True)
class Geometry:
    ee_half_length: float
    assembly_sign: tuple[int, int]
    legs: tuple[Leg, Leg, Leg, Leg]


@dataclass(frozen=True)
class Inertia:
    link1: tuple[Body, Body, Body, Body]
    link2: tuple[Body, Body, Body, Body]
    joint2_mass: float
    joint3_mass: float
    ee: Body


@dataclass(frozen=True)
class Actuation:
    gear_ratio: float
    torque_constant: float  # N m / A, motor side
    current_limit: float  # A
    joint_inertia: float  # kg m^2 per actuated joint

    @property
    def torque_per_amp(self) -> float:
        """Actuated-joint torque per motor current [N m / A]."""
        return self.gear_ratio * self.torque_constant

    @property
    def torque_limit(self) -> float:
        """Actuated-joint torque at the current limit [N m]."""
        return self.torque_per_amp * self.current_limit


@dataclass(frozen=True)
class Sensing:
    encoder_cpr: int
    quadrature: int

    def counts_per_joint_rev(self, gear_ratio: float) -> float:
        return self.encoder_cpr * self.quadrature * gear_ratio


@dataclass(frozen=True)
class Workspace:
    """Software workspace limits [rad, m, m] in (theta, x, y) order."""

    theta: tuple[float, float]
    x: tuple[float, float]
    y: tuple[float, float]

    def contains(self, p) -> bool:
        return (
            self.theta[0] <= p[0] <= self.theta[1]
            and self.x[0] <= p[1] <= self.x[1]
            and self.y[0] <= p[2] <= self.y[1]
        )

    @property
    def lower(self) -> tuple[float, float, float]:
        return (self.theta[0], self.x[0], self.y[0])

    @property
    def upper(self) -> tuple[float, float, float]:
        return (self.theta[1], self.x[1], self.y[1])


@dataclass(frozen=True)
class Device:
    """All parameters of one device, as read from its device file."""

    name: str
    sample_time: float
    geometry: Geometry
    inertia: Inertia
    actuation: Actuation
    sensing: Sensing
    workspace: Workspace
    # Sections owned by higher layers (simulator profiles, control limits, homing, ...): kept
    # as plain read-only tables here and validated by the layer that uses them.
    extra: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    sha256: str = ""


# ----------------------------------------------------------------------------- validation
# Sections the loader understands itself, and sections it passes through to other layers.
_PASSTHROUGH_SECTIONS = ("profiles", "control_limits", "homing", "safety")
_TOP_KEYS = ("name", "sample_time", "geometry", "inertia", "actuation", "sensing", "workspace")


class _Reader:
    """Reads one TOML table with key-path aware error messages."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, expected: str, got: Any = None) -> InputError:
        got_text = "" if got is None else f", got {got!r}"
        return InputError(f"{self.source}: key '{key}': expected {expected}{got_text}")

    def table(self, tbl: Mapping, key: str, path: str) -> Mapping:
        full = f"{path}.{key}" if path else key
        if key not in tbl:
            raise self.fail(full, "a table (missing)")
        val = tbl[key]
        if not isinstance(val, Mapping):
            raise self.fail(full, "a table", val)
        return val

    def no_unknown(self, tbl: Mapping, allowed, path: str) -> None:
        for k in tbl:
            if k not in allowed:
                full = f"{path}.{k}" if path else k
                raise self.fail(full, "one of " + ", ".join(sorted(allowed)) + " (unknown key)")

    def number(self, tbl: Mapping, key: str, path: str, *, positive=False, nonneg=False) -> float:
        full = f"{path}.{key}" if path else key
        if key not in tbl:
            raise self.fail(full, "a number (missing)")
        val = tbl[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise self.fail(full, "a number", val)
        val = float(val)
        if not math.isfinite(val):
            raise self.fail(full, "a finite number", val)
        if positive and not val > 0:
            raise self.fail(full, "a number > 0", val)
        if nonneg and not val >= 0:
            raise self.fail(full, "a number >= 0", val)
        self.bounds(full, val)
        return val

    def bounds(self, full: str, val: float) -> None:
        """The key's physical range (munin_cli/limits.py, docs/limits.md)."""
        from munin_cli.limits import device_range

        rng = device_range(full)
        if rng is not None and not rng.ok(float(val)):
            raise self.fail(full, f"{rng.text()} (physical range, docs/limits.md)", val)

    def integer(self, tbl: Mapping, key: str, path: str, *, positive=False) -> int:
        full = f"{path}.{key}" if path else key
        if key not in tbl:
            raise self.fail(full, "an integer (missing)")
        val = tbl[key]
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.fail(full, "an integer", val)
        if positive and val <= 0:
            raise self.fail(full, "an integer > 0", val)
        self.bounds(full, val)
        return val

    def sign(self, tbl: Mapping, key: str, path: str) -> int:
        full = f"{path}.{key}" if path else key
        if key not in tbl:
            raise self.fail(full, "+1 or -1 (missing)")
        val = tbl[key]
        if isinstance(val, bool) or val not in (1, -1):
            raise self.fail(full, "+1 or -1", val)
        return int(val)

    def vector(self, tbl: Mapping, key: str, path: str, n: int) -> tuple[float, ...]:
        full = f"{path}.{key}" if path else key
        if key not in tbl:
            raise self.fail(full, f"a list of {n} numbers (missing)")
        val = tbl[key]
        if (
            not isinstance(val, list)
            or len(val) != n
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in val)
            or any(not math.isfinite(float(v)) for v in val)
        ):
            raise self.fail(full, f"a list of {n} finite numbers", val)
        for v in val:
            self.bounds(full, v)
        return tuple(float(v) for v in val)

    def range(self, tbl: Mapping, key: str, path: str) -> tuple[float, float]:
        lo, hi = self.vector(tbl, key, path, 2)
        if not lo < hi:
            raise self.fail(f"{path}.{key}", "[low, high] with low < high", [lo, hi])
        return (lo, hi)


def _body(r: _Reader, tbl: Mapping, key: str, *, com_allowed_zero=True) -> Body:
    sub = r.table(tbl, key, "inertia")
    path = f"inertia.{key}"
    r.no_unknown(sub, ("mass", "com", "Izz"), path)
    return Body(
        mass=r.number(sub, "mass", path, nonneg=True),
        com=r.number(sub, "com", path, nonneg=com_allowed_zero, positive=not com_allowed_zero),
        Izz=r.number(sub, "Izz", path, nonneg=True),
    )


def parse_device(data: Mapping, source: str = "<memory>", sha256: str = "") -> Device:
    """Validate a device table (as read from TOML) into a :class:`Device`."""
    r = _Reader(source)
    r.no_unknown(data, _TOP_KEYS + _PASSTHROUGH_SECTIONS, "")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise r.fail("name", "a non-empty string", name)
    sample_time = r.number(data, "sample_time", "", positive=True)
    if sample_time > 0.1:
        raise r.fail("sample_time", "a sample time in s, at most 0.1", sample_time)

    g = r.table(data, "geometry", "")
    r.no_unknown(g, ("ee_half_length", "assembly_sign", "leg1", "leg2", "leg3", "leg4"), "geometry")
    ee_half = r.number(g, "ee_half_length", "geometry", positive=True)
    if "assembly_sign" not in g:
        raise r.fail("geometry.assembly_sign", "a list of two signs +1/-1 (missing)")
    asg = g["assembly_sign"]
    if not isinstance(asg, list) or len(asg) != 2 or any(isinstance(v, bool) or v not in (1, -1) for v in asg):
        raise r.fail("geometry.assembly_sign", "a list of two signs, each +1 or -1", asg)
    legs = []
    for i in range(1, 5):
        key = f"leg{i}"
        lt = r.table(g, key, "geometry")
        path = f"geometry.{key}"
        r.no_unknown(lt, ("base", "L1", "L2", "elbow_sign"), path)
        legs.append(
            Leg(
                base=r.vector(lt, "base", path, 2),  # type: ignore[arg-type]
                L1=r.number(lt, "L1", path, positive=True),
                L2=r.number(lt, "L2", path, positive=True),
                elbow_sign=r.sign(lt, "elbow_sign", path),
            )
        )
    geometry = Geometry(ee_half_length=ee_half, assembly_sign=(int(asg[0]), int(asg[1])), legs=tuple(legs))  # type: ignore[arg-type]

    it = r.table(data, "inertia", "")
    allowed = [f"leg{i}_link{s}" for i in range(1, 5) for s in (1, 2)] + ["joint2_mass", "joint3_mass", "ee"]
    r.no_unknown(it, allowed, "inertia")
    inertia = Inertia(
        link1=tuple(_body(r, it, f"leg{i}_link1") for i in range(1, 5)),  # type: ignore[arg-type]
        link2=tuple(_body(r, it, f"leg{i}_link2") for i in range(1, 5)),  # type: ignore[arg-type]
        joint2_mass=r.number(it, "joint2_mass", "inertia", nonneg=True),
        joint3_mass=r.number(it, "joint3_mass", "inertia", nonneg=True),
        ee=_body(r, it, "ee"),
    )
    for i in range(4):
        for s, bodies, length in ((1, inertia.link1, legs[i].L1), (2, inertia.link2, legs[i].L2)):
            if bodies[i].com > length:
                raise r.fail(f"inertia.leg{i + 1}_link{s}.com", f"an offset within the link (0..{length} m)", bodies[i].com)

    a = r.table(data, "actuation", "")
    r.no_unknown(a, ("gear_ratio", "torque_constant", "current_limit", "joint_inertia"), "actuation")
    actuation = Actuation(
        gear_ratio=r.number(a, "gear_ratio", "actuation", positive=True),
        torque_constant=r.number(a, "torque_constant", "actuation", positive=True),
        current_limit=r.number(a, "current_limit", "actuation", positive=True),
        joint_inertia=r.number(a, "joint_inertia", "actuation", nonneg=True),
    )

    s = r.table(data, "sensing", "")
    r.no_unknown(s, ("encoder_cpr", "quadrature"), "sensing")
    sensing = Sensing(
        encoder_cpr=r.integer(s, "encoder_cpr", "sensing", positive=True),
        quadrature=r.integer(s, "quadrature", "sensing", positive=True),
    )

    w = r.table(data, "workspace", "")
    r.no_unknown(w, ("theta", "x", "y"), "workspace")
    workspace = Workspace(theta=r.range(w, "theta", "workspace"), x=r.range(w, "x", "workspace"), y=r.range(w, "y", "workspace"))

    extra = {k: data[k] for k in _PASSTHROUGH_SECTIONS if k in data}
    for k, v in extra.items():
        if not isinstance(v, Mapping):
            raise r.fail(k, "a table", v)
    from munin_cli.limits import check_device_sections

    check_device_sections(extra, source, actuation.current_limit)  # physical ranges (docs/limits.md)
    device = Device(
        name=name,
        sample_time=sample_time,
        geometry=geometry,
        inertia=inertia,
        actuation=actuation,
        sensing=sensing,
        workspace=workspace,
        extra=extra,
        source=source,
        sha256=sha256,
    )
    _check_assembly(device, r)
    return device


def _check_assembly(device: Device, r: _Reader) -> None:
    """Every corner and the centre of the workspace must assemble with the file's branches."""
    from munin_cli.model.kinematics import AssemblyError, check_pose_assembles

    ws = device.workspace
    poses = [(0.5 * (ws.theta[0] + ws.theta[1]), 0.5 * (ws.x[0] + ws.x[1]), 0.5 * (ws.y[0] + ws.y[1]))]
    poses += [(t, x, y) for t in ws.theta for x in ws.x for y in ws.y]
    for p in poses:
        try:
            check_pose_assembles(device.geometry, p)
        except AssemblyError as exc:
            raise r.fail(
                exc.key,
                f"a layout that assembles over the workspace; at p = ({p[0]:.3f} rad, {p[1]:.3f} m, {p[2]:.3f} m) {exc}",
            ) from None


def load_device(path: str | Path = DEFAULT_DEVICE_PATH) -> Device:
    """Read and validate a device file; raise :class:`InputError` naming file and key."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: device file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read device file ({exc.strerror})") from None
    if b"\x00" in raw:
        raise InputError(f"{path}: device file: expected UTF-8 text, got a binary file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: device file: not UTF-8 text (byte {exc.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_device(data, source=str(path), sha256=hashlib.sha256(raw).hexdigest())
