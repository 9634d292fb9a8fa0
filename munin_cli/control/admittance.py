"""Computed-torque admittance controller with observer (thesis ch 2-2-1, ch 5-2, eq 5-4).

Per tick, from the four measured actuated angles to four motor currents:

1. ``p = FK(q_a)``; observer phase 1: ``e``, ``pdot_hat`` (eq 2-51);
2. model at ``p``: ``M(p)``, inverse Jacobian, Coriolis ``C(p, pdot_hat)`` (complete by
   default; ``coriolis="thesis"``: ``(M(p_k) - M(p_{k-1})) / Ts @ pdot_hat``, ch 4-2-1;
   ``"none"``);
3. ``W_ext_hat = M(p) (L_pddot e + B[L_pdot (z-1)/Ts e])`` (eq 5-2), or 0 with the force
   estimate switched off (computed-torque position control, ch 6-1);
4. ``pddot_d = Md^-1 (W_ext_hat + KPd (p_ref - p) + KDd (pdot_ref - pdot_hat))`` (eq 2-42);
5. ``W_c = M(p) pddot_d + C - W_ext_hat`` (eq 5-4); mass compensation off bypasses
   ``M(p) Md^-1`` (fig 6-1): ``W_c = Md pddot_d + C - W_ext_hat``;
6. ``tau = J^T W_c`` (minimum-norm joint torques of the redundantly actuated mechanism,
   ``J^T = Jinv (Jinv^T Jinv)^-1``) plus the friction compensation ``FrictionTable.torque``
   at the estimated joint velocities ``Jinv @ pdot_hat`` (none without a table or when
   switched off);
7. motor saturation (ch 5-2): one common gain ``s = min(1, tau_max / max|tau_i|)`` on all
   four torques, so the wrench keeps its direction;
8. currents ``tau / torque_per_amp``; observer phase 2 with the applied control wrench
   ``s W_c`` (friction compensation kept out of the observer, ch 5-1).

Everything per tick is scalar float arithmetic on preallocated lists; nothing allocates a
numpy array on the tick path except the friction table lookup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from munin_cli.control.observer import Observer, ObserverDesign
from munin_cli.errors import InputError
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.kinematics import fk

CORIOLIS_MODES = ("complete", "thesis", "none")


@dataclass(frozen=True)
class AdmittanceGains:
    """Desired dynamics per axis (theta, x, y), SI: Md [kg m^2, kg, kg], KDd [N m s/rad,
    N s/m, N s/m], KPd [N m/rad, N/m, N/m]."""

    md: tuple[float, float, float]
    kd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    kp: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for name in ("md", "kd", "kp"):
            v = getattr(self, name)
            if len(v) != 3:
                raise InputError(f"{name}: expected 3 values (theta, x, y) instead of {len(v)}")
            object.__setattr__(self, name, tuple(float(e) for e in v))
        if any(not (m > 0 and math.isfinite(m)) for m in self.md):
            raise InputError(f"md: expected desired masses > 0 instead of {self.md!r}")


@dataclass(frozen=True)
class ControllerOptions:
    """The thesis' ablation switches and model choices."""

    force_estimate: bool = True
    mass_compensation: bool = True
    friction_compensation: bool = True
    coriolis: str = "complete"

    def __post_init__(self):
        if self.coriolis not in CORIOLIS_MODES:
            raise InputError(f"coriolis: expected one of {', '.join(CORIOLIS_MODES)} instead of {self.coriolis!r}")


@dataclass
class TickOutput:
    """What one tick computed (preallocated, overwritten every tick; copy to keep)."""

    p: list = field(default_factory=lambda: [0.0] * 3)
    p_hat: list = field(default_factory=lambda: [0.0] * 3)  # observer pose used this tick
    pddot_d: list = field(default_factory=lambda: [0.0] * 3)
    w_c: list = field(default_factory=lambda: [0.0] * 3)  # applied control wrench (after saturation)
    tau: list = field(default_factory=lambda: [0.0] * 4)  # joint torques (after saturation)
    tau_fric_comp: list = field(default_factory=lambda: [0.0] * 4)
    currents: list = field(default_factory=lambda: [0.0] * 4)
    saturation_gain: float = 1.0


def saturate_common(tau, limit: float) -> float:
    """Scale ``tau`` in place by one common gain so that ``max|tau_i| <= limit``; returns the
    gain (1 when nothing saturates). The direction of ``tau`` (and of the wrench) is kept."""
    peak = max(abs(t) for t in tau)
    if peak <= limit or peak == 0.0:
        return 1.0
    s = limit / peak
    for i in range(len(tau)):
        tau[i] *= s
    return s


class AdmittanceController:
    """Eq 5-4 with the observer of ch 5-1, one device. Build once; ``reset`` before a run;
    ``step(q_a)`` (or ``step_pose(p)``) every tick."""

    def __init__(
        self,
        model: MuninModel,
        observer: ObserverDesign,
        gains: AdmittanceGains,
        options: ControllerOptions = ControllerOptions(),
        friction=None,
    ):
        self.model = model
        self.device = model.device
        self.Ts = float(self.device.sample_time)
        self.design = observer
        self.observer = make_estimator(observer, self.Ts)
        # the virtual-model law (issue 14; munin_cli/control/designs.py): virtual pose,
        # velocity and the last estimate (for the lead), and the inner loop's gains per axis
        self._vm = observer.law == "virtual"
        self._pv = [0.0, 0.0, 0.0]
        self._vv = [0.0, 0.0, 0.0]
        self._wp = [0.0, 0.0, 0.0]
        self._vf = [0.0, 0.0, 0.0]
        self._df = [0.0, 0.0, 0.0]
        self._av = [0.0, 0.0, 0.0]
        self._lead_a = (1.0, 1.0, 1.0)
        if self._vm:
            lp = observer.law_params
            w = [2.0 * math.pi * float(f) for f in lp["inner_hz"]]
            self._ikp = tuple(v * v for v in w)
            self._ikv = tuple(2.0 * float(z) * v for z, v in zip(lp["inner_zeta"], w))
            self._lead = tuple(float(t) / self.Ts for t in lp["lead_s"])
            # the lead's derivative through a first-order low-pass (lead_hz; absent or 0: none)
            fh = lp.get("lead_hz", (0.0, 0.0, 0.0))
            self._lead_a = tuple(1.0 - math.exp(-2.0 * math.pi * float(f) * self.Ts) if f > 0 else 1.0 for f in fh)
        self.gains = gains
        self.options = options
        self.friction = friction if options.friction_compensation else None
        act = self.device.actuation
        self.torque_limit = float(act.torque_limit)
        self.torque_per_amp = float(act.torque_per_amp)
        self.p_ref = [0.0, 0.0, 0.0]
        self.pdot_ref = [0.0, 0.0, 0.0]
        self.out = TickOutput()
        self._m_prev = None
        self._qd = [0.0, 0.0, 0.0, 0.0]
        self._fric_out = np.zeros(4)
        self._tick = None
        self.set_gains(gains)
        self._attach_compiled()

    # ------------------------------------------------------------------ compiled tick
    def _attach_compiled(self) -> None:
        """Bind the compiled tick (:mod:`munin_cli.fast`, ``Tick``: :meth:`step_pose` of the
        thesis design in one C call, the same operations in the same order) when the extension
        is available and not switched off, the design is the thesis' (estimator and law), the
        estimator an :class:`Observer`, the model's core the compiled one and the friction
        table (if any) a :class:`FrictionTable`; otherwise every tick runs the Python below.
        The state stays in the Python objects the kernel reads and writes (observer state,
        filters, :attr:`out`, the references), so both paths can take turns."""
        old = self.__dict__.get("_tick")
        if old is not None:  # a rebind: the thesis Coriolis' last M carries over
            self._m_prev = old.m_prev()
        self._tick = None
        self._k_key = None
        from munin_cli import fast

        k = fast.kernels()
        if k is None or self._vm or not self.design.is_thesis or type(self.observer) is not Observer:
            return
        core = getattr(self.model.__dict__.get("_core"), "__self__", None)
        if type(core) is not k.Core:
            return
        from munin_cli.model.friction import FrictionTable

        fr = self.friction
        if fr is not None and type(fr) is not FrictionTable:
            return
        obs = self.observer
        f0 = obs.filters[0]
        if any(type(f) is not type(f0) or (f.b0, f.b1, f.b2, f.a1, f.a2) != (f0.b0, f0.b1, f0.b2, f0.a1, f0.a2) for f in obs.filters):
            return
        fric = None if fr is None else tuple(fr.tick_knots(j) for j in range(4))
        s, o = obs.state, self.out
        lists = (self.p_ref, self.pdot_ref, s.p_hat, s.v, s.e_prev, s.e, s.pdot_hat, s.w_ext_hat, s.pddot_hat, s.acc,
                 o.p, o.p_hat, o.pddot_d, o.w_c, o.tau, o.tau_fric_comp, o.currents)
        t = k.Tick(core, obs.l1, obs.l2, obs.Ts, obs.whole, (f0.b0, f0.b1, f0.b2, f0.a1, f0.a2), tuple(obs.filters), fric,
                   self.torque_limit, self.torque_per_amp, lists, o)
        t.set_gains(self._kp, self._kd, self._inv_md)
        t.set_m_prev(self._m_prev)
        self._tick = t
        self._k_sync()

    def _k_sync(self) -> None:
        """The compiled tick takes the current options (the lead-in swaps them)."""
        opt = self.options
        self._tick.set_options(CORIOLIS_MODES.index(opt.coriolis), bool(opt.force_estimate), bool(opt.mass_compensation))
        self._k_key = (opt, self.friction, self.observer, self.out, self.model.__dict__.get("_core"), self.observer.state,
                       self.p_ref, self.pdot_ref, self.torque_limit, self.torque_per_amp)

    def __getstate__(self):  # (pickle, copy: the compiled tick is rebuilt, not copied)
        d = dict(self.__dict__)
        t = d.pop("_tick", None)
        d.pop("_k_key", None)
        if t is not None:
            d["_m_prev"] = t.m_prev()
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._attach_compiled()

    # ------------------------------------------------------------------ setup
    def set_gains(self, gains: AdmittanceGains) -> None:
        self.gains = gains
        self._md = gains.md
        self._inv_md = tuple(1.0 / m for m in gains.md)
        self._kd = gains.kd
        self._kp = gains.kp
        t = self.__dict__.get("_tick")
        if t is not None:
            t.set_gains(self._kp, self._kd, self._inv_md)

    def set_reference(self, p_ref, pdot_ref=(0.0, 0.0, 0.0)) -> None:
        for i in range(3):
            self.p_ref[i] = float(p_ref[i])
            self.pdot_ref[i] = float(pdot_ref[i])

    def reset(self, p0, p_ref=None) -> None:
        """Start at rest at the pose ``p0`` (the observer starts there); reference p_ref (p0
        when not given)."""
        self.observer.reset(p0)
        self.set_reference(p0 if p_ref is None else p_ref)
        self._m_prev = None
        if self._tick is not None:
            self._tick.set_m_prev(None)
        for i in range(3):
            self._pv[i] = float(p0[i])
            self._vv[i] = 0.0
            self._wp[i] = 0.0
            self._df[i] = 0.0

    # linearization support (munin_cli/control/predict.py; not on the tick path)
    def axis_state(self, i: int) -> list:
        """The controller's state of axis ``i`` as floats: the estimator's, then (virtual
        law) the virtual pose, velocity, last estimate and the lead's filtered difference."""
        vals = list(self.observer.axis_state(i))
        if self._vm:
            vals += [self._pv[i], self._vv[i], self._wp[i], self._df[i]]
        return vals

    def set_axis_state(self, i: int, values) -> None:
        values = [float(v) for v in values]
        n = len(values) - (4 if self._vm else 0)
        self.observer.set_axis_state(i, values[:n])
        if self._vm:
            self._pv[i], self._vv[i], self._wp[i], self._df[i] = values[n:]

    @property
    def state(self):
        return self.observer.state

    # ------------------------------------------------------------------ tick
    def step(self, q_a) -> list:
        """One tick from the measured actuated angles [rad] (4,) to motor currents [A] (4,)."""
        return self.step_pose(fk(self.device.geometry, q_a))

    def step_pose(self, p) -> list:
        """One tick from the measured pose (theta, x, y) to motor currents [A] (4,)."""
        t = self._tick
        if t is not None:
            k = self._k_key
            if k[0] is not self.options or k[1] is not self.friction or k[2] is not self.observer or k[3] is not self.out \
                    or k[4] is not self.model.__dict__.get("_core") or k[5] is not self.observer.state or k[6] is not self.p_ref \
                    or k[7] is not self.pdot_ref or k[8] is not self.torque_limit or k[9] is not self.torque_per_amp:
                self._attach_compiled()  # something was swapped: rebind (or fall back for good)
                t = self._tick
        if t is not None:
            cur = t.tick(p)
            if cur is not None:
                return cur
            # where the reference would raise (or inputs that are not plain finite numbers):
            # the reference on the same input and state, then the kernel takes its M back
            self._m_prev = t.m_prev()
            try:
                return self._step_pose(p)
            finally:
                t.set_m_prev(self._m_prev)
        return self._step_pose(p)

    def _step_pose(self, p) -> list:
        """The reference of :meth:`step_pose` (plain Python)."""
        obs = self.observer
        out = self.out
        opt = self.options
        th, x, y = float(p[0]), float(p[1]), float(p[2])
        out.p[0], out.p[1], out.p[2] = th, x, y
        ph = obs.state.p_hat
        out.p_hat[0], out.p_hat[1], out.p_hat[2] = ph[0], ph[1], ph[2]
        pdh = obs.estimate(out.p)
        if opt.coriolis == "complete":
            _, rows, m, C = self.model._core(th, x, y, pdh)
        else:
            _, rows, m, _ = self.model._core(th, x, y, None)
            if opt.coriolis == "thesis" and self._m_prev is not None:
                mp = self._m_prev
                k = 1.0 / self.Ts
                d = [(m[j] - mp[j]) * k for j in range(6)]
                C = (
                    d[0] * pdh[0] + d[1] * pdh[1] + d[2] * pdh[2],
                    d[1] * pdh[0] + d[3] * pdh[1] + d[4] * pdh[2],
                    d[2] * pdh[0] + d[4] * pdh[1] + d[5] * pdh[2],
                )
            else:
                C = (0.0, 0.0, 0.0)
            self._m_prev = m
        m00, m01, m02, m11, m12, m22 = m
        M = ((m00, m01, m02), (m01, m11, m12), (m02, m12, m22))
        if opt.force_estimate:
            w = obs.wrench(M)
        else:
            obs.wrench(M)  # still estimated (logged), not used
            w = (0.0, 0.0, 0.0)
        if self._vm:
            c0, c1, c2 = self._virtual(th, x, y, pdh, w, m, C)
            return self._apply(c0, c1, c2, self._vf, rows, m, C)
        c0, c1, c2 = self._thesis_law(th, x, y, pdh, w, m, C)
        return self._apply(c0, c1, c2, pdh, rows, m, C)

    def _thesis_law(self, th, x, y, pdh, w, m, C):
        """Eq 2-42 and eq 5-4: the control wrench (before saturation)."""
        out = self.out
        opt = self.options
        m00, m01, m02, m11, m12, m22 = m
        # desired acceleration (eq 2-42)
        pr, vr, kp, kd, imd = self.p_ref, self.pdot_ref, self._kp, self._kd, self._inv_md
        wd0 = w[0] + kp[0] * (pr[0] - th) + kd[0] * (vr[0] - pdh[0])
        wd1 = w[1] + kp[1] * (pr[1] - x) + kd[1] * (vr[1] - pdh[1])
        wd2 = w[2] + kp[2] * (pr[2] - y) + kd[2] * (vr[2] - pdh[2])
        a0, a1, a2 = imd[0] * wd0, imd[1] * wd1, imd[2] * wd2
        out.pddot_d[0], out.pddot_d[1], out.pddot_d[2] = a0, a1, a2
        # control wrench (eq 5-4)
        if opt.mass_compensation:
            c0 = m00 * a0 + m01 * a1 + m02 * a2 + C[0] - w[0]
            c1 = m01 * a0 + m11 * a1 + m12 * a2 + C[1] - w[1]
            c2 = m02 * a0 + m12 * a1 + m22 * a2 + C[2] - w[2]
        else:
            c0 = wd0 + C[0] - w[0]
            c1 = wd1 + C[1] - w[1]
            c2 = wd2 + C[2] - w[2]
        return c0, c1, c2

    def _virtual(self, th, x, y, pdh, w, m, C):
        """Virtual-model admittance (designs.py): ``Md pddot_v = W_lead + KDd (pdot_ref -
        pdot_v) + KPd (p_ref - p_v)`` with ``W_lead = W_ext_hat + lead (W_ext_hat -
        W_ext_hat_prev) / Ts`` (the difference low-passed at ``lead_hz``); the handle tracks ``p_v`` with the inner loop and feed-forward
        ``W_c = M(p) (pddot_v + Kv (pdot_v - pdot_hat) + Kp (p_v - p)) + C - W_ext_hat``;
        then ``p_v``, ``pdot_v`` advance exactly over the sample (constant ``pddot_v``)."""
        out = self.out
        pv, vv, wp, ld = self._pv, self._vv, self._wp, self._lead
        pr, vr, kp, kd, imd = self.p_ref, self.pdot_ref, self._kp, self._kd, self._inv_md
        ikp, ikv = self._ikp, self._ikv
        w0, w1, w2 = w[0], w[1], w[2]
        # the lead: lead_s times the estimate's backward difference, low-passed (lead_hz)
        df, la = self._df, self._lead_a
        df[0] += la[0] * (ld[0] * (w0 - wp[0]) - df[0])
        df[1] += la[1] * (ld[1] * (w1 - wp[1]) - df[1])
        df[2] += la[2] * (ld[2] * (w2 - wp[2]) - df[2])
        a0 = imd[0] * (w0 + df[0] + kp[0] * (pr[0] - pv[0]) + kd[0] * (vr[0] - vv[0]))
        a1 = imd[1] * (w1 + df[1] + kp[1] * (pr[1] - pv[1]) + kd[1] * (vr[1] - vv[1]))
        a2 = imd[2] * (w2 + df[2] + kp[2] * (pr[2] - pv[2]) + kd[2] * (vr[2] - vv[2]))
        out.pddot_d[0], out.pddot_d[1], out.pddot_d[2] = a0, a1, a2
        u0 = a0 + ikv[0] * (vv[0] - pdh[0]) + ikp[0] * (pv[0] - th)
        u1 = a1 + ikv[1] * (vv[1] - pdh[1]) + ikp[1] * (pv[1] - x)
        u2 = a2 + ikv[2] * (vv[2] - pdh[2]) + ikp[2] * (pv[2] - y)
        if self.options.mass_compensation:
            m00, m01, m02, m11, m12, m22 = m
            c0 = m00 * u0 + m01 * u1 + m02 * u2 + C[0] - w0
            c1 = m01 * u0 + m11 * u1 + m12 * u2 + C[1] - w1
            c2 = m02 * u0 + m12 * u1 + m22 * u2 + C[2] - w2
        else:
            md = self._md
            c0 = md[0] * u0 + C[0] - w0
            c1 = md[1] * u1 + C[1] - w1
            c2 = md[2] * u2 + C[2] - w2
        Ts = self.Ts
        # friction compensation at the virtual velocity in the middle of the coming sample:
        # the handle follows it, and it has neither the estimate's lag nor its noise
        vf = self._vf
        vf[0], vf[1], vf[2] = vv[0] + 0.5 * Ts * a0, vv[1] + 0.5 * Ts * a1, vv[2] + 0.5 * Ts * a2
        av = self._av
        av[0], av[1], av[2] = a0, a1, a2
        wp[0], wp[1], wp[2] = w0, w1, w2
        return c0, c1, c2

    def _advance_virtual(self, s, c0, c1, c2, Minv) -> None:
        """``p_v``, ``pdot_v`` advance exactly over the sample at the virtual acceleration less
        what the saturation (common gain ``s``) takes from the command, ``M^-1 (1 - s) W_c``
        (back-calculation anti-windup: the virtual model does not run away from a handle the
        motors cannot move as fast; ``s = 1``: unchanged)."""
        Ts = self.Ts
        h = 0.5 * Ts * Ts
        pv, vv, av = self._pv, self._vv, self._av
        a0, a1, a2 = av
        if s != 1.0:
            k = 1.0 - s
            r0, r1, r2 = Minv
            a0 -= k * (r0[0] * c0 + r0[1] * c1 + r0[2] * c2)
            a1 -= k * (r1[0] * c0 + r1[1] * c1 + r1[2] * c2)
            a2 -= k * (r2[0] * c0 + r2[1] * c1 + r2[2] * c2)
        pv[0] += Ts * vv[0] + h * a0
        pv[1] += Ts * vv[1] + h * a1
        pv[2] += Ts * vv[2] + h * a2
        vv[0] += Ts * a0
        vv[1] += Ts * a1
        vv[2] += Ts * a2

    def _apply(self, c0, c1, c2, pdh, rows, m, C):
        """Joint torques, friction compensation (at the joint velocities of ``pdh``),
        saturation, currents, estimator update."""
        out = self.out
        opt = self.options
        obs = self.observer
        m00, m01, m02, m11, m12, m22 = m
        # minimum-norm joint torques: tau = Jinv (Jinv^T Jinv)^-1 W_c
        g00 = g01 = g02 = g11 = g12 = g22 = 0.0
        for r0, r1, r2 in rows:
            g00 += r0 * r0
            g01 += r0 * r1
            g02 += r0 * r2
            g11 += r1 * r1
            g12 += r1 * r2
            g22 += r2 * r2
        y0, y1, y2 = _solve_sym3(g00, g01, g02, g11, g12, g22, c0, c1, c2)
        tau = out.tau
        for i in range(4):
            r0, r1, r2 = rows[i]
            tau[i] = r0 * y0 + r1 * y1 + r2 * y2
        # friction compensation at the estimated joint velocities (kept out of the observer)
        tf = out.tau_fric_comp
        if self.friction is not None:
            qd = self._qd
            for i in range(4):
                r0, r1, r2 = rows[i]
                qd[i] = r0 * pdh[0] + r1 * pdh[1] + r2 * pdh[2]
            f = self.friction.torque(qd, self._fric_out)
            for i in range(4):
                tf[i] = float(f[i])
                tau[i] += tf[i]
        # one common saturation gain (ch 5-2)
        s = saturate_common(tau, self.torque_limit)
        out.saturation_gain = s
        if s != 1.0:
            for i in range(4):
                tf[i] *= s
        wc = out.w_c
        wc[0], wc[1], wc[2] = s * c0, s * c1, s * c2
        cur = out.currents
        k = 1.0 / self.torque_per_amp
        for i in range(4):
            cur[i] = tau[i] * k
        # observer phase 2 (eq 2-50..2-52), control wrench without friction compensation
        Minv = _inv_sym3(m00, m01, m02, m11, m12, m22)
        if self._vm:
            self._advance_virtual(s, c0, c1, c2, Minv)
        obs.update(wc, Minv, C if opt.coriolis != "none" else None)
        return cur


def make_estimator(design: ObserverDesign, sample_time_s: float):
    """The per-tick force estimator of a design (the thesis observer, the momentum observer or
    the Kalman filter)."""
    if design.estimator == "thesis":
        return Observer(design, sample_time_s)
    from munin_cli.control import estimators

    if design.estimator == "momentum":
        return estimators.MomentumObserver(design, sample_time_s)
    if design.estimator == "kalman":
        return estimators.KalmanEstimator(design, sample_time_s)
    raise InputError(f"estimator: expected thesis, momentum or kalman instead of {design.estimator!r}")


def _inv_sym3(a, b, c, d, e, f):
    """Inverse of the symmetric [[a, b, c], [b, d, e], [c, e, f]] as row tuples."""
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    det = a * A + b * B + c * Cc
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    k = 1.0 / det
    return ((A * k, B * k, Cc * k), (B * k, D * k, E * k), (Cc * k, E * k, F * k))


def _solve_sym3(a, b, c, d, e, f, r0, r1, r2):
    inv = _inv_sym3(a, b, c, d, e, f)
    return (
        inv[0][0] * r0 + inv[0][1] * r1 + inv[0][2] * r2,
        inv[1][0] * r0 + inv[1][1] * r1 + inv[1][2] * r2,
        inv[2][0] * r0 + inv[2][1] * r1 + inv[2][2] * r2,
    )


# ----------------------------------------------------------------------------- session adapter
LOG_COLUMNS: tuple[str, ...] = (
    "p_hat_theta_rad",
    "p_hat_x_m",
    "p_hat_y_m",
    "pdot_hat_theta_rad_s",
    "pdot_hat_x_m_s",
    "pdot_hat_y_m_s",
    "w_ext_hat_theta_Nm",
    "w_ext_hat_x_N",
    "w_ext_hat_y_N",
    "p_ref_theta_rad",
    "p_ref_x_m",
    "p_ref_y_m",
    "pdot_ref_theta_rad_s",
    "pdot_ref_x_m_s",
    "pdot_ref_y_m_s",
    "pddot_d_theta_rad_s2",
    "pddot_d_x_m_s2",
    "pddot_d_y_m_s2",
    "w_c_theta_Nm",
    "w_c_x_N",
    "w_c_y_N",
    "tau_fric_comp1_Nm",
    "tau_fric_comp2_Nm",
    "tau_fric_comp3_Nm",
    "tau_fric_comp4_Nm",
    "saturation_gain",
)


class AdmittanceSession:
    """The controller as the session loop wants it (``columns`` = :data:`LOG_COLUMNS`,
    ``step(sample)``, ``log_values()``), with a reference schedule. The one adapter of every
    admittance run (run-admittance, hold, the validations).

    - The observer starts at the first measured pose. The reference is ``p_ref`` (None: that
      first pose) until the first of ``references`` = ``(t_s, p_ref, pdot_ref)`` changes; times
      are relative to the first tick (hardware clocks need not start at 0).
    - ``dither``: amplitude per coordinate of a sine of ``dither_hz`` added to the reference
      (with its derivative as the velocity reference).
    - ``lead_in`` (hardware): ``(duration_s, hold_gains, hold_options)``: the reference ramps
      from the first measured pose to ``start_pose`` over 80 % of the lead-in with the hold
      gains, then the run's gains and options take over and the schedule starts (its times
      shifted by the lead-in). ``prompts``: ``(t_s, text)`` given to ``prompt`` when due
      (hardware: the operator moves a spring anchor).
    - ``n_ticks``, ``n_saturated``: counters of the run.
    """

    columns = LOG_COLUMNS

    def __init__(self, controller: AdmittanceController, *, p_ref=None, references=(), dither=(0.0, 0.0, 0.0),
                 dither_hz: float = 0.0, start_pose=None, lead_in=None, prompts=(), prompt=None):
        from munin_cli.model.kinematics import MeasuredPose

        self.controller = controller
        self._geom = controller.device.geometry
        self._pose = MeasuredPose(self._geom)
        self._p_ref = None if p_ref is None else [float(v) for v in p_ref]
        self._refs = sorted(
            ((float(r[0]), [float(v) for v in r[1]], [float(v) for v in (r[2] if len(r) > 2 else (0.0, 0.0, 0.0))]) for r in references),
            key=lambda r: r[0],
        )
        self._ri = 0
        self._dither = tuple(float(v) for v in dither) if dither_hz > 0 and any(dither) else None
        self._w = 2.0 * math.pi * float(dither_hz)
        self._start_pose = None if start_pose is None else tuple(float(v) for v in start_pose)
        self._lead = lead_in
        self._t_lead = float(lead_in[0]) if lead_in else 0.0
        self._prompts = sorted(((float(t), str(m)) for t, m in prompts), key=lambda e: e[0])
        self._pi = 0
        self._t_next = self._next_event()  # the earliest reference change or prompt still due
        self._prompt = prompt
        self._t_first: float | None = None
        self._leading = bool(lead_in)
        self._base = None
        self._base_v = [0.0, 0.0, 0.0]
        self.n_saturated = 0
        self.n_ticks = 0

    def _next_event(self) -> float:
        r = self._refs[self._ri][0] if self._ri < len(self._refs) else math.inf
        m = self._prompts[self._pi][0] if self._pi < len(self._prompts) else math.inf
        return min(r, m)

    def _first(self, p, t_s: float) -> None:
        ctl = self.controller
        self._t_first = t_s
        if self._lead:
            self._final = (ctl.gains, ctl.options)
            ctl.set_gains(self._lead[1])
            ctl.options = self._lead[2]
            self._lead_from = tuple(p)
            ctl.reset(p, p)
        else:
            ctl.reset(p, self._p_ref if self._p_ref is not None else p)
        self._base = list(ctl.p_ref)

    def step(self, sample):
        ctl = self.controller
        p = getattr(sample, "pose", None)  # the session's FK of these angles (a MeasuredPose of the same geometry), else our own
        if p is not None and sample.pose_geometry is not self._geom:
            if sample.pose_geometry == self._geom:
                self._geom = sample.pose_geometry  # the same values: the next ticks compare the object only
            else:
                p = None
        if p is None:
            p = self._pose(sample.q_rad)
        if self._t_first is None:
            self._first(p, sample.t_s)
        t = sample.t_s - self._t_first
        if self._leading:
            if t < self._t_lead - 1e-9:
                s = min(1.0, t / (0.8 * self._t_lead)) if self._t_lead > 0 else 1.0
                a, b = self._lead_from, self._start_pose or self._lead_from
                ctl.set_reference(tuple(a[i] + s * (b[i] - a[i]) for i in range(3)))
            else:
                self._leading = False
                ctl.set_gains(self._final[0])
                ctl.options = self._final[1]
                self._base = list(self._p_ref) if self._p_ref is not None else list(ctl.p_ref)
                ctl.set_reference(self._base)
        if not self._leading:
            ts = t - self._t_lead
            if self._t_next <= ts + 1e-9:  # (one comparison on the ticks between events)
                refs = self._refs
                while self._ri < len(refs) and refs[self._ri][0] <= ts + 1e-9:
                    _, self._base, self._base_v = refs[self._ri]
                    ctl.set_reference(self._base, self._base_v)
                    self._ri += 1
                while self._pi < len(self._prompts) and self._prompts[self._pi][0] <= ts + 1e-9:
                    if self._prompt is not None:
                        self._prompt(self._prompts[self._pi][1])
                    self._pi += 1
                self._t_next = self._next_event()
            if self._dither is not None:
                sn, c = math.sin(self._w * ts), math.cos(self._w * ts)
                b, a, bv = self._base, self._dither, self._base_v
                ctl.set_reference((b[0] + a[0] * sn, b[1] + a[1] * sn, b[2] + a[2] * sn),
                                  (bv[0] + a[0] * self._w * c, bv[1] + a[1] * self._w * c, bv[2] + a[2] * self._w * c))
        cur = ctl.step_pose(p)
        self.n_ticks += 1
        if ctl.out.saturation_gain < 1.0:
            self.n_saturated += 1
        return cur

    def log_values(self) -> tuple:
        ctl = self.controller
        t = ctl._tick
        if t is not None:
            k = ctl._k_key  # (the objects the compiled tick reads: none swapped since)
            if k[3] is ctl.out and k[5] is ctl.observer.state and k[6] is ctl.p_ref and k[7] is ctl.pdot_ref:
                return t.log_values()
        o = ctl.out
        s = ctl.observer.state
        return (
            *o.p_hat,
            *s.pdot_hat,
            *s.w_ext_hat,
            *ctl.p_ref,
            *ctl.pdot_ref,
            *o.pddot_d,
            *o.w_c,
            *o.tau_fric_comp,
            o.saturation_gain,
        )
