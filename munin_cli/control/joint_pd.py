"""Joint-space PD controller for friction identification (thesis ch 4-2-2, fig 4-2).

With the second links and the end effector removed, each actuated joint is a single rotating
body. A PD controller per joint tracks a piecewise-linear position reference (constant
velocity segments); the mean control torque over a constant-velocity window is the friction
at that velocity.

The controller only sees the measured joint positions (encoders); it estimates the velocity
by a backward difference followed by a first-order low-pass filter. Per tick::

    qdot_hat = qdot_hat + a * ((q - q_prev) / Ts - qdot_hat),   a = 1 - exp(-2 pi f_c Ts)
    tau      = kp * (q_ref - q) + kd * (qdot_ref - qdot_hat)
    i        = clip(tau / (gear_ratio * torque_constant), -current_limit, current_limit)

There is no friction feed-forward: the friction is what is being measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

N_JOINTS = 4


@dataclass(frozen=True)
class JointReference:
    """Piecewise-linear position references of the 4 joints.

    ``times_s[j]`` (increasing, starting at 0) and ``positions_rad[j]`` are the knots of joint
    j; before the first knot and after the last one the reference holds. The velocity
    reference is the slope of the interval containing t (piecewise constant).
    """

    times_s: tuple[tuple[float, ...], ...]
    positions_rad: tuple[tuple[float, ...], ...]

    def __post_init__(self):
        if len(self.times_s) != N_JOINTS or len(self.positions_rad) != N_JOINTS:
            raise ValueError(f"expected {N_JOINTS} joints of knots")
        for j in range(N_JOINTS):
            t, q = self.times_s[j], self.positions_rad[j]
            if len(t) != len(q) or len(t) < 1:
                raise ValueError(f"joint {j + 1}: expected as many knot times as positions (at least one)")
            if any(b < a for a, b in zip(t, t[1:])):
                raise ValueError(f"joint {j + 1}: expected non-decreasing knot times")

    @property
    def duration_s(self) -> float:
        return max(t[-1] for t in self.times_s)

    def sample(self, sample_time_s: float, n_samples: int) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity references at t_k = k * Ts, k = 0..n-1: two (n, 4) arrays.

        The velocity at t_k is the slope of the interval [t_i, t_{i+1}) that holds t_k,
        so a segment's first sample already has the segment's velocity.
        """
        tk = np.arange(n_samples) * sample_time_s
        q_ref = np.empty((n_samples, N_JOINTS))
        qd_ref = np.zeros((n_samples, N_JOINTS))
        for j in range(N_JOINTS):
            t = np.asarray(self.times_s[j], dtype=float)
            q = np.asarray(self.positions_rad[j], dtype=float)
            q_ref[:, j] = np.interp(tk, t, q)
            if t.size >= 2:
                dt = np.diff(t)
                with np.errstate(divide="ignore", invalid="ignore"):
                    slope = np.where(dt > 0, np.diff(q) / np.where(dt > 0, dt, 1.0), 0.0)
                # small tolerance so that a knot time that is a multiple of Ts in exact
                # arithmetic falls in the interval it starts
                idx = np.searchsorted(t, tk + 1e-9 * sample_time_s, side="right") - 1
                inside = (idx >= 0) & (idx < t.size - 1)
                qd_ref[inside, j] = slope[idx[inside]]
        return q_ref, qd_ref

    @property
    def start_rad(self) -> np.ndarray:
        return np.array([q[0] for q in self.positions_rad])


class JointPD:
    """Per-joint PD on position and velocity references; outputs motor currents [A].

    ``kp`` [N m/rad], ``kd`` [N m s/rad]: scalars or 4 values. The reference is sampled once
    at construction for ``n_samples`` ticks (after the last one it holds). ``step_k(k, q)``
    takes the tick index and the measured positions (4,) and returns the currents (4,);
    ``step(sample)`` / ``columns`` / ``log_values()`` make it a session controller.
    After each step, ``q_ref``, ``qdot_ref``, ``qdot_hat``, ``tau_cmd`` and ``current`` hold
    that tick's values (arrays of shape (4,), overwritten every tick).

    On the first tick the velocity estimate starts at zero. If the measured start position
    differs from the reference's start (hardware: the links are wherever the operator left
    them), the reference is shifted by a lead-in that decays linearly from
    ``q_measured - q_start`` to zero over ``lead_in_s`` seconds, so the PD moves the joints
    to the start smoothly instead of jumping.
    """

    def __init__(
        self,
        reference: JointReference,
        *,
        kp: float | Sequence[float],
        kd: float | Sequence[float],
        torque_per_amp: float,
        current_limit: float,
        sample_time_s: float,
        velocity_filter_hz: float,
        n_samples: int | None = None,
        lead_in_s: float = 0.0,
        max_lag_rad: float | None = None,
        max_lag_s: float = 0.2,
    ):
        if sample_time_s <= 0 or torque_per_amp <= 0 or current_limit <= 0 or velocity_filter_hz <= 0:
            raise ValueError("expected positive sample time, torque per amp, current limit and filter frequency")
        self.kp = np.broadcast_to(np.asarray(kp, dtype=float), (N_JOINTS,)).copy()
        self.kd = np.broadcast_to(np.asarray(kd, dtype=float), (N_JOINTS,)).copy()
        if np.any(self.kp <= 0) or np.any(self.kd < 0):
            raise ValueError(f"expected kp > 0 and kd >= 0 instead of kp={self.kp}, kd={self.kd}")
        self.ts = float(sample_time_s)
        self.torque_per_amp = float(torque_per_amp)
        self.current_limit = float(current_limit)
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * velocity_filter_hz * self.ts)
        if n_samples is None:
            n_samples = int(round(reference.duration_s / self.ts)) + 1
        self.n_samples = int(n_samples)
        self._q_ref_tab, self._qd_ref_tab = reference.sample(self.ts, self.n_samples)
        self.q_start = reference.start_rad
        self.lead_in_ticks = max(0, int(round(lead_in_s / self.ts)))
        # the tracking check: a joint that lags its reference by more than max_lag_rad for
        # max_lag_s stops the run (ControllerStop "tracking"): a joint that cannot follow
        # (the second links still on, a blocked joint) is driven at full current otherwise
        self.max_lag_rad = None if max_lag_rad is None else float(max_lag_rad)
        self.max_lag_s = float(max_lag_s)
        if self.max_lag_rad is not None and not (self.max_lag_rad > 0 and self.max_lag_s > 0):
            raise ValueError(f"expected max_lag_rad > 0 and max_lag_s > 0 instead of {max_lag_rad}, {max_lag_s}")
        self._lag_ticks = 0 if self.max_lag_rad is None else max(1, int(round(self.max_lag_s / self.ts)))
        self._fast = self._compiled()
        self.reset()

    def _compiled(self):
        """The compiled :meth:`step_k` (``munin_cli.fast``, ``JointPD``: the same operations
        in the same order on the same tables), or None for the plain-Python reference
        (``MUNIN_NO_JIT``, or no extension). The kernel then holds the tick's state."""
        from munin_cli import fast

        k = fast.kernels()
        if k is None:
            return None
        return k.JointPD(self._q_ref_tab, self._qd_ref_tab, self.kp.tolist(), self.kd.tolist(),
                         np.asarray(self.q_start, dtype=float).tolist(), self.alpha, self.ts, self.torque_per_amp,
                         self.current_limit, self.lead_in_ticks, self.max_lag_rad if self._lag_ticks else 0.0, self._lag_ticks)

    def reset(self) -> None:
        self._tick = 0
        self._lag_n = 0
        if self._fast is not None:
            self._fast.reset()
        self._q_prev = None
        self._offset = np.zeros(N_JOINTS)
        self._q_ref = np.zeros(N_JOINTS)
        self._qdot_ref = np.zeros(N_JOINTS)
        self._qdot_hat = np.zeros(N_JOINTS)
        self._tau_cmd = np.zeros(N_JOINTS)
        self._current = np.zeros(N_JOINTS)

    # the last tick's values (arrays of shape (4,)): the reference's, or the kernel's
    def _value(self, i: int, name: str) -> np.ndarray:
        if self._fast is not None:
            return np.array(self._fast.values()[i])
        return getattr(self, name)

    q_ref = property(lambda self: self._value(0, "_q_ref"))
    qdot_ref = property(lambda self: self._value(1, "_qdot_ref"))
    qdot_hat = property(lambda self: self._value(2, "_qdot_hat"))
    tau_cmd = property(lambda self: self._value(3, "_tau_cmd"))
    current = property(lambda self: self._value(4, "_current"))

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(q_ref, qdot_ref) at tick k without the lead-in; holds after the last tick."""
        k = min(max(int(k), 0), self.n_samples - 1)
        return self._q_ref_tab[k], self._qd_ref_tab[k]

    # -- session controller protocol (munin_cli.session.Controller) ------------------------
    columns: tuple[str, ...] = tuple(
        [f"q_ref{j}_rad" for j in range(1, N_JOINTS + 1)]
        + [f"qdot_ref{j}_rad_s" for j in range(1, N_JOINTS + 1)]
        + [f"qdot_hat{j}_rad_s" for j in range(1, N_JOINTS + 1)]
        + [f"tau_cmd{j}_Nm" for j in range(1, N_JOINTS + 1)]
    )

    def step(self, sample) -> np.ndarray:
        """One session tick: the tick index is the number of earlier calls since
        :meth:`reset`; reads only ``sample.q_rad``."""
        k = self._tick
        self._tick = k + 1
        f = self._fast
        if f is not None:
            cur = f.step_k(k, sample.q_rad)  # a list of 4 floats (the session takes either)
            if cur is None:  # the tracking check tripped (the state is the reference's)
                raise self._lag_stop(*f.lag())
            return cur
        return self._step_k(k, sample.q_rad)

    def log_values(self) -> tuple:
        f = self._fast
        if f is not None:
            return f.log_values()
        return (*self._q_ref.tolist(), *self._qdot_ref.tolist(), *self._qdot_hat.tolist(), *self._tau_cmd.tolist())

    # -- pure step ----------------------------------------------------------------------------
    def step_k(self, k: int, q_rad) -> np.ndarray:
        """Currents [A] (4,) at tick ``k`` for measured positions ``q_rad`` (4,)."""
        f = self._fast
        if f is not None:
            cur = f.step_k(k, q_rad)
            if cur is None:
                raise self._lag_stop(*f.lag())
            return np.array(cur)
        return self._step_k(k, q_rad)

    def _lag_stop(self, joint: int, lag_rad: float):
        from munin_cli.errors import ControllerStop

        return ControllerStop("tracking", (
            f"joint {joint + 1} lagged its reference by more than {self.max_lag_rad:g} rad for {self.max_lag_s:g} s "
            f"({lag_rad:.3f} rad now): it cannot follow; on the device, check that the second links are removed and nothing "
            "blocks the joint"))

    def _step_k(self, k: int, q_rad) -> np.ndarray:
        """The reference of :meth:`step_k` (numpy on the 4 joints)."""
        q = np.asarray(q_rad, dtype=float)
        if self._q_prev is None:
            self._q_prev = q.copy()
            if self.lead_in_ticks > 0:
                self._offset = q - self.q_start
        kk = k if k < self.n_samples else self.n_samples - 1
        q_ref = self._q_ref_tab[kk]
        qd_ref = self._qd_ref_tab[kk]
        if self.lead_in_ticks > 0 and k < self.lead_in_ticks:
            w = 1.0 - k / self.lead_in_ticks
            q_ref = q_ref + w * self._offset
            qd_ref = qd_ref - self._offset / (self.lead_in_ticks * self.ts)
        qd_raw = (q - self._q_prev) / self.ts
        self._qdot_hat += self.alpha * (qd_raw - self._qdot_hat)
        self._q_prev[:] = q
        tau = self.kp * (q_ref - q) + self.kd * (qd_ref - self._qdot_hat)
        self._q_ref = np.array(q_ref)
        self._qdot_ref = np.array(qd_ref)
        self._tau_cmd = tau
        self._current = np.clip(tau / self.torque_per_amp, -self.current_limit, self.current_limit)
        if self._lag_ticks:
            lag = np.abs(q_ref - q)
            worst = lag.max()
            if worst > self.max_lag_rad:
                self._lag_n += 1
                if self._lag_n >= self._lag_ticks:
                    raise self._lag_stop(int(np.argmax(lag)), float(worst))
            else:
                self._lag_n = 0
        return self._current
