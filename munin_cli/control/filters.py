"""Discrete filters for the force estimator (thesis ch 5-1, eq 5-3).

The force-estimate filter B is a second-order low-pass ``w^2 / (s^2 + 2 zeta w s + w^2)``
(thesis: 10 Hz, zeta 0.8) discretized at the sample time with a zero-order hold
(``scipy.signal.cont2discrete``). Coefficients are kept in descending powers of z, with ``b``
padded to the length of ``a``: ``B(z) = (b0 z^2 + b1 z + b2) / (z^2 + a1 z + a2)`` (the ZOH
gives ``b0 = 0``, a one-sample delay). For eq 5-3 that is
``b = [0, 0.001909, 0.001847]``, ``a = [1, -1.901, 0.9048]``.

:class:`Biquad` runs one such filter per tick (direct form II transposed, explicit state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from munin_cli.errors import InputError


@dataclass(frozen=True)
class FilterDesign:
    """A discrete second-order filter: continuous prototype and ZOH coefficients."""

    natural_frequency_hz: float
    damping_ratio: float
    sample_time_s: float
    b: tuple[float, float, float]  # descending powers of z, b[0] = 0 for the ZOH
    a: tuple[float, float, float]  # a[0] = 1

    def frequency_response(self, w_rad_s) -> np.ndarray:
        """Complex response B(e^{j w Ts}) at angular frequencies ``w_rad_s``."""
        z = np.exp(1j * np.asarray(w_rad_s, dtype=float) * self.sample_time_s)
        return np.polyval(self.b, z) / np.polyval(self.a, z)

    @property
    def dc_gain(self) -> float:
        return float(sum(self.b) / sum(self.a))


#: the slowest observer or filter a design may ask for (a 16 s time constant; below it the pole
#: placement and the discretization lose every digit, down to NaN gains at 1e-311 Hz)
MIN_FREQUENCY_HZ = 0.01


def design_filter(natural_frequency_hz: float, damping_ratio: float, sample_time_s: float) -> FilterDesign:
    """Second-order low-pass of unit DC gain, discretized with a zero-order hold (eq 5-3)."""
    if not (math.isfinite(natural_frequency_hz) and natural_frequency_hz >= MIN_FREQUENCY_HZ):
        raise InputError(f"filter natural frequency: expected a frequency >= {MIN_FREQUENCY_HZ:g} Hz instead of {natural_frequency_hz!r}")
    if not (math.isfinite(damping_ratio) and damping_ratio > 0):
        raise InputError(f"filter damping ratio: expected a damping ratio > 0 instead of {damping_ratio!r}")
    if not (math.isfinite(sample_time_s) and sample_time_s > 0):
        raise InputError(f"sample time: expected a time > 0 s instead of {sample_time_s!r}")
    nyquist = 0.5 / sample_time_s
    if natural_frequency_hz >= nyquist:
        raise InputError(
            f"filter natural frequency: expected below the Nyquist frequency {nyquist:g} Hz instead of {natural_frequency_hz!r}"
        )
    w = 2.0 * math.pi * natural_frequency_hz
    from scipy import signal  # here, not at import: loading an observer file needs no scipy.signal (~0.5 s)

    num, den, _ = signal.cont2discrete(([w * w], [1.0, 2.0 * damping_ratio * w, w * w]), sample_time_s, method="zoh")
    num = np.atleast_1d(np.squeeze(num))
    den = np.atleast_1d(np.squeeze(den))
    num = np.concatenate([np.zeros(3 - num.size), num])
    num = num / den[0]
    den = den / den[0]
    b = (0.0 if abs(num[0]) < 1e-14 else float(num[0]), float(num[1]), float(num[2]))
    return FilterDesign(
        natural_frequency_hz=float(natural_frequency_hz),
        damping_ratio=float(damping_ratio),
        sample_time_s=float(sample_time_s),
        b=b,
        a=(1.0, float(den[1]), float(den[2])),
    )


class Biquad:
    """One second-order discrete filter, direct form II transposed, per-tick ``step(u) -> y``.

    The state is two floats; ``reset(u)`` sets it to the steady state for a constant input."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "s1", "s2")

    def __init__(self, b, a):
        if len(b) != 3 or len(a) != 3 or a[0] != 1.0:
            raise ValueError(f"expected b and a of length 3 with a[0] = 1 instead of b={b!r}, a={a!r}")
        self.b0, self.b1, self.b2 = float(b[0]), float(b[1]), float(b[2])
        self.a1, self.a2 = float(a[1]), float(a[2])
        self.s1 = 0.0
        self.s2 = 0.0

    def reset(self, u: float = 0.0) -> None:
        """Steady state for a constant input ``u`` (output = DC gain * u)."""
        g = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y = g * u
        self.s2 = self.b2 * u - self.a2 * y
        self.s1 = y - self.b0 * u

    def step(self, u: float) -> float:
        y = self.b0 * u + self.s1
        self.s1 = self.b1 * u - self.a1 * y + self.s2
        self.s2 = self.b2 * u - self.a2 * y
        return y
