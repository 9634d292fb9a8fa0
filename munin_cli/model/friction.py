"""Friction lookup tables of the actuated joints (thesis ch 4-2-2, the red line of fig 4-3).

A :class:`FrictionTable` holds, per actuated joint, the identified points
``(velocity [rad/s], torque [N m])`` and evaluates them with the interpolation the
controller uses for friction compensation.

Sign convention: ``torque(qdot)`` is the torque the motor must *supply* to keep the joint
moving at ``qdot`` against its friction, so it has the sign of ``qdot``; the friction torque
acting on the joint is its negative. A controller compensates friction by *adding*
``torque(qdot)`` to its joint torque command.

Interpolation (per joint, the same in :meth:`FrictionTable.torque`,
:meth:`FrictionTable.torque_joint` and :meth:`FrictionTable.evaluate`):

- Knots are the table's points sorted by velocity, plus the point ``(0, 0)``. Between knots
  the torque is linear in the velocity ("interp1 linear", as a Simulink 1-D lookup table).
- Near zero velocity: the identification drops the points closest to zero (they would make
  the compensation reverse the velocity within one sample, ch 4-2-2), so between the
  innermost negative point ``v_-`` and the innermost positive point ``v_+`` the torque goes
  linearly through ``(0, 0)``: ``torque(0) = 0`` exactly, and for ``0 < v < v_+``,
  ``torque(v) = tau(v_+) * v / v_+``. The compensation therefore never switches sign
  discontinuously, and a joint at rest gets none.
- Beyond the table ends: linear extrapolation with the slope of the outermost interval on
  that side (the viscous slope at high speed), with that slope clipped at zero from below
  so that a noisy last point can never make the torque fall with speed. No clipping of the
  value itself: the controller's current limit does that.

Each identified joint needs at least two points on each side of zero (so the outer slopes
come from measured points, never from the ``(0, 0)`` knot). A joint with no points at all was
not identified: its torque is zero at every velocity (no compensation), and it is left out of
:attr:`FrictionTable.joints`.
"""

from __future__ import annotations

from bisect import bisect_right
from typing import Sequence

import numpy as np

N_JOINTS = 4


class FrictionTable:
    """Per-joint velocity -> torque lookup, 4 actuated joints.

    Build with ``FrictionTable(velocities, torques)``: two sequences of 4 one-dimensional
    arrays (velocities in rad/s, any order, none zero; torques in N m). Read-only after
    construction.
    """

    __slots__ = ("_v", "_t", "_s", "_lo_slope", "_hi_slope", "velocities", "torques", "joints")

    def __init__(self, velocities: Sequence[Sequence[float]], torques: Sequence[Sequence[float]]):
        if len(velocities) != N_JOINTS or len(torques) != N_JOINTS:
            raise ValueError(
                f"expected {N_JOINTS} joints of velocities and torques instead of "
                f"{len(velocities)} and {len(torques)}"
            )
        vs, ts, ss, lo, hi, v_pub, t_pub = [], [], [], [], [], [], []
        for j in range(N_JOINTS):
            v = np.asarray(velocities[j], dtype=float).ravel()
            t = np.asarray(torques[j], dtype=float).ravel()
            if v.shape != t.shape:
                raise ValueError(f"joint {j + 1}: expected as many torques as velocities instead of {t.size} and {v.size}")
            if v.size == 0:  # not identified: zero friction
                v_pub.append(v.copy())
                t_pub.append(t.copy())
                vs.append([0.0])
                ts.append([0.0])
                ss.append([])
                lo.append(0.0)
                hi.append(0.0)
                continue
            if not (np.all(np.isfinite(v)) and np.all(np.isfinite(t))):
                raise ValueError(f"joint {j + 1}: expected finite velocities and torques")
            if np.any(v == 0.0):
                raise ValueError(f"joint {j + 1}: expected no point at zero velocity (the (0, 0) knot is implied)")
            order = np.argsort(v, kind="stable")
            v, t = v[order], t[order]
            if np.any(np.diff(v) == 0.0):
                raise ValueError(f"joint {j + 1}: expected distinct velocities")
            if np.count_nonzero(v < 0) < 2 or np.count_nonzero(v > 0) < 2:
                raise ValueError(
                    f"joint {j + 1}: expected at least two points on each side of zero velocity "
                    f"instead of {np.count_nonzero(v < 0)} negative and {np.count_nonzero(v > 0)} positive"
                )
            v_pub.append(v.copy())
            t_pub.append(t.copy())
            k = int(np.searchsorted(v, 0.0))
            vk = np.concatenate([v[:k], [0.0], v[k:]])
            tk = np.concatenate([t[:k], [0.0], t[k:]])
            slopes = np.diff(tk) / np.diff(vk)
            vs.append([float(x) for x in vk])
            ts.append([float(x) for x in tk])
            ss.append([float(x) for x in slopes])
            lo.append(max(0.0, float(slopes[0])))
            hi.append(max(0.0, float(slopes[-1])))
        for arr in v_pub + t_pub:
            arr.setflags(write=False)
        self._v, self._t, self._s = vs, ts, ss
        self._lo_slope, self._hi_slope = lo, hi
        self.velocities: tuple[np.ndarray, ...] = tuple(v_pub)
        self.torques: tuple[np.ndarray, ...] = tuple(t_pub)
        #: the joints (1-based) the table has points for; the others get zero friction
        self.joints: tuple[int, ...] = tuple(j + 1 for j in range(N_JOINTS) if v_pub[j].size)

    # -- evaluation -------------------------------------------------------------------------
    def torque_joint(self, joint_index: int, qdot_rad_s: float) -> float:
        """Torque [N m] of joint ``joint_index`` (0-based) at one velocity [rad/s]."""
        v = self._v[joint_index]
        x = float(qdot_rad_s)
        i = bisect_right(v, x)
        if i == 0:
            return self._t[joint_index][0] + self._lo_slope[joint_index] * (x - v[0])
        if i == len(v):
            return self._t[joint_index][-1] + self._hi_slope[joint_index] * (x - v[-1])
        return self._t[joint_index][i - 1] + self._s[joint_index][i - 1] * (x - v[i - 1])

    def torque(self, qdot_rad_s, out: np.ndarray | None = None) -> np.ndarray:
        """Torques [N m] (4,) for joint velocities ``qdot_rad_s`` [rad/s] (4,).

        Per-tick path (about 2 us): plain Python bisection over the knots, no temporary
        arrays; pass ``out`` (a float array of shape (4,)) to avoid the one allocation.
        """
        if out is None:
            out = np.empty(N_JOINTS)
        tj = self.torque_joint
        out[0] = tj(0, qdot_rad_s[0])
        out[1] = tj(1, qdot_rad_s[1])
        out[2] = tj(2, qdot_rad_s[2])
        out[3] = tj(3, qdot_rad_s[3])
        return out

    def tick_knots(self, joint_index: int) -> tuple:
        """What :meth:`torque_joint` reads for one joint, as plain floats (knots, torques,
        segment slopes, low and high end slopes): the compiled controller tick
        (:mod:`munin_cli.fast`) copies them once."""
        j = joint_index
        return (tuple(self._v[j]), tuple(self._t[j]), tuple(self._s[j]), float(self._lo_slope[j]), float(self._hi_slope[j]))

    def evaluate(self, joint_index: int, qdot_rad_s) -> np.ndarray:
        """Vectorised :meth:`torque_joint` over an array of velocities (plots, comparisons)."""
        x = np.asarray(qdot_rad_s, dtype=float)
        v = np.asarray(self._v[joint_index])
        t = np.asarray(self._t[joint_index])
        y = np.interp(x, v, t)
        y = np.where(x < v[0], t[0] + self._lo_slope[joint_index] * (x - v[0]), y)
        y = np.where(x > v[-1], t[-1] + self._hi_slope[joint_index] * (x - v[-1]), y)
        return y

    # -- construction helpers -----------------------------------------------------------------
    @classmethod
    def from_frame(cls, frame) -> "FrictionTable":
        """From a long table with columns ``joint`` (1..4), ``velocity_rad_s``, ``torque_Nm``
        and optionally ``kept`` (rows with ``kept`` false are ignored)."""
        if "kept" in frame.columns:
            frame = frame[frame["kept"].astype(bool)]
        vel, tor = [], []
        for j in range(1, N_JOINTS + 1):
            rows = frame[frame["joint"] == j]
            vel.append(rows["velocity_rad_s"].to_numpy(dtype=float))
            tor.append(rows["torque_Nm"].to_numpy(dtype=float))
        return cls(vel, tor)

    def knots(self, joint_index: int) -> tuple[np.ndarray, np.ndarray]:
        """The interpolation knots of one joint, including the implied (0, 0)."""
        return np.array(self._v[joint_index]), np.array(self._t[joint_index])

    def __repr__(self) -> str:
        n = [len(v) for v in self.velocities]
        return f"FrictionTable(points per joint={n})"
