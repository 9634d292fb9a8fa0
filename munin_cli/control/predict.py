"""Predicted rendered dynamics: the discrete-time linear closed loop, per axis.

The thesis found the rendered behaviour by trial (table 6-2: spring-mass frequencies 4-14%
below ``sqrt(k / Md)``). Here it is computed from the same pieces the controller runs:

- plant: one axis of the device at a pose, true mass ``m`` (``M(p)_ii``), an external spring
  ``k`` to ground, driven by the control force held over each sample (zero-order hold at
  ``Ts``, exact discretization of ``m xddot = -k x + u``) and an external force ``F`` (also
  held);
- controller: the observer (forward integrators, gains ``L_pdot``, ``L_pddot``), the force
  estimate (discrete derivative and filter B on the derivative term or on the whole estimate)
  with the model mass ``m_hat``, and the control law of eq 5-4 with ``Md``, ``KDd``, ``KPd``
  — with the one-sample structure of :class:`~munin_cli.control.admittance.AdmittanceController`
  (sample, compute, hold; observer integrators updated after the control wrench).

The per-axis model leaves out the off-diagonal mass terms (at the workspace centre
``M_theta_x`` is 7e-5 kg m against ``M_xx`` = 0.2 kg) and the Coriolis term (zero at rest).

:func:`closed_loop` builds the state-space matrices by applying one linear tick to the unit
vectors, so the structure cannot drift from what is described above; :func:`spring_mode`
reports the dominant closed-loop pole with a spring; :func:`rendered_dynamics` the rendered
mass, damping and stiffness versus frequency from the admittance ``X(z) / F(z)`` (no spring).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from munin_cli.control.observer import AXES, ObserverDesign

# state layout: plant (x, xd), observer (p_hat, v), e_prev, filter (s1, s2)
_N = 7


@dataclass(frozen=True)
class AxisLoop:
    """One axis' closed loop: ``s_{k+1} = A s_k + B F_k``, ``x_k = C s_k``,
    ``W_ext_hat_k = C_w s_k``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    sample_time_s: float
    C_w: np.ndarray | None = None

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def _response(self, C, w_rad_s) -> np.ndarray:
        out = np.empty(len(w_rad_s), dtype=complex)
        eye = np.eye(self.A.shape[0])
        for j, w in enumerate(w_rad_s):
            z = np.exp(1j * w * self.sample_time_s)
            out[j] = (C @ np.linalg.solve(z * eye - self.A, self.B))[0, 0]
        return out

    def admittance(self, w_rad_s) -> np.ndarray:
        """X/F (m/N or rad/(N m)) at angular frequencies ``w_rad_s``."""
        return self._response(self.C, w_rad_s)

    def force_estimate_response(self, w_rad_s) -> np.ndarray:
        """W_ext_hat / F (dimensionless) at angular frequencies ``w_rad_s``."""
        return self._response(self.C_w, w_rad_s)


def _plant(m: float, k: float, Ts: float):
    """ZOH discretization of ``m xdd = -k x + u``: (Ad 2x2, Bd 2)."""
    Ac = np.array([[0.0, 1.0], [-k / m, 0.0]])
    Bc = np.array([[0.0], [1.0 / m]])
    big = np.zeros((3, 3))
    big[:2, :2] = Ac
    big[:2, 2:] = Bc
    E = expm(big * Ts)
    return E[:2, :2], E[:2, 2]


def closed_loop(
    design: ObserverDesign,
    axis: int,
    *,
    m: float,
    md: float,
    kd: float = 0.0,
    kp: float = 0.0,
    k_spring: float = 0.0,
    m_hat: float | None = None,
    filter_mode: str | None = None,
    force_estimate: bool = True,
    mass_compensation: bool = True,
) -> AxisLoop:
    """The discrete closed loop of one axis (0 theta, 1 x, 2 y) with reference 0."""
    Ts = design.sample_time_s
    l1, l2 = design.L_pdot[axis], design.L_pddot[axis]
    b0, b1, b2 = design.filter.b
    _, a1, a2 = design.filter.a
    mh = m if m_hat is None else m_hat
    mode = filter_mode or design.filter_mode
    Ad, Bd = _plant(m, k_spring, Ts)

    def tick(s: np.ndarray, F: float) -> np.ndarray:
        x, xd, ph, v, ep, f1, f2 = s
        e = x - ph
        pdh = v + l1 * e
        d = l1 * (e - ep) / Ts
        u_f = (l2 * e + d) if mode == "whole" else d
        y = b0 * u_f + f1
        n1 = b1 * u_f - a1 * y + f2
        n2 = b2 * u_f - a2 * y
        acc = y if mode == "whole" else l2 * e + y
        w = mh * acc if force_estimate else 0.0
        wd = w + kp * (0.0 - x) + kd * (0.0 - pdh)
        pdd_d = wd / md
        wc = (mh * pdd_d if mass_compensation else wd) - w
        a_obs = wc / mh + l2 * e
        nxt = np.empty(_N)
        nxt[0:2] = Ad @ np.array([x, xd]) + Bd * (wc + F)
        nxt[2] = ph + Ts * pdh
        nxt[3] = v + Ts * a_obs
        nxt[4] = e
        nxt[5] = n1
        nxt[6] = n2
        return nxt, mh * acc

    cols = [tick(col, 0.0) for col in np.eye(_N)]
    A = np.column_stack([c[0] for c in cols])
    C_w = np.array([[c[1] for c in cols]])
    B = tick(np.zeros(_N), 1.0)[0].reshape(-1, 1)
    C = np.zeros((1, _N))
    C[0, 0] = 1.0
    return AxisLoop(A=A, B=B, C=C, sample_time_s=Ts, C_w=C_w)


def force_estimate_loop(design: ObserverDesign, axis: int, *, m: float = 1.0, filter_mode: str | None = None) -> AxisLoop:
    """Model-perfect loop from the true external force to its estimate: the control wrench
    enters plant and observer alike and cancels from the error, so ``Md = m``, no gains."""
    return closed_loop(design, axis, m=m, md=m, filter_mode=filter_mode)


@dataclass(frozen=True)
class Mode:
    """A closed-loop pole pair as the operator feels it."""

    pole_z: complex
    damped_frequency_rad_s: float  # what an FFT or zero crossings of the oscillation show
    natural_frequency_rad_s: float
    damping_ratio: float
    decay_rate_1_s: float  # envelope exp(-decay_rate t)

    def to_dict(self) -> dict:
        return {
            "pole_z": [self.pole_z.real, self.pole_z.imag],
            "damped_frequency_rad_s": self.damped_frequency_rad_s,
            "natural_frequency_rad_s": self.natural_frequency_rad_s,
            "damping_ratio": self.damping_ratio,
            "decay_rate_1_s": self.decay_rate_1_s,
        }


def _mode(z: complex, Ts: float) -> Mode:
    s = np.log(complex(z)) / Ts
    wn = abs(s)
    return Mode(
        pole_z=complex(z),
        damped_frequency_rad_s=abs(s.imag),
        natural_frequency_rad_s=wn,
        damping_ratio=(-s.real / wn) if wn > 0 else 1.0,
        decay_rate_1_s=-s.real,
    )


def dominant_mode(loop: AxisLoop) -> Mode:
    """The slowest-decaying pole (largest |z|; of a complex pair the one with Im > 0)."""
    poles = loop.poles()
    mag = np.abs(poles)
    order = np.argsort(-mag)
    best = poles[order[0]]
    # prefer the upper member of a complex pair
    if best.imag < 0:
        best = best.conjugate()
    return _mode(best, loop.sample_time_s)


def oscillation_mode(loop: AxisLoop) -> Mode | None:
    """The slowest-decaying complex pole pair (None when every pole is real)."""
    poles = [z for z in loop.poles() if z.imag > 1e-12]
    if not poles:
        return None
    best = max(poles, key=abs)
    return _mode(best, loop.sample_time_s)


def spring_mode(design: ObserverDesign, axis: int, *, m: float, md: float, k_spring: float, **kw) -> Mode:
    """Dominant closed-loop mode with an external spring ``k_spring`` (the thesis' mass test),
    for any design (:func:`design_loop`)."""
    return dominant_mode(design_loop(design, axis, m=m, md=md, k_spring=k_spring, **kw))


@dataclass(frozen=True)
class Rendered:
    """Rendered mass, damping and stiffness versus frequency from ``Z = F / X``:
    ``k_r = Re Z(w_min)``, ``m_r(w) = (k_r - Re Z(w)) / w^2``, ``d_r(w) = Im Z(w) / w``."""

    frequency_rad_s: np.ndarray
    impedance: np.ndarray
    mass: np.ndarray
    damping: np.ndarray
    stiffness: float

    def to_dict(self) -> dict:
        return {
            "frequency_rad_s": self.frequency_rad_s.tolist(),
            "mass": self.mass.tolist(),
            "damping": self.damping.tolist(),
            "stiffness": self.stiffness,
        }


def rendered_dynamics(design: ObserverDesign, axis: int, *, m: float, md: float, kd: float = 0.0, kp: float = 0.0,
                      w_rad_s=None, **kw) -> Rendered:
    """What the operator feels through the handle, without the spring (see :class:`Rendered`)."""
    loop = closed_loop(design, axis, m=m, md=md, kd=kd, kp=kp, k_spring=0.0, **kw)
    if w_rad_s is None:
        w_rad_s = np.logspace(-1, math.log10(0.5 * math.pi / design.sample_time_s * 0.2), 60)
    w_rad_s = np.asarray(w_rad_s, dtype=float)
    w_min = 1e-3
    Z0 = 1.0 / loop.admittance([w_min])[0]
    Z = 1.0 / loop.admittance(w_rad_s)
    k_r = float(Z0.real)
    return Rendered(
        frequency_rad_s=w_rad_s,
        impedance=Z,
        mass=(k_r - Z.real) / w_rad_s**2,
        damping=Z.imag / w_rad_s,
        stiffness=k_r,
    )


def axis_masses(model, p) -> tuple[float, float, float]:
    """Diagonal of the model's M(p) (theta, x, y) [kg m^2, kg, kg]."""
    M = model.mass_matrix(p)
    return float(M[0, 0]), float(M[1, 1]), float(M[2, 2])


THESIS_MASS_TEST = {"md_kg": (0.2, 1.0, 6.0), "k_spring_N_m": 118.0}


def mass_test_table(design: ObserverDesign, masses, *, md_values=(0.2, 1.0, 6.0), k_spring: float = 118.0,
                    filter_modes=("derivative", "whole")) -> list[dict]:
    """The thesis' mass test (table 6-2) predicted for x and y, for each filter variant."""
    rows = []
    for mode in filter_modes:
        for axis in (1, 2):
            for md in md_values:
                loop = closed_loop(design, axis, m=masses[axis], md=md, k_spring=k_spring, filter_mode=mode)
                dom = dominant_mode(loop)
                expected = math.sqrt(k_spring / md)
                freq = dom.damped_frequency_rad_s
                rows.append(
                    {
                        "filter_mode": mode,
                        "axis": AXES[axis],
                        "md_kg": md,
                        "m_kg": masses[axis],
                        "k_spring_N_m": k_spring,
                        "expected_rad_s": expected,
                        # the slowest closed-loop mode: the handle's oscillation on the spring
                        # (damped frequency; 0 when that mode is real, i.e. the handle creeps)
                        "frequency_rad_s": freq,
                        "frequency_error_pct": 100.0 * (freq - expected) / expected,
                        "damping_ratio": dom.damping_ratio,
                        "decay_rate_1_s": dom.decay_rate_1_s,
                        "oscillates": freq > 0.0,
                    }
                )
    return rows


# ----------------------------------------------------------------------------- coupled (3 axes)
@dataclass(frozen=True)
class CoupledLoop:
    """The three axes together, with the full mass matrices: ``s_{k+1} = A s_k + B F_k``
    (F the external wrench (3,)), pose ``C s``. State: pose (3), twist (3), then per axis
    the observer's p_hat, v, e_prev and the filter's two states."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    sample_time_s: float

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)


def closed_loop_coupled(
    design: ObserverDesign,
    M,
    *,
    md,
    kd=(0.0, 0.0, 0.0),
    kp=(0.0, 0.0, 0.0),
    K_spring=None,
    M_hat=None,
    filter_mode: str | None = None,
    force_estimate: bool = True,
    mass_compensation: bool = True,
) -> CoupledLoop:
    """Linear closed loop of all three axes about rest at a pose with mass matrix ``M``
    (the true one; ``M_hat`` the model's, default ``M``) and an external stiffness
    ``K_spring`` (3, 3). Coriolis terms vanish at rest; off-diagonal masses are kept."""
    Ts = design.sample_time_s
    M = np.asarray(M, dtype=float)
    Mh = M if M_hat is None else np.asarray(M_hat, dtype=float)
    Mhi = np.linalg.inv(Mh)
    K = np.zeros((3, 3)) if K_spring is None else np.asarray(K_spring, dtype=float)
    l1, l2 = np.array(design.L_pdot), np.array(design.L_pddot)
    b0, b1, b2 = design.filter.b
    _, a1, a2 = design.filter.a
    mode = filter_mode or design.filter_mode
    md, kd, kp = (np.asarray(v, dtype=float) for v in (md, kd, kp))
    Minv = np.linalg.inv(M)
    Ac = np.zeros((6, 6))
    Ac[:3, 3:] = np.eye(3)
    Ac[3:, :3] = -Minv @ K
    Bc = np.zeros((6, 3))
    Bc[3:, :] = Minv
    big = np.zeros((9, 9))
    big[:6, :6] = Ac
    big[:6, 6:] = Bc
    E = expm(big * Ts)
    Ad, Bd = E[:6, :6], E[:6, 6:]
    n = 6 + 15

    def tick(s, F):
        x, xd = s[0:3], s[3:6]
        ob = s[6:].reshape(3, 5)
        ph, v, ep, f1, f2 = ob[:, 0], ob[:, 1], ob[:, 2], ob[:, 3], ob[:, 4]
        e = x - ph
        pdh = v + l1 * e
        d = l1 * (e - ep) / Ts
        u_f = (l2 * e + d) if mode == "whole" else d
        y = b0 * u_f + f1
        n1 = b1 * u_f - a1 * y + f2
        n2 = b2 * u_f - a2 * y
        acc = y if mode == "whole" else l2 * e + y
        w = Mh @ acc if force_estimate else np.zeros(3)
        wd = w - kp * x - kd * pdh
        pdd_d = wd / md
        wc = (Mh @ pdd_d if mass_compensation else wd) - w
        a_obs = Mhi @ wc + l2 * e
        nxt = np.empty(n)
        nxt[0:6] = Ad @ np.concatenate([x, xd]) + Bd @ (wc + F)
        nob = np.column_stack([ph + Ts * pdh, v + Ts * a_obs, e, n1, n2])
        nxt[6:] = nob.reshape(-1)
        return nxt

    A = np.column_stack([tick(col, np.zeros(3)) for col in np.eye(n)])
    B = np.column_stack([tick(np.zeros(n), col) for col in np.eye(3)])
    C = np.zeros((3, n))
    C[:, :3] = np.eye(3)
    return CoupledLoop(A=A, B=B, C=C, sample_time_s=Ts)


def coupled_spring_mode(design: ObserverDesign, M, axis: int, *, md, k_spring: float, kd=(0.0, 0.0, 0.0), kp=(0.0, 0.0, 0.0),
                        K_spring=None, **kw) -> Mode:
    """The handle's mode on the spring in ``axis`` from the coupled loop: the coupled pole
    nearest to the per-axis prediction (the coupling only shifts it)."""
    M = np.asarray(M, dtype=float)
    if K_spring is None:
        K_spring = np.diag([0.0, k_spring, k_spring])
    loop = closed_loop_coupled(design, M, md=md, kd=kd, kp=kp, K_spring=K_spring, **kw)
    ref = dominant_mode(closed_loop(design, axis, m=float(M[axis, axis]), md=float(md[axis]), kd=float(kd[axis]),
                                    kp=float(kp[axis]), k_spring=k_spring,
                                    **{k: v for k, v in kw.items() if k in ("filter_mode", "force_estimate", "mass_compensation")}))
    poles = loop.poles()
    z = poles[np.argmin(np.abs(poles - ref.pole_z))]
    if z.imag < 0:
        z = z.conjugate()
    return _mode(z, design.sample_time_s)


# ----------------------------------------------------------------------------- any design (issue 14)
class LinearAxisModel:
    """A decoupled, constant stand-in for :class:`MuninModel` (diagonal mass ``masses``, no
    Coriolis, tau_i = W_i on the first three joints): with it the controller's tick is linear
    in its state, so :func:`linear_loop` can build the closed loop from the controller code."""

    def __init__(self, masses, Ts: float):
        from types import SimpleNamespace

        self.m = tuple(float(v) for v in masses)
        act = SimpleNamespace(torque_limit=1e30, torque_per_amp=1.0)
        self.device = SimpleNamespace(sample_time=float(Ts), actuation=act, geometry=None)
        self.rows = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))

    def _core(self, th, x, y, pdot):
        m0, m1, m2 = self.m
        return None, self.rows, (m0, 0.0, 0.0, m1, 0.0, m2), None if pdot is None else (0.0, 0.0, 0.0)


_OTHER_MASS = (6.4e-5, 0.2, 0.2)


def linear_loop(design: ObserverDesign, axis: int, *, m: float, md: float, kd: float = 0.0, kp: float = 0.0,
                k_spring: float = 0.0, m_hat: float | None = None, force_estimate: bool = True,
                mass_compensation: bool = True, filter_mode: str | None = None) -> AxisLoop:
    """The discrete closed loop of one axis for any design, built from the controller itself
    (:class:`~munin_cli.control.admittance.AdmittanceController` on :class:`LinearAxisModel`):
    state = plant (x, xd) then the controller's :meth:`axis_state`; one tick applied to each
    unit vector gives ``A``, to a unit external force ``B``; ``C_w`` reads the force estimate.
    Same conventions as :func:`closed_loop` (reference 0, ZOH plant with a spring)."""
    import dataclasses

    from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions

    if filter_mode is not None and filter_mode != design.filter_mode:
        design = dataclasses.replace(design, filter_mode=filter_mode)
    Ts = design.sample_time_s
    mh = m if m_hat is None else m_hat
    masses = list(_OTHER_MASS)
    masses[axis] = mh
    mds = list(_OTHER_MASS)
    mds[axis] = md
    kds, kps = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    kds[axis], kps[axis] = kd, kp
    ctl = AdmittanceController(LinearAxisModel(masses, Ts), design, AdmittanceGains(md=mds, kd=kds, kp=kps),
                               ControllerOptions(force_estimate=force_estimate, mass_compensation=mass_compensation,
                                                 friction_compensation=False, coriolis="none"))
    ctl.reset((0.0, 0.0, 0.0), p_ref=(0.0, 0.0, 0.0))
    n_c = len(ctl.axis_state(axis))
    n = 2 + n_c
    Ad, Bd = _plant(m, k_spring, Ts)

    def tick(s, F):
        ctl.reset((0.0, 0.0, 0.0), p_ref=(0.0, 0.0, 0.0))
        ctl.set_axis_state(axis, s[2:])
        p = [0.0, 0.0, 0.0]
        p[axis] = float(s[0])
        ctl.step_pose(p)
        wc = ctl.out.w_c[axis]
        w = ctl.state.w_ext_hat[axis]
        nxt = np.empty(n)
        nxt[0:2] = Ad @ s[0:2] + Bd * (wc + F)
        nxt[2:] = ctl.axis_state(axis)
        return nxt, w

    cols = [tick(col, 0.0) for col in np.eye(n)]
    A = np.column_stack([c[0] for c in cols])
    C_w = np.array([[c[1] for c in cols]])
    B = tick(np.zeros(n), 1.0)[0].reshape(-1, 1)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return AxisLoop(A=A, B=B, C=C, sample_time_s=Ts, C_w=C_w)


def design_loop(design: ObserverDesign, axis: int, **kw) -> AxisLoop:
    """The closed loop of a design: :func:`closed_loop` for the thesis' structure (unchanged),
    :func:`linear_loop` (from the controller code) for every other estimator or law."""
    if design.is_thesis:
        return closed_loop(design, axis, **kw)
    return linear_loop(design, axis, **kw)


def estimate_response(design: ObserverDesign, axis: int, w_rad_s, *, m: float, md: float | None = None, kd: float = 0.0,
                      kp: float = 0.0) -> np.ndarray:
    """``G(e^{jwTs}) = W_ext_hat / W_ext`` of a design with a model-perfect plant while the
    controller renders ``md``, ``kd``, ``kp`` (default: ``md = m``, no gains, i.e. the free
    handle; with a perfect model the estimators' G does not depend on the law)."""
    loop = design_loop(design, axis, m=m, md=m if md is None else md, kd=kd, kp=kp)
    return loop.force_estimate_response(np.asarray(w_rad_s, dtype=float))


def bandwidth_hz(design: ObserverDesign, axis: int, *, m: float, f_max_hz: float = 200.0) -> float:
    """The -3 dB frequency of ``|G|`` (first crossing below 1/sqrt 2 from the low end)."""
    f = np.logspace(-1, math.log10(f_max_hz), 800)
    g = np.abs(estimate_response(design, axis, 2 * math.pi * f, m=m))
    below = np.nonzero(g < 1.0 / math.sqrt(2.0))[0]
    if not len(below):
        return math.inf
    j = int(below[0])
    if j == 0:
        return float(f[0])
    # interpolate in log f between the last point above and the first below
    lg = np.log10(f[j - 1]) + (np.log10(f[j]) - np.log10(f[j - 1])) * (g[j - 1] - 1 / math.sqrt(2)) / (g[j - 1] - g[j])
    return float(10**lg)


def design_mass_test(design: ObserverDesign, masses, *, md_values=(0.2, 1.0, 6.0), k_spring: float = 118.0,
                     axes=(1, 2)) -> list[dict]:
    """The mass test predicted for this design as it is (its estimator, filter and law)."""
    rows = []
    for axis in axes:
        for md in md_values:
            dom = dominant_mode(design_loop(design, axis, m=masses[axis], md=md, k_spring=k_spring))
            expected = math.sqrt(k_spring / md)
            freq = dom.damped_frequency_rad_s
            rows.append({"estimator": design.estimator, "law": design.law, "filter_mode": design.filter_mode, "axis": AXES[axis],
                         "md_kg": md, "m_kg": masses[axis], "k_spring_N_m": k_spring, "expected_rad_s": expected,
                         "frequency_rad_s": freq, "frequency_error_pct": 100.0 * (freq - expected) / expected,
                         "damping_ratio": dom.damping_ratio, "decay_rate_1_s": dom.decay_rate_1_s,
                         "added_damping_N_s_m": 2.0 * md * dom.decay_rate_1_s, "oscillates": freq > 0.0})
    return rows
