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

from munin_cli.progress import count
from munin_cli.errors import InputError
from munin_cli.protocols import mass as mass_p
from munin_cli.protocols import spring as spring_p
from munin_cli.protocols import step as step_p
from munin_cli.protocols.common import AXES, UNITS, W_HAT_COLUMNS, W_TRUE_COLUMNS, POSE_COLUMNS, ProtocolResult, load_runs, reference_csv, reference_toml
from munin_cli.report.common import (
    MARKDOWN_FILE,
    dedupe_legend,
    fewer_ticks,
    grid_layout,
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


# ----------------------------------------------------------------------------- analysis memo
# The analysis of a validation's run folders, kept in this process for the next caller that
# asks for the same folders unchanged: a campaign analyses each validation once to write its
# report and then again for the campaign report; with 5 repeats that second pass (reading 220
# logs back and fitting them again) took a third of the campaign's time. Keyed by the protocol,
# the include-unfinished setting and each folder's fingerprint (resolved path; size and mtime
# of run.toml and of every file under samples/), so a folder that changed since (a rewritten
# run.toml, a part added, removed or replaced) is analysed again. Nothing is kept on disk:
# another process recomputes from the logs.
_MEMO: dict = {}
_MEMO_MAX = 8


def _fingerprint(run_dirs) -> tuple | None:
    import os

    fp = []
    for d in run_dirs:
        d = Path(d)
        try:
            st = (d / "run.toml").stat()
            with os.scandir(d / "samples") as it:
                files = sorted((e.name, e.stat().st_size, e.stat().st_mtime_ns) for e in it)
            fp.append((str(d.resolve()), st.st_size, st.st_mtime_ns, tuple(files)))
        except OSError:
            return None  # not readable as a run folder: never memoised
    return tuple(fp)


def analysis_key(protocol: str, run_dirs):
    """The memo's key of an analysis of ``run_dirs`` now (None: a folder is not readable as a
    run folder, never memoised); take it before reading the folders."""
    from munin_cli.protocols.common import _INCLUDE_UNFINISHED

    fp = _fingerprint(run_dirs)
    return None if fp is None else (protocol, bool(_INCLUDE_UNFINISHED.get()), fp)


def _copy_result(res: ProtocolResult) -> ProtocolResult:
    import copy

    return ProtocolResult(res.protocol, {k: v.copy() for k, v in res.tables.items()}, res.main, copy.deepcopy(res.notes), res.runs_table)


def remember_analysis(key, result: ProtocolResult, left_out=(), unfinished=()) -> None:
    """Keep ``result`` (the analysis of the folders of ``key``, :func:`analysis_key` taken
    before they were read, with the runs left out and the unfinished ones included) for
    :func:`recall_analysis`."""
    if key is None:
        return
    _MEMO.pop(key, None)
    _MEMO[key] = (_copy_result(result), [dict(e) for e in left_out], [dict(e) for e in unfinished])
    while len(_MEMO) > _MEMO_MAX:
        _MEMO.pop(next(iter(_MEMO)))


def recall_analysis(key):
    """``(result, left_out, unfinished)`` of an earlier analysis with this :func:`analysis_key`
    (the same protocol and folders, unchanged since, the same include-unfinished setting); else
    None. The result is a copy (the caller may change its tables)."""
    hit = _MEMO.get(key) if key is not None else None
    if hit is None:
        return None
    res, left_out, unfinished = hit
    return _copy_result(res), [dict(e) for e in left_out], [dict(e) for e in unfinished]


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
    fig, axs = plt.subplots(4, len(cols), figsize=(6.2 * len(cols), 16), squeeze=False)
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
        dedupe_legend(a_t)
    fig.suptitle("Step responses: total controller and ablations (thesis fig 6-1)")
    fewer_ticks(fig.axes, x=False)  # time axes keep matplotlib's density (the step is in the first 0.3 s)
    fewer_ticks(axs[1, :])  # the phase planes' position axes
    grid_layout(fig)  # tight_layout's margins without measuring every artist (it took 2.3 s of the 6.5 s)
    return fig


def step_grid_figure(runs, scale: float, axes_present: Sequence[str]):
    """Appendix B (figs B-1..B-3) for one KPd scale: per damping ratio a row, per coordinate
    two panels (position vs time with the ideal response, phase plot with the desired field)."""
    plt = matplotlib_agg()
    sel = [(m, df, s) for m, df, s in runs if s.labels.get("group") == "grid" and abs(float(s.labels["kpd_scale"]) - scale) < 1e-12]
    zetas = sorted({float(s.labels["zeta"]) for _, _, s in sel}, reverse=True)
    cols = [a for a in axes_present if any(s.labels["axis"] == a for _, _, s in sel)]
    fig, axs = plt.subplots(len(zetas), 2 * len(cols), figsize=(5.4 * 2 * len(cols), 4.4 * len(zetas)), squeeze=False)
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
            a_t.set_title(f"{axis} step, zeta {zeta:g}: position")
            a_t.set_xlabel("t [s]")
            a_t.set_ylabel(f"p_{axis} [{u}]")
            a_ph.set_title(f"{axis} step, zeta {zeta:g}: phase")
            a_ph.set_xlabel(f"p_{axis} [{u}]")
            a_ph.set_ylabel(f"pdot_{axis} [{u}/s]")
            for ax_ in (a_t, a_ph):
                ax_.grid(alpha=0.3)
            if r == 0 and c == 0:
                dedupe_legend(a_t)
    fig.suptitle(f"Step responses for KPd = {scale:g} x KPd,max (thesis appendix B); red: a motor saturated")
    fewer_ticks(fig.axes, x=False)  # time axes keep matplotlib's density (the step is in the first 0.3 s)
    fewer_ticks(axs[:, 1::2].ravel())  # the phase planes' position axes
    grid_layout(fig)
    return fig


def figure_tasks(protocol: str, runs, result: ProtocolResult, cfg) -> list[tuple[str, Any, tuple]]:
    """The report's figures as ``(name, draw, args)``: ``draw(*args)`` returns the Figure. Each
    task holds only the runs its figure shows (what is sent when a worker process draws it)."""
    if protocol == "spring":
        return [("spring_static_force", spring_figure, (runs, result))]
    if protocol == "mass":
        return [("mass_responses", mass_figure, (runs, result))]
    tasks = []
    grid = [r for r in runs if r[2].labels.get("group") == "grid"]
    for sc in sorted({float(s.labels["kpd_scale"]) for _, _, s in grid}, reverse=True):
        sel = [r for r in grid if abs(float(r[2].labels["kpd_scale"]) - sc) < 1e-12]
        tasks.append((f"step_grid_k{sc:g}".replace(".", "p"), step_grid_figure, (sel, sc, cfg.axes)))
    cmp_runs = [r for r in runs if r[2].labels.get("group") == "comparison"]
    if cmp_runs:
        tasks.append(("step_comparison", step_comparison_figure, (cmp_runs, cfg.axes)))
    return tasks



# ----------------------------------------------------------------------------- spring figure
def spring_figure(runs, result: ProtocolResult):
    plt = matplotlib_agg()
    fig, axs = plt.subplots(len(runs) + 1, 1, figsize=(12, 3.8 * (len(runs) + 1)), squeeze=False)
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
        dedupe_legend(ax)
    ax = axs[-1, 0]
    ours = static_force_thesis_convention(result.tables["static_force"])
    thesis = reference_csv("table_6_1_static_force.csv")
    labels, o_vals, t_vals = [], [], []
    for axis in ("p_x", "p_y"):
        o = ours[ours.axis == axis].error_thesis_pct.to_numpy()
        th = thesis[thesis.direction == axis].error_pct.to_numpy()
        for k in range(max(len(o), len(th))):
            labels.append(f"{axis} {k + 1}")
            o_vals.append(o[k] if k < len(o) else np.nan)
            t_vals.append(th[k] if k < len(th) else np.nan)
    xs = np.arange(len(labels))
    ax.bar(xs - 0.2, o_vals, width=0.4, color="tab:green", label="ours (vs the spring model at the measured pose)")
    ax.bar(xs + 0.2, t_vals, width=0.4, color="0.6", label="thesis table 6-1")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(xs, labels, rotation=0)
    ax.set_title("force estimation error per anchor step, as in thesis table 6-1: (estimate - real) / real of the magnitudes")
    ax.set_xlabel("direction and row of table 6-1 (from 1)")
    ax.set_ylabel("error [%] (< 0: too small)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend()
    grid_layout(fig)
    return fig


# ----------------------------------------------------------------------------- mass figure
def mass_figure(runs, result: ProtocolResult):
    """Fig 6-3: the responses in x and in y, and per axis the spectrum with the expected
    frequencies (solid vertical lines) and the predicted ones (dash-dot), each peak labelled;
    legends outside the axes, so that no peak is covered. A growing oscillation (negative
    decay) is marked in the legend."""
    plt = matplotlib_agg()
    table = result.tables["desired_mass"]
    axes_present = [a for a in ("x", "y") if any(s.labels["axis"] == a for _, _, s in runs)]
    n = len(axes_present)
    fig, axs = plt.subplots(2 * n, 1, figsize=(13, 4.2 * 2 * n), squeeze=False)
    axs = axs[:, 0]
    mds = sorted({float(s.labels["md_kg"]) for _, _, s in runs})
    color = {md: _COLORS[k % len(_COLORS)] for k, md in enumerate(mds)}
    resp = {a: axs[k] for k, a in enumerate(axes_present)}
    spec_ax = {a: axs[n + k] for k, a in enumerate(axes_present)}
    fmax = 1.25 * max(float(table.expected_rad_s.max()), 1.0) if len(table) else 40.0

    def growing(md, axis):
        row = table[(table.md_kg == md) & (table.axis == axis)]
        return bool(len(row)) and float(row.decay_1_s.iloc[0]) < 0

    for meta, df, spec in runs:
        axis = spec.labels["axis"]
        i = AXES.index(axis)
        md = float(spec.labels["md_kg"])
        t = df["t_s"].to_numpy(dtype=float)
        x = df[POSE_COLUMNS[i]].to_numpy(dtype=float)
        tag = " (growing)" if growing(md, axis) else ""
        resp[axis].plot(t, x, color=color[md], lw=1.0, label=f"Md = {md:g} kg{tag}")
        dt = float(meta.get("sample_time_s", t[1] - t[0]))
        f, mag = mass_p.spectrum(x, dt, int(spec.labels.get("zero_pad", 8)))
        keep = f <= fmax
        a = spec_ax[axis]
        a.plot(f[keep], mag[keep], color=color[md], lw=1.4, label=f"Md = {md:g} kg{tag}")
        row = table[(table.md_kg == md) & (table.axis == axis)]
        if len(row):
            dom = float(row.dominant_rad_s.iloc[0])
            k = int(np.argmax(np.where(keep, mag, -np.inf)))
            a.annotate(f"{dom:.2f} rad/s", xy=(dom, mag[k]), xytext=(6, 6), textcoords="offset points", color=color[md])
    for axis in axes_present:
        a = spec_ax[axis]
        for md in mds:
            sub = table[(table.md_kg == md) & (table.axis == axis)]
            if not len(sub):
                continue
            a.axvline(float(sub.expected_rad_s.iloc[0]), color=color[md], lw=1.2, alpha=0.8, label=f"expected sqrt(k/Md), {md:g} kg")
            a.axvline(float(sub.predicted_rad_s.iloc[0]), color=color[md], lw=1.0, ls="-.", alpha=0.7, label=f"predicted, {md:g} kg")
        a.set_xlim(0, fmax)
        a.set_ylim(bottom=0, top=a.get_ylim()[1] * 1.15)  # room for the peak labels
        a.set_title(f"p_{axis}: spectrum (FFT, {mass_p.WINDOW} window); solid: expected sqrt(k/Md), dash-dot: predicted")
        a.set_xlabel("angular frequency [rad/s]")
        a.set_ylabel(f"|P_{axis}| [m]")
        a.grid(alpha=0.3)
        a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        r = resp[axis]
        r.set_title(f"p_{axis} responses (KPd = KDd = 0, springs 118 N/m)")
        r.set_xlabel("t [s]")
        r.set_ylabel(f"p_{axis} [m]")
        r.grid(alpha=0.3)
        dedupe_legend(r, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.suptitle("Rendered desired mass on springs (thesis fig 6-3)")
    grid_layout(fig)  # with the legends outside, right of the axes
    return fig


# ----------------------------------------------------------------------------- markdown
#: the thesis' conventions, as the report says them
TABLE_6_1_CONVENTION = (
    "forces are the magnitudes of the force change at each anchor step; error = estimate - real (negative: the "
    "estimate is too small); percentage = error / real x 100")
TABLE_6_2_CONVENTION = "error = (expected - dominant) / expected x 100 (positive: the handle oscillates slower than expected)"


def static_force_thesis_convention(ours: pd.DataFrame) -> pd.DataFrame:
    """Our static-force rows in the thesis' table 6-1 convention (:data:`TABLE_6_1_CONVENTION`):
    ``real_force_mag_N`` = |real|, ``estimate_mag_N`` = the estimate along the real force's
    direction, ``error_thesis_N`` = estimate - real of those, ``error_thesis_pct`` = 100 error /
    real (and the same against the simulator's true force). Our signed columns (along +x, +y;
    ``error_pct`` = 100 (estimate - real) / real with signed forces) stay in static_force.csv."""
    sign = np.sign(ours.real_force_N.to_numpy(dtype=float))
    real = np.abs(ours.real_force_N.to_numpy(dtype=float))
    est = sign * ours.estimate_N.to_numpy(dtype=float)
    out = pd.DataFrame({"axis": ours.axis.to_numpy(), "row": np.arange(1, len(ours) + 1)})
    out["row"] = out.groupby("axis").cumcount() + 1
    out["real_force_mag_N"] = real
    out["estimate_mag_N"] = est
    out["error_thesis_N"] = est - real
    with np.errstate(divide="ignore", invalid="ignore"):
        out["error_thesis_pct"] = 100.0 * (est - real) / real
        if "true_force_N" in ours:
            true = sign * ours.true_force_N.to_numpy(dtype=float)
            out["true_force_mag_N"] = true
            out["error_true_thesis_pct"] = 100.0 * (est - true) / true
    return out


def _thesis_tables(protocol: str, result: ProtocolResult) -> dict[str, pd.DataFrame]:
    """Tables that put the thesis' numbers beside ours, ours in the thesis' conventions
    (column names say which: ``ours_...``, ``thesis_...``, ``..._thesis_def``); our signed
    values are kept beside them (``..._signed``) and in the protocol's own tables."""
    out = {}
    if protocol == "mass":
        # the thesis' columns all get _ref: merge's suffixes mark only the names both tables
        # have, so a thesis column that ours lacks (dominant_y_rad_s when only x was run) was
        # read below as ours
        ref = reference_csv("table_6_2_desired_mass.csv")
        ref = ref.rename(columns={c: f"{c}_ref" for c in ref.columns if c != "md_kg"})
        ours = result.tables["table_6_2"]
        m = ours.merge(ref, on="md_kg", how="left")
        t = pd.DataFrame({"md_kg": m.md_kg, "expected_rad_s": m.expected_rad_s})
        for a in ("x", "y"):
            if f"dominant_{a}_rad_s" not in m:
                continue
            dom = m[f"dominant_{a}_rad_s"]
            t[f"ours_dominant_{a}_rad_s"] = dom
            t[f"thesis_dominant_{a}_rad_s"] = m.get(f"dominant_{a}_rad_s_ref")
            t[f"ours_error_{a}_pct_thesis_def"] = 100.0 * (m.expected_rad_s - dom) / m.expected_rad_s
            t[f"thesis_error_{a}_pct"] = m.get(f"error_{a}_pct_ref")
            if f"predicted_{a}_rad_s" in m:
                t[f"ours_predicted_{a}_rad_s"] = m[f"predicted_{a}_rad_s"]
        for a in ("x", "y"):
            if f"error_{a}_pct" in m:
                t[f"ours_error_{a}_pct_signed"] = m[f"error_{a}_pct"]  # 100 (dominant - expected) / expected
        t["thesis_expected_rad_s"] = m.get("expected_rad_s_ref")
        out["table_6_2_vs_thesis"] = t
    elif protocol == "spring":
        ref = reference_csv("table_6_1_static_force.csv")
        conv = static_force_thesis_convention(result.tables["static_force"])
        rows = []
        for axis in ("p_x", "p_y"):
            o = conv[conv.axis == axis].reset_index(drop=True)
            th = ref[ref.direction == axis].reset_index(drop=True)
            for k in range(max(len(o), len(th))):
                r = {"axis": axis, "row": k + 1}
                if k < len(o):
                    r.update({f"ours_{c}": o.loc[k, c] for c in ("real_force_mag_N", "estimate_mag_N", "error_thesis_N", "error_thesis_pct")})
                    if "error_true_thesis_pct" in o:
                        r["ours_error_true_thesis_pct"] = o.loc[k, "error_true_thesis_pct"]
                if k < len(th):
                    r.update({"thesis_real_force_N": th.loc[k, "real_force_N"], "thesis_estimate_N": th.loc[k, "estimate_N"],
                              "thesis_error_N": th.loc[k, "error_N"], "thesis_error_pct": th.loc[k, "error_pct"]})
                rows.append(r)
        out["table_6_1_vs_thesis"] = pd.DataFrame(rows)
        summ = []
        for axis in ("p_x", "p_y"):
            o = conv[conv.axis == axis]
            th = ref[ref.direction == axis]
            summ.append({
                "axis": axis,
                "ours_rows": len(o),
                "ours_mean_real_force_N": float(o.real_force_mag_N.mean()) if len(o) else math.nan,
                "ours_mean_error_thesis_pct": float(o.error_thesis_pct.mean()) if len(o) else math.nan,
                "ours_mean_abs_error_pct": float(o.error_thesis_pct.abs().mean()) if len(o) else math.nan,
                "ours_max_abs_error_pct": float(o.error_thesis_pct.abs().max()) if len(o) else math.nan,
                "thesis_rows": len(th),
                "thesis_mean_real_force_N": float(th.real_force_N.mean()),
                "thesis_mean_error_pct": float(th.error_pct.mean()),
                "thesis_mean_abs_error_pct": float(th.error_pct.abs().mean()),
                "thesis_max_abs_error_pct": float(th.error_pct.abs().max()),
            })
        out["table_6_1_summary_vs_thesis"] = pd.DataFrame(summ)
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


def stability_lines(protocol: str, runs, result: ProtocolResult, cfg=None) -> list[str]:
    """What a reader must not miss: growing oscillations (an unstable rendering), responses
    that never settle, and motor saturation (the controller did not get the current it asked
    for), each named with its run or table row. One line "none" when there is nothing."""
    from munin_cli.protocols.common import saturated_mask

    L: list[str] = []
    span = max((float(spec.duration_s) for _, _, spec in runs), default=8.0)
    if protocol == "mass":
        dm = result.tables.get("desired_mass")
        if dm is not None and "decay_1_s" in dm:
            for _, r in dm.iterrows():
                d = float(r.decay_1_s)
                if math.isfinite(d) and d < 0:
                    pred = float(r.get("predicted_decay_1_s", math.nan))
                    L.append(f"- **Growing oscillation (unstable): Md {r.md_kg:g} kg in {r.axis}**: decay {d:+.4f} 1/s (envelope "
                             f"exp({-d:+.4f} t), the amplitude grows by {100 * (math.exp(-d * span) - 1):.0f} % in {span:g} s); predicted "
                             f"decay {pred:+.4f} 1/s. The handle does not come to rest: this rendering is not stable on this device.")
    if protocol == "step":
        st = result.tables.get("steps")
        if st is not None and "settling_s" in st:
            bad = st[~np.isfinite(st.settling_s.to_numpy(dtype=float))]
            band = float(getattr(cfg, "settle_band", 0.02))
            steps = list(getattr(cfg, "steps", (1.0, 1.0, 1.0)))
            off, osc = [], []
            for _, r in bad.iterrows():
                size = abs(float(steps[AXES.index(r.axis)])) or 1.0
                rel = abs(float(r.steady_error)) / size
                what = (f"{r.axis} {r.variant if r.group == 'comparison' else ''} KPd {r.kpd:.4g} zeta {r.zeta:.2g}".replace("  ", " "))
                (off if rel > band else osc).append(f"{what} ({100 * rel:.1f} % of the step)")
            if off:
                L.append(f"- **Stopped off the reference** (steady-state error beyond the {100 * band:g} % settling band; friction "
                         f"holds the handle at low stiffness, as the thesis' appendix B notes): {'; '.join(off)}.")
            if osc:
                L.append(f"- **Not settled at the end** (inside the band on average, still moving through it): {'; '.join(osc)}.")
    sat_rows = []
    rep = lambda spec: int((getattr(spec, "labels", None) or {}).get("repeat", 0) or 0)  # noqa: E731
    repeated = any(rep(spec) > 0 for _, _, spec in runs)
    for meta, df, spec in runs:
        m = saturated_mask(df)
        if m.size and m.any():
            name = spec.name + (f" (repeat {rep(spec) + 1})" if repeated else "")
            sat_rows.append((100.0 * float(m.mean()), name, meta.get("run_id", "")))
    if sat_rows:
        sat_rows.sort(reverse=True)
        worst = ", ".join(f"{name} {pct:.1f} %" for pct, name, _ in sat_rows[:6])
        more = f" and {len(sat_rows) - 6} more" if len(sat_rows) > 6 else ""
        # (the step table's saturated_pct counts the ticks after the jump only)
        whole = "share of the whole run's ticks" + (" (the table's saturated_pct: of the ticks after the step)" if protocol == "step" else "")
        L.append(f"- **Saturation**: the motor currents were limited (saturation gain < 1) in {len(sat_rows)} of {len(runs)} runs: "
                 f"{whole} {worst}{more}. While saturated the handle does not render the desired dynamics "
                 "(red segments in the figures).")
    unfinished = {e["run_id"]: e for e in getattr(runs, "unfinished", [])}
    for meta, _df, spec in runs:
        er = meta.get("end_reason", "completed")
        rid = str(meta.get("run_id"))
        if rid in unfinished:
            L.append(f"- **Run {rid} ({spec.name}) is {unfinished[rid]['why']}, analysed as it is (--include-unfinished)**"
                     + (f": {meta['end_detail']}." if meta.get("end_detail") else "."))
        elif er != "completed":
            L.append(f"- **Run {meta.get('run_id')} ({spec.name}) ended `{er}`**: {meta.get('end_detail', '') or 'see its run.toml'}.")
    left = getattr(runs, "left_out", [])
    if left:
        L.append(f"- **{count(len(left), 'run')} left out of the results** (did not complete, or damaged logs): "
                 + ", ".join(f"{e['run_id']} ({e['state']})" for e in left) + "; see *Runs left out* (`--include-unfinished` keeps them).")
    return L or ["- None: no growing oscillation, every response settled, no motor saturated."]


def runs_left_out_lines(left_out: Sequence[Mapping], unfinished: Sequence[Mapping] = ()) -> list[str]:
    """The report's *Runs left out* section: each run left out of the results with its state
    and the reason, and the unfinished runs that were analysed as asked."""
    L = ["## Runs left out", ""]
    if not left_out:
        L.append("None: every run of this validation completed and its log reads whole." if not unfinished else
                 "None (`--include-unfinished`: the runs that did not complete are analysed, listed below).")
    for e in left_out:
        L.append(f"- `{e['run_id']}` ({e['state']}): {e['why']}; log in `{e['run_dir']}`")
    if unfinished:
        L.append("")
        L.append("Analysed although they did not complete (`--include-unfinished`): their numbers cover only what was logged.")
        L.append("")
        for e in unfinished:
            L.append(f"- `{e['run_id']}` ({e['state']}): {e['why']}")
    L.append("")
    return L


def _on_hardware(meta: Mapping) -> bool:
    """A run made on a hardware device (its plan's backend, else run.toml's ``[device]``)."""
    backend = meta.get("plan", {}).get("device", {}).get("backend") or meta.get("device", {}).get("backend", "sim")
    return backend not in ("sim", "")


def _md_intro(protocol: str, meta0: Mapping, result: ProtocolResult, cfg) -> list[str]:
    lines = []
    pdev = meta0.get("plan", {}).get("device", {})
    dev = meta0.get("device", {})
    if _on_hardware(meta0):  # (no truth profile and no seed on the device)
        addr = pdev.get("address", "")
        head = f"Device `{dev.get('name', '?')}` (hardware{', ' + addr if addr else ''}), "
    else:
        head = f"Device `{dev.get('name', '?')}` ({dev.get('backend', '?')}, profile `{pdev.get('profile', '?')}`), seed {meta0.get('seed')}, "
    lines.append(head +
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
    L.append("## Instability and saturation")
    L.append("")
    L += stability_lines(protocol, runs, result, cfg)
    L.append("")
    seeds = "on the device" if _on_hardware(meta0) else "simulator seeds from the validation's seed"
    L.append(f"Repeats: {count(n_rep, 'run')} per condition ({seeds}). Each value below is the "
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
        L.append("## Table 6-1 of the thesis beside ours")
        L.append("")
        L.append(f"*Table 6-1 (thesis ch 6-2, \"Static force estimations\"), row by row beside ours. Both in the thesis' "
                 f"convention: {TABLE_6_1_CONVENTION}. Rows are numbered from 1 per direction. Our signed values (along +x, +y) "
                 "are in `static_force.csv`.*")
        L.append("")
        t61 = extra["table_6_1_vs_thesis"]
        L.append(markdown_table(t61, headers={
            "axis": "direction", "row": "row",
            "ours_real_force_mag_N": "ours: real force [N]", "ours_estimate_mag_N": "ours: estimate [N]",
            "ours_error_thesis_N": "ours: error [N]", "ours_error_thesis_pct": "ours: error [%]",
            "ours_error_true_thesis_pct": "ours: error vs true force [%]",
            "thesis_real_force_N": "thesis: real force [N]", "thesis_estimate_N": "thesis: estimate [N]",
            "thesis_error_N": "thesis: error [N]", "thesis_error_pct": "thesis: error [%]"}))
        L.append("")
        L.append("The thesis' last p_y row lists +0.2006 N and +12.3 % where 1.4368 - 1.6374 = -0.2006 N (-12.3 %); its numbers "
                 "are shown as published.")
        L.append("")
        L.append("*Summary per direction (means over the rows; magnitudes of the errors for the mean and maximum absolute "
                 "error), same convention.*")
        L.append("")
        L.append(markdown_table(extra["table_6_1_summary_vs_thesis"], headers={
            "axis": "direction", "ours_rows": "ours: rows", "ours_mean_real_force_N": "ours: mean real force [N]",
            "ours_mean_error_thesis_pct": "ours: mean error [%]", "ours_mean_abs_error_pct": "ours: mean abs error [%]",
            "ours_max_abs_error_pct": "ours: max abs error [%]", "thesis_rows": "thesis: rows",
            "thesis_mean_real_force_N": "thesis: mean real force [N]", "thesis_mean_error_pct": "thesis: mean error [%]",
            "thesis_mean_abs_error_pct": "thesis: mean abs error [%]", "thesis_max_abs_error_pct": "thesis: max abs error [%]"}))
        L.append("")
        L.append("*Ours with signed forces (along +x, +y), as in `static_force.csv`: `error_pct` = 100 (estimate - real) / real of "
                 "the signed changes, so its sign is that of `error_N` only for steps in the + direction.*")
        L.append("")
        L.append(markdown_table(result.tables["static_force"], ["axis", "step", "anchor_from_m", "anchor_to_m", "real_force_N",
                                                               "estimate_N", "error_N", "error_pct", "true_force_N", "error_true_pct"]))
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
                                                               "fit_rad_s", "decay_1_s", "predicted_decay_1_s"], headers={
            "md_kg": "Md [kg]", "expected_rad_s": "expected [rad/s]", "predicted_rad_s": "predicted [rad/s]",
            "dominant_rad_s": "dominant [rad/s]", "error_pct": "error, signed: (dominant - expected)/expected [%]",
            "predicted_error_pct": "predicted error, signed [%]", "dominant_vs_predicted_pct": "dominant vs predicted [%]",
            "fit_rad_s": "fit [rad/s]", "decay_1_s": "decay [1/s] (< 0: growing)", "predicted_decay_1_s": "predicted decay [1/s]"}))
        L.append("")
        L.append("The predicted error is the part of the error the estimator's design explains; dominant vs predicted is what "
                 "the device adds.")
        L.append("")
        L.append("## Table 6-2 of the thesis beside ours")
        L.append("")
        L.append(f"*Table 6-2 (thesis ch 6-3, \"Desired masses, the expected response frequencies and the most dominant frequency "
                 f"in the FFT of the measurements\"), beside ours; external springs 118 N/m, frequencies in rad/s. Both in the "
                 f"thesis' convention: {TABLE_6_2_CONVENTION}. Our signed errors, 100 (dominant - expected) / expected, are "
                 "`error_pct` in `desired_mass.csv` and `ours_error_*_pct_signed` in `table_6_2_vs_thesis.csv`.*")
        L.append("")
        t62 = extra["table_6_2_vs_thesis"]
        L.append(markdown_table(t62, ["md_kg", "expected_rad_s", "ours_dominant_x_rad_s", "thesis_dominant_x_rad_s",
                                      "ours_error_x_pct_thesis_def", "thesis_error_x_pct", "ours_dominant_y_rad_s",
                                      "thesis_dominant_y_rad_s", "ours_error_y_pct_thesis_def", "thesis_error_y_pct"], headers={
            "md_kg": "Md [kg]", "expected_rad_s": "expected sqrt(118/Md) [rad/s]",
            "ours_dominant_x_rad_s": "ours: dominant p_x [rad/s]", "thesis_dominant_x_rad_s": "thesis: dominant p_x [rad/s]",
            "ours_error_x_pct_thesis_def": "ours: p_x error [%]", "thesis_error_x_pct": "thesis: p_x error [%]",
            "ours_dominant_y_rad_s": "ours: dominant p_y [rad/s]", "thesis_dominant_y_rad_s": "thesis: dominant p_y [rad/s]",
            "ours_error_y_pct_thesis_def": "ours: p_y error [%]", "thesis_error_y_pct": "thesis: p_y error [%]"}))
    L.append("")
    L.append("## Figures")
    L.append("")
    for name in figures:
        L.append(f"![{name}]({name}.png)")
        L.append("")
    L.append("## Runs")
    L.append("")
    unfinished = {e["run_id"]: e for e in getattr(runs, "unfinished", [])}
    for meta, _, spec in runs:
        u = unfinished.get(str(meta.get("run_id")))
        L.append(f"- `{meta.get('run_id')}` ({spec.name}, end: {meta.get('end_reason')})" + (f" **{u['state']}**" if u else ""))
    L.append("")
    L += runs_left_out_lines(getattr(runs, "left_out", []), list(unfinished.values()))
    return "\n".join(L)


# ----------------------------------------------------------------------------- build
def build(protocol: str, run_dirs: Sequence[str | Path], out_dir: str | Path, *, info: Mapping[str, Any] | None = None,
          keep_figures: bool = False, progress=None, executor=None) -> dict:
    """Analyse the runs and write the report folder; returns ``{"dir", "result", "tables",
    "figures" (Figure objects if ``keep_figures``, else names), "files"}``. ``executor``: a
    process pool or Dask client whose workers draw all figures but the first (none: all here).

    ``progress``: a :class:`munin_cli.progress.Progress` to feed (phases "building the
    report: ..."), None for its own (shown when the build takes over 2 s), False for none."""
    from munin_cli.progress import Progress

    own = progress is None
    prog = Progress(f"report {protocol}") if own else (progress or None)
    try:
        out = _build(protocol, run_dirs, out_dir, info=info, keep_figures=keep_figures, prog=prog, executor=executor)
    except BaseException:
        if own:
            prog.close()
        raise
    if own:
        prog.close("written")
    return out


FIGURE_DPI = 100


def _draw_figures(tasks, out_dir: Path, prog, *, keep: bool, executor=None) -> dict:
    """Draw and write the figures of ``tasks`` (:func:`figure_tasks`) as ``<name>.png``;
    returns ``{name: Figure}`` when ``keep`` (drawn here), else ``{name: None}``. With an
    ``executor`` (the batch's process pool or Dask client) all figures but the first are drawn
    by its workers (:func:`munin_cli.report.common.draw_png`, PNG bytes back) while this
    process draws the first: the same bytes, a third to a half of the time on 2 cores (the step
    report's four figures took 5.5 s one after the other)."""
    from munin_cli.logs import write_atomic
    from munin_cli.report.common import draw_png

    n = len(tasks)
    if keep or executor is None or n < 2:
        out = {}
        for k, (name, draw, args) in enumerate(tasks):
            _phase(prog, f"building the report: drawing figure {k + 1}/{n}", at=0.7 + 0.3 * k / max(1, n))
            fig = draw(*args)
            save_figure(fig, out_dir / f"{name}.png", dpi=FIGURE_DPI, close=not keep)
            out[name] = fig if keep else None
        return out
    _phase(prog, f"building the report: drawing {n} figures (1 here, {n - 1} in the workers)", at=0.7)
    futures = [(name, executor.submit(draw_png, draw, args, FIGURE_DPI)) for name, draw, args in tasks[1:]]
    name0, draw0, args0 = tasks[0]
    save_figure(draw0(*args0), out_dir / f"{name0}.png", dpi=FIGURE_DPI)
    for k, (name, fut) in enumerate(futures):
        _phase(prog, f"building the report: figure {k + 1}/{n} written, waiting for figure {k + 2}", at=0.7 + 0.3 * (k + 1) / n)
        write_atomic(out_dir / f"{name}.png", fut.result(), what="writing the report")
    return {name: None for name, _, _ in tasks}


def _phase(prog, name: str, total=None, unit=None, at: float = 0.0):
    if prog is not None:
        prog.phase(name, total=total, unit=unit, fraction=at)


def _build(protocol, run_dirs, out_dir, *, info, keep_figures, prog, executor=None) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _phase(prog, f"building the report: reading {len(run_dirs)} runs")
    if executor is not None and not keep_figures and protocol == "step":
        # the workers import matplotlib meanwhile (step is the one report of several figures:
        # spring and mass draw their one figure here, see _draw_figures)
        from munin_cli.report.common import warm_plots

        for _ in range(2):
            executor.submit(warm_plots)
    memo_key = analysis_key(protocol, run_dirs)
    runs = load_runs(run_dirs, protocol=protocol)
    if not runs and runs.left_out:
        raise InputError(f"{protocol}: no run left to analyse: all {len(runs.left_out)} were left out (warned above)")
    cfg = config_from_runs(protocol, runs)
    _phase(prog, "building the report: analysing", at=0.3)
    result = PROTOCOLS[protocol].analyze(runs, cfg)
    remember_analysis(memo_key, result, runs.left_out, runs.unfinished)
    _phase(prog, "building the report: drawing the figures", at=0.5)
    fig_runs = [r for r in runs if int(r[2].labels.get("repeat", 0)) == 0]  # one repeat in the figures
    tasks = figure_tasks(protocol, fig_runs, result, cfg)
    extra = _thesis_tables(protocol, result)
    tables = dict(result.tables)
    tables.update(extra)
    files = []
    for name, df in tables.items():
        files.append(write_csv(df, out_dir, name))
    md = markdown(protocol, runs, result, cfg, [name for name, _, _ in tasks], extra)
    stability = stability_lines(protocol, runs, result, cfg)
    figs = _draw_figures(tasks, out_dir, prog, keep=keep_figures, executor=executor)
    files += [out_dir / f"{name}.png" for name, _, _ in tasks]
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
    # judged now (a regenerated report's earlier lists do not stand)
    rinfo["left_out"] = [e["run_dir"] for e in runs.left_out]
    rinfo["left_out_runs"] = [dict(e) for e in runs.left_out]
    rinfo["unfinished_runs"] = [dict(e) for e in runs.unfinished]
    files.append(write_report_toml(out_dir, rinfo))
    return {"dir": out_dir, "result": result, "tables": tables, "figures": figs if keep_figures else list(figs), "files": files,
            "runs": rinfo["runs"], "stability": stability, "left_out": list(runs.left_out), "unfinished": list(runs.unfinished)}
