"""Friction reports: the plot of thesis fig 4-3 per joint, the table, and table comparisons.

:func:`write_table_report` writes, under ``<reports-dir>/friction/<table-id>/``:

- ``friction.md``: what was identified, the spread definition, the near-zero criterion with
  its numbers, the kept and dropped velocities, the fit with 95 % confidence intervals and the
  table itself;
- ``joint<j>.png``: measured per-run points (+), their mean with the run-to-run spread
  (error bars, +-1 std), dropped points (x), the lookup line as the controller evaluates it,
  the Coulomb + viscous + Stribeck fit, and the simulator's truth when logged;
- ``table.csv``: the table rows.

:func:`write_compare_report` writes ``compare.md`` and ``compare.png`` (both tables' lookups
and spreads per joint, and their difference against the change threshold).

Figures are drawn on matplotlib's Agg canvas (no display needed).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from munin_cli.friction_store import StoredTable
from munin_cli.report.common import grid_layout, use_report_style
from munin_cli.protocols.friction import FIT_PARAMS, fit_torque

_DIRS = (("pos", "+", 1.0), ("neg", "-", -1.0))


def _fit_of(meta: Mapping[str, Any], j: int, key: str) -> dict | None:
    f = meta.get("fit", {}).get(f"joint{j}", {}).get(key)
    return f if isinstance(f, dict) and f.get("ok") else None


def joint_figure(st: StoredTable, j: int) -> Figure:
    """Fig 4-3 style plot of one joint of a stored table."""
    use_report_style()
    fig = Figure(figsize=(8.0, 5.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    rows = st.rows[st.rows.joint == j].sort_values("velocity_rad_s")
    kept = rows[rows.kept.astype(bool)]
    dropped = rows[~rows.kept.astype(bool)]
    if st.points is not None:
        pj = st.points[st.points.joint == j]
        ax.plot(pj.velocity_rad_s, pj.torque_Nm * 1e3, "+", color="tab:blue", ms=7, label="measured (per run)")
    ax.errorbar(
        kept.velocity_rad_s, kept.torque_Nm * 1e3, yerr=kept.spread_Nm.fillna(0) * 1e3, fmt="o", ms=3,
        color="tab:blue", mfc="white", capsize=3, label="mean ± spread (1 std)",
    )
    if len(dropped):
        ax.plot(dropped.velocity_rad_s, dropped.torque_Nm * 1e3, "x", color="0.5", ms=8, label="dropped (near zero)")
    vmax = float(np.max(np.abs(rows.velocity_rad_s))) * 1.1
    vv = np.linspace(-vmax, vmax, 801)
    lut = st.table.evaluate(j - 1, vv)
    ax.plot(vv, lut * 1e3, "-", color="tab:red", lw=1.5, label="lookup table (controller)")
    for key, _, sign in _DIRS:
        f = _fit_of(st.meta, j, key)
        if f is None:
            continue
        side = vv[(vv * sign) > 0]
        ax.plot(side, fit_torque(f, side) * 1e3, "--", color="tab:green", lw=1.2,
                label="fit: Coulomb + viscous + Stribeck" if key == "pos" else None)
    if "true_torque_Nm" in rows and np.isfinite(rows.true_torque_Nm).any():
        ax.plot(rows.velocity_rad_s, rows.true_torque_Nm * 1e3, ".", color="k", ms=4, label="simulator truth (logged)")
    ax.axhline(0, color="0.8", lw=0.8)
    ax.axvline(0, color="0.8", lw=0.8)
    ax.set_xlabel("joint velocity [rad/s]")
    ax.set_ylabel("friction torque to overcome [mN m]")
    ax.set_title(f"Joint {j} friction ({st.id})")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")  # the lower right quadrant is empty (friction opposes the motion)
    grid_layout(fig)  # tight_layout's margins from the label sizes (it measured every artist: 85 ms of 120 per figure)
    return fig


def _fmt_ci(f: Mapping[str, Any], name: str, scale: float, digits: int) -> str:
    lo, hi = f.get(name + "_ci95", [math.nan, math.nan])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"{f[name] * scale:.{digits}f} (not identified)"
    return f"{f[name] * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def table_markdown(st: StoredTable) -> str:
    m = st.meta
    crit = m.get("criterion", {})
    lines = [
        f"# Friction table {st.id}",
        "",
        f"- device: {m.get('device', {}).get('name', '?')} ({m.get('device', {}).get('file', '')}, sha256 {str(m.get('device', {}).get('sha256', ''))[:12]})",
        f"- created: {m.get('created_utc', '')}; tag: {m.get('tag', '') or '-'}; backend: {m.get('backend', '?')}"
        + (f"; profile: {m['profile']}" if m.get("profile") else ""),
        f"- joints: {', '.join(str(j) for j in st.joints)}; runs: {m.get('n_runs', '?')}; active: {'yes' if st.active else 'no'}",
        *(
            [f"- joints without a table: {', '.join(str(j) for j in range(1, 5) if j not in st.joints)}; friction compensation "
             "uses zero friction for them"]
            if len(st.joints) < 4 else []
        ),
        f"- protocol: {m.get('protocol', {}).get('source', '')} (sha256 {str(m.get('protocol', {}).get('sha256', ''))[:12]})",
        f"- torque: mean control torque tau = gear_ratio x torque_constant x i (applied current) over each "
        f"constant-velocity segment without its first {m.get('protocol', {}).get('discard_s', '?')} s (thesis ch 4-2-2)",
        f"- spread: {m.get('spread', '')}",
    ]
    if crit.get("coverage"):
        lines.append(f"- samples per window: {crit['coverage']}")
    lines += [
        "",
        "## Near-zero velocities (thesis ch 4-2-2)",
        "",
        f"Rule: {crit.get('rule', '')}, i.e. {crit.get('meaning', '')}. Ts = {crit.get('sample_time_s', '?')} s; "
        f"J_joint from the {crit.get('joint_inertia_source', '')}.",
        "",
        "| joint | J_joint [kg m²] | direction | tau_level [mN m] | threshold [rad/s] | dropped velocities [rad/s] |",
        "|---|---|---|---|---|---|",
    ]
    for j in st.joints:
        cj = crit.get(f"joint{j}", {})
        for key, sym, _ in _DIRS:
            d = cj.get(key, {})
            dv = ", ".join(f"{v:+g}" for v in d.get("dropped_rad_s", [])) or "none"
            lines.append(
                f"| {j} | {cj.get('joint_inertia_kg_m2', math.nan):.4e} | {sym} | {d.get('tau_level_Nm', math.nan) * 1e3:.2f} | "
                f"{d.get('threshold_rad_s', math.nan):.4f} | {dv} |"
            )
    lines += [
        "",
        "## Fit (cross-check): |tau| = Fc + (Fs - Fc) exp(-(|v|/vs)²) + b |v|, per joint and direction",
        "",
        "scipy.optimize.curve_fit on the kept per-run points; 95 % confidence intervals from the covariance "
        "and Student's t.",
        "",
        "| joint | dir | Fc [mN m] | Fs [mN m] | vs [rad/s] | b [mN m s/rad] | rms residual [mN m] | n |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for j in st.joints:
        for key, sym, _ in _DIRS:
            f = m.get("fit", {}).get(f"joint{j}", {}).get(key, {})
            if not f.get("ok"):
                lines.append(f"| {j} | {sym} | fit failed: {f.get('message', '')} | | | | | {f.get('n_points', 0)} |")
                continue
            lines.append(
                f"| {j} | {sym} | {_fmt_ci(f, FIT_PARAMS[0], 1e3, 2)} | {_fmt_ci(f, FIT_PARAMS[1], 1e3, 2)} | "
                f"{_fmt_ci(f, FIT_PARAMS[2], 1, 3)} | {_fmt_ci(f, FIT_PARAMS[3], 1e3, 2)} | "
                f"{f['rms_residual_Nm'] * 1e3:.3f} | {f['n_points']} |"
            )
    truth = "true_torque_Nm" in st.rows and np.isfinite(st.rows.true_torque_Nm).any()
    lines += ["", "## Table", ""]
    for j in st.joints:
        lines.append(f"![joint {j}](joint{j}.png)")
    lines += [
        "",
        "| joint | velocity [rad/s] | torque [mN m] | spread [mN m] | max-min [mN m] | runs | kept | missing [%] | gap [ms] |"
        + (" truth [mN m] | error [mN m] |" if truth else ""),
        "|---|---|---|---|---|---|---|---|---|" + ("---|---|" if truth else ""),
    ]
    cover = "missing_fraction" in st.rows
    for _, r in st.rows.sort_values(["joint", "velocity_rad_s"]).iterrows():
        row = (
            f"| {int(r.joint)} | {r.velocity_rad_s:+.3f} | {r.torque_Nm * 1e3:.3f} | {r.spread_Nm * 1e3:.3f} | "
            f"{r.range_Nm * 1e3:.3f} | {int(r.n_runs)} | {'yes' if r.kept else 'no'} | "
            + (f"{r.missing_fraction * 100:.1f} | {r.max_gap_s * 1e3:.0f} |" if cover else "- | - |")
        )
        if truth:
            row += f" {r.true_torque_Nm * 1e3:.3f} | {(r.torque_Nm - r.true_torque_Nm) * 1e3:+.3f} |"
        lines.append(row)
    src = m.get("source_runs", [])
    lines += ["", f"Source runs ({len(src)}): " + ", ".join(f"`{s}`" for s in src), ""]
    return "\n".join(lines)


def table_report_dir(st: StoredTable, reports_dir: str | Path) -> Path:
    """Where the report of table ``st`` goes: ``<reports_dir>/friction/<table-id>/``."""
    return Path(reports_dir) / "friction" / st.id


def write_table_report(st: StoredTable, reports_dir: str | Path) -> dict[str, Any]:
    """Write the report of one table under :func:`table_report_dir`."""
    out = table_report_dir(st, reports_dir)
    out.mkdir(parents=True, exist_ok=True)
    pngs = []
    from munin_cli.report.common import save_figure

    for j in st.joints:
        fig = joint_figure(st, j)
        p = out / f"joint{j}.png"
        save_figure(fig, p, dpi=110, close=False)
        pngs.append(p)
    csv = out / "table.csv"
    st.rows.sort_values(["joint", "velocity_rad_s"]).to_csv(csv, index=False)
    md = out / "friction.md"
    md.write_text(table_markdown(st), encoding="utf-8")
    return {"dir": out, "markdown": md, "figures": pngs, "csv": csv}


def compare_figure(a: StoredTable, b: StoredTable, comparison: Mapping[str, Any]) -> Figure:
    joints = [c["joint"] for c in comparison["joints"]]
    n = max(1, len(joints))
    use_report_style()
    fig = Figure(figsize=(12.0, 3.3 * n))
    FigureCanvasAgg(fig)
    for row, c in enumerate(comparison["joints"]):
        j = c["joint"]
        ax = fig.add_subplot(n, 2, 2 * row + 1)
        for st, color, name in ((a, "tab:blue", "A"), (b, "tab:red", "B")):
            r = st.rows[(st.rows.joint == j) & st.rows.kept.astype(bool)].sort_values("velocity_rad_s")
            vmax = float(np.max(np.abs(r.velocity_rad_s)))
            vv = np.linspace(-vmax, vmax, 401)
            ax.plot(vv, st.table.evaluate(j - 1, vv) * 1e3, "-", color=color, lw=1.2, label=f"{name}: {st.id}")
            ax.errorbar(r.velocity_rad_s, r.torque_Nm * 1e3, yerr=r.spread_Nm.fillna(0) * 1e3, fmt="o", ms=2.5, color=color, capsize=2)
        ax.set_title(f"joint {j}: {'CHANGED' if c['changed'] else 'unchanged' if c.get('compared', True) else 'not compared'}")
        ax.set_xlabel("velocity [rad/s]")
        ax.set_ylabel("torque [mN m]")
        ax.grid(True, alpha=0.3)
        if row == 0:  # one legend for the figure, above the panels (not over a curve)
            h, lab = ax.get_legend_handles_labels()
            fig.legend(h, lab, loc="upper center", ncol=2, frameon=False)
        ax2 = fig.add_subplot(n, 2, 2 * row + 2)
        v = np.asarray(c["velocities_rad_s"], dtype=float)
        d = np.asarray(c["difference_Nm"], dtype=float)
        lo = np.asarray(c["ci95_lo_Nm"], dtype=float)
        hi = np.asarray(c["ci95_hi_Nm"], dtype=float)
        fl = np.asarray(c["flagged"], dtype=bool)
        yerr = np.vstack([np.nan_to_num(d - lo), np.nan_to_num(hi - d)]) * 1e3
        ax2.errorbar(v, d * 1e3, yerr=yerr, fmt="o", ms=3, color="k", capsize=2, lw=1, label="B - A, 95 % CI")
        if fl.any():
            ax2.plot(v[fl], d[fl] * 1e3, "o", ms=6, mfc="none", color="tab:red", label="flagged")
        fl_nm = comparison["floor_Nm"] * 1e3
        ax2.axhline(fl_nm, ls=":", color="tab:orange", label="practical difference")
        ax2.axhline(-fl_nm, ls=":", color="tab:orange")
        ax2.axhline(0, color="0.8", lw=0.8)
        ax2.set_xlabel("velocity [rad/s]")
        ax2.set_ylabel("difference [mN m]")
        ax2.grid(True, alpha=0.3)
        ax2.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, frameon=False, borderaxespad=0.2)  # above the axes
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_size_inches()[1]))
    return fig


def compare_markdown(a: StoredTable, b: StoredTable, comparison: Mapping[str, Any]) -> str:
    lines = [
        "# Friction comparison",
        "",
        f"- A: {a.id} ({a.meta.get('created_utc', '')}, tag {a.meta.get('tag', '') or '-'})",
        f"- B: {b.id} ({b.meta.get('created_utc', '')}, tag {b.meta.get('tag', '') or '-'})",
        f"- test: {comparison['test']}",
        f"- why: {comparison.get('rationale', '')}",
        "",
        "![overlay](compare.png)",
        "",
        "B - A is the difference of the signed torques (the torque to overcome friction carries the velocity's sign): "
        "at a negative velocity, B - A < 0 is more friction in B. The column 'friction in B' says it as a change of "
        "the magnitude, |B| - |A|.",
        "",
        "| joint | changed | largest B - A [mN m] | at [rad/s] | friction in B | 95 % CI [mN m] | Holm p there | velocities flagged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in comparison["joints"]:
        if not c.get("compared", True):
            lines.append(f"| {c['joint']} | not compared (no velocity kept in both tables) | | | | | | |")
            continue
        lo, hi = c["ci95_at_max_Nm"]
        mag = c.get("magnitude_change_at_max_Nm", math.nan)
        in_b = f"{mag * 1e3:+.3f} mN m ({'higher' if mag > 0 else 'lower' if mag < 0 else 'same'})" if math.isfinite(mag) else "-"
        lines.append(
            f"| {c['joint']} | {'yes' if c['changed'] else 'no'} | {c['max_difference_Nm'] * 1e3:+.3f} | "
            f"{c['max_difference_at_rad_s']:+g} | {in_b} | [{lo * 1e3:+.3f}, {hi * 1e3:+.3f}] | {c['p_holm_at_max']:.2g} | "
            f"{c['n_flagged']} of {c['n_velocities']} |"
        )
    lines += ["", "Per velocity:", "", "| joint | velocity [rad/s] | B - A [mN m] | 95 % CI [mN m] | p | Holm p | flagged |",
              "|---|---|---|---|---|---|---|"]
    for c in comparison["joints"]:
        for v, d, lo, hi, p, q, f in zip(c["velocities_rad_s"], c["difference_Nm"], c["ci95_lo_Nm"], c["ci95_hi_Nm"], c["p"],
                                         c["p_holm"], c["flagged"]):
            lines.append(f"| {c['joint']} | {v:+g} | {d * 1e3:+.3f} | [{lo * 1e3:+.3f}, {hi * 1e3:+.3f}] | {p:.2g} | {q:.2g} | "
                         f"{'yes' if f else 'no'} |")
    return "\n".join(lines) + "\n"


def write_compare_report(a: StoredTable, b: StoredTable, comparison: Mapping[str, Any], reports_dir: str | Path) -> dict[str, Any]:
    out = Path(reports_dir) / "friction" / f"compare-{a.id}--{b.id}"
    out.mkdir(parents=True, exist_ok=True)
    fig = compare_figure(a, b, comparison)
    png = out / "compare.png"
    from munin_cli.report.common import save_figure

    save_figure(fig, png, dpi=100, close=False)
    md = out / "compare.md"
    md.write_text(compare_markdown(a, b, comparison), encoding="utf-8")
    return {"dir": out, "markdown": md, "figure": png}
