"""Figures of an observer design: pole map and force-estimate frequency response."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from munin_cli.control.observer import AXES, FILTER_MODES, ObserverDesign, _discrete_error_matrix
from munin_cli.control.predict import closed_loop, force_estimate_loop, rendered_dynamics


def _plt():
    from munin_cli.report.common import matplotlib_agg

    return matplotlib_agg()


def _save(fig, path, dpi):
    from munin_cli.report.common import save_figure as save

    return save(fig, path, dpi=dpi)


def plot_pole_map(design: ObserverDesign, masses, path: Path, *, md_values=(0.2, 1.0, 6.0), k_spring: float = 118.0) -> Path:
    """z-plane: observer error poles per axis, filter B poles, and the closed-loop poles of
    the mass test (x axis) for each filter variant."""
    plt = _plt()
    Ts = design.sample_time_s
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, zoom in zip(axes, (False, True)):
        t = np.linspace(0, 2 * np.pi, 400)
        ax.plot(np.cos(t), np.sin(t), "k-", lw=0.6)
        for i, axis in enumerate(AXES):
            if i == 2:
                continue  # y equals x
            z = np.linalg.eigvals(_discrete_error_matrix(design.L_pdot[i], design.L_pddot[i], Ts))
            ax.plot(z.real, z.imag, "x", ms=9, label=f"observer {axis}" + (" (= y)" if axis == "x" else ""))
        zf = np.roots(design.filter.a)
        ax.plot(zf.real, zf.imag, "s", mfc="none", label="filter B")
        for mode, mk in zip(FILTER_MODES, ("o", "^")):
            for md in md_values:
                zl = closed_loop(design, 1, m=masses[1], md=md, k_spring=k_spring, filter_mode=mode).poles()
                ax.plot(zl.real, zl.imag, mk, mfc="none", ms=5, label=f"loop x, Md={md:g} kg, filter {mode}")
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3)
        ax.set_xlabel("Re z")
        ax.set_ylabel("Im z")
        if zoom:
            ax.set_xlim(0.85, 1.01)
            ax.set_ylim(-0.08, 0.08)
            ax.set_title("near z = 1")
        else:
            ax.set_title(f"pole map (Ts = {Ts:g} s, spring {k_spring:g} N/m)")
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=3, frameon=False)  # below the panels: no pole or circle covered
    fig.set_size_inches(11, 6.6)
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    _save(fig, path, dpi=120)
    return path


def plot_force_response(design: ObserverDesign, path: Path) -> Path:
    """Bode plot of W_ext_hat / W_ext (model-perfect case) per axis and filter variant."""
    plt = _plt()
    nyq = np.pi / design.sample_time_s
    w = np.logspace(-1, np.log10(nyq * 0.95), 400)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, axis in enumerate(AXES[:2]):
        for mode, ls in zip(FILTER_MODES, ("-", "--")):
            H = force_estimate_loop(design, i, filter_mode=mode).force_estimate_response(w)
            lab = f"{axis}{' (= y)' if axis == 'x' else ''}, filter on {mode}"
            a1.semilogx(w, 20 * np.log10(np.abs(H)), ls, label=lab)
            a2.semilogx(w, np.degrees(np.unwrap(np.angle(H))), ls, label=lab)
    a1.set_ylabel("|W_ext_hat / W_ext| [dB]")
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("angular frequency [rad/s]")
    a1.grid(True, which="both", lw=0.3)
    a2.grid(True, which="both", lw=0.3)
    a1.legend()
    a1.set_title("force estimate response, model-perfect case")
    fig.tight_layout()
    _save(fig, path, dpi=120)
    return path


def plot_rendered(design: ObserverDesign, masses, path: Path, *, md_values=(0.2, 1.0, 6.0)) -> Path:
    """Rendered mass and damping versus frequency (x axis, KPd = KDd = 0), both filter variants."""
    plt = _plt()
    w = np.logspace(-1, np.log10(300.0), 200)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for mode, ls in zip(FILTER_MODES, ("-", "--")):
        for md in md_values:
            r = rendered_dynamics(design, 1, m=masses[1], md=md, w_rad_s=w, filter_mode=mode)
            a1.loglog(w, np.abs(r.mass), ls, label=f"Md = {md:g} kg, filter on {mode}")
            a2.semilogx(w, r.damping, ls, label=f"Md = {md:g} kg, filter on {mode}")
    a1.set_ylabel("|rendered mass| [kg]")
    a2.set_ylabel("rendered damping [N s/m]")
    a2.set_xlabel("angular frequency [rad/s]")
    a1.grid(True, which="both", lw=0.3)
    a2.grid(True, which="both", lw=0.3)
    a1.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # outside: every curve visible
    fig.set_size_inches(12, 6.5)
    a1.set_title(f"rendered dynamics, x axis (m = {masses[1]:.4f} kg), from X(z)/F(z)")
    fig.tight_layout()
    _save(fig, path, dpi=120)
    return path


def plot_design_response(design: ObserverDesign, predicted: dict, path: Path) -> Path:
    """Bode plot of the design's predicted G(jw) = W_ext_hat / W_ext per axis (issue 14)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for axis, g in predicted["estimate_response"].items():
        lab = f"{axis}: -3 dB at {2 * np.pi * g['bandwidth_hz']:.0f} rad/s"
        a1.semilogx(2 * np.pi * np.asarray(g["grid_hz"]), g["grid_gain_db"], label=lab)
        a2.semilogx(2 * np.pi * np.asarray(g["grid_hz"]), g["grid_phase_deg"], label=lab)
    a1.set_ylabel("|W_ext_hat / W_ext| [dB]")
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("angular frequency [rad/s]")
    for a in (a1, a2):
        a.grid(True, which="both", lw=0.3)
    a1.legend()
    a1.set_title(f"predicted force estimate response: estimator {design.estimator}, law {design.law}")
    fig.tight_layout()
    _save(fig, path, dpi=120)
    return path
