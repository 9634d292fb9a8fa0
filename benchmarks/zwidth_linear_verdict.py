"""The simulated verdict's own criterion applied to the linear loop (docs/zwidth.md, "The
verdict's criterion on the linear loop"): per point of a map's ``points.csv``, the design's
discrete closed loop (``zwidth.loop_parts``, lightest and heaviest pose) is driven by the
verdict's push (``zwidth.push_force``: the 20 ms triangle, sampled per tick) and judged by
``zwidth.verdict``'s rule on the handle's velocity (rms 0.55-1.0 s after the release over the
rms 0.1-0.45 s after it below ``G_STABLE``, or the late rms below ``V_FLOOR``): a prediction
whose margin is the verdict's, not "every eigenvalue inside the unit circle". Prints the
agreement counts of both predictions against the simulated verdicts on the same judged points
(outside +-15 % of the eigenvalue radius) and on all points.

    .venv/bin/python benchmarks/zwidth_linear_verdict.py REPORT/points.csv [--design NAME --data-dir D]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from munin_cli.protocols import zwidth as zw  # noqa: E402


def push_samples(push: float, Ts: float) -> np.ndarray:
    """The verdict's force per tick: 0 until ``T_PUSH``, a triangle of ``PUSH_S`` peaking at
    ``push``, then 0 for ``WATCH_S`` (the value at each tick's start, held over the tick)."""
    n = int(round((zw.T_PUSH + zw.PUSH_S + zw.WATCH_S) / Ts))
    t = np.arange(n) * Ts
    u = (t - zw.T_PUSH) / (0.5 * zw.PUSH_S)
    return t, push * np.clip(np.where(u <= 1.0, u, 2.0 - u), 0.0, None) * ((t >= zw.T_PUSH) & (t < zw.T_PUSH + zw.PUSH_S))


def linear_verdict(A: np.ndarray, B: np.ndarray, t: np.ndarray, F: np.ndarray, axis: int) -> tuple[bool, float, float]:
    """``(stable, growth, v_late_rms)`` of the linear loop's push response by the verdict's rule."""
    s = np.zeros(A.shape[0])
    v = np.empty(len(t))
    for k in range(len(t)):
        v[k] = s[1]
        s = A @ s + B * F[k]
        if not np.isfinite(s[1]) or abs(s[1]) > 1e6:
            v[k:] = np.inf
            break
    t_rel = zw.T_PUSH + zw.PUSH_S
    w1 = (t >= t_rel + 0.1) & (t < t_rel + 0.45)
    w2 = (t >= t_rel + 0.55) & (t < t_rel + 1.0)
    a1 = float(np.sqrt(np.mean(v[w1] ** 2)))
    a2 = float(np.sqrt(np.mean(v[w2] ** 2)))
    floor = zw.V_FLOOR if axis else zw.V_FLOOR / 0.05
    g = a2 / a1 if a1 > 0 else (np.inf if a2 > 0 else 0.0)
    return bool(np.isfinite(a2) and (a2 <= floor or g < zw.G_STABLE)), g, a2


def classify(points: pd.DataFrame, design, params, profile: str, axis: int = 1) -> pd.DataFrame:
    from munin_cli.control.predict import design_loop

    masses = zw.axis_masses(params, axis)
    mext = [float(masses.min()), float(masses.max())]
    Ts = design.sample_time_s
    push = zw.push_force(params, profile, axis)
    t, F = push_samples(push, Ts)
    parts, Bs = {}, {}
    for md in sorted(points.md_kg.unique()):
        for m in mext:
            parts[(md, m)] = zw.loop_parts(design, axis, md, m)
            Bs[(md, m)] = design_loop(design, axis, m=m, md=md).B[:, 0]
    rows = []
    for r in points.itertuples():
        ok, worst_g, worst_a2 = True, 0.0, 0.0
        for m in mext:
            A0, Akp, Akd = parts[(r.md_kg, m)]
            st, g, a2 = linear_verdict(A0 + r.kpd * Akp + r.kdd * Akd, Bs[(r.md_kg, m)], t, F, axis)
            ok &= st
            worst_g, worst_a2 = max(worst_g, g), max(worst_a2, a2)
        rows.append({"lin_stable": ok, "lin_growth": worst_g, "lin_v_late_rms": worst_a2})
    return pd.concat([points.reset_index(drop=True), pd.DataFrame(rows)], axis=1)


def counts(q: pd.DataFrame, col: str) -> tuple[int, int, int]:
    sim = q.stable.astype(bool)
    pred = q[col].astype(bool)
    return len(q), int((pred & ~sim).sum()), int((~pred & sim).sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("points", type=Path)
    ap.add_argument("--design", default="", help="observer name in --data-dir/observers (default: the thesis design)")
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--profile", default="realistic")
    args = ap.parse_args()
    from munin_cli.engine import Stores
    from munin_cli.model.params import load_device

    params = load_device(REPO / "data" / "devices" / "munin.toml")
    design, _ = Stores(args.data_dir or Path(".")).observer(args.design, float(params.sample_time))
    pts = pd.read_csv(args.points)
    q = classify(pts, design, params, args.profile)
    q["pred_eig"] = q.predicted_stable.astype(bool)
    judged = q[q.judged.astype(bool)]
    print(f"push {zw.push_force(params, args.profile, 1):.3f} N; {len(q)} points, {len(judged)} judged (outside +-15 % of the eigenvalue radius)")
    for name, sel in (("judged", judged), ("all", q)):
        for col, what in (("pred_eig", "eigenvalues inside the unit circle"), ("lin_stable", "the verdict's rule on the linear loop")):
            n, a, b = counts(sel, col)
            print(f"  {name:6s} {what:40s}: {n} points, predicted stable but unstable {a}, predicted unstable but stable {b}")
    both = q[q.judged.astype(bool) & q.pred_eig & ~q.lin_stable]
    print(f"judged points the eigenvalues call stable and the linear verdict unstable: {len(both)} "
          f"(of them unstable in simulation: {int((~both.stable.astype(bool)).sum())})")
    for md in sorted(q.md_kg.unique()):
        s = judged[judged.md_kg == md]
        n1, a1, b1 = counts(s, "pred_eig")
        n2, a2, b2 = counts(s, "lin_stable")
        print(f"  Md {md:g} kg: eigenvalues {a1} / {b1}, linear verdict {a2} / {b2} (of {n1})")


if __name__ == "__main__":
    main()
