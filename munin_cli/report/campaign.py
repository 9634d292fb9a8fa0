"""The campaign report: this campaign's friction table and validation results beside the
baseline campaign's, and what changed beyond the run-to-run spread.

Everything is recomputed from the logs and stored tables named in the campaigns' state files
(``<data-dir>/campaigns/<id>/state.toml``): the validation runs are analysed again with the
protocols' ``analyze``, the friction tables are read from the friction store and compared with
:func:`munin_cli.protocols.friction.compare` (changed where ``|B - A| > 3 x`` the combined
run-to-run spread and above 2 mN m). The validations have one run per condition, so their
run-to-run spread is not measured; a change is flagged where it exceeds a stated floor instead:

- mass: dominant frequency changed by more than ``MASS_FLOOR_PCT`` (the FFT estimator's
  accuracy on an 8 s record, see tests/test_validate_mass.py);
- spring: estimate changed by more than ``SPRING_FLOOR_N``;
- step: cross-coupling or RMS deviation from the ideal changed by more than
  ``STEP_FLOOR_REL`` (relative) and by more than one encoder count's worth of motion.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from munin_cli.errors import InputError
from munin_cli.report.common import MARKDOWN_FILE, markdown_table, write_csv, write_report_toml, write_text

MASS_FLOOR_PCT = 1.0
SPRING_FLOOR_N = 0.05
STEP_FLOOR_REL = 0.2
STEP_FLOOR_ABS = 0.003  # cross-coupling relative to the step size (a few encoder counts of theta)
VALIDATIONS = ("step", "spring", "mass")


def _analyze_step_output(kind: str, outputs: Mapping, runs_dir: Path | None):
    from munin_cli.logs import _resolve_run_dir
    from munin_cli.protocols.common import load_runs
    from munin_cli.report.validation import analyze

    dirs = []
    for d, rid in zip(outputs.get("run_dirs", [None] * len(outputs.get("runs", []))), outputs.get("runs", [])):
        if d and Path(d).is_dir():
            dirs.append(Path(d))
        else:
            dirs.append(_resolve_run_dir(rid, runs_dir))
    if not dirs:
        return None
    return analyze(kind, load_runs(dirs))


def _results(state: Mapping | None, runs_dir: Path | None) -> dict:
    out: dict[str, Any] = {}
    if not state:
        return out
    for kind in VALIDATIONS:
        rec = state.get("steps", {}).get(kind, {})
        if rec.get("status") == "done":
            out[kind] = _analyze_step_output(kind, rec.get("outputs", {}), runs_dir)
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


def _mass_compare(ours, base) -> pd.DataFrame:
    a = ours.tables["desired_mass"][["md_kg", "axis", "expected_rad_s", "predicted_rad_s", "dominant_rad_s", "error_pct", "decay_1_s"]]
    if base is None:
        return a.assign(baseline_dominant_rad_s=math.nan, change_pct=math.nan, changed=False)
    b = base.tables["desired_mass"][["md_kg", "axis", "dominant_rad_s", "decay_1_s"]].rename(
        columns={"dominant_rad_s": "baseline_dominant_rad_s", "decay_1_s": "baseline_decay_1_s"})
    m = a.merge(b, on=["md_kg", "axis"], how="left")
    m["change_pct"] = 100.0 * (m.dominant_rad_s - m.baseline_dominant_rad_s) / m.baseline_dominant_rad_s
    m["changed"] = m.change_pct.abs() > MASS_FLOOR_PCT
    return m


def _spring_compare(ours, base) -> pd.DataFrame:
    a = ours.tables["static_force"][["axis", "step", "real_force_N", "estimate_N", "error_pct", "true_force_N", "error_true_pct"]]
    if base is None:
        return a.assign(baseline_estimate_N=math.nan, change_N=math.nan, changed=False)
    b = base.tables["static_force"][["axis", "step", "estimate_N", "error_pct"]].rename(
        columns={"estimate_N": "baseline_estimate_N", "error_pct": "baseline_error_pct"})
    m = a.merge(b, on=["axis", "step"], how="left")
    m["change_N"] = m.estimate_N - m.baseline_estimate_N
    m["changed"] = m.change_N.abs() > SPRING_FLOOR_N
    return m


def _step_compare(ours, base) -> pd.DataFrame:
    cols = ["axis", "group", "kpd_scale", "zeta", "variant", "overshoot_pct", "steady_error", "cross_coupling_peak", "saturated_pct", "rms_from_ideal"]
    a = ours.tables["steps"][cols]
    if base is None:
        return a.assign(baseline_cross_coupling_peak=math.nan, baseline_rms_from_ideal=math.nan, changed=False)
    b = base.tables["steps"][["axis", "group", "kpd_scale", "zeta", "variant", "cross_coupling_peak", "rms_from_ideal"]].rename(
        columns={"cross_coupling_peak": "baseline_cross_coupling_peak", "rms_from_ideal": "baseline_rms_from_ideal"})
    key = ["axis", "group", "kpd_scale", "zeta", "variant"]
    a = a.assign(kpd_scale=a.kpd_scale.round(6), zeta=a.zeta.round(6))
    b = b.assign(kpd_scale=b.kpd_scale.round(6), zeta=b.zeta.round(6))
    m = a.merge(b, on=key, how="left")
    dc = (m.cross_coupling_peak - m.baseline_cross_coupling_peak).abs()
    dr = (m.rms_from_ideal - m.baseline_rms_from_ideal).abs()
    m["changed"] = ((dc > STEP_FLOOR_REL * m.baseline_cross_coupling_peak.abs()) & (dc > STEP_FLOOR_ABS)) | (
        (dr > STEP_FLOOR_REL * m.baseline_rms_from_ideal.abs()) & (dr > 1e-4))
    return m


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
    cmp = pf.compare(base.rows, ours.rows)
    rows = [{k: j[k] for k in ("joint", "changed", "max_difference_Nm", "max_difference_at_rad_s", "spread_Nm", "max_spread_Nm",
                               "n_velocities", "n_flagged")} for j in cmp["joints"]]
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
    from munin_cli.report.common import matplotlib_agg

    plt = matplotlib_agg()
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    for j, ax in zip(range(1, 5), axs.ravel()):
        t = side[side.joint == j]
        ax.plot(t.velocity_rad_s, t.torque_Nm, "o-", color="tab:red", ms=3, lw=1, label=f"this campaign ({ours_id})")
        if "baseline_torque_Nm" in t:
            ax.plot(t.velocity_rad_s, t.baseline_torque_Nm, "s--", color="0.4", ms=3, lw=1, label=f"baseline ({base_id})")
        ax.set_title(f"joint {j} friction")
        ax.set_xlabel("joint velocity [rad/s]")
        ax.set_ylabel("torque [N m]")
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def build(state: Mapping, baseline: Mapping | None, out_dir: Path, *, data_dir: Path) -> dict:
    """Write the campaign report folder; returns its tables and path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs_dir = Path(data_dir) / "runs"
    ours = _results(state, runs_dir)
    base = _results(baseline, runs_dir) if baseline else {}
    tables: dict[str, pd.DataFrame] = {"steps_timing": _timing(state)}
    fr, fr_test = _friction_compare(Path(data_dir) / "friction", _friction_id(state), _friction_id(baseline))
    tables["friction_compare"] = fr
    side = _friction_side_by_side(Path(data_dir) / "friction", _friction_id(state), _friction_id(baseline))
    if len(side):
        tables["friction_tables"] = side
        fig = _friction_figure(side, _friction_id(state), _friction_id(baseline))
        from munin_cli.report.common import save_figure

        save_figure(fig, out_dir / "friction_tables.png")
    if "mass" in ours and ours["mass"] is not None:
        tables["mass_compare"] = _mass_compare(ours["mass"], base.get("mass"))
    if "spring" in ours and ours["spring"] is not None:
        tables["spring_compare"] = _spring_compare(ours["spring"], base.get("spring"))
    if "step" in ours and ours["step"] is not None:
        tables["step_compare"] = _step_compare(ours["step"], base.get("step"))
    for name, df in tables.items():
        write_csv(df, out_dir, name)
    changed = {name: int(df["changed"].astype(bool).sum()) for name, df in tables.items() if "changed" in df}
    bid = baseline.get("campaign_id", "") if baseline else ""
    L = [f"# Campaign {state.get('campaign_id')}", ""]
    L.append(f"File `{state.get('file')}`, profile `{state.get('profile')}`, seed {state.get('seed')}. "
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
        for name, n in changed.items():
            L.append(f"- {name}: {n} of {len(tables[name])} rows changed")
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
    floors = {
        "mass_compare": f"changed: dominant frequency moved by more than {MASS_FLOOR_PCT:g} %",
        "spring_compare": f"changed: estimate moved by more than {SPRING_FLOOR_N:g} N",
        "step_compare": f"changed: cross-coupling or RMS from ideal moved by more than {100 * STEP_FLOOR_REL:g} % (and above {STEP_FLOOR_ABS:g} of the step for the coupling)",
    }
    for name in ("mass_compare", "spring_compare", "step_compare"):
        if name in tables:
            L.append(f"## {name.replace('_', ' ')}")
            L.append("")
            L.append(floors[name] + "; one run per condition, so a floor stands in for the run-to-run spread.")
            L.append("")
            df = tables[name]
            if name == "step_compare":
                df = df[df.group == "comparison"] if (df.group == "comparison").any() else df
            L.append(markdown_table(df))
            L.append("")
    for kind in VALIDATIONS:
        rep = state.get("steps", {}).get(kind, {}).get("outputs", {}).get("report")
        if rep:
            L.append(f"- {kind} report: `{rep}`")
    L.append("")
    write_text(out_dir / MARKDOWN_FILE, "\n".join(L))
    info = {"kind": "campaign", "campaign_id": state.get("campaign_id", ""), "baseline_id": bid,
            "data_dir": str(Path(data_dir).resolve()), "tables": list(tables)}
    write_report_toml(out_dir, info)
    return {"dir": out_dir, "tables": tables, "changed": changed, "baseline": bid}


def rebuild(report_dir: Path, dest: Path, *, runs_dir: Path) -> dict:
    """``munin report`` on a campaign report folder."""
    from munin_cli.protocols import campaign as pc
    from munin_cli.report.common import read_report_toml

    info = read_report_toml(report_dir)
    data_dir = Path(info.get("data_dir") or Path(runs_dir).parent)
    cdir = pc.campaigns_dir(data_dir) / info["campaign_id"]
    state = pc.read_state(cdir)
    baseline = None
    if info.get("baseline_id"):
        baseline = pc.read_state(pc.campaigns_dir(data_dir) / info["baseline_id"])
    b = build(state, baseline, dest, data_dir=data_dir)
    return {"report": str(dest), "protocol": "campaign", "runs": [], "tables": list(b["tables"])}
