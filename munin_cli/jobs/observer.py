"""Observer placement as a job (ch 5-1, eq 5-1; filter eq 5-3): design, store, predict, plot."""

from __future__ import annotations

from pathlib import Path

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
) -> dict:
    """Design, store and analyse an observer; returns everything the command prints."""
    from munin_cli.control import observer_store
    from munin_cli.control.observer import design_observer
    import numpy as np

    from munin_cli.control.predict import axis_masses, mass_test_table, rendered_dynamics
    from munin_cli.model.dynamics import MuninModel

    if name:
        name = observer_store.check_name(name)
    else:  # a new name, never an existing observer's
        base = name = observer_store.default_name()
        n = 1
        while (Path(observers_dir) / f"{name}.toml").exists():
            n += 1
            name = f"{base}-{n}"
    design = design_observer(
        device.sample_time,
        theta_hz=theta_hz,
        xy_hz=xy_hz,
        zeta=zeta,
        filter_hz=filter_hz,
        filter_zeta=filter_zeta,
        filter_mode=filter_mode,
        name=name,
    )
    path = observer_store.save(observers_dir, design, activate=activate, device=device)
    model = MuninModel(device)
    pose = (0.0, 0.0, 0.0)
    masses = axis_masses(model, pose)
    w_grid = np.logspace(-1, np.log10(300.0), 25)
    rendered = []
    for mode in ("derivative", "whole"):
        for md in (0.2, 1.0, 6.0):
            r = rendered_dynamics(design, 1, m=masses[1], md=md, w_rad_s=w_grid, filter_mode=mode)
            rendered.append({"filter_mode": mode, "axis": "x", "md_kg": md, **r.to_dict()})
    predicted = {
        "pose": list(pose),
        "m_model": list(masses),
        "mass_test": mass_test_table(design, masses),
        "rendered": rendered,
    }
    result = design.to_dict()
    result.update({"file": str(path), "active": activate, "predicted": predicted})
    if plot:
        from munin_cli.report.observer_plots import plot_force_response, plot_pole_map, plot_rendered

        out = reports_dir / "observers" / name
        result["plots"] = [
            str(plot_pole_map(design, masses, out / "pole_map.png")),
            str(plot_force_response(design, out / "force_estimate_response.png")),
            str(plot_rendered(design, masses, out / "rendered_dynamics.png")),
        ]
    return result


