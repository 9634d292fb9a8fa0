"""Short report of an admittance run: trajectory, estimated vs true wrench, phase plot, summary.

Reads only the run folder (``run.toml`` and the Parquet samples), so it can be regenerated
from any log.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from munin_cli.protocols.common import AXES
from munin_cli.protocols.common import PDOT_HAT_COLUMNS as PDOT_HAT
from munin_cli.protocols.common import P_HAT_COLUMNS as P_HAT
from munin_cli.protocols.common import POSE_COLUMNS as P_COLS
from munin_cli.protocols.common import REF_COLUMNS as P_REF
from munin_cli.protocols.common import UNITS as UNITS_P
from munin_cli.protocols.common import W_HAT_COLUMNS as W_HAT
from munin_cli.protocols.common import W_TRUE_COLUMNS as W_TRUE

UNITS_W = ("mN m", "N", "N")  # display units (report.common.DISPLAY_UNITS); the log columns are SI
W_SCALE = (1e3, 1.0, 1.0)
#: after a step of the true external wrench, the estimate needs the filter's settling time:
#: the "settled" force-estimate error leaves out this long after each step
SETTLE_S = 0.3


def _settled_mask(t: np.ndarray, w_true: list[np.ndarray], settle_s: float = SETTLE_S) -> np.ndarray:
    """Samples not within ``settle_s`` after a step of the true wrench (a jump of more than
    10 % of that coordinate's largest magnitude from one sample to the next)."""
    keep = np.ones(len(t), dtype=bool)
    for w in w_true:
        big = np.nanmax(np.abs(w)) if len(w) else 0.0
        if not big > 0:
            continue
        jumps = np.flatnonzero(np.abs(np.diff(w)) > 0.1 * big) + 1
        for j in jumps:
            keep &= ~((t >= t[j]) & (t < t[j] + settle_s))
    return keep


#: the columns the report reads (a long run's other columns are not loaded: memory)
_COLUMNS = ("t_s", "saturation_gain", *P_COLS, *P_HAT, *P_REF, *W_HAT, *W_TRUE, *PDOT_HAT,
            *(f"p_true_{a}_{u}" for a, u in zip(AXES, UNITS_P)))
#: at most this many points per plotted line: longer runs are drawn as their min/max envelope
MAX_PLOT_POINTS = 20_000


_TRUE_P = tuple(f"p_true_{a}_{u}" for a, u in zip(AXES, UNITS_P))
_SUMMARY_COLUMNS = ("t_s", "saturation_gain", *P_COLS, *W_HAT, *W_TRUE)


def _load(run_dir, columns=_COLUMNS):
    """``(samples, meta)`` with only ``columns`` (those the run logged) read: a long run is
    read in the pieces each figure needs, never all of it at once."""
    from munin_cli import logs

    logged = logs.read_meta(run_dir).get("columns", [])
    cols = [c for c in columns if c in logged] if isinstance(logged, list) and logged else None
    meta, df = logs.read_run(run_dir, columns=cols)
    return df, meta


def _env(t, y, max_points: int = MAX_PLOT_POINTS):
    """``(t, y)`` to plot: as they are, or for a long run each bucket's min and max in time
    order (the envelope: what the figure would show, at a fraction of the memory)."""
    y = np.asarray(y, dtype=float)
    n = len(y)
    if n <= max_points:
        return t, y
    step = -(-2 * n // max_points)
    nb = n // step
    yb = y[: nb * step].reshape(nb, step)
    base = np.arange(nb) * step
    with np.errstate(invalid="ignore"):
        i0 = base + np.nanargmin(np.where(np.isnan(yb), np.inf, yb), axis=1)
        i1 = base + np.nanargmax(np.where(np.isnan(yb), -np.inf, yb), axis=1)
    idx = np.sort(np.concatenate([np.minimum(i0, i1), np.maximum(i0, i1), np.arange(nb * step, n)]))
    return t[idx], y[idx]


def summarize(run_dir, loaded=None) -> dict:
    """Numbers of a run: final pose, extremes, force-estimate error against the truth (sim).
    ``loaded``: the run's ``(samples, meta)`` when the caller has read them already."""
    df, meta = loaded if loaded is not None else _load(run_dir, _SUMMARY_COLUMNS)
    out: dict = {"n_samples": int(len(df))}
    lines = []
    if len(df) == 0:
        out["lines"] = ["no samples"]
        return out
    last = df.iloc[-1]
    out["final_pose"] = [float(last[c]) for c in P_COLS]
    def _max_abs(x):  # NaN when every value is (a run stopped before the controller ran: no warning)
        x = np.abs(np.asarray(x, dtype=float))
        return float(np.nanmax(x)) if (~np.isnan(x)).any() else math.nan

    out["max_abs_w_ext_hat"] = [_max_abs(df[c].to_numpy()) for c in W_HAT]
    lines.append(
        "final pose ({:.4f} rad, {:.4f} m, {:.4f} m); max |W_ext_hat| ({:.2f} mN m, {:.3f} N, {:.3f} N)".format(
            *out["final_pose"], out["max_abs_w_ext_hat"][0] * 1e3, *out["max_abs_w_ext_hat"][1:]
        )
    )
    if all(c in df.columns for c in W_TRUE):
        err = [df[h].to_numpy() - df[t].to_numpy() for h, t in zip(W_HAT, W_TRUE)]
        out["rms_w_ext_error"] = [float(np.sqrt(np.nanmean(e * e))) for e in err]
        e = out["rms_w_ext_error"]
        lines.append("rms force-estimate error ({:.3f} mN m, {:.3f} N, {:.3f} N)".format(e[0] * 1e3, *e[1:]))
        keep = _settled_mask(df["t_s"].to_numpy(), [df[c].to_numpy() for c in W_TRUE])
        if keep.sum() and not keep.all():
            out["rms_w_ext_error_settled"] = [float(np.sqrt(np.nanmean(e[keep] ** 2))) for e in err]
            out["settle_s"] = SETTLE_S
            es = out["rms_w_ext_error_settled"]
            lines.append("settled rms force-estimate error, leaving out the {:g} s after each step of the true wrench "
                         "({:.3f} mN m, {:.3f} N, {:.3f} N)".format(SETTLE_S, es[0] * 1e3, *es[1:]))
    if "saturation_gain" in df.columns:
        out["saturated_fraction"] = float(np.mean(df["saturation_gain"].to_numpy() < 1.0))
    out["lines"] = lines
    out["end_reason"] = meta.get("end_reason", "")
    return out


def write_report(run_dir, reports_dir) -> Path:
    """Figures and ``report.md`` under ``<reports_dir>/<run-id>/``; returns the folder."""
    from matplotlib.ticker import MaxNLocator

    from munin_cli.report.common import matplotlib_agg, save_figure

    plt = matplotlib_agg()

    df, meta = _load(run_dir, ("t_s", *P_COLS, *P_HAT, *P_REF, *_TRUE_P))
    run_id = meta.get("run_id", Path(run_dir).name)
    out = Path(reports_dir) / str(run_id)
    out.mkdir(parents=True, exist_ok=True)
    t = df["t_s"].to_numpy() if len(df) else np.zeros(0)
    logged = meta.get("columns", [])
    has_truth = all(c in logged for c in W_TRUE)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(*_env(t, df[P_COLS[i]]), label="measured")
        ax.plot(*_env(t, df[P_HAT[i]]), "--", lw=0.8, label="observer")
        ax.plot(*_env(t, df[P_REF[i]]), ":", label="reference")
        if has_truth:
            ax.plot(*_env(t, df[f"p_true_{AXES[i]}_{UNITS_P[i]}"]), lw=0.6, alpha=0.6, label="true")
        ax.set_ylabel(f"{AXES[i]} [{UNITS_P[i]}]")
        ax.grid(True, lw=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"trajectory, {run_id}")
    fig.tight_layout()
    save_figure(fig, out / "trajectory.png", dpi=110)
    del df, t
    df, _ = _load(run_dir, ("t_s", *W_HAT, *W_TRUE))
    t = df["t_s"].to_numpy() if len(df) else np.zeros(0)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(*_env(t, df[W_HAT[i]] * W_SCALE[i]), label="estimate")
        if has_truth:
            ax.plot(*_env(t, df[W_TRUE[i]] * W_SCALE[i]), "--", label="true")
        ax.set_ylabel(f"W_ext {AXES[i]} [{UNITS_W[i]}]")
        ax.grid(True, lw=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("external wrench: estimate vs truth" if has_truth else "external wrench: estimate (no truth on the hardware)")
    fig.tight_layout()
    save_figure(fig, out / "wrench.png", dpi=110)
    del df, t
    df, _ = _load(run_dir, (*P_COLS, *PDOT_HAT))

    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for i, ax in enumerate(axes):
        stride = max(1, len(df) // MAX_PLOT_POINTS)  # a long run's phase plot: every stride-th sample
        ax.plot(df[P_COLS[i]].to_numpy()[::stride], df[PDOT_HAT[i]].to_numpy()[::stride], lw=0.7)
        ax.set_xlabel(f"{AXES[i]} [{UNITS_P[i]}]")
        ax.set_ylabel(f"d{AXES[i]}/dt (observer) [{UNITS_P[i]}/s]")
        ax.grid(True, lw=0.3)
        ax.ticklabel_format(axis="both", style="sci", scilimits=(-3, 3))  # 1e-5 m as an offset, not overlapping labels
        ax.xaxis.set_major_locator(MaxNLocator(5))
    axes[1].set_title("phase plot")
    fig.tight_layout()
    save_figure(fig, out / "phase.png", dpi=110)

    del df
    s = summarize(run_dir)
    plan = meta.get("plan", {})
    dev, ctl, lab = plan.get("device", {}), plan.get("controller", {}), plan.get("labels", {})
    md_lines = [
        f"# Admittance run {run_id}",
        "",
        f"- end reason: {meta.get('end_reason', '')}",
        f"- scenario: {lab.get('scenario', '') or '(none)'} {lab.get('scenario_description', '')}",
        f"- device: {dev.get('backend', '')}" + (f", profile {dev.get('profile')}, seed {dev.get('seed')}" if dev.get("backend") == "sim" else "")
        + f"; Md {ctl.get('md')}, KDd {ctl.get('kd')}, KPd {ctl.get('kp')}",
        f"- force estimate {ctl.get('force_estimate')}, mass compensation {ctl.get('mass_compensation')}, "
        # (asked for but without a table, nothing was compensated: as the run warned)
        f"friction compensation {bool(ctl.get('friction_compensation')) and bool(meta.get('friction_table'))}"
        + (" (asked for, but no friction table was active)" if ctl.get("friction_compensation") and not meta.get("friction_table") else "")
        + f", Coriolis {ctl.get('coriolis')}",
        f"- observer: {meta.get('observer_gains', {}).get('source', '')}; friction table: {meta.get('friction_table', '') or '(none)'}",
        "",
        *[f"- {line}" for line in s.get("lines", [])],
        "",
        "![trajectory](trajectory.png)",
        "![wrench](wrench.png)",
        "![phase](phase.png)",
        "",
    ]
    (out / "report.md").write_text("\n".join(md_lines), encoding="utf-8")
    return out
