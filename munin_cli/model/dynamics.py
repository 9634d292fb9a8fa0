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
pass of scalar arithmetic; it is the function on the 1 kHz path (see benchmarks/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from munin_cli.model.kinematics import TWO_PI, AssemblyError, fk as _fk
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

    # ------------------------------------------------------------------ core, one pass
    def _core(self, th: float, x: float, y: float, pdot):
        """Scalar one-pass evaluation. Returns (q tuple, Jinv rows, M entries, C or None)."""
        r = self.r
        c, s = math.cos(th), math.sin(th)
        ux, uy = r * c, r * s
        if pdot is not None:
            wt, vx, vy = float(pdot[0]), float(pdot[1]), float(pdot[2])
        # M accumulated as 6 symmetric entries
        m00 = m01 = m02 = m11 = m12 = m22 = 0.0
        c0 = c1 = c2 = 0.0
        qs = []
        rows = []
        for L in self._legs:
            ox, oy = L.side * ux, L.side * uy  # D - P
            Dx, Dy = x + ox, y + oy
            dx, dy = Dx - L.bx, Dy - L.by
            rho2 = dx * dx + dy * dy
            rho = math.sqrt(rho2)
            ca = (L.L1sq + rho2 - L.L2sq) / (2.0 * L.L1 * rho)
            if not -1.0 < ca < 1.0:
                raise AssemblyError(f"pose ({th:.4f}, {x:.4f}, {y:.4f}) out of reach of a leg")
            q = math.atan2(dy, dx) + L.elbow_sign * math.acos(ca)
            if q > math.pi:
                q -= TWO_PI
            elif q <= -math.pi:
                q += TWO_PI
            cq, sq = math.cos(q), math.sin(q)
            ex, ey = L.bx + L.L1 * cq, L.by + L.L1 * sq
            fx, fy = (Dx - ex) / L.L2, (Dy - ey) / L.L2  # unit vector along link 2 (cos psi, sin psi)
            # row of q_dot: force along link 2 through D; den = (D - b) x f = L1 sin(psi - q)
            den1 = dx * fy - dy * fx
            a0 = (ox * fy - oy * fx) / den1
            a1 = fx / den1
            a2 = fy / den1
            # row of q_r3dot: force along link 1 through b; den = (b - D) x h
            den3 = -(dx * sq - dy * cq)
            t3 = ((L.bx - x) * sq - (L.by - y) * cq) / den3
            # psi_dot = theta_dot - q_r3dot
            b0 = 1.0 - t3
            b1 = -cq / den3
            b2 = -sq / den3
            qs.append(q)
            rows.append((a0, a1, a2))
            # actuator + link 1 + elbow mass: K1 * a a^T
            K = L.K1
            m00 += K * a0 * a0
            m01 += K * a0 * a1
            m02 += K * a0 * a2
            m11 += K * a1 * a1
            m12 += K * a1 * a2
            m22 += K * a2 * a2
            # distal point velocity: v_D = (vx - oy wt, vy + ox wt)  => V_D = [[-oy,1,0],[ox,0,1]]
            # link 2 com: v = v_D - l * psi_dot * (-fy, fx), l = L2 - com
            l = L.c2_from_distal
            g00 = -oy + l * fy * b0
            g01 = 1.0 + l * fy * b1
            g02 = l * fy * b2
            g10 = ox - l * fx * b0
            g11 = -l * fx * b1
            g12 = 1.0 - l * fx * b2
            m2, I2, md = L.m2, L.I2, L.md
            m00 += m2 * (g00 * g00 + g10 * g10) + I2 * b0 * b0 + md * (oy * oy + ox * ox)
            m01 += m2 * (g00 * g01 + g10 * g11) + I2 * b0 * b1 + md * (-oy)
            m02 += m2 * (g00 * g02 + g10 * g12) + I2 * b0 * b2 + md * ox
            m11 += m2 * (g01 * g01 + g11 * g11) + I2 * b1 * b1 + md
            m12 += m2 * (g01 * g02 + g11 * g12) + I2 * b1 * b2
            m22 += m2 * (g02 * g02 + g12 * g12) + I2 * b2 * b2 + md
            if pdot is not None:
                qd = a0 * wt + a1 * vx + a2 * vy
                psid = b0 * wt + b1 * vx + b2 * vy
                # velocity-product accelerations (pddot = 0): D'' = -wt^2 (D - P)
                Ax, Ay = -wt * wt * ox, -wt * wt * oy
                # L1 qdd e_perp(q) + L2 psidd e_perp(psi) = D'' + L1 qd^2 e_q + L2 psid^2 e_psi
                Rx = Ax + L.L1 * qd * qd * cq + L.L2 * psid * psid * fx
                Ry = Ay + L.L1 * qd * qd * sq + L.L2 * psid * psid * fy
                spq = fy * cq - fx * sq  # sin(psi - q)
                qdd = (Rx * fx + Ry * fy) / (L.L1 * spq)
                psidd = -(Rx * cq + Ry * sq) / (L.L2 * spq)
                # link 2 com bias acceleration
                acx = Ax - l * (-psidd * fy - psid * psid * fx)
                acy = Ay - l * (psidd * fx - psid * psid * fy)
                c0 += K * qdd * a0 + I2 * psidd * b0 + m2 * (g00 * acx + g10 * acy) + md * (-oy * Ax + ox * Ay)
                c1 += K * qdd * a1 + I2 * psidd * b1 + m2 * (g01 * acx + g11 * acy) + md * Ax
                c2 += K * qdd * a2 + I2 * psidd * b2 + m2 * (g02 * acx + g12 * acy) + md * Ay
        # handle: com at P + com * (c, s)
        me, ce, Ie = self._ee
        ox, oy = ce * c, ce * s
        m00 += Ie + me * (ox * ox + oy * oy)
        m01 += me * (-oy)
        m02 += me * ox
        m11 += me
        m22 += me
        C = None
        if pdot is not None:
            Ax, Ay = -wt * wt * ox, -wt * wt * oy
            c0 += me * (-oy * Ax + ox * Ay)
            c1 += me * Ax
            c2 += me * Ay
            C = (c0, c1, c2)
        return qs, rows, (m00, m01, m02, m11, m12, m22), C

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
