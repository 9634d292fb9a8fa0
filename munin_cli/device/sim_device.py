"""The simulated Munin behind the device interface (lockstep).

:class:`SimDevice` wraps a plant (normally :class:`munin_cli.sim.plant.SimulatedMunin`, built
by :func:`open_sim_device`) and behaves like the hardware as seen through
:class:`munin_cli.device.base.HapticDevice`:

- ``command(currents_A)`` clips the currents to the device file's ``current_limit``, forces
  them to zero when the motors are not enabled, applies the joint torques
  ``tau = gear_ratio * torque_constant * i`` for one control period (zero-order hold) and
  advances the simulation by exactly one ``sample_time``;
- ``read()`` returns the state at the current simulation time without advancing: the plant's
  encoder counts (quantized when the profile says so), the status flags and the ground truth
  (:class:`SimTruth`), which only logs and tests may use;
- a :class:`munin_cli.sim.plant.SimulationDiverged` inside ``command()`` latches ``fault``,
  disables the motors and is re-raised; further commands apply zero current and do not
  advance the (broken) simulation;
- ``inject_estop()`` / ``inject_fault()`` let tests exercise the safety paths;
- the applied currents it reports (``CommandResult.applied_A``, the log's ``i1_A`` ..
  ``i4_A``) are the set points the drive applied (clipped, zero while disabled); the
  amplifier's current noise of a profile with run-to-run variation is inside the plant, added
  to the torque while the motors are enabled (the adapter keeps the plant's
  ``amplifier_enabled`` in step with ``enabled``), and is not in the reported currents, as a
  real drive does not report its own error.

The plant contract used here: ``step(joint_torque_Nm (4,))``, properties ``t_s``,
``p_true``, ``pdot_true``, ``q_true``, ``qdot_true``, ``w_ext_true``, ``tau_fric_true`` and
``encoder_counts()`` (int64 (4,)). In decoupled mode the plant has no pose (``p_true`` NaN or
missing).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from munin_cli.device.base import (
    ESTOP_NEXT_STEP,
    CommandResult,
    DeviceClosed,
    DeviceFault,
    HapticDevice,
    Sample,
    status_of,
)
from munin_cli.errors import InputError, MuninError
from munin_cli.limits import check_seed
from munin_cli.model.params import Device as DeviceParams
from munin_cli.sim.environment import _EPOCH as _env_epoch

#: ground-truth log columns, in the order of :attr:`SimTruth.values`
TRUTH_COLUMNS: tuple[str, ...] = (
    "p_true_theta_rad",
    "p_true_x_m",
    "p_true_y_m",
    "pdot_true_theta_rad_s",
    "pdot_true_x_m_s",
    "pdot_true_y_m_s",
    "w_ext_true_theta_Nm",
    "w_ext_true_x_N",
    "w_ext_true_y_N",
    "tau_fric_true1_Nm",
    "tau_fric_true2_Nm",
    "tau_fric_true3_Nm",
    "tau_fric_true4_Nm",
    "q_true1_rad",
    "q_true2_rad",
    "q_true3_rad",
    "q_true4_rad",
    "qdot_true1_rad_s",
    "qdot_true2_rad_s",
    "qdot_true3_rad_s",
    "qdot_true4_rad_s",
)

_NAN3 = (math.nan, math.nan, math.nan)
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO4 = np.zeros(4)
_NO_SWITCHES = (False, False, False, False)


class SimTruth:
    """Ground truth at one instant, as one flat tuple ``values`` in :data:`TRUTH_COLUMNS`
    order (true pose [rad, m, m], velocity [rad/s, m/s, m/s], external wrench on the handle
    [N m, N, N], friction torque per actuated joint [N m], actuated angles [rad] and rates
    [rad/s]). The array properties are views for tests and analysis."""

    __slots__ = ("t_s", "values")

    def __init__(self, t_s: float, values: tuple):
        self.t_s = t_s
        self.values = values

    @property
    def p(self) -> np.ndarray:
        return np.array(self.values[0:3])

    @property
    def pdot(self) -> np.ndarray:
        return np.array(self.values[3:6])

    @property
    def w_ext(self) -> np.ndarray:
        return np.array(self.values[6:9])

    @property
    def tau_fric(self) -> np.ndarray:
        return np.array(self.values[9:13])

    @property
    def q(self) -> np.ndarray:
        return np.array(self.values[13:17])

    @property
    def qdot(self) -> np.ndarray:
        return np.array(self.values[17:21])


def _vec3(plant, name: str) -> tuple:
    v = getattr(plant, name, None)
    if v is None:
        return _NAN3
    return tuple(np.asarray(v, dtype=float).tolist())


def _is_simulated_munin(plant) -> bool:
    try:
        from munin_cli.sim.plant import SimulatedMunin
    except ImportError:  # pragma: no cover
        return False
    return type(plant) is SimulatedMunin and all(hasattr(plant, a) for a in ("_fric", "_q", "_qd", "environment"))


class SimDevice(HapticDevice):
    """A plant behind the device interface, lockstep (see the module docstring)."""

    lockstep = True
    has_truth = True

    def __init__(
        self,
        params: DeviceParams,
        plant: Any,
        *,
        decoupled: bool = False,
        environment: Any = None,
        limit_switch_angles_rad: Sequence[float] | None = None,
        limit_switch_sides: Sequence[int] | None = None,
        description: dict | None = None,
    ):
        super().__init__(params)
        self.plant = plant
        self.environment = environment
        self.decoupled = bool(decoupled)
        #: what was simulated (profile, seed, substep, ...) for the run's provenance
        self.description = dict(description or {})
        self._enabled = False
        self._estop = False
        self._fault = False
        self._closed = False
        self._applied = _ZERO4
        self._applied_list = [0.0, 0.0, 0.0, 0.0]
        if (limit_switch_angles_rad is None) != (limit_switch_sides is None):
            raise InputError("limit switches: give both the angles and the sides, or neither")
        if limit_switch_angles_rad is not None:
            ang = [float(a) for a in limit_switch_angles_rad]
            sides = [int(s) for s in limit_switch_sides]  # type: ignore[union-attr]
            if len(ang) != 4 or len(sides) != 4 or any(s not in (1, -1) for s in sides):
                raise InputError("limit switches: expected 4 angles [rad] and 4 sides (+1 or -1)")
            self._switches = tuple(zip(ang, sides))
        else:
            self._switches = None
        self.diverged: BaseException | None = None
        self._fast_truth = _is_simulated_munin(plant)
        self._set_amplifier(False)
        prof = getattr(plant, "profile", None)
        # without encoder quantization (the ideal profile) the angles are exact and the logged
        # counts are the nearest whole counts: int64 in every profile
        self._exact = not bool(getattr(prof, "encoder_quantization", True))
        #: the Status of every (enabled, estop, fault) combination (read() looks it up)
        self._status_table = {(e, s, f): status_of(e, s, f, False) for e in (False, True) for s in (False, True) for f in (False, True)}
        # the compiled plant (munin_cli.fast) reads counts, angles and truth in one call into
        # these two buffers (copied into each Sample)
        self._cbuf = np.zeros(4, dtype=np.int64)
        self._qbuf = np.zeros(4)
        self._abuf = np.zeros(4)
        if self._fast_truth and plant._kp is not None:
            self._bind(plant)

    def _bind(self, plant) -> None:
        """The compiled plant's read() fills this device's buffers (a plant in two adapters:
        the one reading binds)."""
        plant._kp.bind(self._cbuf, self._qbuf, self._rad_per_count)
        plant._bound_device = self

    # ----------------------------------------------------------------- status
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def closed(self) -> bool:
        return self._closed

    def _status(self):
        return status_of(self._enabled, self._estop, self._fault, False)

    def inject_estop(self) -> None:
        """Press the (simulated) e-stop: motors disabled, currents zero, ``estop`` set."""
        self._estop = True
        self._zero()

    def release_estop(self) -> None:
        self._estop = False

    def inject_fault(self) -> None:
        """Latch a (simulated) drive fault: motors disabled, currents zero, ``fault`` set."""
        self._fault = True
        self._zero()

    def _zero(self) -> None:
        self._enabled = False
        self._set_amplifier(False)
        self._applied = _ZERO4
        self._applied_list = [0.0, 0.0, 0.0, 0.0]

    def _set_amplifier(self, on: bool) -> None:
        """The simulated drive is on exactly while the motors are enabled: its current noise
        flows only then."""
        if self._fast_truth:
            self.plant.amplifier_enabled = bool(on)

    # ----------------------------------------------------------------- interface
    def read(self) -> Sample:
        if self._closed:
            raise DeviceClosed("read() on a closed device")
        plant = self.plant
        kp = plant._kp if self._fast_truth else None
        if kp is not None:
            # the compiled plant: counts, angles and the truth tuple in one call (the same
            # numbers as the branch below; tests/test_fast_paths.py)
            if _env_epoch[0] != plant._env_epoch:
                plant._env_sync()
            if getattr(plant, "_bound_device", None) is not self and plant._kp is not None:
                self._bind(plant)
            r = kp.read() if plant._kp is not None else None
            if r is not None:
                t_s, truth = r
                if self._switches is None:
                    switches = _NO_SWITCHES
                else:
                    switches = tuple(bool(s * (truth[13 + i] - a) >= 0.0) for i, (a, s) in enumerate(self._switches))
                return Sample(t_s, self._cbuf.copy(), self._qbuf.copy(), switches, self._status_table[(self._enabled, self._estop, self._fault)],
                              self._applied, SimTruth(t_s, truth))
            if plant._stale:
                plant._pull()
        if self._fast_truth:
            # one list of counts, two small arrays (no ufunc call: the same products)
            cl = plant.encoder_counts_list()
            k = self._rad_per_count
            q_rad = np.array([cl[0] * k, cl[1] * k, cl[2] * k, cl[3] * k])
            if self._exact:
                f = math.floor
                counts = np.array([f(cl[0] + 0.5), f(cl[1] + 0.5), f(cl[2] + 0.5), f(cl[3] + 0.5)], dtype=np.int64)
            else:
                counts = np.array(cl, dtype=np.int64)
        else:
            c = plant.encoder_counts()
            q_rad = c * self._rad_per_count
            counts = np.floor(c + 0.5).astype(np.int64) if self._exact else c.astype(np.int64)
        if self._switches is None:
            switches = _NO_SWITCHES
        else:
            qt = plant.q_true
            switches = tuple(bool(s * (float(qt[i]) - a) >= 0.0) for i, (a, s) in enumerate(self._switches))
        t_s = float(plant.t_s)
        truth = SimTruth(t_s, self._truth_values(plant))
        return Sample(t_s, counts, q_rad, switches, self._status_table[(self._enabled, self._estop, self._fault)], self._applied, truth)

    def _truth_values(self, plant) -> tuple:
        if self._fast_truth:
            # SimulatedMunin keeps its state in plain lists; reading them directly avoids six
            # array round trips per tick (tests/test_device.py checks it equals the properties)
            if self.decoupled:
                return (*_NAN3, *_NAN3, *_NAN3, *plant._fric, *plant._q, *plant._qd)
            w = _ZERO3 if plant.environment is None else plant.w_ext_true.tolist()
            return (*plant._p, *plant._v, *w, *plant._fric, *plant._q, *plant._qd)
        return self._truth_values_public(plant)

    def _truth_values_public(self, plant) -> tuple:
        """Ground truth through the plant's public properties only."""
        if self.decoupled:
            p = pd = w = _NAN3
        else:
            p = _vec3(plant, "p_true")
            pd = _vec3(plant, "pdot_true")
            w = _vec3(plant, "w_ext_true")
        return (
            *p,
            *pd,
            *w,
            *np.asarray(plant.tau_fric_true, dtype=float).tolist(),
            *np.asarray(plant.q_true, dtype=float).tolist(),
            *np.asarray(plant.qdot_true, dtype=float).tolist(),
        )

    def command(self, currents_A) -> CommandResult:
        if self._closed:
            raise DeviceClosed("command() on a closed device")
        plant = self.plant
        kp = plant._kp if self._fast_truth and self.diverged is None else None
        if kp is not None and _env_epoch[0] == plant._env_epoch:
            # the compiled plant: the same clipping and torques as below, then its step
            r = kp.command(currents_A, self._enabled, self._current_limit_A, self._torque_per_amp, plant.amplifier_enabled, self._abuf)
            if r < 8:
                plant._stale = True
                self._applied = self._abuf.copy() if self._enabled else _ZERO4
                if r >= 2:  # a noise block to draw, or the reference's control period
                    k = self._torque_per_amp
                    a0, a1, a2, a3 = self._abuf.tolist()
                    try:
                        plant._step_compiled_slow(r >> 1, (a0 * k, a1 * k, a2 * k, a3 * k))
                    except MuninError as exc:
                        self.diverged = exc
                        self._fault = True
                        self._zero()
                        raise
                return CommandResult(self._applied, bool(r & 1), self._enabled)
        if type(currents_A) is np.ndarray:
            currents_A = currents_A.tolist()  # plain floats (unpacking gives slow numpy scalars)
        c0, c1, c2, c3 = currents_A
        c0, c1, c2, c3 = float(c0), float(c1), float(c2), float(c3)
        lim = self._current_limit_A
        clipped = c0 > lim or c0 < -lim or c1 > lim or c1 < -lim or c2 > lim or c2 < -lim or c3 > lim or c3 < -lim
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2) and math.isfinite(c3)):
            # a drive refuses a non-finite set point: zero, disable, latch the fault
            self._fault = True
            self._zero()
            clipped = False
        elif self._enabled:
            if clipped:
                c0 = lim if c0 > lim else (-lim if c0 < -lim else c0)
                c1 = lim if c1 > lim else (-lim if c1 < -lim else c1)
                c2 = lim if c2 > lim else (-lim if c2 < -lim else c2)
                c3 = lim if c3 > lim else (-lim if c3 < -lim else c3)
            self._applied_list = [c0, c1, c2, c3]
            self._applied = np.array(self._applied_list)
        else:
            self._applied = _ZERO4
            self._applied_list = [0.0, 0.0, 0.0, 0.0]
        if self.diverged is None:
            k = self._torque_per_amp
            a0, a1, a2, a3 = self._applied_list
            try:
                self.plant.step((a0 * k, a1 * k, a2 * k, a3 * k))
            except MuninError as exc:  # SimulationDiverged and any other typed plant failure
                self.diverged = exc
                self._fault = True
                self._zero()
                raise
        return CommandResult(self._applied, clipped, self._enabled)

    def enable(self) -> None:
        if self._closed:
            raise DeviceClosed("enable() on a closed device")
        if self._estop:
            raise DeviceFault(f"enable() refused: e-stop pressed: {ESTOP_NEXT_STEP}")
        if self._fault:
            raise DeviceFault("enable() refused: device fault latched")
        self._enabled = True
        self._set_amplifier(True)

    def disable(self) -> None:
        self._zero()

    def close(self) -> None:
        if not self._closed:
            self._zero()
            self._closed = True


# ----------------------------------------------------------------------------- factory
from munin_cli.sim.profiles import check_profile  # noqa: E402


def open_sim_device(
    params: DeviceParams,
    profile: str = "ideal",
    *,
    p0=(0.0, 0.0, 0.0),
    pdot0=(0.0, 0.0, 0.0),
    q0=None,
    decoupled: bool = False,
    environment: Any = None,
    substep_s: float | None = None,
    seed: int | None = None,
    limit_switch_angles_rad: Sequence[float] | None = None,
    limit_switch_sides: Sequence[int] | None = None,
) -> SimDevice:
    """A :class:`SimDevice` around a new :class:`munin_cli.sim.plant.SimulatedMunin` with the
    named truth profile (``ideal``, ``realistic``, ``cable-replaced``) of the device file.
    ``seed`` (an integer >= 0) drives the profile's run-to-run variation (docs/simulator.md):
    the same seed gives the same run bit for bit; ``ideal`` is the same for every seed. The
    draws are recorded in ``description["variation"]`` when the profile has variation.
    Without a seed (``None``, the default) nothing is drawn: the nominal device, the profile's
    values exactly (randomness only through an explicit seed). The engine, the device factory
    and the emulator always pass the run's seed."""
    check_profile(params, profile)
    from munin_cli.sim.plant import SimulatedMunin
    from munin_cli.sim.profiles import load_profile

    prof = load_profile(params, profile)
    if seed is not None:
        check_seed(seed)
    kwargs: dict[str, Any] = dict(
        substep_s=substep_s,
        environment=environment,
        decoupled=decoupled,
        p0=None if decoupled else np.asarray(p0, dtype=float),
        pdot0=None if decoupled else np.asarray(pdot0, dtype=float),
        seed=None if seed is None else int(seed),
    )
    if q0 is not None:
        kwargs["q0"] = np.asarray(q0, dtype=float)
    plant = SimulatedMunin(params, prof, **kwargs)
    description: dict[str, Any] = {"profile": profile}
    if seed is not None:  # (no seed: the nominal device, nothing drawn)
        description["seed"] = int(seed)
    description["decoupled"] = bool(decoupled)
    description["substep_s"] = float(getattr(plant, "substep_s", substep_s if substep_s is not None else math.nan))
    if not decoupled:
        description["p0"] = [float(v) for v in p0]
        description["pdot0"] = [float(v) for v in pdot0]
    if q0 is not None:
        description["q0"] = [float(v) for v in q0]
    if prof.has_variation and seed is not None:
        description["variation"] = plant.variation.to_dict(bool(decoupled))
    return SimDevice(
        params,
        plant,
        decoupled=decoupled,
        environment=environment if environment is not None else getattr(plant, "environment", None),
        limit_switch_angles_rad=limit_switch_angles_rad,
        limit_switch_sides=limit_switch_sides,
        description=description,
    )
