"""Kinematics of the Munin (thesis ch 4-1) with the conventions of the device file.

Pose ``p = (theta, x, y)`` [rad, m, m] is the handle's angle and the midpoint of its two
distal joints ``J13 = (x, y) - r u`` (legs 1, 2) and ``J33 = (x, y) + r u`` (legs 3, 4),
``u = (cos theta, sin theta)``. Leg ``i`` has its actuated joint at ``base``, absolute angle
``q_i`` (CCW from +x), elbow ``E_i = base + L1 (cos q_i, sin q_i)`` and second link of absolute
angle ``psi_i`` from ``E_i`` to its distal joint. The twelve joint coordinates of the thesis
are relative: ``q_r1 = q_r`` (absolute), ``q_r2 = psi_r - q_r``, ``q_r3 = theta - psi_r``, so
that ``q_r1 + q_r2 + q_r3 = theta`` for every leg.

Planar screws: a twist ``(omega, v_x, v_y)`` with ``v`` the velocity of the body point at the
handle centre P, which for the handle is ``pdot``; a wrench ``(tau, F_x, F_y)`` with ``tau``
the moment about P. These are the thesis' 6-vectors reduced to (theta_z, x, y) (eq 5-1's
note), in the frame Psi_P (at P, parallel to the base).

The inverse Jacobian is built row by row from wrenches reciprocal to the passive joints of a
leg (eqs 2-21..2-27, 4-16..4-28); :func:`inverse_jacobian_screw6` is the literal 6-D version
with homogeneous matrices and adjoints, used to check the fast planar one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from munin_cli.model import screw
from munin_cli.model.params import Geometry

TWO_PI = 2.0 * math.pi


class AssemblyError(ValueError):
    """The pose or the joint angles cannot belong to the assembled mechanism. ``key`` names
    the device-file key most likely at fault (e.g. ``geometry.leg2``), when known."""

    def __init__(self, message: str, key: str = "geometry"):
        super().__init__(message)
        self.key = key


def _wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return (a + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class LegIK:
    """One leg's inverse kinematics at a pose (absolute angles, points in the base frame)."""

    q: float  # actuated absolute angle [rad]
    psi: float  # absolute angle of the second link [rad]
    elbow: tuple[float, float]  # E [m]
    distal: tuple[float, float]  # D [m]


def leg_ik(leg, D: tuple[float, float], leg_index: int = 0) -> tuple[float, float, float, float]:
    """Actuated angle q, second-link angle psi and elbow (ex, ey) that put the leg's distal
    joint at ``D`` on the leg's elbow branch. Raises :class:`AssemblyError` out of reach."""
    bx, by = leg.base
    dx = D[0] - bx
    dy = D[1] - by
    rho2 = dx * dx + dy * dy
    rho = math.sqrt(rho2)
    L1, L2 = leg.L1, leg.L2
    if rho <= 0.0:
        raise AssemblyError(f"leg {leg_index + 1}: distal joint on the base joint", f"geometry.leg{leg_index + 1}")
    c = (L1 * L1 + rho2 - L2 * L2) / (2.0 * L1 * rho)
    if not -1.0 < c < 1.0:
        raise AssemblyError(
            f"leg {leg_index + 1}: distal joint {rho:.4f} m from its base, outside reach "
            f"[{abs(L1 - L2):.4f}, {L1 + L2:.4f}] m",
            f"geometry.leg{leg_index + 1}",
        )
    q = _wrap(math.atan2(dy, dx) + leg.elbow_sign * math.acos(c))
    ex = bx + L1 * math.cos(q)
    ey = by + L1 * math.sin(q)
    psi = math.atan2(D[1] - ey, D[0] - ex)
    return q, psi, ex, ey


def distal_points(geom: Geometry, p) -> tuple[tuple[float, float], tuple[float, float]]:
    """``(J13, J33)``: the two distal joints of the handle at pose ``p``."""
    th, x, y = float(p[0]), float(p[1]), float(p[2])
    r = geom.ee_half_length
    ux, uy = r * math.cos(th), r * math.sin(th)
    return (x - ux, y - uy), (x + ux, y + uy)


def ik_legs(geom: Geometry, p) -> tuple[LegIK, LegIK, LegIK, LegIK]:
    """Inverse kinematics of every leg at pose ``p``."""
    DA, DB = distal_points(geom, p)
    out = []
    for i, leg in enumerate(geom.legs):
        D = DA if i < 2 else DB
        q, psi, ex, ey = leg_ik(leg, D, i)
        out.append(LegIK(q=q, psi=psi, elbow=(ex, ey), distal=D))
    return tuple(out)  # type: ignore[return-value]


def ik(geom: Geometry, p) -> np.ndarray:
    """Actuated joint angles ``q_a`` (4,) [rad] at pose ``p`` (eqs 4-3, 4-4)."""
    return np.array([leg.q for leg in ik_legs(geom, p)])


def ik_all(geom: Geometry, p) -> np.ndarray:
    """All twelve joint angles (4, 3) [rad]: rows = legs, columns = joints 1..3 (relative
    angles, eqs 4-3..4-5 with this file's conventions; ``sum(row) == theta`` mod 2 pi)."""
    th = float(p[0])
    rows = []
    for leg in ik_legs(geom, p):
        rows.append([leg.q, _wrap(leg.psi - leg.q), _wrap(th - leg.psi)])
    return np.array(rows)


def _circle_meet(e1, e2, l1: float, l2: float, sign: int, name: str) -> tuple[float, float]:
    """Point D with |D - e1| = l1, |D - e2| = l2 and sign(cross(e2 - e1, D - e1)) = sign."""
    ux = e2[0] - e1[0]
    uy = e2[1] - e1[1]
    d2 = ux * ux + uy * uy
    d = math.sqrt(d2)
    if d <= 0.0:
        raise AssemblyError(f"five-bar {name}: the two elbows coincide")
    a = (l1 * l1 - l2 * l2 + d2) / (2.0 * d)
    h2 = l1 * l1 - a * a
    if not h2 > 0.0:
        raise AssemblyError(
            f"five-bar {name}: elbows {d:.4f} m apart cannot close with second links "
            f"{l1:.4f} m and {l2:.4f} m"
        )
    h = math.sqrt(h2)
    ux /= d
    uy /= d
    return (e1[0] + a * ux - sign * h * uy, e1[1] + a * uy + sign * h * ux)


def fk(geom: Geometry, q_a, *, bar_tolerance_m: float = 2e-3) -> np.ndarray:
    """Closed-form forward kinematics (eqs 4-6..4-15): pose ``p`` (3,) from the four actuated
    angles. The pose is the midpoint of the two distal joints and the angle of the bar
    between them. Raises :class:`AssemblyError` (never NaN) when the angles cannot belong to
    the assembled mechanism: a five-bar that cannot close, or distal joints whose distance
    differs from the handle length by more than ``bar_tolerance_m``."""
    q1, q2, q3, q4 = (float(v) for v in q_a)
    if not all(math.isfinite(v) for v in (q1, q2, q3, q4)):
        raise AssemblyError("actuated angles must be finite")
    legs = geom.legs
    E = []
    for leg, q in zip(legs, (q1, q2, q3, q4)):
        E.append((leg.base[0] + leg.L1 * math.cos(q), leg.base[1] + leg.L1 * math.sin(q)))
    sa, sb = geom.assembly_sign
    DA = _circle_meet(E[0], E[1], legs[0].L2, legs[1].L2, sa, "A (legs 1, 2)")
    DB = _circle_meet(E[2], E[3], legs[2].L2, legs[3].L2, sb, "B (legs 3, 4)")
    bx = DB[0] - DA[0]
    by = DB[1] - DA[1]
    bar = math.sqrt(bx * bx + by * by)
    if abs(bar - 2.0 * geom.ee_half_length) > bar_tolerance_m:
        raise AssemblyError(
            f"distal joints {bar:.4f} m apart, the handle is {2.0 * geom.ee_half_length:.4f} m"
        )
    return np.array([math.atan2(by, bx), 0.5 * (DA[0] + DB[0]), 0.5 * (DA[1] + DB[1])])


# ---------------------------------------------------------------------------- Jacobians
def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def leg_rows(leg, leg_ik_: LegIK, P: tuple[float, float]):
    """Reciprocal-wrench rows of one leg, at handle centre P.

    Returns ``(a1, a2, a3)``: rows (3,) with ``q_r1dot = a1 @ pdot`` etc., each
    ``w / (w @ T_joint)`` for a planar wrench ``w`` reciprocal to the leg's other two joints
    (a pure force along the line through them, eqs 4-20..4-24)."""
    bx, by = leg.base
    ex, ey = leg_ik_.elbow
    dx, dy = leg_ik_.distal
    # joint 1: force along the second link (through E and D), reciprocal to joints 2 and 3
    fx, fy = math.cos(leg_ik_.psi), math.sin(leg_ik_.psi)
    den = _cross(dx - bx, dy - by, fx, fy)  # power of that force on a unit rotation at the base
    tau = _cross(dx - P[0], dy - P[1], fx, fy)
    a1 = (tau / den, fx / den, fy / den)
    # joint 2: force through the base and D, reciprocal to joints 1 and 3
    gx, gy = dx - bx, dy - by
    den = _cross(dx - ex, dy - ey, gx, gy)  # power on a unit rotation about E (at D: (D-E) x g)
    tau = _cross(dx - P[0], dy - P[1], gx, gy)
    a2 = (tau / den, gx / den, gy / den)
    # joint 3: force along the first link (through base and E), reciprocal to joints 1 and 2
    hx, hy = math.cos(leg_ik_.q), math.sin(leg_ik_.q)
    den = _cross(bx - dx, by - dy, hx, hy)  # power on a unit rotation about D (at base)
    tau = _cross(bx - P[0], by - P[1], hx, hy)
    a3 = (tau / den, hx / den, hy / den)
    return a1, a2, a3


def inverse_jacobian(geom: Geometry, p) -> np.ndarray:
    """Inverse Jacobian of the actuated joints (4, 3): ``q_a_dot = Jinv @ pdot`` (eq 4-27)."""
    P = (float(p[1]), float(p[2]))
    rows = [leg_rows(leg, lk, P)[0] for leg, lk in zip(geom.legs, ik_legs(geom, p))]
    return np.array(rows)


def leg_inverse_jacobian(geom: Geometry, p, r: int) -> np.ndarray:
    """Inverse Jacobian of leg ``r`` (0-based) (3, 3): all three joint rates (eq 4-25)."""
    P = (float(p[1]), float(p[2]))
    lk = ik_legs(geom, p)[r]
    return np.array(leg_rows(geom.legs[r], lk, P))


def leg_jacobian(geom: Geometry, p, r: int) -> np.ndarray:
    """Jacobian of leg ``r`` (0-based) (3, 3) from its unit twists at P (eq 4-29):
    ``pdot = J_r @ (q_r1dot, q_r2dot, q_r3dot)``."""
    P = (float(p[1]), float(p[2]))
    lk = ik_legs(geom, p)[r]
    cols = []
    for ax, ay in (geom.legs[r].base, lk.elbow, lk.distal):
        # unit rotation about (ax, ay): velocity of P is z x (P - a)
        cols.append((1.0, -(P[1] - ay), P[0] - ax))
    return np.array(cols).T


def forward_jacobian(geom: Geometry, p, Jinv: np.ndarray | None = None) -> np.ndarray:
    """Forward Jacobian (3, 4), the pseudo-inverse of the inverse Jacobian (eq 2-28, 4-1-4)."""
    if Jinv is None:
        Jinv = inverse_jacobian(geom, p)
    return np.linalg.pinv(Jinv)


def joint_torques_from_wrench(J: np.ndarray, W) -> np.ndarray:
    """Minimum-norm actuated joint torques (4,) producing the wrench ``W`` (3,) at P:
    ``tau = J^T W`` with ``J`` the forward (pseudo-inverse) Jacobian."""
    return J.T @ np.asarray(W, dtype=float)


def wrench_from_joint_torques(Jinv: np.ndarray, tau) -> np.ndarray:
    """Wrench (3,) at P that the actuated torques (4,) exert: ``W = Jinv^T tau``."""
    return Jinv.T @ np.asarray(tau, dtype=float)


def check_pose_assembles(geom: Geometry, p) -> None:
    """Raise :class:`AssemblyError` unless every leg reaches pose ``p`` and the five-bars
    close in the device file's assembly modes there (so FK returns to ``p``)."""
    legs = ik_legs(geom, p)
    for k, (i, j) in enumerate(((0, 1), (2, 3))):
        e1, e2, d = legs[i].elbow, legs[j].elbow, legs[i].distal
        s = _cross(e2[0] - e1[0], e2[1] - e1[1], d[0] - e1[0], d[1] - e1[1])
        if s == 0.0 or (1 if s > 0 else -1) != geom.assembly_sign[k]:
            name = "A (legs 1, 2)" if k == 0 else "B (legs 3, 4)"
            raise AssemblyError(f"five-bar {name} is in the other assembly mode than assembly_sign", "geometry.assembly_sign")
    for i, lk in enumerate(legs):
        # a leg whose two links are aligned is at a singularity of its inverse Jacobian row
        if abs(math.sin(lk.psi - lk.q)) < 1e-3:
            raise AssemblyError(f"leg {i + 1}: links aligned (singular)", f"geometry.leg{i + 1}")


# -------------------------------------------------------- literal 6-D screw version (checks)
def inverse_jacobian_screw6(geom: Geometry, p) -> np.ndarray:
    """The actuated inverse Jacobian built literally as in eqs 4-16..4-28: 6-D unit twists
    transformed with adjoints into the base frame, wrenches reciprocal to the passive joints
    (a unit force along x of a frame placed on the line, eq 4-20) transformed with transposed
    adjoints, rows ``(W T)^-1 W`` and the map ``T^B = Ad(H_P^B) T^P`` to the handle frame.
    Returns (4, 3) in (theta, x, y) columns, like :func:`inverse_jacobian`."""
    Ad_PB = screw.adjoint(screw.planar_h(0.0, float(p[1]), float(p[2])))
    rows = []
    for leg, lk in zip(geom.legs, ik_legs(geom, p)):
        H_J1_B = screw.planar_h(lk.q, *leg.base)  # joint 1 frame, rotated with link 1
        T1_B = screw.twist_change_frame(H_J1_B, np.array([0, 0, 1.0, 0, 0, 0]))
        # wrench: unit force along x of the frame at E aligned with link 2 (L_{r,2})
        H_L2_B = screw.planar_h(lk.psi, *lk.elbow)
        W_B = screw.wrench_change_frame(screw.h_inverse(H_L2_B), screw.force_along_x_wrench())
        row6 = (W_B @ Ad_PB) / screw.power(W_B, T1_B)
        rows.append([row6[2], row6[3], row6[4]])
    return np.array(rows)


class MeasuredPose:
    """Forward kinematics of the measured angles on the 1 kHz path: the same closed form as
    :func:`fk` (five-bars A and B closed by circle intersection,
    pose = midpoint and angle of the bar) with the leg constants precomputed, on plain floats.
    ``__call__(q) -> (theta, x, y)`` or raises :class:`AssemblyError`. With the compiled
    extension (:mod:`munin_cli.fast`) the call runs its C transcription (the same numbers bit
    for bit; ``MUNIN_NO_JIT=1`` keeps this reference)."""

    def __init__(self, geometry, *, bar_tolerance_m: float = 2e-3):
        legs = geometry.legs
        self._legs = tuple((float(l.base[0]), float(l.base[1]), float(l.L1)) for l in legs)
        self._l2 = tuple(float(l.L2) for l in legs)
        self._sa, self._sb = (int(v) for v in geometry.assembly_sign)
        self._bar = 2.0 * float(geometry.ee_half_length)
        self._tol = float(bar_tolerance_m)
        self._c = None
        from munin_cli import fast

        k = fast.kernels()
        if k is not None:
            # the compiled transcription; where it would raise it calls this reference copy
            ref = object.__new__(MeasuredPose)
            ref.__dict__.update(self.__dict__)
            self._c = k.FK(self._legs, self._l2, float(self._sa), float(self._sb), self._bar, self._tol, ref)

    def __getstate__(self):  # (pickle, copy: the compiled call is rebuilt, not copied)
        d = dict(self.__dict__)
        d["_c"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        from munin_cli import fast

        k = fast.kernels()
        if k is not None:
            ref = object.__new__(MeasuredPose)
            ref.__dict__.update(d)
            self._c = k.FK(self._legs, self._l2, float(self._sa), float(self._sb), self._bar, self._tol, ref)

    @staticmethod
    def _meet(e1x, e1y, e2x, e2y, l1, l2, sign, name):
        ux = e2x - e1x
        uy = e2y - e1y
        d2 = ux * ux + uy * uy
        d = math.sqrt(d2)
        if d <= 0.0:
            raise AssemblyError(f"five-bar {name}: the two elbows coincide")
        a = (l1 * l1 - l2 * l2 + d2) / (2.0 * d)
        h2 = l1 * l1 - a * a
        if not h2 > 0.0:
            raise AssemblyError(f"five-bar {name}: elbows {d:.4f} m apart cannot close with second links {l1:.4f} m and {l2:.4f} m")
        h = math.sqrt(h2)
        ux /= d
        uy /= d
        return e1x + a * ux - sign * h * uy, e1y + a * uy + sign * h * ux

    def __call__(self, q):
        c = self._c
        if c is not None:
            return c(q)
        q1, q2, q3, q4 = q
        cos, sin = math.cos, math.sin
        (b1x, b1y, a1), (b2x, b2y, a2), (b3x, b3y, a3), (b4x, b4y, a4) = self._legs
        l21, l22, l23, l24 = self._l2
        ax, ay = self._meet(b1x + a1 * cos(q1), b1y + a1 * sin(q1), b2x + a2 * cos(q2), b2y + a2 * sin(q2), l21, l22, self._sa, "A (legs 1, 2)")
        bx, by = self._meet(b3x + a3 * cos(q3), b3y + a3 * sin(q3), b4x + a4 * cos(q4), b4y + a4 * sin(q4), l23, l24, self._sb, "B (legs 3, 4)")
        dx = bx - ax
        dy = by - ay
        bar = math.sqrt(dx * dx + dy * dy)
        if abs(bar - self._bar) > self._tol:
            raise AssemblyError(f"distal joints {bar:.4f} m apart, the handle is {self._bar:.4f} m")
        return (math.atan2(dy, dx), 0.5 * (ax + bx), 0.5 * (ay + by))
