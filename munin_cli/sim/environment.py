"""The simulated Munin's environment: everything that pushes on the handle.

All of it acts as one external wrench ``(tau_z [N m], F_x [N], F_y [N])`` on the handle,
about and at the handle centre P, in the base frame (the thesis' W_P,ext reduced to 3):

- :class:`Spring`: a linear spring (stiffness [N/m], rest length [m], 0 by default) between
  the handle centre and an anchor point in the base frame; the anchor can be moved at any
  time (:meth:`Environment.set_anchor`), as in the thesis' spring tests (ch 6-2, 6-3) where
  the end point of the spring is moved in 3 cm steps. Attached at P, it exerts no moment.
- scripted wrenches, functions of time only: :class:`StepWrench`, :class:`RampWrench`,
  :class:`ChirpWrench` (small frozen dataclasses with ``wrench(t) -> (3,)`` tuples);
- :class:`HandImpedance`: a human hand as a spring-damper in (theta, x, y) to a target that
  moves along a given path ``path(t) -> (theta, x, y)``.

``Environment.wrench(t, p, pdot)`` sums everything and returns a plain 3-tuple of floats (the
simulator calls it every physics substep, so it works on plain floats, not arrays).
``Environment.potential_energy(p)`` is the springs' stored energy [J] (moving an anchor
changes it without work by the handle: account anchor moves separately in energy budgets).

The compiled plant (:mod:`munin_cli.fast`) evaluates the same wrench from a packed copy of
springs, step/ramp/chirp wrenches and hands made by :meth:`HandImpedance.from_waypoints`; it
packs again whenever anything here changes through these classes (``add_*``,
``set_anchor``, a spring's attributes: :data:`_EPOCH`). Change environments that way, not by
editing their lists in place. Anything else (a hand on other path functions, a scripted
wrench of another class) runs the plant on the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from munin_cli.errors import InputError

Vec3 = tuple[float, float, float]

#: bumped by every change of any environment or spring (added parts, moved anchors, a spring's
#: attributes): the compiled plant (munin_cli.fast) packs its environment again when it moved
_EPOCH = [0]


def _vec3(v, what: str) -> Vec3:
    try:
        a, b, c = (float(x) for x in v)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected 3 numbers (theta, x, y), got {v!r}") from None
    if not all(math.isfinite(x) for x in (a, b, c)):
        raise InputError(f"{what}: expected finite numbers, got {v!r}")
    return (a, b, c)


def _finite(v, what: str, *, nonneg: bool = False, positive: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a number, got {v!r}") from None
    if not math.isfinite(x) or (nonneg and x < 0) or (positive and x <= 0):
        need = "a number > 0" if positive else ("a number >= 0" if nonneg else "a finite number")
        raise InputError(f"{what}: expected {need}, got {v!r}")
    return x


class Spring:
    """Linear spring from the handle centre to a movable anchor (x, y) [m]."""

    __slots__ = ("stiffness_N_m", "rest_length_m", "ax", "ay")

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)
        _EPOCH[0] += 1

    def __init__(self, stiffness_N_m: float, anchor_m: Sequence[float], rest_length_m: float = 0.0):
        self.stiffness_N_m = _finite(stiffness_N_m, "spring stiffness_N_m", nonneg=True)
        self.rest_length_m = _finite(rest_length_m, "spring rest_length_m", nonneg=True)
        self.ax, self.ay = self._xy(anchor_m)

    @staticmethod
    def _xy(anchor) -> tuple[float, float]:
        try:
            ax, ay = (float(v) for v in anchor)
        except (TypeError, ValueError):
            raise InputError(f"spring anchor: expected (x, y) in m, got {anchor!r}") from None
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise InputError(f"spring anchor: expected finite (x, y), got {anchor!r}")
        return ax, ay

    @property
    def anchor_m(self) -> tuple[float, float]:
        return (self.ax, self.ay)

    def force(self, x: float, y: float) -> tuple[float, float]:
        """Force on the handle centre at (x, y) [N]."""
        dx, dy = x - self.ax, y - self.ay
        k, L0 = self.stiffness_N_m, self.rest_length_m
        if L0 == 0.0:
            return (-k * dx, -k * dy)
        d = math.sqrt(dx * dx + dy * dy)
        if d == 0.0:
            return (0.0, 0.0)
        f = -k * (d - L0) / d
        return (f * dx, f * dy)

    def energy(self, x: float, y: float) -> float:
        dx, dy = x - self.ax, y - self.ay
        e = math.sqrt(dx * dx + dy * dy) - self.rest_length_m
        return 0.5 * self.stiffness_N_m * e * e


@dataclass(frozen=True)
class StepWrench:
    """``wrench`` [N m, N, N] from ``t_on_s`` until ``t_off_s`` (exclusive), zero elsewhere."""

    wrench_on: Vec3
    t_on_s: float = 0.0
    t_off_s: float = math.inf

    def __post_init__(self):
        object.__setattr__(self, "wrench_on", _vec3(self.wrench_on, "step wrench"))
        if not self.t_off_s > self.t_on_s:
            raise InputError(f"step wrench: expected t_off_s > t_on_s, got {self.t_on_s}, {self.t_off_s}")

    def wrench(self, t: float) -> Vec3:
        return self.wrench_on if self.t_on_s <= t < self.t_off_s else (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RampWrench:
    """Zero until ``t_start_s``, linear to ``wrench_end`` at ``t_end_s``, then held."""

    wrench_end: Vec3
    t_start_s: float
    t_end_s: float

    def __post_init__(self):
        object.__setattr__(self, "wrench_end", _vec3(self.wrench_end, "ramp wrench"))
        if not self.t_end_s > self.t_start_s:
            raise InputError(f"ramp wrench: expected t_end_s > t_start_s, got {self.t_start_s}, {self.t_end_s}")

    def wrench(self, t: float) -> Vec3:
        if t <= self.t_start_s:
            return (0.0, 0.0, 0.0)
        s = 1.0 if t >= self.t_end_s else (t - self.t_start_s) / (self.t_end_s - self.t_start_s)
        w = self.wrench_end
        return (s * w[0], s * w[1], s * w[2])


@dataclass(frozen=True)
class ChirpWrench:
    """``amplitude * sin(2 pi (f0 tau + (f1 - f0) tau^2 / (2 T)))`` for ``tau = t - t_start_s``
    in [0, T = duration_s], zero outside (a linear chirp from f0 to f1 [Hz])."""

    amplitude: Vec3
    f0_Hz: float
    f1_Hz: float
    duration_s: float
    t_start_s: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "amplitude", _vec3(self.amplitude, "chirp amplitude"))
        _finite(self.f0_Hz, "chirp f0_Hz", nonneg=True)
        _finite(self.f1_Hz, "chirp f1_Hz", nonneg=True)
        _finite(self.duration_s, "chirp duration_s", positive=True)

    def wrench(self, t: float) -> Vec3:
        tau = t - self.t_start_s
        if tau < 0.0 or tau > self.duration_s:
            return (0.0, 0.0, 0.0)
        s = math.sin(2.0 * math.pi * (self.f0_Hz * tau + 0.5 * (self.f1_Hz - self.f0_Hz) * tau * tau / self.duration_s))
        a = self.amplitude
        return (s * a[0], s * a[1], s * a[2])


def multisine_lines(f0_Hz: float, f1_Hz: float, period_s: float, n_lines: int, must=(1.0, 5.0, 10.0)):
    """``(frequencies [Hz], phases [rad])`` of a multisine: ``n_lines`` lines log-spaced from
    ``f0_Hz`` to ``f1_Hz`` on the grid of the period (multiples of ``1 / period_s``, distinct),
    plus the grid lines of ``must`` inside the band; phases uniform random from a fixed seed
    (a stationary signal: Schroeder phases sweep the frequency like a chirp within each
    period, which a growth detector takes for an oscillation)."""
    df = 1.0 / float(period_s)
    want = np.geomspace(float(f0_Hz), float(f1_Hz), int(n_lines))
    k = sorted(set(int(max(1, round(f / df))) for f in want) | {int(round(f / df)) for f in must if f0_Hz <= f <= f1_Hz})
    n = len(k)
    freqs = tuple(float(i * df) for i in k)
    phases = tuple(float(v) for v in np.random.default_rng(14).uniform(-math.pi, math.pi, n))
    return freqs, phases


@dataclass(frozen=True)
class MultisineWrench:
    """A periodic multisine per axis from ``t_start_s`` to ``t_end_s`` (zero outside):
    ``sum_j a sin(2 pi f_j (t - t_start_s) + phi_j)`` with the lines of :func:`multisine_lines`
    and ``a = rms sqrt(2 / n)`` so that ``rms`` (per axis) is the signal's rms (over whole
    periods)."""

    rms: Vec3
    f0_Hz: float
    f1_Hz: float
    period_s: float
    n_lines: int
    t_start_s: float = 0.0
    t_end_s: float = math.inf
    ramp_s: float = 0.0  # amplitude faded in linearly over this time from t_start_s

    def __post_init__(self):
        object.__setattr__(self, "rms", _vec3(self.rms, "multisine rms"))
        _finite(self.f0_Hz, "multisine f0_Hz", positive=True)
        _finite(self.f1_Hz, "multisine f1_Hz", positive=True)
        _finite(self.period_s, "multisine period_s", positive=True)
        if not (self.f1_Hz > self.f0_Hz and int(self.n_lines) >= 1):
            raise InputError(f"multisine: expected f1_Hz > f0_Hz and n_lines >= 1, got {self.f0_Hz!r}, {self.f1_Hz!r}, {self.n_lines!r}")
        f, ph = multisine_lines(self.f0_Hz, self.f1_Hz, self.period_s, int(self.n_lines))
        object.__setattr__(self, "_w", tuple(2.0 * math.pi * v for v in f))
        object.__setattr__(self, "_ph", ph)
        object.__setattr__(self, "_a", math.sqrt(2.0 / len(f)))

    def wrench(self, t: float) -> Vec3:
        if t < self.t_start_s or t > self.t_end_s:
            return (0.0, 0.0, 0.0)
        tau = t - self.t_start_s
        sn = math.sin
        s = 0.0
        for w, ph in zip(self._w, self._ph):
            s += sn(w * tau + ph)
        s *= self._a
        if tau < self.ramp_s:
            s *= tau / self.ramp_s
        r = self.rms
        return (s * r[0], s * r[1], s * r[2])


@dataclass(frozen=True)
class HandImpedance:
    """A hand as a spring-damper in (theta, x, y) to a moving target:
    ``W = K (target(t) - p) + B (target'(t) - pdot)``, K [N m/rad, N/m, N/m], B [N m s/rad,
    N s/m, N s/m]. ``path(t) -> (theta, x, y)``; ``path_velocity(t)`` if given, else the
    central difference of ``path`` over +-1e-6 s."""

    stiffness: Vec3
    damping: Vec3
    path: Callable[[float], Sequence[float]]
    path_velocity: Callable[[float], Sequence[float]] | None = None

    def __post_init__(self):
        object.__setattr__(self, "stiffness", _vec3(self.stiffness, "hand stiffness"))
        object.__setattr__(self, "damping", _vec3(self.damping, "hand damping"))
        if any(v < 0 for v in self.stiffness + self.damping):
            raise InputError("hand impedance: expected stiffness and damping >= 0")
        if not callable(self.path):
            raise InputError("hand impedance: path must be a function of time")

    @classmethod
    def from_waypoints(cls, stiffness, damping, waypoints) -> "HandImpedance":
        """A hand pulling along waypoints ``(t_s, theta, x, y)`` (increasing times): linear in
        between, held before the first and after the last; the target's velocity is the slope
        of the interval (zero outside)."""
        arr = np.asarray(waypoints, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 4 or len(arr) < 1:
            raise InputError(f"hand path: expected waypoints [t_s, theta, x, y], got shape {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(np.diff(arr[:, 0]) <= 0):
            raise InputError("hand path: expected finite waypoints with increasing times")
        t = arr[:, 0].tolist()
        cols = [arr[:, j].tolist() for j in (1, 2, 3)]

        def path(tt: float):
            return tuple(float(np.interp(tt, t, c)) for c in cols)

        def vel(tt: float):
            if len(t) < 2 or tt < t[0] or tt >= t[-1]:
                return (0.0, 0.0, 0.0)
            i = int(np.searchsorted(t, tt, side="right")) - 1
            dt = t[i + 1] - t[i]
            return tuple((c[i + 1] - c[i]) / dt for c in cols)

        # the waypoints as data for the compiled plant (munin_cli.fast), tied to these two
        # functions: a hand built on other functions runs on the reference
        path._munin_waypoints = (tuple(t), tuple(tuple(c) for c in cols))
        path._munin_velocity = vel
        return cls(stiffness, damping, path, vel)

    def wrench_at(self, t: float, p, pdot) -> Vec3:
        tg = self.path(t)
        if self.path_velocity is not None:
            tv = self.path_velocity(t)
        else:
            e = 1e-6
            a, b = self.path(t + e), self.path(t - e)
            tv = ((a[0] - b[0]) / (2 * e), (a[1] - b[1]) / (2 * e), (a[2] - b[2]) / (2 * e))
        k, d = self.stiffness, self.damping
        return (
            k[0] * (tg[0] - p[0]) + d[0] * (tv[0] - pdot[0]),
            k[1] * (tg[1] - p[1]) + d[1] * (tv[1] - pdot[1]),
            k[2] * (tg[2] - p[2]) + d[2] * (tv[2] - pdot[2]),
        )


class Environment:
    """Springs, scripted wrenches and hands acting on the handle (see module docstring)."""

    def __init__(self, springs: Sequence[Spring] = (), wrenches: Sequence = (), hands: Sequence[HandImpedance] = ()):
        self.springs: list[Spring] = []
        self.wrenches: list = []
        self.hands: list[HandImpedance] = []
        for s in springs:
            self.add_spring(s)
        for w in wrenches:
            self.add_wrench(w)
        for h in hands:
            self.add_hand(h)

    # ------------------------------------------------------------------ building
    def add_spring(self, spring: Spring) -> int:
        """Add a spring; returns its index for :meth:`set_anchor`."""
        if not isinstance(spring, Spring):
            raise InputError(f"environment: expected a Spring, got {spring!r}")
        self.springs.append(spring)
        _EPOCH[0] += 1
        return len(self.springs) - 1

    def add_wrench(self, w) -> None:
        if not callable(getattr(w, "wrench", None)):
            raise InputError(f"environment: expected a scripted wrench with wrench(t), got {w!r}")
        self.wrenches.append(w)
        _EPOCH[0] += 1

    def add_hand(self, hand: HandImpedance) -> None:
        if not isinstance(hand, HandImpedance):
            raise InputError(f"environment: expected a HandImpedance, got {hand!r}")
        self.hands.append(hand)
        _EPOCH[0] += 1

    def set_anchor(self, index: int, anchor_m: Sequence[float]) -> None:
        """Move spring ``index``'s anchor to (x, y) [m] (takes effect at the next substep)."""
        if not 0 <= index < len(self.springs):
            raise InputError(f"set_anchor: spring index {index} out of range 0..{len(self.springs) - 1}")
        s = self.springs[index]
        s.ax, s.ay = Spring._xy(anchor_m)  # (Spring.__setattr__ bumps _EPOCH)

    @property
    def is_empty(self) -> bool:
        return not (self.springs or self.wrenches or self.hands)

    # ------------------------------------------------------------------ evaluation
    def wrench(self, t: float, p, pdot) -> Vec3:
        """Total external wrench on the handle (tau_z, F_x, F_y) at time t, pose p, velocity
        pdot (3-tuples or arrays) as a 3-tuple of floats."""
        tz = fx = fy = 0.0
        x, y = p[1], p[2]
        for s in self.springs:
            a, b = s.force(x, y)
            fx += a
            fy += b
        for w in self.wrenches:
            a, b, c = w.wrench(t)
            tz += a
            fx += b
            fy += c
        for h in self.hands:
            a, b, c = h.wrench_at(t, p, pdot)
            tz += a
            fx += b
            fy += c
        return (tz, fx, fy)

    def spring_wrench(self, p) -> Vec3:
        fx = fy = 0.0
        for s in self.springs:
            a, b = s.force(p[1], p[2])
            fx += a
            fy += b
        return (0.0, fx, fy)

    def potential_energy(self, p) -> float:
        """Energy stored in the springs at pose p [J]."""
        return sum(s.energy(p[1], p[2]) for s in self.springs)
