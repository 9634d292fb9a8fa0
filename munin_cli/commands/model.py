"""``munin model show`` and ``munin model plot``: look at the device model of a device file."""

from __future__ import annotations

import math
import sys
from typing import Annotated, Optional

import numpy as np
import typer

from munin_cli.commands.common import DeviceFileOption, DeviceOption, JsonOption, ctx_obj, parse_vector, print_json, resolve_device
from munin_cli.errors import InputError
from munin_cli.model import kinematics
from munin_cli.model.dynamics import MuninModel
from munin_cli.model.params import Device

POSE_NAMES = "THETA,X,Y (rad, m, m)"
PDOT_NAMES = "THETA_DOT,X_DOT,Y_DOT (rad/s, m/s, m/s)"


def _fmt_pose(p) -> str:
    return f"({p[0]:g} rad, {p[1]:g} m, {p[2]:g} m)"


def _warn(msg: str) -> None:
    print(f"munin: warning: {msg}", file=sys.stderr)


def model_at_pose(device: Device, p: np.ndarray, pdot: np.ndarray | None = None) -> dict:
    """Everything ``model show`` reports at pose ``p`` (and velocity ``pdot``), as arrays.

    Raises :class:`InputError` naming ``--pose`` (or ``--pdot``) when the mechanism cannot
    assemble there in the device file's elbow and assembly branches."""
    geom = device.geometry
    try:
        kinematics.check_pose_assembles(geom, p)
        q_all = kinematics.ik_all(geom, p)
    except kinematics.AssemblyError as exc:
        raise InputError(f"--pose: the mechanism of {device.source} does not assemble at p = {_fmt_pose(p)}: {exc}") from None
    model = MuninModel(device)
    ev = model.evaluate(p)
    out = {
        "device": device.name,
        "device_file": device.source,
        "device_sha256": device.sha256,
        "p": p,
        "in_workspace": device.workspace.contains(p),
        "q_rad": ev.q_a,
        "q_all_rad": q_all,
        "inverse_jacobian": ev.inverse_jacobian,
        "forward_jacobian": kinematics.forward_jacobian(geom, p, ev.inverse_jacobian),
        "mass_matrix": ev.mass_matrix,
    }
    if pdot is not None:
        dt = device.sample_time
        try:
            out["coriolis_thesis"] = model.coriolis_thesis(p, pdot, dt)
        except kinematics.AssemblyError as exc:
            raise InputError(
                f"--pdot: the thesis' Coriolis term needs M at p - pdot * {dt:g} s, where the mechanism "
                f"does not assemble ({exc}); give a smaller --pdot"
            ) from None
        out["pdot"] = pdot
        out["sample_time_s"] = dt
        out["coriolis_complete"] = model.coriolis_complete(p, pdot)
    return out


def _matrix_lines(m: np.ndarray, row_labels, col_labels, fmt: str = "{:>13.5e}") -> list[str]:
    width = max(len(r) for r in row_labels)
    head = " " * (width + 4) + "".join(f"{c:>13}" for c in col_labels)
    lines = [head]
    for label, row in zip(row_labels, m):
        lines.append(f"  {label:<{width}}  " + "".join(fmt.format(v) for v in row))
    return lines


def format_model(out: dict) -> str:
    """Human-readable, labelled text of :func:`model_at_pose`'s result."""
    p = out["p"]
    legs = [f"leg {i}" for i in range(1, 5)]
    lines = [
        f"device: {out['device']} ({out['device_file']})",
        f"pose p: theta = {p[0]:.6f} rad ({math.degrees(p[0]):.3f} deg), x = {p[1]:.6f} m, y = {p[2]:.6f} m"
        + ("" if out["in_workspace"] else "  [outside the workspace limits]"),
        "",
        "actuated joint angles q_a (absolute, CCW from +x):",
    ]
    for label, q in zip(legs, out["q_rad"]):
        lines.append(f"  {label}: {q:+.6f} rad  ({math.degrees(q):+9.3f} deg)")
    lines += ["", "all joint angles [deg] (q_r1 absolute, q_r2 = psi - q_r1, q_r3 = theta - psi):"]
    lines += _matrix_lines(np.degrees(out["q_all_rad"]), legs, ("q_r1", "q_r2", "q_r3"), "{:>13.3f}")
    lines += ["", "inverse Jacobian dq_a/dp (q_a_dot = Jinv pdot) [rad/rad | rad/m]:"]
    lines += _matrix_lines(out["inverse_jacobian"], legs, ("theta", "x", "y"))
    lines += ["", "forward Jacobian dp/dq_a (pseudo-inverse) [rad/rad; m/rad]:"]
    lines += _matrix_lines(out["forward_jacobian"], ("theta", "x", "y"), ("leg 1", "leg 2", "leg 3", "leg 4"))
    lines += ["", "mass matrix M(p) (theta, x, y) [kg m^2 | kg m | kg]:"]
    lines += _matrix_lines(out["mass_matrix"], ("theta", "x", "y"), ("theta", "x", "y"))
    if "pdot" in out:
        pd = out["pdot"]
        lines += [
            "",
            f"Coriolis/centrifugal wrench at pdot = ({pd[0]:g} rad/s, {pd[1]:g} m/s, {pd[2]:g} m/s) "
            "[N m, N, N] (M pddot + C = W):",
        ]
        lines += _matrix_lines(
            np.array([out["coriolis_complete"], out["coriolis_thesis"]]),
            ("complete (Euler-Lagrange)", f"thesis (dM/dt pdot, dt = {out['sample_time_s']:g} s)"),
            ("tau_z", "F_x", "F_y"),
        )
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    model_app = typer.Typer(
        help="Inspect the device model (kinematics, Jacobians, mass matrix, Coriolis terms).",
        no_args_is_help=True,
    )
    app.add_typer(model_app, name="model")

    @model_app.command("show")
    def show(
        ctx: typer.Context,
        pose: Annotated[
            str,
            typer.Option("--pose", help=f"Handle pose {POSE_NAMES}, e.g. 0,0.01,-0.02.", show_default=False),
        ],
        pdot: Annotated[
            Optional[str],
            typer.Option("--pdot", help=f"Handle velocity {PDOT_NAMES}; adds both Coriolis terms.", show_default=False),
        ] = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")] = False,
    ) -> None:
        """Print the model at one pose: actuated and all joint angles, inverse and forward
        Jacobians, the mass matrix and, with --pdot, the complete and the thesis' Coriolis
        wrench. A pose that does not assemble exits 2; one outside the workspace limits is
        shown with a warning."""
        p = parse_vector(pose, 3, "--pose", names=POSE_NAMES)
        v = None if pdot is None else parse_vector(pdot, 3, "--pdot", names=PDOT_NAMES)
        params = resolve_device(device, device_file, context=ctx_obj(ctx)).params
        out = model_at_pose(params, p, v)
        if not out["in_workspace"]:
            ws = params.workspace
            _warn(
                f"--pose {_fmt_pose(p)} is outside the workspace limits of {params.source} "
                f"(theta {list(ws.theta)} rad, x {list(ws.x)} m, y {list(ws.y)} m)"
            )
        if json_out:
            print_json(out)
        else:
            typer.echo(format_model(out))

    @model_app.command("plot")
    def plot(
        ctx: typer.Context,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        points: Annotated[
            int, typer.Option("--points", help="Grid points per axis over x and y (2..200).")
        ] = 25,
        json_out: JsonOption = False,
    ) -> None:
        """Write the inertia-matrix figures of thesis appendix A: nine surfaces of M(p) over
        x, y of the workspace for theta = -0.8, 0, 0.8 rad, as PNGs under
        <reports-dir>/model/, and print their paths."""
        from munin_cli.report import model_plots

        if not 2 <= points <= 200:
            raise InputError(f"--points: expected an integer 2..200, got {points}")
        context = ctx_obj(ctx)
        params = resolve_device(device, device_file, context=context).params
        out_dir = context.reports_dir / "model"
        from munin_cli.model.dynamics import MuninModel as _Model
        from munin_cli.progress import Progress

        thetas = model_plots.APPENDIX_A_THETAS_RAD
        model = _Model(params)
        paths = []
        with Progress("model plot", total=len(thetas), unit="figures", phase=f"M(p) on {points}x{points} points") as prog:
            for k, th in enumerate(thetas):
                prog.update(k, detail=f"theta = {th:g} rad")
                fig = model_plots.mass_matrix_figure(model, float(th), points)
                paths += model_plots.save_figures({float(th): fig}, out_dir)
            prog.update(len(thetas))
        if not json_out:
            for path in paths:
                typer.echo(str(path))
        if json_out:
            print_json({"figures": paths, "device_file": params.source, "points": points})
