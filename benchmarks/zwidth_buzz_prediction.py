"""Does the linear loop predict the oscillation detector's buzz stops of a Z-width map?
(docs/zwidth.md, "Predicting the detector's buzz stops").

The buzz check (munin_cli/oscillation.py) counts, per 50 ms window, the ticks on which the
tick-to-tick change of some motor's commanded current flips sign with a magnitude above
``oscillation_current_step_A`` (0.2 A), and stops the run when they are more than half the
window's ticks. What it sees of a predicted-stable point, from the map's own loop
(``zwidth.loop_parts`` / ``predict.design_loop``, the lightest and the heaviest pose):

- **one encoder count.** Joint ``j`` stepping by one count moves the measured pose by the
  FK's column ``dFK_j q_c`` (at the centre: 30.8 um in x for joints 1 and 3, 11.2 um for 2
  and 4; theta 1.3-2.9 mrad, y 13-29 um); in the loop that is a step of the measurement with
  the true position unchanged, input ``b_n = A[:, 0] - e_0``. The commanded wrench comes out of
  the plant's velocity row (``xd+ = xd + Ts/m (W_c + F)``: ``W_c = m/Ts (A[1] s + b_n[1] n - s[1])``),
  the motor currents of ``W_x`` are ``J^T[:, x] W_x / torque_per_amp`` (minimum-norm torques,
  ``J^T = Jinv (Jinv^T Jinv)^-1``: 0.252 A/N for motors 1 and 3, 0.092 A/N for 2 and 4, so
  0.2 A is 0.79 N of ``W_x``). ``n_alt``: the ticks of that response on which some motor's
  change alternates above the threshold (the held axes' own responses to the count's theta and
  y steps are 0.016 A and less and do not alternate: left out).
- **the push.** The linear loop's handle velocity under the verdict's push (its triangle,
  ``zwidth.push_force``), from rest; joint ``j`` crosses ``|Jinv[j, x] v| Ts / q_c`` counts per tick.
- **the criterion** (isolated counts, no friction): in a window of the detector, the counts
  of each joint times its ``n_alt``; predicted stopped when that exceeds half the window.

It reports how many of the map's buzz-stopped predicted-stable points the criterion
predicts and how many predicted-stable points that are stable in simulation it calls
stopped; the same for thresholds on single features of the loop (the negative real pole
``z_neg``, ``n_alt``, the count response's largest current change); with ``--reseeds`` the
share of runs the detector stops, per point, when the same gains run again with other seeds
(by ``n_alt`` and the map's outcome).

    nice -n 10 .venv/bin/python benchmarks/zwidth_buzz_prediction.py REPORT/points.csv [...] [--reseeds 1,2,3,4 --workers 2]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from munin_cli.protocols import zwidth as zw  # noqa: E402


class BuzzModel:
    """The pieces of the derivation for one device, design and axis (x or y)."""

    def __init__(self, params, design, axis: int = 1, profile: str = "realistic"):
        from munin_cli.model.kinematics import fk, ik_legs, inverse_jacobian
        from munin_cli.session import SafetyLimits

        self.design, self.axis, self.Ts = design, axis, float(design.sample_time_s)
        geo = params.geometry
        p0 = np.zeros(3)
        self.Jinv = np.asarray(inverse_jacobian(geo, p0), dtype=float)
        JT = self.Jinv @ np.linalg.inv(self.Jinv.T @ self.Jinv)
        self.amp_per_N = JT[:, axis] / params.actuation.torque_per_amp  # motor currents per unit wrench on the axis
        s = params.sensing
        self.qc = 2 * math.pi / (s.encoder_cpr * s.quadrature * params.actuation.gear_ratio)
        q0 = np.array([lk.q for lk in ik_legs(geo, p0)])
        self.dmeas = np.array([(fk(geo, q0 + self.qc * e)[axis] - fk(geo, q0 - self.qc * e)[axis]) / 2 for e in np.eye(4)])
        lim = SafetyLimits.from_device(params)  # the device file's [safety] over the defaults
        self.di = float(lim.oscillation_current_step_A)
        self.n_win = max(2, int(round(lim.oscillation_window_s / self.Ts)))
        masses = zw.axis_masses(params, axis)
        self.masses = [float(masses.min()), float(masses.max())]
        self.push = zw.push_force(params, profile, axis)

    def loop(self, md, kp, kd, m):
        from munin_cli.control.predict import design_loop

        L = design_loop(self.design, self.axis, m=m, md=md, kp=kp, kd=kd)
        return L.A, L.B[:, 0]

    def count_response(self, A, m, step, n=60):
        """``W_c`` on the axis after the measurement steps by ``step`` (the true position
        unchanged), ticks 0..n-1."""
        N = A.shape[0]
        bn = A[:, 0] - np.eye(N)[0]
        cw, dw = m / self.Ts * (A[1] - np.eye(N)[1]), m / self.Ts * bn[1]
        s, out = np.zeros(N), np.empty(n)
        for k in range(n):
            out[k] = cw @ s + dw * step
            s = A @ s + bn * step
        return out

    def alternating_ticks(self, w):
        """Ticks of the wrench sequence ``w`` (starting from 0 before it) on which some
        motor's tick-to-tick current change flips sign above the threshold."""
        d = np.outer(np.diff(np.r_[0.0, w]), self.amp_per_N)
        return int(((d[1:] * d[:-1] < 0) & (np.abs(d[1:]) > self.di)).any(axis=1).sum())

    def push_velocity(self, A, B, n=300):
        k0 = int(round(zw.T_PUSH / self.Ts))
        h = int(round(zw.PUSH_S / 2 / self.Ts))
        s, v = np.zeros(A.shape[0]), np.empty(n)
        for k in range(n):
            F = self.push * ((k - k0) / h if k0 <= k < k0 + h else ((k0 + 2 * h - k) / h if k0 + h <= k < k0 + 2 * h else 0.0))
            v[k] = s[1]
            s = A @ s + B * F
        return v

    def features(self, md, kp, kd) -> dict:
        """Per point, the worse of the two poses."""
        out = {"z_neg": 0.0, "n_alt": 0, "di_count_A": 0.0, "coverage": 0.0, "counts_per_window": 0.0}
        for m in self.masses:
            A, B = self.loop(md, kp, kd, m)
            z = np.linalg.eigvals(A)
            neg = z[(np.abs(z.imag) < 1e-9) & (z.real < 0)]
            n_j = []
            for j in range(4):
                w = self.count_response(A, m, self.dmeas[j])
                n_j.append(self.alternating_ticks(w))
                if j == int(np.argmax(np.abs(self.dmeas))):
                    out["di_count_A"] = max(out["di_count_A"], float(np.max(np.abs(np.diff(w)) * np.max(np.abs(self.amp_per_N)))))
            rate = np.abs(np.outer(self.push_velocity(A, B), self.Jinv[:, self.axis])) * self.Ts / self.qc
            for w0 in range(0, len(rate), self.n_win):
                c = rate[w0:w0 + self.n_win].sum(axis=0)
                if float(c @ n_j) > out["coverage"]:
                    out["coverage"], out["counts_per_window"] = float(c @ n_j), float(c.sum())
            out["z_neg"] = max(out["z_neg"], float(-neg.real.min()) if neg.size else 0.0)
            out["n_alt"] = max(out["n_alt"], max(n_j))
        out["predicted_stopped"] = out["coverage"] > self.n_win // 2
        return out


def analyse(points: pd.DataFrame, model: BuzzModel, label: str) -> pd.DataFrame:
    j = points[points.judged & points.predicted_stable].copy().reset_index(drop=True)
    j = pd.concat([j, pd.DataFrame([model.features(r.md_kg, r.kpd, r.kdd) for r in j.itertuples()])], axis=1)
    j["buzz"] = j.detail.fillna("").str.contains("alternated") & ~j.stable
    bz, st = j.buzz, j.stable
    print(f"{label}: {len(j)} judged points predicted stable: {int((~st).sum())} unstable in simulation, {int(bz.sum())} of them "
          f"stopped by the buzz check; {int(st.sum())} stable")
    p = j.predicted_stopped
    print(f"  criterion (counts per window x alternating ticks per count > {model.n_win // 2}): buzz-stopped predicted "
          f"{int((p & bz).sum())} of {int(bz.sum())}, other unstable {int((p & ~st & ~bz).sum())}, stable called stopped "
          f"{int((p & st).sum())} of {int(st.sum())}; counts per window {j.counts_per_window.min():.0f}-{j.counts_per_window.max():.0f}")
    for col in ("z_neg", "n_alt", "di_count_A"):
        vals = np.unique(j[col].round(4))
        for need in (0.5, 0.75, 1.0):
            t = max(t for t in vals if ((j[col].round(4) >= t) & bz).sum() >= need * bz.sum())
            f = j[col].round(4) >= t
            print(f"  {col} >= {t:g}: buzz-stopped {int((f & bz).sum())} of {int(bz.sum())}, stable called stopped "
                  f"{int((f & st).sum())} of {int(st.sum())}")
    return j


def reseed(j: pd.DataFrame, params, seeds, workers: int) -> None:
    """The same gains run again with ``seeds``: per point the share of runs the buzz check stops,
    by ``n_alt`` and by the map's outcome."""
    import tempfile

    from munin_cli.engine import Stores, make_executor, run_and_summarize
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    with tempfile.TemporaryDirectory() as tmp:
        st = Stores(Path(tmp))
        jobs, who = [], []
        for s in seeds:
            base = RunPlan(protocol="zwidth", name="z", device=DevicePlan(**device_plan_fields(params), profile="realistic", seed=s),
                           controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0, observer="")
            for r in j.itertuples():
                plan = zw.point_plan(base, 1, r.md_kg, r.kpd, r.kdd, ray=r.ray, step=r.step, r=r.r, phi_rad=r.phi_rad)
                jobs.append((plan, *st.for_plan(plan)))
                who.append(r.Index)
        with make_executor(workers) as ex:
            res = [f.result() for f in [ex.submit(run_and_summarize, *jb, zw.verdict) for jb in jobs]]
    d = pd.DataFrame({"i": who, "buzz": [("alternated" in (x["detail"] or "")) for x in res]})
    j = j.assign(share=d.groupby("i").buzz.mean())
    print(f"  the same gains, seeds {','.join(map(str, seeds))}: share of runs the buzz check stops")
    for n, g in j.groupby("n_alt"):
        parts = []
        for name, m in (("buzz-stopped in the map", g.buzz), ("stable in the map", g.stable)):
            v = g[m].share
            if len(v):
                parts.append(f"{name}: {len(v)} points, mean {v.mean():.2f} (never {int((v == 0).sum())}, always {int((v == 1).sum())})")
        if parts:
            print(f"    n_alt = {n}: " + "; ".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("points", type=Path, nargs="+", help="a map's points.csv (explore-limits report), thesis design, axis x")
    ap.add_argument("--reseeds", default="", help="run the judged predicted-stable points again with these seeds")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from munin_cli.engine import Stores
    from munin_cli.model.params import load_device

    params = load_device()
    design, _ = Stores(Path("data")).observer("", float(params.sample_time))
    model = BuzzModel(params, design)
    print(f"one count in x: {', '.join(f'{1e6 * v:.1f}' for v in model.dmeas)} um (joints 1-4); current per N of W_x "
          f"{', '.join(f'{v:.3f}' for v in model.amp_per_N)} A; buzz threshold {model.di:g} A, window {model.n_win} ticks; "
          f"push {model.push:.2f} N")
    for path in args.points:
        j = analyse(pd.read_csv(path), model, str(path))
        if args.reseeds:
            reseed(j, params, [int(s) for s in args.reseeds.split(",")], args.workers)


if __name__ == "__main__":
    main()
