"""The simulated Munin's physics ("truth"): :class:`SimulatedMunin`.

The plant integrates the complete closed-chain rigid-body dynamics of the mechanism in the
workspace coordinates ``p = (theta, x, y)``,

    M(p) pddot + C(p, pdot) = J(p)^T (tau + tau_fric) + W_ext,

with ``J`` the (4, 3) inverse Jacobian of the actuated joints (``qdot = J pdot``), ``M`` and the
complete Coriolis/centrifugal wrench ``C`` of :class:`munin_cli.model.dynamics.MuninModel`
built from the plant's OWN parameter instance (the profile's body factors applied to the
device file), ``tau`` the four motor torques at the actuated joints, ``tau_fric`` the
friction torques ON the joints (they oppose the motion; see
:mod:`munin_cli.sim.profiles`) and ``W_ext`` the environment's wrench on the handle.

Time stepping (docs/simulator.md): each control period (``device.sample_time``) holds the
four torques (zero-order hold) over an integer number of physics substeps ``h``. A substep is
drift-kick-drift: half a position step with the old velocity, one model evaluation at that
mid pose, a velocity update with viscous friction implicit and dry friction as a set-valued
torque solved exactly by :func:`munin_cli.sim.friction.solve_coupled`, half a position step
with the new velocity. Second order, one model evaluation per substep, stuck joints exactly
stuck. ``integrator="rk4"`` (frictionless profiles only) is classic RK4 with four evaluations.

Decoupled mode (``decoupled=True``): second links and handle removed, four independent joints
``K1_i qddot_i = tau_i + tau_fric_i`` with ``K1_i = joint_inertia + Izz1 + m1 com1^2 +
joint2_mass L1^2`` of the true instance, each limited to ``q0_i +- decoupled_range_rad``
(:class:`SimulationDiverged` when exceeded). There ``p_true``, ``pdot_true`` and ``w_ext_true``
are NaN (3,).

Encoders: :meth:`encoder_counts` is ``floor(q * counts_per_rad + phase)`` as int64 when the
profile quantizes (``phase`` the run's grid phase, 0.5 = rounding to the nearest count), and
the exact (float64) ``q * counts_per_rad`` when it does not, so ``counts / counts_per_rad`` is
always the measured angle (:meth:`q_measured`).

Run-to-run variation (docs/simulator.md): with an integer ``seed`` the plant draws, from one
``numpy`` Generator seeded by it, the run's :class:`munin_cli.sim.profiles.RunVariation`
(encoder grid phase, friction factors, start pose or start joint offsets, in that order) and
then, in blocks of :data:`NOISE_BLOCK` control periods, the amplifier's current noise (one
value per motor per control period, added to the torque as ``torque_per_amp * noise`` while
``amplifier_enabled``; the row is used up whether or not). Magnitudes come from the profile
(all 0 in ``ideal``). ``seed=None`` (the default here) draws nothing: the nominal device, the
profile's values exactly. The engine (and so every protocol), the device factory and the UDP
emulator pass the run's seed.

Compiled path (docs/simulator.md "Compiled path"): with the extension :mod:`munin_cli.fast`
(and ``MUNIN_NO_JIT`` not set) a plant with the semi-implicit integrator and an environment of
data runs each control period in C (``Plant.step``), a transcription of the methods below that
gives the same numbers bit for bit; its state lives there and the properties copy it back on
demand. Where the reference would raise, the control period is run here instead (same state,
same exception) and the plant stays on the reference. The methods below are the reference.
"""

from __future__ import annotations

import math

import numpy as np

from munin_cli.errors import InputError, MuninError
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.kinematics import TWO_PI, AssemblyError
from munin_cli.model.params import Device
from munin_cli.sim.environment import _EPOCH as _env_epoch
from munin_cli.sim.friction import levels, solve_scalar, solve_step
from munin_cli.sim.profiles import RunVariation, TruthProfile

#: control periods of current noise drawn at a time (one (NOISE_BLOCK, 4) standard normal draw)
NOISE_BLOCK = 1024

_NAN3 = np.array([math.nan, math.nan, math.nan])
_ZERO4 = (0.0, 0.0, 0.0, 0.0)
#: beyond these the state is called diverged (inverse-Jacobian entries and speeds)
_JINV_LIMIT = 5e3
_SPEED_LIMIT = (1e3, 1e2, 1e2)  # rad/s, m/s, m/s


class SimulationDiverged(MuninError):
    """The simulated state became non-finite or left the region where the mechanism
    assembles (a leg out of reach, a singular leg, a decoupled joint out of its range)."""

    exit_code = 1


class SimulatedMunin:
    """The simulated Munin (see the module docstring).

    ``step(joint_torque_Nm)`` advances exactly one control period. Ground truth after it:
    ``t_s``, ``p_true`` (3,), ``pdot_true`` (3,), ``pddot_true`` (3,) (mean acceleration of the
    last substep), ``q_true`` (4,), ``qdot_true`` (4,), ``w_ext_true`` (3,) (the environment's
    wrench at the end of the step), ``tau_fric_true`` (4,) (friction torque on each joint
    during the last substep), ``encoder_counts()``, ``q_measured()``, ``kinetic_energy()``,
    ``spring_energy()``, ``energy_flows`` (work done since the start by the motors, the
    environment and friction, accounted the way the integrator applies them).

    Run-to-run variation (module docstring): ``variation`` (the run's draws, a
    :class:`RunVariation`), ``run_profile`` (the profile with this run's friction factors
    applied: the friction the plant really has), ``current_noise_A`` (4,) (the amplifier
    noise of the last control period [A]), ``amplifier_enabled`` (the device adapter sets it:
    no noise current while the drive is off)."""

    def __init__(
        self,
        device: Device,
        profile: TruthProfile,
        *,
        substep_s: float | None = None,
        environment=None,
        decoupled: bool = False,
        p0=(0.0, 0.0, 0.0),
        pdot0=(0.0, 0.0, 0.0),
        q0=None,
        seed: int | None = None,
        integrator: str = "semi-implicit",
        decoupled_range_rad: float = 1.2,
    ):
        if not isinstance(profile, TruthProfile):
            raise InputError(f"simulator: expected a TruthProfile, got {profile!r}")
        self.device = device
        self.profile = profile
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise InputError(f"seed: expected an integer >= 0 or None, got {seed!r}")
        self.seed = None if seed is None else int(seed)
        # the run's draws, in the fixed order of RunVariation.draw; the same generator then
        # gives the current noise
        if self.seed is None:
            self._rng = None
            self.variation = RunVariation.nominal()
        else:
            self._rng = np.random.default_rng(self.seed)
            self.variation = RunVariation.draw(profile, self._rng)
            self._rng_state = self._rng.bit_generator.state
        var = self.variation
        self.run_profile = profile if var.friction_scale == (1.0, 1.0, 1.0, 1.0) else profile.with_dry_friction_scale(var.friction_scale)
        self._noise_std = var.current_noise_A if self._rng is not None else 0.0
        self._noise_on = self._noise_std > 0.0
        self.amplifier_enabled = True
        self._noise_row = _ZERO4
        self._noise_it = iter(())
        self.control_period_s = float(device.sample_time)
        T = self.control_period_s
        if substep_s is None:
            substep_s = T
        try:
            substep_s = float(substep_s)
        except (TypeError, ValueError):
            raise InputError(f"substep_s: expected a number of seconds, got {substep_s!r}") from None
        if not (math.isfinite(substep_s) and substep_s > 0.0):
            raise InputError(f"substep_s: expected a substep > 0 s, got {substep_s!r}")
        n = round(T / substep_s)
        if n < 1 or abs(n * substep_s - T) > 1e-9 * T:
            raise InputError(
                f"substep_s: {substep_s!r} s does not divide the control period {T!r} s "
                "into a whole number of substeps"
            )
        self.n_substeps = int(n)
        self.substep_s = T / n
        if integrator not in ("semi-implicit", "rk4"):
            raise InputError(f"integrator: expected one of semi-implicit, rk4, got {integrator!r}")
        if integrator == "rk4" and profile.has_friction:
            raise InputError(f"integrator rk4: only for a profile without friction, profile {profile.name!r} has friction")
        self.integrator = integrator
        self.environment = environment
        self.decoupled = bool(decoupled)
        self.decoupled_range_rad = float(decoupled_range_rad)

        # the plant's own parameter instance (never the controller's objects)
        self.true_device = profile.true_device(device)
        self.model = MuninModel(self.true_device)
        self._core = self.model._core
        h = self.substep_s
        # the semi-implicit substep solves with Mt = M + h J^T B J (viscous friction implicit)
        self._core_t_model = self.model._shifted(tuple(h * b for b in profile.viscous_Nms_rad)) if any(v > 0.0 for v in profile.viscous_Nms_rad) else self.model
        self._core_t = self._core_t_model._core
        self._legs = self.model._legs
        self._kc = self.model._kc
        self._r = self.model.r
        self.K1 = tuple(L.K1 for L in self._legs)

        s = device.sensing
        self.counts_per_rad = s.encoder_cpr * s.quadrature * device.actuation.gear_ratio / TWO_PI
        self.torque_limit_Nm = device.actuation.torque_limit
        self._torque_per_amp = float(device.actuation.torque_per_amp)
        self._phase = tuple(float(v) for v in var.encoder_phase_counts)

        pr = self.run_profile
        self._cpos = tuple(float(v) for v in pr.coulomb_pos_Nm)
        self._cneg = tuple(float(v) for v in pr.coulomb_neg_Nm)
        self._ratio = tuple(float(v) for v in pr.stribeck_ratio)
        self._vs = tuple(float(v) for v in pr.stribeck_velocity_rad_s)
        self._b = tuple(float(v) for v in pr.viscous_Nms_rad)
        self._dry = any(v > 0.0 for v in self._cpos + self._cneg)
        self._lo_static = tuple(-c * r for c, r in zip(self._cpos, self._ratio))
        self._hi_static = tuple(c * r for c, r in zip(self._cneg, self._ratio))
        self._visc = any(v > 0.0 for v in self._b)
        # per joint: (-F+ Coulomb, F- Coulomb, ratio - 1, Stribeck velocity) for the boxes
        self._stribeck = tuple((-cp, cn, rt - 1.0, vs) for cp, cn, rt, vs in zip(self._cpos, self._cneg, self._ratio, self._vs))
        # joints without dry friction (their box is lo == hi == 0 at every speed: ratio >= 1)
        self._free = tuple(lo == 0.0 and hi == 0.0 for lo, hi in zip(self._lo_static, self._hi_static))

        if self.decoupled:
            if q0 is None:
                q0 = self.model.ik((0.0, 0.0, 0.0))
            #: the start angles as given (the decoupled range is about them) and as placed
            self._q0 = tuple(float(v) for v in np.asarray(q0, dtype=float).reshape(4))
            dq = var.start_joint_offset_rad
            self._q_start = self._q0 if dq == (0.0, 0.0, 0.0, 0.0) else tuple(a + b for a, b in zip(self._q0, dq))
            self._p0 = None
            self._v0 = (0.0, 0.0, 0.0, 0.0)
        else:
            if p0 is None:
                p0 = (0.0, 0.0, 0.0)
            if pdot0 is None:
                pdot0 = (0.0, 0.0, 0.0)
            self._p0 = tuple(float(v) for v in np.asarray(p0, dtype=float).reshape(3))
            dp = var.start_pose_offset
            if dp != (0.0, 0.0, 0.0):  # the handle as placed (a hand, a spring anchor)
                self._p0 = tuple(a + b for a, b in zip(self._p0, dp))
            self._v0 = tuple(float(v) for v in np.asarray(pdot0, dtype=float).reshape(3))
            if q0 is not None:
                raise InputError("simulator: q0 is for decoupled mode; give the pose p0 instead")
        #: the compiled plant (munin_cli.fast) while this plant runs on it, else None
        self._kp = None
        self._stale = False  # the compiled state is ahead of the Python attributes
        self.reset()
        self._attach_compiled()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial state at t = 0 (energy counters zeroed)."""
        self._n = 0  # substeps done
        self._hint = None
        self._a = [0.0, 0.0, 0.0]
        self._a_prev = [0.0, 0.0, 0.0]
        self._fric = [0.0, 0.0, 0.0, 0.0]
        self._work = [0.0, 0.0, 0.0]  # motor, external, friction [J]
        self._w_cache = None
        self._core_key = None
        self._core_val = None
        self._pinv = None
        # the current noise starts again from the same draws (a reset run repeats the run)
        if self._rng is not None:
            self._rng.bit_generator.state = self._rng_state
        self._noise_it = iter(())
        self._noise_row = _ZERO4
        if self.decoupled:
            self._q = list(self._q_start)
            self._qd = list(self._v0)
        else:
            self._p = list(self._p0)
            self._v = list(self._v0)
            self._end_kinematics()
        if self._kp is not None:
            self._push(noise=True)

    def set_state(self, p, pdot=(0.0, 0.0, 0.0)) -> None:
        """Put the handle at pose ``p`` with velocity ``pdot`` (time and counters kept)."""
        if self.decoupled:
            raise InputError("set_state: the plant is in decoupled mode; use set_joint_state")
        if self._stale:
            self._pull()
        self._p = [float(v) for v in p]
        self._v = [float(v) for v in pdot]
        self._hint = None
        self._a = [0.0, 0.0, 0.0]
        self._a_prev = [0.0, 0.0, 0.0]
        self._w_cache = None
        self._core_key = None
        self._end_kinematics()
        if self._kp is not None:
            self._push()

    def set_joint_state(self, q, qdot=(0.0, 0.0, 0.0, 0.0)) -> None:
        """Decoupled mode: put the joints at ``q`` with rates ``qdot``."""
        if not self.decoupled:
            raise InputError("set_joint_state: only in decoupled mode; use set_state")
        if self._stale:
            self._pull()
        self._q = [float(v) for v in q]
        self._qd = [float(v) for v in qdot]
        if self._kp is not None:
            self._push()

    # ------------------------------------------------------------------ stepping
    def step(self, joint_torque_Nm) -> None:
        """Advance one control period holding the four actuated-joint torques [N m]."""
        t0, t1, t2, t3 = joint_torque_Nm
        if self._noise_on:
            # one row of amplifier noise (as joint torques) per control period, used up
            # whether the drive is on or not
            row = next(self._noise_it, None)
            if row is None:
                self._noise_it = it = iter(self._noise_block())
                row = next(it)
            if self.amplifier_enabled:
                self._noise_row = row
                n0, n1, n2, n3 = row
                tau = (float(t0) + n0, float(t1) + n1, float(t2) + n2, float(t3) + n3)
            else:
                self._noise_row = _ZERO4
                tau = (float(t0), float(t1), float(t2), float(t3))
        else:
            tau = (float(t0), float(t1), float(t2), float(t3))
        if not math.isfinite(tau[0] + tau[1] + tau[2] + tau[3]):
            raise SimulationDiverged(f"t = {self.t_s:.4f} s: non-finite joint torque {tau}")
        self._w_cache = None
        if self.decoupled:
            for _ in range(self.n_substeps):
                self._substep_decoupled(tau)
            return
        sub = self._substep_rk4 if self.integrator == "rk4" else self._substep
        p_before = self._p
        for _ in range(self.n_substeps):
            sub(tau)
        if self._p is not p_before:  # the substeps replace the list whenever the pose moves
            self._end_kinematics()
        else:
            self._qd = [0.0, 0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ compiled path
    def _attach_compiled(self) -> None:
        """Run on the compiled plant (:mod:`munin_cli.fast`) when it is available, not switched
        off (``MUNIN_NO_JIT``) and this configuration is one it transcribes: the semi-implicit
        integrator (RK4 stays on the reference) and an environment of data (springs, step /
        ramp / chirp wrenches, hands on waypoints). Same numbers bit for bit either way."""
        from munin_cli import fast

        k = fast.kernels()
        if k is None or self.integrator != "semi-implicit":
            return
        packed = None
        if self.environment is not None:
            packed = fast.pack_environment(self.environment)
            if packed is None:
                return
        cfg = fast.plant_config(self)
        if cfg is None:
            return
        kp = k.Plant(cfg)
        kp.set_env(packed)
        self._env_packed = packed
        self._env_epoch = _env_epoch[0]
        self._noise_arr = None
        self._kp = kp
        self._kstep = kp.step
        self._push(noise=True)
        # the per-tick calls go straight to the compiled ones
        self.step = self._step_compiled
        self.encoder_counts_list = self._counts_compiled

    def __getstate__(self):  # (pickle, copy: the state goes as the reference's, compiled again after)
        if self._stale:
            self._pull()
        d = dict(self.__dict__)
        compiled = d.pop("_kp", None) is not None
        for name in ("_kstep", "step", "encoder_counts_list", "_noise_arr", "_env_packed", "_core", "_core_t"):
            d.pop(name, None)
        d["_kp"] = None
        d["_stale"] = False
        if compiled:
            d["_noise_it"] = self._noise_rows_left()
        d["_compiled"] = compiled
        return d

    def __setstate__(self, d):
        compiled = d.pop("_compiled", False)
        self.__dict__.update(d)
        self._core = self.model._core
        self._core_t = self._core_t_model._core
        if compiled:
            rows = self._noise_it
            self._noise_it = iter(rows)
            self._attach_compiled()
            if self._kp is not None and rows:
                # the rest of the current noise block, as the compiled plant's block
                blk = np.zeros((NOISE_BLOCK, 4))
                blk[NOISE_BLOCK - len(rows):] = rows
                self._noise_arr = blk
                self._kp.set_noise(blk)
                self._kp.set_state({"noise_idx": NOISE_BLOCK - len(rows), "noise_row": self._noise_row})

    def _noise_rows_left(self) -> list:
        if not self._noise_on:
            return []
        idx = self._kp.get_state()["noise_idx"]
        arr = self._noise_arr
        return [] if arr is None or idx >= NOISE_BLOCK else arr[idx:].tolist()

    def _drop_compiled(self) -> None:
        """Back to the reference for good (the Python attributes take the state over)."""
        if self._kp is None:
            return
        if self._stale:
            self._pull()
        self._kp = None
        self._stale = False
        for name in ("step", "encoder_counts_list"):
            self.__dict__.pop(name, None)

    def _pull(self) -> None:
        """The compiled state into the Python attributes (the reference's state)."""
        d = self._kp.get_state()
        if not self.decoupled:
            self._p, self._v, self._a, self._a_prev = d["p"], d["v"], d["a"], d["a_prev"]
            self._core_key = None
            self._core_val = None
            self._pinv = None
        self._fric, self._work, self._q, self._qd, self._n = d["fric"], d["work"], d["q"], d["qd"], d["n"]
        self._hint = d["hint"]
        self._w_cache = d["w"]
        if self._noise_on:
            idx = d["noise_idx"]
            arr = self._noise_arr
            self._noise_it = iter(()) if arr is None or idx >= NOISE_BLOCK else iter(arr[idx:].tolist())
            self._noise_row = d["noise_row"]  # (zeros while the drive was off, as _ZERO4)
        self._stale = False

    def _push(self, noise: bool = False) -> None:
        """The Python attributes into the compiled state (after reset / set_state); ``noise``:
        the noise block starts again (reset)."""
        d = {
            "fric": self._fric, "work": self._work, "q": self._q, "qd": self._qd, "n": self._n,
            "hint": self._hint, "w": self._w_cache,
        }
        if not self.decoupled:
            d.update(p=self._p, v=self._v, a=self._a, a_prev=self._a_prev)
        if noise:
            d.update(noise_idx=NOISE_BLOCK, noise_row=(0.0, 0.0, 0.0, 0.0))
            self._noise_arr = None
        self._kp.set_state(d)
        self._stale = False

    def _env_sync(self) -> None:
        """The environment changed (an anchor moved, a spring added): pack it again (or go
        back to the reference if it no longer is data)."""
        from munin_cli import fast

        self._env_epoch = _env_epoch[0]
        if self.environment is None:
            return
        packed = fast.pack_environment(self.environment)
        if packed is None:
            self._drop_compiled()
            return
        self._env_packed = packed
        self._kp.set_env(packed)

    def _step_compiled(self, joint_torque_Nm) -> None:
        """:meth:`step` on the compiled plant."""
        if _env_epoch[0] != self._env_epoch:
            self._env_sync()
            if self._kp is None:
                return SimulatedMunin.step(self, joint_torque_Nm)
        rc = self._kstep(joint_torque_Nm, self.amplifier_enabled)
        self._stale = True
        if rc:
            self._step_compiled_slow(rc, joint_torque_Nm)

    def _step_compiled_slow(self, rc: int, joint_torque_Nm) -> None:
        while rc == 1:  # the next block of amplifier noise, drawn as the reference draws it
            self._noise_arr = np.ascontiguousarray((self._torque_per_amp * self._noise_std) * self._rng.standard_normal((NOISE_BLOCK, 4)))
            self._kp.set_noise(self._noise_arr)
            rc = self._kstep(joint_torque_Nm, self.amplifier_enabled)
        if rc == 2:
            # where the reference raises (diverged, out of reach, no friction set, ...): it runs
            # this control period from the same state and raises what it always raised; the
            # plant stays on the reference from here
            self._drop_compiled()
            SimulatedMunin.step(self, joint_torque_Nm)

    def _counts_compiled(self) -> list:
        c = self._kp.counts()
        if c is None:
            if self._stale:
                self._pull()
            return SimulatedMunin.encoder_counts_list(self)
        return c

    def _noise_block(self) -> list:
        """The next :data:`NOISE_BLOCK` control periods of amplifier noise, as joint torques
        ``torque_per_amp * current_noise_A * z`` [N m] (rows of 4)."""
        return ((self._torque_per_amp * self._noise_std) * self._rng.standard_normal((NOISE_BLOCK, 4))).tolist()

    def _diverged(self, why: str) -> SimulationDiverged:
        p = getattr(self, "_p", None)
        where = "" if p is None else f" at p = ({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g})"
        return SimulationDiverged(f"simulation diverged at t = {self._n * self.substep_s:.4f} s{where}: {why}")

    def _substep(self, tau) -> None:
        h = self.substep_s
        hh = 0.5 * h
        th, x, y = self._p
        wt, vx, vy = self._v
        pm0, pm1, pm2 = th + hh * wt, x + hh * vx, y + hh * vy
        a = self._a
        moving = wt != 0.0 or vx != 0.0 or vy != 0.0
        # velocity at mid-substep for C: the acceleration extrapolated to t + h/4 from the
        # last two substeps' mean accelerations (at t - h/2 and t - 3h/2)
        # (a substep that starts at rest, e.g. just after stiction stopped the handle, takes 0:
        # C is quadratic in the velocity and the extrapolation across the stop is meaningless)
        if moving:
            a2 = self._a_prev
            vm = (
                wt + hh * (1.75 * a[0] - 0.75 * a2[0]),
                vx + hh * (1.75 * a[1] - 0.75 * a2[1]),
                vy + hh * (1.75 * a[2] - 0.75 * a2[2]),
            )
        else:
            vm = (0.0, 0.0, 0.0)
        env = self.environment
        if env is not None:  # at the mid pose, time and (estimated) velocity
            W0, W1, W2 = env.wrench((self._n + 0.5) * h, (pm0, pm1, pm2), vm)
        else:
            W0 = W1 = W2 = 0.0
        key = (pm0, pm1, pm2, vm)
        if key == self._core_key:  # at rest: the same pose and velocity as the last substep
            rows, m, C = self._core_val
        else:
            try:
                # m is Mt = M + h J^T B J (viscous friction implicit) for the velocity solve
                _q, rows, m, C = self._core_t(pm0, pm1, pm2, vm)
            except AssemblyError as exc:
                raise self._diverged(str(exc)) from None
            self._core_key = key
            self._core_val = (rows, m, C)
            self._pinv = None
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22), (r30, r31, r32) = rows
        t0, t1, t2, t3 = tau
        F0 = W0 - C[0] + r00 * t0 + r10 * t1 + r20 * t2 + r30 * t3
        F1 = W1 - C[1] + r01 * t0 + r11 * t1 + r21 * t2 + r31 * t3
        F2 = W2 - C[2] + r02 * t0 + r12 * t1 + r22 * t2 + r32 * t3
        m00, m01, m02, m11, m12, m22 = m
        b0, b1, b2, b3 = self._b
        # right-hand side M v + h F = Mt v + h (F - J^T B u), u = J v the joint rates
        if moving:
            u0 = r00 * wt + r01 * vx + r02 * vy
            u1 = r10 * wt + r11 * vx + r12 * vy
            u2 = r20 * wt + r21 * vx + r22 * vy
            u3 = r30 * wt + r31 * vx + r32 * vy
            if self._visc:
                e0, e1, e2, e3 = b0 * u0, b1 * u1, b2 * u2, b3 * u3
                F0 -= r00 * e0 + r10 * e1 + r20 * e2 + r30 * e3
                F1 -= r01 * e0 + r11 * e1 + r21 * e2 + r31 * e3
                F2 -= r02 * e0 + r12 * e1 + r22 * e2 + r32 * e3
            R0 = m00 * wt + m01 * vx + m02 * vy + h * F0
            R1 = m01 * wt + m11 * vx + m12 * vy + h * F1
            R2 = m02 * wt + m12 * vx + m22 * vy + h * F2
        else:
            u0 = u1 = u2 = u3 = 0.0
            R0, R1, R2 = h * F0, h * F1, h * F2
        # inverse of the symmetric 3x3 Mt
        c00 = m11 * m22 - m12 * m12
        c01 = m02 * m12 - m01 * m22
        c02 = m01 * m12 - m02 * m11
        c11 = m00 * m22 - m02 * m02
        c12 = m01 * m02 - m00 * m12
        c22 = m00 * m11 - m01 * m01
        det = m00 * c00 + m01 * c01 + m02 * c02
        if not (det > 0.0 and math.isfinite(det)):
            raise self._diverged("mass matrix not positive definite")
        inv = 1.0 / det
        i00, i01, i02, i11, i12, i22 = c00 * inv, c01 * inv, c02 * inv, c11 * inv, c12 * inv, c22 * inv
        n0 = i00 * R0 + i01 * R1 + i02 * R2
        n1 = i01 * R0 + i11 * R1 + i12 * R2
        n2 = i02 * R0 + i12 * R1 + i22 * R2
        g0 = g1 = g2 = g3 = 0.0
        if self._dry:
            # friction boxes from the joint rates at the start of the substep (Stribeck level
            # in the direction of motion, static level otherwise)
            if moving:
                lo = list(self._lo_static)
                hi = list(self._hi_static)
                exp = math.exp
                k = 0
                for u in (u0, u1, u2, u3):
                    if u > 0.0:
                        ncp, _cn, rt1, vs = self._stribeck[k]
                        z = u / vs
                        lo[k] = ncp * (1.0 + rt1 * exp(-z * z))
                    elif u < 0.0:
                        _ncp, cn, rt1, vs = self._stribeck[k]
                        z = u / vs
                        hi[k] = cn * (1.0 + rt1 * exp(-z * z))
                    k += 1
            else:
                lo, hi = self._lo_static, self._hi_static
            try:
                (g0, g1, g2, g3), self._hint, locked, (n0, n1, n2) = solve_step(
                    rows, (i00, i01, i02, i11, i12, i22), (n0, n1, n2), h, lo, hi, (R0, R1, R2), self._hint, self, self._free
                )
            except ArithmeticError as exc:
                raise self._diverged(str(exc)) from None
        if not (abs(n0) < _SPEED_LIMIT[0] and abs(n1) < _SPEED_LIMIT[1] and abs(n2) < _SPEED_LIMIT[2]):
            raise self._diverged(f"velocity ({n0:.3g}, {n1:.3g}, {n2:.3g}) not finite or beyond the speed limit")
        if not moving and n0 == 0.0 and n1 == 0.0 and n2 == 0.0:
            self._fric = [g0, g1, g2, g3]
            self._a_prev = a
            self._a = [0.0, 0.0, 0.0]  # at rest and held: nothing moves, no work
            self._n += 1
            return
        # joint rates at the end of the substep; friction torques (dry + viscous at u+)
        w0 = r00 * n0 + r01 * n1 + r02 * n2
        w1 = r10 * n0 + r11 * n1 + r12 * n2
        w2 = r20 * n0 + r21 * n1 + r22 * n2
        w3 = r30 * n0 + r31 * n1 + r32 * n2
        f0, f1, f2, f3 = g0 - b0 * w0, g1 - b1 * w1, g2 - b2 * w2, g3 - b3 * w3
        self._fric = [f0, f1, f2, f3]
        # work over the substep, as the integrator applies it: constant forces over the
        # displacement h/2 (v + v+), joint displacements h/2 (u + u+)
        q0, q1, q2, q3 = hh * (u0 + w0), hh * (u1 + w1), hh * (u2 + w2), hh * (u3 + w3)
        wk = self._work
        wk[0] += t0 * q0 + t1 * q1 + t2 * q2 + t3 * q3
        if env is not None:
            wk[1] += hh * (W0 * (wt + n0) + W1 * (vx + n1) + W2 * (vy + n2))
        wk[2] += f0 * q0 + f1 * q1 + f2 * q2 + f3 * q3
        ih = 1.0 / h
        self._a_prev = a
        self._a = [(n0 - wt) * ih, (n1 - vx) * ih, (n2 - vy) * ih]
        self._p = [pm0 + hh * n0, pm1 + hh * n1, pm2 + hh * n2]
        self._v = [n0, n1, n2]
        self._n += 1

    def _accel(self, t, p, v, tau):
        env = self.environment
        W = env.wrench(t, p, v) if env is not None else (0.0, 0.0, 0.0)
        try:
            _q, rows, m, C = self._core(p[0], p[1], p[2], v)
        except AssemblyError as exc:
            raise self._diverged(str(exc)) from None
        F = [W[0] - C[0], W[1] - C[1], W[2] - C[2]]
        for i in range(4):
            r = rows[i]
            for k in range(3):
                F[k] += r[k] * tau[i]
        M = np.array([[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]])
        acc = np.linalg.solve(M, np.array(F))
        return acc, W, rows

    def _substep_rk4(self, tau) -> None:
        h = self.substep_s
        t = self._n * h
        p = np.array(self._p)
        v = np.array(self._v)
        a1, W1, r1 = self._accel(t, p, v, tau)
        p2, v2 = p + 0.5 * h * v, v + 0.5 * h * a1
        a2, W2, r2 = self._accel(t + 0.5 * h, p2, v2, tau)
        p3, v3 = p + 0.5 * h * v2, v + 0.5 * h * a2
        a3, W3, r3 = self._accel(t + 0.5 * h, p3, v3, tau)
        p4, v4 = p + h * v3, v + h * a3
        a4, W4, r4 = self._accel(t + h, p4, v4, tau)
        pn = p + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
        vn = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        if not (np.all(np.isfinite(vn)) and np.all(np.abs(vn) < np.array(_SPEED_LIMIT))):
            raise self._diverged("velocity not finite or beyond the speed limit")
        # work: Simpson-weighted power of the stages
        tq = np.array(tau)
        pw_m = [tq @ (np.array(r) @ vv) for r, vv in ((r1, v), (r2, v2), (r3, v3), (r4, v4))]
        pw_e = [np.dot(W, vv) for W, vv in ((W1, v), (W2, v2), (W3, v3), (W4, v4))]
        self._work[0] += h / 6.0 * (pw_m[0] + 2 * pw_m[1] + 2 * pw_m[2] + pw_m[3])
        self._work[1] += h / 6.0 * (pw_e[0] + 2 * pw_e[1] + 2 * pw_e[2] + pw_e[3])
        self._a = [float(a) for a in (vn - v) / h]
        self._p = [float(a) for a in pn]
        self._v = [float(a) for a in vn]
        self._n += 1

    def _substep_decoupled(self, tau) -> None:
        h = self.substep_s
        q, qd, fric, b = self._q, self._qd, self._fric, self._b
        wm = wf = 0.0
        for i in range(4):
            K = self.K1[i]
            u = qd[i]
            den = K + h * b[i]
            u_free = (K * u + h * tau[i]) / den
            if self._dry:
                lo, hi = levels(self._cpos[i], self._cneg[i], self._ratio[i], self._vs[i], u)
                un, g = solve_scalar(u_free, h / den, lo, hi)
            else:
                un, g = u_free, 0.0
            fric[i] = g - b[i] * un
            dq = 0.5 * h * (u + un)
            qn = q[i] + dq
            if not (math.isfinite(qn) and abs(un) < _SPEED_LIMIT[0]):
                raise SimulationDiverged(f"simulation diverged at t = {self._n * h:.4f} s: joint {i + 1} state not finite")
            if abs(qn - self._q0[i]) > self.decoupled_range_rad:
                raise SimulationDiverged(
                    f"t = {(self._n + 1) * h:.4f} s: decoupled joint {i + 1} left its range "
                    f"q0 +- {self.decoupled_range_rad} rad (q = {qn:.4f} rad)"
                )
            wm += tau[i] * dq
            wf += fric[i] * dq
            q[i] = qn
            qd[i] = un
        self._work[0] += wm
        self._work[2] += wf
        self._n += 1

    def _end_kinematics(self) -> None:
        """Actuated angles and rates at the current pose (legs' IK and inverse Jacobian; the
        elbow without trigonometry, as in :meth:`MuninModel._core`)."""
        th, x, y = self._p
        wt, vx, vy = self._v
        if not math.isfinite(th + x + y + wt + vx + vy):
            raise self._diverged("state not finite")
        c, s = math.cos(th), math.sin(th)
        ux, uy = self._r * c, self._r * s
        sqrt, atan2 = math.sqrt, math.atan2
        qs = []
        qd = []
        i = 0
        lim = 1.0 / _JINV_LIMIT
        for side, bx, by, L1, d12, h1, es, _i1, i2, _KM, _K, _hIb, _ml, _L2 in self._kc:
            i += 1
            ox, oy = side * ux, side * uy
            dx, dy = x + ox - bx, y + oy - by
            rho2 = dx * dx + dy * dy
            rho = sqrt(rho2)
            ca = (d12 + rho2) * h1 / rho if rho > 0.0 else 2.0
            if not -1.0 < ca < 1.0:
                raise self._diverged(f"leg {i} out of reach: the mechanism does not assemble there")
            sa = es * sqrt(1.0 - ca * ca)
            ex, ey = dx / rho, dy / rho
            cq = ex * ca - ey * sa
            sq = ey * ca + ex * sa
            fx, fy = (dx - L1 * cq) * i2, (dy - L1 * sq) * i2
            den = dx * fy - dy * fx
            if not (den > lim or den < -lim):
                raise self._diverged(f"leg {i} at a singularity")
            qs.append(atan2(sq, cq))
            qd.append(((ox * fy - oy * fx) * wt + fx * vx + fy * vy) / den)
        self._q = qs
        self._qd = qd

    # ------------------------------------------------------------------ ground truth
    @property
    def t_s(self) -> float:
        if self._stale:
            self._pull()
        return self._n * self.substep_s

    @property
    def p_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return _NAN3.copy() if self.decoupled else np.array(self._p)

    @property
    def pdot_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return _NAN3.copy() if self.decoupled else np.array(self._v)

    @property
    def pddot_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return _NAN3.copy() if self.decoupled else np.array(self._a)

    @property
    def q_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return np.array(self._q)

    @property
    def qdot_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return np.array(self._qd)

    @property
    def current_noise_A(self) -> np.ndarray:
        """The amplifier's noise current in the last control period (4,) [A] (0 while the
        drive was off or without noise)."""
        if self._stale:
            self._pull()
        return np.array(self._noise_row, dtype=float) / self._torque_per_amp

    @property
    def start_state(self) -> np.ndarray:
        """Where the run started: the pose (3,) (coupled) or the joint angles (4,) (decoupled),
        start jitter included."""
        return np.array(self._q_start if self.decoupled else self._p0)

    @property
    def tau_fric_true(self) -> np.ndarray:
        if self._stale:
            self._pull()
        return np.array(self._fric)

    @property
    def w_ext_true(self) -> np.ndarray:
        if self.decoupled:
            return _NAN3.copy()
        if self._kp is not None:
            if _env_epoch[0] != self._env_epoch:
                self._env_sync()
            if self._kp is not None:
                w = self._kp.w_ext()
                if w is not None:
                    return np.array(w)
        if self._stale:
            self._pull()
        if self._w_cache is None:
            env = self.environment
            self._w_cache = (0.0, 0.0, 0.0) if env is None else tuple(env.wrench(self.t_s, tuple(self._p), tuple(self._v)))
        return np.array(self._w_cache)

    @property
    def energy_flows(self) -> dict:
        """Work since the start [J] by the motors, the environment (external wrench) and
        friction (negative: dissipated), summed per substep as the integrator applies them."""
        if self._stale:
            self._pull()
        return {"work_motor_J": self._work[0], "work_external_J": self._work[1], "work_friction_J": self._work[2]}

    def encoder_counts(self) -> np.ndarray:
        """Encoder readings (4,): int64 whole counts ``floor(q * counts_per_rad + phase)``
        when the profile quantizes (``phase``: the run's ``variation.encoder_phase_counts``,
        0.5 without variation, i.e. rounding), else the exact float64 ``q * counts_per_rad``."""
        if self.profile.encoder_quantization:
            return np.array(self.encoder_counts_list(), dtype=np.int64)
        return np.array(self.encoder_counts_list())

    def encoder_counts_list(self) -> list:
        """:meth:`encoder_counts` as a list of Python ints (quantized) or floats."""
        k = self.counts_per_rad
        if self.profile.encoder_quantization:
            floor = math.floor
            q0, q1, q2, q3 = self._q
            f0, f1, f2, f3 = self._phase
            return [floor(q0 * k + f0), floor(q1 * k + f1), floor(q2 * k + f2), floor(q3 * k + f3)]
        return [q * k for q in self._q]

    def q_measured(self) -> np.ndarray:
        """The angles the encoders report [rad]: ``encoder_counts() / counts_per_rad``."""
        return self.encoder_counts() / self.counts_per_rad

    def kinetic_energy(self) -> float:
        """True kinetic energy [J] (the plant's own M(p))."""
        if self._stale:
            self._pull()
        if self.decoupled:
            return sum(0.5 * K * w * w for K, w in zip(self.K1, self._qd))
        return self.model.kinetic_energy(self._p, self._v)

    def spring_energy(self) -> float:
        """Energy stored in the environment's springs [J] (0 in decoupled mode)."""
        if self.decoupled or self.environment is None:
            return 0.0
        if self._stale:
            self._pull()
        return float(self.environment.potential_energy(self._p))

    def torques_from_currents(self, currents_A):
        """Joint torques (4,) [N m] for motor currents [A], with the profile's saturation:
        returns ``(tau, applied_currents, saturated)``."""
        i = np.asarray(currents_A, dtype=float).reshape(4)
        lim = self.device.actuation.current_limit
        sat = bool(np.any(np.abs(i) > lim))
        if self.profile.current_saturation:
            i = np.clip(i, -lim, lim)
        else:
            sat = False
        return i * self.device.actuation.torque_per_amp, i, sat
