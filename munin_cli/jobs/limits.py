"""``munin explore-limits``: the Z-width map, predicted and confirmed by parallel simulation
(:mod:`munin_cli.protocols.zwidth` has the criteria), written as a report and an active limits
file that the gain guard uses (:mod:`munin_cli.control.limits`)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from munin_cli.control.observer_store import THESIS_DEFAULT, store_name
from munin_cli.errors import InputError, SafetyStop
from munin_cli.limits import check_seed


def explore_limits(context, spec, *, md_kg: Sequence[float], axis: str = "x", design: str | None = None, profile: str = "realistic",
                   rays: int = 24, steps: int = 6, seed: int = 0, seeds: int = 1, executor=None, keep_runs: bool = False,
                   activate: bool = True, progress=None, hardware: dict | None = None) -> dict[str, Any]:
    """Predict the boundary along ``rays`` rays per Md, bisect it ``steps`` times by simulation,
    write the report and the limits file; returns the tables, the agreement counts and paths.
    ``seeds``: every point is simulated with this many seeds (:func:`munin_cli.protocols.common.run_seed`
    of ``seed``; the first is ``seed`` itself), all of a bisection step's runs in one batch on
    the executor, and is stable only if every run is (:func:`munin_cli.protocols.zwidth.aggregate`)."""
    from munin_cli import limits_store
    from munin_cli.control import observer_store
    from munin_cli.engine import Stores, active_friction_table, active_observer, execute, summarize_plans
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields
    from munin_cli.protocols import zwidth as zw
    from munin_cli.protocols.common import run_seed
    from munin_cli.sim.profiles import check_profile

    if axis not in ("x", "y"):
        raise InputError(f"axis: expected x or y, got {axis!r}")
    check_profile(spec.params, profile)
    md_kg = [float(m) for m in md_kg]
    if not md_kg or any(not (math.isfinite(m) and 0.01 <= m <= 100.0) for m in md_kg):
        raise InputError(f"md_kg: expected desired masses in 0.01..100 kg, got {md_kg}")
    if len(set(md_kg)) != len(md_kg):  # (a mass twice: its rays twice, and a limits file the guard cannot interpolate in)
        raise InputError(f"md_kg: expected distinct desired masses, got {md_kg}")
    if not 2 <= rays <= 360:
        raise InputError(f"rays: expected 2..360 rays, got {rays}")
    if not 1 <= steps <= 20:
        raise InputError(f"steps: expected 1..20 bisection steps per ray, got {steps}")
    check_seed(seed)  # (before the prediction, not after it)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= 50:
        raise InputError(f"seeds: expected an integer 1..50 (simulated runs per point), got {seeds!r}")
    i = ("theta", "x", "y").index(axis)
    if spec.is_hardware:
        return step_hardware(context, spec, md_kg=md_kg, axis=axis, design=design, progress=progress, **(hardware or {}))
    params = spec.params
    obs = design if design is not None else active_observer(context.data_dir)
    stores = Stores(Path(context.data_dir))
    if design:
        observer_store.check_name(design)
        if not (Path(context.observers_dir) / f"{design}.toml").is_file() and design != THESIS_DEFAULT:
            # (the store's own error names the file only; the caller gave a design's name)
            raise InputError(f"design: no observer {design!r} in {context.observers_dir} (munin place-observer makes "
                             f"one; {THESIS_DEFAULT}: the thesis' design)")
        obs = store_name(context.observers_dir, design)
    des, des_source = stores.observer(obs, float(params.sample_time))
    fric = active_friction_table(context.data_dir)
    t0 = time.perf_counter()
    masses = zw.axis_masses(params, i)
    m_ext = [float(masses.min()), float(masses.max())]
    angles = zw.ray_angles(rays)
    pred = {(md, k): zw.predicted_radius(des, i, md, phi, m_ext, n_scan=80) for md in md_kg for k, phi in enumerate(angles)}
    dense = zw.ray_angles(46)
    pred_dense = {md: [zw.predicted_radius(des, i, md, phi, m_ext, n_scan=80) for phi in dense] for md in md_kg}
    t_pred = time.perf_counter() - t0
    base = RunPlan(protocol="zwidth", name="zwidth", device=DevicePlan(**device_plan_fields(params), profile=profile, seed=int(seed)),
                   controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0, observer=obs, friction_table=fric)
    push = zw.push_force(params, profile, i)  # the verdict's push, from the profile's friction
    seed_list = [run_seed(seed, k) for k in range(seeds)]  # (the first: seed itself)
    bases = [base.with_device(seed=s) for s in seed_list]
    states = []
    for md in md_kg:
        for k, phi in enumerate(angles):
            lo, hi = zw.initial_bracket(pred[(md, k)])
            states.append(zw.RayState(i, md, k, float(phi), pred[(md, k)], lo, hi))
    points: list[dict] = []
    total = steps * len(states) * seeds
    for step in range(steps):
        plans = []  # the step's points, each with its seeds in a row: one batch on the executor
        for st in states:
            r = 0.5 * (st.lo + st.hi)
            kp, kd = zw.gains(i, st.md, st.phi_rad, r)
            plans.extend(zw.point_plan(b, i, st.md, kp, kd, ray=st.ray, step=step, r=r, phi_rad=st.phi_rad, push=push,
                                       repeat=k if seeds > 1 else None) for k, b in enumerate(bases))
        if keep_runs:
            res = execute(plans, context.data_dir, executor=executor, stop_on_failure=False, stores=stores)
            from munin_cli.logs import read_run

            out = [{**zw.verdict(p, read_run(r.run_dir)[1]), "end_reason": r.end_reason, "run_id": r.run_id} for p, r in zip(plans, res)]
        else:
            def prog(done, n, _s=step):
                if progress is not None:
                    progress(_s * len(plans) + done, total)

            out = summarize_plans(plans, context.data_dir, zw.verdict, executor=executor, stores=stores, progress=prog)
        for j, st in enumerate(states):
            o = zw.aggregate(out[j * seeds:(j + 1) * seeds], seed_list)
            o["r_pred"] = st.r_pred
            points.append(o)
            st.update(o["r"], bool(o["stable"]))
    t_sim = time.perf_counter() - t0 - t_pred
    pts = pd.DataFrame(points)
    # agreement: a point more than MARGIN away from the predicted boundary must get the
    # prediction's class in simulation
    margin = 0.15
    rel = pts.r / pts.r_pred.replace(0.0, np.nan)
    pred_stable = (pts.r < pts.r_pred)
    judged = ~((rel > 1 - margin) & (rel < 1 + margin))
    pts["predicted_stable"] = pred_stable
    pts["judged"] = judged
    pts["agrees"] = ~judged | (pred_stable == pts.stable)
    bnd = pd.DataFrame([{
        "axis": axis, "md_kg": st.md, "ray": st.ray, "phi_deg": math.degrees(st.phi_rad), "r_predicted": st.r_pred,
        # the bisection's bracket; an end that no run of the ray reached is the initial bracket's,
        # marked not simulated (the limits file and the box use simulated stable radii only)
        "r_sim_stable": st.lo, "r_sim_unstable": st.hi, "stable_end_simulated": st.lo_simulated,
        "unstable_end_simulated": st.hi_simulated,
        # (round off the 6e-17 of cos(pi/2): the damping-only ray has no stiffness, not 6e-12 1/s^2)
        "kpd_over_md_sim": round(st.r_stable * math.cos(st.phi_rad) * zw.KP_REF[i], 9),
        "kdd_over_md_sim": round(st.r_stable * math.sin(st.phi_rad) * zw.KD_REF[i], 9),
    } for st in states])
    n_disagree = int((~pts.agrees).sum())
    # the thesis' box (r <= 1 along every ray, corners at r = sqrt 2) against the simulated map
    box = []
    for st in states:
        c, s = math.cos(st.phi_rad), math.sin(st.phi_rad)
        r_box = 1.0 / max(c, s)
        box.append({"md_kg": st.md, "ray": st.ray, "r_box": r_box, "box_within_sim": r_box <= st.r_stable})
    box = pd.DataFrame(box)
    from munin_cli.report.common import new_report_dir
    from munin_cli.report.limits import write_report

    rid, rdir = new_report_dir(context.reports_dir, "zwidth", axis)
    st_of = {(st.md, st.ray): st for st in states}
    lim = limits_store.save(Path(context.data_dir) / "limits", {
        "axis": axis, "device": {"name": params.name, "file": str(params.source), "sha256": params.sha256},
        "profile": profile, "observer": obs or THESIS_DEFAULT, "safety": zw.SAFETY, "report": str(rdir),
        "md_kg": md_kg, "phi_deg": [float(math.degrees(a)) for a in angles],
        "r_allowed": [[zw.SAFETY * st_of[(md, k)].r_stable for k in range(rays)] for md in md_kg],
        "kp_ref": zw.KP_REF[i], "kd_ref": zw.KD_REF[i],
    }, activate=activate)
    info = {"axis": axis, "md_kg": md_kg, "observer": des_source, "profile": profile, "rays": rays, "steps": steps,
            "seed": int(seed), "seeds": seeds, "n_points": len(pts), "runs": len(pts) * seeds, "push": push, "breakaway": zw.breakaway_force(params, profile, i), "wall_predicted_s": t_pred, "wall_simulated_s": t_sim, "limits_file": str(lim), "disagreements": n_disagree,
            "judged": int(pts.judged.sum())}
    write_report(rdir, info, pts, bnd, box, pred_dense, dense, i)
    return {"report": str(rdir), "report_id": rid, "limits": lim.stem, "points": pts, "boundary": bnd, "box": box, **info,
            "runs_per_s": len(pts) * seeds / t_sim if t_sim > 0 else math.nan}



def _same_design(a: dict, b: dict) -> bool:
    """Two designs' ``to_dict()`` equal but for the name (floats within 1e-9 relative)."""
    def same(x, y) -> bool:
        if isinstance(x, dict) and isinstance(y, dict):
            return x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
        if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
            return len(x) == len(y) and all(same(u, v) for u, v in zip(x, y))
        if isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool) and not isinstance(y, bool):
            return math.isclose(float(x), float(y), rel_tol=1e-9, abs_tol=1e-300)
        return x == y

    return same({k: v for k, v in a.items() if k != "name"}, {k: v for k, v in b.items() if k != "name"})


def map_design_mismatch(zmap, observer: str, data_dir, sample_time_s: float) -> str | None:
    """None when the limits file ``zmap`` was mapped with the design of ``observer`` (a name,
    ``""``: the thesis' default design), or does not say which design it was mapped with; else
    what differs, in one sentence. A Z-width map holds for the design it was made with (the
    stable set depends on the estimator and the law, docs/zwidth.md): the same design under
    another name is the same map, another design is not."""
    from munin_cli.engine import Stores

    recorded = zmap.get("observer")
    if recorded is None:
        return None
    name = observer or THESIS_DEFAULT
    if recorded == name:
        return None
    stores = Stores(Path(data_dir))
    mine, _ = stores.observer(observer, float(sample_time_s))
    try:
        theirs, _ = stores.observer("" if recorded == THESIS_DEFAULT else recorded, float(sample_time_s))
    except InputError:
        theirs = None
    if theirs is not None and _same_design(theirs.to_dict(), mine.to_dict()):
        return None
    what = "its file is gone" if theirs is None else f"estimator {theirs.estimator}, law {theirs.law}"
    return (f"the active Z-width map {zmap.get('limits_id', '')} was made with the observer {recorded!r} ({what}), "
            f"and this session uses {name!r} (estimator {mine.estimator}, law {mine.law}), another design")


FRACTIONS = (0.25, 0.5, 0.75, 1.0)
DITHER_M, DITHER_HZ = 20e-6, 5.0  # a small reference dither on the axis: excites the loop, so an unstable point shows itself
#: how a stepped point can end that says something about its gains (unstable: growth, motion out
#: of bounds); any other stop (an e-stop, a link or device fault, the watchdog) says nothing
#: about them and ends the stepping, the point not judged
GAIN_STOPS = ("oscillation", "overspeed", "workspace", "nan")
#: the end reason of a hardware_points row of a ray with no simulated stable radius (no run made)
NOT_STEPPED = "not_stepped"


def check_current_limit(current_limit_A, params) -> None:
    """The current limit of the hardware stepping: > 0 and at most the device file's
    ``actuation.current_limit`` (the stepping runs at a reduced limit, never above it)."""
    lim_A = float(params.actuation.current_limit)
    if isinstance(current_limit_A, bool) or not (isinstance(current_limit_A, (int, float)) and math.isfinite(current_limit_A)
                                                 and 0 < current_limit_A <= lim_A):
        raise InputError(f"current_limit_A: expected a current in (0, {lim_A:g}] A (the stepping runs at a reduced current limit, "
                         f"at most the device file's actuation.current_limit {lim_A:g} A), got {current_limit_A!r}")


def step_hardware(context, spec, *, md_kg, axis: str, design: str | None = None, yes: bool = False, hold_s: float = 3.0,
                  current_limit_A: float = 1.0, fractions=FRACTIONS, command_line=None, prompt=None, progress=None) -> dict[str, Any]:
    """Step the stable range on the hardware: along each ray of the active (simulated) map, the
    points at ``fractions`` of its allowed radius, from the inside outwards, each a short
    session (``hold_s``; a 20 um, 5 Hz reference dither along the axis excites the loop, and the
    operator may give the handle a light push when told) at a reduced current limit (at most the
    device file's ``actuation.current_limit``), ended by the oscillation detector at the first sign of growth;
    a ray stops at its first point that did not complete; a ray whose allowed radius is 0 (no
    stable run in simulation) is not stepped (one row, not judged). Asks once before enabling."""
    from munin_cli import limits_store
    from munin_cli.engine import Stores, active_observer, execute
    from munin_cli.jobs.hardware import hardware_confirm
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields
    from munin_cli.protocols import zwidth as zw

    check_current_limit(current_limit_A, spec.params)
    zmap = limits_store.load_active(Path(context.data_dir) / "limits")
    if zmap is None or zmap.get("axis") != axis:
        raise InputError(f"device: stepping the stable range on hardware needs an active simulated map of axis {axis} "
                         "(run `munin explore-limits` on the simulator first)")
    i = ("theta", "x", "y").index(axis)
    mds = [float(m) for m in zmap["md_kg"]]
    params = spec.params
    obs = store_name(context.observers_dir, design if design is not None else active_observer(context.data_dir))
    mismatch = map_design_mismatch(zmap, obs, context.data_dir, float(params.sample_time))
    if mismatch:  # its radii are another design's: stepping them would judge gains this design was never mapped for
        raise InputError(f"design: {mismatch}: the map's radii do not hold for it (map this design on the simulator first)")
    dev = DevicePlan(**device_plan_fields(params, backend="udp", address=f"{spec.host}:{spec.port}"), profile="")
    stores = Stores(Path(context.data_dir))
    say = prompt or (lambda m: print(f"munin: operator: {m}", file=sys.stderr, flush=True))
    rows = []
    confirmed = {"done": False}
    ask = hardware_confirm(yes, what=f"step the stable range of {axis} (motors on, at most {current_limit_A:g} A)")

    def confirm(d):  # once (the engine asks per plan: each point is a plan)
        if not confirmed["done"]:
            ask(d)
            confirmed["done"] = True

    confirm.check = ask.check  # not homed, no terminal: refused before any point's run folder

    dither = [0.0, 0.0, 0.0]
    dither[i] = DITHER_M if i else DITHER_M / 0.05
    aborted = None
    for md in md_kg:
        if md not in mds:
            raise InputError(f"md_kg: {md:g} kg is not a mass of the active map ({', '.join(f'{m:g}' for m in mds)} kg)")
    # a ray with no simulated stable radius (0): every fraction of it is the zero-gain point, which
    # the simulation did not find stable; it is not run on the device, and not judged
    n_points = sum(len(fractions) for md in md_kg for r_a in zmap["r_allowed"][mds.index(md)] if float(r_a) > 0)
    not_stepped = []
    for md in md_kg:
        if aborted:
            break
        k_md = mds.index(md)
        for ray, phi_deg in enumerate(zmap["phi_deg"]):
            if aborted:
                break
            phi = math.radians(float(phi_deg))
            if not float(zmap["r_allowed"][k_md][ray]) > 0:
                not_stepped.append(f"Md {md:g} kg ray {float(phi_deg):.0f} deg")
                rows.append({"md_kg": md, "ray": ray, "phi_deg": float(phi_deg), "fraction": math.nan, "r": 0.0, "kpd": math.nan,
                             "kdd": math.nan, "end_reason": NOT_STEPPED, "stable": None, "run_id": ""})
                continue
            for f in fractions:
                r = f * float(zmap["r_allowed"][k_md][ray])
                kp, kd = zw.gains(i, md, phi, r)
                md3, kp3, kd3 = list(zw.HOLD_MD), list(zw.HOLD_KP), list(zw.HOLD_KD)
                md3[i], kp3[i], kd3[i] = md, kp, kd
                plan = RunPlan(protocol="zwidth", name=f"hw-{axis}-md{md:g}-ray{ray}-f{f:g}", tag="", device=dev, duration_s=float(hold_s),
                               controller=AdmittancePlan(md=tuple(md3), kd=tuple(kd3), kp=tuple(kp3), p_ref=(), friction_compensation=False,
                                                         current_limit_A=float(current_limit_A), dither=tuple(dither), dither_hz=DITHER_HZ),
                               observer=obs, instructions=f"Md {md:g} kg, ray {phi_deg:.0f} deg at {f:g} of the allowed radius: once the "
                               f"handle holds, give it a light push along {axis} and let go", labels={"axis": axis, "md_kg": md, "ray": ray,
                                                                                                       "fraction": f, "r": r})
                res = execute(plan, context.data_dir, command_line=command_line, stores=stores, confirm=confirm, prompt=say)
                judged = res.ok or res.end_reason in GAIN_STOPS
                rows.append({"md_kg": md, "ray": ray, "phi_deg": float(phi_deg), "fraction": f, "r": r, "kpd": kp, "kdd": kd,
                             "end_reason": res.end_reason, "stable": res.ok if judged else None, "run_id": res.run_id})
                if progress is not None:
                    progress(len(rows) - len(not_stepped), n_points)
                if res.exit_code == 130:
                    raise KeyboardInterrupt
                if not judged:  # the device stopped for a reason of its own: nothing more is stepped
                    aborted = f"{res.end_reason} at Md {md:g} kg, ray {phi_deg:.0f} deg, {f:g} of the allowed radius (run {res.run_id})"
                    break
                if not res.ok:
                    break  # never past the first unstable point of a ray
    pts = pd.DataFrame(rows)
    from munin_cli.report.common import MARKDOWN_FILE, markdown_table, new_report_dir, write_csv, write_text

    rid, rdir = new_report_dir(context.reports_dir, "zwidth-hw", axis)
    write_csv(pts, rdir, "hardware_points")
    write_text(rdir / MARKDOWN_FILE, "\n".join([
        f"# Stable range stepped on the hardware, axis {axis}", "",
        f"Map {zmap.get('limits_id', '')}; current limit {current_limit_A:g} A; {hold_s:g} s per point; a ray stops at its first "
        "point that did not complete (the oscillation detector or the supervisor ended it).", "",
        *([f"**Stepping stopped: {aborted}.** That point is not judged (stable empty): the stop says nothing about its gains; "
           "the points after it were not stepped.", ""] if aborted else []),
        *([f"Not stepped, no simulated stable radius (the map allows no gains there): {', '.join(not_stepped)}.", ""]
          if not_stepped else []),
        markdown_table(pts), ""]))
    if aborted:
        raise SafetyStop(f"explore-limits on hardware stopped: {aborted}; the points stepped before it are in {rdir}")
    unstable = int((pts.stable == False).sum()) if len(pts) else 0  # noqa: E712 (None: not judged)
    return {"report": str(rdir), "report_id": rid, "points": pts, "runs": len(pts) - len(not_stepped), "unstable": unstable,
            "not_stepped": not_stepped,
            "limits": zmap.get("limits_id", ""), "limits_file": str(Path(context.data_dir) / "limits" / f"{zmap.get('limits_id', '')}.toml"),
            "axis": axis, "md_kg": list(md_kg), "runs_per_s": math.nan, "disagreements": 0,
            "judged": 0, "boundary": pd.DataFrame(), "box": pd.DataFrame()}
