"""The simulated Munin ("truth"): physics, friction, environment and truth profiles.

- :mod:`munin_cli.sim.profiles`: :class:`TruthProfile`, :func:`load_profile` (``ideal``,
  ``realistic``, ``cable-replaced`` from the device file's ``[profiles.*]`` tables);
- :mod:`munin_cli.sim.plant`: :class:`SimulatedMunin` (closed-chain dynamics, friction,
  encoders, decoupled mode) and :class:`SimulationDiverged`;
- :mod:`munin_cli.sim.friction`: the set-valued dry-friction solve of one substep;
- :mod:`munin_cli.sim.environment`: springs with movable anchors, scripted wrenches, a hand;
- :mod:`munin_cli.sim.referee`: the MuJoCo model of the same device file (tests only).

Contract notes (decisions within the agreed API):

- ``tau_fric_true`` is the friction torque ON each joint: it opposes the motion (negative
  while the joint turns positive); the dynamics read ``M pddot + C = J^T (tau + tau_fric) +
  W_ext``.
- ``encoder_counts()`` returns int64 whole counts when the profile quantizes, otherwise the
  exact counts as float64; ``counts / counts_per_rad`` is the measured angle either way
  (``q_measured()``).
- Decoupled mode: ``p_true``, ``pdot_true``, ``pddot_true``, ``w_ext_true`` are NaN (3,);
  ``p0``/``pdot0`` may be None; ``q0`` defaults to the angles at p = 0.
- ``step()`` takes joint torques and does not clip them: current saturation belongs to the
  device adapter (``profile.current_saturation``, or ``SimulatedMunin.torques_from_currents``).
- Additions beyond the contract: ``pddot_true``, ``energy_flows`` (work by motors,
  environment and friction), ``set_joint_state`` (decoupled), ``integrator="rk4"``
  (frictionless profiles), ``decoupled_range_rad`` (default 1.2 rad around ``q0``).
"""
