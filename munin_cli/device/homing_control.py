"""Homing as per-tick controllers run by the engine like every other run (docs/hardware.md).

The sequence of :mod:`munin_cli.device.homing` in two logged runs:

1. :class:`LocateController` (plan phase ``locate``): a joint PD moves the handle through a
   small closed loop around the parking pose, from wherever it rests (coarse offsets: the
   handle is assumed at the parking pose), and records the encoder differences every 10
   ticks; then it finishes. Between the two runs, with the motors off, the job solves the
   start pose from those differences (:func:`munin_cli.device.homing.locate_start_pose`).
2. :class:`LegsController` (phase ``legs``): with the located offsets, leg 1..4 in turn: track
   the joint angles of the straight workspace line from the located pose towards the pose
   where the leg's first link is outermost, at ``speed``; at the switch back off by
   ``backoff``, approach again at ``slow_speed`` (the first closed sample gives the exact
   offset), return along the line and settle; finally the four homed angles must describe an
   assembled mechanism (handle length within 1 mm).

Every path is computed when the controller is built, before the motors are enabled (the Munin's
watchdog is 5 ms). A failed check raises :class:`munin_cli.errors.ControllerStop`
(``homing``: the run stops with zero current, exit 1); the end raises
:class:`munin_cli.errors.RunComplete`. Times are counted in ticks (deterministic).
"""

from __future__ import annotations

from munin_cli.device.base import counts_per_rad  # noqa: E402

import math

import numpy as np

from munin_cli.errors import ControllerStop, RunComplete

N = 4


class _Vel:
    """Joint velocities from count differences over a window (no offset needed)."""

    def __init__(self, window: int, ts: float, rad_per_count: float):
        self.w, self.ts, self.rpc = window, ts, rad_per_count
        self.hist: list = []

    def update(self, counts) -> np.ndarray:
        self.hist.append(np.asarray(counts, dtype=float))
        if len(self.hist) > self.w + 1:
            self.hist.pop(0)
        if len(self.hist) < 2:
            return np.zeros(N)
        return (self.hist[-1] - self.hist[0]) * self.rpc / ((len(self.hist) - 1) * self.ts)


def _stop(msg: str):
    return ControllerStop("homing", msg)


class LocateController:
    """Phase 1: the exploring loop (see the module docstring). ``result()``: the start counts,
    the sampled encoder differences [rad] and the counts at the end."""

    columns = tuple(f"q_ref{j}_rad" for j in range(1, N + 1))

    def __init__(self, params, c):
        from munin_cli.device.homing import _loop
        from munin_cli.model.kinematics import ik

        self.ts = float(params.sample_time)
        self.rpc = 1.0 / counts_per_rad(params)
        self.park = np.asarray(c.park_pose, dtype=float)
        self.q_park = ik(params.geometry, self.park)
        self.n_loop = int(round(c.explore_s / self.ts))
        amp = np.asarray(c.explore_amplitude, dtype=float)
        self.q_loop = [ik(params.geometry, self.park + amp * _loop(k / self.n_loop)) for k in range(self.n_loop + 1)]
        self.n_total = self.n_loop + 200
        self.kp, self.kd, self.ilim = float(c.kp_A_per_rad), float(c.kd_A_per_rad_s), float(c.current_limit_A)
        self.vel = _Vel(5, self.ts, self.rpc)
        self.k = 0
        self.counts0 = None
        self.samples: list = []
        self.counts_back = None
        self._vals = (math.nan,) * N

    def step(self, sample):
        counts = np.asarray(sample.counts, dtype=float)
        if self.counts0 is None:
            self.counts0 = counts.copy()
            self.offsets = self.q_park - self.counts0 * self.rpc  # coarse: the handle rests at the parking pose
        if self.k % 10 == 0 and self.k > 0:
            self.samples.append(((counts - self.counts0) * self.rpc).tolist())
        if self.k >= self.n_total:
            self.counts_back = counts.tolist()
            raise RunComplete("located")
        q_ref = self.q_loop[min(self.k, self.n_loop)]
        q = counts * self.rpc + self.offsets
        qd = self.vel.update(counts)
        self.k += 1
        self._vals = tuple(q_ref.tolist())
        return np.clip(self.kp * (q_ref - q) - self.kd * qd, -self.ilim, self.ilim)

    def log_values(self) -> tuple:
        return self._vals

    def result(self) -> dict:
        return {"counts0": list(self.counts0) if self.counts0 is not None else [], "samples": self.samples,
                "counts_back": self.counts_back or []}


class LegsController:
    """Phase 2: the four legs (see the module docstring). ``result()``: offsets, counts at the
    switches, the handle-length residual and the ticks per leg."""

    columns = tuple(f"q_ref{j}_rad" for j in range(1, N + 1)) + ("homing_leg", "homing_phase")
    PHASES = ("approach", "back off", "slow approach", "return", "settle", "done")

    def __init__(self, params, c):
        from munin_cli.device.homing import HomingConfig, _path, switch_poses

        self.params = params
        self.ts = float(params.sample_time)
        self.rpc = 1.0 / counts_per_rad(params)
        self.cfg = HomingConfig(tuple(c.switch_angle_rad), tuple(c.side), c.current_limit_A, c.speed_rad_s, c.slow_speed_rad_s,
                                c.backoff_rad, c.leg_timeout_s)
        self.offsets = np.asarray(c.offsets_rad, dtype=float).copy()
        start = np.asarray(c.park_pose, dtype=float)
        targets = [p for p, _ in switch_poses(params, self.cfg)]
        self.paths = [_path(params, start, t) for t in targets]
        self.steps = [np.max(np.abs(np.diff(pth, axis=0)), axis=1) for pth in self.paths]
        self.kp, self.kd, self.ilim = float(c.kp_A_per_rad), float(c.kd_A_per_rad_s), float(self.cfg.current_limit_A)
        self.max_err, self.max_bar = float(c.max_tracking_error_rad), float(c.max_bar_residual_m)
        self.err_ticks = int(round(0.5 / self.ts))
        self.timeout_ticks = int(round(self.cfg.leg_timeout_s / self.ts))
        self.vel = _Vel(5, self.ts, self.rpc)
        self.leg, self.phase, self.u, self.k_leg, self.k_err, self.settle = 0, 0, 0.0, 0, 0, 0
        self.c_rel = None
        self.exact = np.zeros(N, dtype=bool)
        self.at_switch = np.zeros(N, dtype=np.int64)
        self.legs_ticks: list[int] = []
        self.bar = math.nan
        self._vals = (math.nan,) * (N + 2)

    def _track(self, counts, direction: float, speed: float, name: str):
        leg, path = self.leg, self.paths[self.leg]
        n = len(path)
        step_max = self.steps[leg]
        k = min(n - 2, int(self.u))
        du = speed * self.ts / max(step_max[k], 1e-9)
        u_new = min(float(n - 1), max(0.0, self.u + direction * du))
        k0 = min(n - 2, int(u_new))
        frac = u_new - k0
        q_ref = path[k0] + frac * (path[k0 + 1] - path[k0])
        qd_ref = direction * speed * (path[k0 + 1] - path[k0]) / max(step_max[k0], 1e-9) if u_new != self.u else np.zeros(N)
        self.u = u_new
        q = counts * self.rpc + self.offsets
        qd = self.vel.update(counts)
        err = q_ref - q
        if not self.exact.all():
            from munin_cli.device.homing import bar_residual_m

            bar = bar_residual_m(self.params, q)
            if bar > self.max_bar:
                raise _stop(f"homing: leg {leg + 1} ({name}): the estimated joint angles stopped describing an assembled mechanism "
                            f"(handle length off by {bar * 1e3:.1f} mm): the start pose was not located right, or the device file's "
                            f"geometry is not the mechanism's; check that the handle moves freely and run `munin home` again")
        if float(np.max(np.abs(err))) > self.max_err:
            self.k_err += 1
            if self.k_err > self.err_ticks:
                raise _stop(f"homing: leg {leg + 1} ({name}): the mechanism does not follow the homing path (joint error "
                            f"{float(np.max(np.abs(err))):.2f} rad); is the handle free and was it at the parking pose?")
        else:
            self.k_err = 0
        self._vals = (*q_ref.tolist(), float(leg + 1), float(self.phase))
        return np.clip(self.kp * err + self.kd * (qd_ref - qd), -self.ilim, self.ilim)

    def step(self, sample):
        counts = np.asarray(sample.counts, dtype=float)
        sw = sample.limit_switches
        if self.leg >= N:
            q = counts * self.rpc + self.offsets
            from munin_cli.device.homing import bar_residual_m

            self.bar = bar_residual_m(self.params, q)
            if not self.bar < 1e-3:
                raise _stop(f"homing: the homed angles do not describe an assembled mechanism (handle length off by "
                            f"{self.bar * 1e3:.2f} mm); check the switch angles in the device file")
            raise RunComplete("homed")
        leg = self.leg
        n = len(self.paths[leg])
        self.k_leg += 1
        if self.k_leg > self.timeout_ticks:
            raise _stop(f"homing: leg {leg + 1} took longer than {self.cfg.leg_timeout_s:.0f} s")
        ph = self.PHASES[self.phase]
        if ph == "approach":
            if sw[leg]:
                self.phase, self.c_rel = 1, None
            elif self.u >= n - 1:
                raise _stop(f"homing: leg {leg + 1} reached the end of its path without closing its switch; check the [homing] switch angles")
            else:
                return self._track(counts, +1, self.cfg.speed_rad_s, ph)
        ph = self.PHASES[self.phase]
        if ph == "back off":
            if not sw[leg] and self.c_rel is None:
                self.c_rel = float(counts[leg])
            if self.c_rel is not None and abs(float(counts[leg]) - self.c_rel) * self.rpc >= self.cfg.backoff_rad:
                self.phase = 2
            elif self.u <= 0:
                raise _stop(f"homing: leg {leg + 1}: switch still closed at the parking pose")
            else:
                return self._track(counts, -1, self.cfg.speed_rad_s, ph)
        ph = self.PHASES[self.phase]
        if ph == "slow approach":
            if sw[leg]:
                self.at_switch[leg] = int(counts[leg])
                self.offsets[leg] = self.cfg.switch_angle_rad[leg] - float(counts[leg]) * self.rpc
                self.exact[leg] = True
                self.phase = 3
            elif self.u >= n - 1:
                raise _stop(f"homing: leg {leg + 1} reached the end of its path without closing its switch")
            else:
                return self._track(counts, +1, self.cfg.slow_speed_rad_s, ph)
        ph = self.PHASES[self.phase]
        if ph == "return":
            if self.u > 0:
                return self._track(counts, -1, self.cfg.speed_rad_s, ph)
            self.phase, self.settle = 4, 0
        # settle at the parking pose, then the next leg
        cmd = self._track(counts, 0, 0.0, "settle")
        self.settle += 1
        if self.settle >= 100:
            self.legs_ticks.append(self.k_leg)
            self.leg, self.phase, self.u, self.k_leg, self.k_err = leg + 1, 0, 0.0, 0, 0
        return cmd

    def log_values(self) -> tuple:
        return self._vals

    def result(self) -> dict:
        return {"offsets_rad": self.offsets.tolist(), "counts_at_switch": self.at_switch.tolist(), "bar_residual_m": self.bar,
                "legs_s": [k * self.ts for k in self.legs_ticks], "exact": self.exact.tolist()}
