"""Dynamics of the Munin in workspace coordinates (thesis ch 2-1-4, 4-2-1).

The mass matrix is the projection of every body onto Psi_P (eqs 2-31..2-33): each body's
velocity Jacobian from ``pdot`` (its joints' rows of the leg inverse Jacobian, then the
body's own geometry), ``M = sum J_b^T diag(Izz, m, m) J_b``. Bodies: the four actuator
inertias, the eight links, the elbow and distal joint masses and the handle.

The Coriolis/centrifugal wrench comes two ways:

- ``complete``: the exact Euler-Lagrange term ``C = Mdot pdot - 1/2 d(pdot^T M pdot)/dp``,
  computed as ``sum_b J_b^T D_b (Jdot_b pdot)`` from each body's velocity-product
  acceleration (planar bodies have no gyroscopic term), so that ``M pddot + C = W``;
- ``thesis``: the discrete derivative of M times pdot (ch 4-2-1), which leaves out
  ``-1/2 d(pdot^T M pdot)/dp`` (ch 7-1).

:class:`MuninModel` precomputes the per-leg constants once and evaluates everything in one
pass of scalar arithmetic; it is the function on the 1 kHz path (see benchmarks/). That pass,
:meth:`MuninModel._core`, is the reference; with the compiled extension (:mod:`munin_cli.fast`,
docs/simulator.md "Compiled path") each model binds ``_core`` to its C transcription, which
gives the same numbers bit for bit (``MUNIN_NO_JIT=1`` keeps the reference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from munin_cli.model.kinematics import AssemblyError, fk as _fk
from munin_cli.model.params import Device


@dataclass(frozen=True)
class _LegConst:
    bx: float
    by: float
    L1: float
    L2: float
    L1sq: float
    L2sq: float
    elbow_sign: int
    side: float  # -1 for legs 1, 2 (J13 = P - r u), +1 for legs 3, 4
    K1: float  # actuator + link 1 (about the base) + elbow mass, all rotating with q
    m2: float
    c2_from_distal: float  # L2 - com of link 2
    I2: float
    md: float  # distal joint mass


@dataclass(frozen=True)
class Evaluation:
    """Everything the model gives at one pose (and velocity)."""

    p: np.ndarray  # (3,) pose
    q_a: np.ndarray  # (4,) actuated angles [rad]
    inverse_jacobian: np.ndarray  # (4, 3) q_a_dot = Jinv @ pdot
    mass_matrix: np.ndarray  # (3, 3)
    coriolis: np.ndarray | None  # (3,) complete Coriolis wrench, when pdot was given


class MuninModel:
    """The device model (kinematics and dynamics) of one device file: pure, arrays in and out.

    Build once per device (``MuninModel(device)``); every method is a pure function of its
    arguments."""

    def __init__(self, device: Device):
        self.device = device
        g, it, act = device.geometry, device.inertia, device.actuation
        self.r = g.ee_half_length
        legs = []
        for i, leg in enumerate(g.legs):
            l1, l2 = it.link1[i], it.link2[i]
            K1 = act.joint_inertia + l1.Izz + l1.mass * l1.com**2 + it.joint2_mass * leg.L1**2
            legs.append(
                _LegConst(
                    bx=leg.base[0],
                    by=leg.base[1],
                    L1=leg.L1,
                    L2=leg.L2,
                    L1sq=leg.L1 * leg.L1,
                    L2sq=leg.L2 * leg.L2,
                    elbow_sign=leg.elbow_sign,
                    side=-1.0 if i < 2 else 1.0,
                    K1=K1,
                    m2=l2.mass,
                    c2_from_distal=leg.L2 - l2.com,
                    I2=l2.Izz,
                    md=it.joint3_mass,
                )
            )
        self._legs = tuple(legs)
        ee = it.ee
        self._ee = (ee.mass, ee.com, ee.Izz)
        # per-leg constants of _core, unpacked in one go per leg (see _core for the algebra)
        self._kc = tuple(
            (
                L.side,
                L.bx,
                L.by,
                L.L1,
                L.L1sq - L.L2sq,
                0.5 / L.L1,
                float(L.elbow_sign),
                1.0 / L.L1,
                1.0 / L.L2,
                L.K1,  # in M
                L.K1,  # in C
                0.5 * (L.I2 + L.m2 * L.c2_from_distal**2),
                L.m2 * L.c2_from_distal,
                L.L2,
            )
            for L in legs
        )
        self._with_q = True
        self._groups = self._five_bars()
        # pose-independent parts of M: every distal joint mass and link 2 mass moves with the
        # handle's translation (m_sum), offset by +-r along the bar (S); plus the handle
        m_sum = sum(L.m2 + L.md for L in legs)
        S = sum(L.side * (L.m2 + L.md) for L in legs)
        self._mq = S * self.r + ee.mass * ee.com  # first moment about P, along the bar
        self._m00 = m_sum * self.r**2 + ee.Izz + ee.mass * ee.com**2
        self._m11 = m_sum + ee.mass
        self._attach_compiled()

    def _attach_compiled(self) -> None:
        """Bind ``self._core`` to the compiled core (:mod:`munin_cli.fast`) when it is
        available and not switched off (``MUNIN_NO_JIT``); the method below stays the
        reference, and the compiled one hands it every input where it would raise."""
        self.__dict__.pop("_core", None)
        from munin_cli import fast

        k = fast.kernels()
        if k is None:
            return
        # the reference the compiled core calls on failure: a copy without the compiled core
        # (no reference cycle between the model and the extension object)
        ref = object.__new__(MuninModel)
        ref.__dict__.update(self.__dict__)
        self._core = k.Core((self.r, self._mq, self._m00, self._m11), self._groups, self._with_q, ref._core).eval

    def __getstate__(self):  # (pickle, copy: the compiled core is rebuilt, not copied)
        d = dict(self.__dict__)
        d.pop("_core", None)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._attach_compiled()

    # ------------------------------------------------------------------ core, one pass
    def _core(self, th: float, x: float, y: float, pdot):
        """Scalar one-pass evaluation. Returns (q list, Jinv rows, M entries, C or None).

        Per leg (base b, elbow E = b + L1 e(q), distal joint D = P + o, o = side r (cos th,
        sin th), f the unit vector along link 2, d = D - b = L1 e(q) + L2 f):

        - elbow without trigonometry: e(q) = rotation of d / |d| by the elbow angle alpha,
          cos alpha = (L1^2 + |d|^2 - L2^2) / (2 L1 |d|), sin alpha = elbow_sign sqrt(1 - cos^2);
        - rows, with sigma = sin(psi - q) (so d x f = L1 sigma and (b - D) x e(q) = L2 sigma):
          q_dot row a = (o x f, f_x, f_y) / (L1 sigma), psi_dot row b = -(o x e(q),
          cos q, sin q) / (L2 sigma) (psi_dot = theta_dot - q_r3dot);
        - with V = dv_D/dpdot = [[-o_y, 1, 0], [o_x, 0, 1]] (the same for both legs of a
          five-bar: legs 1, 2 share D, legs 3, 4 too) the rows are a = j1 V^T f and b = -j3
          V^T e(q) (j1 = 1 / (L1 sigma), j3 = 1 / (L2 sigma)), and link 2's com (at D - l f,
          l = L2 - com) has the Jacobian V + l (f_y, -f_x) b^T. So the legs' part of M is
          (m2 + md) V^T V + V^T N V with the 2 x 2 N = K1 j1^2 f f^T + (I2 + m2 l^2) j3^2 e e^T
          - m2 l j3 (f_perp e^T + e f_perp^T), f_perp = (f_y, -f_x), summed per five-bar
          before the projection; V^T V summed over the legs is pose independent but for the
          +-r offsets (precomputed in __init__ with the handle);
        - C = sum J_b^T D_b (Jdot_b pdot): the velocity-product accelerations of q and psi
          from the loop closure, the same for the link 2 com; per five-bar a 2-vector h with
          C_legs = V^T h, plus the translation of the masses (summed outside).
        """
        r = self.r
        c, s = math.cos(th), math.sin(th)
        ux, uy = r * c, r * s
        sqrt, atan2 = math.sqrt, math.atan2
        with_q = self._with_q
        dyn = pdot is not None
        if dyn:
            wt, vx, vy = float(pdot[0]), float(pdot[1]), float(pdot[2])
            wt2 = wt * wt
        # M accumulated as 6 symmetric entries
        m00 = m01 = m02 = m11 = m12 = m22 = 0.0
        c0 = c1 = c2 = 0.0
        qs = []
        rows = []
        for side, legs in self._groups:
            ox, oy = side * ux, side * uy  # D - P, the same for both legs of a five-bar
            Dx, Dy = x + ox, y + oy
            if dyn:
                Ax, Ay = -wt2 * ox, -wt2 * oy  # D'' (pddot = 0)
                ow, nw = ox * wt, oy * wt
            # the legs' M and C parts in the translation of D: M_leg = V^T N V, C_leg = V^T h
            n11 = n12 = n22 = 0.0
            hx = hy = 0.0
            for bx, by, L1, d12, h1, es, i1, i2, KM, K, Ib, ml, L2 in legs:
                dx, dy = Dx - bx, Dy - by
                rho2 = dx * dx + dy * dy
                rho = sqrt(rho2)
                ca = (d12 + rho2) * h1 / rho
                if not -1.0 < ca < 1.0:
                    raise AssemblyError(f"pose ({th:.4f}, {x:.4f}, {y:.4f}) out of reach of a leg")
                sa = es * sqrt(1.0 - ca * ca)
                ex, ey = dx / rho, dy / rho
                cq = ex * ca - ey * sa
                sq = ey * ca + ex * sa
                if with_q:
                    qs.append(atan2(sq, cq))
                fx, fy = (dx - L1 * cq) * i2, (dy - L1 * sq) * i2  # unit vector along link 2
                isg = 1.0 / (fy * cq - fx * sq)  # 1 / sin(psi - q)
                j1, j3 = isg * i1, isg * i2
                n0 = ox * fy - oy * fx
                a0, a1, a2 = n0 * j1, fx * j1, fy * j1
                rows.append((a0, a1, a2))
                # N = K1 j1^2 f f^T + (I2 + m2 l^2) j3^2 e e^T - m2 l j3 (f_perp e^T + e f_perp^T)
                al = KM * j1 * j1
                be = Ib * j3 * j3
                ga = ml * j3
                alx = al * fx
                gfy, gfx = ga * fy, ga * fx
                n11 += alx * fx + (be * cq - 2.0 * gfy) * cq
                n12 += alx * fy + be * cq * sq - gfy * sq + gfx * cq
                n22 += al * fy * fy + (be * sq + 2.0 * gfx) * sq
                if dyn:
                    qd = a0 * wt + a1 * vx + a2 * vy
                    psid = ((nw * cq - ow * sq) - cq * vx - sq * vy) * j3
                    lqd2, ps2 = L1 * qd * qd, psid * psid
                    lps2 = L2 * ps2
                    # velocity-product accelerations: L1 qdd e_perp(q) + L2 psidd f_perp =
                    # D'' + L1 qd^2 e(q) + L2 psid^2 f
                    Rx = Ax + lqd2 * cq + lps2 * fx
                    Ry = Ay + lqd2 * sq + lps2 * fy
                    kj = K * (Rx * fx + Ry * fy) * j1 * j1  # K1 qdd j1
                    psidd = -(Rx * cq + Ry * sq) * j3
                    cj = (Ib * psidd - ml * wt2 * n0) * j3
                    P = kj + ml * ps2
                    Q = ml * psidd
                    hx += P * fx + Q * fy - cj * cq
                    hy += P * fy - Q * fx - cj * sq
            # V^T N V and V^T h, V = dv_D/dpdot = [[-oy, 1, 0], [ox, 0, 1]]
            t1 = ox * n12
            m00 += (n11 * oy - 2.0 * t1) * oy + n22 * ox * ox
            m01 += t1 - oy * n11
            m02 += ox * n22 - oy * n12
            m11 += n11
            m12 += n12
            m22 += n22
            if dyn:
                c0 += ox * hy - oy * hx
                c1 += hx
                c2 += hy
        mq = self._mq
        m00 += self._m00
        m01 -= mq * s
        m02 += mq * c
        m11 += self._m11
        m22 += self._m11
        if dyn:
            w = wt2 * mq  # centripetal force of the masses offset along the bar
            return qs, rows, (m00, m01, m02, m11, m12, m22), (c0, c1 - w * c, c2 - w * s)
        return qs, rows, (m00, m01, m02, m11, m12, m22), None

    def _five_bars(self) -> tuple:
        """The legs' constants grouped by five-bar (legs 1, 2 then 3, 4: their distal joints
        coincide), in leg order, for :meth:`_core`."""
        out = []
        for side in (-1.0, 1.0):
            legs = tuple(
                (bx, by, L1, d12, h1, es, i1, i2, KM, K, 2.0 * hIb, ml, L2)
                for (sd, bx, by, L1, d12, h1, es, i1, i2, KM, K, hIb, ml, L2) in self._kc
                if sd == side
            )
            out.append((side, legs))
        return tuple(out)

    def _core_shifted(self, extra_joint_inertia):
        """A :meth:`_core` whose mass matrix has ``extra_joint_inertia[i]`` added to the
        inertia of actuated joint i, i.e. ``M + J^T diag(extra) J`` (the Coriolis term is that
        of the true masses). The simulator's implicit viscous step uses it for ``M + h J^T B
        J``."""
        return self._shifted(extra_joint_inertia)._core

    def _shifted(self, extra_joint_inertia) -> "MuninModel":
        """The model whose :meth:`_core` is :meth:`_core_shifted`'s (no angles)."""
        shifted = object.__new__(MuninModel)
        shifted.__dict__.update(self.__dict__)
        shifted._kc = tuple(kc[:9] + (kc[9] + float(e),) + kc[10:] for kc, e in zip(self._kc, extra_joint_inertia))
        shifted._groups = shifted._five_bars()
        shifted._with_q = False  # its user (the simulator's substep) needs no angles
        shifted._attach_compiled()
        return shifted

    # ------------------------------------------------------------------ public API
    def evaluate(self, p, pdot=None) -> Evaluation:
        """q_a, inverse Jacobian, M(p) and (with ``pdot``) the complete Coriolis wrench."""
        qs, rows, m, C = self._core(float(p[0]), float(p[1]), float(p[2]), pdot)
        M = np.array([[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]])
        return Evaluation(
            p=np.array([float(p[0]), float(p[1]), float(p[2])]),
            q_a=np.array(qs),
            inverse_jacobian=np.array(rows),
            mass_matrix=M,
            coriolis=None if C is None else np.array(C),
        )

    def mass_matrix(self, p) -> np.ndarray:
        """M(p) (3, 3) in (theta, x, y) order [kg m^2, kg m, kg]."""
        return self.evaluate(p).mass_matrix

    def inverse_jacobian(self, p) -> np.ndarray:
        return self.evaluate(p).inverse_jacobian

    def ik(self, p) -> np.ndarray:
        return self.evaluate(p).q_a

    def fk(self, q_a) -> np.ndarray:
        return _fk(self.device.geometry, q_a)

    def coriolis_complete(self, p, pdot) -> np.ndarray:
        """Complete Coriolis/centrifugal wrench C(p, pdot) (3,): ``M pddot + C = W``."""
        return self.evaluate(p, pdot).coriolis  # type: ignore[return-value]

    def coriolis_thesis(self, p, pdot, dt: float | None = None) -> np.ndarray:
        """The thesis' Coriolis term (ch 4-2-1): the discrete (backward) derivative of M
        over one sample, times pdot: ``(M(p) - M(p - pdot dt)) / dt @ pdot``."""
        dt = self.device.sample_time if dt is None else dt
        p = np.asarray(p, dtype=float)
        pdot = np.asarray(pdot, dtype=float)
        Mdot = (self.mass_matrix(p) - self.mass_matrix(p - pdot * dt)) / dt
        return Mdot @ pdot

    def forward_dynamics(self, p, pdot, wrench) -> np.ndarray:
        """pddot = M^-1 (W - C) with the complete Coriolis term (eq 2-30, K = 0)."""
        ev = self.evaluate(p, pdot)
        return np.linalg.solve(ev.mass_matrix, np.asarray(wrench, dtype=float) - ev.coriolis)

    def kinetic_energy(self, p, pdot) -> float:
        pdot = np.asarray(pdot, dtype=float)
        return 0.5 * float(pdot @ self.mass_matrix(p) @ pdot)


def mass_matrix(device: Device, p) -> np.ndarray:
    """M(p) of a device (convenience; build a :class:`MuninModel` once for repeated use)."""
    return MuninModel(device).mass_matrix(p)
