"""The compiled hot paths (docs/simulator.md, "Compiled path").

A small C extension, :mod:`munin_cli.fast._kernels` (``munin_cli/fast/_kernels.c``, built by
the package's normal install through ``setup.py``), evaluates the per-tick work of the
simulator and of the model core:

- ``Core``: :meth:`munin_cli.model.dynamics.MuninModel._core` (inverse Jacobian, mass matrix,
  complete Coriolis wrench; the controller's model at every tick);
- ``FK``: :class:`munin_cli.model.kinematics.MeasuredPose` (forward kinematics of the measured
  angles: the session and the admittance adapter at every tick);
- ``Plant``: one control period of :class:`munin_cli.sim.plant.SimulatedMunin` (every physics
  substep with the friction active-set solve, the environment's wrench, the end-of-period
  kinematics), and the simulator adapter's reading (encoder counts, angles, ground truth);
- ``Tick``: :meth:`munin_cli.control.admittance.AdmittanceController.step_pose` of the thesis
  design (estimator and law ``thesis``): observer, model core, Coriolis (complete, thesis,
  none), wrench estimate, law, minimum-norm torques, friction table lookup, common saturation,
  currents, observer update, in one call; the state stays in the controller's Python objects
  (other designs run the Python code);
- ``Supervise``: :meth:`munin_cli.session.Supervisor.check` for the usual tick (anything
  else goes to the Python check with the same history);
- ``Watch``: :meth:`munin_cli.oscillation.OscillationWatch.step` (the oscillation detector of
  every admittance session: the wrapped controller's step, then the half-period test on the
  velocity estimate and the reference, and the window checks on the currents and angles); the
  stop's message is composed in Python from the numbers the kernel hands over, and inputs that
  are not plain numbers run the Python checks for that tick with the same state;
- ``row``: the session loop's log row of a normal tick; ``row_into`` packs it straight into the
  log writer's buffer (:meth:`munin_cli.logs.RunWriter.append_parts`).
- ``JointPD``: :meth:`munin_cli.control.joint_pd.JointPD.step_k` (the friction sweeps' joint
  PD: lead-in, filtered backward-difference velocity, PD, clipping), holding the tick's state.

The plain-Python code stays the reference: each compiled function is a transcription of it,
with the same operations in the same order, so both give the same numbers bit for bit
(``tests/test_fast_paths.py`` runs both on the same plans and compares every sample).
Wherever the reference raises (a leg out of reach, a diverged state, no friction active set),
the compiled code hands that input to the reference, which raises what it always raised.

``MUNIN_NO_JIT=1`` (any value but ``""`` and ``"0"``) forces the reference everywhere: it is
read whenever a model, a measured pose, a plant, a controller, a supervisor or an oscillation
watch is built, so a test can switch per object.
Without the extension (no C compiler at install) everything runs on the reference.
:func:`status` says which path this process uses.

This module imports neither numpy nor anything heavy at import time (``munin --help`` stays
fast); the extension itself loads in about a millisecond.
"""

from __future__ import annotations

import os

#: the extension's version this Python side speaks (``KERNELS_VERSION`` in _kernels.c)
VERSION = 14
#: the environment variable that forces the plain-Python reference
ENV_SWITCH = "MUNIN_NO_JIT"

_loaded = False
_mod = None
_why = ""


def _load():
    global _loaded, _mod, _why
    _loaded = True
    try:
        from munin_cli.fast import _kernels as k
    except ImportError as exc:  # not built (no compiler at install) or a broken build
        _why = f"extension not built ({exc})"
        return
    if getattr(k, "VERSION", None) != VERSION:
        _why = f"extension is stale (version {getattr(k, 'VERSION', None)}, expected {VERSION}: reinstall the package)"
        return
    _mod = k


def forced_reference() -> bool:
    """True when ``MUNIN_NO_JIT`` asks for the plain-Python reference."""
    return os.environ.get(ENV_SWITCH, "") not in ("", "0")


def kernels():
    """The extension module, or None when the reference is to be used (switch set, or the
    extension missing or stale)."""
    if forced_reference():
        return None
    if not _loaded:
        _load()
    return _mod


def status() -> str:
    """``"compiled"`` or ``"reference (why)"``."""
    if forced_reference():
        return f"reference ({ENV_SWITCH} set)"
    if not _loaded:
        _load()
    return "compiled" if _mod is not None else f"reference ({_why})"


# ----------------------------------------------------------------------------- environment
def pack_environment(env):
    """The environment as the flat float64 array the compiled plant reads, or None when it
    holds something that is not data (a hand on a Python path function, a scripted wrench of
    another class): such an environment runs on the reference.

    Layout: ``[n_springs, n_wrenches, n_hands]``, then per spring ``(k, L0, ax, ay)``, per
    wrench 8 values (``kind`` 1 step, 2 ramp, 3 chirp, then its numbers), per hand
    ``(K0, K1, K2, B0, B1, B2, n, t[n], theta[n], x[n], y[n])`` (its waypoints)."""
    import numpy as np

    from munin_cli.sim.environment import ChirpWrench, Environment, HandImpedance, RampWrench, Spring, StepWrench

    if type(env) is not Environment:
        return None
    out = [float(len(env.springs)), float(len(env.wrenches)), float(len(env.hands))]
    for s in env.springs:
        if type(s) is not Spring:
            return None
        out += [s.stiffness_N_m, s.rest_length_m, s.ax, s.ay]
    for w in env.wrenches:
        t = type(w)
        if t is StepWrench:
            out += [1.0, *w.wrench_on, w.t_on_s, w.t_off_s, 0.0, 0.0]
        elif t is RampWrench:
            out += [2.0, *w.wrench_end, w.t_start_s, w.t_end_s, 0.0, 0.0]
        elif t is ChirpWrench:
            out += [3.0, *w.amplitude, w.f0_Hz, w.f1_Hz, w.duration_s, w.t_start_s]
        else:
            return None
    for h in env.hands:
        wp = getattr(h.path, "_munin_waypoints", None) if type(h) is HandImpedance else None
        if wp is None or getattr(h.path, "_munin_velocity", None) is not h.path_velocity:
            return None
        t, cols = wp
        out += [*h.stiffness, *h.damping, float(len(t)), *t, *cols[0], *cols[1], *cols[2]]
    return np.array(out, dtype=float)


# ----------------------------------------------------------------------------- plant
def plant_config(plant) -> dict | None:
    """The constants of a :class:`munin_cli.sim.plant.SimulatedMunin` for the compiled
    ``Plant`` (None when its structure is not the one the kernel knows: two five-bars of two
    legs)."""
    tm = plant._core_t_model
    groups = tm._groups
    if len(groups) != 2 or any(len(legs) != 2 for _side, legs in groups) or len(plant._kc) != 4:
        return None
    q0 = plant._q0 if plant.decoupled else (0.0, 0.0, 0.0, 0.0)
    return {
        "core_consts": (float(tm.r), float(tm._mq), float(tm._m00), float(tm._m11)),
        "core_groups": tuple((float(side), tuple(tuple(float(v) for v in leg) for leg in legs)) for side, legs in groups),
        "kc": tuple(tuple(float(kc[i]) for i in (0, 1, 2, 3, 4, 5, 6, 8)) for kc in plant._kc),
        "r": float(plant._r),
        "h": float(plant.substep_s),
        "nsub": int(plant.n_substeps),
        "b": plant._b,
        "visc": int(plant._visc),
        "dry": int(plant._dry),
        "decoupled": int(plant.decoupled),
        "quantized": int(bool(plant.profile.encoder_quantization)),
        "env_on": int(plant.environment is not None),
        "noise_on": int(plant._noise_on),
        "lo_static": plant._lo_static,
        "hi_static": plant._hi_static,
        "stribeck": tuple(float(v) for row in plant._stribeck for v in row),
        "free": tuple(1.0 if f else 0.0 for f in plant._free),
        "cpos": plant._cpos,
        "cneg": plant._cneg,
        "ratio": plant._ratio,
        "vs": plant._vs,
        "K1": tuple(float(v) for v in plant.K1),
        "q0": tuple(float(v) for v in q0),
        "range": float(plant.decoupled_range_rad),
        "cpr": float(plant.counts_per_rad),
        "phase": plant._phase,
    }
