"""Set-valued (Coulomb/static) friction in the actuated joints, solved once per substep.

The simulator's velocity update over a substep h (see docs/simulator.md) is

    Mt v+ = M v + h (J^T tau + W - C) + h J^T g,     Mt = M + h J^T B J   (viscous implicit)

with ``J`` the (4, 3) inverse Jacobian (joint rates ``u = J v``) and ``g`` (4,) the dry
friction torques on the joints. Writing ``v* = Mt^-1 (M v + h (J^T tau + W - C))``,
``u* = J v*`` and ``G = h J Mt^-1 J^T`` (4 x 4, positive semi-definite, rank 3), the joint
rates after the substep are ``u+ = u* + G g`` and every joint obeys

    u+_i > 0  =>  g_i = lo_i = -F+_i          (slides positive, friction at its level)
    u+_i < 0  =>  g_i = hi_i = +F-_i          (slides negative)
    u+_i = 0  =>  lo_i <= g_i <= hi_i         (stuck: whatever holds it, within the levels)

which is the optimality condition of the box-constrained QP ``min 1/2 g^T G g + g^T u*``,
``lo <= g <= hi`` (equivalently: the velocity ``v+`` minimising the strongly convex
``1/2 |v - v*|^2_Mt + h sum_i phi_i(J_i v)`` with ``phi_i`` the dissipation potentials, so
``v+`` is unique even though ``g`` may not be: four joints, three degrees of freedom).

:func:`solve_step` (the plant's entry point) first checks the previous substep's active set
cheaply (all stuck: no matrix needed; all sliding: one velocity update; one to three stuck:
only the rows of G it needs); :func:`solve_coupled` is the general exact solve by active sets:
the previous set, the set predicted joint by joint, then every one of the 3^4 sets in a fixed
order, returning the first set whose equality solve satisfies every condition above. A stuck set of rank 3 locks the mechanism: ``v+`` is
then exactly zero, so a resting handle under a wrench below break-away does not move at all
(no drift, no chatter). :func:`solve_scalar` is the closed form for one joint (decoupled mode).
"""

from __future__ import annotations

import itertools
import math

#: active-set codes per joint
SLIDE_POS, SLIDE_NEG, STUCK, FREE = 1, -1, 0, 2

_TOL_U = 1e-13  # rad/s, sign test of a sliding joint's rate
_TOL_G_REL = 1e-9  # relative to the level, box test of a stuck joint's torque


def levels(cpos: float, cneg: float, ratio: float, vs: float, w: float) -> tuple[float, float]:
    """Box ``(lo, hi)`` of the dry friction torque on a joint that starts the substep at rate
    ``w``: the Stribeck level in the direction it moves, the static level otherwise."""
    if w > 0.0:
        lo = -cpos * (1.0 + (ratio - 1.0) * math.exp(-(w / vs) * (w / vs)))
        hi = cneg * ratio
    elif w < 0.0:
        lo = -cpos * ratio
        hi = cneg * (1.0 + (ratio - 1.0) * math.exp(-(w / vs) * (w / vs)))
    else:
        lo = -cpos * ratio
        hi = cneg * ratio
    return lo, hi


def solve_scalar(u_free: float, G: float, lo: float, hi: float) -> tuple[float, float]:
    """One joint: ``u+ = u_free + G g`` with the friction law; returns ``(u+, g)``. A stuck
    joint gets ``u+ = 0.0`` exactly."""
    if u_free + G * lo > 0.0:
        return u_free + G * lo, lo
    if u_free + G * hi < 0.0:
        return u_free + G * hi, hi
    return 0.0, -u_free / G


def _solve_small(A, rhs):
    """Solve a 1x1, 2x2 or 3x3 system by Cramer's rule; None if (nearly) singular."""
    n = len(rhs)
    if n == 1:
        a = A[0][0]
        if not abs(a) > 1e-300:
            return None
        return [rhs[0] / a]
    if n == 2:
        (a, b), (c, d) = A
        det = a * d - b * c
        scale = abs(a * d) + abs(b * c)
        if not abs(det) > 1e-12 * scale:
            return None
        return [(rhs[0] * d - b * rhs[1]) / det, (a * rhs[1] - c * rhs[0]) / det]
    (a, b, c), (d, e, f), (g, h, i) = A
    c0 = e * i - f * h
    c1 = f * g - d * i
    c2 = d * h - e * g
    det = a * c0 + b * c1 + c * c2
    scale = abs(a * c0) + abs(b * c1) + abs(c * c2)
    if not abs(det) > 1e-12 * scale:
        return None
    r0, r1, r2 = rhs
    return [
        (r0 * c0 + r1 * (c * h - b * i) + r2 * (b * f - c * e)) / det,
        (r0 * c1 + r1 * (a * i - c * g) + r2 * (c * d - a * f)) / det,
        (r0 * c2 + r1 * (b * g - a * h) + r2 * (a * e - b * d)) / det,
    ]


def _det3(r0, r1, r2) -> float:
    return (
        r0[0] * (r1[1] * r2[2] - r1[2] * r2[1])
        - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
        + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0])
    )


def _pinv_null(rows):
    """(J (J^T J)^-1 as 4 x 3 rows, unit null vector of J^T, its norm) or None if singular."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22), (a30, a31, a32) = rows
    # minimum-norm particular solution g0 = J (J^T J)^-1 b
    n00 = a00 * a00 + a10 * a10 + a20 * a20 + a30 * a30
    n01 = a00 * a01 + a10 * a11 + a20 * a21 + a30 * a31
    n02 = a00 * a02 + a10 * a12 + a20 * a22 + a30 * a32
    n11 = a01 * a01 + a11 * a11 + a21 * a21 + a31 * a31
    n12 = a01 * a02 + a11 * a12 + a21 * a22 + a31 * a32
    n22 = a02 * a02 + a12 * a12 + a22 * a22 + a32 * a32
    c00 = n11 * n22 - n12 * n12
    c01 = n02 * n12 - n01 * n22
    c02 = n01 * n12 - n02 * n11
    c11 = n00 * n22 - n02 * n02
    c12 = n01 * n02 - n00 * n12
    c22 = n00 * n11 - n01 * n01
    det = n00 * c00 + n01 * c01 + n02 * c02
    if not det > 1e-12 * n00 * n11 * n22:
        return None
    c00, c01, c02, c11, c12, c22 = c00 / det, c01 / det, c02 / det, c11 / det, c12 / det, c22 / det
    P = tuple(
        (r0 * c00 + r1 * c01 + r2 * c02, r0 * c01 + r1 * c11 + r2 * c12, r0 * c02 + r1 * c12 + r2 * c22)
        for r0, r1, r2 in rows
    )
    # null vector of J^T: n_i = (-1)^i det(rows without i)
    n = (
        _det3(rows[1], rows[2], rows[3]),
        -_det3(rows[0], rows[2], rows[3]),
        _det3(rows[0], rows[1], rows[3]),
        -_det3(rows[0], rows[1], rows[2]),
    )
    nn = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3])
    if not nn > 0.0:
        return None
    return P, (n[0] / nn, n[1] / nn, n[2] / nn, n[3] / nn)


def _all_stuck(rows, b, lo, hi, tol_g, cache=None):
    """Every joint stuck, v+ = 0: find g with J^T g = b inside the box (one free parameter
    along the null vector of J^T). Returns g or None. ``cache`` (an object with a ``_pinv``
    attribute, reset whenever ``rows`` change) keeps the pseudo-inverse between substeps."""
    pn = getattr(cache, "_pinv", None) if cache is not None else None
    if pn is None:
        pn = _pinv_null(rows)
        if pn is None:
            return None
        if cache is not None:
            cache._pinv = pn
    P, n = pn
    b0, b1, b2 = b
    g0 = [r[0] * b0 + r[1] * b1 + r[2] * b2 for r in P]
    alo, ahi = -math.inf, math.inf
    for i in range(4):
        ni = n[i]
        if abs(ni) > 1e-12:
            t1 = (lo[i] - tol_g[i] - g0[i]) / ni
            t2 = (hi[i] + tol_g[i] - g0[i]) / ni
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > alo:
                alo = t1
            if t2 < ahi:
                ahi = t2
        elif not (lo[i] - tol_g[i] <= g0[i] <= hi[i] + tol_g[i]):
            return None
    if not alo <= ahi:
        return None
    alpha = 0.0 if alo <= 0.0 <= ahi else (alo if alo > 0.0 else ahi)
    return [g0[0] + alpha * n[0], g0[1] + alpha * n[1], g0[2] + alpha * n[2], g0[3] + alpha * n[3]]


_ENUM = {k: tuple(itertools.product((STUCK, SLIDE_POS, SLIDE_NEG), repeat=k)) for k in range(5)}
_ORDER: dict = {}


def _ordered(pred: tuple) -> tuple:
    """Every active set of the joints with friction, nearest to the predicted one first
    (fewest joints changed; ties in a fixed order): the solution is usually a neighbour."""
    out = _ORDER.get(pred)
    if out is None:
        combos = _ENUM[len(pred)]
        out = tuple(sorted(combos, key=lambda c: sum(1 for a, b in zip(c, pred) if a != b)))
        _ORDER[pred] = out
    return out


def _try(s, us, G, lo, hi, tol_g):
    """Equality solve of one active set; returns g (4) or None if a condition fails."""
    info = _HINTS.get(s)
    if info is None:
        info = _hint_info(s)
    _n, S, _free, slides = info
    g = [0.0, 0.0, 0.0, 0.0]
    for i, pos in slides:
        g[i] = lo[i] if pos else hi[i]
    G0, G1, G2, G3 = G
    g0, g1, g2, g3 = g
    up = [
        us[0] + G0[0] * g0 + G0[1] * g1 + G0[2] * g2 + G0[3] * g3,
        us[1] + G1[0] * g0 + G1[1] * g1 + G1[2] * g2 + G1[3] * g3,
        us[2] + G2[0] * g0 + G2[1] * g1 + G2[2] * g2 + G2[3] * g3,
        us[3] + G3[0] * g0 + G3[1] * g1 + G3[2] * g2 + G3[3] * g3,
    ]
    if S:
        lam = _solve_small([[G[i][j] for j in S] for i in S], [-up[i] for i in S])
        if lam is None:
            return None
        for k, i in enumerate(S):
            if not (lo[i] - tol_g[i] <= lam[k] <= hi[i] + tol_g[i]):
                return None
            g[i] = lam[k]
        for i, _pos in slides:  # (free joints need no check)
            Gi = G[i]
            for k, j in enumerate(S):
                up[i] += Gi[j] * lam[k]
    tol_u = _TOL_U + 1e-10 * max(abs(us[0]), abs(us[1]), abs(us[2]), abs(us[3]))
    for i, pos in slides:
        if (up[i] < -tol_u) if pos else (up[i] > tol_u):
            return None
    return g


def solve_coupled(us, G, lo, hi, rows, b, hint=None):
    """Dry friction torques of the four joints for one substep (see the module docstring).

    ``us`` (4) joint rates without dry friction, ``G`` (4 x 4), box ``lo <= g <= hi`` per
    joint (a joint with ``lo == hi == 0`` has no dry friction), ``rows`` the inverse Jacobian
    rows and ``b = -(M v + h F) / h`` (3) for the all-stuck case, ``hint`` the previous
    active set. Returns ``(g, active_set, locked)``; ``locked`` means the stuck joints hold
    the whole mechanism (``v+ = 0`` exactly)."""
    tol_g = [_TOL_G_REL * max(-lo[i], hi[i]) + 1e-15 for i in range(4)]
    free = [lo[i] == 0.0 and hi[i] == 0.0 for i in range(4)]
    fr = [i for i in range(4) if not free[i]]

    def locked_of(s):
        return s.count(STUCK) >= 3

    def attempt(s):
        if s.count(STUCK) == 4:
            g = _all_stuck(rows, b, lo, hi, tol_g)
            return g
        return _try(s, us, G, lo, hi, tol_g)

    def candidates():
        if hint is not None and all((hint[i] == FREE) == free[i] for i in range(4)):
            yield tuple(hint)
        pred = []
        for i in range(4):
            if free[i]:
                pred.append(FREE)
            elif us[i] + G[i][i] * lo[i] > 0.0:
                pred.append(SLIDE_POS)
            elif us[i] + G[i][i] * hi[i] < 0.0:
                pred.append(SLIDE_NEG)
            else:
                pred.append(STUCK)
        yield tuple(pred)
        for combo in _ordered(tuple(pred[i] for i in fr)):
            s = [FREE] * 4
            for k, i in enumerate(fr):
                s[i] = combo[k]
            yield tuple(s)

    seen = set()
    for s in candidates():
        if s in seen:
            continue
        seen.add(s)
        g = attempt(s)
        if g is not None:
            return g, s, locked_of(s)
    raise ArithmeticError("no consistent friction active set (degenerate pose)")


_HINTS: dict = {}


def _hint_info(s: tuple) -> tuple:
    """``(number of stuck joints, indices of the stuck joints, FREE mask, sliding joints as
    (index, slides positive) pairs)`` of an active set (cached: 3^4 sets at most)."""
    info = _HINTS.get(s)
    if info is None:
        S = tuple(i for i in range(4) if s[i] == STUCK)
        slides = tuple((i, s[i] == SLIDE_POS) for i in range(4) if s[i] in (SLIDE_POS, SLIDE_NEG))
        info = (len(S), S, tuple(v == FREE for v in s), slides)
        _HINTS[s] = info
    return info


def solve_step(rows, minv, vstar, h, lo, hi, R, hint, cache=None, free=None):
    """The friction solve of one substep with the two common cases first, cheaply.

    ``rows`` the inverse Jacobian rows (4 x 3), ``minv`` the 6 entries (00, 01, 02, 11, 12,
    22) of ``Mt^-1``, ``vstar`` (3) the velocity without dry friction, ``R = M v + h F`` (3)
    (so ``b = -R / h`` for the all-stuck case), ``hint`` the previous active set, ``free``
    (optional) the joints without dry friction (``lo == hi == 0``) if the caller knows them.
    If the previous set was 'all stuck' it is checked without building ``G`` (no matrix
    needed: v+ = 0); if it had no stuck joint the velocity is updated with the torques at
    their levels and the signs are checked; one to three stuck joints: :func:`_partial`.
    Otherwise :func:`solve_coupled`. Returns ``(g, active_set, locked, v+)``."""
    if hint is not None:
        info = _HINTS.get(hint)
        if info is None:
            info = _hint_info(hint)
        n_stuck = info[0]
        if n_stuck == 4:
            tol_g = (
                _TOL_G_REL * (hi[0] - lo[0]) + 1e-15,
                _TOL_G_REL * (hi[1] - lo[1]) + 1e-15,
                _TOL_G_REL * (hi[2] - lo[2]) + 1e-15,
                _TOL_G_REL * (hi[3] - lo[3]) + 1e-15,
            )
            g = _all_stuck(rows, (-R[0] / h, -R[1] / h, -R[2] / h), lo, hi, tol_g, cache)
            if g is not None:
                return g, hint, True, (0.0, 0.0, 0.0)
        else:
            if free is None:
                free = (lo[0] == 0.0 and hi[0] == 0.0, lo[1] == 0.0 and hi[1] == 0.0, lo[2] == 0.0 and hi[2] == 0.0, lo[3] == 0.0 and hi[3] == 0.0)
            if info[2] == free:
                if n_stuck == 0:
                    # every joint with friction slides: torques at their levels, then the signs
                    i00, i01, i02, i11, i12, i22 = minv
                    g = [0.0, 0.0, 0.0, 0.0]
                    f0 = f1 = f2 = 0.0
                    slides = info[3]
                    for i, pos in slides:
                        gi = g[i] = lo[i] if pos else hi[i]
                        r = rows[i]
                        gi *= h
                        f0 += r[0] * gi
                        f1 += r[1] * gi
                        f2 += r[2] * gi
                    v0 = vstar[0] + i00 * f0 + i01 * f1 + i02 * f2
                    v1 = vstar[1] + i01 * f0 + i11 * f1 + i12 * f2
                    v2 = vstar[2] + i02 * f0 + i12 * f1 + i22 * f2
                    for i, pos in slides:
                        r = rows[i]
                        u = r[0] * v0 + r[1] * v1 + r[2] * v2
                        if not (u > 0.0 if pos else u < 0.0):
                            break
                    else:
                        return g, hint, False, (v0, v1, v2)
                else:
                    res = _partial(rows, minv, vstar, h, lo, hi, info)
                    if res is not None:
                        return res[0], hint, n_stuck >= 3, res[1]
    i00, i01, i02, i11, i12, i22 = minv
    n0, n1, n2 = vstar
    b = (-R[0] / h, -R[1] / h, -R[2] / h)
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22), (a30, a31, a32) = rows
    us = [a00 * n0 + a01 * n1 + a02 * n2, a10 * n0 + a11 * n1 + a12 * n2, a20 * n0 + a21 * n1 + a22 * n2, a30 * n0 + a31 * n1 + a32 * n2]
    y0 = (i00 * a00 + i01 * a01 + i02 * a02, i01 * a00 + i11 * a01 + i12 * a02, i02 * a00 + i12 * a01 + i22 * a02)
    y1 = (i00 * a10 + i01 * a11 + i02 * a12, i01 * a10 + i11 * a11 + i12 * a12, i02 * a10 + i12 * a11 + i22 * a12)
    y2 = (i00 * a20 + i01 * a21 + i02 * a22, i01 * a20 + i11 * a21 + i12 * a22, i02 * a20 + i12 * a21 + i22 * a22)
    y3 = (i00 * a30 + i01 * a31 + i02 * a32, i01 * a30 + i11 * a31 + i12 * a32, i02 * a30 + i12 * a31 + i22 * a32)
    ys = (y0, y1, y2, y3)
    g00 = h * (a00 * y0[0] + a01 * y0[1] + a02 * y0[2])
    g01 = h * (a00 * y1[0] + a01 * y1[1] + a02 * y1[2])
    g02 = h * (a00 * y2[0] + a01 * y2[1] + a02 * y2[2])
    g03 = h * (a00 * y3[0] + a01 * y3[1] + a02 * y3[2])
    g11 = h * (a10 * y1[0] + a11 * y1[1] + a12 * y1[2])
    g12 = h * (a10 * y2[0] + a11 * y2[1] + a12 * y2[2])
    g13 = h * (a10 * y3[0] + a11 * y3[1] + a12 * y3[2])
    g22 = h * (a20 * y2[0] + a21 * y2[1] + a22 * y2[2])
    g23 = h * (a20 * y3[0] + a21 * y3[1] + a22 * y3[2])
    g33 = h * (a30 * y3[0] + a31 * y3[1] + a32 * y3[2])
    G = ((g00, g01, g02, g03), (g01, g11, g12, g13), (g02, g12, g22, g23), (g03, g13, g23, g33))
    g, s, locked = solve_coupled(us, G, lo, hi, rows, b, hint)
    if locked:
        return g, s, True, (0.0, 0.0, 0.0)
    for j in range(4):
        gj = h * g[j]
        if gj:
            yj = ys[j]
            n0 += yj[0] * gj
            n1 += yj[1] * gj
            n2 += yj[2] * gj
    return g, s, False, (n0, n1, n2)


def _partial(rows, minv, vstar, h, lo, hi, info):
    """Equality solve of an active set with one to three stuck joints (``info`` from
    :func:`_hint_info`), using only the rows of G that it needs (the caller checked that the
    set's free joints are the joints without friction). Returns ``(g, v+)`` if every
    condition holds, else None."""
    i00, i01, i02, i11, i12, i22 = minv
    _n, S, _free, slides = info
    g = [0.0, 0.0, 0.0, 0.0]
    f0 = f1 = f2 = 0.0
    for i, pos in slides:
        gi = g[i] = lo[i] if pos else hi[i]
        r = rows[i]
        gi *= h
        f0 += r[0] * gi
        f1 += r[1] * gi
        f2 += r[2] * gi
    v0 = vstar[0] + i00 * f0 + i01 * f1 + i02 * f2
    v1 = vstar[1] + i01 * f0 + i11 * f1 + i12 * f2
    v2 = vstar[2] + i02 * f0 + i12 * f1 + i22 * f2
    ys = []
    for i in S:
        r0, r1, r2 = rows[i]
        ys.append((i00 * r0 + i01 * r1 + i02 * r2, i01 * r0 + i11 * r1 + i12 * r2, i02 * r0 + i12 * r1 + i22 * r2))
    n = len(S)
    if n == 1:
        r = rows[S[0]]
        y = ys[0]
        a = h * (r[0] * y[0] + r[1] * y[1] + r[2] * y[2])
        if not a > 0.0:
            return None
        lam = (-(r[0] * v0 + r[1] * v1 + r[2] * v2) / a,)
    elif n == 2:
        (p0, p1, p2), (q0, q1, q2) = rows[S[0]], rows[S[1]]
        (y00, y01, y02), (y10, y11, y12) = ys
        a = h * (p0 * y00 + p1 * y01 + p2 * y02)
        b = h * (p0 * y10 + p1 * y11 + p2 * y12)
        c = h * (q0 * y00 + q1 * y01 + q2 * y02)
        d = h * (q0 * y10 + q1 * y11 + q2 * y12)
        det = a * d - b * c
        if not abs(det) > 1e-12 * (abs(a * d) + abs(b * c)):
            return None
        e0 = -(p0 * v0 + p1 * v1 + p2 * v2)
        e1 = -(q0 * v0 + q1 * v1 + q2 * v2)
        lam = ((e0 * d - b * e1) / det, (a * e1 - c * e0) / det)
    else:
        A = [[h * (rows[i][0] * y[0] + rows[i][1] * y[1] + rows[i][2] * y[2]) for y in ys] for i in S]
        lam = _solve_small(A, [-(rows[i][0] * v0 + rows[i][1] * v1 + rows[i][2] * v2) for i in S])
        if lam is None:
            return None
    k = 0
    for i in S:
        lk = lam[k]
        loi, hii = lo[i], hi[i]
        tol = _TOL_G_REL * (hii - loi) + 1e-15
        if not (loi - tol <= lk <= hii + tol):
            return None
        g[i] = lk
        hl = h * lk
        y = ys[k]
        v0 += y[0] * hl
        v1 += y[1] * hl
        v2 += y[2] * hl
        k += 1
    scale = 1e-10 * (abs(vstar[0]) + abs(vstar[1]) + abs(vstar[2]))
    for i, pos in slides:
        r = rows[i]
        u = r[0] * v0 + r[1] * v1 + r[2] * v2
        tol_u = _TOL_U + scale * (abs(r[0]) + abs(r[1]) + abs(r[2]))
        if (u < -tol_u) if pos else (u > tol_u):
            return None
    if n >= 3:
        return g, (0.0, 0.0, 0.0)
    return g, (v0, v1, v2)
