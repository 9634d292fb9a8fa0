"""Figures of the device model: the inertia matrix M(p) of thesis appendix A.

For each handle angle theta (thesis: -0.8, 0, 0.8 rad) one figure with a 3x3 grid of
surfaces, entry (i, j) of M(p) over x, y in the device's workspace, laid out like eq A-1:

    M_θθ  M_θx  M_θy
    M_xθ  M_xx  M_xy
    M_yθ  M_yx  M_yy

Figures are built on matplotlib's Agg canvas directly (no pyplot, no display needed).
:func:`mass_matrix_figures` returns the Figure objects; :func:`save_figures` writes PNGs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from munin_cli.model.dynamics import MuninModel
from munin_cli.model.params import Device

APPENDIX_A_THETAS_RAD = (-0.8, 0.0, 0.8)
AXIS_NAMES = ("θ", "x", "y")
# unit of M[i, j] in (theta, x, y) order: rotation-rotation, rotation-translation, translation
ENTRY_UNITS = (
    ("kg m²", "kg m", "kg m"),
    ("kg m", "kg", "kg"),
    ("kg m", "kg", "kg"),
)


def entry_title(i: int, j: int) -> str:
    """Title of the subplot of ``M[i, j]``, e.g. ``"M_θx [kg m]"``."""
    return f"M_{AXIS_NAMES[i]}{AXIS_NAMES[j]} [{ENTRY_UNITS[i][j]}]"


def figure_filename(theta_rad: float) -> str:
    """``mass_matrix_theta_-0.8.png`` for theta = -0.8 rad (``0`` for theta = 0)."""
    return f"mass_matrix_theta_{float(theta_rad) + 0.0:g}.png"


def mass_matrix_grid(model: MuninModel, theta_rad: float, points: int):
    """M(p) over an ``points`` x ``points`` grid of the workspace's x and y at one theta.

    Returns ``(X, Y, M)``: X, Y (points, points) [m] from ``numpy.meshgrid`` (rows = y) and
    M (points, points, 3, 3)."""
    ws = model.device.workspace
    xs = np.linspace(ws.x[0], ws.x[1], points)
    ys = np.linspace(ws.y[0], ws.y[1], points)
    X, Y = np.meshgrid(xs, ys)
    M = np.empty((points, points, 3, 3))
    th = float(theta_rad)
    for r in range(points):
        for c in range(points):
            _, _, m, _ = model._core(th, float(X[r, c]), float(Y[r, c]), None)
            M[r, c] = ((m[0], m[1], m[2]), (m[1], m[3], m[4]), (m[2], m[4], m[5]))
    return X, Y, M


def mass_matrix_figure(model: MuninModel, theta_rad: float, points: int = 25) -> Figure:
    """One appendix-A figure: nine surfaces of M(p) entries over x, y [mm] at ``theta_rad``."""
    X, Y, M = mass_matrix_grid(model, theta_rad, points)
    from munin_cli.report.common import use_report_style

    use_report_style()
    fig = Figure(figsize=(13.0, 11.0), dpi=100)
    FigureCanvasAgg(fig)
    fig.suptitle(
        f"Inertia matrix M(p) of '{model.device.name}' at θ = {theta_rad:g} rad "
        f"({np.degrees(theta_rad):.1f}°), over x, y of the workspace"
    )
    for i in range(3):
        for j in range(3):
            ax = fig.add_subplot(3, 3, 3 * i + j + 1, projection="3d")
            Z = M[:, :, i, j]
            ax.plot_surface(X * 1e3, Y * 1e3, Z, cmap="viridis", linewidth=0, antialiased=True)
            ax.set_title(entry_title(i, j), fontsize=10)
            ax.set_xlabel("x [mm]")
            ax.set_ylabel("y [mm]")
            ax.tick_params(labelsize=7)
            ax.zaxis.get_major_formatter().set_powerlimits((-2, 3))
    fig.subplots_adjust(left=0.02, right=0.96, bottom=0.03, top=0.93, wspace=0.12, hspace=0.22)
    return fig


def mass_matrix_figures(
    device: Device, thetas_rad=APPENDIX_A_THETAS_RAD, points: int = 25
) -> dict[float, Figure]:
    """The appendix-A figures, one per theta: ``{theta_rad: Figure}`` (9 axes each)."""
    model = MuninModel(device)
    return {float(th): mass_matrix_figure(model, float(th), points) for th in thetas_rad}


def save_figures(figures: dict[float, Figure], out_dir: Path) -> list[Path]:
    """Write each figure as ``out_dir/mass_matrix_theta_<theta>.png``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    from munin_cli.report.common import save_figure

    paths = []
    for th, fig in figures.items():
        path = out_dir / figure_filename(th)
        save_figure(fig, path, dpi=None, close=False)
        paths.append(path)
    return paths
