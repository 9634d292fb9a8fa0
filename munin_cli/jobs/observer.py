"""Observer placement as a job (ch 5-1, eq 5-1; filter eq 5-3; issue 14: the estimator and
the admittance law of the design): design, store, predict, plot."""

from __future__ import annotations

import math
from pathlib import Path

PREDICT_FREQUENCIES_HZ = (1.0, 5.0, 10.0)


def predictions(design, params, *, md_values=(0.2, 1.0, 6.0), k_spring: float = 118.0) -> dict:
    """What a design will do, before any run: the thesis' mass test from the discrete closed
    loop (rendered frequency, its error, damping ratio, decay, added damping, stable or not),
    the estimate's frequency response ``G(jw)`` per axis (-3 dB bandwidth, gain and phase at
    1, 5, 10 Hz, and a grid for plots), and the rendered mass and damping versus frequency."""
    import numpy as np

    from munin_cli.control.predict import (axis_masses, bandwidth_hz, design_loop, design_mass_test, estimate_response,
                                           mass_test_table, rendered_dynamics)
    from munin_cli.model.dynamics import MuninModel

    pose = (0.0, 0.0, 0.0)
    masses = axis_masses(MuninModel(params), pose)
    out: dict = {"pose": list(pose), "m_model": list(masses)}
    # both filter variants of the thesis observer; without filter B (mode none) the two are one
    modes = ("none",) if design.filter_mode == "none" else ("derivative", "whole")
    if design.is_thesis:
        out["mass_test"] = mass_test_table(design, masses, md_values=md_values, k_spring=k_spring, filter_modes=modes)
    rows = design_mass_test(design, masses, md_values=md_values, k_spring=k_spring)
    for r in rows:
        r["stable"] = bool(r["decay_rate_1_s"] > 0.0)
    out["design_mass_test"] = rows
    f_grid = np.logspace(-1, math.log10(50.0), 60)
    G = {}
    for i, axis in enumerate(("theta", "x", "y")):
        g = estimate_response(design, i, 2 * math.pi * f_grid, m=masses[i])
        at = estimate_response(design, i, 2 * math.pi * np.array(PREDICT_FREQUENCIES_HZ), m=masses[i])
        G[axis] = {
            "bandwidth_hz": bandwidth_hz(design, i, m=masses[i]),
            "at_hz": list(PREDICT_FREQUENCIES_HZ),
            "gain_db": [float(20 * np.log10(abs(v))) for v in at],
            "phase_deg": [float(np.degrees(np.angle(v))) for v in at],
            "grid_hz": f_grid.tolist(),
            "grid_gain_db": (20 * np.log10(np.abs(g))).tolist(),
            "grid_phase_deg": np.degrees(np.unwrap(np.angle(g))).tolist(),
        }
    out["estimate_response"] = G
    w_grid = np.logspace(-1, np.log10(300.0), 25)
    rendered = []
    for md in md_values:
        if design.is_thesis:
            for mode in modes:
                r = rendered_dynamics(design, 1, m=masses[1], md=md, w_rad_s=w_grid, filter_mode=mode)
                rendered.append({"filter_mode": mode, "axis": "x", "md_kg": md, **r.to_dict()})
        else:
            loop = design_loop(design, 1, m=masses[1], md=md)
            Z0 = 1.0 / loop.admittance([1e-3])[0]
            Z = 1.0 / loop.admittance(w_grid)
            rendered.append({"filter_mode": design.filter_mode, "axis": "x", "md_kg": md, "frequency_rad_s": w_grid.tolist(),
                             "mass": ((Z0.real - Z.real) / w_grid**2).tolist(), "damping": (Z.imag / w_grid).tolist(),
                             "stiffness": float(Z0.real)})
    out["rendered"] = rendered
    return out


def place_observer(
    device,
    observers_dir,
    reports_dir,
    *,
    theta_hz: float,
    xy_hz: float,
    zeta: float,
    filter_hz: float,
    filter_zeta: float,
    filter_mode: str,
    name: str | None,
    activate: bool,
    plot: bool,
    estimator: str | None = None,
    law: str | None = None,
    kalman_q_w=None,
    current_noise_A: float | None = None,
    inner_hz=None,
    inner_zeta=None,
    lead_s="auto",
    lead_hz=None,
    replace: bool = False,
) -> dict:
    """Design, store and analyse an observer; returns everything the command prints.
    ``replace``: overwrite an observer file of that name (a campaign's own, left by a kill
    before its step was recorded done)."""
    from munin_cli.control import designs, observer_store

    if name:
        name = observer_store.check_new_name(name)
    else:  # a new name, never an existing observer's
        base = name = observer_store.default_name()
        n = 1
        while (Path(observers_dir) / f"{name}.toml").exists():
            n += 1
            name = f"{base}-{n}"
    design = designs.make_design(
        device, estimator=designs.DEFAULT_ESTIMATOR if estimator is None else estimator,
        law=designs.DEFAULT_LAW if law is None else law, theta_hz=theta_hz, xy_hz=xy_hz, zeta=zeta, filter_hz=filter_hz,
        filter_zeta=filter_zeta, filter_mode=filter_mode, name=name,
        kalman_q_w=designs.DEFAULT_KALMAN_Q_W if kalman_q_w is None else kalman_q_w,
        current_noise_A=designs.DEFAULT_CURRENT_NOISE_A if current_noise_A is None else current_noise_A,
        inner_hz=designs.DEFAULT_INNER_HZ if inner_hz is None else inner_hz,
        inner_zeta=designs.DEFAULT_INNER_ZETA if inner_zeta is None else inner_zeta, lead_s=lead_s,
        lead_hz=designs.DEFAULT_LEAD_HZ if lead_hz is None else lead_hz,
    )
    path = observer_store.save(observers_dir, design, activate=activate, device=device, replace=replace)
    predicted = predictions(design, device)
    result = design.to_dict()
    result.update({"file": str(path), "active": activate, "predicted": predicted})
    if plot:
        from munin_cli.report.observer_plots import plot_design_response, plot_force_response, plot_pole_map, plot_rendered

        masses = predicted["m_model"]
        out = reports_dir / "observers" / name
        if design.is_thesis:
            result["plots"] = [
                str(plot_pole_map(design, masses, out / "pole_map.png")),
                str(plot_force_response(design, out / "force_estimate_response.png")),
                str(plot_rendered(design, masses, out / "rendered_dynamics.png")),
            ]
        else:
            result["plots"] = [str(plot_design_response(design, predicted, out / "force_estimate_response.png"))]
    return result
