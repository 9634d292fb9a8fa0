"""The oscillation detector: a check in every session that stops a rendering going unstable.

The supervisor's limits (speed, workspace) catch a runaway, not an oscillation: a growing
oscillation may stay inside them for seconds, and a limit cycle held up by saturation or
friction (a buzz near the Nyquist frequency: on ``realistic`` Md = 1 kg with KDd = 2000 N s/m
buzzes at about 400 Hz with 1.5 A rms current and 5 um of motion) completes as if all were
well. :class:`OscillationWatch` wraps the session's controller. Thresholds are the device
file's ``[safety]`` keys (defaults and meaning: docs/logs.md, "Safety supervisor limits";
the reasoning and the measured latencies: docs/zwidth.md).

**Within one period: the half-period growth test.** Per axis (theta, x, y) the controller's own
velocity estimate ``pdot_hat`` is cut into half-periods at hysteresis crossings: a half-period
starts when the estimate goes beyond ``+h`` after having been beyond ``-h`` (or the other way
round), ``h`` = ``oscillation_half_speed_m_s`` (x, y; 20 mm/s) or
``oscillation_half_speed_rad_s`` (theta; 1 rad/s), above the encoder's quantization noise
in the estimate. The run stops as soon as the running peak ``|pdot_hat|`` of the half-period in
progress reaches ``oscillation_half_growth`` (1.2) times the peak of the one before, both
half-periods shorter than ``1 / (2 oscillation_min_hz)`` (40 Hz: 12.5 ms; docs/zwidth.md says
why not slower). An unstable loop's
mode grows by ``|z|^(N/2)`` per half-period of ``N`` ticks (1.3 to 4 for the unstable points of
the Z-width map, 4.3 per tick for a Nyquist buzz at Md^-1 KDd = 5000 1/s), so the stop comes
in the second half-period above ``h``: within one period of the oscillation's onset. What a
stable session does not do: a push or a reference step from rest is one large half-period
after noise below ``h`` (no previous peak); a stable rendering's ringing decays from each
half-period to the next; the operator's own back-and-forth motion is slower than 40 Hz; a
reference that moves faster than ``h`` in one tick (a step of the schedule, which puts energy in
on purpose, on any axis) makes the half-periods that started before it no base for a growth.

**Slower or sustained** (the earlier checks, over consecutive windows of
``oscillation_window_s``, 50 ms):

- a buzz: the tick-to-tick change of a commanded current flips sign from one tick to the next
  with a magnitude above ``oscillation_current_step_A`` (0.2 A) on more than half the ticks of
  a window (a limit cycle near Nyquist that saturation holds at a constant amplitude);
- the rms of the actuated joints' speed (from the measured angles) growing by at least
  ``oscillation_growth`` (1.5x) from each window to the next over three windows, above
  ``oscillation_speed_rad_s`` (0.05 rad/s), a joint's speed reversing at least twice in those
  three windows: growth slower than the half-period test sees (a slow swing speeding
  up from its turning point grows as fast but does not reverse: the 0.7 Hz swing of the mass
  test at 6 kg on ``ideal`` was stopped so before);
- a sustained oscillation held up by saturation: in three consecutive windows the commanded
  currents at the current limit for more than half the ticks while a joint's speed reverses
  at least twice per window (each joint's own sign: the fastest joint's sign, followed before,
  flipped whenever another joint moving the other way became the fastest), stays above ``oscillation_speed_rad_s`` and does not
  decay (each window's rms at least 0.8 of the one before).

A stop raises :class:`munin_cli.errors.ControllerStop` with reason ``oscillation``: the session
logs the row, zeroes the currents and ends with exit 1. The checks are scalar float arithmetic
on attributes and preallocated lists; no list, tuple or array is built per tick (the cost per
tick: docs/zwidth.md).

**Compiled path.** With the extension (:mod:`munin_cli.fast`, ``Watch``) and ``MUNIN_NO_JIT``
not set when the watch is built, :meth:`OscillationWatch.step` is bound to the compiled step:
the wrapped controller's step, then :meth:`_watch`'s checks in C with the same operations in
the same order (the same state evolution, stop tick and message: the message is composed here,
by :meth:`_stop`, from the numbers the C code hands over). The state then lives in the compiled
object; :meth:`state_snapshot` (and a copy or pickle) writes it back into the attributes
below first. Inputs that are not plain numbers (lists or tuples of floats, float64 vectors) run
the methods below for that tick with the same state.
"""

from __future__ import annotations

import math

from munin_cli.errors import ControllerStop

_AXIS_NAMES = ("theta", "x", "y")
_AXIS_UNITS = ("rad/s", "m/s", "m/s")

# the stop codes (also those of the compiled ``Watch``)
STOP_HALF, STOP_HELD, STOP_BUZZ, STOP_GROWTH = 1, 2, 3, 4
#: the attributes that make up the detector's state (what :meth:`OscillationWatch.state_snapshot` gives)
STATE = ("_sign", "_peak", "_prev", "_prev_len", "_k0", "_tick", "_mean", "_ref_prev", "_k_step", "_k_free", "_k", "_alt",
         "_has_i", "_has_d", "_pi", "_pd", "_pq", "_v2", "_hist", "_rev_hist", "_jsign", "_jrev", "_n_hist", "_sat", "_held", "_v_prev")


class OscillationWatch:
    """Wraps a session controller (``columns``, ``step``, ``log_values`` pass through)."""

    def __init__(self, controller, limits, sample_time_s: float, current_limit_A: float = math.inf, *, half_period: bool = True):
        self.controller = controller
        self.columns = tuple(getattr(controller, "columns", ()))
        self._step = controller.step
        self.log_values = controller.log_values
        self.n = max(2, int(round(limits.oscillation_window_s / sample_time_s)))
        self.ts = float(sample_time_s)
        self.di_max = float(limits.oscillation_current_step_A)
        self.growth = float(limits.oscillation_growth)
        self.v_min = float(limits.oscillation_speed_rad_s)
        self.i_lim = float(current_limit_A) * (1 - 1e-9)
        # the half-period test: the inner controller's estimator state (None: not an
        # admittance session, the test is off)
        inner = getattr(controller, "controller", None)
        # off too (``half_period=False``) under a scripted broadband wrench (multisine, chirp):
        # its half-periods' peaks differ by 2x and more from one to the next by design, so the
        # test cannot tell them from growth; the window checks stay on
        self._obs = getattr(inner, "observer", None) if inner is not None and half_period else None
        if self._obs is not None and not hasattr(getattr(self._obs, "state", None), "pdot_hat"):
            self._obs = None
        self._ref = getattr(inner, "p_ref", None) if self._obs is not None else None  # the reference, updated in place
        self._ref_prev = [float(v) for v in self._ref] if self._ref is not None else [0.0, 0.0, 0.0]
        self.half_growth = float(limits.oscillation_half_growth)
        self.h = [float(limits.oscillation_half_speed_rad_s), float(limits.oscillation_half_speed_m_s),
                  float(limits.oscillation_half_speed_m_s)]
        self.max_half = max(1, int(0.5 / (float(limits.oscillation_min_hz) * self.ts)))
        self._sign = [0, 0, 0]  # side of the half-period in progress (+1, -1; 0 before the first)
        self._peak = [0.0, 0.0, 0.0]  # its running peak |pdot_hat|
        self._prev = [0.0, 0.0, 0.0]  # the previous half-period's peak (0: none that counts)
        self._prev_len = [0, 0, 0]  # its length in ticks
        self._k0 = [0, 0, 0]  # tick its half-period started
        self._tick = 0
        self._mean = [0.0, 0.0, 0.0]
        self._alpha = min(1.0, 2.0 * math.pi * float(limits.oscillation_min_hz) / 3.0 * self.ts)
        self._k_step = 0  # tick of the last reference step (on any axis)
        self._quiet = int(round(float(limits.oscillation_step_quiet_s) / self.ts))  # ticks after it the test waits
        self._k_free = 0  # first tick a half-period may start and count
        # the window checks
        self._k = 0
        self._alt = 0
        self._has_i = False
        self._has_d = False
        self._pi = [0.0, 0.0, 0.0, 0.0]  # previous commanded currents
        self._pd = [0.0, 0.0, 0.0, 0.0]  # previous tick-to-tick changes
        self._pq = [0.0, 0.0, 0.0, 0.0]  # previous measured angles
        self._v2 = 0.0
        self._hist = [0.0, 0.0, 0.0, 0.0]  # the last four windows' speed rms, oldest first
        self._rev_hist = [0, 0, 0, 0]  # and their reversals (the most of one joint's)
        self._jsign = [0.0, 0.0, 0.0, 0.0]  # each joint's last speed sign (0: none yet)
        self._jrev = [0, 0, 0, 0]  # each joint's reversals in the window in progress
        self._n_hist = 0
        self._sat = 0
        self._held = 0
        self._v_prev = 0.0
        self._kw = None
        self._attach_compiled()

    def __getattr__(self, name):
        if name == "controller":  # (not yet set: a copy being built)
            raise AttributeError(name)
        return getattr(self.controller, name)

    # ------------------------------------------------------------------ compiled step
    def _attach_compiled(self) -> None:
        """Bind ``step`` to the compiled step (:mod:`munin_cli.fast`, ``Watch``) when the
        extension is there and not switched off (read now, at construction); it takes the
        current state from the attributes."""
        import weakref

        from munin_cli import fast

        self.__dict__.pop("step", None)
        self._kw = None
        k = fast.kernels()
        if k is None or type(self) is not OscillationWatch or not all(-2**62 < v < 2**62 for v in (self.n, self.max_half, self._quiet)):
            return  # (the kernel counts ticks in 64-bit integers)
        import numpy as np

        consts = (self.n, self.ts, self.di_max, self.growth, self.v_min, self.i_lim, self.half_growth, self.h[0], self.h[1], self.h[2],
                  self.max_half, self._alpha, self._quiet)
        kw = k.Watch(self._step, self._obs, self._ref, consts, OscillationWatch._watch, OscillationWatch._stop, weakref.ref(self),
                     np.float64, np.ndarray)
        kw.import_()
        self._kw = kw
        self.step = kw.step

    def state_snapshot(self) -> dict:
        """The detector's state (:data:`STATE`: name -> value, lists copied), on either path."""
        if self._kw is not None:
            self._kw.export()
        d = self.__dict__
        return {k: list(d[k]) if isinstance(d[k], list) else d[k] for k in STATE}

    def __getstate__(self):  # (pickle, copy: the compiled step is rebuilt with the same state)
        if self.__dict__.get("_kw") is not None:
            self._kw.export()
        d = dict(self.__dict__)
        d.pop("step", None)
        d["_kw"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        self._attach_compiled()

    # ------------------------------------------------------------------ reference
    def step(self, sample):
        cmd = self._step(sample)
        self._watch(cmd, sample)
        return cmd

    def _watch(self, cmd, sample) -> None:
        """The checks of one tick after the controller's step (the compiled step's reference)."""
        self._tick += 1
        obs = self._obs
        if obs is not None:
            self._half_periods(obs.state.pdot_hat, self._ref)
        self._windows(cmd, sample.q_rad)

    def _stop(self, code: int, i: int, x: float, y: float, n: int) -> None:
        """Raise the stop ``code`` (``STOP_*``) with its numbers: the half-period test's axis
        ``i``, previous and current peaks ``x``, ``y`` and previous half-period's length ``n``;
        the saturated oscillation's speed rms ``x``; the buzz's count ``n``; the speed growth's
        first and last window rms ``x``, ``y``."""
        if code == STOP_HALF:
            f = 1.0 / (2.0 * n * self.ts) if n > 0 else math.nan
            msg = (f"oscillation: the velocity estimate in {_AXIS_NAMES[i]} grew from {x:.3g} to {y:.3g} "
                   f"{_AXIS_UNITS[i]} from one half-period to the next ({n} ticks, about {f:.0f} Hz; limit "
                   f"safety.oscillation_half_growth = {self.half_growth:g}): a growing oscillation, the gains are "
                   "outside the stable range")
        elif code == STOP_HELD:
            msg = (f"oscillation: saturated current with the joints reversing over "
                   f"{3 * self.n * self.ts * 1e3:.0f} ms at {x:.2f} rad/s rms (a sustained oscillation held up by "
                   "saturation; the gains are outside the stable range)")
        elif code == STOP_BUZZ:
            msg = (f"oscillation: a commanded current alternated by more than {self.di_max:g} A "
                   f"from tick to tick on {n} of {self.n} ticks (a buzz near the Nyquist frequency; "
                   "safety.oscillation_current_step_A)")
        else:
            msg = (f"oscillation: the joint speed rms grew {y / x:.1f}x over "
                   f"{3 * self.n * self.ts * 1e3:.0f} ms to {y:.2f} rad/s (limit safety.oscillation_growth = "
                   f"{self.growth:g} per window)")
        raise ControllerStop("oscillation", msg)

    # ------------------------------------------------------------------ half-period growth
    def _half_periods(self, v, ref) -> None:
        k = self._tick
        sign, peak, prev, k0, h = self._sign, self._peak, self._prev, self._k0, self.h
        rp, ts = self._ref_prev, self.ts
        mean, a_m = self._mean, self._alpha
        for i in (0, 1, 2):
            m = mean[i] + a_m * (v[i] - mean[i])  # a slow mean (first order, oscillation_min_hz / 3): a drift is not a half-period
            mean[i] = m
            x = v[i] - m
            hi = h[i]
            if ref is not None:
                r = ref[i]
                if abs(r - rp[i]) > hi * ts and k > 1:  # the reference moved faster than h: a step of the schedule, not the loop
                    self._k_step = k                          # (on the first tick: the session setting its first reference)
                    self._k_free = k + self._quiet
                rp[i] = r
            if x > hi:
                s = 1
            elif x < -hi:
                s = -1
            else:
                s = 0
            if s != 0 and s != sign[i]:
                # a hysteresis crossing closes the half-period in progress
                n = k - k0[i]
                prev[i] = peak[i] if sign[i] != 0 and n <= self.max_half and k0[i] > self._k_step and k0[i] >= self._k_free else 0.0
                self._prev_len[i] = n
                sign[i] = s
                peak[i] = 0.0
                k0[i] = k
            if s != 0 and s == sign[i]:
                a = x if x > 0 else -x
                if a > peak[i]:
                    peak[i] = a
                    p = prev[i]
                    if p > 0.0 and a >= self.half_growth * p and k - k0[i] <= self.max_half:
                        self._stop(STOP_HALF, i, p, a, self._prev_len[i])

    # ------------------------------------------------------------------ window checks
    def _windows(self, c, q) -> None:
        c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
        q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
        pi, pd, pq = self._pi, self._pd, self._pq
        if self._has_i:
            d0, d1, d2, d3 = c0 - pi[0], c1 - pi[1], c2 - pi[2], c3 - pi[3]
            if self._has_d:
                lim = self.di_max
                if ((d0 * pd[0] < 0 and abs(d0) > lim) or (d1 * pd[1] < 0 and abs(d1) > lim) or (d2 * pd[2] < 0 and abs(d2) > lim)
                        or (d3 * pd[3] < 0 and abs(d3) > lim)):
                    self._alt += 1
            pd[0], pd[1], pd[2], pd[3] = d0, d1, d2, d3
            self._has_d = True
            v0, v1, v2, v3 = q0 - pq[0], q1 - pq[1], q2 - pq[2], q3 - pq[3]
            a0, a1, a2, a3 = abs(v0), abs(v1), abs(v2), abs(v3)
            am = a0
            if a1 > am:
                am = a1
            if a2 > am:
                am = a2
            if a3 > am:
                am = a3
            self._v2 += am * am
            # each joint's own reversals (the fastest joint changes from one joint to another
            # that moves the other way: a y motion alternates between joints 2 and 4, which
            # counted as reversals of "the" speed when its sign was followed)
            js, jr = self._jsign, self._jrev
            for j in (0, 1, 2, 3):
                vj = q[j] - pq[j]  # (v0..v3 above, the same operation)
                if vj != 0.0:
                    sg = 1.0 if vj > 0 else -1.0
                    if js[j] and sg != js[j]:
                        jr[j] += 1
                    js[j] = sg
        if max(abs(c0), abs(c1), abs(c2), abs(c3)) >= self.i_lim:
            self._sat += 1
        pi[0], pi[1], pi[2], pi[3] = c0, c1, c2, c3
        pq[0], pq[1], pq[2], pq[3] = q0, q1, q2, q3
        self._has_i = True
        self._k += 1
        if self._k >= self.n:
            self._close_window()

    def _close_window(self) -> None:
        jr = self._jrev
        alt, rev = self._alt, max(jr[0], jr[1], jr[2], jr[3])
        jr[0], jr[1], jr[2], jr[3] = 0, 0, 0, 0
        v = math.sqrt(self._v2 / self.n) / self.ts
        held = self._sat > self.n // 2 and rev >= 2 and v > self.v_min and v >= 0.8 * self._v_prev
        self._held = self._held + 1 if held else 0
        self._v_prev = v
        self._k, self._alt, self._v2, self._sat = 0, 0, 0.0, 0
        if self._held >= 3:
            self._stop(STOP_HELD, 0, v, 0.0, 0)
        if alt > self.n // 2:
            self._stop(STOP_BUZZ, 0, 0.0, 0.0, alt)
        h, rh = self._hist, self._rev_hist
        h[0], h[1], h[2], h[3] = h[1], h[2], h[3], v
        rh[0], rh[1], rh[2], rh[3] = rh[1], rh[2], rh[3], rev
        self._n_hist = min(4, self._n_hist + 1)
        # growth of an oscillation: the speed reverses at least twice in the three windows that
        # grew (a slow motion speeding up from a standstill, e.g. the 0.7 Hz swing of the mass
        # test at 6 kg through zero speed, grows as fast but does not reverse)
        if (self._n_hist == 4 and h[3] > self.v_min and h[0] > 0 and h[1] >= self.growth * h[0] and h[2] >= self.growth * h[1]
                and h[3] >= self.growth * h[2] and rh[1] + rh[2] + rh[3] >= 2):
            self._stop(STOP_GROWTH, 0, h[0], h[3], 0)
