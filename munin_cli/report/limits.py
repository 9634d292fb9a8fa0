"""The Z-width report: figure (Colgate and Brown's style), tables, text."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from munin_cli.progress import count
from munin_cli.report.common import MARKDOWN_FILE, markdown_table, matplotlib_agg, save_figure, write_csv, write_report_toml, write_text

_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def figure(pts, pred_dense, dense_angles, axis: int):
    from munin_cli.protocols import zwidth as zw

    plt = matplotlib_agg()
    fig, ax = plt.subplots(figsize=(10.5, 6.0))
    kp_ref, kd_ref = zw.KP_REF[axis], zw.KD_REF[axis]
    for c, (md, radii) in zip(_COLORS, pred_dense.items()):
        r = np.array([min(x, zw.R_MAX) for x in radii])
        ax.plot(r * np.sin(dense_angles) * kd_ref, r * np.cos(dense_angles) * kp_ref, "-", color=c, lw=1.5,
                label=f"Md {md:g} kg: predicted boundary")
        sel = pts[pts.md_kg == md]
        d = sel.kdd / md
        k = sel.kpd / md
        ax.plot(d[sel.stable], k[sel.stable], "o", ms=4, color=c, mfc="none", label=f"Md {md:g} kg: simulated stable")
        ax.plot(d[~sel.stable], k[~sel.stable], "x", ms=5, color=c, label=f"Md {md:g} kg: simulated unstable")
    ax.plot([0, kd_ref, kd_ref], [kp_ref, kp_ref, 0], "k--", lw=1.2, label="thesis box (eqs 6-1..6-4)")
    ax.set_xlabel("Md^-1 KDd [1/s]", fontsize=11)
    ax.set_ylabel("Md^-1 KPd [1/s^2]", fontsize=11)
    ax.set_title(f"Z-width map, axis {zw.AXES[axis]} (renderable: inside the boundary)", fontsize=12)
    ax.set_xlim(0, None)
    ax.set_ylim(0, None)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=1)  # outside: inside it covered the points
    fig.tight_layout()
    return fig


def write_report(out: Path, info: dict, pts, bnd, box, pred_dense, dense_angles, axis: int) -> None:
    from munin_cli.protocols import zwidth as zw

    out = Path(out)
    write_csv(pts, out, "points")
    write_csv(bnd, out, "boundary")
    write_csv(box, out, "thesis_box")
    fig = figure(pts, pred_dense, dense_angles, axis)
    save_figure(fig, out / "zwidth.png", dpi=110)
    n_judged = int(pts.judged.sum())
    L = [f"# Z-width map, axis {info['axis']}", ""]
    L.append(f"Observer/design: {info['observer']}; simulator profile {info['profile']}; {info['rays']} rays x {info['steps']} "
             f"bisection steps per Md; {count(info['n_points'], 'point')} x {count(info['seeds'], 'seed')} = {count(info['runs'], 'simulated run')} in "
             f"{info['wall_simulated_s']:.1f} s; prediction {info['wall_predicted_s']:.1f} s.")
    L.append("")
    L.append("![Z-width](zwidth.png)")
    L.append("")
    L.append("Criteria (`munin_cli/protocols/zwidth.py`): predicted stable when every closed-loop eigenvalue of the discrete "
             "one-axis loop (observer, force-estimate filter, eq 5-4, ZOH, the controller's one-sample structure) lies inside the "
             "unit circle at the lightest and the heaviest pose of the workspace (the free mass's drift pole excepted); "
             "simulated (the spring referenced to the pose the handle holds at the start) stable when the run completed and the "
             f"true handle velocity after a {info['push']:.3g} {'N m' if axis == 0 else 'N'}, {zw.PUSH_S * 1e3:g} ms push "
             f"({zw.PUSH_BREAKAWAY:g} x the axis' breakaway force {info['breakaway']:.3g}, or at least {zw.PUSH_N:g}) decays (rms 0.55-1.0 s after release below {zw.G_STABLE:g} x rms 0.1-0.45 s) or stays below "
             f"{zw.V_FLOOR * 1e3:g} mm/s; otherwise unstable (growing, sustained limit cycle, or stopped by the supervisor). "
             + (f"Every point was simulated with {info['seeds']} seeds (`--seeds`; derived from seed {info['seed']} as repeated "
                "validations derive theirs, the first is the seed itself) and is stable only if all its runs are: near the boundary "
                "whether the oscillation detector stops a run depends on the run's draw (encoder phase, start offset, current "
                "noise); `points.csv` has per point `n_runs`, `n_unstable` and each run's seed, verdict, end reason and growth, its "
                "`growth` and `end_reason` the worst run's (`seed`)."
                if info['seeds'] > 1 else
                f"Every point was simulated once, with seed {info['seed']} (`--seeds N`: with N seeds, stable only if every run is)."))
    L.append("")
    L.append(f"Agreement: of {n_judged} simulated points more than 15 % away from the predicted boundary, "
             f"{info['disagreements']} disagree with the prediction.")
    L.append("")
    inside = int(box.box_within_sim.sum())
    L.append(f"The thesis' box: along {inside} of {len(box)} rays the box lies within the simulated stable region "
             "(the box is conservative there); along the others the box reaches beyond it (optimistic) — `thesis_box.csv`.")
    L.append("")
    L.append("## Boundary per ray")
    L.append("")
    L.append(markdown_table(bnd))
    L.append("")
    L.append(f"Limits file (active): `{info['limits_file']}` keeps {100 * zw.SAFETY:g} % of the simulated stable radius per ray.")
    write_text(out / MARKDOWN_FILE, "\n".join(L))
    write_report_toml(out, {"kind": "zwidth", **{k: v for k, v in info.items() if not isinstance(v, float) or math.isfinite(v)}})
