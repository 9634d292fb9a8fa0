"""Force estimators besides the thesis observer (issue 14): the generalized-momentum observer
and a Kalman filter with the wrench as a random-walk state.

Each estimator has the per-tick interface of :class:`munin_cli.control.observer.Observer`
(``reset(p)``, ``estimate(p) -> pdot_hat``, ``wrench(M) -> W_ext_hat``, ``update(W_c, Minv,
C)``; a ``state`` with ``p_hat``, ``pdot_hat``, ``w_ext_hat`` lists for the log) so the
controller runs any of them the same way; ``axis_state(i)`` / ``set_axis_state(i, values)``
give the per-axis state as plain floats (used by :mod:`munin_cli.control.predict` to build
the discrete closed loop from this very code). Per tick everything is scalar float
arithmetic on preallocated lists.

Generalized-momentum observer (De Luca and Mattone 2003; second-order residual as in
Haddadin, De Luca and Albu-Schaeffer 2017, sec. 4.2), per axis in workspace coordinates
------------------------------------------------------------------------------------------
The momentum ``P = M(p) pdot`` obeys ``Pdot = W_c + W_ext - C(p, pdot) + Mdot pdot``. The
observer integrates the model part, ``S_{k+1} = S_k + Ts (W_c - C + Mdot v_hat + r)``, and
the residual ``rho = P - S`` drives the estimate ``r`` through
``r_{k+1} = r_k + Ts K2 (K1 rho - r_k)`` so that ``r = K1 K2 / (s^2 + K2 s + K1 K2) W_ext``
(``K1 K2 = w^2``, ``K2 = 2 zeta w``). The velocity in ``P`` is the backward difference of
the measured pose (``P_k = M (p_k - p_{k-1}) / Ts``, half a sample late); the velocity
estimate is the observer's own ``pdot_hat = M^-1 (S + r / K1)`` (smooth, unbiased under a
constant force). ``Mdot`` is the backward difference of the model's mass matrix.

Kalman filter (wrench as a random walk), per axis
-------------------------------------------------
State ``(p, v, w)`` with ``p_{k+1} = p_k + Ts v_k + Ts^2/(2m) (u_k + w_k)``, ``v_{k+1} =
v_k + Ts/m (u_k + w_k)``, ``w_{k+1} = w_k + eta_k`` (``u`` the control wrench held over the
sample, the zero-order-hold model of the plant). Covariances: measurement noise from the
encoder resolution (uniform quantization, ``q^2 / 12`` per axis through the forward
kinematics' Jacobian), process noise on the force from the amplifier's current noise
(``current_noise_A`` per motor per period, through ``J^-T``), and the random walk's
intensity ``q_w`` [N/sqrt(s)] (the design knob: larger is faster and noisier). The steady
state gain ``K = (k_p, k_v, k_w)`` comes from the discrete algebraic Riccati equation at the
design pose (scipy ``solve_discrete_are``). Per tick: ``nu = p_k - p_hat``; posterior
``x += K nu``; outputs ``pdot_hat = v_hat``, ``W_ext_hat = w_hat``; then the prior for the
next tick with ``a = M^-1(p) (W_c - C + w_hat)`` (the gain is the one of the design pose,
the prediction uses the model at the measured pose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from munin_cli.errors import InputError


def _zeros():
    return [0.0, 0.0, 0.0]


@dataclass
class EstimatorState:
    p_hat: list = field(default_factory=_zeros)
    pdot_hat: list = field(default_factory=_zeros)
    w_ext_hat: list = field(default_factory=_zeros)


# ----------------------------------------------------------------------------- momentum
def momentum_gains(natural_frequency_hz, damping_ratio) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(K1, K2)`` per axis of the second-order residual ``w^2 / (s^2 + 2 zeta w s + w^2)``."""
    k1, k2 = [], []
    for f, z in zip(natural_frequency_hz, damping_ratio):
        if not (math.isfinite(f) and f > 0):
            raise InputError(f"momentum observer natural frequency: expected a frequency > 0 Hz instead of {f!r}")
        if not (math.isfinite(z) and z > 0):
            raise InputError(f"momentum observer damping ratio: expected a damping ratio > 0 instead of {z!r}")
        w = 2.0 * math.pi * f
        k2.append(2.0 * z * w)
        k1.append(w * w / (2.0 * z * w))
    return tuple(k1), tuple(k2)


class MomentumObserver:
    """Generalized-momentum observer with a second-order residual (module docstring)."""

    def __init__(self, design, sample_time_s: float | None = None):
        self.design = design
        self.Ts = float(sample_time_s if sample_time_s is not None else design.sample_time_s)
        k1, k2 = momentum_gains(design.natural_frequency_hz, design.damping_ratio)
        self.k1 = k1
        self.k2 = k2
        self.inv_k1 = tuple(1.0 / v for v in k1)
        self.state = EstimatorState()
        self._pp = [0.0, 0.0, 0.0]  # previous measured pose
        self._S = [0.0, 0.0, 0.0]
        self._r = [0.0, 0.0, 0.0]
        self._vr = [0.0, 0.0, 0.0]  # backward-difference velocity of this tick
        self._vn = [0.0, 0.0, 0.0]  # velocity estimate for the next tick
        self._mp = None  # previous mass matrix (rows)
        self._m = None

    def reset(self, p) -> None:
        s = self.state
        for i in range(3):
            self._pp[i] = float(p[i])
            self._S[i] = 0.0
            self._r[i] = 0.0
            self._vr[i] = 0.0
            self._vn[i] = 0.0
            s.p_hat[i] = float(p[i])
            s.pdot_hat[i] = 0.0
            s.w_ext_hat[i] = 0.0
        self._mp = None
        self._m = None

    def estimate(self, p) -> list:
        """Backward-difference velocity of the measured pose; returns ``pdot_hat`` (the
        observer's velocity of the last update)."""
        k = 1.0 / self.Ts
        pp, vr, ph, v, vn = self._pp, self._vr, self.state.p_hat, self.state.pdot_hat, self._vn
        for i in range(3):
            pi = float(p[i])
            vr[i] = (pi - pp[i]) * k
            pp[i] = pi
            ph[i] = pi
            v[i] = vn[i]
        return v

    def wrench(self, M) -> list:
        vr, S, r, k1, k2, Ts = self._vr, self._S, self._r, self.k1, self.k2, self.Ts
        w = self.state.w_ext_hat
        for i in range(3):
            row = M[i]
            P = row[0] * vr[0] + row[1] * vr[1] + row[2] * vr[2]
            ri = r[i] + Ts * k2[i] * (k1[i] * (P - S[i]) - r[i])
            r[i] = ri
            w[i] = ri
        self._m = M
        return w

    def update(self, W_c, Minv, C=None) -> None:
        Ts = self.Ts
        S, r = self._S, self._r
        v = self.state.pdot_hat
        M, mp = self._m, self._mp
        # Mdot v_hat from the backward difference of the model's mass matrix
        if mp is not None and M is not None:
            k = 1.0 / Ts
            md0 = ((M[0][0] - mp[0][0]) * v[0] + (M[0][1] - mp[0][1]) * v[1] + (M[0][2] - mp[0][2]) * v[2]) * k
            md1 = ((M[1][0] - mp[1][0]) * v[0] + (M[1][1] - mp[1][1]) * v[1] + (M[1][2] - mp[1][2]) * v[2]) * k
            md2 = ((M[2][0] - mp[2][0]) * v[0] + (M[2][1] - mp[2][1]) * v[1] + (M[2][2] - mp[2][2]) * v[2]) * k
        else:
            md0 = md1 = md2 = 0.0
        if C is None:
            c0 = c1 = c2 = 0.0
        else:
            c0, c1, c2 = C[0], C[1], C[2]
        S[0] += Ts * (float(W_c[0]) - c0 + md0 + r[0])
        S[1] += Ts * (float(W_c[1]) - c1 + md1 + r[1])
        S[2] += Ts * (float(W_c[2]) - c2 + md2 + r[2])
        self._mp = M
        ik1 = self.inv_k1
        q0, q1, q2 = S[0] + r[0] * ik1[0], S[1] + r[1] * ik1[1], S[2] + r[2] * ik1[2]
        vn = self._vn
        for i in range(3):
            row = Minv[i]
            vn[i] = row[0] * q0 + row[1] * q1 + row[2] * q2

    # linearization support (not on the tick path)
    def axis_state(self, i: int) -> list:
        return [self._pp[i], self._S[i], self._r[i], self._vn[i]]

    def set_axis_state(self, i: int, values) -> None:
        self._pp[i], self._S[i], self._r[i], self._vn[i] = (float(v) for v in values)


# ----------------------------------------------------------------------------- Kalman
def measurement_std(params, p=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """Std of the pose quantization noise per axis: one count ``2 pi / counts`` per joint,
    uniform (``q / sqrt(12)``), through the forward kinematics' Jacobian (finite differences)."""
    from munin_cli.model.kinematics import fk, ik

    counts = params.sensing.counts_per_joint_rev(params.actuation.gear_ratio)
    dq = 2.0 * math.pi / counts
    q0 = np.asarray(ik(params.geometry, p), dtype=float)
    J = np.empty((3, 4))
    h = 1e-6
    for j in range(4):
        qp, qm = q0.copy(), q0.copy()
        qp[j] += h
        qm[j] -= h
        J[:, j] = (np.asarray(fk(params.geometry, qp)) - np.asarray(fk(params.geometry, qm))) / (2 * h)
    cov = (dq * dq / 12.0) * (J @ J.T)
    return tuple(float(math.sqrt(cov[i, i])) for i in range(3))  # type: ignore[return-value]


def force_noise_std(params, current_noise_A: float, p=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """Std of the workspace wrench noise per axis from ``current_noise_A`` per motor:
    ``W = Jinv^T tau`` with independent joint torques ``gear ratio x torque constant x i``."""
    from munin_cli.model.kinematics import inverse_jacobian

    Jinv = np.asarray(inverse_jacobian(params.geometry, p), dtype=float)
    st = float(params.actuation.torque_per_amp) * float(current_noise_A)
    cov = st * st * (Jinv.T @ Jinv)
    return tuple(float(math.sqrt(cov[i, i])) for i in range(3))  # type: ignore[return-value]


def kalman_gain(m: float, Ts: float, r_std: float, f_std: float, q_w: float) -> tuple[float, float, float]:
    """Steady-state (posterior) Kalman gain ``(k_p, k_v, k_w)`` of one axis (module docstring)."""
    from scipy.linalg import solve_discrete_are

    for name, v in (("mass", m), ("measurement std", r_std), ("random-walk intensity", q_w)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"kalman {name}: expected a number > 0 instead of {v!r}")
    A = np.array([[1.0, Ts, Ts * Ts / (2 * m)], [0.0, 1.0, Ts / m], [0.0, 0.0, 1.0]])
    g = np.array([[Ts * Ts / (2 * m)], [Ts / m], [0.0]])
    Q = (f_std * f_std) * (g @ g.T)
    Q[2, 2] += q_w * q_w * Ts
    Q += 1e-30 * np.eye(3)
    H = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[r_std * r_std]])
    P = solve_discrete_are(A.T, H.T, Q, R)  # prior covariance
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return float(K[0, 0]), float(K[1, 0]), float(K[2, 0])


class KalmanEstimator:
    """Steady-state Kalman filter per axis with the wrench as a random-walk state."""

    def __init__(self, design, sample_time_s: float | None = None):
        self.design = design
        self.Ts = float(sample_time_s if sample_time_s is not None else design.sample_time_s)
        prm = design.params
        self.kp = tuple(float(v) for v in prm["kalman_k_p"])
        self.kv = tuple(float(v) for v in prm["kalman_k_v"])
        self.kw = tuple(float(v) for v in prm["kalman_k_w"])
        self.state = EstimatorState()  # posterior (logged)
        self._p = [0.0, 0.0, 0.0]  # prior pose
        self._v = [0.0, 0.0, 0.0]  # prior velocity
        self._wh = [0.0, 0.0, 0.0]  # wrench (random walk: prior = posterior)

    def reset(self, p) -> None:
        s = self.state
        for i in range(3):
            self._p[i] = float(p[i])
            self._v[i] = 0.0
            self._wh[i] = 0.0
            s.p_hat[i] = float(p[i])
            s.pdot_hat[i] = 0.0
            s.w_ext_hat[i] = 0.0

    def estimate(self, p) -> list:
        s = self.state
        pp, pv, wh = self._p, self._v, self._wh
        ph, v = s.p_hat, s.pdot_hat
        kp, kv, kw = self.kp, self.kv, self.kw
        for i in range(3):
            nu = float(p[i]) - pp[i]
            ph[i] = pp[i] + kp[i] * nu
            v[i] = pv[i] + kv[i] * nu
            wh[i] += kw[i] * nu
        return v

    def wrench(self, M) -> list:
        w = self.state.w_ext_hat
        wh = self._wh
        w[0], w[1], w[2] = wh[0], wh[1], wh[2]
        return w

    def update(self, W_c, Minv, C=None) -> None:
        Ts = self.Ts
        h = 0.5 * Ts * Ts
        s = self.state
        wh = self._wh
        if C is None:
            r0, r1, r2 = float(W_c[0]) + wh[0], float(W_c[1]) + wh[1], float(W_c[2]) + wh[2]
        else:
            r0, r1, r2 = float(W_c[0]) - C[0] + wh[0], float(W_c[1]) - C[1] + wh[1], float(W_c[2]) - C[2] + wh[2]
        ph, v, pp, pv = s.p_hat, s.pdot_hat, self._p, self._v
        for i in range(3):
            row = Minv[i]
            a = row[0] * r0 + row[1] * r1 + row[2] * r2
            pp[i] = ph[i] + Ts * v[i] + h * a
            pv[i] = v[i] + Ts * a

    def axis_state(self, i: int) -> list:
        return [self._p[i], self._v[i], self._wh[i]]

    def set_axis_state(self, i: int, values) -> None:
        self._p[i], self._v[i], self._wh[i] = (float(v) for v in values)
