"""The Z-width map (Colgate and Brown 1994): the (KPd, KDd) a device renders stably, per axis and Md.

Coordinates: a gain pair is a point of the plane ``(k, d) = (KPd / (Md KP_REF), KDd / (Md KD_REF))``
with the thesis' box as reference (``KP_REF = 15790 1/s^2``, ``KD_REF = 250 1/s`` in x and y,
eqs 6-1..6-4: the box is the square ``k <= 1, d <= 1``). Rays leave the origin at angles
``phi`` in [0, 90] degrees (``k = r cos phi``, ``d = r sin phi``); the boundary along a ray is
the radius ``r`` where the loop stops being stable.

**Predicted** (:func:`predicted_radius`): the discrete closed loop of one axis for the design
(:func:`munin_cli.control.predict.design_loop`: plant mass, observer or estimator, force-estimate
filter, the law (eq 5-4 or the virtual model), ZOH, the controller's one-sample structure) at every pose of a workspace grid
(the model's ``M(p)_ii`` from the lightest to the heaviest pose): stable when every closed-loop
eigenvalue but the free mass's drift (a pole at ``z = 1`` when ``KPd = 0``, which renders a free
mass and grows nothing) lies inside the unit circle (``|z| < 1``: every envelope decays), at
every pose. Along a ray: scanned from ``R_MIN`` outwards (geometrically up to
``R_MAX / n_scan``, then linearly), the first radius where that fails, refined by bisection (0
when the ray is unstable already at ``R_MIN``: the undamped spring, whose estimate lag feeds
energy in from the origin on). The limits file keeps ``SAFETY`` (80 %) of the
simulated boundary.

**Simulated** (:func:`point_plan`, :func:`verdict`): a closed-loop run on the simulator's
truth (``realistic``: friction with stiction, quantization, saturation, current noise) with the
gains on the axis under test (the other axes held with the fig 6-1 gains), every spring
referenced to the first measured pose (where the handle is when the run starts, as on the
hardware, so no spring starts with a step), at rest for ``T_PUSH``, a push of the simulated
operator along the axis (a triangle of ``PUSH_S``, its peak :func:`push_force`:
``PUSH_BREAKAWAY`` x the axis' breakaway force from the profile's friction), then released for
``WATCH_S``. The verdict reads the true handle velocity on that axis after the release: rms
over an early window ``W1`` = [0.1, 0.45] s and a late one ``W2`` = [0.55, 1.0] s after the
release; growth ``g = rms(W2) / rms(W1)``, decay rate ``ln(1/g) / 0.5 s``.
**stable** when the run completed and either the late motion is below the floor
(``V_FLOOR`` = 2 mm/s: below a limit cycle's buzz, e.g. 400 Hz at 5 um is 13 mm/s) or it decays
(``g < G_STABLE`` = 0.8); otherwise **unstable** (a run the supervisor stopped, a growing
oscillation, or a sustained one: a limit cycle held up by saturation or friction). Along each
ray the simulated boundary is bisected in ``[R_LO r_pred, R_HI r_pred]`` (:class:`RayState`:
an end of the bracket that no run reached is marked as not simulated). A point may be simulated
with several seeds (``explore-limits --seeds N``): stable only if every run is
(:func:`aggregate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

AXES = ("theta", "x", "y")
KP_REF = (6667.725, 15790.0, 15790.0)  # Md^-1 KPd of the thesis' box [1/s^2] (eqs 6-3, 6-4)
KD_REF = (156.5, 250.0, 250.0)  # Md^-1 KDd of the thesis' box [1/s] (eqs 6-1, 6-2)
SAFETY = 0.8  # share of the simulated boundary the limits file allows
R_MAX = 20.0  # rays are searched up to 20 x the thesis box
PUSH_BREAKAWAY = 4.0  # the push: this multiple of the axis' breakaway force (push_force)
PUSH_N = 0.5  # ... and at least this [N; theta: 1e-3 N m per N] (a profile without friction)
PUSH_S, WATCH_S = 0.02, 1.0  # the push: a triangle of PUSH_S (peak at its middle); then released
T_PUSH = 0.05
V_FLOOR = 2e-3
G_STABLE = 0.8
R_LO, R_HI = 0.5, 2.0
HOLD_KP = (0.085, 640.0, 640.0)  # the other axes: the fig 6-1 gains (eqs 6-5..6-7)
HOLD_KD = (0.0023, 11.3, 11.3)
HOLD_MD = (6.39e-5, 0.2, 0.2)


def gains(axis: int, md: float, phi_rad: float, r: float) -> tuple[float, float]:
    """``(KPd, KDd)`` of the point at radius ``r`` on the ray at ``phi_rad``."""
    return r * math.cos(phi_rad) * md * KP_REF[axis], r * math.sin(phi_rad) * md * KD_REF[axis]


def ray_angles(n: int) -> np.ndarray:
    """``n`` ray angles [rad] evenly over [0, pi/2]."""
    return np.linspace(0.0, 0.5 * math.pi, n)


def axis_masses(params, axis: int, n: int = 5) -> np.ndarray:
    """The model's ``M(p)_ii`` over an ``n^3`` grid of the workspace box."""
    from munin_cli.model.dynamics import MuninModel

    model = MuninModel(params)
    ws = params.workspace
    grid = [np.linspace(lo, hi, n) for lo, hi in (ws.theta, ws.x, ws.y)]
    out = []
    for a in grid[0]:
        for b in grid[1]:
            for c in grid[2]:
                try:
                    out.append(float(model.mass_matrix(np.array([a, b, c]))[axis, axis]))
                except Exception:  # a pose that does not assemble: not part of the workspace
                    continue
    return np.array(sorted(set(np.round(out, 12))))


def _radius_of(A: np.ndarray) -> float:
    z = np.linalg.eigvals(A)
    z = z[np.abs(z - 1.0) > 1e-7]
    return float(np.max(np.abs(z))) if z.size else 0.0


def spectral_radius(design, axis: int, md: float, kp: float, kd: float, m: float) -> float:
    """The largest ``|z|`` of the design's closed loop (:func:`munin_cli.control.predict.design_loop`:
    the thesis loop for the thesis design, the loop built from the controller code for any
    other), the free mass's drift pole (``z = 1``) left out."""
    from munin_cli.control.predict import design_loop

    return _radius_of(design_loop(design, axis, m=m, md=md, kd=kd, kp=kp).A)


def loop_parts(design, axis: int, md: float, m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A0, A_kp, A_kd)`` with ``A(KPd, KDd) = A0 + KPd A_kp + KDd A_kd``: every law's
    commanded wrench is linear in KPd and KDd for a given state (eq 5-4 and the virtual
    model), so the loop matrix is affine in them. The parts come from three loops, the gains
    at the scale of the map's far end (well-conditioned differences);
    tests/test_zwidth.py checks the sum against the loop built directly."""
    from munin_cli.control.predict import design_loop

    kp_s, kd_s = 0.5 * R_MAX * md * KP_REF[axis], 0.5 * R_MAX * md * KD_REF[axis]
    A0 = design_loop(design, axis, m=m, md=md).A
    A_kp = (design_loop(design, axis, m=m, md=md, kp=kp_s).A - A0) / kp_s
    A_kd = (design_loop(design, axis, m=m, md=md, kd=kd_s).A - A0) / kd_s
    return A0, A_kp, A_kd


def predicted_stable(design, axis: int, md: float, kp: float, kd: float, masses: Sequence[float]) -> bool:
    """Stable with the margin at every mass of the workspace (the extremes decide: the lightest
    and the heaviest pose; the prediction is monotone in between for these loops, and every
    given mass is checked anyway)."""
    return all(spectral_radius(design, axis, md, kp, kd, m) < 1.0 - 1e-12 for m in masses)


R_MIN = 1e-3  # the smallest radius the prediction looks at (Md^-1 KPd 16 1/s^2, Md^-1 KDd 0.25 1/s)


def predicted_radius(design, axis: int, md: float, phi_rad: float, masses: Sequence[float], *, n_scan: int = 40,
                     n_bisect: int = 20) -> float:
    """The predicted boundary along a ray: the first radius where the loop is unstable at some
    mass (``inf`` when stable up to ``R_MAX``, 0 when unstable already at ``R_MIN``); the loops
    from :func:`loop_parts` (one eigenvalue problem per point).

    The scan runs from ``R_MIN`` outwards, geometrically (factor 2) up to the first point of
    the linear scan (``R_MAX / n_scan``) and linearly from there: a ray whose loop is stable
    only close to the origin (on ray 1 at Md = 6 kg below ``r`` = 0.060, unstable at 0.25) gets
    that radius, not 0. The first scan point that is unstable and the stable one before it are
    then bisected ``n_bisect`` times."""
    parts = [loop_parts(design, axis, md, float(m)) for m in masses]

    def ok(r):
        kp, kd = gains(axis, md, phi_rad, r)
        return all(_radius_of(A0 + kp * A_kp + kd * A_kd) < 1.0 - 1e-12 for A0, A_kp, A_kd in parts)

    return first_unstable(ok, n_scan=n_scan, n_bisect=n_bisect)


def scan_radii(n_scan: int) -> np.ndarray:
    """The scan of :func:`predicted_radius`: ``R_MIN`` doubled up to below ``R_MAX / n_scan``,
    then ``R_MAX / n_scan`` to ``R_MAX`` in equal steps."""
    lin = np.linspace(0.0, R_MAX, n_scan + 1)[1:]
    geo = R_MIN * 2.0 ** np.arange(0, max(0, math.ceil(math.log2(lin[0] / R_MIN))))
    return np.concatenate([geo[geo < lin[0] * (1 - 1e-12)], lin])


def first_unstable(ok, *, n_scan: int = 40, n_bisect: int = 20) -> float:
    """The first radius of :func:`scan_radii` where ``ok(r)`` is false, bisected against the
    scan point before it (0 when false at ``R_MIN``, ``inf`` when true up to ``R_MAX``)."""
    prev = 0.0
    for r in scan_radii(n_scan):
        if not ok(r):
            if prev == 0.0:
                return 0.0
            lo, hi = prev, r
            for _ in range(n_bisect):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if ok(mid) else (lo, mid)
            return 0.5 * (lo + hi)
        prev = r
    return math.inf


# ----------------------------------------------------------------------------- simulation
def breakaway_force(params, profile: str, axis: int) -> float:
    """The axis' breakaway force at the centre [N; theta: N m]: each joint's static level
    (``stribeck_ratio`` x the mean of its Coulomb levels, the profile's nominal values) times
    how fast the joint turns per unit of handle motion along the axis (``|J^-1|``, the
    column of the axis): the force that, moving the handle along the axis, does the work the
    joints' static friction takes (x on ``realistic``: 0.49 N; its Coulomb level 0.33 N)."""
    from munin_cli.model.kinematics import inverse_jacobian
    from munin_cli.sim.profiles import load_profile

    prof = load_profile(params, profile)
    col = np.abs(np.asarray(inverse_jacobian(params.geometry, [0.0, 0.0, 0.0]), dtype=float)[:, axis])
    fc = 0.5 * (np.asarray(prof.coulomb_pos_Nm, dtype=float) + np.asarray(prof.coulomb_neg_Nm, dtype=float))
    return float(col @ (np.asarray(prof.stribeck_ratio, dtype=float) * fc))


def push_force(params, profile: str, axis: int) -> float:
    """The verdict's push: ``PUSH_BREAKAWAY`` x :func:`breakaway_force` (the push must break
    the handle loose and then move it with a net force well above the kinetic friction: at 4 x
    in x, 1.95 N, of which 1.62 N is above the Coulomb level, 5 x that level), at least
    ``PUSH_N`` (a profile without friction)."""
    floor = PUSH_N if axis else PUSH_N * 1e-3  # theta: a moment [N m]
    return max(PUSH_BREAKAWAY * breakaway_force(params, profile, axis), floor)


_PUSH_CACHE: dict = {}


def _push_of(device, axis: int) -> float:
    key = (device.device_file, device.device_sha256, device.profile, axis)
    if key not in _PUSH_CACHE:
        from munin_cli.model.params import DEFAULT_DEVICE_PATH, load_device

        _PUSH_CACHE[key] = push_force(load_device(device.device_file or DEFAULT_DEVICE_PATH), device.profile, axis)
    return _PUSH_CACHE[key]


def point_plan(base, axis: int, md: float, kp: float, kd: float, *, ray: int, step: int, r: float, phi_rad: float,
               push: float | None = None, repeat: int | None = None):
    """The simulation plan of one point (see the module docstring); ``base``: a bound plan
    whose device (file, profile, seed) and stores are used; ``push`` [N; theta: N m]: the
    push's force (None: :func:`push_force` of the base's device file and profile). The spring
    (and the hold of the other axes) is referenced to the first measured pose (``p_ref = ()``),
    where the handle is when the run starts, as on the hardware. ``repeat``: the index of this
    run among the point's seeds (name ``-r<k>``, label ``repeat``; None: the point's only run,
    as before there were several)."""
    from munin_cli.plan import AdmittancePlan, EnvironmentPlan, ScriptedWrench

    if push is None:
        push = _push_of(base.device, axis)
    w = [0.0, 0.0, 0.0]
    w[axis] = float(push)
    md3, kp3, kd3 = list(HOLD_MD), list(HOLD_KP), list(HOLD_KD)
    md3[axis], kp3[axis], kd3[axis] = md, kp, kd
    # a triangle (0 to the peak in PUSH_S / 2 and back, two ramps), not a step: a step's jump
    # excites every frequency up to Nyquist at once (the loops' real pole near z = -0.4..-0.7
    # rings, and the detector's buzz and half-period checks stop the run in the push); the
    # triangle's spectrum falls as 1/f^2 and is 0 at multiples of 2 / PUSH_S (100 Hz)
    neg = [-v for v in w]
    t_mid = T_PUSH + 0.5 * PUSH_S
    env = EnvironmentPlan(wrenches=(ScriptedWrench("ramp", tuple(w), T_PUSH, t_mid),
                                    ScriptedWrench("ramp", tuple(neg), t_mid, T_PUSH + PUSH_S)))
    ctl = AdmittancePlan(md=tuple(md3), kd=tuple(kd3), kp=tuple(kp3), p_ref=())
    labels = {"axis": AXES[axis], "md_kg": md, "ray": ray, "step": step, "r": r, "phi_rad": phi_rad, "kpd": kp, "kdd": kd,
              "push": float(push)}
    name = f"{AXES[axis]}-md{md:g}-ray{ray}-s{step}"
    if repeat is not None:
        name, labels = f"{name}-r{repeat}", {**labels, "repeat": int(repeat)}
    return base.replace(
        protocol="zwidth", name=name, tag="", controller=ctl,
        device=base.device.__class__(**{**base.device.__dict__, "environment": env}),
        duration_s=T_PUSH + PUSH_S + WATCH_S, labels=labels,
    )


def verdict(plan, samples) -> dict[str, Any]:
    """The stability verdict of one simulated point (module docstring); a module-level
    function, so parallel workers import it (``engine.summarize_plans``)."""
    lab = plan.labels
    out = {k: lab[k] for k in ("axis", "md_kg", "ray", "step", "r", "phi_rad", "kpd", "kdd")}
    if samples is None or len(samples) == 0:
        return {**out, "stable": False, "growth": math.nan, "decay_1_s": math.nan, "v_late_rms": math.nan}
    axis = AXES.index(lab["axis"])
    col = ("pdot_true_theta_rad_s", "pdot_true_x_m_s", "pdot_true_y_m_s")[axis]
    t = samples["t_s"].to_numpy(dtype=float)
    v = samples[col].to_numpy(dtype=float)
    t_rel = T_PUSH + PUSH_S
    w1 = (t >= t_rel + 0.1) & (t < t_rel + 0.45)
    w2 = (t >= t_rel + 0.55) & (t < t_rel + 1.0)
    completed = bool(w2.any()) and float(t[-1]) >= t_rel + 0.99
    if not (w1.any() and w2.any()):
        return {**out, "stable": False, "growth": math.inf, "decay_1_s": -math.inf, "v_late_rms": math.nan}
    a1 = float(np.sqrt(np.mean(v[w1] ** 2)))
    a2 = float(np.sqrt(np.mean(v[w2] ** 2)))
    floor = V_FLOOR if axis else V_FLOOR / 0.05  # theta: rad/s (a 5 cm lever)
    g = a2 / a1 if a1 > 0 else (math.inf if a2 > 0 else 0.0)
    stable = completed and (a2 <= floor or g < G_STABLE)
    return {**out, "stable": bool(stable), "growth": g, "decay_1_s": math.log(1.0 / g) / 0.5 if 0 < g < math.inf else math.nan,
            "v_late_rms": a2}


def aggregate(runs: Sequence[dict], seeds: Sequence[int]) -> dict[str, Any]:
    """One point's verdict from its runs (one per seed, in the order of ``seeds``; each a
    :func:`verdict` with the run's outcome: ``end_reason``, ...): **stable only if every run is
    stable** (near the boundary whether the oscillation detector stops a run depends on the
    run's draw, not on the gains, docs/zwidth.md: a gain that the device as supervised stops in
    some runs is not renderable). The row is the worst run's (the first unstable one in seed
    order, else the one of the largest growth; ``seed`` says which), its ``wall_s`` the sum
    over the runs; ``n_runs``, ``n_unstable`` and, per run in seed order, ``run_seeds``,
    ``run_stable``, ``run_end_reasons``, ``run_growths`` (``;``-separated; ``run_ids`` when the
    runs were logged). With one seed the row is that run's verdict."""
    runs, seeds = list(runs), [int(s) for s in seeds]
    if not runs or len(runs) != len(seeds):
        raise ValueError(f"aggregate: expected one run per seed, got {len(runs)} runs and {len(seeds)} seeds")
    unstable = [k for k, o in enumerate(runs) if not o["stable"]]

    def growth(k):
        g = float(runs[k]["growth"])
        return -math.inf if math.isnan(g) else g

    w = unstable[0] if unstable else max(range(len(runs)), key=lambda k: (growth(k), -k))
    out = {**runs[w], "stable": not unstable}
    if "wall_s" in out:
        out["wall_s"] = sum(float(o["wall_s"]) for o in runs)
    out.update({
        "n_runs": len(runs), "n_unstable": len(unstable), "seed": seeds[w],
        "run_seeds": ";".join(str(s) for s in seeds),
        "run_stable": ";".join(str(bool(o["stable"])) for o in runs),
        "run_end_reasons": ";".join(str(o.get("end_reason", "")) for o in runs),
        "run_growths": ";".join(f"{float(o['growth']):.4g}" for o in runs),
    })
    if "run_id" in out:
        out["run_ids"] = ";".join(str(o["run_id"]) for o in runs)
    return out


@dataclass
class RayState:
    """One ray's bisection: the bracket ``[lo, hi]`` starts as :func:`initial_bracket` (not
    simulated: ``lo_simulated``, ``hi_simulated`` False) and each end becomes a simulated
    radius when a run there is stable (``lo``) or unstable (``hi``)."""

    axis: int
    md: float
    ray: int
    phi_rad: float
    r_pred: float
    lo: float
    hi: float
    lo_simulated: bool = False
    hi_simulated: bool = False

    def update(self, r: float, stable: bool) -> None:
        if stable:
            self.lo, self.lo_simulated = r, True
        else:
            self.hi, self.hi_simulated = r, True

    @property
    def r_stable(self) -> float:
        """The largest simulated stable radius (0 when no run of the ray was stable: the
        initial bracket's lower end was never simulated and says nothing)."""
        return self.lo if self.lo_simulated else 0.0


def initial_bracket(r_pred: float) -> tuple[float, float]:
    """Where the bisection of a ray starts (neither end simulated)."""
    if r_pred == 0.0:
        return 0.0, 0.25
    if not math.isfinite(r_pred):
        return 0.5 * R_MAX, R_MAX
    return R_LO * r_pred, min(R_HI * r_pred, R_MAX)
