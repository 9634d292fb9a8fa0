"""An independent physics referee: the Munin as a MuJoCo model built from the device file.

MuJoCo (PyPI ``mujoco``, in the test extra) is imported lazily, only here. The model:

- leg i: body ``link1_i`` with a hinge about z at its base (``armature`` = the actuator's
  ``joint_inertia``), its mass and Izz, and the elbow point mass (``joint2_mass``) lumped in
  at the elbow; child body ``link2_i`` with a hinge about z at the elbow, its mass and Izz and
  the distal point mass (``joint3_mass``) lumped in at its end;
- the handle: a child of leg 1's second link with a hinge at J13, its mass at P + com u;
- the loops are closed by ``connect`` equality constraints: leg 2's distal end to J13 of
  the handle, legs 3 and 4 to J33. The tree is built in the assembled configuration of a
  reference pose, so that ``qpos = 0`` is that pose and the constraints hold there exactly;
- no gravity (the device moves in a horizontal plane), no contacts, RK4, a small timestep and
  stiff, nearly hard equality constraints (``solref``/``solimp``, ``refsafe`` off).

:class:`MujocoReferee` drives it with joint torques on the four base hinges
(``qfrc_applied``) and reads the handle pose, velocity and acceleration in the device's
(theta, x, y) convention. Friction is not modelled: the referee checks the ``ideal`` profile.
"""

from __future__ import annotations

import math

import numpy as np

from munin_cli.model.kinematics import ik_legs, leg_inverse_jacobian
from munin_cli.model.params import Body, Device


def _zquat(a: float) -> str:
    return f"{math.cos(a / 2):.17g} 0 0 {math.sin(a / 2):.17g}"


def _lump(body: Body, point_mass: float, at: float) -> tuple[float, float, float]:
    """(mass, com along the link, Izz about that com) of a link with a point mass added."""
    m = body.mass + point_mass
    c = (body.mass * body.com + point_mass * at) / m
    I = body.Izz + body.mass * (body.com - c) ** 2 + point_mass * (at - c) ** 2
    return m, c, I


def _inertial(m: float, c: float, I: float) -> str:
    Iz = max(I, 1e-12)
    return f'<inertial pos="{c:.17g} 0 0" mass="{m:.17g}" diaginertia="{Iz:.17g} {Iz:.17g} {Iz:.17g}"/>'


def mujoco_xml(device: Device, p_ref=(0.0, 0.0, 0.0), *, timestep_s: float = 1e-4) -> str:
    """MJCF text of the device, assembled at pose ``p_ref`` (qpos = 0)."""
    g, it, act = device.geometry, device.inertia, device.actuation
    r = g.ee_half_length
    th = float(p_ref[0])
    legs = ik_legs(g, p_ref)
    out = [
        '<mujoco model="munin">',
        f'  <option timestep="{timestep_s:.17g}" integrator="RK4" gravity="0 0 0" solver="Newton" '
        'iterations="200" tolerance="1e-14">',
        '    <flag contact="disable" refsafe="disable" frictionloss="disable"/>',
        "  </option>",
        "  <worldbody>",
    ]
    for i, (leg, lk) in enumerate(zip(g.legs, legs)):
        m1, c1, I1 = _lump(it.link1[i], it.joint2_mass, leg.L1)
        m2, c2, I2 = _lump(it.link2[i], it.joint3_mass, leg.L2)
        out.append(f'    <body name="link1_{i + 1}" pos="{leg.base[0]:.17g} {leg.base[1]:.17g} 0" quat="{_zquat(lk.q)}">')
        out.append(f'      <joint name="q{i + 1}" type="hinge" axis="0 0 1" armature="{act.joint_inertia:.17g}"/>')
        out.append("      " + _inertial(m1, c1, I1))
        out.append(f'      <body name="link2_{i + 1}" pos="{leg.L1:.17g} 0 0" quat="{_zquat(lk.psi - lk.q)}">')
        out.append(f'        <joint name="q{i + 1}_2" type="hinge" axis="0 0 1"/>')
        out.append("        " + _inertial(m2, c2, I2))
        if i == 0:
            ee = it.ee
            out.append(f'        <body name="handle" pos="{leg.L2:.17g} 0 0" quat="{_zquat(th - lk.psi)}">')
            out.append('          <joint name="q1_3" type="hinge" axis="0 0 1"/>')
            out.append("          " + _inertial(ee.mass, r + ee.com, ee.Izz))
            out.append("        </body>")
        out.append("      </body>")
        out.append("    </body>")
    out.append("  </worldbody>")
    out.append("  <equality>")
    eq = 'solref="0.0002 1" solimp="0.99999 0.99999 0.001 0.5 2"'
    for i in (1, 2, 3):
        leg = g.legs[i]
        out.append(f'    <connect body1="link2_{i + 1}" body2="handle" anchor="{leg.L2:.17g} 0 0" {eq}/>')
    out.append("  </equality>")
    out.append("</mujoco>")
    return "\n".join(out)


class MujocoReferee:
    """The MuJoCo model of a device, started at pose ``p0`` with velocity ``pdot0``."""

    def __init__(self, device: Device, p0=(0.0, 0.0, 0.0), pdot0=(0.0, 0.0, 0.0), *, timestep_s: float = 1e-4):
        import mujoco  # lazy: only the test extra has it

        self._mj = mujoco
        self.device = device
        self.r = device.geometry.ee_half_length
        self.xml = mujoco_xml(device, p0, timestep_s=timestep_s)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._hinge = [m.joint(f"q{i + 1}").dofadr[0] for i in range(4)]
        self._handle = m.body("handle").id
        # initial joint rates from the legs' inverse Jacobians (all three joints of each leg)
        pdot0 = np.asarray(pdot0, dtype=float)
        qvel = np.zeros(m.nv)
        for i in range(4):
            rates = leg_inverse_jacobian(device.geometry, p0, i) @ pdot0
            names = [f"q{i + 1}", f"q{i + 1}_2"] + (["q1_3"] if i == 0 else [])
            for k, name in enumerate(names):
                qvel[m.joint(name).dofadr[0]] = rates[k]
        self.data.qvel[:] = qvel
        mujoco.mj_forward(m, self.data)

    @property
    def t_s(self) -> float:
        return float(self.data.time)

    def step(self, joint_torque_Nm, duration_s: float) -> None:
        """Hold the four base-joint torques for ``duration_s`` (whole timesteps)."""
        d = self.data
        d.qfrc_applied[:] = 0.0
        for k, dof in enumerate(self._hinge):
            d.qfrc_applied[dof] = float(joint_torque_Nm[k])
        n = int(round(duration_s / self.model.opt.timestep))
        for _ in range(n):
            self._mj.mj_step(self.model, d)

    def _frame(self):
        d = self.data
        R = d.xmat[self._handle].reshape(3, 3)
        th = math.atan2(R[1, 0], R[0, 0])
        o = d.xpos[self._handle]
        return th, o, R

    def pose(self) -> np.ndarray:
        """Handle pose (theta, x, y): P = J13 + r u."""
        th, o, _ = self._frame()
        return np.array([th, o[0] + self.r * math.cos(th), o[1] + self.r * math.sin(th)])

    def velocity(self) -> np.ndarray:
        """(theta_dot, xdot, ydot) of P."""
        mj = self._mj
        res = np.zeros(6)
        mj.mj_objectVelocity(self.model, self.data, mj.mjtObj.mjOBJ_XBODY, self._handle, res, 0)
        th, _, _ = self._frame()
        w = res[2]
        dx, dy = self.r * math.cos(th), self.r * math.sin(th)
        return np.array([w, res[3] - w * dy, res[4] + w * dx])

    def acceleration_at_rest(self) -> np.ndarray:
        """pddot of P at the current state, valid when the mechanism is at rest (no
        velocity-product terms): from leg 1's joint accelerations, pddot = J_leg1 qddot."""
        mj = self._mj
        m, d = self.model, self.data
        mj.mj_forward(m, d)
        qacc = [d.qacc[m.joint(n).dofadr[0]] for n in ("q1", "q1_2", "q1_3")]
        th, o, _ = self._frame()
        P = (o[0] + self.r * math.cos(th), o[1] + self.r * math.sin(th))
        # unit twists of leg 1's joints at P: rotation about each joint point
        base = self.device.geometry.legs[0].base
        e = d.xpos[m.body("link2_1").id]
        jp = [base, (e[0], e[1]), (o[0], o[1])]
        acc = np.zeros(3)
        for k, (ax, ay) in enumerate(jp):
            acc += qacc[k] * np.array([1.0, -(P[1] - ay), P[0] - ax])
        return acc

    def constraint_violation_m(self) -> float:
        """Largest distance between connected points [m]."""
        m, d = self.model, self.data
        worst = 0.0
        th, o, R = self._frame()
        for i in (1, 2, 3):
            b = m.body(f"link2_{i + 1}").id
            L2 = self.device.geometry.legs[i].L2
            end = d.xpos[b] + d.xmat[b].reshape(3, 3) @ np.array([L2, 0.0, 0.0])
            target = o if i == 1 else o + R @ np.array([2 * self.r, 0.0, 0.0])
            worst = max(worst, float(np.linalg.norm(end - target)))
        return worst
