"""Describing-function checks of the Z-width prediction against a simulated map (docs/zwidth.md,
"What a describing function says"): per judged point of a map's ``points.csv``

- **quantizer**: the linear loop with the measured position (and so everything the controller
  computes from it) scaled by ``k``; a rounding quantizer's describing function spans
  ``(0, 4/pi]``, so a limit cycle through the encoder is predicted when the loop is unstable
  for some ``k`` in that range. Reported: the upper gain margin at the encoder ``k_up`` and
  whether the loop is unstable somewhere on a grid of ``k`` in ``(0, 1)`` (conditional stability);
- **friction**: for a point whose linear loop is unstable, the viscous damping ``b*`` on the
  handle that makes it marginal (exact ZOH plant ``m xdd = -b xd + u``), the amplitude
  ``A* = 4 Fc / (pi b* w)`` above which Coulomb friction ``Fc`` (the profile's joint levels
  through the inverse Jacobian at the centre) no longer balances it, and the amplitude of the
  unstable mode after the verdict's push in the linear loop; friction-held when below ``A*``.

and the agreement counts each criterion gives. ``--resimulate`` runs the judged points again
(seeds, the buzz check off, the spring's reference at the start pose, another push) to show
what the simulated verdicts depend on.

    .venv/bin/python benchmarks/zwidth_nonlinear_checks.py REPORT/points.csv [--design NAME --data-dir D]
        [--resimulate --seeds 0,1,2,3 [--buzz-off] [--centre-ref] [--push-n N] [--workers 2]]

The resimulated points use the map's protocol (``zwidth.point_plan``: the spring referenced to
the first measured pose, the push ``zwidth.push_force``); ``--centre-ref`` references it to the
centre instead and ``--push-n`` sets another push (the protocol before both: ``--centre-ref
--push-n 0.5``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.linalg import expm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from munin_cli.protocols import zwidth as zw  # noqa: E402

K_DF = 4.0 / math.pi  # the largest describing-function gain of a rounding quantizer
K_LOW = np.linspace(0.02, 0.98, 49)


def _rho(A) -> float:
    z = np.linalg.eigvals(A)
    z = z[np.abs(z - 1.0) > 1e-7]
    return float(np.max(np.abs(z))) if z.size else 0.0


def measurement_scaled(A: np.ndarray, k: float) -> np.ndarray:
    """The loop with the measured position scaled by ``k``: state 0 is the handle's position,
    which reaches the rest of the loop only through the measurement; its own propagation in a
    free ZOH mass is ``x_{n+1} = x_n + ...`` (unit entry in row 0)."""
    e0 = np.zeros(A.shape[0])
    e0[0] = 1.0
    out = A.copy()
    out[:, 0] = e0 + k * (A[:, 0] - e0)
    return out


def with_damper(A: np.ndarray, m: float, b: float, Ts: float) -> np.ndarray:
    """The loop with a viscous damper ``b`` on the handle (exact ZOH of ``m xdd = -b xd + u``):
    the control force's row is recovered from the free mass' rows (``Bd = (Ts^2/2m, Ts/m)``)."""
    n = A.shape[0]
    wc = (A[1] - np.eye(n)[1]) / (Ts / m)
    big = np.zeros((3, 3))
    big[0, 1] = 1.0
    big[1, 1] = -b / m
    big[1, 2] = 1.0 / m
    E = expm(big * Ts)
    out = A.copy()
    out[0:2] = E[:2, :2] @ np.eye(n)[0:2] + np.outer(E[:2, 2], wc)
    return out


def unstable(A) -> bool:
    return _rho(A) >= 1.0 - 1e-12


def encoder_margin(A) -> float:
    """The smallest ``k > 1`` where the measurement-scaled loop is unstable (0 when unstable at 1)."""
    if unstable(A):
        return 0.0
    hi = 1.0
    while hi < 1e3 and not unstable(measurement_scaled(A, 2 * hi)):
        hi *= 2
    if hi >= 1e3:
        return math.inf
    lo, hi = hi, 2 * hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if not unstable(measurement_scaled(A, mid)) else (lo, mid)
    return hi


def friction_ratio(A, B, m, Ts, fc, push: float = zw.PUSH_N) -> float:
    """The unstable mode's amplitude after the push over ``A*`` (0 when linearly stable; inf
    when no damper stabilises the loop)."""
    if not unstable(A):
        return 0.0
    hi = 1.0
    while hi < 4e3 and unstable(with_damper(A, m, hi, Ts)):
        hi *= 2
    if hi >= 4e3:
        return math.inf
    lo = 0.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if unstable(with_damper(A, m, mid, Ts)) else (lo, mid)
    zb = np.linalg.eigvals(with_damper(A, m, hi, Ts))
    zb = zb[np.abs(zb - 1.0) > 1e-7]
    w = abs(np.angle(zb[np.argmax(np.abs(zb))])) / Ts
    a_star = 4.0 * fc / (math.pi * hi * max(w, 1e-9))
    z, V = np.linalg.eig(A)
    k = int(np.argmax(np.abs(z) * (np.abs(z - 1.0) > 1e-7)))
    s = np.zeros(A.shape[0])
    for _ in range(int(round(zw.PUSH_S / Ts))):
        s = A @ s + B * push
    amp = (2.0 if abs(z[k].imag) > 1e-12 else 1.0) * abs(np.linalg.solve(V, s)[k] * V[0, k])
    return amp / a_star


def criteria(points: pd.DataFrame, design, params, axis: int = 1) -> pd.DataFrame:
    from munin_cli.control.predict import design_loop
    from munin_cli.model.kinematics import inverse_jacobian
    from munin_cli.sim.profiles import load_profile

    prof = load_profile(params, "realistic")
    col = np.abs(np.asarray(inverse_jacobian(params.geometry, [0.0, 0.0, 0.0]))[:, axis])
    fc = 0.5 * (col @ np.asarray(prof.coulomb_pos_Nm) + col @ np.asarray(prof.coulomb_neg_Nm))
    masses = zw.axis_masses(params, axis)
    mext = [float(masses.min()), float(masses.max())]
    Ts = design.sample_time_s
    parts = {}
    for md in sorted(points.md_kg.unique()):
        for m in mext:
            parts[(md, m)] = zw.loop_parts(design, axis, md, m)
    rows = []
    for r in points.itertuples():
        k_up, cond, fr, lin = math.inf, False, 0.0, True
        for m in mext:
            A0, A_kp, A_kd = parts[(r.md_kg, m)]
            A = A0 + r.kpd * A_kp + r.kdd * A_kd
            lin &= not unstable(A)
            k_up = min(k_up, encoder_margin(A))
            cond |= (not unstable(A)) and any(unstable(measurement_scaled(A, k)) for k in K_LOW)
            B = design_loop(design, axis, m=m, md=r.md_kg, kp=r.kpd, kd=r.kdd).B[:, 0]
            fr = max(fr, friction_ratio(A, B, m, Ts, fc, float(getattr(r, "push", zw.PUSH_N))))
        rows.append({"linear_stable_here": lin, "k_up": k_up, "unstable_for_k_below_1": cond, "push_over_a_star": fr})
    print(f"Coulomb friction in the axis at the centre: {fc:.3f} N (static {fc * float(np.mean(prof.stribeck_ratio)):.3f} N); "
          f"the verdict's push {float(points.push.iloc[0]) if 'push' in points else zw.PUSH_N:.3g} N for {zw.PUSH_S * 1e3:.0f} ms")
    return pd.concat([points.reset_index(drop=True), pd.DataFrame(rows)], axis=1)


def report(q: pd.DataFrame) -> None:
    j = q[q.judged]
    a0 = j.predicted_stable & ~j.stable
    b0 = ~j.predicted_stable & j.stable
    print(f"map: {len(j)} judged, {int(a0.sum())} predicted stable but unstable in simulation, {int(b0.sum())} the other way")
    print("k_up (encoder gain margin) of the judged points predicted stable: stable in simulation "
          f"{j[j.predicted_stable & j.stable].k_up.min():.2f}-{j[j.predicted_stable & j.stable].k_up.max():.2f}, "
          f"unstable {j[a0].k_up.min():.2f}-{j[a0].k_up.max():.2f}" if a0.any() else "")
    rules = {
        "linear, at the point's own gains": j.linear_stable_here,
        "quantizer DF, k in [1, 4/pi]": j.linear_stable_here & (j.k_up > K_DF),
        "quantizer DF, k in (0, 4/pi]": j.linear_stable_here & (j.k_up > K_DF) & ~j.unstable_for_k_below_1,
        "friction DF (push below A*)": j.linear_stable_here | (j.push_over_a_star < 1.0),
    }
    for name, ps in rules.items():
        a1, b1 = ps & ~j.stable, ~ps & j.stable
        print(f"  {name}: of the {int(a0.sum())} removed {int((a0 & ~a1).sum())}, of the {int(b0.sum())} removed "
              f"{int((b0 & ~b1).sum())}; new: predicted stable, unstable {int((a1 & ~a0).sum())}, predicted unstable, stable "
              f"{int((b1 & ~b0).sum())}")


def resimulate(points, params, observer: str, data_dir: Path, seeds, buzz_off: bool, centre_ref: bool, push_n, workers: int):
    from munin_cli.engine import Stores, make_executor, run_and_summarize
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    j = points[points.judged]
    st = Stores(data_dir)
    jobs, meta = [], []
    for s in seeds:
        base = RunPlan(protocol="zwidth", name="z", device=DevicePlan(**device_plan_fields(params), profile="realistic", seed=s),
                       controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0, observer=observer)
        for r in j.itertuples():
            plan = zw.point_plan(base, 1, r.md_kg, r.kpd, r.kdd, ray=r.ray, step=r.step, r=r.r, phi_rad=r.phi_rad, push=push_n)
            if centre_ref:  # the spring's reference at the centre, not at the first measured pose (the earlier protocol)
                plan = plan.replace(controller=dataclasses.replace(plan.controller, p_ref=(0.0, 0.0, 0.0)))
            prm, obs, fr = st.for_plan(plan)
            if buzz_off:
                prm = copy.deepcopy(prm)
                prm.extra.setdefault("safety", {})["oscillation_current_step_A"] = 50.0
            jobs.append((plan, prm, obs, fr))
            meta.append({"seed": s, "predicted_stable": r.predicted_stable})
    with make_executor(workers) as ex:
        res = [f.result() for f in [ex.submit(run_and_summarize, *jb, zw.verdict) for jb in jobs]]
    d = pd.concat([pd.DataFrame(meta), pd.DataFrame(res)[["end_reason", "stable", "n_samples"]]], axis=1)
    what = (f"push {plan.labels['push']:.3g} N" + (", buzz check off" if buzz_off else "")
            + (", reference at the centre" if centre_ref else ", reference at the start pose"))
    for s in seeds:
        e = d[d.seed == s]
        a = e.predicted_stable & ~e.stable
        print(f"  seed {s} ({what}): predicted stable, unstable {int(a.sum())} ({int((a & (e.end_reason != 'completed')).sum())} "
              f"stopped, {int((a & (e.end_reason != 'completed') & (e.n_samples <= int(zw.T_PUSH / 1e-3))).sum())} of them before "
              f"the push); predicted unstable, stable {int((~e.predicted_stable & e.stable).sum())}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("points", type=Path)
    ap.add_argument("--design", default="", help="observer name in --data-dir/observers (default: the thesis design)")
    ap.add_argument("--data-dir", type=Path, default=Path("data"))
    ap.add_argument("--resimulate", action="store_true")
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--buzz-off", action="store_true")
    ap.add_argument("--centre-ref", action="store_true")
    ap.add_argument("--push-n", type=float, default=None, help="the push [N] (default: the protocol's, zwidth.push_force)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from munin_cli.engine import Stores
    from munin_cli.model.params import load_device

    params = load_device()
    points = pd.read_csv(args.points)
    design, _ = Stores(args.data_dir).observer(args.design, float(params.sample_time))
    if args.resimulate:
        resimulate(points, params, args.design, args.data_dir, [int(s) for s in args.seeds.split(",")], args.buzz_off,
                   args.centre_ref, args.push_n, args.workers)
        return
    report(criteria(points, design, params))


if __name__ == "__main__":
    main()
