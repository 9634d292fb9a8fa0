"""The oscillation detector: a check in every session that stops a rendering going unstable.

The supervisor's limits (speed, workspace) catch a runaway, not an oscillation: a growing
oscillation may stay inside them for seconds, and a limit cycle held up by saturation or
friction (a buzz near the Nyquist frequency: on ``realistic`` Md = 1 kg with KDd = 2000 N s/m
buzzes at about 400 Hz with 1.5 A rms current and 5 um of motion) completes as if all were
well. :class:`OscillationWatch` wraps the session's controller and looks, over consecutive
windows of ``oscillation_window_s`` (device file ``[safety]``, default 50 ms), at

- a buzz: the tick-to-tick change of a commanded current flips sign from one tick to the next
  with a magnitude above ``oscillation_current_step_A`` (0.2 A) on more than half the ticks of
  a window (smooth commands, even large ones, change by milliamperes per tick; a reference step
  is one jump, not an alternation);
- the rms of the actuated joints' speed (from the measured angles): growing by at least
  ``oscillation_growth`` (1.5x) from each window to the next over three windows, above
  ``oscillation_speed_rad_s`` (0.05 rad/s), the run stops (a push by the operator starts a
  motion that grows for one window, not three);
- a sustained oscillation held up by saturation: in three consecutive windows the commanded
  currents at the current limit for more than half the ticks while the fastest joint's speed
  reverses at least twice per window, stays above ``oscillation_speed_rad_s`` and does not
  decay (each window's rms at least 0.8 of the one before): a stable rendering's transient
  (a stiff, lightly damped step that saturates) decays within a few windows; an unstable one
  that hits the current limit stops growing and would go on forever.

A stop raises :class:`munin_cli.errors.ControllerStop` with reason ``oscillation``: the session
logs the row, zeroes the currents and ends with exit 1. The checks cost a few float operations
per tick.
"""

from __future__ import annotations

import math

from munin_cli.errors import ControllerStop


class OscillationWatch:
    """Wraps a session controller (``columns``, ``step``, ``log_values`` pass through)."""

    def __init__(self, controller, limits, sample_time_s: float, current_limit_A: float = math.inf):
        self.controller = controller
        self.columns = tuple(getattr(controller, "columns", ()))
        self._step = controller.step
        self.log_values = controller.log_values
        self.n = max(2, int(round(limits.oscillation_window_s / sample_time_s)))
        self.ts = float(sample_time_s)
        self.di_max = float(limits.oscillation_current_step_A)
        self.growth = float(limits.oscillation_growth)
        self.v_min = float(limits.oscillation_speed_rad_s)
        self._prev_i = None
        self._prev_q = None
        self._k = 0
        self._alt = 0
        self._prev_d = None
        self._v2 = 0.0
        self._hist: list[float] = []
        self.i_lim = float(current_limit_A) * (1 - 1e-9)
        self._sat = 0
        self._rev = 0
        self._sign = 0.0
        self._held = 0
        self._v_prev = 0.0

    def __getattr__(self, name):
        return getattr(self.controller, name)

    def step(self, sample):
        cmd = self._step(sample)
        c = cmd.tolist() if hasattr(cmd, "tolist") else list(cmd)
        q = sample.q_rad
        q0, q1, q2, q3 = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        pi, pq = self._prev_i, self._prev_q
        if pi is not None:
            d0, d1, d2, d3 = c[0] - pi[0], c[1] - pi[1], c[2] - pi[2], c[3] - pi[3]
            pd = self._prev_d
            if pd is not None:
                lim = self.di_max
                if ((d0 * pd[0] < 0 and abs(d0) > lim) or (d1 * pd[1] < 0 and abs(d1) > lim) or (d2 * pd[2] < 0 and abs(d2) > lim)
                        or (d3 * pd[3] < 0 and abs(d3) > lim)):
                    self._alt += 1
            self._prev_d = (d0, d1, d2, d3)
            v0, v1, v2, v3 = q0 - pq[0], q1 - pq[1], q2 - pq[2], q3 - pq[3]
            self._v2 += max(v0 * v0, v1 * v1, v2 * v2, v3 * v3) / (self.ts * self.ts)
            vm = v0 if abs(v0) >= max(abs(v1), abs(v2), abs(v3)) else v1 if abs(v1) >= max(abs(v2), abs(v3)) else v2 if abs(v2) >= abs(v3) else v3
            if vm != 0.0:
                sg = 1.0 if vm > 0 else -1.0
                if self._sign and sg != self._sign:
                    self._rev += 1
                self._sign = sg
        if max(abs(c[0]), abs(c[1]), abs(c[2]), abs(c[3])) >= self.i_lim:
            self._sat += 1
        self._prev_i, self._prev_q = c, (q0, q1, q2, q3)
        self._k += 1
        if self._k >= self.n:
            alt = self._alt
            v = math.sqrt(self._v2 / self.n)
            held = self._sat > self.n // 2 and self._rev >= 2 and v > self.v_min and v >= 0.8 * self._v_prev
            self._held = self._held + 1 if held else 0
            self._v_prev = v
            self._k, self._alt, self._v2, self._sat, self._rev = 0, 0, 0.0, 0, 0
            if self._held >= 3:
                raise ControllerStop("oscillation", f"oscillation: saturated current with the joints reversing over "
                                     f"{3 * self.n * self.ts * 1e3:.0f} ms at {v:.2f} rad/s rms (a sustained oscillation held up by "
                                     "saturation; the gains are outside the stable range)")
            if alt > self.n // 2:
                raise ControllerStop("oscillation", f"oscillation: a commanded current alternated by more than {self.di_max:g} A "
                                     f"from tick to tick on {alt} of {self.n} ticks (a buzz near the Nyquist frequency; "
                                     "safety.oscillation_current_step_A)")
            h = self._hist
            h.append(v)
            if len(h) > 4:
                h.pop(0)
            if len(h) == 4 and h[-1] > self.v_min and all(b >= self.growth * a and a > 0 for a, b in zip(h, h[1:])):
                raise ControllerStop("oscillation", f"oscillation: the joint speed rms grew {h[-1] / h[0]:.1f}x over "
                                     f"{3 * self.n * self.ts * 1e3:.0f} ms to {h[-1]:.2f} rad/s (limit safety.oscillation_growth = "
                                     f"{self.growth:g} per window)")
        return cmd
