"""The campaign report: this campaign's friction table and validation results beside the
baseline campaign's, and what changed, judged on repeated runs.

Everything is recomputed from the logs and stored tables named in the campaigns' state files
(``<data-dir>/campaigns/<id>/state.toml``): the validation runs are analysed again with the
protocols' ``analyze`` (per-run rows, several repeats per condition), the friction tables'
per-run points are compared with :func:`munin_cli.protocols.friction.compare`. A row changed
only when the difference is statistically significant (Welch's t-test, Holm-corrected over the
rows and quantities of one comparison, :mod:`munin_cli.protocols.stats`) **and** larger than the
practically relevant difference its protocol file states (``[compare]``; the defaults: mass
dominant frequency 1 %, spring estimate 0.05 N, step cross-coupling 0.003 of the step and 20 %,
RMS from the ideal 0.1 mm and 20 %). Each compared quantity comes with the difference, its 95 %
confidence interval and the corrected p-value.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from munin_cli.report.common import MARKDOWN_FILE, markdown_table, write_csv, write_report_toml, write_text

VALIDATIONS = ("step", "spring", "mass")


def _analyze_step_output(kind: str, outputs: Mapping, runs_dir: Path | None, left_out: list | None = None):
    """The analysis of a campaign step's validation runs; the runs not analysed (folder gone:
    discarded or deleted; unfinished; damaged) go to ``left_out`` with the reason."""
    from munin_cli.errors import InputError, warn
    from munin_cli.logs import _resolve_run_dir
    from munin_cli.protocols.common import left_out_entry, load_runs
    from munin_cli.report.validation import analysis_key, analyze, recall_analysis, remember_analysis

    left_out = [] if left_out is None else left_out
    dirs = []
    for d, rid in zip(outputs.get("run_dirs", [None] * len(outputs.get("runs", []))), outputs.get("runs", [])):
        if d and Path(d).is_dir():
            dirs.append(Path(d))
            continue
        try:
            dirs.append(_resolve_run_dir(rid, runs_dir))
        except InputError:
            why = "run folder gone (discarded or deleted)"
            warn(f"run {rid}: {why}: left out of the campaign's results")
            left_out.append(left_out_entry(rid, d or "", "missing", "", why))
    if not dirs:
        return None
    key = analysis_key(kind, dirs)
    hit = recall_analysis(key)  # the validation step's own analysis, when it ran in this process
    if hit is not None:
        result, lo, _unfinished = hit
        left_out.extend(lo)
        return result
    runs = load_runs(dirs, protocol=kind)  # (a run of another protocol, or whose run.toml is damaged: left out)
    left_out.extend(runs.left_out)
    if not runs:
        return None
    result = analyze(kind, runs)
    remember_analysis(key, result, runs.left_out, runs.unfinished)
    return result


def _results(state: Mapping | None, runs_dir: Path | None, left_out: list | None = None) -> dict:
    """``{kind: analysis}`` of the campaign's done validation steps; ``left_out`` collects
    ``{"step", ...entry}`` for each run not analysed."""
    out: dict[str, Any] = {}
    if not state:
        return out
    for kind in VALIDATIONS:
        rec = state.get("steps", {}).get(kind, {})
        if rec.get("status") == "done":
            left: list = []
            out[kind] = _analyze_step_output(kind, rec.get("outputs", {}), runs_dir, left)
            if left_out is not None:
                left_out.extend({"step": kind, **e} for e in left)
    return out


def _friction_id(state: Mapping | None) -> str:
    if not state:
        return ""
    return str(state.get("steps", {}).get("friction", {}).get("outputs", {}).get("table_id", ""))


def _timing(state: Mapping) -> pd.DataFrame:
    rows = []
    for kind in state.get("order", []):
        rec = state.get("steps", {}).get(kind, {})
        rows.append({"step": kind, "status": rec.get("status", "pending"), "wall_s": float(rec.get("wall_s", math.nan)),
                     "output": str(rec.get("outputs", {}).get("report") or rec.get("outputs", {}).get("table_id")
                                   or rec.get("outputs", {}).get("observer", ""))})
    return pd.DataFrame(rows)


def _validation_compare(kind: str, ours, base) -> tuple[pd.DataFrame, str]:
    """The statistical comparison of one validation (per-run rows of both campaigns)."""
    from munin_cli.protocols import stats
    from munin_cli.report.validation import PROTOCOLS

    mod = PROTOCOLS[kind]
    thresholds = dict(ours.notes.get("compare") or mod.COMPARE_DEFAULTS)
    runs_o = ours.tables[ours.runs_table]
    runs_b = base.tables[base.runs_table] if base is not None else None
    keys = [k for k in mod.KEYS if k in runs_o.columns]
    for t in (runs_o, runs_b):
        if t is not None:
            for k in keys:
                if t[k].dtype.kind == "f":
                    t[k] = t[k].round(9)
    return stats.compare(runs_o, runs_b, keys, thresholds), stats.rule_text(thresholds)


def _friction_compare(friction_dir: Path, ours_id: str, base_id: str) -> tuple[pd.DataFrame, str]:
    from munin_cli import friction_store
    from munin_cli.protocols import friction as pf

    if not ours_id:
        return pd.DataFrame(), "no friction table in this campaign"
    ours = friction_store.load(friction_dir, ours_id)
    if not base_id:
        rows = ours.rows
        summ = rows[rows.kept.astype(bool)].groupby("joint").agg(max_torque_Nm=("torque_Nm", lambda s: float(np.max(np.abs(s)))),
                                                                  max_spread_Nm=("spread_Nm", "max")).reset_index()
        return summ, "no baseline friction table"
    base = friction_store.load(friction_dir, base_id)
    if ours.points is None or base.points is None:
        return pd.DataFrame(), "a table has no per-run points: not compared"
    cmp = pf.compare(base.rows, base.points, ours.rows, ours.points)
    if not any(j["compared"] for j in cmp["joints"]):
        return pd.DataFrame(), "no velocity kept in both friction tables: not compared"
    rows = []
    for j in cmp["joints"]:
        if not j["compared"]:  # (a joint without a velocity both kept is not 'unchanged')
            continue
        lo, hi = j["ci95_at_max_Nm"]
        rows.append({"joint": j["joint"], "changed": j["changed"], "max_difference_Nm": j["max_difference_Nm"],
                     "max_difference_at_rad_s": j["max_difference_at_rad_s"], "difference_ci95_lo_Nm": lo, "difference_ci95_hi_Nm": hi,
                     "p_holm_at_max": j["p_holm_at_max"], "n_velocities": j["n_velocities"], "n_flagged": j["n_flagged"]})
    return pd.DataFrame(rows), cmp["test"]


def _friction_side_by_side(friction_dir: Path, ours_id: str, base_id: str) -> pd.DataFrame:
    """Both tables' kept points, one row per joint and velocity: this campaign's torque and
    spread, and the baseline's lookup (same interpolation as the controller) at that velocity."""
    from munin_cli import friction_store

    if not ours_id:
        return pd.DataFrame()
    ours = friction_store.load(friction_dir, ours_id)
    rows = ours.rows[ours.rows.kept.astype(bool)][["joint", "velocity_rad_s", "torque_Nm", "spread_Nm"]].copy()
    rows = rows.sort_values(["joint", "velocity_rad_s"]).reset_index(drop=True)
    if base_id:
        base = friction_store.load(friction_dir, base_id)
        lut = base.table
        rows["baseline_torque_Nm"] = [float(lut.evaluate(int(j) - 1, np.array([v]))[0]) for j, v in zip(rows.joint, rows.velocity_rad_s)]
        rows["difference_Nm"] = rows.torque_Nm - rows.baseline_torque_Nm
    return rows


def _friction_figure(side: pd.DataFrame, ours_id: str, base_id: str):
    from munin_cli.report.common import grid_layout, matplotlib_agg

    plt = matplotlib_agg()
    fig, axs = plt.subplots(2, 2, figsize=(11, 8))
    for j, ax in zip(range(1, 5), axs.ravel()):
        t = side[side.joint == j]
        ax.plot(t.velocity_rad_s, t.torque_Nm * 1e3, "o-", color="tab:red", ms=3, lw=1, label=f"this campaign ({ours_id})")
        if "baseline_torque_Nm" in t:
            ax.plot(t.velocity_rad_s, t.baseline_torque_Nm * 1e3, "s--", color="0.4", ms=3, lw=1, label=f"baseline ({base_id})")
        ax.set_title(f"joint {j} friction")
        ax.set_xlabel("joint velocity [rad/s]")
        ax.set_ylabel("friction torque [mN m]")
        ax.grid(alpha=0.3)
    h, lab = axs[0, 0].get_legend_handles_labels()
    fig.legend(h, lab, loc="upper center", ncol=2, frameon=False)  # above the panels, not over a curve
    grid_layout(fig)  # leaves the legend's height above the panels
    return fig


def shown_rows(name: str, df: pd.DataFrame) -> pd.DataFrame:
    """The rows of a comparison the markdown shows: all of them, but for the step comparison
    (the KPd x damping grid and the comparison group, 36 rows) the comparison group and every
    row that changed, so that each changed row counted in the summary is on the page."""
    if name != "step_compare" or "group" not in df or not (df.group == "comparison").any():
        return df
    return df[(df.group == "comparison") | df["changed"].astype(bool)]


def shared_seed_note(state: Mapping, baseline: Mapping | None) -> str:
    """A note when this campaign and its baseline ran on the simulator with the same seed:
    repeat i of every condition drew the same noise in both, so where nothing changed the runs
    are the same (difference exactly 0, p = 1) and the comparison says nothing of how much a
    rerun varies. "" otherwise (or when a side has no seed recorded)."""
    if not baseline or "seed" not in state or "seed" not in baseline:
        return ""
    if str(state.get("seed")) != str(baseline.get("seed")):
        return ""
    if any(st.get("backend", "sim") != "sim" for st in (state, baseline)):  # (older states: the simulator, the only backend that ran)
        return ""
    return (f"Note: this campaign and the baseline ran on the simulator with the same seed ({state.get('seed')}): repeat i of every "
            "condition drew the same noise in both (the friction identification too). Where the change did not reach, the runs are "
            "identical (difference exactly 0, p = 1): that is no measure of reproducibility, and the tests, which assume "
            "independent samples, are conservative. For an independent rerun give the campaign file another `seed`.")


def build(state: Mapping, baseline: Mapping | None, out_dir: Path, *, data_dir: Path) -> dict:
    """Write the campaign report folder; returns its tables and path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(data_dir) / "runs"
    left_ours: list = []
    left_base: list = []
    ours = _results(state, runs_dir, left_ours)
    base = _results(baseline, runs_dir, left_base) if baseline else {}
    tables: dict[str, pd.DataFrame] = {"steps_timing": _timing(state)}
    fr, fr_test = _friction_compare(Path(data_dir) / "friction", _friction_id(state), _friction_id(baseline))
    tables["friction_compare"] = fr
    side = _friction_side_by_side(Path(data_dir) / "friction", _friction_id(state), _friction_id(baseline))
    if len(side):
        tables["friction_tables"] = side
        fig = _friction_figure(side, _friction_id(state), _friction_id(baseline))
        from munin_cli.report.common import save_figure

        save_figure(fig, out_dir / "friction_tables.png")
    rules: dict[str, str] = {}
    for kind in ("mass", "spring", "step"):
        if ours.get(kind) is not None:
            tables[f"{kind}_compare"], rules[f"{kind}_compare"] = _validation_compare(kind, ours[kind], base.get(kind))
    for name, df in tables.items():
        write_csv(df, out_dir, name)
    changed = {name: int(df["changed"].astype(bool).sum()) for name, df in tables.items() if "changed" in df}
    compared = {name: int(len(df)) for name, df in tables.items() if "changed" in df}
    untested = {name: int((~df["tested"].astype(bool)).sum()) for name, df in tables.items() if "tested" in df}
    bid = baseline.get("campaign_id", "") if baseline else ""
    L = [f"# Campaign {state.get('campaign_id')}", ""]
    where = ("on the hardware" if state.get("backend", "sim") != "sim"
             else f"profile `{state.get('profile')}`, seed {state.get('seed')}")  # (no profile or seed on the device)
    L.append(f"File `{state.get('file')}`, {where}. "
             f"Baseline: `{bid or 'none'}` (setting: {state.get('baseline')}).")
    L.append("")
    L.append("## Steps")
    L.append("")
    L.append(markdown_table(tables["steps_timing"]))
    L.append("")
    L.append("## What changed against the baseline")
    L.append("")
    if not bid:
        L.append("No baseline campaign: the tables below show this campaign only.")
    else:
        note = shared_seed_note(state, baseline)
        if note:
            L.append(note)
            L.append("")
        for name, n in changed.items():
            extra = f" ({untested[name]} not tested: fewer than two repeats on a side)" if untested.get(name) else ""
            L.append(f"- {name}: {n} of {len(tables[name])} rows changed{extra}")
        L.append("")
        L.append("How to read it: a row changed only when the difference of the means (this campaign minus the baseline) is "
                 "statistically significant after the Holm correction over the whole comparison *and* larger than the practically "
                 "relevant difference. `<q>_difference_ci95_lo/hi` is the 95 % confidence interval of the difference: an interval "
                 "that contains 0 is no evidence of a change; one that excludes 0 but stays within the practical difference is a "
                 "real but irrelevant change.")
    L.append("")
    L.append(f"## Friction ({_friction_id(state) or 'none'} vs baseline {_friction_id(baseline) or 'none'})")
    L.append("")
    L.append(f"Test: {fr_test}.")
    L.append("")
    if len(fr):
        L.append(markdown_table(fr))
    L.append("")
    if "friction_tables" in tables:
        L.append("Both tables side by side (this campaign's points; the baseline's lookup at the same velocities): "
                 "`friction_tables.csv`.")
        L.append("")
        L.append("![friction tables](friction_tables.png)")
        L.append("")
    for name in ("mass_compare", "spring_compare", "step_compare"):
        if name in tables:
            L.append(f"## {name.replace('_', ' ')}")
            L.append("")
            L.append(rules[name] + ".")
            L.append("")
            df = shown_rows(name, tables[name])
            if len(df) < len(tables[name]):
                L.append(f"Shown: the {int((df.group == 'comparison').sum())} rows of the comparison group and every other row that "
                         f"changed ({int(df.changed.astype(bool).sum())} changed of the {len(df)} shown); all {len(tables[name])} "
                         f"rows in `{name}.csv`.")
                L.append("")
            qs = [c[: -len("_p_holm")] for c in df.columns if c.endswith("_p_holm")]
            cols = [c for c in df.columns if not any(c.startswith(q) or c.startswith("baseline_" + q) for q in qs)] + [
                c for q in qs for c in (q, f"baseline_{q}", f"{q}_difference", f"{q}_difference_ci95_lo", f"{q}_difference_ci95_hi",
                                         f"{q}_p_holm", f"{q}_n")]
            L.append(markdown_table(df, [c for c in cols if c in df.columns and c not in ("tested",)]))
            L.append("")
    for kind in VALIDATIONS:
        rep = state.get("steps", {}).get(kind, {}).get("outputs", {}).get("report")
        if rep:
            L.append(f"- {kind} report: `{rep}`")
    L.append("")
    L += _left_out_lines(left_ours, left_base, bid)
    write_text(out_dir / MARKDOWN_FILE, "\n".join(L))
    left_all = [{"campaign": state.get("campaign_id", ""), **e} for e in left_ours] + [{"campaign": bid, **e} for e in left_base]
    info = {"kind": "campaign", "campaign_id": state.get("campaign_id", ""), "baseline_id": bid,
            "data_dir": str(Path(data_dir).resolve()), "tables": list(tables), "left_out_runs": left_all}
    write_report_toml(out_dir, info)
    return {"dir": out_dir, "tables": tables, "changed": changed, "compared": compared, "untested": untested, "baseline": bid,
            "left_out": left_all}


def _left_out_lines(ours: list, base: list, bid: str) -> list[str]:
    """The *Runs left out* section: each run of this campaign's (and the baseline's) validation
    steps that was not analysed, with its step, state and reason."""
    L = ["## Runs left out", ""]
    if not ours and not base:
        L.append("None: every validation run of this campaign" + (" and of the baseline" if bid else "") + " was analysed.")
    for who, entries in (("this campaign", ours), (f"baseline {bid}", base)):
        for e in entries:
            L.append(f"- {who}, {e['step']}: `{e['run_id']}` ({e['state']}): {e['why']}")
    L.append("")
    return L


def rebuild(report_dir: Path, dest: Path, *, runs_dir: Path) -> dict:
    """``munin report`` on a campaign report folder."""
    from munin_cli.errors import InputError
    from munin_cli.protocols import campaign as pc
    from munin_cli.report.common import read_report_toml

    info = read_report_toml(report_dir)
    data_dir = Path(info.get("data_dir") or Path(runs_dir).parent)
    def state_of(cid: str, what: str) -> dict:
        cdir = pc.campaigns_dir(data_dir) / cid
        if not (cdir / pc.STATE_FILE).exists():
            raise InputError(f"{report_dir}: {what} {cid}'s state is not in {pc.campaigns_dir(data_dir)} (discarded with "
                             "`munin campaign discard`, or another data dir): this report cannot be rebuilt; it stays as it is")
        return pc.read_state(cdir)

    state = state_of(str(info["campaign_id"]), "campaign")
    baseline = state_of(str(info["baseline_id"]), "its baseline campaign") if info.get("baseline_id") else None
    b = build(state, baseline, dest, data_dir=data_dir)
    return {"report": str(dest), "protocol": "campaign", "runs": [], "tables": list(b["tables"])}
