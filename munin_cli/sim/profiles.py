"""Truth profiles of the simulated Munin: how the simulated device differs from the model.

A profile is read from the device file's ``[profiles.<name>]`` table (``device.extra
["profiles"]``). Keys (every list has one value per actuated joint, joints 1..4):

``description``               free text (optional)
``base``                      name of another profile whose values this one starts from
``coulomb_pos_Nm``            Coulomb level when the joint turns in the positive direction [N m]
``coulomb_neg_Nm``            Coulomb level when the joint turns in the negative direction [N m]
``stribeck_ratio``            static (break-away) level / Coulomb level, >= 1 [-]
``stribeck_velocity_rad_s``   Stribeck velocity v_s [rad/s] (> 0 where stribeck_ratio > 1)
``viscous_Nms_rad``           viscous coefficient [N m s/rad]
``coulomb_scale``             factors on both Coulomb levels (and so on the static level) [-]
``viscous_scale``             factors on the viscous coefficient [-]
``encoder_quantization``      true: encoders report whole counts; false: exact angles
``current_saturation``        true: the device clips currents at ``actuation.current_limit``

Run-to-run variation (one number each, 0 = off; drawn per run from the run's seed, see
:class:`RunVariation`; ``ideal`` has all of them at 0):

``encoder_phase_counts``      width [counts] of the uniform spread of each encoder's grid
                              phase (where the count boundaries sit relative to the joint
                              angle), in [0, 1]; 1 = anywhere in a whole count
``current_noise_A``           std of zero-mean Gaussian noise on each motor's applied current,
                              one value per control period per motor [A]
``friction_spread``           std of the per-run, per-joint relative change ``e`` of the dry
                              friction (Coulomb and static levels both multiplied by 1 + e) [-]
``start_pose_std``            std of the Gaussian offset of the start pose (theta, x, y)
                              [rad, m, m] (list of 3)
``start_joint_std_rad``       decoupled mode: std of the Gaussian offset of each start joint
                              angle [rad]
``[profiles.<name>.body_scale]`` explicit factors on the model's body parameters (no random
                              draw): ``link1_mass``, ``link1_Izz``, ``link2_mass``,
                              ``link2_Izz`` (lists of 4), ``joint2_mass``, ``joint3_mass``,
                              ``ee_mass``, ``ee_Izz``, ``joint_inertia`` (numbers)

The friction torque on joint i at joint velocity ``w`` (``tau_fric`` is the torque friction
exerts ON the joint, so it opposes the motion) is

    w > 0:  tau_fric = -Fc+ (1 + (r - 1) exp(-(w / v_s)^2)) - b w
    w < 0:  tau_fric = +Fc- (1 + (r - 1) exp(-(w / v_s)^2)) - b w
    w = 0:  tau_fric in [-r Fc+, r Fc-]   (stiction: whatever holds the joint still)

with ``Fc+ = coulomb_pos_Nm * coulomb_scale``, ``r = stribeck_ratio``, ``b = viscous_Nms_rad
* viscous_scale``. Missing keys take their value from ``base``, or else the ideal value
(no friction, scale 1, no quantization, saturation on). The profile ``ideal`` needs no table:
without one it is the built-in ideal profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from munin_cli.errors import InputError
from munin_cli.model.params import Actuation, Body, Device, Inertia

PROFILE_NAMES = ("ideal", "realistic", "cable-replaced")  # the Munin device file's (data/devices/munin.toml)


def profile_names(device: Device) -> tuple[str, ...]:
    """The truth profiles a device file offers: ``ideal`` (always) and its ``[profiles.<name>]``."""
    profiles = device.extra.get("profiles", {})
    names = list(profiles) if isinstance(profiles, Mapping) else []
    return tuple(["ideal"] + [n for n in names if n != "ideal"])


def check_profile(device: Device, name: str, what: str = "profile") -> None:
    """:class:`InputError` naming ``what`` unless ``name`` is one of the device file's
    profiles (:func:`profile_names`)."""
    names = profile_names(device)
    if name not in names:
        raise InputError(f"{what}: expected one of {', '.join(names)}, got {name!r}")

_JOINT_KEYS = (
    "coulomb_pos_Nm",
    "coulomb_neg_Nm",
    "stribeck_ratio",
    "stribeck_velocity_rad_s",
    "viscous_Nms_rad",
    "coulomb_scale",
    "viscous_scale",
)
_BOOL_KEYS = ("encoder_quantization", "current_saturation")
#: run-to-run variation: key -> (lower bound, upper bound) of a number
_VAR_NUM_KEYS = {
    "encoder_phase_counts": (0.0, 1.0),
    "current_noise_A": (0.0, 0.25),
    "friction_spread": (0.0, 0.2),
    "start_joint_std_rad": (0.0, 0.1),
}
_START_POSE_STD_HI = (0.1, 0.01, 0.01)  # rad, m, m
_TOP_KEYS = ("description", "base", "body_scale") + _JOINT_KEYS + _BOOL_KEYS + tuple(_VAR_NUM_KEYS) + ("start_pose_std",)
_BODY_LIST_KEYS = ("link1_mass", "link1_Izz", "link2_mass", "link2_Izz")
_BODY_NUM_KEYS = ("joint2_mass", "joint3_mass", "ee_mass", "ee_Izz", "joint_inertia")

_ONES = (1.0, 1.0, 1.0, 1.0)
_ZEROS = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class BodyScale:
    """Explicit factors on the model's body parameters (1 = the model's value)."""

    link1_mass: tuple[float, float, float, float] = _ONES
    link1_Izz: tuple[float, float, float, float] = _ONES
    link2_mass: tuple[float, float, float, float] = _ONES
    link2_Izz: tuple[float, float, float, float] = _ONES
    joint2_mass: float = 1.0
    joint3_mass: float = 1.0
    ee_mass: float = 1.0
    ee_Izz: float = 1.0
    joint_inertia: float = 1.0

    def factors(self) -> list[float]:
        """Every factor, flat (for checks such as 'all within +-3%')."""
        out: list[float] = []
        for k in _BODY_LIST_KEYS:
            out.extend(getattr(self, k))
        out.extend(getattr(self, k) for k in _BODY_NUM_KEYS)
        return out

    def apply(self, device: Device) -> Device:
        """The device with its masses and inertias scaled (a new frozen Device)."""
        it = device.inertia

        def sc(b: Body, fm: float, fi: float) -> Body:
            return Body(mass=b.mass * fm, com=b.com, Izz=b.Izz * fi)

        inertia = Inertia(
            link1=tuple(sc(it.link1[i], self.link1_mass[i], self.link1_Izz[i]) for i in range(4)),  # type: ignore[arg-type]
            link2=tuple(sc(it.link2[i], self.link2_mass[i], self.link2_Izz[i]) for i in range(4)),  # type: ignore[arg-type]
            joint2_mass=it.joint2_mass * self.joint2_mass,
            joint3_mass=it.joint3_mass * self.joint3_mass,
            ee=sc(it.ee, self.ee_mass, self.ee_Izz),
        )
        act: Actuation = replace(device.actuation, joint_inertia=device.actuation.joint_inertia * self.joint_inertia)
        return replace(device, inertia=inertia, actuation=act)


@dataclass(frozen=True)
class TruthProfile:
    """What the simulated device is, beyond the model: friction per actuated joint, body
    parameter factors, encoder quantization, current saturation. Friction arrays are per
    joint (4,), already multiplied by their scales."""

    name: str
    coulomb_pos_Nm: tuple[float, float, float, float] = _ZEROS
    coulomb_neg_Nm: tuple[float, float, float, float] = _ZEROS
    stribeck_ratio: tuple[float, float, float, float] = _ONES
    stribeck_velocity_rad_s: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 0.1)
    viscous_Nms_rad: tuple[float, float, float, float] = _ZEROS
    body_scale: BodyScale = field(default_factory=BodyScale)
    encoder_quantization: bool = False
    current_saturation: bool = True
    description: str = ""
    #: run-to-run variation magnitudes (module docstring); all 0 = every run the same
    encoder_phase_counts: float = 0.0
    current_noise_A: float = 0.0
    friction_spread: float = 0.0
    start_pose_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_joint_std_rad: float = 0.0

    @classmethod
    def ideal(cls) -> "TruthProfile":
        """No friction, no parameter mismatch, exact encoders (saturation stays on)."""
        return cls(name="ideal", description="built-in: no friction, no mismatch, no quantization")

    @property
    def has_friction(self) -> bool:
        return any(v > 0.0 for v in self.coulomb_pos_Nm + self.coulomb_neg_Nm + self.viscous_Nms_rad)

    @property
    def has_variation(self) -> bool:
        """True when a run's seed changes anything (some variation magnitude is nonzero)."""
        return (
            (self.encoder_phase_counts > 0.0 and self.encoder_quantization)
            or self.current_noise_A > 0.0
            or self.friction_spread > 0.0
            or any(v > 0.0 for v in self.start_pose_std)
            or self.start_joint_std_rad > 0.0
        )

    def nominal(self) -> "TruthProfile":
        """The same profile with every run-to-run variation magnitude at 0."""
        return replace(self, encoder_phase_counts=0.0, current_noise_A=0.0, friction_spread=0.0,
                       start_pose_std=(0.0, 0.0, 0.0), start_joint_std_rad=0.0)

    def with_dry_friction_scale(self, scale) -> "TruthProfile":
        """The profile with each joint's Coulomb levels (and so its static levels) multiplied
        by ``scale`` (4,); viscous friction unchanged."""
        sc = tuple(float(v) for v in scale)
        return replace(
            self,
            coulomb_pos_Nm=tuple(c * f for c, f in zip(self.coulomb_pos_Nm, sc)),
            coulomb_neg_Nm=tuple(c * f for c, f in zip(self.coulomb_neg_Nm, sc)),
        )

    @property
    def static_pos_Nm(self) -> tuple[float, ...]:
        """Break-away level in the positive direction per joint [N m]."""
        return tuple(c * r for c, r in zip(self.coulomb_pos_Nm, self.stribeck_ratio))

    @property
    def static_neg_Nm(self) -> tuple[float, ...]:
        """Break-away level in the negative direction per joint [N m]."""
        return tuple(c * r for c, r in zip(self.coulomb_neg_Nm, self.stribeck_ratio))

    def friction_torque(self, joint: int, w_rad_s: float) -> float:
        """Friction torque on a joint moving at ``w`` != 0 (the kinetic branch of the law in
        the module docstring) [N m]; 0 at rest (the static value is set-valued)."""
        if w_rad_s == 0.0:
            return 0.0
        vs = self.stribeck_velocity_rad_s[joint]
        shape = 1.0 + (self.stribeck_ratio[joint] - 1.0) * math.exp(-((w_rad_s / vs) ** 2))
        if w_rad_s > 0.0:
            return -self.coulomb_pos_Nm[joint] * shape - self.viscous_Nms_rad[joint] * w_rad_s
        return self.coulomb_neg_Nm[joint] * shape - self.viscous_Nms_rad[joint] * w_rad_s

    def true_device(self, device: Device) -> Device:
        """The simulated device's own parameter instance (masses and inertias scaled)."""
        return self.body_scale.apply(device)


# ----------------------------------------------------------------------------- run-to-run variation
@dataclass(frozen=True)
class RunVariation:
    """What one run of the simulated device draws from its seed (docs/simulator.md, "Run-to-run
    variation"). :meth:`draw` takes them from a ``numpy`` Generator in this fixed order, always
    all of them whatever the magnitudes (so switching one source off leaves the others' values
    unchanged):

    1. ``rng.random(4)``: encoder grid phase ``0.5 + w (u - 0.5)`` [counts], ``w`` =
       ``encoder_phase_counts`` (a quantizing encoder reports ``floor(q k + phase)``; 0.5 is
       rounding to the nearest count, the phase when ``w = 0``);
    2. ``rng.standard_normal(4)``: friction factors ``max(0, 1 + friction_spread z)`` per joint;
    3. ``rng.standard_normal(3)``: start pose offset ``start_pose_std * z`` [rad, m, m];
    4. ``rng.standard_normal(4)``: decoupled start joint offset ``start_joint_std_rad * z`` [rad].

    The same generator then gives the current noise, in blocks (the plant's business).
    ``nominal()`` is the run without variation (what a plant without a seed is)."""

    encoder_phase_counts: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 0.5)
    friction_scale: tuple[float, float, float, float] = _ONES
    start_pose_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_joint_offset_rad: tuple[float, float, float, float] = _ZEROS
    current_noise_A: float = 0.0

    @classmethod
    def nominal(cls) -> "RunVariation":
        return cls()

    @classmethod
    def draw(cls, profile: TruthProfile, rng: np.random.Generator) -> "RunVariation":
        u = rng.random(4)
        zf = rng.standard_normal(4)
        zp = rng.standard_normal(3)
        zq = rng.standard_normal(4)
        w = profile.encoder_phase_counts if profile.encoder_quantization else 0.0
        phase = tuple(0.5 + w * (float(v) - 0.5) for v in u) if w > 0.0 else (0.5, 0.5, 0.5, 0.5)
        sf = profile.friction_spread
        scale = tuple(max(0.0, 1.0 + sf * float(z)) for z in zf) if sf > 0.0 else _ONES
        sp = profile.start_pose_std
        dp = tuple(s * float(z) if s > 0.0 else 0.0 for s, z in zip(sp, zp))
        sq = profile.start_joint_std_rad
        dq = tuple(sq * float(z) for z in zq) if sq > 0.0 else _ZEROS
        return cls(phase, scale, dp, dq, float(profile.current_noise_A))  # type: ignore[arg-type]

    @property
    def is_nominal(self) -> bool:
        return self == RunVariation()

    def to_dict(self, decoupled: bool) -> dict:
        """The draws as plain lists (for the run's provenance, ``run.toml [sim.variation]``)."""
        out: dict = {
            "encoder_phase_counts": list(self.encoder_phase_counts),
            "friction_scale": list(self.friction_scale),
            "current_noise_A": self.current_noise_A,
        }
        if decoupled:
            out["start_joint_offset_rad"] = list(self.start_joint_offset_rad)
        else:
            out["start_pose_offset"] = list(self.start_pose_offset)
        return out


# ----------------------------------------------------------------------------- loading
class _P:
    def __init__(self, source: str, name: str):
        self.source = source
        self.name = name

    def fail(self, key: str, expected: str, got: Any = None) -> InputError:
        got_text = "" if got is None else f", got {got!r}"
        return InputError(f"{self.source}: key 'profiles.{self.name}.{key}': expected {expected}{got_text}")

    def num(self, val: Any, key: str, *, lo: float | None = None, lo_open: bool = False, hi: float | None = None) -> float:
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(float(val)):
            raise self.fail(key, "a finite number", val)
        v = float(val)
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.fail(key, f"a number {'>' if lo_open else '>='} {lo:g}" + ("" if hi is None else f" and <= {hi:g}"), val)
        if hi is not None and v > hi:
            raise self.fail(key, f"a number <= {hi:g}", val)
        return v

    def vec4(self, val: Any, key: str, **kw) -> tuple[float, float, float, float]:
        if not isinstance(val, list) or len(val) != 4:
            raise self.fail(key, "a list of 4 numbers (joints 1..4)", val)
        return tuple(self.num(v, key, **kw) for v in val)  # type: ignore[return-value]


def _merged_table(profiles: Mapping, name: str, source: str, seen: tuple[str, ...] = ()) -> dict:
    """The profile's table with its ``base`` chain resolved (later keys override)."""
    if name in seen:
        raise InputError(f"{source}: key 'profiles.{seen[-1]}.base': cycle through profile {name!r}")
    tbl = profiles.get(name)
    if not isinstance(tbl, Mapping):
        if tbl is None:
            where = f"profiles.{seen[-1]}.base" if seen else f"profiles.{name}"
            raise InputError(f"{source}: key '{where}': no profile {name!r} (available: {', '.join(sorted(profiles)) or 'none'})")
        raise InputError(f"{source}: key 'profiles.{name}': expected a table, got {tbl!r}")
    p = _P(source, name)
    for k in tbl:
        if k not in _TOP_KEYS:
            raise p.fail(k, "one of " + ", ".join(sorted(_TOP_KEYS)) + " (unknown key)")
    out: dict = {}
    if "base" in tbl:
        base = tbl["base"]
        if not isinstance(base, str):
            raise p.fail("base", "a profile name", base)
        out = _merged_table(profiles, base, source, seen + (name,))
        out.pop("description", None)
        out.pop("_origin", None)
    body = dict(out.get("body_scale", {}))
    for k, v in tbl.items():
        if k == "body_scale":
            if not isinstance(v, Mapping):
                raise p.fail("body_scale", "a table", v)
            body.update(v)
        elif k != "base":
            out[k] = v
    if body or "body_scale" in tbl:
        out["body_scale"] = body
    out["_origin"] = name
    return out


def load_profile(device: Device, name: str) -> TruthProfile:
    """The named truth profile of a device file; :class:`InputError` naming the key on an
    unknown name, an unknown key or a bad value."""
    source = device.source
    profiles = device.extra.get("profiles", {})
    if not isinstance(profiles, Mapping):
        raise InputError(f"{source}: key 'profiles': expected a table, got {profiles!r}")
    if name not in profiles:
        if name == "ideal":
            return TruthProfile.ideal()
        avail = sorted(set(profiles) | {"ideal"})
        raise InputError(f"{source}: key 'profiles.{name}': no such profile (available: {', '.join(avail)})")
    tbl = _merged_table(profiles, name, source)
    p = _P(source, name)

    def v4(key: str, default, **kw):
        return p.vec4(tbl[key], key, **kw) if key in tbl else default

    cpos = v4("coulomb_pos_Nm", _ZEROS, lo=0.0)
    cneg = v4("coulomb_neg_Nm", _ZEROS, lo=0.0)
    ratio = v4("stribeck_ratio", _ONES, lo=1.0, hi=10.0)
    vs = v4("stribeck_velocity_rad_s", (0.1, 0.1, 0.1, 0.1), lo=0.0, lo_open=True)
    visc = v4("viscous_Nms_rad", _ZEROS, lo=0.0)
    cs = v4("coulomb_scale", _ONES, lo=0.0)
    vsc = v4("viscous_scale", _ONES, lo=0.0)
    flags = {}
    for k, default in (("encoder_quantization", False), ("current_saturation", True)):
        val = tbl.get(k, default)
        if not isinstance(val, bool):
            raise p.fail(k, "true or false", val)
        flags[k] = val
    desc = tbl.get("description", "")
    if not isinstance(desc, str):
        raise p.fail("description", "a string", desc)
    var: dict[str, Any] = {}
    for k, (lo, hi) in _VAR_NUM_KEYS.items():
        if k in tbl:
            var[k] = p.num(tbl[k], k, lo=lo, hi=hi)
    if "start_pose_std" in tbl:
        sps = tbl["start_pose_std"]
        if not isinstance(sps, list) or len(sps) != 3:
            raise p.fail("start_pose_std", "a list of 3 numbers (theta [rad], x [m], y [m])", sps)
        var["start_pose_std"] = tuple(p.num(v, "start_pose_std", lo=0.0, hi=h) for v, h in zip(sps, _START_POSE_STD_HI))

    body_tbl = tbl.get("body_scale", {})
    bk: dict[str, Any] = {}
    for k in body_tbl:
        if k not in _BODY_LIST_KEYS + _BODY_NUM_KEYS:
            raise p.fail(f"body_scale.{k}", "one of " + ", ".join(_BODY_LIST_KEYS + _BODY_NUM_KEYS) + " (unknown key)")
    for k in _BODY_LIST_KEYS:
        if k in body_tbl:
            bk[k] = p.vec4(body_tbl[k], f"body_scale.{k}", lo=0.5, hi=2.0)
    for k in _BODY_NUM_KEYS:
        if k in body_tbl:
            bk[k] = p.num(body_tbl[k], f"body_scale.{k}", lo=0.5, hi=2.0)

    return TruthProfile(
        name=name,
        coulomb_pos_Nm=tuple(c * s for c, s in zip(cpos, cs)),  # type: ignore[arg-type]
        coulomb_neg_Nm=tuple(c * s for c, s in zip(cneg, cs)),  # type: ignore[arg-type]
        stribeck_ratio=ratio,
        stribeck_velocity_rad_s=vs,
        viscous_Nms_rad=tuple(b * s for b, s in zip(visc, vsc)),  # type: ignore[arg-type]
        body_scale=BodyScale(**bk),
        encoder_quantization=flags["encoder_quantization"],
        current_saturation=flags["current_saturation"],
        description=desc,
        **var,
    )
