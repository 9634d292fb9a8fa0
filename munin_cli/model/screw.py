"""Screw theory in 6-D, as in thesis ch 2-1-2 (eqs 2-1..2-16).

Conventions (the thesis'):
- homogeneous matrix ``H_l^m`` (4x4) maps points of frame l into frame m (eq 2-2);
- a twist is a column ``[omega; v]`` (eq 2-9), ``v`` the velocity of the body point at the
  origin of the frame it is expressed in;
- a wrench is a row ``[tau, F]`` (eq 2-15) such that ``W @ T`` is power;
- twists change frame with the adjoint, ``T^k = Ad(H_n^k) T^n`` (eq 2-10), and transposed
  wrenches with the transposed adjoint, ``W^m.T = Ad(H_m^k).T W^k.T`` (eq 2-16).

These functions are for clarity and for checking; the 1 kHz path uses the planar reductions
in :mod:`munin_cli.model.kinematics`, which tests compare against these.
"""

from __future__ import annotations

import numpy as np


def _as(a, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} instead of {arr.shape}")
    return arr


def tilde(a) -> np.ndarray:
    """The skew-symmetric matrix of a 3-vector, ``tilde(a) @ b == cross(a, b)``."""
    a = _as(a, (3,), "a")
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def homogeneous(R, a) -> np.ndarray:
    """``H = [[R, a], [0, 1]]`` from a 3x3 rotation and a 3-vector (eq 2-8)."""
    H = np.eye(4)
    H[:3, :3] = _as(R, (3, 3), "R")
    H[:3, 3] = _as(a, (3,), "a")
    return H


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation matrix of ``angle_rad`` about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def planar_h(angle_rad: float, x_m: float, y_m: float) -> np.ndarray:
    """Homogeneous matrix of a frame rotated by ``angle_rad`` about z and placed at (x, y)."""
    return homogeneous(rot_z(angle_rad), [x_m, y_m, 0.0])


def h_inverse(H) -> np.ndarray:
    """Inverse of a homogeneous matrix, ``[[R^T, -R^T a], [0, 1]]`` (eq 2-7)."""
    H = _as(H, (4, 4), "H")
    R, a = H[:3, :3], H[:3, 3]
    return homogeneous(R.T, -R.T @ a)


def adjoint(H) -> np.ndarray:
    """``Ad_H = [[R, 0], [tilde(a) R, R]]`` (below eq 2-10), 6x6."""
    H = _as(H, (4, 4), "H")
    R, a = H[:3, :3], H[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, :3] = tilde(a) @ R
    Ad[3:, 3:] = R
    return Ad


def twist_change_frame(H_n_to_k, T_n) -> np.ndarray:
    """Twist expressed in frame n -> the same twist expressed in frame k (eq 2-10)."""
    return adjoint(H_n_to_k) @ _as(T_n, (6,), "T")


def wrench_change_frame(H_m_to_k, W_k) -> np.ndarray:
    """Wrench (row) expressed in frame k -> the same wrench expressed in frame m (eq 2-16):
    ``W^m.T = Ad(H_m^k).T @ W^k.T``; ``H_m_to_k`` is ``H_m^k``."""
    return adjoint(H_m_to_k).T @ _as(W_k, (6,), "W")


def power(W, T) -> float:
    """Power of wrench ``W`` (row) on twist ``T`` (column), both in the same frame."""
    return float(_as(W, (6,), "W") @ _as(T, (6,), "T"))


def unit_twist_exp(T_unit, q: float) -> np.ndarray:
    """``exp(T^ q)`` of a unit twist (eq 2-11), in closed form (Rodrigues).

    ``T_unit = [omega; v]``: a rotation joint when ``|omega| = 1``, a prismatic joint when
    ``omega = 0`` and ``|v| = 1``.
    """
    T_unit = _as(T_unit, (6,), "T_unit")
    w, v = T_unit[:3], T_unit[3:]
    nw = np.linalg.norm(w)
    if nw < 1e-12:
        if abs(np.linalg.norm(v) - 1.0) > 1e-9:
            raise ValueError("T_unit: expected |v| = 1 for a prismatic unit twist")
        return homogeneous(np.eye(3), v * q)
    if abs(nw - 1.0) > 1e-9:
        raise ValueError(f"T_unit: expected |omega| = 1 instead of {nw}")
    W = tilde(w)
    R = np.eye(3) + np.sin(q) * W + (1.0 - np.cos(q)) * (W @ W)
    # translation of exp([W v; 0 0] q) = (I - R) (w x v) + w w^T v q
    a = (np.eye(3) - R) @ (W @ v) + np.outer(w, w) @ v * q
    return homogeneous(R, a)


def revolute_z_twist_at(point_xy) -> np.ndarray:
    """Unit twist (in the frame the point is given in) of a z-rotation about ``point_xy``:
    ``[0, 0, 1, y, -x, 0]`` (eq 4-18 with the base at the origin)."""
    x, y = point_xy
    return np.array([0.0, 0.0, 1.0, y, -x, 0.0])


def force_along_x_wrench() -> np.ndarray:
    """Wrench (row) of a unit force along x through the origin: ``[0, 0, 0, 1, 0, 0]``."""
    return np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
