"""Designs: a force estimator with an admittance law (issue 14), made and checked here.

A design is an :class:`~munin_cli.control.observer.ObserverDesign`: the thesis' observer
gains and filter B (kept, also for the other estimators: ``natural_frequency_hz`` and
``damping_ratio`` are the estimator's own dynamics) plus

- ``estimator``: ``thesis`` (eq 5-2), ``momentum`` (generalized-momentum observer) or
  ``kalman`` (wrench as a random-walk state); see :mod:`munin_cli.control.estimators`;
- ``law``: ``thesis`` (eq 5-4) or ``virtual`` (virtual-model admittance, below);
- ``params`` (the estimator's): ``momentum_K1``, ``momentum_K2`` [1/s] (for the record);
  ``kalman_q_w`` (random-walk intensity per axis [N m/sqrt(s), N/sqrt(s)]), ``kalman_r_std``
  (pose quantization std per axis), ``kalman_f_std`` (wrench noise std per axis from the
  current noise), ``kalman_current_noise_A``, ``kalman_m`` (model masses at the design pose),
  ``kalman_k_p``, ``kalman_k_v``, ``kalman_k_w`` (the steady-state gain);
- ``law_params`` (the virtual law's): ``inner_hz``, ``inner_zeta`` (inner loop per axis),
  ``lead_s`` (per axis: the lead added to the estimate fed to the virtual model), optional
  ``lead_hz`` (per axis: cutoff of the first-order low-pass on the lead's derivative; absent
  or 0: none).

Virtual-model law
-----------------
``Md pddot_v = W_lead + KDd (pdot_ref - pdot_v) + KPd (p_ref - p_v)`` with ``W_lead =
W_ext_hat + lead_s d/dt W_ext_hat`` (backward difference through a first-order low-pass at
``lead_hz``), integrated exactly over each sample;
the handle tracks ``p_v`` with ``W_c = M(p) (pddot_v + Kv (pdot_v - pdot_hat) + Kp (p_v -
p)) + C - W_ext_hat`` (``Kp = w_i^2``, ``Kv = 2 zeta_i w_i``). The estimate is fed forward
and cancelled, so the handle's tracking error is driven by ``(1 - G) W_ext`` only, and the
handle feels ``X / W = G / (Md s^2) + (1 - G) / (m (s^2 + Kv s + Kp))``: the estimate's error
is no longer multiplied by ``Md / m`` as with eq 5-4, where ``X / W = G / (Md s^2) + (1 - G) /
(m s^2)``. A lag of the estimate (``G ~ 1 - s tau``) is a delayed spring that injects
energy (decay ``-k tau / (2 Md)``); ``lead_s`` gives it back. ``lead_s = "auto"``: the
estimate's phase lag at 1 Hz over 2 pi 1 Hz (its low-frequency delay) plus
:data:`LEAD_MARGIN_S` (1.25 samples: half a sample of zero-order hold on the command, half a
sample of the backward differences inside the estimate, and a quarter sample for the low-pass
on the lead's derivative, whose lag takes some of the lead back at the rendered frequency:
with one sample the stiffest light case, 400 N/m at 0.2 kg, grows at 0.02 1/s),
chosen so that the predicted mass test stays damped (decay > 0) for 50-400 N/m and Md 0.2-20
kg with every estimator (tests/test_designs.py).
The low-pass on the derivative (:data:`DEFAULT_LEAD_HZ`) leaves the lead's low-frequency value
(the energy it gives back at the rendered frequencies, a few Hz) unchanged to first order but
keeps it from turning the estimate's sample-to-sample noise and the jump after a step of the
operator's force into a current buzz: unfiltered, ``lead_s / Ts`` (4-17 for the designs here)
multiplies each tick's change of the estimate.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from munin_cli.control.observer import ESTIMATORS, LAWS, ObserverDesign, design_observer
from munin_cli.errors import InputError

DEFAULT_INNER_HZ = (10.0, 20.0, 20.0)  # within the device's kp_over_md_max (thesis eqs 6-3, 6-4)
DEFAULT_INNER_ZETA = (0.7, 0.7, 0.7)
LEAD_MARGIN_S = 1.25e-3
DEFAULT_LEAD_HZ = (100.0, 100.0, 100.0)
DEFAULT_KALMAN_Q_W = (0.0125, 5.0, 5.0)  # N m/sqrt(s), N/sqrt(s), N/sqrt(s) (theta: x times 0.0025 m)
#: the design ``place-observer`` (and so a campaign) makes unless told otherwise. Still the
#: thesis' (docs/control.md, "Designs beyond the thesis": the kalman + virtual design renders the
#: asked mass within 0.4 % on ``realistic`` where the thesis design renders 6-7 % low, but its
#: measured frequency at 0.2 kg is 1.0-1.2 % below its own prediction and its current noise is
#: within 2x of the buzz detector's limit; the switch waits for those)
DEFAULT_ESTIMATOR = "thesis"
DEFAULT_LAW = "thesis"
DEFAULT_CURRENT_NOISE_A = 0.003  # A per motor per period (as the simulator's realistic profile; assumed)

_EST_KEYS = {
    "thesis": (),
    "momentum": ("momentum_K1", "momentum_K2"),
    "kalman": ("kalman_q_w", "kalman_r_std", "kalman_f_std", "kalman_m", "kalman_k_p", "kalman_k_v", "kalman_k_w"),
}
_LAW_KEYS = {"thesis": (), "virtual": ("inner_hz", "inner_zeta", "lead_s")}


def check_params(estimator: str, law: str, params: Mapping, law_params: Mapping, where: str = "design",
                 sample_time_s: float | None = None) -> None:
    """Every key the estimator and the law need is there (a 3-list where per axis), the law's
    within :func:`law_ranges`."""
    if estimator not in ESTIMATORS:
        raise InputError(f"{where}: estimator: expected one of {', '.join(ESTIMATORS)} instead of {estimator!r}")
    if law not in LAWS:
        raise InputError(f"{where}: law: expected one of {', '.join(LAWS)} instead of {law!r}")
    for table, keys, got in (("estimator_params", _EST_KEYS[estimator], params), ("law_params", _LAW_KEYS[law], law_params)):
        for k in keys:
            v = got.get(k)
            if not (isinstance(v, tuple) and len(v) == 3 and all(math.isfinite(e) for e in v)):
                raise InputError(f"{where}: [{table}] key '{k}': expected a list of 3 finite numbers, got {v!r}")
    if law == "virtual":
        fh = law_params.get("lead_hz", (0.0, 0.0, 0.0))
        if not (isinstance(fh, tuple) and len(fh) == 3):
            raise InputError(f"{where}: [law_params] key 'lead_hz': expected a list of 3 numbers (0: no filter), got {fh!r}")
        check_law_ranges(law_params, sample_time_s, lambda key: f"{where}: [law_params] key '{key}'")


def check_law_ranges(law_params: Mapping, sample_time_s: float | None, name) -> None:
    """:class:`InputError` for the first value outside :func:`law_ranges`, named ``name(key)``."""
    for key, rng in law_ranges(sample_time_s).items():
        for v in law_params.get(key, (0.0, 0.0, 0.0)):
            if not rng.ok(v):
                raise InputError(f"{name(key)}: expected {rng.text()}, got {v!r}")


def law_ranges(sample_time_s: float | None = None) -> dict:
    """The virtual law's parameters' ranges (``lead_hz = 0``: no filter; frequencies below the
    Nyquist frequency of ``sample_time_s`` when given); the damping ratio is the protocols'
    (docs/limits.md)."""
    from munin_cli.control.filters import MIN_FREQUENCY_HZ
    from munin_cli.limits import PROTOCOL, Range

    nyq = math.inf if sample_time_s is None else 0.5 / float(sample_time_s)
    return {"inner_hz": Range(MIN_FREQUENCY_HZ, nyq, "Hz"), "inner_zeta": PROTOCOL["filter_zeta"],
            "lead_s": Range(0.0, 1.0, "s"), "lead_hz": Range(0.0, nyq, "Hz")}


def _vec3(v, what: str) -> tuple[float, float, float]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = (float(v),) * 3
    v = tuple(float(e) for e in v)
    if len(v) != 3 or not all(math.isfinite(e) for e in v):
        raise InputError(f"{what}: expected a number or 3 numbers (theta, x, y) instead of {v!r}")
    return v  # type: ignore[return-value]


def make_design(
    params,
    *,
    estimator: str = "thesis",
    law: str = "thesis",
    theta_hz: float = 10.0,
    xy_hz: float = 20.0,
    zeta: float = 0.5,
    filter_hz: float = 10.0,
    filter_zeta: float = 0.8,
    filter_mode: str = "derivative",
    kalman_q_w=DEFAULT_KALMAN_Q_W,
    current_noise_A: float = DEFAULT_CURRENT_NOISE_A,
    inner_hz=DEFAULT_INNER_HZ,
    inner_zeta=DEFAULT_INNER_ZETA,
    lead_s="auto",
    lead_hz=DEFAULT_LEAD_HZ,
    name: str = "",
) -> ObserverDesign:
    """A design for the device ``params`` (module docstring). ``estimator="thesis",
    law="thesis"`` is exactly :func:`design_observer`."""
    import dataclasses

    from munin_cli.control.predict import axis_masses
    from munin_cli.model.dynamics import MuninModel

    if estimator not in ESTIMATORS:
        raise InputError(f"estimator: expected one of {', '.join(ESTIMATORS)} instead of {estimator!r}")
    if law not in LAWS:
        raise InputError(f"law: expected one of {', '.join(LAWS)} instead of {law!r}")
    Ts = float(params.sample_time)
    base = design_observer(Ts, theta_hz=theta_hz, xy_hz=xy_hz, zeta=zeta, filter_hz=filter_hz, filter_zeta=filter_zeta,
                           filter_mode=filter_mode, name=name)
    prm: dict = {}
    masses = axis_masses(MuninModel(params), (0.0, 0.0, 0.0))
    if estimator == "momentum":
        from munin_cli.control.estimators import momentum_gains

        k1, k2 = momentum_gains(base.natural_frequency_hz, base.damping_ratio)
        prm = {"momentum_K1": k1, "momentum_K2": k2}
    elif estimator == "kalman":
        from munin_cli.control.estimators import force_noise_std, kalman_gain, measurement_std

        qw = _vec3(kalman_q_w, "kalman_q_w")
        if not all(q > 0 for q in qw):  # (named by the field: the CLI names its option)
            raise InputError(f"kalman_q_w: expected random-walk intensities > 0 (N m/sqrt(s), N/sqrt(s), N/sqrt(s)) instead of {list(qw)}")
        i_max = float(params.actuation.current_limit)
        if not (math.isfinite(current_noise_A) and 0 <= current_noise_A <= i_max):
            raise InputError(f"current_noise_A: expected a current in [0, {i_max:g}] A (the device's current limit) instead of {current_noise_A!r}")
        r_std = measurement_std(params)
        f_std = force_noise_std(params, current_noise_A)
        try:
            gains = [kalman_gain(masses[i], Ts, r_std[i], f_std[i], qw[i]) for i in range(3)]
        except (np.linalg.LinAlgError, ValueError) as exc:  # scipy's DARE: no stabilizing solution for these noises
            raise InputError(f"kalman: no steady-state gain for q_w {qw} and current noise {current_noise_A:g} A ({exc}); "
                             "choose a smaller noise or intensity") from None
        prm = {"kalman_q_w": qw, "kalman_r_std": r_std, "kalman_f_std": f_std, "kalman_m": tuple(masses),
               "kalman_k_p": tuple(g[0] for g in gains), "kalman_k_v": tuple(g[1] for g in gains),
               "kalman_k_w": tuple(g[2] for g in gains), "kalman_current_noise_A": float(current_noise_A)}
    design = dataclasses.replace(base, estimator=estimator, law=law, params=prm)
    if law == "virtual":
        lp = {"inner_hz": _vec3(inner_hz, "inner_hz"), "inner_zeta": _vec3(inner_zeta, "inner_zeta"), "lead_s": (0.0, 0.0, 0.0)}
        if lead_s == "auto":
            lead = auto_lead(dataclasses.replace(design, law="thesis"), masses)
        else:
            lead = _vec3(lead_s, "lead_s")
        lp["lead_s"] = lead
        lp["lead_hz"] = _vec3(lead_hz, "lead_hz")
        check_law_ranges(lp, Ts, str)  # (named by the key alone: the CLI names its option)
        design = dataclasses.replace(design, law_params=lp)
        check_params(estimator, law, prm, lp, sample_time_s=Ts)
    return design


def estimate_delay_s(design: ObserverDesign, axis: int, m: float, f_hz: float = 1.0) -> float:
    """The estimate's low-frequency delay ``-arg G(j 2 pi f) / (2 pi f)`` [s] (negative: a lead)."""
    import numpy as np

    from munin_cli.control.predict import estimate_response

    w = 2 * math.pi * f_hz
    g = estimate_response(design, axis, [w], m=m)[0]
    return float(-np.angle(g) / w)


def auto_lead(design: ObserverDesign, masses) -> tuple[float, float, float]:
    """``lead_s = "auto"`` per axis (module docstring), never below 0."""
    return tuple(max(0.0, estimate_delay_s(design, i, masses[i]) + LEAD_MARGIN_S) for i in range(3))  # type: ignore[return-value]
