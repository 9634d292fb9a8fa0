"""Validation reports (step, spring, mass) from run logs only, with the thesis' numbers beside ours.

:func:`build` analyses the runs of one validation (the protocol's ``analyze``), draws the
figures (matplotlib Figure objects, returned so tests can inspect them) and writes the
report folder: ``report.md``, every result table as CSV, every figure as PNG,
``report.toml`` with the protocol and the run ids. ``munin report`` calls the same function
on the runs listed in an existing ``report.toml``, so a regenerated report has the same
tables.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import InputError
from munin_cli.protocols import mass as mass_p
from munin_cli.protocols import spring as spring_p
from munin_cli.protocols import step as step_p
from munin_cli.protocols.common import AXES, UNITS, W_HAT_COLUMNS, W_TRUE_COLUMNS, POSE_COLUMNS, ProtocolResult, load_runs, reference_csv, reference_toml
from munin_cli.report.common import (
    MARKDOWN_FILE,
    dedupe_legend,
    markdown_table,
    matplotlib_agg,
    save_figure,
    saturated_segments,
    write_csv,
    write_report_toml,
    write_text,
)

PROTOCOLS = {"step": step_p, "spring": spring_p, "mass": mass_p}
_COLORS = ("tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:cyan")
_VARIANT_COLORS = {"full": "tab:green", "no_mass": "tab:purple", "no_mass_no_friction": "tab:orange"}
_VARIANT_TEXT = {
    "full": "total controller",
    "no_mass": "without mass compensation",
    "no_mass_no_friction": "without mass and friction compensation",
}


def config_from_runs(protocol: str, runs) -> Any:
    mod = PROTOCOLS[protocol]
    return mod.config_from_meta(runs[0][0])


def analyze(protocol: str, runs) -> ProtocolResult:
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if not runs:
        raise InputError(f"{protocol}: no runs to analyse")
    return PROTOCOLS[protocol].analyze(runs, config_from_runs(protocol, runs))


# ----------------------------------------------------------------------------- step figures
def _desired_field(ax, md, kp, kd, ref, xlim, ylim, n=15):
    """Quiver of the desired dynamics ``(pdot, pddot)`` in the phase plane (position, velocity)."""
    X, V = np.meshgrid(np.linspace(*xlim, n), np.linspace(*ylim, n))
    U = V
    W = (kp * (ref - X) - kd * V) / md
    # normalise in axis units so every arrow shows a direction
    sx, sy = (xlim[1] - xlim[0]) or 1.0, (ylim[1] - ylim[0]) or 1.0
    un, wn = U / sx, W / sy
    norm = np.hypot(un, wn)
    norm[norm == 0] = 1.0
    ax.quiver(X, V, un / norm * sx, wn / norm * sy, color="tab:blue", alpha=0.35, angles="xy", gid="desired_field",
              pivot="mid", scale_units="xy", scale=n / 0.6)


def _phase_limits(series_list, i):
    xs = np.concatenate([s["p"][:, i] for s in series_list] + [s["ideal_p"] for s in series_list])
    vs = np.concatenate([s["v"][:, i] for s in series_list] + [s["ideal_v"] for s in series_list])
    xs, vs = xs[np.isfinite(xs)], vs[np.isfinite(vs)]
    pad_x = 0.1 * (xs.max() - xs.min() or 1.0)
    pad_v = 0.1 * (vs.max() - vs.min() or 1.0)
    return (xs.min() - pad_x, xs.max() + pad_x), (vs.min() - pad_v, vs.max() + pad_v)


def step_comparison_figure(runs, axes_present: Sequence[str]):
    """Fig 6-1: per stepped coordinate a column of four panels: response vs time, phase plot
    with the desired-dynamics field and ideal path, cross-coupling in the two others."""
    plt = matplotlib_agg()
    cmp_runs = [(m, df, s) for m, df, s in runs if s.labels.get("group") == "comparison"]
    cols = [a for a in axes_present if any(s.labels["axis"] == a for _, _, s in cmp_runs)]
    fig, axs = plt.subplots(4, len(cols), figsize=(5 * len(cols), 13), squeeze=False)
    for c, axis in enumerate(cols):
        i = AXES.index(axis)
        others = [j for j in range(3) if j != i]
        sel = [(m, df, s) for m, df, s in cmp_runs if s.labels["axis"] == axis]
        series = [step_p.run_series(df, s) for _, df, s in sel]
        a_t, a_ph, a_c1, a_c2 = axs[0, c], axs[1, c], axs[2, c], axs[3, c]
        for (m, df, s), ser in zip(sel, series):
            v = s.labels["variant"]
            col = _VARIANT_COLORS.get(v, "k")
            t = ser["t"]
            a_t.plot(t, ser["p"][:, i], color=col, lw=1.1, label=_VARIANT_TEXT.get(v, v))
            saturated_segments(a_t, t, ser["p"][:, i], ser["sat"])
            a_ph.plot(ser["p"][:, i], ser["v"][:, i], color=col, lw=1.0, label=_VARIANT_TEXT.get(v, v))
            saturated_segments(a_ph, ser["p"][:, i], ser["v"][:, i], ser["sat"])
            for ax_, j in ((a_c1, others[0]), (a_c2, others[1])):
                ax_.plot(t, ser["p"][:, j] - s.device.start_pose[j], color=col, lw=1.0, label=_VARIANT_TEXT.get(v, v))
                saturated_segments(ax_, t, ser["p"][:, j] - s.device.start_pose[j], ser["sat"])
        if series:
            s0, spec0 = series[0], sel[0][2]
            a_t.plot(s0["t"], s0["ideal_p"], "b:", lw=1.4, label="ideal (desired dynamics)")
            a_t.plot(s0["t"], s0["ref"][:, i], color="0.6", lw=0.8, ls="--", label="reference")
            xl, yl = _phase_limits(series, i)
            _desired_field(a_ph, spec0.controller.md[i], spec0.controller.kp[i], spec0.controller.kd[i], s0["ref"][-1, i], xl, yl)
            a_ph.plot(s0["ideal_p"], s0["ideal_v"], "b:", lw=1.4, label="ideal path")
            a_ph.set_xlim(*xl)
            a_ph.set_ylim(*yl)
            for ax_ in (a_c1, a_c2):
                ax_.axhline(0.0, color="b", ls=":", lw=1.2, label="ideal (no coupling)")
        u = UNITS[i]
        a_t.set_title(f"{axis} step: position")
        a_t.set_xlabel("t [s]")
        a_t.set_ylabel(f"p_{axis} [{u}]")
        a_ph.set_title(f"{axis} step: phase")
        a_ph.set_xlabel(f"p_{axis} [{u}]")
        a_ph.set_ylabel(f"pdot_{axis} [{u}/s]")
        for ax_, j in ((a_c1, others[0]), (a_c2, others[1])):
            ax_.set_title(f"{axis} step: cross-coupling {AXES[j]}")
            ax_.set_xlabel("t [s]")
            ax_.set_ylabel(f"p_{AXES[j]} - start [{UNITS[j]}]")
        for ax_ in (a_t, a_ph, a_c1, a_c2):
            ax_.grid(alpha=0.3)
        dedupe_legend(a_t, fontsize=7)
    fig.suptitle("Step responses: total controller and ablations (thesis fig 6-1)")
    fig.tight_layout()
    return fig


def step_grid_figure(runs, scale: float, axes_present: Sequence[str]):
    """Appendix B (figs B-1..B-3) for one KPd scale: per damping ratio a row, per coordinate
    two panels (position vs time with the ideal response, phase plot with the desired field)."""
    plt = matplotlib_agg()
    sel = [(m, df, s) for m, df, s in runs if s.labels.get("group") == "grid" and abs(float(s.labels["kpd_scale"]) - scale) < 1e-12]
    zetas = sorted({float(s.labels["zeta"]) for _, _, s in sel}, reverse=True)
    cols = [a for a in axes_present if any(s.labels["axis"] == a for _, _, s in sel)]
    fig, axs = plt.subplots(len(zetas), 2 * len(cols), figsize=(4.2 * 2 * len(cols), 3.3 * len(zetas)), squeeze=False)
    for r, zeta in enumerate(zetas):
        for c, axis in enumerate(cols):
            i = AXES.index(axis)
            runs_here = [(m, df, s) for m, df, s in sel if s.labels["axis"] == axis and abs(float(s.labels["zeta"]) - zeta) < 1e-12]
            a_t, a_ph = axs[r, 2 * c], axs[r, 2 * c + 1]
            u = UNITS[i]
            for _, df, s in runs_here:
                ser = step_p.run_series(df, s)
                a_t.plot(ser["t"], ser["p"][:, i], color="tab:green", lw=1.1, label="measured")
                saturated_segments(a_t, ser["t"], ser["p"][:, i], ser["sat"])
                a_t.plot(ser["t"], ser["ideal_p"], "b:", lw=1.3, label="ideal")
                xl, yl = _phase_limits([ser], i)
                _desired_field(a_ph, s.controller.md[i], s.controller.kp[i], s.controller.kd[i], ser["ref"][-1, i], xl, yl)
                a_ph.plot(ser["p"][:, i], ser["v"][:, i], color="tab:green", lw=1.0, label="measured")
                saturated_segments(a_ph, ser["p"][:, i], ser["v"][:, i], ser["sat"])
                a_ph.plot(ser["ideal_p"], ser["ideal_v"], "b:", lw=1.3, label="ideal path")
                a_ph.set_xlim(*xl)
                a_ph.set_ylim(*yl)
                kp, kd = s.controller.kp[i], s.controller.kd[i]
            a_t.set_title(f"{axis} step, zeta {zeta:g}: position")
            a_t.set_xlabel("t [s]")
            a_t.set_ylabel(f"p_{axis} [{u}]")
            a_ph.set_title(f"{axis} step, zeta {zeta:g}: phase")
            a_ph.set_xlabel(f"p_{axis} [{u}]")
            a_ph.set_ylabel(f"pdot_{axis} [{u}/s]")
            for ax_ in (a_t, a_ph):
                ax_.grid(alpha=0.3)
            if r == 0 and c == 0:
                dedupe_legend(a_t, fontsize=7)
    fig.suptitle(f"Step responses for KPd = {scale:g} x KPd,max (thesis appendix B); red: a motor saturated")
    fig.tight_layout()
    return fig


def step_figures(runs, result: ProtocolResult, cfg) -> dict:
    figs = {}
    scales = sorted({float(s.labels["kpd_scale"]) for _, _, s in runs if s.labels.get("group") == "grid"}, reverse=True)
    for sc in scales:
        figs[f"step_grid_k{sc:g}".replace(".", "p")] = step_grid_figure(runs, sc, cfg.axes)
    if any(s.labels.get("group") == "comparison" for _, _, s in runs):
        figs["step_comparison"] = step_comparison_figure(runs, cfg.axes)
    return figs


# ----------------------------------------------------------------------------- spring figure
def spring_figure(runs, result: ProtocolResult):
    plt = matplotlib_agg()
    fig, axs = plt.subplots(len(runs) + 1, 1, figsize=(10, 3.2 * (len(runs) + 1)), squeeze=False)
    for r, (meta, df, spec) in enumerate(runs):
        ax = axs[r, 0]
        axis = spec.labels["axis"]
        i = AXES.index(axis)
        t = df["t_s"].to_numpy(dtype=float)
        ax.plot(t, df[W_HAT_COLUMNS[i]].to_numpy(), color="tab:green", lw=0.8, label="estimate W_ext_hat")
        if W_TRUE_COLUMNS[i] in df:
            ax.plot(t, df[W_TRUE_COLUMNS[i]].to_numpy(), color="k", lw=1.0, ls="--", label="true force (simulator)")
        holds = result.tables["holds"]
        hh = holds[holds.run_id == meta.get("run_id", "")]
        hold_s, win_s = float(spec.labels["hold_s"]), float(spec.labels["window_s"])
        for _, h in hh.iterrows():
            t1 = (h.hold + 1) * hold_s
            ax.hlines(h.model_force_N, t1 - win_s, t1, color="tab:red", lw=2.5, label="spring model at measured pose (window)")
        ax.set_title(f"p_{axis}: force estimate")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"F_{axis} [N]")
        ax.grid(alpha=0.3)
        dedupe_legend(ax, fontsize=7)
    ax = axs[-1, 0]
    ours = result.tables["static_force"]
    thesis = reference_csv("table_6_1_static_force.csv")
    ax.bar(np.arange(len(ours)) - 0.2, ours.error_pct.to_numpy(), width=0.4, color="tab:green", label="ours (vs spring model)")
    ax.bar(np.arange(len(thesis)) + 0.2, thesis.error_pct.to_numpy(), width=0.4, color="0.6", label="thesis table 6-1")
    ax.set_title("estimate error per anchor step")
    ax.set_xlabel("row (x rows first, then y)")
    ax.set_ylabel("error [%]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return {"spring_static_force": fig}


# ----------------------------------------------------------------------------- mass figure
def mass_figure(runs, result: ProtocolResult):
    """Fig 6-3: the responses in x and in y, and the spectra with the expected frequencies
    (vertical lines) and the predicted ones (dashed)."""
    plt = matplotlib_agg()
    fig, axs = plt.subplots(3, 1, figsize=(10, 10))
    table = result.tables["desired_mass"]
    mds = sorted({float(s.labels["md_kg"]) for _, _, s in runs})
    color = {md: _COLORS[k % len(_COLORS)] for k, md in enumerate(mds)}
    panel = {"x": axs[0], "y": axs[1]}
    for meta, df, spec in runs:
        axis = spec.labels["axis"]
        i = AXES.index(axis)
        md = float(spec.labels["md_kg"])
        t = df["t_s"].to_numpy(dtype=float)
        x = df[POSE_COLUMNS[i]].to_numpy(dtype=float)
        ls = "--" if axis == "x" else ":"
        panel[axis].plot(t, x, color=color[md], lw=0.9, ls="-", label=f"Md = {md:g} kg")
        dt = float(meta.get("sample_time_s", t[1] - t[0]))
        f, mag = mass_p.spectrum(x, dt, int(spec.labels.get("zero_pad", 8)))
        keep = f <= 40.0
        axs[2].plot(f[keep], mag[keep], color=color[md], ls=ls, lw=1.0, label=f"p_{axis}, Md = {md:g} kg")
    for md in mds:
        sub = table[table.md_kg == md]
        axs[2].axvline(float(sub.expected_rad_s.iloc[0]), color=color[md], lw=1.2, alpha=0.8, label=f"sqrt(k/Md), Md = {md:g} kg")
        for _, row in sub.iterrows():
            axs[2].axvline(float(row.predicted_rad_s), color=color[md], lw=0.8, ls="-.", alpha=0.6)
    for axis, ax in panel.items():
        ax.set_title(f"p_{axis} responses")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"p_{axis} [m]")
        ax.grid(alpha=0.3)
        dedupe_legend(ax, fontsize=7)
    axs[2].set_title(f"spectrum (FFT, {mass_p.WINDOW} window); lines: expected sqrt(k/Md), dash-dot: predicted")
    axs[2].set_xlabel("angular frequency [rad/s]")
    axs[2].set_ylabel("|X| [m]")
    axs[2].grid(alpha=0.3)
    axs[2].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return {"mass_responses": fig}


# ----------------------------------------------------------------------------- markdown
def _thesis_tables(protocol: str, result: ProtocolResult) -> dict[str, pd.DataFrame]:
    """Tables that put the thesis' numbers beside ours."""
    out = {}
    if protocol == "mass":
        ref = reference_csv("table_6_2_desired_mass.csv")
        ours = result.tables["table_6_2"]
        merged = ours.merge(ref.rename(columns={c: f"thesis_{c}" for c in ref.columns if c != "md_kg"}), on="md_kg", how="left")
        out["table_6_2_vs_thesis"] = merged
    elif protocol == "spring":
        ref = reference_csv("table_6_1_static_force.csv")
        ours = result.tables["static_force"]
        rows = []
        for axis in ("p_x", "p_y"):
            o = ours[ours.axis == axis]
            th = ref[ref.direction == axis]
            rows.append({
                "axis": axis,
                "rows": len(o),
                "mean_abs_real_force_N": float(o.real_force_N.abs().mean()) if len(o) else math.nan,
                "mean_abs_error_pct": float(o.error_pct.abs().mean()) if len(o) else math.nan,
                "max_abs_error_pct": float(o.error_pct.abs().max()) if len(o) else math.nan,
                "max_abs_error_true_pct": float(o.error_true_pct.abs().max()) if len(o) else math.nan,
                "thesis_rows": len(th),
                "thesis_mean_abs_real_force_N": float(th.real_force_N.abs().mean()),
                "thesis_mean_abs_error_pct": float(th.error_pct.abs().mean()),
                "thesis_max_abs_error_pct": float(th.error_pct.abs().max()),
            })
        out["table_6_1_vs_thesis"] = pd.DataFrame(rows)
    elif protocol == "step":
        ref = reference_toml()["step_test"]
        cfg_rows = []
        for k, i in zip(AXES, range(3)):
            cfg_rows.append({
                "axis": k,
                "thesis_md": ref["md"][i],
                "thesis_kpd_max": ref["kpd_max"][i],
                "thesis_kpd_0_2": ref["kpd_0_2"][i],
                "thesis_kpd_0_01": ref["kpd_0_01"][i],
                "thesis_comparison_kpd": ref["comparison_kpd"][i],
                "thesis_comparison_kdd": ref["comparison_kdd"][i],
                "thesis_step": ref["steps"][i],
            })
        out["thesis_step_gains"] = pd.DataFrame(cfg_rows)
    return out


def _md_intro(protocol: str, meta0: Mapping, result: ProtocolResult, cfg) -> list[str]:
    lines = []
    prof = meta0.get("plan", {}).get("device", {}).get("profile", "?") or "hardware"
    dev = meta0.get("device", {})
    lines.append(f"Device `{dev.get('name', '?')}` ({dev.get('backend', '?')}, profile `{prof}`), seed {meta0.get('seed')}, "
                 f"observer `{meta0.get('observer_gains', {}).get('name', '?')}` ({meta0.get('observer_gains', {}).get('source', '')}; "
                 f"estimator `{meta0.get('observer_gains', {}).get('estimator', 'thesis')}`, law `{meta0.get('observer_gains', {}).get('law', 'thesis')}`), "
                 f"friction table `{meta0.get('friction_table') or 'none'}`.")
    if not meta0.get("friction_table"):
        lines.append("")
        lines.append("**No friction table was active: the runs had no friction compensation** (run `munin identify-friction` first).")
    lines.append("")
    lines.append(f"Protocol file: `{cfg.source}`. Analysis from the logs only; `munin report <this folder>` regenerates it.")
    return lines


def markdown(protocol: str, runs, result: ProtocolResult, cfg, figures: Mapping[str, Any], extra: Mapping[str, pd.DataFrame]) -> str:
    meta0 = runs[0][0]
    title = {"step": "Step responses of the computed-torque controller (thesis ch 6-1, appendix B)",
             "spring": "Static estimation of the external force (thesis ch 6-2, table 6-1)",
             "mass": "Rendered desired mass on springs (thesis ch 6-3, table 6-2)"}[protocol]
    L = [f"# {title}", ""]
    L += _md_intro(protocol, meta0, result, cfg)
    L.append("")
    n_rep = max(int(s.labels.get("repeat", 0)) for _, _, s in runs) + 1
    L.append(f"Repeats: {n_rep} run(s) per condition (simulator seeds from the validation's seed). Each value below is the "
             "mean over the repeats; the CSV tables also have, per quantity, the standard deviation (`_std`), `_n` and the "
             "95 % confidence interval of the mean (`_ci95_lo`, `_ci95_hi`, Student's t), and the per-run rows (`*_runs.csv`).")
    L.append("")
    if protocol == "step":
        st = result.tables["steps"]
        L.append("Force estimate off; one step at a time from rest at -step/2 to +step/2. Metrics as defined in "
                 "`munin_cli/protocols/step.py`: overshoot and settling (band "
                 f"{100 * cfg.settle_band:g} % of the step) in the stepped coordinate, steady-state error (mean over the last "
                 f"{cfg.steady_window_s:g} s, rad or m), peak cross-coupling (largest excursion in the other coordinates relative to "
                 "their own step size), share of time with a motor saturated after the jump, RMS deviation from the ideal "
                 "(simulated desired dynamics) in rad or m.")
        L.append("")
        L.append("## Fig 6-1 comparison (eqs 6-5..6-7)")
        L.append("")
        L.append(markdown_table(result.tables["comparison_summary"]))
        L.append("")
        cols = ["axis", "variant", "kpd", "kdd", "zeta", "overshoot_pct", "rise_s", "settling_s", "steady_error",
                "cross_theta_peak", "cross_x_peak", "cross_y_peak", "cross_coupling_peak", "saturated_pct", "rms_from_ideal"]
        L.append(markdown_table(st[st.group == "comparison"], cols))
        L.append("")
        L.append("The thesis (fig 6-1) shows these responses as plots only; its claim is that mass and friction "
                 "compensation reduce the cross-coupling. Ours: the comparison summary above (full vs the two ablations).")
        L.append("")
        L.append("## Appendix B grid: KPd in (max, 0.2 max, 0.01 max) x zeta in (1, 0.5, 0.2)")
        L.append("")
        cols_g = ["axis", "kpd_scale", "zeta", "kpd", "kdd", "overshoot_pct", "rise_s", "settling_s", "steady_error",
                  "cross_coupling_peak", "saturated_pct", "rms_from_ideal"]
        L.append(markdown_table(st[st.group == "grid"], cols_g))
        L.append("")
        L.append("Thesis (appendix B): the high stiffness saturates the motors for 5 cm and 0.5 rad steps; the low stiffness "
                 "leaves an error from the friction. Thesis gains beside ours:")
        L.append("")
        L.append(markdown_table(extra["thesis_step_gains"]))
    elif protocol == "spring":
        L.append("Each row: one anchor step; real force = change of the spring model force at the measured pose; estimate = "
                 "change of the mean force estimate over the window; on the simulator also the true force change.")
        L.append("")
        L.append(markdown_table(result.tables["static_force"], ["axis", "step", "anchor_from_m", "anchor_to_m", "real_force_N",
                                                               "estimate_N", "error_N", "error_pct", "true_force_N", "error_true_pct"]))
        L.append("")
        L.append("## Beside the thesis (table 6-1)")
        L.append("")
        L.append(markdown_table(extra["table_6_1_vs_thesis"]))
        L.append("")
        L.append(markdown_table(reference_csv("table_6_1_static_force.csv")))
        if getattr(cfg, "dither_m", 0.0) > 0:
            L.append("")
            L.append(f"Reference dither: {cfg.dither_m * 1000:g} mm at {cfg.dither_hz:g} Hz on the tested axis (not in the thesis).")
    elif protocol == "mass":
        L.append(f"Dominant frequency: {result.notes['window']} window, FFT zero-padded, {result.notes['interpolation']}. "
                 "Predicted: dominant mode of the discrete closed loop with the run's observer (munin_cli/control/predict.py), "
                 "model mass M(0). Decay: fitted damped sinusoid, envelope exp(-decay t) (negative: growing).")
        L.append("")
        L.append(markdown_table(result.tables["desired_mass"], ["md_kg", "axis", "expected_rad_s", "predicted_rad_s", "dominant_rad_s",
                                                               "error_pct", "predicted_error_pct", "dominant_vs_predicted_pct",
                                                               "fit_rad_s", "decay_1_s", "predicted_decay_1_s"]))
        L.append("")
        L.append("`predicted_error_pct` is the part of the error the estimator's design explains; `dominant_vs_predicted_pct` "
                 "is what the device adds.")
        L.append("")
        L.append("## Beside the thesis (table 6-2)")
        L.append("")
        L.append(markdown_table(extra["table_6_2_vs_thesis"]))
    L.append("")
    L.append("## Figures")
    L.append("")
    for name in figures:
        L.append(f"![{name}]({name}.png)")
        L.append("")
    L.append("## Runs")
    L.append("")
    for meta, _, spec in runs:
        L.append(f"- `{meta.get('run_id')}` ({spec.name}, end: {meta.get('end_reason')})")
    L.append("")
    return "\n".join(L)


# ----------------------------------------------------------------------------- build
def build(protocol: str, run_dirs: Sequence[str | Path], out_dir: str | Path, *, info: Mapping[str, Any] | None = None,
          keep_figures: bool = False, progress=None) -> dict:
    """Analyse the runs and write the report folder; returns ``{"dir", "result", "tables",
    "figures" (Figure objects if ``keep_figures``, else names), "files"}``.

    ``progress``: a :class:`munin_cli.progress.Progress` to feed (phases "building the
    report: ..."), None for its own (shown when the build takes over 2 s), False for none."""
    from munin_cli.progress import Progress

    own = progress is None
    prog = Progress(f"report {protocol}") if own else (progress or None)
    try:
        out = _build(protocol, run_dirs, out_dir, info=info, keep_figures=keep_figures, prog=prog)
    except BaseException:
        if own:
            prog.close()
        raise
    if own:
        prog.close("written")
    return out


def _phase(prog, name: str, total=None, unit=None, at: float = 0.0):
    if prog is not None:
        prog.phase(name, total=total, unit=unit, fraction=at)


def _build(protocol, run_dirs, out_dir, *, info, keep_figures, prog) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _phase(prog, f"building the report: reading {len(run_dirs)} runs")
    runs = load_runs(run_dirs)
    for meta, _, _ in runs:
        if meta.get("protocol") != protocol:
            raise InputError(f"run {meta.get('run_id')}: protocol {meta.get('protocol')!r}, expected {protocol!r}")
    cfg = config_from_runs(protocol, runs)
    _phase(prog, "building the report: analysing", at=0.3)
    result = PROTOCOLS[protocol].analyze(runs, cfg)
    _phase(prog, "building the report: drawing the figures", at=0.5)
    fig_runs = [r for r in runs if int(r[2].labels.get("repeat", 0)) == 0]  # one repeat in the figures
    if protocol == "step":
        figs = step_figures(fig_runs, result, cfg)
    elif protocol == "spring":
        figs = spring_figure(fig_runs, result)
    else:
        figs = mass_figure(fig_runs, result)
    extra = _thesis_tables(protocol, result)
    tables = dict(result.tables)
    tables.update(extra)
    files = []
    for name, df in tables.items():
        files.append(write_csv(df, out_dir, name))
    md = markdown(protocol, runs, result, cfg, figs, extra)
    for k, (name, fig) in enumerate(figs.items()):
        _phase(prog, f"building the report: writing figure {k + 1}/{len(figs)}", at=0.7 + 0.3 * k / max(1, len(figs)))
        files.append(out_dir / f"{name}.png")
        fig.savefig(out_dir / f"{name}.png", dpi=100)
    if not keep_figures:
        plt = matplotlib_agg()
        for fig in figs.values():
            plt.close(fig)
    files.append(write_text(out_dir / MARKDOWN_FILE, md))
    rinfo = {
        "kind": "validation",
        "protocol": protocol,
        "report_id": out_dir.name,
        "runs": [str(m.get("run_id")) for m, _, _ in runs],
        "run_dirs": [str(Path(d).resolve()) for d in run_dirs],
        "main_table": result.main,
        "tables": list(tables),
        "figures": list(figs),
    }
    rinfo.update(dict(info or {}))
    files.append(write_report_toml(out_dir, rinfo))
    return {"dir": out_dir, "result": result, "tables": tables, "figures": figs if keep_figures else list(figs), "files": files,
            "runs": rinfo["runs"]}
