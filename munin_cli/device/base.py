"""The device interface shared by the simulated Munin and the UDP hardware client.

Units and signs (every backend follows them):

- time ``t_s`` [s]: the device's own clock (simulation time for the simulator);
- encoder ``counts`` (4,) int64, one per actuated joint, increasing with the joint angle
  (counter-clockwise; on a simulator profile without encoder quantization, e.g. ``ideal``, the
  angles ``q_rad`` are exact and ``counts`` their nearest whole counts); angle [rad] = ``counts / counts_per_rad`` (+ a per-joint offset found
  by homing on hardware; the simulator's encoders are absolute, offset 0);
- motor currents [A] (4,), one per actuated joint. A positive current gives a positive
  (counter-clockwise) actuated joint torque ``tau_i = gear_ratio * torque_constant * i_i``
  [N m]. Currents beyond the device file's ``actuation.current_limit`` are clipped by the
  device, and the clipping is reported in :class:`CommandResult`.

Calls out of order (the same on every backend; tests/test_device.py checks each):

- ``command()`` before ``enable()`` (or after ``disable()``, an e-stop or a fault): no
  torque; the currents are forced to zero and the result says so (``enabled=False``,
  ``applied_A`` all zero). On the lockstep simulator the call still advances time.
- ``command()`` with a non-finite entry (NaN, inf): the device zeroes all currents, disables
  itself and latches ``fault`` (as a motor drive does); the result reports zero applied.
- ``enable()`` while e-stopped or faulted: refused with :class:`DeviceFault`.
- ``disable()``: always allowed (also before ``enable()``, after a fault and after
  ``close()``); it commands zero current.
- ``read()``, ``command()`` or ``enable()`` after ``close()``: :class:`DeviceClosed`.
- ``close()`` twice: harmless. ``close()`` disables first.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

from munin_cli.errors import MuninError
from munin_cli.model.params import Device as DeviceParams


#: what the operator does after an e-stop: the detail of a session it stopped (end reason
#: ``estop``) and of an enable refused while it is pressed end with it
ESTOP_NEXT_STEP = ("find out why it was pressed and check the device (handle and links free, nothing loose or caught), release the "
                   "e-stop, then run again; a device that was power cycled must be homed first (`munin home`)")


class DeviceError(MuninError):
    """A device refused a call or failed (exit 1)."""

    exit_code = 1


class DeviceClosed(DeviceError):
    """``read``, ``command`` or ``enable`` on a device that was closed."""


class DeviceFault(DeviceError):
    """The device is e-stopped or faulted and refuses to enable."""


@dataclass(frozen=True, slots=True)
class Status:
    """Device status flags: motors enabled, e-stop pressed, drive/device fault latched,
    command watchdog expired (hardware: commands stopped arriving; currents were zeroed)."""

    enabled: bool = False
    estop: bool = False
    fault: bool = False
    watchdog: bool = False

    @property
    def ok(self) -> bool:
        """No e-stop, no fault, no watchdog."""
        return not (self.estop or self.fault or self.watchdog)


# the sixteen possible status values, shared (no per-tick allocation)
_STATUS = {
    (e, s, f, w): Status(e, s, f, w)
    for e in (False, True)
    for s in (False, True)
    for f in (False, True)
    for w in (False, True)
}


def status_of(enabled: bool, estop: bool, fault: bool, watchdog: bool) -> Status:
    """The shared :class:`Status` instance for these flags."""
    return _STATUS[(bool(enabled), bool(estop), bool(fault), bool(watchdog))]


@dataclass(slots=True)
class Sample:
    """One reading of the device (treat it as read-only; not frozen only because a frozen
    dataclass costs five times as much to build, and one is built every tick).

    - ``t_s`` [s] device time;
    - ``counts`` (4,) int64 encoder counts;
    - ``q_rad`` (4,) float actuated joint angles [rad], ``counts_to_angles(counts)``;
    - ``limit_switches`` (4,) bools, True while leg i's homing switch is pressed;
    - ``status``: :class:`Status`;
    - ``currents_A`` (4,) the currents the device is applying [A] (None if unknown);
    - ``truth``: simulator ground truth (:class:`munin_cli.device.sim_device.SimTruth`), None on
      hardware. For logging and tests only: a controller must never read it.
    - ``pose``: the measured pose ``(theta, x, y)`` of ``q_rad`` as the session computed it for
      its supervisor (:class:`munin_cli.model.kinematics.MeasuredPose`), for the controller to
      use instead of computing it again; None where the session has none (decoupled joints,
      angles that do not assemble, a sample not read by a session); ``pose_geometry``: the
      :class:`munin_cli.model.params.Geometry` it was computed with (a controller uses the pose
      only for its own geometry).
    """

    t_s: float
    counts: np.ndarray
    q_rad: np.ndarray
    limit_switches: tuple[bool, bool, bool, bool]
    status: Status
    currents_A: np.ndarray | None = None
    truth: Any = None
    pose: Any = None
    pose_geometry: Any = None


@dataclass(slots=True)
class CommandResult:
    """(Read-only, like :class:`Sample`.) What the device did with a ``command()``: ``applied_A`` (4,) the currents it applies
    [A] after clipping (zero when not enabled); ``clipped`` True if any requested current was
    beyond the limit; ``enabled`` False if the currents were forced to zero because the motors
    are not enabled (or the command was refused as non-finite)."""

    applied_A: np.ndarray
    clipped: bool
    enabled: bool


class HapticDevice(abc.ABC):
    """Interface of a Munin-like device (see the module docstring for units, signs and calls
    out of order). Backends: :class:`munin_cli.device.sim_device.SimDevice` (lockstep
    simulator) and, later, the UDP hardware client."""

    #: True for a backend that steps in lockstep with ``command()`` (the simulator), False for
    #: a real-time device.
    lockstep: bool = False
    #: True if the device is a set of independent joints (no closed chain; no pose).
    decoupled: bool = False
    #: True if samples carry simulator ground truth.
    has_truth: bool = False
    def __init__(self, params: DeviceParams):
        self.params = params
        self._sample_time_s = float(params.sample_time)
        self._counts_per_rad = counts_per_rad(params)
        self._rad_per_count = 1.0 / self._counts_per_rad
        self._offsets_rad = np.zeros(4)
        self._current_limit_A = float(params.actuation.current_limit)
        self._torque_per_amp = float(params.actuation.torque_per_amp)

    # ----------------------------------------------------------------- constants
    @property
    def sample_time_s(self) -> float:
        """Control period [s] (the device file's ``sample_time``)."""
        return self._sample_time_s

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per radian of actuated joint angle."""
        return self._counts_per_rad

    @property
    def current_limit_A(self) -> float:
        """Largest current magnitude the device applies [A]."""
        return self._current_limit_A

    def limit_current(self, limit_A: float) -> None:
        """Lower the current limit for this connection (homing runs at a few hundred mA)."""
        self._current_limit_A = min(float(limit_A), self._current_limit_A)

    @property
    def torque_per_amp(self) -> float:
        """Actuated joint torque per motor current [N m / A]."""
        return self._torque_per_amp

    def counts_to_angles(self, counts) -> np.ndarray:
        """Actuated joint angles [rad] (4,) from encoder counts: ``counts / counts_per_rad``
        plus the homing offsets (zero for the simulator's absolute encoders)."""
        return np.asarray(counts, dtype=float) * self._rad_per_count + self._offsets_rad

    # ----------------------------------------------------------------- calls
    @abc.abstractmethod
    def read(self) -> Sample:
        """The state at the current device time (the simulator does not advance)."""

    @abc.abstractmethod
    def command(self, currents_A) -> CommandResult:
        """Command four motor currents [A]; see the module docstring for clipping and for
        calls out of order. The lockstep simulator advances one control period."""

    @abc.abstractmethod
    def enable(self) -> None:
        """Enable the motors (refused after close, while e-stopped or faulted)."""

    @abc.abstractmethod
    def disable(self) -> None:
        """Zero the currents and disable the motors; always allowed."""

    @abc.abstractmethod
    def close(self) -> None:
        """Disable and release the device; calling it again is harmless."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def counts_per_rad(params) -> float:
    """Encoder counts per radian of actuated joint angle of a device file."""
    return params.sensing.counts_per_joint_rev(params.actuation.gear_ratio) / (2.0 * np.pi)
