"""Issue 14 jobs: the bandwidth protocol (``validate --protocol bandwidth``) and the side-by-side
comparison of designs (``munin compare-designs A,B,C``)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

from munin_cli.control.observer_store import THESIS_DEFAULT, store_name
from munin_cli.errors import InputError
from munin_cli.limits import check_seed

UDP_REFUSAL = ("bandwidth: the protocol needs the true wrench, which only the simulator has "
               "(no force sensor on the hardware); run it with --device sim")


def _execute(mod, cfg, pf, params, data_dir, *, profile, seed, observer, friction_id, group, executor=None, progress=None):
    """Bind and run ``mod``'s plans on the simulator; ``progress``: a
    :class:`munin_cli.progress.Progress` fed the runs done (None: nothing shown)."""
    from munin_cli.engine import execute, raise_for
    from munin_cli.progress import ticks
    from munin_cli.protocols.common import bind, load_runs

    plans = bind(mod.plan(cfg), params, backend="sim", profile=profile, seed=seed, observer=observer, friction_table=friction_id,
                 protocol_file=pf, group=group, repeats=1, safety=getattr(cfg, "safety", None) or None)
    if progress is not None:
        progress.phase("running", total=len(plans), unit="runs")
    results = execute(plans, data_dir, executor=executor, progress=ticks(progress, [p.duration_s for p in plans]))
    for r in results:
        raise_for(r, f"{mod.NAME} segment {r.plan.name}")
    return results, load_runs([r.run_dir for r in results])


def run_bandwidth(params, data_dir: Path, reports_dir: Path, *, profile: str = "realistic", protocol_file: Path | None = None,
                  seed: int = 0, backend: str = "sim", tag: str | None = None, observer: str | None = None,
                  friction_table: str | None = None, executor=None) -> dict[str, Any]:
    """Plan, run (simulator only) and report the bandwidth protocol; returns ``report``,
    ``runs``, ``results`` (rows of the table), ``tables``."""
    from munin_cli import logs
    from munin_cli.engine import active_friction_table, active_observer
    from munin_cli.jobs import costs
    from munin_cli.progress import Progress
    from munin_cli.protocols import bandwidth as bw
    from munin_cli.protocols.common import default_protocol_file
    from munin_cli.report import bandwidth as rb
    from munin_cli.report.common import new_report_dir

    if backend != "sim":
        raise InputError(UDP_REFUSAL)
    from munin_cli.sim.profiles import check_profile

    check_profile(params, profile)
    check_seed(seed)
    pf = Path(protocol_file) if protocol_file is not None else default_protocol_file(bw.NAME)
    cfg = bw.load_config(pf)
    observer = active_observer(data_dir) if observer is None else observer
    friction_id = active_friction_table(data_dir) if friction_table is None else friction_table
    if not friction_id and friction_table is None:  # after the inputs are checked (an error is then one line), before a run may stop
        from munin_cli.errors import warn

        warn("no active friction table: the runs have no friction compensation (munin identify-friction makes one; "
             "--friction-table none says it is meant)")
    t0 = time.perf_counter()
    n_axes = len(cfg.axes)  # the runs' share of the job; the rest: reading, analysing, the figure
    share = costs.run_share(costs.runs_s(n_axes * cfg.duration_s, hardware=False, workers=costs.workers_of(executor),
                                         per_s=costs.BANDWIDTH_SIM_S_PER_S),
                            costs.validation_s(n_axes, n_axes * cfg.duration_s, hardware=False)[1])
    with Progress(f"validate {bw.NAME}") as prog:  # (it said nothing for the 10 s this takes with the default file)
        with prog.part(0.0, share):
            results, runs = _execute(bw, cfg, pf, params, data_dir, profile=profile, seed=seed, observer=observer,
                                     friction_id=friction_id, group=logs.make_run_id(bw.NAME, tag, logs.utc_now()),
                                     executor=executor, progress=prog)
        with prog.part(share, 1.0 - share):
            prog.phase("building the report: analysing")
            res = bw.analyze(runs, cfg, params=params)
            prog.phase("building the report: writing it", fraction=0.5)
            rid, out = new_report_dir(reports_dir, bw.NAME, tag)
            built = rb.write(res, out, {"observer": observer or THESIS_DEFAULT, "profile": profile, "seed": seed,
                                        "friction_table": friction_id, "protocol_file": str(pf)})
    return {"protocol": bw.NAME, "report": str(out), "report_id": rid, "runs": [r.run_id for r in results],
            "results": res.tables["bandwidth"].to_dict(orient="records"), "tables": res.tables, "files": built["files"],
            "friction_table": friction_id, "observer": observer, "wall_s": time.perf_counter() - t0}


def tick_cost_us(params, design, n: int = 3000) -> float:
    """Median cost [us] of one controller tick (AdmittanceSession.step + log_values) with the
    design, the handle moving on a 2 cm circle (as benchmarks/bench_controller_tick.py)."""
    import gc
    import math
    from types import SimpleNamespace

    import numpy as np

    from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, AdmittanceSession
    from munin_cli.model.dynamics import MuninModel
    from munin_cli.model.kinematics import ik

    t = np.arange(n) * params.sample_time
    poses = np.column_stack([0.3 * np.sin(2 * math.pi * 0.7 * t), 0.02 * np.cos(2 * math.pi * t), 0.02 * np.sin(2 * math.pi * t)])
    samples = [SimpleNamespace(t_s=float(tt), q_rad=ik(params.geometry, p)) for tt, p in zip(t, poses)]
    ctl = AdmittanceController(MuninModel(params), design, AdmittanceGains((6.39e-5, 0.2, 0.2), (0.0023, 11.3, 11.3), (0.085, 640, 640)))
    sa = AdmittanceSession(ctl, p_ref=(0.0, 0.0, 0.0))
    for s in samples[:300]:
        sa.step(s)
    dt = np.empty(n)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k, s in enumerate(samples):
            a = clock()
            sa.step(s)
            sa.log_values()
            dt[k] = clock() - a
    finally:
        gc.enable()
    return float(np.median(dt) / 1e3)


def compare_designs(params, data_dir: Path, reports_dir: Path, designs: Sequence[str], *, profile: str = "realistic", seed: int = 0,
                    mass_file: Path | None = None, bandwidth_file: Path | None = None, step_file: Path | None = None,
                    spring_file: Path | None = None, friction_table: str | None = None, tag: str | None = None, executor=None,
                    progress=None) -> dict:
    """Run the mass, bandwidth, step and spring protocols with each observer name of
    ``designs`` (``thesis-default`` or ``""``: the thesis' design) and write one table and one
    figure: rendered frequency error per Md, added damping, bandwidth, rest noise, step-test
    cross-coupling and overshoot, spring-test static error, tick cost. ``progress(i, n, design,
    protocol)`` is called before each protocol of each design."""
    import pandas as pd

    from munin_cli import logs
    from munin_cli.engine import Stores, active_friction_table
    from munin_cli.protocols import bandwidth as bw, mass, spring, step
    from munin_cli.protocols.common import default_protocol_file
    from munin_cli.report.common import markdown_table, new_report_dir

    if not designs:
        raise InputError("designs: expected at least one observer name")
    friction_id = active_friction_table(data_dir) if friction_table is None else friction_table
    stores = Stores(Path(data_dir))
    files = {"mass": mass_file, "bandwidth": bandwidth_file, "step": step_file, "spring": spring_file}
    mods = {"mass": mass, "bandwidth": bw, "step": step, "spring": spring}
    from munin_cli.sim.profiles import check_profile

    check_profile(params, profile)
    check_seed(seed)
    # every input before the first run (docs/limits.md): the protocol files (a bad step file was
    # found after the mass and bandwidth runs of the first design) and the designs' observer files
    protocols = {}
    for key, mod in mods.items():
        pf = Path(files[key]) if files[key] is not None else default_protocol_file(mod.NAME)
        protocols[key] = (pf, mod.load_config(pf))
    chosen = []
    for name in designs:
        obs = store_name(Path(data_dir) / "observers", name)
        chosen.append((name, obs, stores.observer(obs, float(params.sample_time))[0]))
    rows, mass_rows = [], []
    for i_design, (name, obs, design) in enumerate(chosen):
        row: dict = {"design": name or THESIS_DEFAULT, "estimator": design.estimator, "law": design.law}
        for key, mod in mods.items():
            if progress is not None:
                progress(i_design, len(designs), name or THESIS_DEFAULT, key)
            pf, cfg = protocols[key]
            _, runs = _execute(mod, cfg, pf, params, data_dir, profile=profile, seed=seed, observer=obs, friction_id=friction_id,
                               group=logs.make_run_id(f"compare-{key}", tag, logs.utc_now()), executor=executor)
            res = mod.analyze(runs, cfg, params=params) if key in ("mass", "bandwidth") else mod.analyze(runs, cfg)
            t = res.tables[res.main]
            if key == "mass":
                for _, r in t.iterrows():
                    mass_rows.append({"design": row["design"], "axis": r.axis, "md_kg": r.md_kg, "error_pct": r.error_pct,
                                      "predicted_error_pct": r.predicted_error_pct,
                                      "vs_predicted_pct": r.dominant_vs_predicted_pct, "decay_1_s": r.decay_1_s,
                                      "added_damping_N_s_m": 2 * r.md_kg * r.decay_1_s})
                    row[f"freq_err_{r.axis}_md{r.md_kg:g}_pct"] = float(r.error_pct)
                row["max_abs_freq_err_pct"] = float(t.error_pct.abs().max())
                row["max_abs_vs_predicted_pct"] = float(t.dominant_vs_predicted_pct.abs().max())
                row["min_decay_1_s"] = float(t.decay_1_s.min())
                row["added_damping_N_s_m"] = float((2 * t.md_kg * t.decay_1_s).mean())
            elif key == "bandwidth":
                row["bandwidth_x_hz"] = float(t[t.axis == "x"].bandwidth_hz.iloc[0]) if (t.axis == "x").any() else float("nan")
                row["bw_max_gain_err_db"] = float(t.max_gain_err_db.max())
                row["bw_max_phase_err_deg"] = float(t.max_phase_err_deg.max())
                row["rest_noise_x_N"] = float(t[t.axis == "x"].rest_noise_rms.iloc[0]) if (t.axis == "x").any() else float("nan")
            elif key == "step":
                for col in ("cross_coupling_peak", "overshoot_pct", "rms_from_ideal", "settling_s"):
                    if col in t:
                        row[f"step_max_{col}"] = float(pd.to_numeric(t[col], errors="coerce").abs().max())
            elif key == "spring":
                for col in ("error_pct", "error_true_pct"):
                    if col in t:
                        row[f"spring_max_abs_{col}"] = float(pd.to_numeric(t[col], errors="coerce").abs().max())
        row["tick_median_us"] = tick_cost_us(params, design)
        rows.append(row)
    table = pd.DataFrame(rows)
    mt = pd.DataFrame(mass_rows)
    rid, out = new_report_dir(reports_dir, "compare-designs", tag)
    table.to_csv(out / "designs.csv", index=False)
    mt.to_csv(out / "mass_per_md.csv", index=False)
    fig = _figure(table, mt, out / "designs.png")
    lines = ["# Designs side by side (issue 14)", "", f"Profile `{profile}`, seed {seed}, friction table `{friction_id or 'none'}`.", "",
             markdown_table(table.T.reset_index().rename(columns={"index": "quantity"}) if False else table), "",
             "Rendered frequency per Md (mass protocol):", "", markdown_table(mt), "", "![designs](designs.png)", ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    return {"report": str(out), "report_id": rid, "table": table, "mass": mt, "figure": str(fig)}


def _figure(table, mt, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    for d, sub in mt.groupby("design", sort=False):
        for axis, s in sub.groupby("axis"):
            axes[0].semilogx(s.md_kg, s.error_pct, "o-" if axis == "x" else "s--", label=f"{d} {axis}")
    axes[0].axhspan(-1, 1, color="g", alpha=0.1)
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    mds = sorted(set(float(v) for v in mt.md_kg)) if len(mt) else []
    axes[0].xaxis.set_major_locator(FixedLocator(mds))  # the tested masses only, not log-axis minor labels
    axes[0].xaxis.set_minor_locator(NullLocator())
    axes[0].xaxis.set_minor_formatter(NullFormatter())
    axes[0].set_xticks(mds, [f"{v:g}" for v in mds])
    axes[0].set_xlabel("Md [kg]")
    axes[0].set_ylabel("rendered frequency - sqrt(k/Md) [%]")
    axes[0].legend(fontsize=6)
    x = range(len(table))
    axes[1].bar(x, table.get("bandwidth_x_hz", 0).replace([float("inf")], 200.0))
    axes[1].set_xticks(list(x), table.design, rotation=20, fontsize=7)
    axes[1].set_ylabel("-3 dB bandwidth, x [Hz]")
    axes[1].set_title("measured (200: none up to 50 Hz)", fontsize=9)
    axes[2].bar(x, table.tick_median_us)
    axes[2].set_xticks(list(x), table.design, rotation=20, fontsize=7)
    axes[2].set_ylabel("controller tick median [us]")
    fig.tight_layout()
    from munin_cli.report.common import save_figure

    save_figure(fig, path, dpi=120)
    return path
