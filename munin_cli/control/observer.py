"""Velocity observer and external-wrench estimator (thesis ch 2-2-2, ch 5-1).

Gain design
-----------
Per axis, the observer's error dynamics are those of a double integrator
``A = [[0, 1], [0, 0]]``, ``C = [1, 0]`` with output injection ``L = [L_pdot, L_pddot]^T``;
the gains are ``place(A^T, C^T, poles)^T`` (scipy's ``place_poles``, as the thesis did with
MATLAB's ``place``) for the poles of ``s^2 + 2 zeta w s + w^2``. The error characteristic
polynomial is ``s^2 + L_pdot s + L_pddot``, so

- ``L_pdot = 2 zeta w`` [1/s] corrects the velocity (eq 2-51),
- ``L_pddot = w^2`` [1/s^2] corrects the acceleration (eq 2-50).

With the thesis' choice (theta 10 Hz, x and y 20 Hz, zeta 0.5) that is
``L_pdot = (62.83, 125.66, 125.66)`` and ``L_pddot = (3947.8, 15791.4, 15791.4)``. Eq 5-1
prints ``L = [L_pdot; L_pddot]`` with the 3947.4/15796 block on top: the printed block order
is swapped with respect to its own label (a velocity gain of 3947 1/s with an acceleration
gain of 62.8 1/s^2 would place poles at about -0.016 and -3947 rad/s, not at 10 Hz). The
thesis' numbers agree with the exact ones within 0.04% (62.8165 vs 62.8319, 125.7119 vs
125.6637, 3947.4 vs 3947.84, 15796 vs 15791.37).

Sign: with ``e = p - p_hat`` the correction must push the estimate toward the measurement,
``+ L e``. Eqs 2-50 and 2-51 print ``- L e`` with the same ``e = p - p_hat``, which would
make the error dynamics unstable (``s^2 - L_pdot s - L_pddot``); we use ``+ L e``, the sign
that gives the placed poles.

Observer (discrete, eqs 2-50..2-52 with forward integrators ``Ts / (z - 1)``)
-------------------------------------------------------------------------------
Each tick k, with the measured pose ``p_k`` (forward kinematics of the encoder angles):

1. ``e_k = p_k - p_hat_k``; ``pdot_hat_k = v_k + L_pdot e_k`` (eq 2-51, ``v`` the
   integrator of ``pddot_hat``);
2. force estimate (eq 5-2): ``W_ext_hat_k = M(p_k) (L_pddot e_k + B[L_pdot (e_k - e_{k-1}) / Ts])``
   with the discrete derivative ``(z - 1) / Ts`` and filter B on the derivative term
   (the thesis' text, default ``filter_mode="derivative"``), or ``B`` on the whole bracket
   (``filter_mode="whole"``);
3. the controller computes its control wrench ``W_c,k`` from ``pdot_hat_k`` and
   ``W_ext_hat_k``;
4. ``pddot_hat_k = M^-1(p_k) (W_c,k - C(p_k, pdot_hat_k)) + L_pddot e_k`` (eq 2-50, K = 0);
   ``v_{k+1} = v_k + Ts pddot_hat_k``; ``p_hat_{k+1} = p_hat_k + Ts pdot_hat_k`` (eq 2-52).

``W_c`` is the control wrench without the friction compensation: the friction compensation
and the joint friction are kept out of the observer (ch 5-1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from munin_cli.control.filters import MIN_FREQUENCY_HZ, Biquad, FilterDesign, design_filter
from munin_cli.errors import InputError

AXES = ("theta", "x", "y")
FILTER_MODES = ("derivative", "whole", "none")
ESTIMATORS = ("thesis", "momentum", "kalman")
LAWS = ("thesis", "virtual")

# thesis defaults (ch 5-1)
DEFAULT_THETA_HZ = 10.0
DEFAULT_XY_HZ = 20.0
DEFAULT_ZETA = 0.5
DEFAULT_FILTER_HZ = 10.0
DEFAULT_FILTER_ZETA = 0.8


def place_axis(natural_frequency_hz: float, damping_ratio: float) -> tuple[float, float]:
    """``(L_pdot, L_pddot)`` of one axis: poles of ``s^2 + 2 zeta w s + w^2`` placed on the
    double integrator with ``place(A^T, C^T, poles)``.

    scipy's ``place_poles`` refuses a repeated pole on a single-input system (zeta = 1);
    there the unique solution (Ackermann's formula, ``[2 zeta w, w^2]``) is used."""
    if not (math.isfinite(natural_frequency_hz) and natural_frequency_hz >= MIN_FREQUENCY_HZ):
        raise InputError(f"observer natural frequency: expected a frequency >= {MIN_FREQUENCY_HZ:g} Hz instead of {natural_frequency_hz!r}")
    if not (math.isfinite(damping_ratio) and damping_ratio > 0):
        raise InputError(f"observer damping ratio: expected a damping ratio > 0 instead of {damping_ratio!r}")
    w = 2.0 * math.pi * natural_frequency_hz
    z = damping_ratio
    if abs(z - 1.0) < 1e-9:
        return 2.0 * z * w, w * w
    if z < 1.0:
        wd = w * math.sqrt(1.0 - z * z)
        poles = np.array([complex(-z * w, wd), complex(-z * w, -wd)])
    else:
        r = w * math.sqrt(z * z - 1.0)
        poles = np.array([-z * w + r, -z * w - r])
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    from scipy import signal  # here, not at import: running a stored design needs no scipy.signal (~0.5 s)

    K = signal.place_poles(A.T, C.T, poles).gain_matrix  # (1, 2)
    L = K.T[:, 0]
    return float(L[0]), float(L[1])


@dataclass(frozen=True)
class ObserverDesign:
    """Observer gains per axis (theta, x, y) and the force-estimate filter."""

    natural_frequency_hz: tuple[float, float, float]
    damping_ratio: tuple[float, float, float]
    L_pdot: tuple[float, float, float]  # 1/s, velocity correction
    L_pddot: tuple[float, float, float]  # 1/s^2, acceleration correction
    filter: FilterDesign
    filter_mode: str = "derivative"
    name: str = ""
    # issue 14: which force estimator and which admittance law (the thesis' by default), and
    # their parameters (munin_cli/control/designs.py documents each key)
    estimator: str = "thesis"
    law: str = "thesis"
    params: dict = field(default_factory=dict)
    law_params: dict = field(default_factory=dict)

    @property
    def is_thesis(self) -> bool:
        """The thesis' structure (observer of eq 5-2 with the law of eq 5-4)."""
        return self.estimator == "thesis" and self.law == "thesis"

    @property
    def sample_time_s(self) -> float:
        return self.filter.sample_time_s

    def gain_matrix(self) -> np.ndarray:
        """The 6x3 ``L = [L_pdot; L_pddot]`` (velocity block on top, as eq 5-1 is labelled)."""
        return np.vstack([np.diag(self.L_pdot), np.diag(self.L_pddot)])

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "natural_frequency_hz": list(self.natural_frequency_hz),
            "damping_ratio": list(self.damping_ratio),
            "L_pdot": list(self.L_pdot),
            "L_pddot": list(self.L_pddot),
            "filter_hz": self.filter.natural_frequency_hz,
            "filter_zeta": self.filter.damping_ratio,
            "filter_b": list(self.filter.b),
            "filter_a": list(self.filter.a),
            "filter_mode": self.filter_mode,
            "sample_time_s": self.sample_time_s,
            "estimator": self.estimator,
            "law": self.law,
            "estimator_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.params.items()},
            "law_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.law_params.items()},
        }

    @classmethod
    def from_dict(cls, g) -> "ObserverDesign":
        """The design of :meth:`to_dict` (e.g. a run.toml's ``[observer_gains]``)."""
        tup = lambda d: {k: (tuple(float(e) for e in v) if isinstance(v, list) else v) for k, v in dict(d or {}).items()}  # noqa: E731
        return cls(
            natural_frequency_hz=tuple(g["natural_frequency_hz"]),
            damping_ratio=tuple(g["damping_ratio"]),
            L_pdot=tuple(g["L_pdot"]),
            L_pddot=tuple(g["L_pddot"]),
            filter=FilterDesign(natural_frequency_hz=g["filter_hz"], damping_ratio=g["filter_zeta"], sample_time_s=g["sample_time_s"],
                                b=tuple(g["filter_b"]), a=tuple(g["filter_a"])),
            filter_mode=g.get("filter_mode", "derivative"),
            name=str(g.get("name", "")),
            estimator=str(g.get("estimator", "thesis")),
            law=str(g.get("law", "thesis")),
            params=tup(g.get("estimator_params")),
            law_params=tup(g.get("law_params")),
        )


def design_observer(
    sample_time_s: float,
    *,
    theta_hz: float = DEFAULT_THETA_HZ,
    xy_hz: float = DEFAULT_XY_HZ,
    zeta: float = DEFAULT_ZETA,
    filter_hz: float = DEFAULT_FILTER_HZ,
    filter_zeta: float = DEFAULT_FILTER_ZETA,
    filter_mode: str = "derivative",
    name: str = "",
) -> ObserverDesign:
    """Gains by pole placement (ch 5-1) and filter B by ZOH (eq 5-3)."""
    if filter_mode not in FILTER_MODES:
        raise InputError(f"filter mode: expected one of {', '.join(FILTER_MODES)} instead of {filter_mode!r}")
    freqs = (float(theta_hz), float(xy_hz), float(xy_hz))
    zetas = (float(zeta),) * 3
    gains = [place_axis(f, z) for f, z in zip(freqs, zetas)]
    # the discrete observer must stay stable at this sample time
    for axis, (l1, l2) in zip(AXES, gains):
        rho = max(abs(np.linalg.eigvals(_discrete_error_matrix(l1, l2, sample_time_s))))
        if rho >= 1.0:
            raise InputError(
                f"observer {axis}: poles too fast for the sample time {sample_time_s:g} s "
                f"(discrete error dynamics spectral radius {rho:.3f} >= 1); lower the frequency"
            )
    return ObserverDesign(
        natural_frequency_hz=freqs,  # type: ignore[arg-type]
        damping_ratio=zetas,  # type: ignore[arg-type]
        L_pdot=tuple(g[0] for g in gains),  # type: ignore[arg-type]
        L_pddot=tuple(g[1] for g in gains),  # type: ignore[arg-type]
        filter=pass_through(sample_time_s) if filter_mode == "none" else design_filter(filter_hz, filter_zeta, sample_time_s),
        filter_mode=filter_mode,
        name=name,
    )


def pass_through(sample_time_s: float) -> FilterDesign:
    """The identity "filter" of ``filter_mode = "none"`` (``B(z) = 1``): the estimate
    ``M (L_pddot e + L_pdot (e - e_prev) / Ts)`` unfiltered."""
    return FilterDesign(natural_frequency_hz=0.0, damping_ratio=0.0, sample_time_s=float(sample_time_s), b=(1.0, 0.0, 0.0),
                        a=(1.0, 0.0, 0.0))


def _discrete_error_matrix(l1: float, l2: float, Ts: float) -> np.ndarray:
    """Error dynamics of the discrete observer on a double integrator (no force), state
    (e, w = pdot - v): e_{k+1} = e_k + Ts (w_k - l1 e_k) (+ plant terms), w_{k+1} = w_k - Ts l2 e_k."""
    return np.array([[1.0 - Ts * l1, Ts], [-Ts * l2, 1.0]])


@dataclass
class ObserverState:
    """The observer's explicit state (plain floats, per axis theta, x, y)."""

    p_hat: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    v: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # integrator of pddot_hat
    e_prev: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # outputs of the last estimate (for logging)
    e: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pdot_hat: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    w_ext_hat: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pddot_hat: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # bracket of eq 5-2 [1/s^2]


class Observer:
    """Discrete observer and force estimator of one device (see module docstring).

    Per tick: ``estimate(p)``, ``wrench(M)``, then ``update(W_c, Minv, C)``. ``M`` is the model's mass
    matrix at the measured pose (a (3, 3) nested sequence or array), ``Minv`` its inverse,
    ``C`` the Coriolis wrench at (p, pdot_hat) (zeros if the caller leaves it out)."""

    def __init__(self, design: ObserverDesign, sample_time_s: float | None = None):
        self.design = design
        self.Ts = float(sample_time_s if sample_time_s is not None else design.sample_time_s)
        if abs(self.Ts - design.sample_time_s) > 1e-12:
            raise InputError(
                f"observer: designed for a sample time of {design.sample_time_s:g} s instead of {self.Ts:g} s; "
                "run place-observer for this device"
            )
        self.l1 = tuple(float(v) for v in design.L_pdot)
        self.l2 = tuple(float(v) for v in design.L_pddot)
        self.whole = design.filter_mode == "whole"
        self.filters = [Biquad(design.filter.b, design.filter.a) for _ in range(3)]
        self.state = ObserverState()

    # linearization support (munin_cli/control/predict.py; not on the tick path)
    def axis_state(self, i: int) -> list:
        s, f = self.state, self.filters[i]
        return [s.p_hat[i], s.v[i], s.e_prev[i], f.s1, f.s2]

    def set_axis_state(self, i: int, values) -> None:
        s, f = self.state, self.filters[i]
        s.p_hat[i], s.v[i], s.e_prev[i], f.s1, f.s2 = (float(v) for v in values)

    def reset(self, p) -> None:
        """Start at rest at pose ``p``: p_hat = p, velocity and error zero, filters cleared."""
        s = self.state
        for i in range(3):
            s.p_hat[i] = float(p[i])
            s.v[i] = 0.0
            s.e_prev[i] = 0.0
            s.e[i] = 0.0
            s.pdot_hat[i] = 0.0
            s.w_ext_hat[i] = 0.0
            s.pddot_hat[i] = 0.0
            s.acc[i] = 0.0
            self.filters[i].reset(0.0)

    def estimate(self, p) -> list:
        """Tick phase 1: error ``e = p - p_hat`` and velocity estimate (eq 2-51); also the
        bracket of eq 5-2 (``L_pddot e + B[L_pdot (z - 1)/Ts e]``, kept for :meth:`wrench`).
        Returns ``pdot_hat`` (a list of 3 floats owned by the state)."""
        s = self.state
        Ts = self.Ts
        l1, l2 = self.l1, self.l2
        e, ep, ph, v, pdh, acc = s.e, s.e_prev, s.p_hat, s.v, s.pdot_hat, s.acc
        for i in range(3):
            ei = float(p[i]) - ph[i]
            e[i] = ei
            pdh[i] = v[i] + l1[i] * ei
            d = l1[i] * (ei - ep[i]) / Ts
            if self.whole:
                acc[i] = self.filters[i].step(l2[i] * ei + d)
            else:
                acc[i] = l2[i] * ei + self.filters[i].step(d)
            ep[i] = ei
        return pdh

    def wrench(self, M) -> list:
        """Tick phase 1b: external wrench estimate ``W_ext_hat = M(p) acc`` (eq 5-2), with
        ``M`` the model's mass matrix at the measured pose (rows indexable)."""
        acc = self.state.acc
        w = self.state.w_ext_hat
        M0, M1, M2 = M[0], M[1], M[2]
        w[0] = M0[0] * acc[0] + M0[1] * acc[1] + M0[2] * acc[2]
        w[1] = M1[0] * acc[0] + M1[1] * acc[1] + M1[2] * acc[2]
        w[2] = M2[0] * acc[0] + M2[1] * acc[1] + M2[2] * acc[2]
        return w

    def update(self, W_c, Minv, C=None) -> None:
        """Tick phase 2: observer acceleration (eq 2-50) from the control wrench without
        friction compensation, then the integrators (eqs 2-51, 2-52)."""
        s = self.state
        Ts = self.Ts
        if C is None:
            r0, r1, r2 = float(W_c[0]), float(W_c[1]), float(W_c[2])
        else:
            r0, r1, r2 = float(W_c[0]) - C[0], float(W_c[1]) - C[1], float(W_c[2]) - C[2]
        a = s.pddot_hat
        e, l2 = s.e, self.l2
        for i in range(3):
            row = Minv[i]
            a[i] = row[0] * r0 + row[1] * r1 + row[2] * r2 + l2[i] * e[i]
        for i in range(3):
            s.v[i] += Ts * a[i]
            s.p_hat[i] += Ts * s.pdot_hat[i]
